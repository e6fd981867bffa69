apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-classic-control
spec:
  library: classic-control
  envs:
  - CartPole-v1
  - Acrobot-v1
  - Pendulum-v1
  numEnvs: 8
  refBudget: 3000000
  refEnvs:
  - CartPole-v1
  - Acrobot-v1
  - Pendulum-v1
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-toy-text
spec:
  library: toy-text
  envs:
  - FrozenLake-v1
  refBudget: 3000000
  refEnvs:
  - FrozenLake-v1
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-minigrid
spec:
  library: minigrid
  envs:
  - MiniGrid-Empty-5x5-v0
  - MiniGrid-Empty-Random-5x5-v0
  refBudget: 3000000
  refEnvs:
  - MiniGrid-Empty-5x5-v0
  - MiniGrid-Empty-Random-5x5-v0
---
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata:
  name: quickstart
spec:
  dataset: ./ldm-store/datasets/quickstart/manifest.json
  output: ./ldm-store/models/quickstart
  evaluation: {}
