# The sweep infra/up.sh runs on kind: one env, two candidates, tiny budgets.
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: kind-tiny
spec:
  library: classic-control
  envs: [CartPole-v1]
  candidates: [C1, C8]
  budget: 2048
  numEnvs: 1
  seeds: [0]
  topN: 1
  refBudget: 2048
  refEnvs: [CartPole-v1]
  maxRefEnvs: 1
  storage:
    uri: s3://ldm/store
    endpoint: http://minio.ldm-system:9000
    secretName: ldm-s3
