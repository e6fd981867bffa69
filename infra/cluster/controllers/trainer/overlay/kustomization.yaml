# Kubeflow Trainer v2's controller manager from its module's own manifests (module/ → the module's directory,
# linked by infra/cluster/controllers/install): upstream's overlays/manager without its third-party JobSet (a
# release-site URL; JobSet comes from its module, ../../jobset), with the image built here and a restricted pod.
# The webhook's certificate is the controller's own (it fills the Secret below and the webhook configurations).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: kubeflow-system
resources:
  - namespace.yaml
  - module/manifests/base/crds
  - module/manifests/base/manager
  - module/manifests/base/rbac
  - module/manifests/base/webhook
images:
  - name: ghcr.io/kubeflow/trainer/trainer-controller-manager
    newName: ldm.local/trainer
    newTag: v2.0.0
secretGenerator:
  - name: kubeflow-trainer-webhook-cert
    options: {disableNameSuffixHash: true}
patches:
  - path: ../../restricted.yaml
    target: {kind: Deployment}
