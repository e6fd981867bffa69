# JobSet (the workload API Kubeflow Trainer v2 runs a TrainJob as) from its module's own manifests: module/ is
# linked by infra/cluster/controllers/install to the module's directory (`go mod download -json`, Dir). Ours: the
# image built here and the pod's seccomp profile (PodSecurity enforces `restricted` in every namespace of the
# local cluster but kube-system).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - module/config/default
images:
  - name: us-central1-docker.pkg.dev/k8s-staging-images/jobset/jobset
    newName: ldm.local/jobset
    newTag: v0.8.2
patches:
  - path: ../../restricted.yaml
    target: {kind: Deployment}
