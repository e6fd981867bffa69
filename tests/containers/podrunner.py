"""A test-side kubelet: runs a Kubernetes pod spec (from a Job the operator renders) as a podman pod.

It applies the rules of the kubelet that our manifests rely on, and refuses what it does not implement
rather than ignoring it:

- the pod's containers share one network namespace (a podman pod) with its own IP on the podman bridge;
- init containers run in order; a native sidecar (`restartPolicy: Always`, KEP-753, Kubernetes ≥ 1.29) is
  started and the next container waits until its startup probe succeeds; sidecars are stopped after every
  main container has exited;
- probes are run the way the kubelet runs them: from the node (this host), against the **pod IP** — never
  127.0.0.1 inside the pod (a server bound to loopback fails its tcpSocket probe, as on a real node);
- `command` replaces the image's ENTRYPOINT and `args` its CMD; `$(VAR)` in either expands from the
  container's env; `env` (value, secretKeyRef, fieldRef) and `envFrom` Secrets;
- securityContext: runAsUser/runAsGroup, runAsNonRoot (refused when the image would run as uid 0, as the
  kubelet does), readOnlyRootFilesystem (no tmpfs added behind the pod's back), allowPrivilegeEscalation,
  capabilities; emptyDir volumes (world-writable, as the kubelet makes them), Secret volumes.

Not modelled: resource limits (no cgroup limits are set), image pulls (pullPolicy is honoured as "local
images only"), restarts of failed sidecars.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

PODMAN_NETWORK = "podman"


class PodSpecError(ValueError):
    """The pod spec asks for something the kubelet would refuse (or this runner does not implement)."""


@dataclass
class PodResult:
    """What the kubelet would report: phase, each container's exit code, logs, a reason on failure."""

    phase: str
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    logs: dict[str, str] = field(default_factory=dict)
    reason: str = ""
    pod_ip: str = ""

    @property
    def succeeded(self) -> bool:
        """Whether the pod completed successfully (every main container exited 0)."""
        return self.phase == "Succeeded"


