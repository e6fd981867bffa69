apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-classic-control
spec:
  library: classic-control
  envs:
  - CartPole-v1
  - Acrobot-v1
  candidates:
  - C8
  - C10
  budget: 4000
  topN: 1
  refBudget: 50000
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
  candidates:
  - C8
  - C10
  budget: 4000
  topN: 1
  refBudget: 24000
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
  candidates:
  - C7
  - C8
  budget: 4000
  topN: 1
  refBudget: 40000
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
  candidates:
  - C8
  - C10
  budget: 4000
  topN: 1
  refBudget: 20000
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
  preset: tiny
  context: 64
  steps: 1500
  batchSize: 32
  lr: 0.001
  checkpointEvery: 250
  evaluation:
    maxStepsPerEpisode: 500
