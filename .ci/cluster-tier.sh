#!/usr/bin/env bash
# CI's cluster tier (called by .ci/run after the container tier, in its venv, as root): the local single-node
# Kubernetes of infra/cluster built (cached in /var/cache/ldm-cluster) and brought up, `pytest -m cluster` on it
# (LDM_CLUSTER_REQUIRED=1: no cluster is a failure, not a skip), then torn down. Prints what each part cost.
set -euo pipefail
cd "$(dirname "$0")/.."
t=$SECONDS
missing=()
for tool in runc iptables conntrack openssl curl; do command -v "$tool" >/dev/null || missing+=("$tool"); done
if ((${#missing[@]})); then
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends runc iptables conntrack openssl curl >/dev/null
fi
infra/cluster/build >/dev/null
echo "CI: cluster build (cache /var/cache/ldm-cluster) took $((SECONDS - t)) s"
t=$SECONDS
trap 'infra/cluster/down' EXIT
infra/cluster/up >/dev/null
echo "CI: cluster up took $((SECONDS - t)) s"
t=$SECONDS
rc=0
# test_helm_lifecycle.py runs last (tests/cluster/conftest.py): it uninstalls the release the others share
LDM_CLUSTER_REQUIRED=1 python -m pytest -m cluster tests/cluster/test_local_cluster.py tests/cluster/test_env_isolation.py \
  tests/cluster/test_restricted_pods.py tests/cluster/test_operator_lifecycle.py tests/cluster/test_node_failures.py \
  tests/cluster/test_pipeline.py tests/cluster/test_helm_lifecycle.py || rc=$?
echo "CI: cluster tests took $((SECONDS - t)) s"
exit "$rc"
