# Multi-node GPU pretraining: becomes a Kubeflow PyTorchJob (Master ×1 + Worker ×1, torchrun with 8 procs each).
# Same as `ldmctl pretrain --nodes 2 --gpus 8 --dataset s3://ldm/store/datasets/all/manifest.json`.
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata:
  name: ldm-308m
spec:
  dataset: s3://ldm/store/datasets/all/manifest.json
  output: s3://ldm/store/models/ldm-308m
  preset: 308M
  steps: 100000
  nodes: 2
  gpusPerNode: 8
  storage:
    uri: s3://ldm/store
    endpoint: http://minio.ldm-system:9000
    secretName: ldm-s3
  scheduling:
    queueName: gpu-queue
    priorityClassName: training
    nodeSelector: {nvidia.com/gpu.present: "true"}
    tolerations:
      - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
