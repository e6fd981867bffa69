# A tiny sweep on the cluster: `kubectl apply -f examples/k8s/sweep-classic-control.yaml` (or `ldmctl apply -f …`).
# Storage left at the default: the operator substitutes the chart's S3 store (values.storage.uri).
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: classic-control-tiny
spec:
  library: classic-control
  envs: [CartPole-v1, Pendulum-v1]
  candidates: [C1, C2, C13]
  budget: 2048
  numEnvs: 2
  seeds: [0]
  topN: 2
  refBudget: 4096
  maxRefEnvs: 2
  scheduling:
    queueName: cpu-queue
    resources:
      requests: {cpu: "1", memory: 1Gi}
      limits: {memory: 2Gi}
