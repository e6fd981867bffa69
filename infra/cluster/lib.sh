# Settings shared by infra/cluster/up and infra/cluster/down (sourced, not run).
# LDM_CLUSTER_STATE overrides the state directory (certificates, etcd data, the kubelet's root, logs);
# LDM_CLUSTER_CACHE the cache (the programs infra/cluster/build makes, containerd's root: the images loaded).
state=${LDM_CLUSTER_STATE:-/var/lib/ldm-cluster}
cache=${LDM_CLUSTER_CACHE:-/var/cache/ldm-cluster}
containerd_root=$cache/containerd
run=/run/ldm-cluster
pki=$state/pki
logs=$state/logs
kubeconfig=$state/kubeconfig
node=ldm-node
pod_cidr=10.244.0.0/16
node_pod_cidr=10.244.0.0/24
service_cidr=10.96.0.0/16
apiserver_service_ip=10.96.0.1
dns_ip=10.96.0.10
bridge=ldm-cni0
containerd_sock=$run/containerd/containerd.sock
pause_image=ldm.local/pause:local
# Programs in start order; down stops them in reverse.
components=(etcd kube-apiserver kube-controller-manager kube-scheduler containerd kubelet kube-proxy coredns)

stop_component() {  # stop_component NAME: TERM, then KILL after 10 s, the process this cluster started
  local pidfile=$run/$1.pid pid
  [[ -f $pidfile ]] || return 0
  pid=$(cat "$pidfile")
  if kill -0 "$pid" 2>/dev/null; then
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$pid" 2>/dev/null || true
  fi
  rm -f "$pidfile"
}
