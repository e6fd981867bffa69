# The init container Kubeflow's training-operator v1 adds to each PyTorchJob Worker pod (it waits until the
# Master's Service resolves), as a Go template the operator fills in ({{.InitContainerImage}}, {{.MaxTries}},
# {{.MasterAddr}}). Its built-in one has no securityContext, so a namespace enforcing the `restricted` Pod Security
# Standard refuses every Worker pod; this one passes. The image must have `sh` and `nslookup` (the operator's
# default, alpine, has both) and run as any non-root uid.
- name: init-pytorch
  image: {{.InitContainerImage}}
  imagePullPolicy: IfNotPresent
  resources:
    requests: {cpu: 50m, memory: 10Mi}
    limits: {cpu: 100m, memory: 20Mi}
  command: ['sh', '-c', 'err=1;for i in $(seq {{.MaxTries}}); do if nslookup {{.MasterAddr}}; then err=0 && break; fi;echo waiting for master; sleep 2; done; exit $err']
  securityContext:
    runAsNonRoot: true
    runAsUser: 65534
    allowPrivilegeEscalation: false
    readOnlyRootFilesystem: true
    capabilities: {drop: [ALL]}
    seccompProfile: {type: RuntimeDefault}
