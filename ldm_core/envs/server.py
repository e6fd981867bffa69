"""The LDM env server: hosts one library's envs behind the wire protocol of docs/env-protocol.md.

Runs inside the library's own interpreter (its venv or its container), so it is portable by contract: standard
library + numpy + the library's gym/gymnasium, Python >= 3.8, numpy >= 1.17, no new syntax. It is started as a
standalone file (``python -c 'runpy.run_path(server.py)' …``) and loads ``protocol.py`` from its own directory by
path, so it never imports ``ldm_core``. Legacy gym APIs (0.21: ``done`` + ``seed()``, 0.26) are adapted here, so a
client only ever sees Gymnasium 1.x semantics.

Usage: ``server.py --fd N`` (serve one connection on an inherited socket) or ``server.py --listen tcp://HOST:PORT``
(serve any number of connections, one thread each: the Kubernetes sidecar). ``--shm-fd M`` (with ``--fd``): the
frames go through shared memory, the socket only rings (protocol.SharedChannel). ``--spin-us N``: after each reply,
poll for the next request for up to N µs before blocking (docs/env-protocol.md, "Waiting for a reply").
"""

import argparse
import importlib
import mmap
import os
import re
import socket
import sys
import threading
import traceback

import numpy as np

if __package__:
    from . import protocol
else:  # run as a file in a foreign interpreter: load the sibling protocol module by path
    import importlib.util

    _spec = importlib.util.spec_from_file_location(
        "ldm_env_protocol", os.path.join(os.path.dirname(os.path.abspath(__file__)), "protocol.py"))
    protocol = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(protocol)


class EnvCallError(Exception):
    """An error raised by the hosted env (or by a bad request); sent to the client with its message."""

    def __init__(self, message, index=None):
        Exception.__init__(self, message)
        self.index = index


def _gym_module(api):
    return importlib.import_module("gymnasium" if api == "gymnasium" else "gym")


def _import_all(modules):
    for name in modules or ():
        importlib.import_module(name)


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
        raise EnvCallError("env ids not registered: %s" % ", ".join(missing))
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
        """Versions, so the client can refuse an incompatible server."""
        info = {"protocol": protocol.PROTOCOL_VERSION, "python": sys.version.split()[0], "numpy": np.__version__,
                "pid": os.getpid()}
        try:
            info["gym"] = "%s %s" % (self.api, _gym_module(self.api).__version__)
        except ImportError as exc:
            info["gym"] = "unavailable: %s" % exc
        return info

    def op_list(self, value):
        """Enumerate env ids: {imports, ids, prefix, regex, exclude, max}."""
        value = dict(self.defaults, **(value or {}))
        self.api = value.get("api", self.api)
        return list_env_ids(self.api, value.get("imports"), value.get("ids") or (), value.get("prefix"),
                            value.get("regex"), value.get("exclude"), value.get("max"))

    def op_make(self, value):
        """Create `num_envs` sub-envs: {env_id, num_envs, vector, autoreset, api, imports, kwargs, wrappers,
        max_episode_steps} → spaces, spec and metadata."""
        value = dict(self.defaults, **(value or {}))
        self._close_envs()
        self.api = value.get("api", "gymnasium")
        gym = _gym_module(self.api)
        _import_all(value.get("imports"))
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
        env_id = value["env_id"]
        registry = gym.envs.registry
        known = registry.keys() if hasattr(registry, "keys") else [s.id for s in registry.all()]
        if env_id not in known:
            raise EnvCallError("unknown env id %r (not registered by %s after importing %s)"
                               % (env_id, gym.__name__, ", ".join(value.get("imports") or []) or "nothing"))
        wrappers = [_resolve(w) for w in value.get("wrappers") or ()]
        for _ in range(num):
            env = gym.make(env_id, **kwargs)
            for wrapper in wrappers:
                env = wrapper(env)
            self.envs.append(SubEnv(env, self.api))
        env = self.envs[0].env
        self._steps = [sub.step if self.api == "gym21" else sub.env.step for sub in self.envs]
        self._step0 = self._steps[0]
        self.act_space = env.action_space
        self.act_kind = protocol.space_kind(self.act_space)
        self._discrete = (int(getattr(self.act_space, "start", 0)), int(self.act_space.n)) \
            if self.act_kind == "Discrete" else None
        spec = getattr(env, "spec", None)
        metadata = getattr(env, "metadata", {}) or {}
        return {
            "observation_space": protocol.space_to_json(env.observation_space),
            "action_space": protocol.space_to_json(env.action_space),
            "spec": {"id": env_id,
                     "max_episode_steps": getattr(spec, "max_episode_steps", None),
                     "reward_threshold": getattr(spec, "reward_threshold", None),
                     "nondeterministic": bool(getattr(spec, "nondeterministic", False))},
            "metadata": {"render_modes": list(metadata.get("render_modes", metadata.get("render.modes", []))),
                         "render_fps": metadata.get("render_fps")},
            "render_mode": getattr(env, "render_mode", None),
            "num_envs": num,
        }

    def op_reset(self, value):
        """Reset: {seed: int|list|None, options} → (obs, info) or, for a vector, (stacked obs, infos).

        A vector seed `s` seeds sub-env i with s + i (Gymnasium's rule); `options["reset_mask"]` resets only the
        marked sub-envs, the others report their last observation and an empty info.
        """
        value = value or {}
        self._need_envs()
        seed = value.get("seed")
        options = value.get("options")
        if not self.vector:
            return self.envs[0].reset(seed=seed, options=options)
        seeds = seed if isinstance(seed, list) else [None if seed is None else int(seed) + i
                                                      for i in range(len(self.envs))]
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
        return [_stack(obs), np.array(rewards, dtype=np.float64), np.array(terminated, dtype=bool),
                np.array(truncated, dtype=bool), infos]

    def _split_actions(self, value):
        """A batch of actions → one action per sub-env, validated (vectorised for Discrete and Box batches)."""
        n = len(self.envs)
        space = self.act_space
        if self.act_kind in ("Discrete", "Box") and isinstance(value, np.ndarray):
            expected = (n,) + tuple(space.shape)
            if value.shape != expected:
                raise EnvCallError("invalid actions: shape %s, expected %s for %d sub-envs of %s"
                                   % (value.shape, expected, n, space))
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
                raise EnvCallError("invalid action%s: shape %s, expected %s for %s"
                                   % (where, np.shape(action), tuple(space.shape), space), index)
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
        method = getattr(self, "op_" + op, None)
        if method is None:
            return "error", {"type": "ProtocolError", "message": "unknown op %r" % op, "traceback": ""}
        try:
            return "ok", method(value)
        except Exception as exc:
            return "error", {"type": type(exc).__name__, "message": str(exc),
                             "traceback": traceback.format_exc(limit=8)}


