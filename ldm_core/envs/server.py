"""The LDM env server: hosts one library's envs behind the wire protocol of docs/env-protocol.md.

Runs inside the library's own interpreter (its venv or its container), so it is portable by contract: standard
library + numpy + the library's gym/gymnasium, Python >= 3.8, numpy >= 1.17, no new syntax. It is started as a
standalone file (``python -c 'runpy.run_path(server.py)' …``) and loads the ``wire`` package from its own directory
by path, so it never imports ``ldm_core``. Legacy gym APIs (0.21: ``done`` + ``seed()``, 0.26) are adapted here, so
a client only ever sees Gymnasium 1.x semantics.

Usage: ``server.py --fd N`` (serve one connection on an inherited socket) or ``server.py --listen tcp://HOST:PORT``
(serve up to ``--max-connections`` connections, each in a child process: the Kubernetes sidecar, on 127.0.0.1 — its
trainer shares the pod's network namespace — with ``--health tcp://:PORT``, a port that speaks nothing, for the
kubelet's probe of the pod address). A request may name only the modules (``--imports``) and wrappers
(``--wrappers``) the server was started with: its library's declaration, never code a peer chooses. ``--shm-fd M`` (with
``--fd``): the frames go through shared memory, the socket only rings (wire.SharedChannel). ``--spin-us N``: after
each reply, poll for the next request for up to N µs before blocking (docs/env-protocol.md, "Waiting for a
reply"). Limits against a hostile or broken peer (docs/env-protocol.md, "Limits"): ``--max-frame-mb``, and for TCP
``--frame-timeout-s``, ``--idle-timeout-s``, ``--max-connections``, ``--step-timeout-s``. No request, however
malformed, ends the server: it gets an error reply, and only a frame that loses the stream (over the limit,
incomplete) closes its connection. Its options are parsed with the standard library's argparse, not the Typer app
of ``ldmctl`` (``ldm_core.cli``): neither Typer nor any other dependency of ldm_core is installed where the server
runs.

Stopping: SIGTERM or SIGINT closes every hosted env and exits with status 0 within a few seconds, also where the
server is PID 1 of its container (the env-library image's ENTRYPOINT), which Linux sends no signal it has no
handler for (docs/env-protocol.md, "Stopping").
"""

import argparse
import ctypes
import importlib
import mmap
import os
import re
import select
import signal
import socket
import struct
import sys
import time
import traceback

import numpy as np

if __package__:
    from . import wire
else:  # run as a file in a foreign interpreter: load the sibling wire package by path
    import importlib.util

    _WIRE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "wire")
    _spec = importlib.util.spec_from_file_location(
        "ldm_env_wire", os.path.join(_WIRE_DIR, "__init__.py"), submodule_search_locations=[_WIRE_DIR]
    )
    if _spec is None or _spec.loader is None:
        raise ImportError("cannot load the wire package from %s" % _WIRE_DIR)
    wire = importlib.util.module_from_spec(_spec)
    sys.modules[_spec.name] = wire  # its modules' relative imports resolve through sys.modules
    _spec.loader.exec_module(wire)

OPS = ("hello", "list", "make", "reset", "step", "render", "close")
FRAME_TIMEOUT_ENV = "LDM_ENV_FRAME_TIMEOUT"  # s a TCP request may take to arrive once begun
IDLE_TIMEOUT_ENV = "LDM_ENV_IDLE_TIMEOUT"  # s a TCP connection may wait for its next request
MAX_CONNECTIONS_ENV = "LDM_ENV_MAX_CONNECTIONS"  # TCP connections served at once
STEP_TIMEOUT_ENV = "LDM_ENV_STEP_TIMEOUT"  # s a TCP reset/step/render may run before its env is ended
DEFAULT_FRAME_TIMEOUT_S = 30.0
DEFAULT_IDLE_TIMEOUT_S = 600.0
DEFAULT_MAX_CONNECTIONS = 16
DEFAULT_STEP_TIMEOUT_S = 300.0
TIMED_OPS = ("reset", "step", "render")  # 'make' may import a library for minutes: no deadline
WATCH_TICK_S = 0.25  # how often the TCP server checks its connections' deadlines
STOP_SIGNALS = ("SIGTERM", "SIGINT")
STOP_EXIT_CODE = 0  # a stop that was asked for and done (envs closed): a success, whichever signal asked
STOP_GRACE_S = 3.0  # s a stopping TCP server gives its connections to close their envs
EVICT_WAIT_S = 1.0  # s a newcomer waits for the process of the idle connection that gives way to be gone
PR_SET_PDEATHSIG = 1  # prctl(2)
_SERVER_PID = [None]  # set by a TCP server before it forks the children that serve its connections


class EnvCallError(Exception):
    """An error raised by the hosted env (or by a bad request); sent to the client with its message."""

    def __init__(self, message, index=None):
        Exception.__init__(self, message)
        self.index = index


class UnknownEnvId(EnvCallError):
    """An env id the library does not register (the client maps this type to a permanent error)."""


class NotDeclared(EnvCallError):
    """A request naming a module or wrapper its server's library does not declare (nothing is imported)."""


