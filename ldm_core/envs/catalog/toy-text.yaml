apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: toy-text
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["gymnasium[toy-text]>=1.0"]
  envIds: [FrozenLake-v1, FrozenLake8x8-v1, CliffWalking-v1, Taxi-v4, Blackjack-v1]
