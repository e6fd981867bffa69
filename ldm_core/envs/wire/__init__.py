"""The LDM env wire protocol (docs/env-protocol.md): frames, their two transports, spaces as JSON.

Portable by contract: standard library + numpy only, Python >= 3.8, numpy >= 1.17. The env server loads this
package by path inside foreign virtual environments (server.py), so it imports nothing from ``ldm_core`` and its
modules import each other relatively.

* `frames` — the ``<II`` prefix, the JSON header, value encoding, the checks a received header passes, limits.
* `stream` — `FramedSocket`: frames on a stream socket, bounded against a hostile peer.
* `shm` — `SharedChannel`: frames through shared-memory mailboxes to a child server (Linux x86-64).
* `polling` — poll before blocking (`$LDM_ENV_SPIN_US`), and give way to real work.
* `spaces` — gym/gymnasium spaces to JSON and back.
"""

from .frames import (
    DEFAULT_SERVER_MAX_FRAME_MB,
    MAX_FRAME,
    MAX_FRAME_ENV,
    PREFIX,
    PROTOCOL_VERSION,
    ConnectionLost,
    FramingError,
    ProtocolError,
    decode_frame,
    encode_frame,
    max_frame_bytes,
)
from .polling import SPIN_ENV, poll_until, spin_from_env
from .shm import SHARED_MEMORY, TRANSPORT_ENV, SharedChannel
from .spaces import SPACE_TYPES, space_from_json, space_kind, space_to_json
from .stream import FramedSocket, set_send_timeout

__all__ = [
    "DEFAULT_SERVER_MAX_FRAME_MB",
    "MAX_FRAME",
    "MAX_FRAME_ENV",
    "PREFIX",
    "PROTOCOL_VERSION",
    "SHARED_MEMORY",
    "SPACE_TYPES",
    "SPIN_ENV",
    "TRANSPORT_ENV",
    "ConnectionLost",
    "FramedSocket",
    "FramingError",
    "ProtocolError",
    "SharedChannel",
    "decode_frame",
    "encode_frame",
    "max_frame_bytes",
    "poll_until",
    "set_send_timeout",
    "space_from_json",
    "space_kind",
    "space_to_json",
    "spin_from_env",
]
