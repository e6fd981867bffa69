apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: classic-control
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["gymnasium[classic-control]>=1.0"]
  imports: []
  envIds: [CartPole-v1, Acrobot-v1, MountainCar-v0, MountainCarContinuous-v0, Pendulum-v1]
