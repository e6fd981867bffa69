# The local cluster's S3 store (infra/cluster/s3-store applies it): moto in a pod of our own image behind the
# Service s3 (port 5000), its dev credentials in the Secret ldm-s3 — NOT for production. The chart reaches it as
# storage.endpoint http://s3.ldm-system:5000 (infra/cluster/values.yaml).
apiVersion: v1
kind: Secret
metadata: {name: ldm-s3}
stringData:
  AWS_ACCESS_KEY_ID: ldm-cluster
  AWS_SECRET_ACCESS_KEY: ldm-cluster-secret
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: s3, labels: {app.kubernetes.io/name: s3}}
spec:
  replicas: 1
  selector: {matchLabels: {app.kubernetes.io/name: s3}}
  template:
    metadata: {labels: {app.kubernetes.io/name: s3}}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 1000, seccompProfile: {type: RuntimeDefault}}
      automountServiceAccountToken: false
      containers:
        - name: moto
          image: localhost/ldm-s3-moto:local
          imagePullPolicy: Never
          ports: [{containerPort: 5000, name: s3}]
          # moto reads the first label of a dotted Host as a virtual-hosted bucket: s3.ldm-system:5000 would be
          # bucket "s3" (NoSuchBucket for every path-style request the operator and the units make)
          env: [{name: S3_IGNORE_SUBDOMAIN_BUCKETNAME, value: "true"}]
          readinessProbe: {tcpSocket: {port: 5000}, periodSeconds: 2}
          resources: {requests: {cpu: 50m, memory: 128Mi}, limits: {memory: 1Gi}}
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
            readOnlyRootFilesystem: true
          volumeMounts: [{name: tmp, mountPath: /tmp}]
      volumes: [{name: tmp, emptyDir: {}}]
---
apiVersion: v1
kind: Service
metadata: {name: s3}
spec:
  selector: {app.kubernetes.io/name: s3}
  ports: [{name: s3, port: 5000, targetPort: 5000}]
