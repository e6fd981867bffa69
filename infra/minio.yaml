# A dev S3 (MinIO) for the kind cluster — NOT for production (static dev credentials).
apiVersion: v1
kind: Secret
metadata: {name: ldm-s3, namespace: ldm-system}
stringData:
  AWS_ACCESS_KEY_ID: ldm-dev
  AWS_SECRET_ACCESS_KEY: ldm-dev-secret
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: minio, namespace: ldm-system, labels: {app: minio}}
spec:
  replicas: 1
  selector: {matchLabels: {app: minio}}
  template:
    metadata: {labels: {app: minio}}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 1000, fsGroup: 1000}
      containers:
        - name: minio
          image: minio/minio:RELEASE.2024-12-18T13-15-44Z
          args: [server, /data, --console-address, ":9001"]
          env:
            - {name: MINIO_ROOT_USER, valueFrom: {secretKeyRef: {name: ldm-s3, key: AWS_ACCESS_KEY_ID}}}
            - {name: MINIO_ROOT_PASSWORD, valueFrom: {secretKeyRef: {name: ldm-s3, key: AWS_SECRET_ACCESS_KEY}}}
          ports: [{containerPort: 9000}]
          readinessProbe: {httpGet: {path: /minio/health/ready, port: 9000}}
          volumeMounts: [{name: data, mountPath: /data}]
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
      volumes: [{name: data, emptyDir: {}}]
---
apiVersion: v1
kind: Service
metadata: {name: minio, namespace: ldm-system}
spec:
  selector: {app: minio}
  ports: [{name: s3, port: 9000, targetPort: 9000}]
---
apiVersion: batch/v1
kind: Job
metadata: {name: minio-make-bucket, namespace: ldm-system}
spec:
  backoffLimit: 10
  template:
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 1000}
      containers:
        - name: mc
          image: minio/mc:RELEASE.2024-11-21T17-21-54Z
          env: [{name: HOME, value: /tmp}]
          envFrom: [{secretRef: {name: ldm-s3}}]
          command: [sh, -c, 'mc alias set dev http://minio:9000 "$AWS_ACCESS_KEY_ID" "$AWS_SECRET_ACCESS_KEY" && mc mb -p dev/ldm']
