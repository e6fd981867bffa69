#!/usr/bin/env bash
# Bring up a kind cluster with the LDM chart, a dev MinIO, and run a tiny sweep.
#   infra/up.sh            create cluster (if missing), build + load images, install, run the sweep
#   SKIP_BUILD=1 infra/up.sh   reuse images already loaded
# Needs: docker, kind, kubectl, helm. Uses KUBECONFIG's kind-ldm context.
set -euo pipefail
cd "$(dirname "$0")/.."
CLUSTER=${CLUSTER:-ldm}
TAG=${TAG:-dev}
NS=ldm-system

kind get clusters | grep -qx "$CLUSTER" || kind create cluster --config infra/kind-config.yaml --name "$CLUSTER"
kubectl config use-context "kind-$CLUSTER"

if [[ -z "${SKIP_BUILD:-}" ]]; then
  docker build -f images/operator/Dockerfile -t "ldm-operator:$TAG" .
  docker build -f images/trainer/Dockerfile -t "ldm-trainer:$TAG" .
  docker build -f images/envlib/Dockerfile --build-arg PYTHON_VERSION=3.11 \
    --build-arg PACKAGES="gymnasium[classic-control]>=1.0" -t "ldm-envlib-classic-control:$TAG" .
fi
for image in ldm-operator ldm-trainer ldm-envlib-classic-control; do
  kind load docker-image "$image:$TAG" --name "$CLUSTER"
done

kubectl create namespace "$NS" --dry-run=client -o yaml | kubectl apply -f -
kubectl apply -f infra/minio.yaml
kubectl -n "$NS" rollout status deploy/minio --timeout=180s
kubectl -n "$NS" wait --for=condition=complete job/minio-make-bucket --timeout=180s

helm upgrade --install ldm charts/ldm -n "$NS" --wait \
  --set images.operator="ldm-operator:$TAG" --set images.trainer="ldm-trainer:$TAG" \
  --set images.envlib="ldm-envlib-{library}:$TAG" --set images.pullPolicy=Never \
  --set storage.uri=s3://ldm/store --set storage.endpoint=http://minio.$NS:9000 --set storage.secretName=ldm-s3 \
  --set watchNamespace="$NS"

kubectl -n "$NS" apply -f infra/tiny-sweep.yaml
echo "waiting for the tiny sweep (kubectl -n $NS get candidatesweeps,refpolicyruns,jobs)"
kubectl -n "$NS" wait --for=jsonpath='{.status.phase}'=Succeeded candidatesweep/kind-tiny --timeout="${SWEEP_TIMEOUT:-1200s}"
kubectl -n "$NS" get candidatesweeps,refpolicyruns