def _gym_module(api):
    return importlib.import_module("gymnasium" if api == "gymnasium" else "gym")


def _import_all(modules):
    for name in modules or ():
        importlib.import_module(name)


def _declared(defaults, value, key):
    """The names (modules for "imports", 'module:attr' for "wrappers") a request gives under `key`, each one of
    those the server was started with (`defaults[key]`): a peer can never make the server import other code."""
    names = value.get(key) or []
    if type(names) is not list or any(type(n) is not str for n in names):
        raise EnvCallError("%r takes a list of strings, got %s" % (key, _brief(names)))
    allowed = defaults.get(key) or []
    extra = [n for n in names if n not in allowed]
    if extra:
        raise NotDeclared(
            "%s %s not declared by this server's library (--%s %s)"
            % (key, ", ".join(extra), key, ",".join(allowed) or '""')
        )
    return names


def _resolve(target):
    module, _, attr = target.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def list_env_ids(api="gymnasium", imports=(), ids=(), prefix=None, regex=None, exclude=(), max_envs=None):
    """The registered env ids selected by explicit ids, a prefix and/or a regex, minus `exclude`, sorted, capped."""
    gym = _gym_module(api)
    _import_all(imports)
    registry = gym.envs.registry
    registered = list(registry.keys()) if hasattr(registry, "keys") else [s.id for s in registry.all()]
    chosen = [i for i in ids if i in registered]
    missing = [i for i in ids if i not in registered]
    if missing:
        raise UnknownEnvId("env ids not registered: %s" % ", ".join(missing))
    pattern = re.compile(regex) if regex else None
    for env_id in sorted(registered):
        if (prefix and env_id.startswith(prefix)) or (pattern and pattern.search(env_id)):
            if env_id not in chosen:
                chosen.append(env_id)
    drop = [re.compile(x) for x in exclude or ()]
    chosen = [i for i in chosen if not any(i == x.pattern or x.fullmatch(i) for x in drop)]
    return chosen[:max_envs] if max_envs else chosen


class SubEnv:
    """One hosted env with the Gymnasium 1.x reset/step signature, whatever the library's API."""

    def __init__(self, env, api):
        self.env = env
        self.api = api

    def reset(self, seed=None, options=None):
        """Gymnasium-style reset → (obs, info)."""
        if self.api == "gym21":
            if seed is not None:
                self.env.seed(seed)
            return self.env.reset(), {}
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        """Gymnasium-style step → (obs, reward, terminated, truncated, info)."""
        if self.api == "gym21":
            obs, reward, done, info = self.env.step(action)
            info = dict(info)
            truncated = bool(info.pop("TimeLimit.truncated", False))
            return obs, reward, bool(done) and not truncated, truncated, info
        return self.env.step(action)


def _stack(items):
    first = items[0]
    if isinstance(first, dict):
        return dict((k, _stack([x[k] for x in items])) for k in first)
    if isinstance(first, tuple):
        return tuple(_stack([x[j] for x in items]) for j in range(len(first)))
    if isinstance(first, str):
        return list(items)
    if isinstance(first, np.ndarray):
        return np.array(items, dtype=first.dtype)  # one C-level copy; faster than np.stack for small arrays
    return np.array(items)


def _unstack(batch, i):
    if isinstance(batch, dict):
        return dict((k, _unstack(v, i)) for k, v in batch.items())
    if isinstance(batch, (tuple, list)):
        return tuple(_unstack(v, i) for v in batch)
    return batch[i]


def _registered_limit(registry, env_id):
    """The TimeLimit an env id is registered with (None when it has none)."""
    spec = registry[env_id] if hasattr(registry, "keys") else registry.spec(env_id)
    return getattr(spec, "max_episode_steps", None)


