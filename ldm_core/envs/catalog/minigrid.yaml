apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: minigrid
  labels: {ldm.dev/builtin: "true"}
spec:
  packages: ["minigrid>=3.0"]
  imports: [minigrid]
  # The agent's egocentric 7x7 view rendered as a 56x56x3 RGB image (8 px per tile), and only that image:
  # the mission text and the direction are dropped (the view is egocentric, so direction is implicit).
  wrappers: ["minigrid.wrappers:RGBImgPartialObsWrapper", "minigrid.wrappers:ImgObsWrapper"]
  envRegex: "^MiniGrid-.*-v0$"
  maxEnvs: 40
