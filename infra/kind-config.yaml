# A local cluster for the LDM operator: one control plane, two CPU workers.
kind: Cluster
apiVersion: kind.x-k8s.io/v1alpha4
name: ldm
nodes:
  - role: control-plane
  - role: worker
  - role: worker