class Session:
    """The state of one client connection: a vector of sub-envs of one env id."""

    def __init__(self, defaults=None):
        self.defaults = defaults or {}
        self.envs = []
        self.api = self.defaults.get("api", "gymnasium")
        self.vector = False
        self.autoreset = False
        self.act_kind = None
        self.act_space = None
        self._last_obs = []
        self._discrete = None

    # -- ops ---------------------------------------------------------------------------------------------------
    def op_hello(self, value):
        """Versions, so the client can refuse an incompatible server; the server's pid and the pid of the process
        the envs run in (a TCP server's child serving this connection, else the server itself)."""
        info = {
            "protocol": wire.PROTOCOL_VERSION,
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "pid": _SERVER_PID[0] or os.getpid(),
            "env_pid": os.getpid(),
        }
        try:
            info["gym"] = "%s %s" % (self.api, _gym_module(self.api).__version__)
        except ImportError as exc:
            info["gym"] = "unavailable: %s" % exc
        return info

    def op_list(self, value):
        """Enumerate env ids: {imports, ids, prefix, regex, exclude, max}."""
        value = dict(self.defaults, **_fields("list", value))
        self.api = value.get("api", self.api)
        return list_env_ids(
            self.api,
            _declared(self.defaults, value, "imports"),
            value.get("ids") or (),
            value.get("prefix"),
            value.get("regex"),
            value.get("exclude"),
            value.get("max"),
        )

    def op_make(self, value):
        """Create `num_envs` sub-envs: {env_id, num_envs, vector, autoreset, api, imports, kwargs, wrappers,
        max_episode_steps} → spaces, spec and metadata."""
        value = dict(self.defaults, **_fields("make", value))
        self._close_envs()
        self.api = value.get("api", "gymnasium")
        imports = _declared(self.defaults, value, "imports")
        wrapper_names = _declared(self.defaults, value, "wrappers")
        gym = _gym_module(self.api)
        _import_all(imports)
        num = int(value.get("num_envs", 1))
        self.vector = bool(value.get("vector", False))
        self.autoreset = bool(value.get("autoreset", False))
        if num < 1 or (num > 1 and not self.vector):
            raise EnvCallError("num_envs must be >= 1 (and 1 for a single env), got %d" % num)
        kwargs = dict(value.get("kwargs") or {})
        if value.get("max_episode_steps"):
            kwargs["max_episode_steps"] = int(value["max_episode_steps"])
        if self.api == "gym26":
            kwargs.setdefault("disable_env_checker", True)
        env_id = value.get("env_id")
        if type(env_id) is not str:
            raise EnvCallError("'make' needs an env_id string, got %s" % _brief(env_id))
        registry = gym.envs.registry
        known = registry.keys() if hasattr(registry, "keys") else [s.id for s in registry.all()]
        if env_id not in known:
            raise UnknownEnvId(
                "unknown env id %r (not registered by %s after importing %s)"
                % (env_id, gym.__name__, ", ".join(imports) or "nothing")
            )
        # the library's default TimeLimit, for an env registered without one (CliffWalking-v1 …)
        default_limit = int(value.get("default_max_episode_steps") or 0)
        if "max_episode_steps" in kwargs or _registered_limit(registry, env_id):
            default_limit = 0
        if default_limit and self.api != "gym21":
            kwargs["max_episode_steps"] = default_limit
        wrappers = [_resolve(w) for w in wrapper_names]
        for _ in range(num):
            env = gym.make(env_id, **kwargs)
            if default_limit and self.api == "gym21":  # gym 0.21's make() passes the kwarg to the env class
                env = gym.wrappers.TimeLimit(env, max_episode_steps=default_limit)
            for wrapper in wrappers:
                env = wrapper(env)
            self.envs.append(SubEnv(env, self.api))
        env = self.envs[0].env
        self._steps = [sub.step if self.api == "gym21" else sub.env.step for sub in self.envs]
        self._step0 = self._steps[0]
        self.act_space = env.action_space
        self.act_kind = wire.space_kind(self.act_space)
        self._discrete = (
            (int(getattr(self.act_space, "start", 0)), int(self.act_space.n)) if self.act_kind == "Discrete" else None
        )
        spec = getattr(env, "spec", None)
        metadata = getattr(env, "metadata", {}) or {}
        return {
            "observation_space": wire.space_to_json(env.observation_space),
            "action_space": wire.space_to_json(env.action_space),
            "spec": {
                "id": env_id,
                "max_episode_steps": default_limit or getattr(spec, "max_episode_steps", None),
                "time_limit_default": bool(default_limit),
                "reward_threshold": getattr(spec, "reward_threshold", None),
                "nondeterministic": bool(getattr(spec, "nondeterministic", False)),
            },
            "metadata": {
                "render_modes": list(metadata.get("render_modes", metadata.get("render.modes", []))),
                "render_fps": metadata.get("render_fps"),
            },
            "render_mode": getattr(env, "render_mode", None),
            "num_envs": num,
        }

    def op_reset(self, value):
        """Reset: {seed: int|list|None, options} → (obs, info) or, for a vector, (stacked obs, infos).

        A vector seed `s` seeds sub-env i with s + i (Gymnasium's rule); `options["reset_mask"]` resets only the
        marked sub-envs, the others report their last observation and an empty info.
        """
        value = _fields("reset", value)
        self._need_envs()
        seed = value.get("seed")
        options = value.get("options")
        if not self.vector:
            return self.envs[0].reset(seed=seed, options=options)
        seeds = (
            seed if isinstance(seed, list) else [None if seed is None else int(seed) + i for i in range(len(self.envs))]
        )
        mask = None
        if options and "reset_mask" in options:
            options = dict(options)
            mask = np.asarray(options.pop("reset_mask"), dtype=bool)
        obs, infos = [], []
        for i, sub in enumerate(self.envs):
            if mask is not None and not mask[i]:
                obs.append(self._last_obs[i])
                continue
            o, info = sub.reset(seed=seeds[i], options=options or None)
            obs.append(o)
            if info:
                infos.append([i, info])
        self._last_obs = obs
        return _stack(obs), infos

    def op_step(self, value):
        """Step every sub-env with its action → single (obs, r, term, trunc, info) or the batched arrays."""
        self._need_envs()
        if not self.vector:
            return list(self._step0(self._check_action(value, None)))
        actions = self._split_actions(value)
        obs, infos, errors = [], [], []
        rewards, terminated, truncated = [], [], []
        autoreset = self.autoreset
        for i, step in enumerate(self._steps):
            try:
                o, r, te, tr, info = step(actions[i])
                if autoreset and (te or tr):
                    final_obs, final_info = o, info
                    o, info = self.envs[i].reset()
                    info = dict(info)
                    info["final_obs"] = final_obs
                    info["final_info"] = final_info
            except Exception as exc:  # the env's own failure: report it, keep serving the other sub-envs
                errors.append("sub-env %d: %s: %s" % (i, type(exc).__name__, exc))
                continue
            obs.append(o)
            rewards.append(r)
            terminated.append(te)
            truncated.append(tr)
            if info:
                infos.append([i, info])
        if errors:
            raise EnvCallError("; ".join(errors))
        self._last_obs = obs
        return [
            _stack(obs),
            np.array(rewards, dtype=np.float64),
            np.array(terminated, dtype=bool),
            np.array(truncated, dtype=bool),
            infos,
        ]

    def _split_actions(self, value):
        """A batch of actions → one action per sub-env, validated (vectorised for Discrete and Box batches)."""
        n = len(self.envs)
        space = self.act_space
        if self.act_kind in ("Discrete", "Box") and isinstance(value, np.ndarray):
            expected = (n,) + tuple(space.shape)
            if value.shape != expected:
                raise EnvCallError(
                    "invalid actions: shape %s, expected %s for %d sub-envs of %s" % (value.shape, expected, n, space)
                )
            if self.act_kind == "Box":
                return list(value)
            start, count = self._discrete
            actions = value.tolist()
            if value.dtype.kind not in "iu" or min(actions) < start or max(actions) >= start + count:
                i = next(i for i, a in enumerate(actions) if type(a) is not int or not start <= a < start + count)
                raise EnvCallError("invalid action (sub-env %d): %r is not in %s" % (i, actions[i], space), i)
            return actions
        return [self._check_action(_unstack(value, i), i) for i in range(n)]

    def op_render(self, value):
        """Render the first sub-env (or all, for a vector)."""
        self._need_envs()
        frames = [sub.env.render() for sub in self.envs]
        return frames if self.vector else frames[0]

    def op_close(self, value):
        """Close every sub-env."""
        self._close_envs()
        return None

    # -- helpers -----------------------------------------------------------------------------------------------
    def _need_envs(self):
        if not self.envs:
            raise EnvCallError("no env made on this connection yet (send 'make' first)")

    def _check_action(self, action, index):
        space = self.act_space
        if self._discrete is not None and type(action) is int:  # hot path: a plain int for a Discrete space
            start, n = self._discrete
            if start <= action < start + n:
                return action
        where = "" if index is None else " (sub-env %d)" % index
        if self.act_kind == "Box":
            if np.shape(action) != tuple(space.shape):
                raise EnvCallError(
                    "invalid action%s: shape %s, expected %s for %s"
                    % (where, np.shape(action), tuple(space.shape), space),
                    index,
                )
            return action
        try:
            ok = space.contains(action)
        except Exception:  # a malformed action may make contains() itself raise
            ok = False
        if not ok:
            raise EnvCallError("invalid action%s: %r is not in %s" % (where, action, space), index)
        return action

    def _close_envs(self):
        for sub in self.envs:
            try:
                sub.env.close()
            except Exception:
                pass
        self.envs = []

    def handle(self, op, value):
        """Run one request; returns (reply op, reply value). Errors become an 'error' reply, never a crash."""
        if op not in OPS:
            return "error", _protocol_error("unknown op %s; the ops are %s" % (_brief(op), ", ".join(OPS)))
        try:
            return "ok", getattr(self, "op_" + op)(value)
        except Exception as exc:
            return "error", {
                "type": type(exc).__name__,
                "message": str(exc),
                "traceback": traceback.format_exc(limit=8),
            }


