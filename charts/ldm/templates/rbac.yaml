{{- /* Least privilege: exactly the verbs the operator's code uses (tests/integration/test_helm_chart.py keeps
       this list and the code in step). Nothing is deleted by the operator (owner references let the garbage
       collector do it); Secrets are never read. */ -}}
{{- $clusterwide := eq .Values.watchNamespace "" -}}
{{- $kind := ternary "ClusterRole" "Role" $clusterwide -}}
# Kopf discovers resources (CRDs) and, cluster-wide, namespaces.
apiVersion: rbac.authorization.k8s.io/v1
kind: ClusterRole
metadata:
  name: {{ include "ldm.clusterName" . }}-scanning
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
rules:
  - apiGroups: [apiextensions.k8s.io]
    resources: [customresourcedefinitions]
    verbs: [list, watch]
  {{- if $clusterwide }}
  - apiGroups: [""]
    resources: [namespaces]
    verbs: [list, watch]
  {{- end }}
---
apiVersion: rbac.authorization.k8s.io/v1
kind: ClusterRoleBinding
metadata:
  name: {{ include "ldm.clusterName" . }}-scanning
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: ClusterRole
  name: {{ include "ldm.clusterName" . }}-scanning
subjects:
  - kind: ServiceAccount
    name: {{ include "ldm.name" . }}
    namespace: {{ .Release.Namespace }}
---
apiVersion: rbac.authorization.k8s.io/v1
kind: {{ $kind }}
metadata:
  name: {{ if $clusterwide }}{{ include "ldm.clusterName" . }}{{ else }}{{ include "ldm.name" . }}{{ end }}
  {{- if not $clusterwide }}
  namespace: {{ .Values.watchNamespace }}
  {{- end }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
rules:
  # Kopf: watch our resources, patch their finalizers and progress annotations, and their status.
  - apiGroups: [ldm.dev]
    resources: [envlibraries, candidatesweeps, refpolicyruns, pretrainjobs]
    verbs: [list, watch, patch]
  - apiGroups: [ldm.dev]
    resources: [envlibraries/status, candidatesweeps/status, refpolicyruns/status, pretrainjobs/status]
    verbs: [patch]
  # A sweep reads the EnvLibrary it names, creates its RefPolicyRuns (and reads one back on a conflict).
  - apiGroups: [ldm.dev]
    resources: [envlibraries, refpolicyruns]
    verbs: [get]
  - apiGroups: [ldm.dev]
    resources: [refpolicyruns]
    verbs: [create]
  # Children carry ownerReferences with blockOwnerDeletion: true; where the OwnerReferencesPermissionEnforcement
  # admission plugin is on (OpenShift, many hardened clusters) that needs `update` on the owner's finalizers.
  - apiGroups: [ldm.dev]
    resources: [envlibraries/finalizers, candidatesweeps/finalizers, refpolicyruns/finalizers, pretrainjobs/finalizers]
    verbs: [update]
  # Children: watched (Kopf lists once, then streams; label selector ldm.dev/owner-uid), created, read back on
  # a conflict, and patched only to give a child made by an older operator its ldm.dev/owner-uid label.
  - apiGroups: [batch]
    resources: [jobs]
    verbs: [get, list, watch, create, patch]
  - apiGroups: [trainer.kubeflow.org]
    resources: [trainjobs]
    verbs: [get, list, watch, create, patch]
  - apiGroups: [kubeflow.org]
    resources: [pytorchjobs]
    verbs: [get, list, watch, create, patch]
  # Why a unit is stuck (ImagePullBackOff, Unschedulable): the waiting reason of its pods, into the status.
  - apiGroups: [""]
    resources: [pods]
    verbs: [list]
  - apiGroups: [""]
    resources: [events]
    verbs: [create]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: {{ $kind }}Binding
metadata:
  name: {{ if $clusterwide }}{{ include "ldm.clusterName" . }}{{ else }}{{ include "ldm.name" . }}{{ end }}
  {{- if not $clusterwide }}
  namespace: {{ .Values.watchNamespace }}
  {{- end }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: {{ $kind }}
  name: {{ if $clusterwide }}{{ include "ldm.clusterName" . }}{{ else }}{{ include "ldm.name" . }}{{ end }}
subjects:
  - kind: ServiceAccount
    name: {{ include "ldm.name" . }}
    namespace: {{ .Release.Namespace }}
