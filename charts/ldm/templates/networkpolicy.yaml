{{- /* Default-deny ingress for the work-unit pods the operator creates (label app.kubernetes.io/managed-by:
       ldm-operator), in each namespace the units run in. A unit's env server listens on its pod's loopback only
       (its trainer is in the same pod); this closes every other port (the env server's health port among them) to
       other pods too, where the CNI enforces NetworkPolicy. The ranks of a distributed training job (label
       ldm.dev/distributed: "true") accept connections from each other only (torchrun's rendezvous and NCCL).
       Egress stays open: units reach the store, DNS and image registries. The kubelet's probes are not affected. */ -}}
{{- if .Values.networkPolicy.enabled }}
{{- $namespaces := .Values.networkPolicy.namespaces | default (list (.Values.watchNamespace | default .Release.Namespace)) }}
{{- range $namespaces }}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "ldm.name" $ | trunc 52 | trimSuffix "-" }}-work-units
  namespace: {{ . }}
  labels:
    {{- include "ldm.labels" $ | nindent 4 }}
spec:
  podSelector:
    matchExpressions:
      - {key: app.kubernetes.io/managed-by, operator: In, values: [ldm-operator]}
      - {key: ldm.dev/distributed, operator: DoesNotExist}
  policyTypes: [Ingress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "ldm.name" $ | trunc 54 | trimSuffix "-" }}-training
  namespace: {{ . }}
  labels:
    {{- include "ldm.labels" $ | nindent 4 }}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/managed-by: ldm-operator, ldm.dev/distributed: "true"}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/managed-by: ldm-operator, ldm.dev/distributed: "true"}
{{- end }}
{{- end }}