def _fields(op, value):
    """The fields of a request that takes a JSON object (or nothing)."""
    if value is None:
        return {}
    if type(value) is not dict:
        raise EnvCallError("'%s' takes a JSON object of fields, got %s" % (op, _brief(value)))
    return value


def _protocol_error(message):
    return {"type": "ProtocolError", "message": message, "traceback": ""}


def _brief(value):
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def serve_connection(framed, defaults=None, status=None):
    """Answer requests on one framed connection until 'close' or the peer goes away.

    A malformed request gets an error reply and the next one is served; a frame that loses the stream (over the
    limit, incomplete, a vanished peer) ends this connection only, with an error reply where the peer listens.
    `status` (TCP): the `_Status` of the child process serving the connection, told when a request begins and
    when its reply is sent, so that the server can end a request past its deadline; it shuts the connection down
    at the end (the server holds the socket too).
    """
    session = Session(defaults)
    try:
        while True:
            try:
                op, value = framed.recv()
            except wire.FramingError as exc:  # a peer that is gone does not read it: no harm done
                _send_quietly(framed, "error", _protocol_error(str(exc)))
                return
            except wire.ProtocolError as exc:
                if not _send_quietly(framed, "error", _protocol_error(str(exc))):
                    return
                continue
            if status is not None:
                status.begin(op)
            reply_op, reply = session.handle(op, value)
            sent = _reply(framed, reply_op, reply) if status is None else status.reply(framed, reply_op, reply)
            if not sent or op == "close":
                return
    finally:
        session._close_envs()
        if status is not None:
            _shutdown(framed)
        framed.close()


