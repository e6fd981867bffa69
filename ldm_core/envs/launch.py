"""Env factories: start (or reach) a library's env server under its isolation mode and return a client env.

Isolation modes (``EnvLibrary.spec.isolation``, overridable per call or by ``$LDM_ENV_ISOLATION``):

* ``inprocess`` — the server's session runs in this process; every request is still framed (tests, debugging).
* ``subprocess`` — ``server.py`` in a child process of this interpreter, over a socketpair.
* ``venv`` — ``server.py`` in a child process of the library's own virtualenv (see `ldm_core.envs.venvs`).

A child server's frames go through two shared-memory mailboxes, the socketpair only rings and tells a peer's
death (wire.SharedChannel; Linux x86-64); ``$LDM_ENV_TRANSPORT=socket`` sends them over the socket instead.

If ``$LDM_ENV_SERVER=tcp://host:port`` is set (the Kubernetes sidecar), factories connect there instead,
unless ``isolation`` is passed explicitly.

Waiting for a reply (``$LDM_ENV_SPIN_US``): both ends of a child server's connection may poll for up to N µs before
they block, so neither sleeps between the requests of a busy loop and no message has to wake a halted CPU (on a
VM that wake-up goes through the hypervisor: tens of µs per message). A number sets N for both ends (0: never
poll); ``auto`` (default) polls for AUTO_SPIN_US µs when the caller may use at least two CPUs, the server is not
pinned beside it, and no other connection of this process polls already — one busy trainer and its server,
each on its own CPU — and otherwise not at all. Polling never takes turns with real work: it does not start
while the machine has more runnable tasks than CPUs and stops once another task wants its CPU
(wire.poll_until).

CPU placement of a child server (``pin`` argument, else ``$LDM_ENV_PIN``): ``off`` (default) — the server
inherits the caller's CPU affinity and the kernel places it; ``same`` — the calling thread *and* the server are
pinned to the CPU the calling thread runs on at that moment (pinning the server alone does not help: the caller
then runs on another CPU); every request is then a local context switch. Opt-in only, because it changes the
caller's affinity (threads it starts later inherit it) and because several trainers that happen to run on one
CPU when they start would all stack there; a process pool should rather give each worker its own CPU set, which
its servers inherit (ldm_core.pipeline.local does). Measurements: docs/benchmarks.md.
"""

from __future__ import annotations

import functools
import mmap
import os
import socket
import subprocess
import sys
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Any

from ldm_core.envs import client, server, wire
from ldm_core.envs.client import Connection, EnvServerError, LoopbackConnection, RemoteEnv, RemoteVectorEnv
from ldm_core.envs.libraries import get_library
from ldm_core.images import server_declaration
from ldm_core.procs import parent_death_preexec
from ldm_core.settings import runtime
from ldm_core.specs import EnvLibrary

SERVER_FILE = Path(server.__file__).resolve()
ISOLATION_MODES = ("inprocess", "subprocess", "venv")
PIN_MODES = ("off", "same")
AUTO_SPIN_US = 2000.0  # covers a trainer's policy forward between two steps and the step of a small vector
TRANSPORTS = ("auto", "socket")
MAILBOX_BYTES = 1 << 30  # each way; the file is sparse, so only the pages a frame touches take memory
# Runs server.py as a file without putting its directory on sys.path (whose module names would shadow others).
_BOOTSTRAP = "import runpy, sys; sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"


