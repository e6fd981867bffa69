"""What the operator's watches have seen: the in-memory indexes a reconcile pass reads instead of the API.

Kopf's watch handlers (`ldm_operator.watch`) put every event's body here: the LDM resources by uid and by
(kind, namespace, name), and their children (Jobs, TrainJobs, PyTorchJobs, owned RefPolicyRuns) by the owner's uid.
A pass then finds a resource's children and the resources it refers to in O(its own children), with no LIST and no GET.
A resource whose phase is final for its generation is *settled*: its children are dropped and no longer kept (a
finished sweep's 10,000 Jobs would otherwise stay in memory for good); a spec change reopens it, and its next pass
lists its children from the API once (`reopened`).

Thread-safe: the watch handlers run on Kopf's event loop, the passes in the dispatcher's worker threads. The
bodies are stored as the watch delivered them and must not be mutated by readers.
"""

from __future__ import annotations

import sys
import threading
from typing import Any, cast

from ldm_core.kube.manifests import LABEL_OWNER_UID, controlled_by

Body = dict[str, Any]


def owner_uid(body: Body) -> str:
    """The uid of the LDM resource that owns `body`: its `ldm.dev/owner-uid` label, confirmed by its controller
    owner reference (a label alone could be copied onto a foreign object); "" when it has no such owner."""
    uid = ((body.get("metadata") or {}).get("labels") or {}).get(LABEL_OWNER_UID, "")
    return str(uid) if uid and controlled_by(body, uid) else ""


_CHILD_META = ("name", "namespace", "uid", "labels", "annotations", "creationTimestamp")


