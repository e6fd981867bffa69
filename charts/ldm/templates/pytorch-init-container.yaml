{{- /* For clusters on Kubeflow's training-operator v1 (PyTorchJob): a restricted-clean template of the init container
       it injects into Worker pods. The training operator reads it when started with
       --pytorch-init-container-template-file=<this ConfigMap mounted>/initContainer.yaml (docs/kubernetes.md). */ -}}
{{- if .Values.trainingOperatorV1.restrictedInitContainer.enabled }}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ .Values.trainingOperatorV1.restrictedInitContainer.configMapName }}
  namespace: {{ .Values.trainingOperatorV1.restrictedInitContainer.namespace }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
data:
  initContainer.yaml: |
    {{- .Files.Get "files/pytorch-init-container.yaml" | nindent 4 }}
{{- end }}
