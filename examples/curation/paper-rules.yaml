# The twin of final-policy-check.yaml with `curation.finalPolicyCheck: false`: the paper's curation rules alone
# (significant improvement first→last 10%; within 5% of the env's best). Same envs, candidates, budgets and
# store, so every reference run is the one final-policy-check.yaml trained (its id is its library, env,
# candidate, seed, budget and sub-envs) and only the trials, the curation, the pretraining and the evaluation
# run again. Apply it after final-policy-check.yaml (commands there); figures: docs/curation.md.
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: curation-paper-classic-control
spec:
  library: classic-control
  envs: [Acrobot-v1, MountainCar-v0, Pendulum-v1]
  candidates: [C1, C8]          # A2C, PPO: both act in discrete and continuous spaces
  budget: 4000
  numEnvs: 4
  topN: 2
  refBudget: 48000
  refEnvs: [Acrobot-v1, MountainCar-v0, Pendulum-v1]
  curation:
    finalPolicyCheck: false     # the paper's rules alone
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: curation-paper-toy-text
spec:
  library: toy-text
  envs: [CliffWalking-v1, FrozenLake-v1]
  candidates: [C7, C8]          # DQN, PPO
  budget: 4000
  numEnvs: 4
  topN: 2
  refBudget: 20000
  refEnvs: [CliffWalking-v1, FrozenLake-v1]
  curation:
    finalPolicyCheck: false
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata:
  name: curation-paper
spec:
  dataset: ./ldm-store/datasets/curation-paper/manifest.json
  sweeps: [curation-paper-classic-control, curation-paper-toy-text]
  output: ./ldm-store/models/curation-paper
  preset: tiny                  # the quickstart's model and budget (examples/quickstart/quickstart.yaml)
  context: 64
  steps: 600
  batchSize: 32
  lr: 0.001
  sampling: runs
  seed: 0
  checkpointEvery: 200
  evaluation:
    rollouts: 2
    episodes: 10
    maxStepsPerEpisode: 500
  storage:
    uri: ./ldm-store
