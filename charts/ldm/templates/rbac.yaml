{{- /* Least privilege: read/patch our resources, create the children, post events. Nothing is deleted by
       the operator (owner references let the garbage collector do it); Secrets are never read. */ -}}
{{- $clusterwide := eq .Values.watchNamespace "" -}}
{{- $kind := ternary "ClusterRole" "Role" $clusterwide -}}
# Kopf discovers resources and (cluster-wide) namespaces.
apiVersion: rbac.authorization.k8s.io/v1
kind: ClusterRole
metadata:
  name: {{ include "ldm.name" . }}-scanning
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
rules:
  - apiGroups: [apiextensions.k8s.io]
    resources: [customresourcedefinitions]
    verbs: [list, watch]
  - apiGroups: [""]
    resources: [namespaces]
    verbs: [list, watch]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: ClusterRoleBinding
metadata:
  name: {{ include "ldm.name" . }}-scanning
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: ClusterRole
  name: {{ include "ldm.name" . }}-scanning
subjects:
  - kind: ServiceAccount
    name: {{ include "ldm.name" . }}
    namespace: {{ .Release.Namespace }}
---
apiVersion: rbac.authorization.k8s.io/v1
kind: {{ $kind }}
metadata:
  name: {{ include "ldm.name" . }}
  {{- if not $clusterwide }}
  namespace: {{ .Values.watchNamespace }}
  {{- end }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
rules:
  - apiGroups: [ldm.dev]
    resources: [envlibraries, candidatesweeps, refpolicyruns, pretrainjobs]
    verbs: [get, list, watch, patch]
  - apiGroups: [ldm.dev]
    resources: [refpolicyruns]
    verbs: [create]
  - apiGroups: [ldm.dev]
    resources: [envlibraries/status, candidatesweeps/status, refpolicyruns/status, pretrainjobs/status]
    verbs: [get, patch]
  - apiGroups: [batch]
    resources: [jobs]
    verbs: [get, list, watch, create]
  - apiGroups: [kubeflow.org]
    resources: [pytorchjobs]
    verbs: [get, list, watch, create]
  - apiGroups: ["", events.k8s.io]
    resources: [events]
    verbs: [create, patch]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: {{ $kind }}Binding
metadata:
  name: {{ include "ldm.name" . }}
  {{- if not $clusterwide }}
  namespace: {{ .Values.watchNamespace }}
  {{- end }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: {{ $kind }}
  name: {{ include "ldm.name" . }}
subjects:
  - kind: ServiceAccount
    name: {{ include "ldm.name" . }}
    namespace: {{ .Release.Namespace }}
