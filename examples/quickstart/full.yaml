apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-classic-control
spec:
  library: classic-control
  envs:
  - CartPole-v1
  - Acrobot-v1
  refBudget: 3000000
  refEnvs:
  - CartPole-v1
  - Acrobot-v1
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-mujoco
spec:
  library: mujoco
  envs:
  - InvertedPendulum-v5
  refBudget: 3000000
  refEnvs:
  - InvertedPendulum-v5
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-toy-text
spec:
  library: toy-text
  envs:
  - Taxi-v4
  refBudget: 3000000
  refEnvs:
  - Taxi-v4
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-minigrid
spec:
  library: minigrid
  envs:
  - MiniGrid-Empty-5x5-v0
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