def _reply(framed, op, value):
    """Send a reply; one with no wire form (an object array, a structure nested too deep) becomes an error reply.
    False when the peer is gone."""
    try:
        framed.send(op, value)
        return True
    except OSError:
        return False
    except Exception as exc:  # raised while encoding, before any byte was sent
        return _send_quietly(
            framed, "error", _protocol_error("the reply has no wire form: %s: %s" % (type(exc).__name__, exc))
        )


def _send_quietly(framed, op, value):
    """Send a message to a peer that may be gone already; whether it went out."""
    try:
        framed.send(op, value)
        return True
    except OSError:
        return False


class StopServer(BaseException):
    """Raised in the main thread by SIGTERM or SIGINT (install_stop_handlers). A BaseException, like
    KeyboardInterrupt, so that no `except Exception` on its way (a request's error reply, an env's own code)
    turns the stop into something else."""


def install_stop_handlers():
    """Make SIGTERM and SIGINT stop the server: the first raises StopServer in the main thread, which closes the
    envs on its way out, and the process exits with STOP_EXIT_CODE; a second one during that cleanup exits at once.

    Explicit handlers, because in its container the server is PID 1, and Linux delivers to PID 1 no signal whose
    action is the default one: without a handler SIGTERM is ignored there, and a pod deletion waits out its whole
    grace period for the SIGKILL.
    """
    stopping = []

    def stop(signum, frame):
        if stopping:
            os._exit(STOP_EXIT_CODE)
        stopping.append(signum)
        raise StopServer(signum)

    for name in STOP_SIGNALS:
        signal.signal(getattr(signal, name), stop)


def _signal_name(signum):
    try:
        return signal.Signals(signum).name
    except ValueError:
        return "signal %s" % signum


def _shutdown(framed):
    """End the connection itself (its peer reads the end), whichever process still holds the socket."""
    try:
        framed.sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


class _Status:
    """What the child process serving one TCP connection is doing, in memory it shares with the server: an
    anonymous shared mapping made before the fork, so that nothing crosses as an object.

    One word, written with one aligned 8-byte store so that the server never reads half of it: since when (µs
    of the system-wide monotonic clock) × 16 + a code — 0 waiting for a request, 1 + the request's index in OPS
    while it is served, REPLYING while its reply is sent. The server reads it to find a request past its
    deadline or the connection idle the longest, and once the child is gone, whether it died in the middle of a
    reply (then no other message can follow on the stream)."""

    REPLYING = 15
    _CODES = dict((op, i + 1) for i, op in enumerate(OPS))
    _WORD = struct.Struct("=q")

    def __init__(self):
        self._mem = mmap.mmap(-1, self._WORD.size)
        self._pack = self._WORD.pack_into
        self._word = 0
        self._set(0)

    def _set(self, code):
        self._word = int(time.monotonic() * 1e6) * 16 + code
        self._pack(self._mem, 0, self._word)

    def begin(self, op):
        """A request `op` arrived (child side)."""
        self._set(self._CODES.get(op, self.REPLYING - 1))

    def reply(self, framed, op, value):
        """Send a request's reply and record it (child side) → whether it went out."""
        self._pack(self._mem, 0, self._word - self._word % 16 + self.REPLYING)  # since the request began
        sent = _reply(framed, op, value)
        self._set(0)
        return sent

    def state(self):
        """(the request being served or None while waiting, since when in monotonic seconds) (server side)."""
        word = self._WORD.unpack_from(self._mem, 0)[0]
        code = word % 16
        op = None if code == 0 else OPS[code - 1] if code <= len(OPS) else "?"
        return op, word // 16 / 1e6

    def cut_mid_reply(self):
        """Whether the child died while it sent a reply (server side, once the child is gone)."""
        return self._WORD.unpack_from(self._mem, 0)[0] % 16 == self.REPLYING


class _Child:
    """One TCP connection and the child process that serves it (its env runs there, so that a request past its
    deadline can be ended with the process, even one hung in C with the GIL held)."""

    def __init__(self, framed):
        self.framed = framed
        self.status = _Status()
        self.pid = None
        self.ending = None  # the error its peer is told once the server ended it