class ServerProcess:
    """A child env server: its process and a log of its stderr (quoted in errors when it dies)."""

    def __init__(self, python: str, lib: EnvLibrary, cpus: set[int] | None = None) -> None:
        self.name = lib.metadata.name
        shared = _shared_memory()  # the settings first: a bad one raises before anything is opened
        self.spin_us, self._spin_slot = _spin_for_child(pinned=cpus is not None)
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self.log = tempfile.TemporaryFile(mode="w+b")
        cmd = [
            python,
            "-c",
            _BOOTSTRAP,
            str(SERVER_FILE),
            "--fd",
            str(child.fileno()),
            *server_declaration(lib),
            "--spin-us",
            str(self.spin_us),
        ]
        fds = [child.fileno()]
        self.mailboxes = _mailboxes(fds, cmd) if shared else None
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("LDM_ENV_SERVER", None)
        try:
            self.proc = subprocess.Popen(
                cmd,
                pass_fds=fds,
                stdin=subprocess.DEVNULL,
                stdout=self.log,
                stderr=self.log,
                env=env,
                close_fds=True,
                preexec_fn=parent_death_preexec(),
            )  # dies with us (ldm_core.procs)
        except OSError as exc:
            parent.close()
            self._release_spin()
            raise EnvServerError(f"cannot start the env server of {self.name} with {python}: {exc}") from None
        finally:
            for fd in fds[1:]:
                os.close(fd)
            child.close()
        self._sock: socket.socket | None = parent
        self.cpus = cpus
        if cpus is not None:  # while the server is still importing, so its serving loop starts on these CPUs
            os.sched_setaffinity(self.proc.pid, cpus)
            os.sched_setaffinity(0, cpus)  # 0: the calling thread (Linux), the server's only client

    def take_socket(self) -> socket.socket:
        """Our end of the socketpair (handed to the connection, which owns it from then on)."""
        sock, self._sock = self._sock, None
        assert sock is not None, "the socket was already taken"
        return sock

    def describe(self) -> str:
        """Exit status and the tail of the server's stderr, for error messages."""
        code = self.proc.poll()
        self.log.seek(0)
        tail = self.log.read().decode("utf-8", "replace").strip().splitlines()[-10:]
        state = "still running" if code is None else f"exit code {code}"
        return f" [server pid {self.proc.pid}, {state}" + ("; stderr: " + " | ".join(tail) if tail else "") + "]"

    def _release_spin(self) -> None:
        global _auto_spinners
        if self._spin_slot:
            self._spin_slot = False
            with _spin_lock:
                _auto_spinners -= 1

    def stop(self, graceful: bool) -> None:
        """After the socket closed: give a `graceful` server a few seconds to exit, else kill it now."""
        self._release_spin()
        if self.proc.returncode is not None:
            return
        try:
            self.proc.wait(timeout=5 if graceful else 0.05)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _mailboxes(fds: list[int], cmd: list[str]) -> mmap.mmap | None:
    """A sparse shared-memory file for a child server's two mailboxes, mapped here; its fd is appended to `fds`
    and named on the command line. None (the socket carries the frames) where the kernel refuses one."""
    try:
        shm = os.memfd_create("ldm-env-mailboxes", os.MFD_CLOEXEC)
    except OSError:
        return None
    try:
        os.ftruncate(shm, 2 * MAILBOX_BYTES)
        mailboxes = mmap.mmap(shm, 2 * MAILBOX_BYTES)
    except OSError:
        os.close(shm)
        return None
    fds.append(shm)
    cmd += ["--shm-fd", str(shm)]
    return mailboxes


def _shared_memory() -> bool:
    """Whether a new child server talks through shared memory: $LDM_ENV_TRANSPORT (auto: where supported)."""
    mode = (os.environ.get("LDM_ENV_TRANSPORT") or "auto").strip().lower()
    if mode not in TRANSPORTS:
        raise ValueError(f"LDM_ENV_TRANSPORT must be one of {', '.join(TRANSPORTS)}, got {mode!r}")
    return mode == "auto" and wire.SHARED_MEMORY and hasattr(os, "memfd_create")


_spin_lock = threading.Lock()
_auto_spinners = 0  # live child-server connections of this process that poll under "auto"


def _spin_for_child(pinned: bool) -> tuple[float, bool]:
    """(µs both ends of a new child server's socket poll, whether it took this process's one "auto" slot)."""
    global _auto_spinners
    explicit = wire.spin_from_env()
    if explicit is not None:
        return explicit, False
    if pinned or len(os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else ()) < 2:
        return 0.0, False
    with _spin_lock:
        if _auto_spinners:
            return 0.0, False
        _auto_spinners += 1
    return AUTO_SPIN_US, True


def resolve_isolation(lib: EnvLibrary, isolation: str | None) -> str:
    """The isolation mode to use: the argument, else $LDM_ENV_ISOLATION, else the library's own."""
    mode = isolation or os.environ.get("LDM_ENV_ISOLATION") or lib.spec.isolation
    if mode not in ISOLATION_MODES:
        raise ValueError(f"isolation must be one of {', '.join(ISOLATION_MODES)}, got {mode!r}")
    return mode


def current_cpu() -> int:
    """The CPU the calling thread is running on now (Linux: field 39 of /proc/thread-self/stat)."""
    with open("/proc/thread-self/stat", "rb") as f:
        return int(f.read().rsplit(b")", 1)[1].split()[36])


def server_cpus(pin: str | None) -> set[int] | None:
    """The CPU set for a child server and its caller under `pin` (else $LDM_ENV_PIN, else off); None: no pinning."""
    mode = (pin or os.environ.get("LDM_ENV_PIN") or "off").lower()
    if mode not in PIN_MODES:
        raise ValueError(f"LDM_ENV_PIN / pin must be one of {', '.join(PIN_MODES)}, got {mode!r}")
    if mode == "off":
        return None
    if not hasattr(os, "sched_setaffinity") or not os.path.exists("/proc/thread-self/stat"):
        raise ValueError(f"pin={mode!r} needs Linux CPU affinity, unavailable on this platform")
    return {current_cpu()}


def open_connection(
    library: str | EnvLibrary, isolation: str | None = None, timeout: float | None = None, pin: str | None = None
) -> Connection:
    """A checked (hello'd) connection to a fresh server session of `library` (`pin`: see the module docstring)."""
    lib = get_library(library)
    address = os.environ.get("LDM_ENV_SERVER")
    if address and isolation is None:
        conn: Connection = _tcp_connection(address, lib.metadata.name, timeout)
    else:
        mode = resolve_isolation(lib, isolation)
        if mode == "inprocess":
            conn = LoopbackConnection(
                server.Session({"api": lib.spec.api, "imports": lib.spec.imports, "wrappers": lib.spec.wrappers}),
                lib.metadata.name,
            )
        else:
            python = sys.executable
            if mode == "venv":
                from ldm_core.envs.venvs import ensure_venv

                python = str(ensure_venv(lib))
            proc = ServerProcess(python, lib, server_cpus(pin))
            conn = client.SocketConnection(
                proc.take_socket(),
                lib.metadata.name,
                timeout,
                on_close=proc.stop,
                describe=proc.describe,
                spin_us=proc.spin_us,
                mailboxes=proc.mailboxes,
            )
            weakref.finalize(conn, proc.stop, False)  # an env dropped without close(): its server goes too
    try:
        conn.hello()
    except BaseException:
        conn.abort()
        raise
    return conn


