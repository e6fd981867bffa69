apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-classic-control
spec:
  library: classic-control
  envs: []
  maxEnvs: 5
  candidates: []
  budget: 3000000
  numEnvs: 4
  topN: 3
  refBudget: 3000000
  refEnvs: []
  maxRefEnvs: 250
  tensorboard: true
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-mujoco
spec:
  library: mujoco
  envs: []
  maxEnvs: 5
  candidates: []
  budget: 3000000
  numEnvs: 4
  topN: 3
  refBudget: 3000000
  refEnvs: []
  maxRefEnvs: 250
  tensorboard: true
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-toy-text
spec:
  library: toy-text
  envs: []
  maxEnvs: 5
  candidates: []
  budget: 3000000
  numEnvs: 4
  topN: 3
  refBudget: 3000000
  refEnvs: []
  maxRefEnvs: 250
  tensorboard: true
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: quickstart-minigrid
spec:
  library: minigrid
  envs: []
  maxEnvs: 5
  candidates: []
  budget: 3000000
  numEnvs: 2
  topN: 3
  refBudget: 3000000
  refEnvs: []
  maxRefEnvs: 250
  tensorboard: true
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata:
  name: quickstart
spec:
  dataset: ./ldm-store/datasets/quickstart/manifest.json
  sweeps:
  - quickstart-classic-control
  - quickstart-mujoco
  - quickstart-toy-text
  - quickstart-minigrid
  output: ./ldm-store/models/quickstart
  preset: 308M
  steps: 100000
  batchSize: 1024
  lr: 0.00025
  sampling: runs
  seed: 0
  checkpointEvery: 1000
  evaluation:
    rollouts: 2
    episodes: 10
  storage:
    uri: ./ldm-store