class _Children:
    """The child processes serving TCP connections: at most `max_connections`, reaped between accepts; a
    request past its deadline ends its child, and an idle child gives way to a newcomer.

    The server keeps each connection's socket open until its child is gone, then tells the peer why the server
    ended it (if it did), unless the child died in the middle of a reply."""

    def __init__(self, max_connections):
        self.max_connections = max_connections
        self._by_pid = {}

    def __len__(self):
        return len(self._by_pid)

    def start(self, framed, listener, defaults):
        """Fork a child process that serves `framed` (raises OSError where the system refuses)."""
        child = _Child(framed)
        others = [c.framed for c in self._by_pid.values()]
        server = os.getpid()
        pid = os.fork()
        if pid == 0:
            _serve_in_child(child, server, listener, others, defaults)  # never returns
        child.pid = pid
        try:
            os.setpgid(pid, pid)  # also done in the child: whichever runs first, its group exists before a kill
        except OSError:
            pass
        self._by_pid[pid] = child

    def reap(self):
        """Collect the children that are gone and close their connections → how many."""
        gone = 0
        while self._by_pid:
            try:
                pid, _ = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            child = self._by_pid.pop(pid, None)
            if child is not None:
                gone += 1
                if child.ending is not None and not child.status.cut_mid_reply():
                    _send_quietly(child.framed, "error", child.ending)
                _shutdown(child.framed)
                child.framed.close()
        return gone

    def _end(self, child, error, sig):
        child.ending = error
        try:
            os.killpg(child.pid, sig)  # the child and what its env started
        except OSError:
            try:
                os.kill(child.pid, sig)
            except OSError:
                pass

    def _wait_gone(self, child, seconds):
        """Wait up to `seconds` for `child` to be reaped → whether it was."""
        deadline = time.monotonic() + seconds
        while child.pid in self._by_pid:
            self.reap()
            if child.pid not in self._by_pid or time.monotonic() > deadline:
                break
            time.sleep(0.005)
        return child.pid not in self._by_pid

    def end_overdue(self, step_timeout):
        """Kill each child whose reset/step/render has run longer than `step_timeout` s (SIGKILL: its env may be
        hung in C) → how many; its peer is told StepTimeout once it is reaped."""
        now = time.monotonic()
        ended = 0
        for child in list(self._by_pid.values()):
            op, since = child.status.state()
            if child.ending is None and op in TIMED_OPS and now - since > step_timeout:
                message = (
                    "%r ran longer than the server's --step-timeout-s of %.1f s: the process its env ran in was "
                    "ended and this connection closed; reconnect and make the env again" % (op, step_timeout)
                )
                self._end(child, {"type": "StepTimeout", "traceback": "", "message": message}, signal.SIGKILL)
                sys.stderr.write("ldm env server: %s\n" % message)
                ended += 1
        return ended

    def evict_idle(self):
        """End the child idle the longest (SIGKILL: it is waiting for a request, so nothing is cut), to free a
        slot for a newcomer → whether one is free now."""
        idle = []
        for child in self._by_pid.values():
            op, since = child.status.state()
            if op is None and child.ending is None:
                idle.append((since, child))
        if not idle:
            return False
        since, child = min(idle, key=lambda pair: pair[0])
        message = (
            "closed to serve a new connection: the env server serves at most --max-connections %d and this "
            "one was idle the longest (%.1f s)" % (self.max_connections, time.monotonic() - since)
        )
        self._end(child, {"type": "ConnectionEvicted", "traceback": "", "message": message}, signal.SIGKILL)
        self._wait_gone(child, EVICT_WAIT_S)
        return len(self) < self.max_connections

    def stop(self, grace):
        """SIGTERM every child (each closes its envs), SIGKILL those left after `grace` s → how many there were."""
        self.reap()
        children = list(self._by_pid.values())
        for child in children:
            self._end(child, None, signal.SIGTERM)
        deadline = time.monotonic() + grace
        while self._by_pid and time.monotonic() < deadline:
            if not self.reap():
                time.sleep(0.02)
        for child in list(self._by_pid.values()):
            self._end(child, None, signal.SIGKILL)
        for child in list(self._by_pid.values()):
            self._wait_gone(child, 1.0)
        return len(children)


def _serve_in_child(child, server, listener, others, defaults):
    """The forked child: serve one connection, then exit (never returns into the server's accept loop)."""
    code = 0
    try:
        try:
            os.setpgid(0, 0)
        except OSError:
            pass
        _die_with(server)
        listener.close()
        for framed in others:  # the other connections' sockets: a copy held here would delay their end
            framed.close()
        serve_connection(child.framed, defaults, child.status)
    except StopServer:
        code = STOP_EXIT_CODE
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stderr.flush()
        finally:
            os._exit(code)


def _die_with(server):
    """Have Linux kill this child when the server dies (even by SIGKILL, which no handler sees)."""
    try:
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the server's stop still ends its children
        return
    if os.getppid() != server:  # the server died before the request was in place
        os._exit(128 + signal.SIGKILL)


class TcpLimits:
    """What a TCP connection may take: its largest frame (bytes), how long a frame may take to arrive once begun,
    how long the connection may wait for its next one and how long a reset/step/render may run (seconds), and how
    many connections are served at once."""

    def __init__(self, max_frame, frame_timeout, idle_timeout, max_connections, step_timeout=DEFAULT_STEP_TIMEOUT_S):
        self.max_frame = max_frame
        self.frame_timeout = frame_timeout
        self.idle_timeout = max(idle_timeout, frame_timeout)
        self.max_connections = max_connections
        self.step_timeout = step_timeout


