"""Client side of the env wire protocol: a connection, `RemoteEnv` (a `gymnasium.Env`) and `RemoteVectorEnv`.

`RemoteVectorEnv` autoresets in **SAME_STEP** mode: when a sub-env ends, the step returns its reset observation,
and `info["final_obs"]` / `info["final_info"]` (masked by `info["_final_obs"]`) hold the last observation and info
of the finished episode — exactly Gymnasium's `AutoresetMode.SAME_STEP` convention.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ldm_core.envs import wire
from ldm_core.envs.wire import space_from_json
from ldm_core.errors import PermanentError, TemporaryError
from ldm_core.settings import runtime


class EnvServerError(TemporaryError, RuntimeError):
    """The env server is unreachable: it died, hung past the timeout, or speaks another protocol version."""


class RemoteEnvError(TemporaryError, RuntimeError):
    """The env server answered with an error (a bad action, the env raised); carries its message."""

    def __init__(self, op: str, error: dict[str, Any]) -> None:
        self.op = op
        self.remote_type = error.get("type", "Error")
        self.remote_message = error.get("message", "")
        self.remote_traceback = error.get("traceback", "")
        super().__init__(f"env server error in {op!r}: {self.remote_type}: {self.remote_message}")


class UnknownEnv(PermanentError, RemoteEnvError):
    """The library registers no env of that id (the server's `UnknownEnvId`, or Gymnasium's own lookup errors)."""


# The server's error types (the class names it reports) that are permanent; every other reply is RemoteEnvError.
_REMOTE_ERRORS: dict[str, type[RemoteEnvError]] = {
    name: UnknownEnv
    for name in ("UnknownEnvId", "NameNotFound", "NamespaceNotFound", "VersionNotFound", "DeprecatedEnv")
}


def remote_error(op: str, error: dict[str, Any]) -> RemoteEnvError:
    """The exception for an error reply of the server to `op` (by the type it reports, ldm_core.errors)."""
    return _REMOTE_ERRORS.get(str(error.get("type")), RemoteEnvError)(op, error)


# ------------------------------------------------------------------------------------------------ connections


class Connection:
    """A request/reply channel to one server session. Subclasses provide `_roundtrip`."""

    def __init__(self, name: str, timeout: float | None = None) -> None:
        self.name = name
        self.timeout = runtime().env_timeout if timeout is None else timeout
        self.closed = False
        self.server_info: dict[str, Any] = {}

    def call(self, op: str, value: Any = None, timeout: float | None = None) -> Any:
        """Send one request and return the reply value; raises RemoteEnvError or EnvServerError."""
        if self.closed:
            raise EnvServerError(f"connection to env server {self.name} is closed")
        try:
            reply_op, reply = self._roundtrip(op, value, timeout)
        except wire.ProtocolError as exc:
            self.abort()
            raise EnvServerError(f"env server {self.name} failed during {op!r}: {exc}{self.describe()}") from None
        except OSError as exc:  # a send on a dead socket
            self.abort()
            raise EnvServerError(f"env server {self.name} is gone ({exc}){self.describe()}") from None
        if reply_op == "error":
            raise remote_error(op, reply)
        return reply

    def hello(self) -> dict[str, Any]:
        """Check the server's protocol version; returns its hello info."""
        info = self.call("hello", None, timeout=max(self.timeout, runtime().env_startup_timeout))
        if info.get("protocol") != wire.PROTOCOL_VERSION:
            self.abort()
            raise EnvServerError(
                f"env server {self.name} speaks protocol {info.get('protocol')}, "
                f"this client speaks {wire.PROTOCOL_VERSION}"
            )
        self.server_info = info
        return info

    def describe(self) -> str:
        """Extra context for transport errors (a child server's exit code and stderr); empty by default."""
        return ""

    def _roundtrip(self, op: str, value: Any, timeout: float | None) -> tuple[str, Any]:
        raise NotImplementedError

    def abort(self, graceful: bool = False) -> None:
        """Drop the connection (after a timeout or a broken frame: without waiting for the server)."""
        self.closed = True

    def close(self) -> None:
        """Say goodbye and release the server (idempotent)."""
        if not self.closed:
            try:
                self._roundtrip("close", None, 5.0)
            except (wire.ProtocolError, OSError):
                pass
        self.abort(graceful=True)


