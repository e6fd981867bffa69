{{- define "ldm.name" -}}{{ .Release.Name }}-operator{{- end -}}

{{- define "ldm.labels" -}}
app.kubernetes.io/name: ldm-operator
app.kubernetes.io/instance: {{ .Release.Name }}
app.kubernetes.io/part-of: ldm
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version }}
{{- end -}}

{{- define "ldm.selector" -}}
app.kubernetes.io/name: ldm-operator
app.kubernetes.io/instance: {{ .Release.Name }}
{{- end -}}
