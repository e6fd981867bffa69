apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: legacy-gym26
  labels: {ldm.dev/builtin: "true"}
spec:
  # A legacy library in its own virtual environment: gym 0.26 with numpy < 2 on Python 3.8, adapted to the
  # Gymnasium 1.x API by the env server.
  packages: ["gym==0.26.2", "numpy>=1.17,<2"]
  python: "3.8"
  isolation: venv
  api: gym26
  envIds: [CartPole-v1, Acrobot-v1, MountainCar-v0, Pendulum-v1]
