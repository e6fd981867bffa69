# charts/ldm on the local cluster (infra/cluster): the images built here (images/build.sh, `ldmctl library build
# --registry ldm.local`) and loaded onto the node (infra/cluster/load-images), never pulled; the S3 store of
# infra/cluster/s3-store; requests small enough for a 2-CPU node; short operator timers.
#   helm install ldm charts/ldm -n ldm-system -f infra/cluster/values.yaml
images:
  operator: {repository: localhost/ldm-operator, tag: dev}
  trainer: {repository: localhost/ldm-trainer, tag: dev}
  pretrain: {repository: localhost/ldm-pretrain, tag: dev}
  envlibRegistry: ldm.local
  pullPolicy: Never
storage:
  uri: s3://ldm/store
  endpoint: http://s3.ldm-system:5000
  secretName: ldm-s3
resources:
  trainer: {requests: {cpu: 100m, memory: 256Mi}, limits: {memory: 4Gi}}
  envlib: {requests: {cpu: 50m, memory: 128Mi}, limits: {memory: 2Gi}}
  pretrain: {requests: {cpu: 100m, memory: 512Mi}}
operator:
  reconcileIntervalSeconds: 2
  retryBackoffSeconds: 2
