apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: highway
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["highway-env>=1.10"]
  imports: [highway_env]
  # Default configs: Kinematics observations (5 vehicles x 5 features, float) and DiscreteMetaAction (5 actions).
  envIds: [highway-fast-v0, merge-v0, roundabout-v0, intersection-v0, two-way-v0]
  # u-turn-v0 is left out: its Kinematics observation has 144 dims, more than the model reads (128).
