apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: box2d
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["gymnasium[box2d]>=1.0"]
  # CarRacing-v3 has 96x96x3 image observations (resized to 64x64x3 when recorded).
  envIds: [LunarLander-v3, LunarLanderContinuous-v3, BipedalWalker-v3, BipedalWalkerHardcore-v3, CarRacing-v3]