def listen_on(address):
    """A listening socket on `address` (tcp://HOST:PORT). An empty host (or ``[::]``) listens on every address of
    the pod, IPv6 and IPv4 alike (one dual-stack socket), or on every IPv4 address where the kernel has no IPv6."""
    if not address.startswith("tcp://"):
        raise ValueError("an address looks like tcp://HOST:PORT, got %r" % address)
    host, _, port = address[len("tcp://") :].rpartition(":")
    host = host.strip("[]")
    if host in ("", "::"):
        try:
            return _bound(socket.AF_INET6, "::", int(port), dual_stack=True)
        except OSError:
            if host == "::":
                raise
        host = "0.0.0.0"
    return _bound(socket.AF_INET6 if ":" in host else socket.AF_INET, host, int(port))


def _bound(family, host, port, dual_stack=False):
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if dual_stack:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
        sock.bind((host, port))
        sock.listen(64)
    except BaseException:
        sock.close()
        raise
    return sock


def _answer_health(listener):
    """The health port: a connection is accepted and closed at once, nothing read or written. It opens once the
    protocol listener is bound, so a kubelet tcpSocket probe on the pod address passes when the server is up,
    while the protocol itself stays on loopback."""
    try:
        conn, _ = listener.accept()
    except OSError:  # gone before it was accepted
        return
    conn.close()


def _tcp_server(address, defaults, spin, limits, health=None):
    listener = listen_on(address)
    prober = listen_on(health) if health else None
    sys.stderr.write(
        "ldm env server listening on %s%s (at most %d connections, frames up to %d bytes)\n"
        % (address, ", health port %s" % health if health else "", limits.max_connections, limits.max_frame)
    )
    sys.stderr.flush()
    children = _Children(limits.max_connections)
    _SERVER_PID[0] = os.getpid()
    try:  # imported once here, not in every connection's child (hello and make need it)
        _gym_module(defaults["api"])
    except ImportError:  # hello reports it
        pass
    try:
        _accept_forever(listener, defaults, spin, limits, children, prober)
    except StopServer:
        listener.close()
        if prober is not None:
            prober.close()
        ended = children.stop(STOP_GRACE_S)
        sys.stderr.write("ldm env server: %d connection(s) ended\n" % ended)
        raise


def _accept_forever(listener, defaults, spin, limits, children, prober=None):
    """Accept connections and serve each in a child process of its own, at most `limits.max_connections` at once:
    when all are taken, the one idle the longest gives way, and a newcomer finding every one busy gets ServerBusy.
    Between connections, every WATCH_TICK_S, reap the children that are gone and end the requests past
    `limits.step_timeout`. `prober`: the health port's listener, answered in the same loop (no thread)."""
    listener.settimeout(WATCH_TICK_S)
    waited = [listener] + ([prober] if prober is not None else [])
    while True:
        children.end_overdue(limits.step_timeout)
        children.reap()
        try:
            ready = select.select(waited, [], [], WATCH_TICK_S)[0]
            if prober in ready:
                _answer_health(prober)
            if listener not in ready:
                continue
            conn, _ = listener.accept()
        except socket.timeout:
            continue
        except OSError as exc:  # out of file descriptors, a connection reset before it was accepted, ...
            sys.stderr.write("ldm env server: accept failed: %s\n" % exc)
            time.sleep(0.05)
            continue
        try:
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            framed = wire.FramedSocket(conn, limits.frame_timeout, spin, limits.max_frame, limits.idle_timeout)
            wire.set_send_timeout(conn, limits.frame_timeout)  # a peer that stops reading its replies
        except OSError:
            conn.close()
            continue
        children.reap()
        if len(children) >= limits.max_connections and not children.evict_idle():
            _busy(
                framed,
                "the env server already serves %d connections (--max-connections), none of them idle"
                % limits.max_connections,
            )
            continue
        try:
            children.start(framed, listener, defaults)
        except OSError as exc:  # the system refuses another process
            _busy(framed, "cannot serve another connection: %s" % exc)


def _busy(framed, message):
    _send_quietly(framed, "error", {"type": "ServerBusy", "traceback": "", "message": message})
    framed.close()


def _spin_from_env():
    try:
        return wire.spin_from_env() or 0.0  # "auto" is the client launcher's choice: a lone server does not poll
    except ValueError:
        return 0.0


def _number_from_env(name, default):
    value = os.environ.get(name, "").strip()
    return value if value else default


def _positive(kind):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError("%r is not a %s" % (text, kind.__name__)) from None
        if not value > 0:
            raise argparse.ArgumentTypeError("%r must be positive" % text)
        return value

    return parse


