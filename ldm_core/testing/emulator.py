"""A Kubernetes API emulator (kmock) on a background thread, a small JSON client, and the real operator process.

Shared by the operator's kmock tests (`tests/integration/test_operator_kmock.py`) and `ldmctl bench operator`.
kmock stores objects and serves list/watch/patch; `ApiServerEmulator` adds what the API server assigns on create
(uid, creationTimestamp, generateName), a resourceVersion on every change that a watch resumes from (kmock would
send every object again on each reconnect), lookups by key instead of kmock's scan of every object, programmable
rejections, and a count of the requests it serves by verb. kmock is a test dependency (`pip install -e '.[test]'`);
importing this module without it raises ImportError with that hint.
"""

from __future__ import annotations

import asyncio
import collections
import datetime as dt
import json
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

try:
    import aiohttp.web
    import kmock
    from kmock._internal.aiobus import Bus
except ImportError as exc:  # pragma: no cover  (the hint is the point)
    raise ImportError(
        f"the kmock API emulator is not installed ({exc}); install the test extras: "
        "pip install -e '.[test]' (or: pip install kmock)"
    ) from None

from ldm_core.kube.crds import KIND_INFO
from ldm_core.specs import API_GROUP, API_VERSION, GROUP_VERSION
from ldm_core.train.distributed import free_port

ROOT = Path(__file__).resolve().parents[2]
NS = "ml"
TIMEOUT = 30.0
CLIENT_AGENT = "ldm-emulator-client"  # the User-Agent of `Cluster.request`: not counted as the operator's
REQUEST_HISTORY = 2  # requests kmock keeps (for its own assertions API; nothing here reads them)
WATCH_HISTORY = 100_000  # change events kept per resource for watches resuming from a resourceVersion


class _VersionedBus(Bus[Any]):
    """kmock's per-resource event bus, numbering what passes through it with the emulator's resourceVersions and
    keeping the last `WATCH_HISTORY` events for watches that resume from one (`ApiServerEmulator._serve_watch`)."""

    def __init__(self, emulator: ApiServerEmulator) -> None:
        super().__init__()
        self.emulator = emulator
        self.history: collections.deque[tuple[int, dict[str, Any]]] = collections.deque(maxlen=WATCH_HISTORY)
        self.evicted = 0  # the resourceVersion of the newest event no longer in `history`

    async def put(self, item: Any) -> None:
        # kmock publishes every change here, under its lock: the one place that sees them all, in order
        if isinstance(item, dict) and isinstance(item.get("object"), dict):
            self.emulator.revision += 1
            item["object"].setdefault("metadata", {})["resourceVersion"] = str(self.emulator.revision)
            if len(self.history) == self.history.maxlen:
                self.evicted = self.history[0][0]
            self.history.append((self.emulator.revision, item))
        await super().put(item)