def serve_connection(framed, defaults=None):
    """Answer requests on one framed connection until 'close' or the peer goes away."""
    session = Session(defaults)
    try:
        while True:
            try:
                op, value = framed.recv()
            except protocol.ConnectionLost:
                return
            except protocol.ProtocolError as exc:  # a malformed frame: say why, then drop the connection
                framed.send("error", {"type": "ProtocolError", "message": str(exc), "traceback": ""})
                return
            reply_op, reply = session.handle(op, value)
            try:
                framed.send(reply_op, reply)
            except protocol.ProtocolError as exc:  # a reply value with no wire form
                framed.send("error", {"type": "ProtocolError", "message": str(exc), "traceback": ""})
            if op == "close":
                return
    finally:
        session._close_envs()
        framed.close()


def _tcp_server(address, defaults, spin):
    host, _, port = address[len("tcp://"):].rpartition(":")
    listener = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind((host.strip("[]") or "0.0.0.0", int(port)))
    listener.listen(64)
    sys.stderr.write("ldm env server listening on %s\n" % address)
    sys.stderr.flush()
    while True:
        conn, _ = listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        worker = threading.Thread(target=serve_connection, args=(protocol.FramedSocket(conn, None, spin), defaults))
        worker.daemon = True
        worker.start()


def _spin_from_env():
    try:
        return protocol.spin_from_env() or 0.0  # "auto" is the client launcher's choice: a lone server does not poll
    except ValueError:
        return 0.0


def main(argv=None):
    """Command-line entry point of the server."""
    parser = argparse.ArgumentParser(description="LDM env server (docs/env-protocol.md)")
    parser.add_argument("--fd", type=int, help="serve one connection on this inherited socket fd")
    parser.add_argument("--listen", help="tcp://HOST:PORT to accept connections on")
    parser.add_argument("--api", default=os.environ.get("LDM_ENV_API", "gymnasium"),
                        choices=["gymnasium", "gym26", "gym21"], help="the hosted library's API")
    parser.add_argument("--imports", default=os.environ.get("LDM_ENV_IMPORTS", ""),
                        help="comma-separated modules to import (they register the envs)")
    parser.add_argument("--shm-fd", type=int, help="with --fd: frames go through this shared-memory file's two "
                                                   "mailboxes, the socket is the doorbell (protocol.SharedChannel)")
    parser.add_argument("--spin-us", type=float, default=_spin_from_env(),
                        help="µs to poll for the next request before blocking (default: $LDM_ENV_SPIN_US if a "
                             "number, else 0)")
    args = parser.parse_args(argv)
    defaults = {"api": args.api, "imports": [m for m in args.imports.split(",") if m]}
    spin = max(args.spin_us, 0.0) * 1e-6
    if args.fd is not None:
        sock = socket.socket(fileno=args.fd)
        if args.shm_fd is not None:
            mailboxes = mmap.mmap(args.shm_fd, 0)
            os.close(args.shm_fd)
            serve_connection(protocol.SharedChannel(sock, mailboxes, 1, None, spin), defaults)
        else:
            serve_connection(protocol.FramedSocket(sock, None, spin), defaults)
    elif args.listen:
        _tcp_server(args.listen, defaults, spin)
    else:
        parser.error("one of --fd or --listen is required")


if __name__ == "__main__":
    main()
