# One reference-policy run (train, record every transition, relabel, write shards + manifest):
#   ldmctl apply -f examples/refpolicy-cartpole.yaml --local
apiVersion: ldm.dev/v1alpha1
kind: RefPolicyRun
metadata:
  name: cartpole-ppo
spec:
  library: classic-control
  envId: CartPole-v1
  candidate: C8
  budget: 20000
  numEnvs: 4
  seed: 0
  storage:
    uri: ./ldm-store