class ApiServerEmulator(kmock.KubernetesEmulator):
    """kmock's emulator plus the fields the API server fills in on create, and programmable rejections.

    `reject[(plural, owner name)] = (code, message)` answers a create of that plural owned by that resource with a
    Kubernetes Status (what an admission webhook or a ResourceQuota answers) and stores nothing. kmock's own DSL
    can program a 403 for a POST, but its emulator stores the object before any reaction answers, so a rejected
    Job would still appear in lists; answering here, before the emulator, is what a real API server does.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.reject: dict[tuple[str, str], tuple[int, str]] = {}
        self.rejected: list[str] = []  # names of the objects refused, one entry per attempt
        # requests served to anyone but `Cluster.request`, by verb: LIST, WATCH, FETCH (a GET), CREATE,
        # UPDATE (a PATCH or PUT), DELETE; and (verb, plural) → count
        self.counts: collections.Counter[str] = collections.Counter()
        self.counts_by_plural: collections.Counter[tuple[str, str]] = collections.Counter()
        self.revision = 0  # the last resourceVersion given out (one counter for all kinds, as etcd's)
        self.list_delay: dict[str, float] = {}  # plural → seconds a LIST of it takes (a slow first list)
        self.epoch = 0  # bumped by `expire`: the watches opened before answer 410 Gone
        buses: Any = self._buses  # kmock's defaultdict of buses, one per resource, made on first use
        buses.default_factory = lambda: _VersionedBus(self)

    async def _handle(self, request: Any) -> Any:
        # kmock keeps every request and matches each new one against that whole history before it answers: the
        # emulator would slow down quadratically (10,000 children: seconds per request). Keep the recent ones.
        if len(self._requests) > 2 * REQUEST_HISTORY:
            del self._requests[:-REQUEST_HISTORY]
            for payload in self._payloads:
                del payload._requests[:-REQUEST_HISTORY]
        if request.headers.get("User-Agent") != CLIENT_AGENT:
            verb = str(getattr(request.action, "value", request.action) or request.method).upper()
            self.counts[verb] += 1
            self.counts_by_plural[(verb, request.resource.plural if request.resource else "")] += 1
        if request.action == kmock.action.CREATE and isinstance(request.data, dict):
            meta = request.data.setdefault("metadata", {})
            for ref in meta.get("ownerReferences") or []:
                rule = self.reject.get((request.resource.plural if request.resource else "", ref.get("name")))
                if rule is not None:
                    self.rejected.append(meta.get("name", ""))
                    code, message = rule
                    return aiohttp.web.json_response(
                        {
                            "kind": "Status",
                            "apiVersion": "v1",
                            "status": "Failure",
                            "message": message,
                            "reason": "Forbidden" if code == 403 else "Invalid",
                            "code": code,
                        },
                        status=code,
                    )
            if not meta.get("name") and meta.get("generateName"):
                meta["name"] = meta["generateName"] + uuid.uuid4().hex[:10]  # kube-apiserver retries a taken name
            if request.namespace:
                meta.setdefault("namespace", request.namespace)
            meta.setdefault("uid", str(uuid.uuid4()))
            meta.setdefault("creationTimestamp", dt.datetime.now(dt.UTC).isoformat(timespec="seconds"))
            meta["generation"] = 1
        elif request.action == kmock.action.UPDATE and isinstance(request.data, dict) and not request.subresource:
            self._bump_generation(request)
        return await super()._handle(request)

    def _bump_generation(self, request: Any) -> None:
        # The API server's rule: metadata.generation grows by one on every change of the spec, never on status or
        # metadata; a client cannot set it.
        request.data.get("metadata", {}).pop("generation", None)
        key = (request.resource, request.namespace, request.name)
        current = self._objects[key].raw if key in self._objects and not self._objects[key].deleted else None
        spec = request.data.get("spec")
        if current is None or not isinstance(spec, dict):
            return
        old = current.get("spec") or {}
        if any(old.get(k) != v for k, v in spec.items()):
            generation = int((current.get("metadata") or {}).get("generation") or 1) + 1
            request.data.setdefault("metadata", {})["generation"] = generation

    async def vanish(self, plural: str, name: str) -> None:
        """Delete an object without a watch event: what a watch down while it was deleted never sees."""
        async with self._lock:
            for key in list(self._objects):
                if key[0].plural == plural and key[2] == name and not self._objects[key].deleted:
                    self._objects[key].delete()
                    self.revision += 1

    async def expire(self) -> None:
        """Forget the watch history (as etcd's compaction does): every open watch ends with 410 Gone, and one that
        resumes from an older resourceVersion gets 410 too (the client lists again)."""
        async with self._lock:
            self.epoch += 1
            for bus in list(self._buses.values()):
                cast(_VersionedBus, bus).evicted = self.revision
        for bus in list(self._buses.values()):
            await Bus.put(bus, {"type": "EXPIRED"})  # wakes the open streams; not numbered, never sent

    def _KubernetesEmulator__get_obj(self, request: Any, strict: bool) -> Any:
        # kmock finds the one object of a GET, create, patch or delete by scanning every object it stores (its
        # private `__get_obj`): 10,000 children made each request cost milliseconds, and the emulator, not the
        # operator, set the pace. An API server looks it up by key; so does this, under the key kmock stores.
        if strict and request.resource is not None and request.name is not None:
            key = (request.resource, request.namespace, request.name)
            return self._objects[key] if key in self._objects else None
        return super()._KubernetesEmulator__get_obj(request, strict)  # type: ignore[misc]

    async def _serve_list(self, request: Any) -> Any:
        delay = self.list_delay.get(request.resource.plural if request.resource else "", 0.0)
        if delay:
            await asyncio.sleep(delay)
        # kmock answers resourceVersion "..."; the current one lets the client's watch resume from the list
        revision = self.revision  # read first: events after it may also be in the list, none are lost
        out: Any = await super()._serve_list(request)
        # pages of `limit` (the API server's chunked lists): `continue` carries the offset and the first page's
        # resourceVersion, which every page reports
        limit = int(request.params.get("limit") or 0)
        offset, _, first = str(request.params.get("continue") or "").partition(":")
        revision = int(first) if first else revision
        items = sorted(out["items"], key=lambda o: (o.get("metadata") or {}).get("name", ""))
        if limit > 0:
            start = int(offset or 0)
            out["items"] = items[start : start + limit]
            if start + limit < len(items):
                out["metadata"]["continue"] = f"{start + limit}:{revision}"
        out["metadata"]["resourceVersion"] = str(revision)
        return out

    async def _serve_watch(self, request: Any) -> Any:
        # kmock ignores a watch's resourceVersion and sends every object as ADDED each time a client reconnects
        # (10,000 Job bodies every few minutes). An API server sends only the changes after that version, or an
        # ERROR 410 Gone when it no longer has them (the client then lists again); so does this.
        since = str(request.params.get("resourceVersion") or "")
        if not since.isdigit() or since == "0" or request.resource is None:  # from "any version": kmock's own
            async for item in super()._serve_watch(request):
                yield item
            return
        yield b""
        bus = cast(_VersionedBus, self._buses[request.resource])
        epoch = self.epoch
        async with self._lock:  # kmock publishes under this lock: nothing slips between the history and the mark
            marker = await bus.mark()
            missed = [event for revision, event in bus.history if revision > int(since)]
            gone = int(since) < bus.evicted
        status = {"kind": "Status", "apiVersion": "v1", "status": "Failure", "reason": "Expired", "code": 410}
        expired = {"type": "ERROR", "object": {**status, "message": f"too old resource version: {since}"}}
        try:
            if gone:
                yield expired
                return
            for event in missed:
                if self._watched(request, event):
                    yield event
            async for event in bus.stream(since=marker):
                if self.epoch != epoch:
                    yield expired
                    return
                if event.get("type") != "EXPIRED" and self._watched(request, event):
                    yield event
        finally:
            await bus.unmark(marker)

    def _watched(self, request: Any, event: dict[str, Any]) -> bool:
        meta = event.get("object", {}).get("metadata", {})
        check = self._KubernetesEmulator__check  # type: ignore[attr-defined]
        return bool(check(request, request.resource, meta.get("namespace"), meta.get("name"), strict=False))


class Cluster:
    """An emulated API server on a background event loop, and a tiny JSON client (namespace `NS`)."""

    def __init__(self) -> None:
        self.url = ""
        self.emulator: Any = None  # the ApiServerEmulator, once serving
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._serve()), daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("kmock did not start")

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with ApiServerEmulator() as emulator, kmock.Server(emulator) as server:
            self.emulator = emulator
            emulator.resources.load_bundled()
            verbs = {"get", "list", "watch", "create", "patch", "update", "delete"}
            kinds = {
                f"{API_GROUP}/{API_VERSION}/{info.plural}": (kind, info.singular) for kind, info in KIND_INFO.items()
            }
            kinds["kubeflow.org/v1/pytorchjobs"] = ("PyTorchJob", "pytorchjob")
            for key, (kind, singular) in kinds.items():
                info: Any = dict(kind=kind, singular=singular, namespaced=True, subresources={"status"}, verbs=verbs)
                emulator.resources[key] = info
            self.url = str(server.url).rstrip("/")
            self._ready.set()
            await self._stop.wait()

    def close(self) -> None:
        if self._loop and self._stop:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)

    def request(self, method: str, path: str, body: Any = None, content_type: str = "application/json") -> Any:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(
            self.url + path,
            data=data,
            method=method,
            headers={"Content-Type": content_type, "User-Agent": CLIENT_AGENT},
        )
        # Generous: on a loaded 2-core machine the in-process emulator also serves the operator's every pass.
        with urllib.request.urlopen(req, timeout=60) as resp:
            return json.loads(resp.read() or b"null")

    def create(self, obj: dict[str, Any]) -> dict[str, Any]:
        return self.request("POST", _collection(obj["apiVersion"], obj["kind"]), obj)

    def list(self, api_version: str, kind: str) -> list[dict[str, Any]]:
        return self.request("GET", _collection(api_version, kind))["items"]

    def get(self, api_version: str, kind: str, name: str) -> dict[str, Any]:
        return self.request("GET", f"{_collection(api_version, kind)}/{name}")

    def delete(self, obj: dict[str, Any]) -> None:
        self.request("DELETE", f"{_collection(obj['apiVersion'], obj['kind'])}/{obj['metadata']['name']}")

    def patch(self, obj: dict[str, Any], patch: dict[str, Any]) -> dict[str, Any]:
        """A merge patch of the object itself (its spec or metadata)."""
        path = f"{_collection(obj['apiVersion'], obj['kind'])}/{obj['metadata']['name']}"
        return cast(dict[str, Any], self.request("PATCH", path, patch, "application/merge-patch+json"))

    def on_loop(self, coro: Any) -> Any:
        """Run a coroutine (of the emulator's) on the emulator's event loop; its result."""
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(30)

    def patch_status(self, obj: dict[str, Any], status: dict[str, Any]) -> None:
        path = f"{_collection(obj['apiVersion'], obj['kind'])}/{obj['metadata']['name']}/status"
        self.request("PATCH", path, {"status": status}, "application/merge-patch+json")

    def kubeconfig(self, path: Path) -> Path:
        path.write_text(
            json.dumps(
                {
                    "apiVersion": "v1",
                    "kind": "Config",
                    "current-context": "kmock",
                    "clusters": [{"name": "kmock", "cluster": {"server": self.url}}],
                    "users": [{"name": "u", "user": {"token": "test-token"}}],
                    "contexts": [{"name": "kmock", "context": {"cluster": "kmock", "user": "u", "namespace": NS}}],
                }
            )
        )
        return path


_PLURALS = {
    "Job": ("batch/v1", "jobs"),
    "PyTorchJob": ("kubeflow.org/v1", "pytorchjobs"),
    "Event": ("v1", "events"),
    **{k: (GROUP_VERSION, i.plural) for k, i in KIND_INFO.items()},
}


def _collection(api_version: str, kind: str) -> str:
    prefix = "/api/v1" if api_version == "v1" else f"/apis/{api_version}"
    return f"{prefix}/namespaces/{NS}/{_PLURALS[kind][1]}"


def wait_for(what: str, probe: Callable[[], Any], timeout: float = TIMEOUT) -> Any:
    """Poll `probe` until it returns something truthy; fail naming `what` after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


# The operator image carries none of these (issue 13): the operator runs with their import made impossible, so
# any pass that would import one fails here (`sys.modules[name] = None` makes `import name` raise).
HEAVY = ("gymnasium", "gym", "scipy", "pyarrow", "torch", "stable_baselines3", "sb3_contrib", "numpy")
RUN_OPERATOR = (
    "import runpy, sys\n"
    f"for name in {HEAVY!r}:\n"
    "    sys.modules[name] = None\n"
    "runpy.run_module('ldm_operator', run_name='__main__', alter_sys=True)\n"
)


class Operator:
    """`python -m ldm_operator` as a subprocess, with the libraries its image lacks blocked (HEAVY); start/stop at
    will (a restart is stop + start)."""

    def __init__(self, kubeconfig: Path, log: Path, env: dict[str, str]) -> None:
        """`env`: extra environment of the process (over the test defaults below)."""
        self.kubeconfig, self.log, self.extra = kubeconfig, log, env
        self.proc: subprocess.Popen[bytes] | None = None
        self.liveness = ""

    def start(self) -> None:
        self.liveness = f"http://127.0.0.1:{free_port()}/healthz"
        env = {
            **os.environ,
            "KUBECONFIG": str(self.kubeconfig),
            "PYTHONPATH": str(ROOT / "operator"),
            "LDM_LIVENESS": self.liveness,
            "LDM_OPERATOR_INTERVAL": "0.3",
            "LDM_WATCH_TIMEOUT": "5",
            "LDM_MAX_RETRIES": "1",
            "LDM_RETRY_BACKOFF_S": "0.2",
            **self.extra,
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-c", RUN_OPERATOR],
            env=env,
            cwd=ROOT,
            stdout=self.log.open("ab"),
            stderr=subprocess.STDOUT,
        )

    def alive(self) -> bool:
        try:
            with urllib.request.urlopen(self.liveness, timeout=2) as resp:
                return resp.status == 200
        except (urllib.error.URLError, ConnectionError, OSError):
            return False

    def health(self) -> dict[str, Any]:
        """What the operator's `/healthz` answers: each probe's result by its id."""
        with urllib.request.urlopen(self.liveness, timeout=2) as resp:
            return cast(dict[str, Any], json.loads(resp.read()))

    def stop(self, sig: str = "kill") -> None:
        if self.proc is not None:
            self.proc.kill() if sig == "kill" else self.proc.terminate()
            self.proc.wait(15)
            self.proc = None
