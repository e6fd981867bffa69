apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: mujoco
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["gymnasium[mujoco]>=1.0"]
  # The v5 locomotion and manipulation tasks; Humanoid(Standup) observations (348 dims) exceed the model's 128
  # and are excluded.
  envRegex: "^[A-Za-z0-9]+-v5$"
  exclude: ["Humanoid-v5", "HumanoidStandup-v5"]
  maxEnvs: 20
