# Kueue from its module's own manifests (module/ → the module's directory, linked by
# infra/cluster/controllers/install), with the image built here. Left out: the visibility API's APIServices — an
# aggregated API needs the API server's front proxy (--requestheader-*, --proxy-client-*), which the local API
# server does not run; discovery of an unavailable APIService would fail every client's discovery (kubectl, Helm,
# Kopf). Kueue's own default configuration is kept: its integrations include batch/job and
# trainer.kubeflow.org/trainjob (and, deprecated, kubeflow.org/pytorchjob).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - module/config/default
images:
  - name: us-central1-docker.pkg.dev/k8s-staging-images/kueue/kueue
    newName: ldm.local/kueue
    newTag: v0.17.8
patches:
  - target: {kind: APIService}
    patch: |-
      $patch: delete
      apiVersion: apiregistration.k8s.io/v1
      kind: APIService
      metadata: {name: any}
  - path: ../../restricted.yaml
    target: {kind: Deployment}
