# A small CandidateSweep that runs on 2 cores in a few minutes:
#   ldmctl apply -f examples/sweep-classic-control.yaml --local
#   ldmctl sweep show classic-control-mini --store ./ldm-store
#   ldmctl dataset show classic-control-mini --store ./ldm-store
# The paper's settings are budget: 3000000, every compatible candidate (candidates: []), maxEnvs: 5, topN: 3.
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: classic-control-mini
spec:
  library: classic-control
  envs: [CartPole-v1, Pendulum-v1]
  candidates: [C1, C3, C8, C12]   # A2C, ARS, PPO (any action space), SAC (continuous only)
  budget: 4000
  numEnvs: 2
  seeds: [0]
  alpha: 0.05
  topN: 2
  refBudget: 6000
  refEnvs: [CartPole-v1, Pendulum-v1]
  storage:
    uri: ./ldm-store