def _interned(value: Any) -> Any:
    """`value` with every string in it (dict keys included) interned: each watch event's JSON is decoded on its
    own, so 10,000 children would otherwise each hold their own copy of every label key, owner uid and
    condition type. Roughly halves what a child costs in the registry."""
    if isinstance(value, dict):
        return {sys.intern(k): _interned(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_interned(v) for v in value]
    return sys.intern(value) if isinstance(value, str) else value


def slim(body: Body) -> Body:
    """The part of a child a pass reads (identity, labels, annotations, creation time, `spec.suspend`, status),
    strings interned: a Job's pod template (the unit's whole JSON argument) is most of its size and is never read
    back, and its owner reference was checked when it was indexed (`owner_uid`)."""
    meta = body.get("metadata") or {}
    out: Body = {
        "apiVersion": body.get("apiVersion"),
        "kind": body.get("kind"),
        "metadata": {k: meta[k] for k in _CHILD_META if k in meta},
        "status": body.get("status") or {},
    }
    if "suspend" in (body.get("spec") or {}):
        out["spec"] = {"suspend": body["spec"]["suspend"]}
    return cast(Body, _interned(out))


class Registry:
    """Latest bodies of the LDM resources and of their children, as the watches delivered them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._resources: dict[str, Body] = {}  # uid → body
        self._names: dict[tuple[str, str, str], str] = {}  # (kind, namespace, name) → uid
        self._children: dict[tuple[str, str], dict[str, Body]] = {}  # (kind, owner uid) → child uid → body
        self._child_kinds: set[str] = set()  # every kind of child seen (a handful: Job, TrainJob, …)
        self._child_owner: dict[str, tuple[str, str]] = {}  # child uid → (kind, owner uid)
        self._written: dict[str, Body] = {}  # uid → the status fields this process last wrote
        self._settled: set[str] = set()  # uids of finished resources: their children are not kept
        self._reopened: set[str] = set()  # uids of settled resources changed since: children to list again

    # --- the LDM resources ---------------------------------------------------------------------------------
    def put_resource(self, body: Body) -> Body | None:
        """Record an LDM resource's latest body; returns the body it replaces (None when new)."""
        meta = body["metadata"]
        with self._lock:
            old = self._resources.get(meta["uid"])
            self._resources[meta["uid"]] = body
            self._names[(body["kind"], meta.get("namespace", ""), meta["name"])] = meta["uid"]
        return old

    def drop_resource(self, body: Body) -> None:
        """Forget a deleted LDM resource (its children go with it: the garbage collector deletes them)."""
        meta = body["metadata"]
        with self._lock:
            self._resources.pop(meta["uid"], None)
            self._written.pop(meta["uid"], None)
            self._settled.discard(meta["uid"])
            self._reopened.discard(meta["uid"])
            key = (body["kind"], meta.get("namespace", ""), meta["name"])
            if self._names.get(key) == meta["uid"]:
                del self._names[key]

    def resource(self, uid: str) -> Body | None:
        """The latest body of the LDM resource `uid`, or None."""
        with self._lock:
            return self._resources.get(uid)

    def wrote_status(self, uid: str, status: Body) -> None:
        """Remember the status fields written to `uid` (the watch may still deliver an older body after it)."""
        with self._lock:
            self._written[uid] = status

    def status(self, body: Body) -> Body:
        """The resource's status as it stands: the body's, with the fields this process wrote since over it.

        Watch events of one object arrive in order, but the body a status PATCH returns can be overtaken by an
        earlier event still on its way; comparing with what was written keeps that from causing a second patch."""
        with self._lock:
            written = self._written.get(body["metadata"]["uid"], {})
        return {**(body.get("status") or {}), **written}

    def named(self, kind: str, namespace: str, name: str) -> Body | None:
        """The LDM resource of `kind` called `name` in `namespace`, or None."""
        with self._lock:
            uid = self._names.get((kind, namespace, name))
            return self._resources.get(uid) if uid else None

    def resources(self) -> list[Body]:
        """Every LDM resource seen (a snapshot)."""
        with self._lock:
            return list(self._resources.values())

    def settle(self, uid: str) -> int:
        """The resource `uid` is finished: drop its children and keep none that come later. Returns how many were
        dropped."""
        with self._lock:
            self._settled.add(uid)
            self._reopened.discard(uid)
            dropped = 0
            for kind in self._child_kinds:  # not a scan of every owner's group: O(kinds) per finished resource
                for child in self._children.pop((kind, uid), {}):
                    self._child_owner.pop(child, None)
                    dropped += 1
        return dropped

    def reopen(self, uid: str) -> bool:
        """A settled resource's spec changed: keep its children again. Returns whether it was settled (then its
        children must be listed again: `reopened`)."""
        with self._lock:
            if uid not in self._settled:
                return False
            self._settled.discard(uid)
            self._reopened.add(uid)
        return True

    def reopened(self, uid: str) -> bool:
        """Whether `uid` was reopened and its children are not listed yet; true once (the caller lists them)."""
        with self._lock:
            if uid not in self._reopened:
                return False
            self._reopened.discard(uid)
        return True

    def counts(self) -> dict[str, int]:
        """How many resources, children and settled resources are kept (the operator's memory is mostly these)."""
        with self._lock:
            return {
                "resources": len(self._resources),
                "children": len(self._child_owner),
                "settled": len(self._settled),
            }

    # --- their children ------------------------------------------------------------------------------------
    def put_child(self, body: Body) -> tuple[str, bool]:
        """Record a child's latest body (`slim`) under its owner; returns (the owner's uid, whether what is kept of
        it changed). A body without an owner (see `owner_uid`) is ignored: ("", False); a settled owner's child is
        not kept: (its owner, False)."""
        owner = owner_uid(body)
        uid = body["metadata"].get("uid", "")
        if not owner or not uid:
            return "", False
        body = slim(body)
        with self._lock:
            if owner in self._settled:
                return owner, False
            self._child_kinds.add(body["kind"])
            group = self._children.setdefault((body["kind"], owner), {})
            old = group.get(uid)
            group[uid] = body
            self._child_owner[uid] = (body["kind"], owner)
        return owner, old != body

    def drop_child(self, body: Body) -> str:
        """Forget a deleted child; returns its owner's uid ("" when it was not recorded)."""
        uid = body["metadata"].get("uid", "")
        with self._lock:
            key = self._child_owner.pop(uid, None)
            if key is None:
                return ""
            group = self._children.get(key, {})
            group.pop(uid, None)
            if not group:
                self._children.pop(key, None)
        return key[1]

    def relisted(self, kind: str, uids: set[str]) -> tuple[list[Body], list[str]]:
        """A list of `kind` held `uids`: forget every resource and child of that kind not among them (deleted while
        the watch was down: no DELETED event ever comes for it). Returns (the resources dropped, the owners of the
        children dropped)."""
        with self._lock:
            gone = [b for uid, b in self._resources.items() if b["kind"] == kind and uid not in uids]
            ghosts = [uid for uid, (k, _) in self._child_owner.items() if k == kind and uid not in uids]
        for body in gone:
            self.drop_resource(body)
        owners = [self.drop_child({"metadata": {"uid": uid}}) for uid in ghosts]
        return gone, [o for o in dict.fromkeys(owners) if o]

    def children(self, kind: str, owner: str) -> list[Body]:
        """The children of `kind` owned by the resource with uid `owner` (a snapshot)."""
        with self._lock:
            return list(self._children.get((kind, owner), {}).values())


REGISTRY = Registry()
