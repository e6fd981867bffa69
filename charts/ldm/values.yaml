# Images of the operator and of the work units it launches: repository, tag (default: the chart's appVersion)
# and an optional digest (sha256:…) that pins the image.
images:
  operator:
    repository: ghcr.io/ldm-project/ldm-operator
    tag: ""
    digest: ""
  trainer:
    repository: ghcr.io/ldm-project/ldm-trainer
    tag: ""
    digest: ""
  pretrain:
    repository: ghcr.io/ldm-project/ldm-pretrain
    tag: ""
    digest: ""
  # An EnvLibrary without spec.image runs in <envlibRegistry>/ldm-envlib-<library>:<tag>, the image
  # `ldmctl library build --registry <envlibRegistry> --push` makes for it (the tag is a digest of the spec).
  # "": no registry prefix, ldm-envlib-<library>:<tag> (local images already on the nodes, e.g. `kind load`).
  envlibRegistry: ghcr.io/ldm-project
  pullPolicy: IfNotPresent
# Pull secrets of the operator pod and of every work-unit pod (each must exist in that pod's namespace).
imagePullSecrets: []

# The operator's ServiceAccount; annotate it for IRSA (eks.amazonaws.com/role-arn) or GKE Workload Identity
# (iam.gke.io/gcp-service-account) instead of a storage Secret.
serviceAccount:
  annotations: {}

# Work-unit pods (probe, trial, reference-run Jobs, TrainJobs / PyTorchJobs).
workUnits:
  # An existing ServiceAccount in each namespace the units run in (e.g. one annotated for IRSA / Workload
  # Identity); "" = the namespace's default. Units never get an API token either way.
  serviceAccountName: ""
  # activeDeadlineSeconds of every work-unit Job (pending time included); 0 = no deadline.
  deadlineSeconds: 172800
  # sizeLimit of every work-unit pod's /tmp emptyDir: a pod that fills more is evicted alone, never its node's
  # other pods under disk pressure.
  tmpSizeLimit: 10Gi
  # Work units of one sweep in flight at once when its spec.parallelism is unset (trials, then reference runs): a
  # sweep of 10,000 trials is not 10,000 pending pods at once. 0 = no cap.
  parallelism: 64

# Namespace the operator watches; empty: every namespace (ClusterRole instead of Role).
watchNamespace: ""

# S3-compatible storage used when a resource keeps the local default store. `uri` is required: on a
# cluster a local path would land on a pod's throwaway filesystem.
storage:
  uri: ""            # e.g. s3://ldm/store
  endpoint: ""       # e.g. http://minio.ldm-system:9000
  region: ""
  # Secret with AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY: given to the operator (it reads probe catalogs
  # and results) from the release namespace, and to the work units from theirs, via envFrom.
  secretName: ""

# Default container resources of the work units (a resource's spec.scheduling.resources wins).
resources:
  operator:
    requests: {cpu: 100m, memory: 256Mi}
    limits: {memory: 512Mi}
  trainer:
    requests: {cpu: "1", memory: 2Gi, ephemeral-storage: 1Gi}
    limits: {memory: 4Gi}
  envlib:
    requests: {cpu: 500m, memory: 1Gi}
    limits: {memory: 2Gi}
  pretrain:
    requests: {cpu: "8", memory: 64Gi}

# Kueue LocalQueue set as kueue.x-k8s.io/queue-name on every child (a resource's scheduling.queueName wins).
kueue:
  queueName: ""

# Distributed training of PretrainJobs: trainjob (Kubeflow Trainer v2's TrainJob on the torch-distributed
# ClusterTrainingRuntime), pytorchjob (the legacy training operator's kubeflow.org/v1 PyTorchJob), or "": the
# operator picks from the APIs the cluster serves (TrainJob when both or neither are). Its choice is in each
# PretrainJob's status.backend.
# The training pods (PretrainJob): a memory-backed /dev/shm of at most shmSizeLimit (it counts as the pod's
# memory), and the node-local shard cache (spec.cacheGB of it) in `cacheVolume` — a volume source such as a
# generic ephemeral volume of a local-SSD StorageClass, or a persistentVolumeClaim; empty: an emptyDir with a
# sizeLimit of the cache's size, whose disk the pod requests as ephemeral-storage.
pretrain:
  backend: ""
  shmSizeLimit: 16Gi
  cacheVolume: {}
  # activeDeadlineSeconds of each training-job attempt (pending time included); 0 = no deadline. A pod evicted
  # or preempted (condition DisruptionTarget) fails the attempt but does not use up one of operator.maxRetries.
  deadlineSeconds: 0

operator:
  # The operator is event-driven; this is how often it re-reads a Running PretrainJob's progress from storage
  # (a write to storage sends no event), and the timer of the LDM_OPERATOR_MODE=poll baseline.
  reconcileIntervalSeconds: 10
  maxRetries: 2
  retryBackoffSeconds: 30
  # Timeout of every Kubernetes API call (a stalled connection must not pin a worker thread).
  apiTimeoutSeconds: 30
  # The env-server sidecar serves its protocol on the pod's loopback only (the trainer is in the same pod); the
  # kubelet probes its health port on the pod address, which accepts and closes connections, speaking nothing.
  envServerPort: 5555
  envServerHealthPort: 5556
  envReadOnlyRootFilesystem: true
  # uid of the operator and the work units; null leaves it to the image / the platform (OpenShift assigns
  # one per namespace). Pods run as non-root either way.
  runAsUser: 1000
  verbose: false
  nodeSelector: {}
  tolerations: []
  priorityClassName: ""

# A default-deny ingress NetworkPolicy for the work-unit pods (templates/networkpolicy.yaml) in each namespace of
# `namespaces` (empty: watchNamespace, else the release namespace); the ranks of a distributed training job accept
# connections from each other only. It takes effect where the CNI enforces NetworkPolicy.
networkPolicy:
  enabled: true
  namespaces: []

# Kubeflow's training-operator v1 injects an `init-pytorch` container without a securityContext into every
# PyTorchJob Worker pod, which a namespace enforcing `restricted` refuses. With `enabled`, the chart ships a
# restricted-clean template of it as a ConfigMap in the training operator's namespace; mount it into the training
# operator and start it with --pytorch-init-container-template-file=<mount>/initContainer.yaml (docs/kubernetes.md).
trainingOperatorV1:
  restrictedInitContainer:
    enabled: false
    namespace: kubeflow
    configMapName: pytorch-init-container-restricted

# `helm uninstall` first stops the operator, then releases its finalizer from every LDM resource (a pre-delete
# hook), so that resources deleted later are not stuck Terminating without an operator.
uninstallHook:
  enabled: true
