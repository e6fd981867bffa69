apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "ldm.name" . }}
  namespace: {{ .Release.Namespace }}
  labels:
    {{- include "ldm.labels" . | nindent 4 }}
spec:
  replicas: 1  # Kopf runs standalone: exactly one operator at a time
  strategy:
    type: Recreate
  selector:
    matchLabels:
      {{- include "ldm.selector" . | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "ldm.labels" . | nindent 8 }}
    spec:
      serviceAccountName: {{ include "ldm.name" . }}
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- range . }}
        - name: {{ . }}
        {{- end }}
      {{- end }}
      securityContext:
        runAsNonRoot: true
        {{- with .Values.operator.runAsUser }}
        runAsUser: {{ . }}
        {{- end }}
        seccompProfile: {type: RuntimeDefault}
      {{- with .Values.operator.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.operator.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.operator.priorityClassName }}
      priorityClassName: {{ . }}
      {{- end }}
      containers:
        - name: operator
          image: {{ include "ldm.image" (dict "image" .Values.images.operator "root" .) | quote }}
          imagePullPolicy: {{ .Values.images.pullPolicy | default "IfNotPresent" }}
          command: [python, -m, ldm_operator]
          {{- with .Values.storage.secretName }}
          # The operator itself reads the store (probe catalogs, trial results): same credentials as the units.
          envFrom:
            - secretRef: {name: {{ . }}}
          {{- end }}
          env:
            - {name: LDM_NAMESPACE, value: {{ .Values.watchNamespace | quote }}}
            - {name: LDM_LIVENESS, value: "http://0.0.0.0:8080/healthz"}
            - {name: LDM_VERBOSE, value: {{ ternary "1" "0" .Values.operator.verbose | quote }}}
            - {name: LDM_OPERATOR_INTERVAL, value: {{ .Values.operator.reconcileIntervalSeconds | quote }}}
            - {name: LDM_API_TIMEOUT_S, value: {{ .Values.operator.apiTimeoutSeconds | quote }}}
            - {name: LDM_TRAINER_IMAGE, value: {{ include "ldm.image" (dict "image" .Values.images.trainer "root" .) | quote }}}
            - {name: LDM_PRETRAIN_IMAGE, value: {{ include "ldm.image" (dict "image" .Values.images.pretrain "root" .) | quote }}}
            - {name: LDM_ENVLIB_REGISTRY, value: {{ .Values.images.envlibRegistry | quote }}}
            - {name: LDM_IMAGE_PULL_POLICY, value: {{ .Values.images.pullPolicy | default "IfNotPresent" | quote }}}
            - {name: LDM_IMAGE_PULL_SECRETS, value: {{ .Values.imagePullSecrets | default list | toJson | quote }}}
            - {name: LDM_SERVICE_ACCOUNT_NAME, value: {{ .Values.workUnits.serviceAccountName | quote }}}
            - {name: LDM_UNIT_DEADLINE_S, value: {{ .Values.workUnits.deadlineSeconds | quote }}}
            - {name: LDM_DEFAULT_PARALLELISM, value: {{ .Values.workUnits.parallelism | quote }}}
            - {name: LDM_STORAGE_URI, value: {{ required "storage.uri is required (e.g. s3://ldm/store)" .Values.storage.uri | quote }}}
            - {name: LDM_S3_ENDPOINT, value: {{ .Values.storage.endpoint | quote }}}
            - {name: LDM_S3_REGION, value: {{ .Values.storage.region | quote }}}
            - {name: LDM_S3_SECRET, value: {{ .Values.storage.secretName | quote }}}
            {{- with .Values.storage.endpoint }}
            - {name: AWS_ENDPOINT_URL, value: {{ . | quote }}}
            {{- end }}
            {{- with .Values.storage.region }}
            - {name: AWS_DEFAULT_REGION, value: {{ . | quote }}}
            {{- end }}
            - {name: LDM_QUEUE_NAME, value: {{ .Values.kueue.queueName | quote }}}
            - {name: LDM_PRETRAIN_BACKEND, value: {{ .Values.pretrain.backend | quote }}}
            - {name: LDM_ENV_SERVER_PORT, value: {{ .Values.operator.envServerPort | quote }}}
            - {name: LDM_ENV_SERVER_HEALTH_PORT, value: {{ .Values.operator.envServerHealthPort | quote }}}
            - {name: LDM_ENV_READ_ONLY_ROOT, value: {{ .Values.operator.envReadOnlyRootFilesystem | quote }}}
            - {name: LDM_MAX_RETRIES, value: {{ .Values.operator.maxRetries | quote }}}
            - {name: LDM_RETRY_BACKOFF_S, value: {{ .Values.operator.retryBackoffSeconds | quote }}}
            {{- with .Values.operator.runAsUser }}
            - {name: LDM_RUN_AS_USER, value: {{ . | quote }}}
            {{- end }}
            - {name: LDM_TRAINER_RESOURCES, value: {{ .Values.resources.trainer | toJson | quote }}}
            - {name: LDM_ENVLIB_RESOURCES, value: {{ .Values.resources.envlib | toJson | quote }}}
            - {name: LDM_PRETRAIN_RESOURCES, value: {{ .Values.resources.pretrain | toJson | quote }}}
            - {name: LDM_TMP_SIZE_LIMIT, value: {{ .Values.workUnits.tmpSizeLimit | quote }}}
            - {name: LDM_SHM_SIZE_LIMIT, value: {{ .Values.pretrain.shmSizeLimit | quote }}}
            - {name: LDM_PRETRAIN_CACHE_VOLUME, value: {{ .Values.pretrain.cacheVolume | toJson | quote }}}
            - {name: LDM_PRETRAIN_DEADLINE_S, value: {{ .Values.pretrain.deadlineSeconds | quote }}}
            - {name: HOME, value: /tmp}
          ports:
            - {name: health, containerPort: 8080, protocol: TCP}
          livenessProbe:
            httpGet: {path: /healthz, port: health}
            initialDelaySeconds: 10
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            {{- toYaml .Values.resources.operator | nindent 12 }}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {}
