"""Spec documents more than one test module applies."""

# A library that is not built in: legacy gym 0.26 with numpy < 2 on Python 3.8, in its own venv (locally) or its
# own image (on a cluster). `STORE` stands for the test's store URI.
USER_LIBRARY = """\
apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata: {name: my-gym26}
spec:
  packages: ["gym==0.26.2", "numpy>=1.17,<2"]
  python: "3.8"
  isolation: venv
  api: gym26
  envIds: [CartPole-v1]
  storage: {uri: STORE}
"""
