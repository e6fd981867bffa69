# Curation's final-policy check (issue 19) on built-in envs beside the quickstart suite's, with the check ON
# (the default). Its twin, paper-rules.yaml, is the same pipeline with `curation.finalPolicyCheck: false`; both
# write to the same store and share every reference run (a run's id is its library, env, candidate, seed,
# budget and sub-envs), so only the sweeps' small trials, the curation, the pretraining and the evaluation
# are done twice. Run from an empty directory (both files: about 40 min one after the other on a shared 2-core
# VM; docs/curation.md):
#
#   ldmctl apply -f examples/curation/final-policy-check.yaml --local
#   ldmctl apply -f examples/curation/paper-rules.yaml --local
#   ldmctl dataset show curation-check --store ./ldm-store        # the final-policy table: both numbers per run
#   ldmctl dataset show curation-paper --store ./ldm-store
#   ldmctl report --compare ./ldm-store/models/curation-check ./ldm-store/models/curation-paper
#
# topN equals the number of candidates so that every env gets a run of each: the check then has a choice on
# every env, and the two datasets differ only through the rule (the runs it drops, and the near-best bar they no
# longer set); with a longer candidate list the check would also plan the next-ranked candidate in place of a
# dropped run. Acrobot-v1 is in the quickstart suite too, but there with PPO alone; here A2C (C1) runs beside
# it, the known case of a run whose training curve improves while its deterministic final policy does worse
# than its first 10%.
# Measured figures: docs/curation.md.
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: curation-classic-control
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
    finalPolicyCheck: true      # the default, written out
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: curation-toy-text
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
    finalPolicyCheck: true
  storage:
    uri: ./ldm-store
---
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata:
  name: curation-check
spec:
  dataset: ./ldm-store/datasets/curation-check/manifest.json
  sweeps: [curation-classic-control, curation-toy-text]
  output: ./ldm-store/models/curation-check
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
