"""A peer of an env server that runs inside an env-library image (standard library + numpy + the server's own `wire`
package, loaded by path as server.py loads it), for the tiers that test who can reach a sidecar's server.

`python -c SCRIPT use HOST PORT`: hello, make CartPole-v1, reset, step — what the pod's own trainer does.
`python -c SCRIPT attack HOST PORT HEALTH`: what another pod can do: dial the protocol port, and on the health port
send a hello, garbage and 200 connections. Each prints one JSON line of what happened.
"""

from __future__ import annotations

from ldm_core.images import SERVER_INSTALL_DIR

# What `use` prints where the server serves its trainer: every op answered, an undeclared import refused.
SERVED = {"connect": "ok", "hello": "ok", "make": "ok", "reset": "ok", "step": "ok", "undeclared": "NotDeclared"}
_BODY = """\
import importlib.util, json, socket, sys
d = WIRE_DIR
spec = importlib.util.spec_from_file_location("ldm_env_wire", d + "/__init__.py", submodule_search_locations=[d])
wire = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = wire
spec.loader.exec_module(wire)


def dial(host, port):
    try:
        return socket.create_connection((host, port), timeout=10)
    except OSError as exc:
        return type(exc).__name__


def use(host, port):
    sock = dial(host, port)
    if isinstance(sock, str):
        return {"connect": sock}
    framed = wire.FramedSocket(sock, 60)
    out = {"connect": "ok"}
    for op, value in [("hello", None), ("make", {"env_id": "CartPole-v1"}), ("reset", {"seed": 0}), ("step", 0)]:
        framed.send(op, value)
        reply, body = framed.recv()
        out[op] = reply if reply == "ok" else body.get("type")
    framed.send("make", {"env_id": "CartPole-v1", "imports": ["os"]})
    reply, body = framed.recv()
    out["undeclared"] = body.get("type") if reply == "error" else reply
    framed.close()
    return out


def silent(sock, data):
    sock.settimeout(10)
    try:
        sock.sendall(data)
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    finally:
        sock.close()


def attack(host, port, health):
    out = {"protocol": use(host, port)}
    hello = b"".join(wire.encode_frame("hello"))
    for name, data in (("health_hello", hello), ("health_garbage", b"\\xff" * 4096)):
        sock = dial(host, health)
        out[name] = sock if isinstance(sock, str) else ("silent" if silent(sock, data) else "answered")
    held = [dial(host, health) for _ in range(200)]
    out["health_flood"] = sum(not isinstance(s, str) for s in held)
    for s in held:
        if not isinstance(s, str):
            s.close()
    return out


mode, host = sys.argv[1], sys.argv[2].strip("[]")
ports = [int(p) for p in sys.argv[3:]]
print(json.dumps(use(host, *ports) if mode == "use" else attack(host, *ports)), flush=True)
"""
SCRIPT = _BODY.replace("WIRE_DIR", repr(SERVER_INSTALL_DIR + "/wire"), 1)