class SocketConnection(Connection):
    """A connection over a stream socket (socketpair to a child process, or TCP to a sidecar).

    `spin_us`: how long a receive polls before it blocks (default: $LDM_ENV_SPIN_US if a number, else 0 — a
    remote server's reply crosses a network, see FramedSocket). `mailboxes`: a shared mapping with a child
    server; the frames then go through it and the socket only rings (wire.SharedChannel).
    """

    def __init__(
        self,
        sock: Any,
        name: str,
        timeout: float | None = None,
        on_close: Callable[[bool], None] | None = None,
        describe: Callable[[], str] | None = None,
        spin_us: float | None = None,
        mailboxes: Any = None,
    ) -> None:
        super().__init__(name, timeout)
        spin = (wire.spin_from_env() or 0.0) if spin_us is None else spin_us
        if mailboxes is not None:
            self.framed: Any = wire.SharedChannel(sock, mailboxes, 0, self.timeout, spin * 1e-6)
        else:
            self.framed = wire.FramedSocket(sock, self.timeout, spin * 1e-6)
        self._on_close = on_close
        self._describe = describe

    def describe(self) -> str:
        """The child server's state, when this connection owns one."""
        return self._describe() if self._describe is not None else ""

    def _roundtrip(self, op: str, value: Any, timeout: float | None) -> tuple[str, Any]:
        if timeout is not None and timeout != self.framed.timeout:
            self.framed.set_timeout(timeout)
            try:
                self.framed.send(op, value)
                return self.framed.recv()
            finally:
                self.framed.set_timeout(self.timeout)
        self.framed.send(op, value)
        return self.framed.recv()

    def abort(self, graceful: bool = False) -> None:
        """Close the socket and stop the server process, if we own one (killed at once unless `graceful`)."""
        if not self.closed:
            self.closed = True
            self.framed.close()
            if self._on_close is not None:
                self._on_close(graceful)


class LoopbackConnection(Connection):
    """In-process isolation: every request is framed, decoded and answered by a server `Session` in this process.

    The same bytes as on a socket, without the socket: for tests and debugging.
    """

    def __init__(self, session: Any, name: str) -> None:
        super().__init__(name)
        self.session = session

    def _roundtrip(self, op: str, value: Any, timeout: float | None) -> tuple[str, Any]:
        op, value = _through_frame(op, value)
        return _through_frame(*self.session.handle(op, value))


def _through_frame(op: str, value: Any) -> tuple[str, Any]:
    parts = wire.encode_frame(op, value)
    data = b"".join(bytes(p) for p in parts)
    head_len, _ = wire.PREFIX.unpack_from(data)
    start = wire.PREFIX.size
    return wire.decode_frame(data[start : start + head_len], bytearray(data[start + head_len :]))


# ------------------------------------------------------------------------------------------------ actions


def _as_action(space: spaces.Space, action: Any) -> Any:
    """An action in its wire form: arrays of the space's dtype where the cast is lossless, numpy scalars for 0-d.

    A lossy cast (a float for a Discrete space) is left alone so that the server rejects it with its message.
    """
    if type(action) is int:  # the common Discrete case: sent as a JSON number, received as a Python int
        return action
    if isinstance(space, spaces.Dict) and isinstance(action, dict):
        return {k: _as_action(sub, action[k]) if k in action else None for k, sub in space.spaces.items()}
    if isinstance(space, spaces.Tuple) and isinstance(action, (tuple, list)):
        return tuple(_as_action(sub, a) for sub, a in zip(space.spaces, action, strict=False))
    arr = action if isinstance(action, np.ndarray) else np.asarray(action)
    if (
        space.dtype is not None
        and arr.dtype != space.dtype
        and arr.dtype.kind in "biuf"
        and np.can_cast(arr.dtype, space.dtype, "same_kind")
    ):
        arr = arr.astype(space.dtype)
    return arr[()] if arr.ndim == 0 else arr


