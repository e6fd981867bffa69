apiVersion: v1
kind: ServiceAccount
metadata:
  name: {{ include "ldm.name" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
automountServiceAccountToken: true