def _tcp_connection(address: str, name: str, timeout: float | None) -> Connection:
    if not address.startswith("tcp://"):
        raise ValueError(f"LDM_ENV_SERVER must look like tcp://host:port, got {address!r}")
    host, _, port = address[len("tcp://") :].rpartition(":")
    try:
        sock = socket.create_connection((host.strip("[]"), int(port)), timeout=runtime().env_startup_timeout)
    except OSError as exc:
        raise EnvServerError(f"cannot reach the env server of {name} at {address}: {exc}") from None
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return client.SocketConnection(sock, f"{name}@{address}", timeout)


def list_request(lib: EnvLibrary, max_envs: int | None = None) -> dict[str, Any]:
    """The 'list' request enumerating a library's envs from its registry (ids, prefix, regex, exclude, cap)."""
    spec = lib.spec
    return {
        "api": spec.api,
        "imports": spec.imports,
        "ids": spec.envIds,
        "prefix": spec.envPrefix,
        "regex": spec.envRegex,
        "exclude": spec.exclude,
        "max": min(spec.maxEnvs, max_envs or spec.maxEnvs),
    }


def enumerate_envs(library: str | EnvLibrary, max_envs: int | None = None, isolation: str | None = None) -> list[str]:
    """The env ids of `library`, enumerated by its own server from its registry."""
    lib = get_library(library)
    conn = open_connection(lib, isolation)
    try:
        return conn.call("list", list_request(lib, max_envs))
    finally:
        conn.close()


def make_options(lib: EnvLibrary, **make_kwargs: Any) -> dict[str, Any]:
    """The library-level part of a 'make' request (API, imports, kwargs, wrappers, time limit)."""
    spec = lib.spec
    return {
        "api": spec.api,
        "imports": spec.imports,
        "kwargs": dict(spec.makeKwargs, **make_kwargs),
        "wrappers": spec.wrappers,
        "max_episode_steps": spec.maxEpisodeSteps,
        "default_max_episode_steps": spec.defaultMaxEpisodeSteps,
    }


def _closing_on_error(conn: Connection, build: Any) -> Any:
    try:
        return build()
    except BaseException:
        conn.close()
        raise


def make_env(
    library: str | EnvLibrary,
    env_id: str,
    seed: int | None = None,
    isolation: str | None = None,
    timeout: float | None = None,
    pin: str | None = None,
    **make_kwargs: Any,
) -> RemoteEnv:
    """One env of `library` behind its own server session; `seed` seeds the first reset and the action space.

    Extra keyword arguments (e.g. ``render_mode="rgb_array"``) go to the library's ``make``.
    """
    lib = get_library(library)
    conn = open_connection(lib, isolation, timeout, pin)
    factory = functools.partial(make_env, lib, env_id, None, isolation, timeout, pin)
    return _closing_on_error(
        conn, lambda: RemoteEnv(conn, env_id, make_options(lib, **make_kwargs), seed, factory=factory)
    )


def make_vec_env(
    library: str | EnvLibrary,
    env_id: str,
    num_envs: int,
    seed: int | None = None,
    isolation: str | None = None,
    timeout: float | None = None,
    pin: str | None = None,
    **make_kwargs: Any,
) -> RemoteVectorEnv:
    """`num_envs` sub-envs in one server; SAME_STEP autoreset; one round trip per batched step."""
    lib = get_library(library)
    conn = open_connection(lib, isolation, timeout, pin)
    return _closing_on_error(
        conn, lambda: RemoteVectorEnv(conn, env_id, num_envs, make_options(lib, **make_kwargs), seed)
    )


def make_sb3_vec_env(
    library: str | EnvLibrary,
    env_id: str,
    num_envs: int,
    seed: int | None = None,
    isolation: str | None = None,
    monitor: bool = True,
    timeout: float | None = None,
    pin: str | None = None,
    **make_kwargs: Any,
) -> Any:
    """An SB3 `VecEnv` over `make_vec_env` (one round trip per step for all sub-envs).

    With `monitor` (default) it records episodes like SB3's `VecMonitor` (`info["episode"]`, the ep_rew_mean logs).
    """
    from ldm_core.envs.sb3 import RemoteSB3VecEnv

    venv = RemoteSB3VecEnv(
        make_vec_env(library, env_id, num_envs, seed, isolation, timeout, pin, **make_kwargs), monitor=monitor
    )
    if seed is not None:
        venv.seed(seed)
    return venv