def _batch_actions(space: spaces.Space, actions: Any) -> Any:
    """A batch of actions (stacked array, or dict/tuple of stacked arrays) in wire form."""
    if isinstance(space, spaces.Dict):
        return {k: _batch_actions(sub, actions[k]) for k, sub in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        return tuple(_batch_actions(sub, a) for sub, a in zip(space.spaces, actions, strict=False))
    arr = actions if isinstance(actions, np.ndarray) else np.asarray(actions)
    if space.dtype is not None and arr.dtype != space.dtype and np.can_cast(arr.dtype, space.dtype, "same_kind"):
        arr = arr.astype(space.dtype)
    return arr


class _Remote:
    """What RemoteEnv and RemoteVectorEnv share: the connection and the `make` handshake."""

    def _connect(self, connection: Connection, make: dict[str, Any]) -> dict[str, Any]:
        self.connection = connection
        reply = connection.call("make", make, timeout=max(connection.timeout, runtime().env_startup_timeout))
        self.remote_spec: dict[str, Any] = reply["spec"]
        return reply

    def close_connection(self) -> None:
        """Close the sub-envs and release the server (idempotent)."""
        if getattr(self, "connection", None) is not None:
            self.connection.close()


class RemoteEnv(_Remote, gym.Env):
    """A `gymnasium.Env` whose env lives behind an env server (no autoreset: call reset after an episode ends)."""

    def __init__(
        self,
        connection: Connection,
        env_id: str,
        make: dict[str, Any] | None = None,
        seed: int | None = None,
        factory: Callable[[], RemoteEnv] | None = None,
    ) -> None:
        reply = self._connect(connection, dict(make or {}, env_id=env_id, num_envs=1, vector=False))
        self.observation_space = space_from_json(reply["observation_space"])
        self.action_space = space_from_json(reply["action_space"])
        self.metadata = dict(reply["metadata"])
        self.render_mode = reply["render_mode"]
        self._first_seed = seed
        if seed is not None:
            self.action_space.seed(seed)
        entry_point: Any = factory or _no_factory(env_id)  # a factory of this remote env, not a gym EnvCreator
        self.spec = EnvSpec(
            id=env_id,
            entry_point=entry_point,
            max_episode_steps=self.remote_spec.get("max_episode_steps"),
            reward_threshold=self.remote_spec.get("reward_threshold"),
            nondeterministic=self.remote_spec.get("nondeterministic", False),
            disable_env_checker=True,
        )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        """Reset the remote env (the first reset uses the factory's seed if none is given)."""
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        seed = None if seed is None else int(seed)
        super().reset(seed=seed)
        obs, info = self.connection.call("reset", {"seed": seed, "options": options})
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        """One step in one round trip."""
        return tuple(self.connection.call("step", _as_action(self.action_space, action)))

    def render(self) -> Any:
        """The remote env's render() result (an RGB array for render_mode='rgb_array')."""
        return self.connection.call("render")

    def close(self) -> None:
        """Close the env and its server (idempotent)."""
        self.close_connection()


def _no_factory(env_id: str) -> Callable[..., Any]:
    def make(**_: Any) -> Any:
        raise gym.error.Error(f"{env_id} is a remote env: create it with ldm_core.envs.launch.make_env")

    return make


class RemoteVectorEnv(_Remote, VectorEnv):
    """A `gymnasium.vector.VectorEnv` of `num_envs` sub-envs in one env server; one round trip per batched step.

    Autoreset mode: SAME_STEP (see the module docstring).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        connection: Connection,
        env_id: str,
        num_envs: int,
        make: dict[str, Any] | None = None,
        seed: int | None = None,
    ) -> None:
        reply = self._connect(
            connection, dict(make or {}, env_id=env_id, num_envs=num_envs, vector=True, autoreset=True)
        )
        self.num_envs = num_envs
        self.single_observation_space = space_from_json(reply["observation_space"])
        self.single_action_space = space_from_json(reply["action_space"])
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = dict(reply["metadata"], autoreset_mode=AutoresetMode.SAME_STEP)
        self.render_mode = reply["render_mode"]
        self.spec = EnvSpec(
            id=env_id,
            entry_point=_no_factory(env_id),
            max_episode_steps=self.remote_spec.get("max_episode_steps"),
            disable_env_checker=True,
        )
        self._first_seed = seed
        if seed is not None:
            self.action_space.seed(seed)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset all sub-envs (seed s → sub-env i gets s + i); `options["reset_mask"]` resets only some."""
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        if isinstance(seed, (int, np.integer)):
            seed = int(seed)
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        elif seed is not None:
            seed = [None if s is None else int(s) for s in seed]
        if options and "reset_mask" in options:
            options = dict(options, reset_mask=np.asarray(options["reset_mask"], dtype=bool))
        obs, infos = self.connection.call("reset", {"seed": seed, "options": options})
        return obs, self._merge_infos(infos)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every sub-env with its action in one round trip; ended sub-envs are reset in the same step."""
        obs, rewards, terminated, truncated, infos = self.step_raw(actions)
        return obs, rewards, terminated, truncated, self._merge_infos(infos)

    def step_raw(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, list[list[Any]]]:
        """Like `step`, but the infos stay as sent: ``[sub-env index, info]`` pairs for the non-empty ones."""
        return tuple(self.connection.call("step", _batch_actions(self.single_action_space, actions)))

    def _merge_infos(self, infos: list[list[Any]]) -> dict[str, Any]:
        merged: dict[str, Any] = {}
        for i, info in infos:
            merged = self._add_info(merged, info, i)
        return merged

    def render(self) -> Any:
        """The sub-envs' render() results (a tuple, as Gymnasium's vector envs return)."""
        return tuple(self.connection.call("render"))

    def close_extras(self, **kwargs: Any) -> None:
        """Close the sub-envs and their server."""
        self.close_connection()
