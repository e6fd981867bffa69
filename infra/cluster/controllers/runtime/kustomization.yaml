# The torch-distributed ClusterTrainingRuntime of Kubeflow Trainer v2 (upstream's, from the module: module/ →
# the trainer module's directory, linked by infra/cluster/controllers/install), made fit for LDM's PretrainJobs
# (ldm_core.kube.manifests.trainjob). A TrainJob sets only the trainer's image, command, args, env, resources and
# volumes: what else the pods need comes from here —
# - whole-job failures, as the PyTorchJob backend has them: a node's pod never restarts alone (restartPolicy
#   Never, backoffLimit 0: a lone restarted rank would wait for peers that are gone); the job set fails, the LDM
#   operator starts the next attempt, which resumes from the last checkpoint; a pod lost to a disruption
#   (DisruptionTarget: preemption, drain) does not fail the job (podFailurePolicy);
# - pods the `restricted` Pod Security Standard admits, with no API token and no service links.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - module/manifests/base/runtimes/torch_distributed.yaml
patches:
  - target: {kind: ClusterTrainingRuntime, name: torch-distributed}
    patch: |-
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/backoffLimit
        value: 0
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/podFailurePolicy
        value: {rules: [{action: Ignore, onPodConditions: [{type: DisruptionTarget, status: "True"}]}]}
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/template/spec/restartPolicy
        value: Never
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/template/spec/automountServiceAccountToken
        value: false
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/template/spec/enableServiceLinks
        value: false
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/template/spec/securityContext
        value: {runAsNonRoot: true, seccompProfile: {type: RuntimeDefault}}
      - op: add
        path: /spec/template/spec/replicatedJobs/0/template/spec/template/spec/containers/0/securityContext
        value: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
