#!/usr/bin/env bash
# Make podman work on a Debian CI host (as root): the packages, and the two settings this kind of host needs.
#   runc:    crun fails on hybrid cgroups here;
#   ulimits: podman asks for more open files / processes than the hard limits here, and containers fail to start.
# Idempotent; prints what it did. Used by .ci/run before the container tier.
set -euo pipefail
# catatonit: the pause process of `podman pod create` (a Recommends of podman, so --no-install-recommends leaves it out).
packages=(podman runc debootstrap catatonit fuse-overlayfs slirp4netns uidmap)
missing=()
for package in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q 'install ok installed' || missing+=("$package")
done
if [[ ${#missing[@]} -gt 0 ]]; then
  apt-get update -q
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null
  echo "podman-setup: installed ${missing[*]}"
fi
conf=/etc/containers/containers.conf
if ! grep -q '^runtime = "runc"' "$conf" 2>/dev/null; then
  mkdir -p /etc/containers
  cat > "$conf" <<'CONF'
# Written by .ci/podman-setup.sh
[containers]
default_ulimits = ["nofile=16384:16384", "nproc=16384:16384"]

[engine]
runtime = "runc"
CONF
  echo "podman-setup: wrote $conf"
fi
podman info --format '{{.Host.OCIRuntime.Name}} {{.Store.GraphDriverName}}' | sed 's/^/podman-setup: runtime, storage: /'
