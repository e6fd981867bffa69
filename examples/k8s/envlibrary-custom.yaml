# A user library in its own image: the operator probes it with a Job (env server sidecar in this image).
apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: my-gym26-lib
  annotations:
    ldm.dev/read-only-root-filesystem: "false"   # this library writes caches under $HOME at import
spec:
  image: registry.example.com/ldm-envlib-my-gym26-lib:1.0
  python: "3.8"
  api: gym26
  packages: ["gym==0.26.2", "numpy<2"]
  envPrefix: CartPole
  maxEnvs: 5
