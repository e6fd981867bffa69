apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: atari
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["ale-py>=0.10", "gymnasium>=1.0"]
  # Importing ale_py registers the ALE/* ids; the ROMs ship in the wheel. v5 defaults: frameskip 4,
  # repeat_action_probability 0.25, full action set off; observations are 210x160x3 RGB images.
  imports: [ale_py]
  envRegex: "^ALE/[A-Za-z]+-v5$"
  maxEnvs: 60
