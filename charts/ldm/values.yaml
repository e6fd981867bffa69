# Images of the operator and of the work units it launches.
images:
  operator: ghcr.io/ldm-project/ldm-operator:0.1.0
  trainer: ghcr.io/ldm-project/ldm-trainer:0.1.0
  pretrain: ghcr.io/ldm-project/ldm-pretrain:0.1.0
  # `{library}` is replaced by the EnvLibrary's name when it names no image of its own.
  envlib: "ghcr.io/ldm-project/ldm-envlib-{library}:0.1.0"
  pullPolicy: IfNotPresent
imagePullSecrets: []

# Namespace the operator watches; empty: every namespace (ClusterRole instead of Role).
watchNamespace: ""

# S3-compatible storage used when a resource keeps the local default store.
storage:
  uri: ""            # e.g. s3://ldm/store
  endpoint: ""       # e.g. http://minio.ldm-system:9000
  region: ""
  # Secret with AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, mounted into work units via envFrom.
  secretName: ""

# Default container resources of the work units (a resource's spec.scheduling.resources wins).
resources:
  operator:
    requests: {cpu: 100m, memory: 256Mi}
    limits: {memory: 512Mi}
  trainer:
    requests: {cpu: "1", memory: 2Gi}
    limits: {memory: 4Gi}
  envlib:
    requests: {cpu: 500m, memory: 1Gi}
    limits: {memory: 2Gi}
  pretrain:
    requests: {cpu: "8", memory: 64Gi}

# Kueue LocalQueue set as kueue.x-k8s.io/queue-name on every child (a resource's scheduling.queueName wins).
kueue:
  queueName: ""

operator:
  reconcileIntervalSeconds: 10
  maxRetries: 2
  retryBackoffSeconds: 30
  envServerPort: 5555
  envReadOnlyRootFilesystem: true
  runAsUser: 1000
  verbose: false
  nodeSelector: {}
  tolerations: []
  priorityClassName: ""
