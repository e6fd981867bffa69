"""What each of Kopf's watch streams has delivered: whether its first list is in, what a (re)list held, when it last
delivered anything.

Kopf lists a kind, then watches it from the list's resourceVersion; after a 410 Gone (or a dead stream) it lists
again. Its handlers see the listed objects (event type None) but neither the list's end nor what a relist lacks:
an object deleted while the stream was down gets no DELETED event, ever. This module wraps Kopf's one list-then-
watch generator (`kopf._cogs.clients.watching.continuous_watch`, a private function: `install` checks it is there)
and reports, per stream (its plural):

- `on_listed(plural, uids)` when a list is over, with the uids it held: the registry drops what it holds of that
  kind and the list lacks (a ghost), and the first list of every stream is what the dispatcher waits for;
- the time of its last delivery (an event, a bookmark, a list's end), which `/healthz` shows.

A stream that delivers nothing for `settings.watching.inactivity_timeout` (the API server sends a bookmark about
every minute) is reconnected by Kopf itself.
"""

from __future__ import annotations

import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

ListedFn = Callable[[str, set[str]], None]


class Streams:
    """Per watch stream (by plural): the time of its last delivery and whether its first list is in."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.last: dict[str, float] = {}  # plural → time.monotonic() of its last delivery
        self.listed: set[str] = set()  # plurals whose first list is in
        self.on_listed: ListedFn = lambda plural, uids: None
        # which listed objects count (those the handlers are given): plural, body → bool
        self.selects: Callable[[str, dict[str, Any]], bool] = lambda plural, body: True

    def delivered(self, plural: str) -> None:
        """A stream delivered something."""
        with self._lock:
            self.last[plural] = time.monotonic()

    def list_done(self, plural: str, uids: set[str]) -> None:
        """A list of `plural` is over: it held `uids`."""
        with self._lock:
            self.listed.add(plural)
        self.on_listed(plural, uids)

    def ages(self) -> dict[str, float]:
        """Seconds since each stream last delivered."""
        now = time.monotonic()
        with self._lock:
            return {plural: round(now - t, 1) for plural, t in sorted(self.last.items())}


STREAMS = Streams()


def install(streams: Streams = STREAMS) -> None:
    """Wrap Kopf's list-then-watch generator so that `streams` sees every list's end and every delivery."""
    from kopf._cogs.clients import watching

    original = getattr(watching, "_ldm_original_continuous_watch", None) or watching.continuous_watch
    listed_mark = watching.Bookmark.LISTED

    async def observed(**kwargs: Any) -> AsyncIterator[Any]:
        plural = kwargs["resource"].plural
        listing: set[str] | None = set()
        async for item in original(**kwargs):
            streams.delivered(plural)
            if item is listed_mark:
                streams.list_done(plural, listing or set())
                listing = None
            elif listing is not None and isinstance(item, dict) and item.get("type") is None:
                body = item.get("object") or {}
                uid = (body.get("metadata") or {}).get("uid")
                if uid and streams.selects(plural, dict(body)):
                    listing.add(uid)
            yield item

    watching._ldm_original_continuous_watch = original  # type: ignore[attr-defined]
    watching.continuous_watch = observed