def main(argv=None):
    """Command-line entry point of the server."""
    parser = argparse.ArgumentParser(description="LDM env server (docs/env-protocol.md)")
    parser.add_argument("--fd", type=int, help="serve one connection on this inherited socket fd")
    parser.add_argument(
        "--listen", help="tcp://HOST:PORT to accept connections on (a pod's sidecar: 127.0.0.1, its trainer's only)"
    )
    parser.add_argument(
        "--health",
        help="with --listen: tcp://HOST:PORT that accepts and closes connections, speaking nothing (the kubelet's "
        "probe); an empty host is every address of the pod, IPv6 and IPv4",
    )
    parser.add_argument(
        "--api",
        default=os.environ.get("LDM_ENV_API", "gymnasium"),
        choices=["gymnasium", "gym26", "gym21"],
        help="the hosted library's API",
    )
    parser.add_argument(
        "--imports",
        default=os.environ.get("LDM_ENV_IMPORTS", ""),
        help="comma-separated modules to import (they register the envs); a request may name only these",
    )
    parser.add_argument(
        "--wrappers",
        default=os.environ.get("LDM_ENV_WRAPPERS", ""),
        help="comma-separated 'module:Class' wrappers a 'make' request may apply (the library's declared ones)",
    )
    parser.add_argument(
        "--shm-fd",
        type=int,
        help="with --fd: frames go through this shared-memory file's two "
        "mailboxes, the socket is the doorbell (wire.SharedChannel)",
    )
    parser.add_argument(
        "--spin-us",
        type=float,
        default=_spin_from_env(),
        help="µs to poll for the next request before blocking (default: $LDM_ENV_SPIN_US if a number, else 0)",
    )
    parser.add_argument(
        "--max-frame-mb",
        type=_positive(float),
        default=_number_from_env(wire.MAX_FRAME_ENV, wire.DEFAULT_SERVER_MAX_FRAME_MB),
        help="largest request accepted, MiB; a larger one closes its connection (default: $%s, "
        "else %s)" % (wire.MAX_FRAME_ENV, wire.DEFAULT_SERVER_MAX_FRAME_MB),
    )
    parser.add_argument(
        "--frame-timeout-s",
        type=_positive(float),
        default=_number_from_env(FRAME_TIMEOUT_ENV, DEFAULT_FRAME_TIMEOUT_S),
        help="TCP: seconds a request may take to arrive once begun (default: $%s, else %s)"
        % (FRAME_TIMEOUT_ENV, DEFAULT_FRAME_TIMEOUT_S),
    )
    parser.add_argument(
        "--idle-timeout-s",
        type=_positive(float),
        default=_number_from_env(IDLE_TIMEOUT_ENV, DEFAULT_IDLE_TIMEOUT_S),
        help="TCP: seconds a connection may wait for its next request before it is closed "
        "(default: $%s, else %s)" % (IDLE_TIMEOUT_ENV, DEFAULT_IDLE_TIMEOUT_S),
    )
    parser.add_argument(
        "--max-connections",
        type=_positive(int),
        default=_number_from_env(MAX_CONNECTIONS_ENV, DEFAULT_MAX_CONNECTIONS),
        help="TCP: connections served at once; one more gets a ServerBusy error (default: $%s, "
        "else %s)" % (MAX_CONNECTIONS_ENV, DEFAULT_MAX_CONNECTIONS),
    )
    parser.add_argument(
        "--step-timeout-s",
        type=_positive(float),
        default=_number_from_env(STEP_TIMEOUT_ENV, DEFAULT_STEP_TIMEOUT_S),
        help="TCP: seconds a reset, step or render may run; a longer one closes its env, frees its connection's "
        "slot and is answered with a StepTimeout error (default: $%s, else %s)"
        % (STEP_TIMEOUT_ENV, DEFAULT_STEP_TIMEOUT_S),
    )
    args = parser.parse_args(argv)
    install_stop_handlers()
    try:
        _serve(parser, args)
    except StopServer as stop:  # the envs are closed: the serving code's cleanup ran on the way out
        sys.stderr.write("ldm env server: stopped by %s\n" % _signal_name(stop.args[0]))
        sys.stderr.flush()
        sys.exit(STOP_EXIT_CODE)


def _serve(parser, args):
    """Serve what the command line says: one inherited connection (--fd) or a TCP listener (--listen)."""
    defaults = {
        "api": args.api,
        "imports": [m for m in args.imports.split(",") if m],
        "wrappers": [w for w in args.wrappers.split(",") if w],
    }
    spin = max(args.spin_us, 0.0) * 1e-6
    max_frame = wire.max_frame_bytes(args.max_frame_mb)
    if args.health and not args.listen:
        parser.error("--health needs --listen")
    if args.fd is not None:
        sock = socket.socket(fileno=args.fd)
        if args.shm_fd is not None:
            mailboxes = mmap.mmap(args.shm_fd, 0)
            os.close(args.shm_fd)
            serve_connection(wire.SharedChannel(sock, mailboxes, 1, None, spin, max_frame), defaults)
        else:
            serve_connection(wire.FramedSocket(sock, None, spin, max_frame), defaults)
    elif args.listen:
        _tcp_server(
            args.listen,
            defaults,
            spin,
            TcpLimits(max_frame, args.frame_timeout_s, args.idle_timeout_s, args.max_connections, args.step_timeout_s),
            args.health,
        )
    else:
        parser.error("one of --fd or --listen is required")


if __name__ == "__main__":
    main()