def podman(*args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run podman; with `check`, raise with its stderr when it fails."""
    result = subprocess.run(["podman", *args], capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"podman {' '.join(args)[:300]} failed ({result.returncode}): {result.stderr[-3000:]}")
    return result


def bridge_gateway() -> str:
    """The host's address on podman's bridge network: how a pod reaches a server the test runs on the host."""
    out = podman("network", "inspect", PODMAN_NETWORK, "--format", "{{range .Subnets}}{{.Gateway}}{{end}}").stdout
    return out.strip() or "10.88.0.1"


def _expand(text: str, env: dict[str, str]) -> str:
    """The kubelet's `$(VAR)` expansion in command/args (`$$(VAR)` escapes; unknown references stay)."""
    return re.sub(
        r"\$\$|\$\(([A-Za-z_][A-Za-z0-9_.-]*)\)",
        lambda m: "$" if m.group(0) == "$$" else env.get(m.group(1), m.group(0)),
        text,
    )


class PodRunner:
    """Runs pod specs as podman pods; `secrets` holds the namespace's Secrets (name → {key: value})."""

    def __init__(
        self,
        secrets: dict[str, dict[str, str]] | None = None,
        namespace: str = "default",
        log: Callable[[str], None] = lambda _: None,
    ) -> None:
        self.secrets = secrets or {}
        self.namespace = namespace
        self.log = log

    # --- translation of one container -------------------------------------------------------------------
    def _secret(self, name: str, key: str | None = None) -> Any:
        if name not in self.secrets:
            raise PodSpecError(f"CreateContainerConfigError: secret {name!r} not found")
        data = self.secrets[name]
        if key is None:
            return data
        if key not in data:
            raise PodSpecError(f"CreateContainerConfigError: couldn't find key {key} in Secret {name}")
        return data[key]

    def _env(self, container: dict[str, Any], pod_name: str, pod_ip: str) -> dict[str, str]:
        env: dict[str, str] = {}
        for source in container.get("envFrom", []):
            if "secretRef" in source:
                prefix = source.get("prefix", "")
                env.update({prefix + k: v for k, v in self._secret(source["secretRef"]["name"]).items()})
            else:
                raise PodSpecError(f"envFrom {source} is not implemented by the test kubelet")
        fields = {"metadata.name": pod_name, "metadata.namespace": self.namespace, "status.podIP": pod_ip}
        for var in container.get("env", []):
            if "value" in var:
                env[var["name"]] = _expand(str(var["value"]), env)
            elif "secretKeyRef" in var.get("valueFrom", {}):
                ref = var["valueFrom"]["secretKeyRef"]
                env[var["name"]] = self._secret(ref["name"], ref["key"])
            elif "fieldRef" in var.get("valueFrom", {}):
                path = var["valueFrom"]["fieldRef"]["fieldPath"]
                if path not in fields:
                    raise PodSpecError(f"env {var['name']}: fieldRef {path} is not implemented by the test kubelet")
                env[var["name"]] = fields[path]
            else:
                env[var["name"]] = ""
        return env

    @staticmethod
    def _image_user(image: str) -> str:
        return podman("image", "inspect", image, "--format", "{{.Config.User}}").stdout.strip()

    def _security_args(self, container: dict[str, Any], pod_security: dict[str, Any]) -> list[str]:
        sc = {**pod_security, **container.get("securityContext", {})}
        args: list[str] = []
        user = sc.get("runAsUser")
        group = sc.get("runAsGroup")
        if user is not None:
            args += ["--user", f"{user}:{group}" if group is not None else str(user)]
        if sc.get("runAsNonRoot"):
            effective = str(user) if user is not None else self._image_user(container["image"]).split(":")[0]
            if effective in ("", "0", "root"):
                raise PodSpecError(
                    f"container {container['name']}: CreateContainerConfigError: container has "
                    "runAsNonRoot and image will run as root"
                )
            if not effective.isdigit():
                raise PodSpecError(
                    f"container {container['name']}: CreateContainerConfigError: container has "
                    f"runAsNonRoot and image has non-numeric user ({effective}), cannot verify "
                    "user is non-root"
                )
        if sc.get("readOnlyRootFilesystem"):
            args += ["--read-only", "--read-only-tmpfs=false"]
        if sc.get("allowPrivilegeEscalation") is False:
            args += ["--security-opt", "no-new-privileges"]
        caps = sc.get("capabilities", {})
        args += [f"--cap-drop={c}" for c in caps.get("drop", [])] + [f"--cap-add={c}" for c in caps.get("add", [])]
        if pod_security.get("fsGroup") is not None:
            args += ["--group-add", str(pod_security["fsGroup"])]
        return args

    def _run_args(
        self, pod: str, container: dict[str, Any], spec: dict[str, Any], volumes: dict[str, str], pod_ip: str
    ) -> list[str]:
        if container.get("imagePullPolicy", "IfNotPresent") == "Always":
            raise PodSpecError(f"container {container['name']}: imagePullPolicy Always needs a registry")
        env = self._env(container, pod, pod_ip)
        args = [
            "run",
            "-d",
            "--pod",
            pod,
            "--name",
            f"{pod}-{container['name']}",
            "--pull",
            "never",
            "--init=false",
            *self._security_args(container, spec.get("securityContext", {})),
        ]
        for key, value in env.items():
            args += ["--env", f"{key}={value}"]
        if container.get("workingDir"):
            args += ["--workdir", container["workingDir"]]
        for mount in container.get("volumeMounts", []):
            if mount["name"] not in volumes:
                raise PodSpecError(f"container {container['name']}: volume {mount['name']!r} is not in the pod")
            ro = ":ro" if mount.get("readOnly") else ""
            args += ["-v", f"{volumes[mount['name']]}:{mount['mountPath']}{ro}"]
        command = [_expand(c, env) for c in container.get("command", [])]
        cmd_args = [_expand(a, env) for a in container.get("args", [])]
        if command:
            args += ["--entrypoint", json.dumps(command)]  # also drops the image's CMD, as `command` does
        return args + [container["image"], *cmd_args]

    # --- probes (the kubelet's, from the node against the pod IP) ------------------------------------------
    @staticmethod
    def _probe_once(probe: dict[str, Any], pod_ip: str, container_name: str, pod: str) -> bool:
        timeout = float(probe.get("timeoutSeconds", 1))
        if "tcpSocket" in probe:
            try:
                with socket.create_connection((pod_ip, int(probe["tcpSocket"]["port"])), timeout=timeout):
                    return True
            except OSError:
                return False
        if "httpGet" in probe:
            get = probe["httpGet"]
            url = f"{get.get('scheme', 'HTTP').lower()}://{pod_ip}:{get['port']}{get.get('path', '/')}"
            try:
                with urllib.request.urlopen(url, timeout=timeout) as resp:
                    return 200 <= resp.status < 400
            except OSError:
                return False
        if "exec" in probe:
            result = subprocess.run(
                ["podman", "exec", f"{pod}-{container_name}", *probe["exec"]["command"]],
                capture_output=True,
                timeout=timeout + 10,
            )
            return result.returncode == 0
        raise PodSpecError(f"probe {probe} is not implemented by the test kubelet")

    def _wait_started(self, pod: str, container: dict[str, Any], pod_ip: str) -> str:
        """'' once the startup probe succeeds (or at once without one); else why the container never started."""
        probe = container.get("startupProbe")
        if not probe:
            return ""
        time.sleep(float(probe.get("initialDelaySeconds", 0)))
        period = float(probe.get("periodSeconds", 10))
        for _ in range(int(probe.get("failureThreshold", 3))):
            if self._probe_once(probe, pod_ip, container["name"], pod):
                return ""
            if self._state(f"{pod}-{container['name']}") == "exited":
                return f"container {container['name']} exited before its startup probe succeeded"
            time.sleep(period)
        return (
            f"container {container['name']}: startup probe failed {probe.get('failureThreshold', 3)} times "
            f"against the pod IP {pod_ip}"
        )

    @staticmethod
    def _state(name: str) -> str:
        return podman("inspect", name, "--format", "{{.State.Status}}", check=False).stdout.strip()

    @staticmethod
    def _exit_code(name: str) -> int | None:
        out = podman("inspect", name, "--format", "{{.State.ExitCode}}", check=False).stdout.strip()
        return int(out) if out.lstrip("-").isdigit() else None

    # --- the pod ------------------------------------------------------------------------------------------
    def _volumes(self, spec: dict[str, Any], root: str) -> dict[str, str]:
        volumes: dict[str, str] = {}
        for volume in spec.get("volumes", []):
            path = os.path.join(root, volume["name"])
            os.makedirs(path)
            if "emptyDir" in volume:
                os.chmod(path, 0o1777)  # the kubelet makes emptyDirs world-writable
            elif "secret" in volume:
                for key, value in self._secret(volume["secret"]["secretName"]).items():
                    with open(os.path.join(path, key), "w") as f:
                        f.write(value)
                    os.chmod(os.path.join(path, key), 0o444)
                os.chmod(path, 0o755)
            else:
                raise PodSpecError(f"volume {volume['name']}: only emptyDir and secret volumes are implemented")
            volumes[volume["name"]] = path
        return volumes

    def _start(
        self, spec: dict[str, Any], pod: str, root: str, result: PodResult, started: list[str], timeout: float
    ) -> list[str]:
        """Create the pod, run its init containers and sidecars, start its containers; the sidecars' names.

        On a failure before the main containers start, `result` says why (phase Failed)."""
        volumes = self._volumes(spec, root)
        podman("pod", "create", "--name", pod, "--network", PODMAN_NETWORK)
        podman("pod", "start", pod)
        infra = podman("pod", "inspect", pod, "--format", "{{.InfraContainerID}}").stdout.strip()
        result.pod_ip = podman(
            "inspect", infra, "--format", f"{{{{.NetworkSettings.Networks.{PODMAN_NETWORK}.IPAddress}}}}"
        ).stdout.strip()
        sidecars: list[str] = []
        for init in spec.get("initContainers", []):
            podman(*self._run_args(pod, init, spec, volumes, result.pod_ip))
            started.append(init["name"])
            if init.get("restartPolicy") == "Always":
                sidecars.append(init["name"])
                reason = self._wait_started(pod, init, result.pod_ip)
            else:
                code = int(podman("wait", f"{pod}-{init['name']}", timeout=timeout).stdout.strip() or 1)
                reason = f"init container {init['name']} exited {code}" if code else ""
            if reason:
                result.phase, result.reason = "Failed", reason
                return sidecars
        for container in spec["containers"]:
            podman(*self._run_args(pod, container, spec, volumes, result.pod_ip))
            started.append(container["name"])
        result.phase = "Running"
        return sidecars

    def _cleanup(self, pod: str, root: str, result: PodResult, started: list[str]) -> None:
        for cname in started:
            result.exit_codes[cname] = self._exit_code(f"{pod}-{cname}")
            logs = subprocess.run(["podman", "logs", f"{pod}-{cname}"], capture_output=True, text=True)
            result.logs[cname] = (logs.stdout + logs.stderr)[-20000:]
        podman("pod", "rm", "-f", pod, check=False)
        shutil.rmtree(root, ignore_errors=True)
        self.log(f"pod {pod}: {result.phase} {result.reason} {result.exit_codes}")

    def run(self, spec: dict[str, Any], name: str | None = None, timeout: float = 600) -> PodResult:
        """Run the pod to completion (restartPolicy Never/OnFailure pods: Job pods); always cleans up."""
        pod = (name or "pod") + "-" + uuid.uuid4().hex[:6]
        root = tempfile.mkdtemp(prefix=f"{pod}-")
        result = PodResult(phase="Pending")
        started: list[str] = []
        try:
            sidecars = self._start(spec, pod, root, result, started, timeout)
            if result.phase == "Failed":
                return result
            deadline = time.monotonic() + timeout
            for container in spec["containers"]:
                try:
                    podman("wait", f"{pod}-{container['name']}", timeout=max(deadline - time.monotonic(), 1))
                except subprocess.TimeoutExpired:
                    result.phase, result.reason = "Failed", f"DeadlineExceeded after {timeout}s"
                    return result
            # every main container is done: the kubelet stops the sidecars, last started first
            for sidecar in reversed(sidecars):
                podman("stop", "-t", "5", f"{pod}-{sidecar}", check=False)
            codes = {c["name"]: self._exit_code(f"{pod}-{c['name']}") for c in spec["containers"]}
            failed = {n: c for n, c in codes.items() if c != 0}
            result.phase = "Failed" if failed else "Succeeded"
            result.reason = ", ".join(f"{n} exited {c}" for n, c in failed.items())
            return result
        finally:
            self._cleanup(pod, root, result, started)

    @contextlib.contextmanager
    def serving(self, spec: dict[str, Any], name: str, timeout: float = 120) -> Iterator[PodResult]:
        """A long-running pod (a Deployment's template) for the body of the `with`; removed afterwards."""
        pod = f"{name}-{uuid.uuid4().hex[:6]}"
        root = tempfile.mkdtemp(prefix=f"{pod}-")
        result = PodResult(phase="Pending")
        started: list[str] = []
        try:
            self._start(spec, pod, root, result, started, timeout)
            if result.phase == "Failed":
                raise AssertionError(f"pod {name} did not start: {result.reason}")
            yield result
        finally:
            self._cleanup(pod, root, result, started)

    def alive(self, container: dict[str, Any], pod_ip: str) -> bool:
        """One run of the container's liveness probe, as the kubelet runs it (against the pod IP)."""
        probe = dict(container["livenessProbe"])
        if "httpGet" in probe and not str(probe["httpGet"]["port"]).isdigit():
            named = {p["name"]: p["containerPort"] for p in container.get("ports", [])}
            probe["httpGet"] = {**probe["httpGet"], "port": named[probe["httpGet"]["port"]]}
        return self._probe_once(probe, pod_ip, container["name"], "")
