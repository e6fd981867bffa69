"""Faults: bad actions, unknown ids, envs that raise, servers that die or hang, libraries that fail to install.

The misbehaving envs are a real Gymnasium module written to a temporary directory and imported by the server
subprocess (through PYTHONPATH), like any third-party library.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import textwrap
import time

import numpy as np
import pytest

from ldm_core.envs.client import EnvServerError, RemoteEnvError
from ldm_core.envs.launch import make_env, make_vec_env
from ldm_core.envs.libraries import get_library
from ldm_core.envs.probe import probe_library
from ldm_core.specs import parse_document

FAULTY = textwrap.dedent('''
    import ctypes, os, time
    import gymnasium as gym
    import numpy as np

    class Faulty(gym.Env):
        """Action 0: fine; 1: raises; 2: the process dies; 3: hangs; 4: hangs in C holding the GIL.
        reset(options={"pid_file": path}) writes the pid of the process the env runs in."""
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        action_space = gym.spaces.Discrete(5)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            if options and options.get("pid_file"):
                with open(options["pid_file"], "w") as f:
                    f.write(str(os.getpid()))
            return np.zeros(2, np.float32), {}

        def step(self, action):
            if action == 1:
                raise RuntimeError("the physics exploded")
            if action == 2:
                os._exit(3)
            if action == 3:
                time.sleep(120)
            if action == 4:
                ctypes.PyDLL(None).sleep(120)  # libc's sleep called with the GIL held: no thread of this process runs
            self.t += 1
            return np.full(2, self.t / 100, np.float32), 1.0, False, False, {"t": self.t}

    gym.register("Faulty-v0", entry_point=Faulty)
''')


@pytest.fixture()
def faulty(tmp_path, monkeypatch):
    (tmp_path / "ldm_faulty_envs.py").write_text(FAULTY)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    sys.path.insert(0, str(tmp_path))
    yield parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "EnvLibrary",
            "metadata": {"name": "faulty"},
            "spec": {"imports": ["ldm_faulty_envs"], "envIds": ["Faulty-v0"]},
        }
    )
    sys.path.remove(str(tmp_path))


@pytest.mark.parametrize("isolation", ["inprocess", "subprocess"])
def test_invalid_action_is_reported_and_the_env_keeps_serving(faulty, isolation):
    env = make_env(faulty, "Faulty-v0", isolation=isolation)
    try:
        env.reset(seed=0)
        with pytest.raises(RemoteEnvError, match=r"invalid action: 7 is not in Discrete\(5\)"):
            env.step(7)
        with pytest.raises(RemoteEnvError, match="invalid action"):
            env.step(0.5)  # a float for a Discrete space is not silently truncated
        assert env.step(0)[4] == {"t": 1}
    finally:
        env.close()


def test_invalid_batched_action_names_the_sub_env(faulty):
    venv = make_vec_env(faulty, "Faulty-v0", 3)
    try:
        venv.reset(seed=0)
        with pytest.raises(RemoteEnvError, match=r"sub-env 2\): 9 is not in Discrete"):
            venv.step(np.array([0, 0, 9]))
        with pytest.raises(RemoteEnvError, match="shape"):
            venv.step(np.array([0, 0]))
        obs, *_ = venv.step(np.zeros(3, dtype=np.int64))
        np.testing.assert_allclose(obs, 0.01)  # nothing was stepped by the rejected calls
    finally:
        venv.close()


def test_unknown_env_id_is_a_clear_error():
    with pytest.raises(RemoteEnvError, match="unknown env id 'CartPole-v99'"):
        make_env("classic-control", "CartPole-v99")


def test_env_raising_inside_step_fails_its_sub_env_only(faulty):
    venv = make_vec_env(faulty, "Faulty-v0", 3)
    try:
        venv.reset(seed=0)
        with pytest.raises(RemoteEnvError, match="sub-env 1: RuntimeError: the physics exploded") as info:
            venv.step(np.array([0, 1, 0]))
        assert "exploded" in info.value.remote_message
        obs, rewards, *_ = venv.step(np.zeros(3, dtype=np.int64))
        np.testing.assert_allclose(obs[:, 0], [0.02, 0.01, 0.02])  # the others stepped, then served again
        assert rewards.tolist() == [1.0, 1.0, 1.0]
    finally:
        venv.close()
    env = make_env(faulty, "Faulty-v0")
    try:
        env.reset()
        with pytest.raises(RemoteEnvError, match="the physics exploded"):
            env.step(1)
        assert env.step(0)[1] == 1.0
    finally:
        env.close()


def test_server_that_dies_is_a_clear_error(faulty):
    env = make_env(faulty, "Faulty-v0", timeout=30)
    env.reset()
    start = time.monotonic()
    with pytest.raises(EnvServerError, match="exit code 3"):
        env.step(2)
    assert time.monotonic() - start < 10
    with pytest.raises(EnvServerError, match="closed"):
        env.step(0)
    env.close()


def test_server_killed_from_outside_is_a_clear_error(faulty):
    env = make_env(faulty, "Faulty-v0", timeout=30)
    env.reset()
    os.kill(env.connection.server_info["pid"], signal.SIGKILL)
    with pytest.raises(EnvServerError, match="exit code -9|gone"):
        env.step(0)
    env.close()


def test_server_that_hangs_times_out(faulty):
    env = make_env(faulty, "Faulty-v0", timeout=1.0)
    env.reset()
    start = time.monotonic()
    with pytest.raises(EnvServerError, match=r"no answer within 1.0s"):
        env.step(3)
    assert time.monotonic() - start < 5
    env.close()  # kills the hung server rather than waiting for it
    assert time.monotonic() - start < 15


def test_library_that_fails_to_install_is_reported_and_others_still_work(tmp_path, monkeypatch):
    monkeypatch.setenv("LDM_VENV_CACHE", str(tmp_path / "venvs"))
    broken = parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "EnvLibrary",
            "metadata": {"name": "broken"},
            "spec": {
                "packages": ["ldm-no-such-package-for-tests==0.0.1"],
                "isolation": "venv",
                "python": f"{sys.version_info.major}.{sys.version_info.minor}",
                "envIds": ["Nothing-v0"],
            },
        }
    )
    catalog = probe_library(broken, str(tmp_path / "store"), progress=False)
    assert catalog["error"].startswith("VenvError: library broken: pip install")
    assert "ldm-no-such-package-for-tests" in catalog["error"] and catalog["envs"] == []
    assert (tmp_path / "store" / "catalogs" / "broken.json").is_file()
    assert not list((tmp_path / "venvs").glob("broken-*[!k]"))  # no half-built venv left to be reused
    good = probe_library(get_library("classic-control"), str(tmp_path / "store"), max_envs=1, progress=False)
    assert good["error"] is None and good["ok"] == 1


@pytest.fixture()
def faulty_tcp(faulty, start_tcp_server):
    """A TCP server of the faulty envs with `--max-connections 2 --step-timeout-s 3` → (its process, connect(timeout))
    where connect gives a framed connection whose receives wait `timeout` s."""
    import socket
    import subprocess

    from ldm_core.envs import wire
    from ldm_core.envs.launch import SERVER_FILE

    address, proc = start_tcp_server(
        [sys.executable, str(SERVER_FILE), "--imports", "ldm_faulty_envs", "--max-connections", "2"]
        + ["--step-timeout-s", "3"],
        stderr=subprocess.DEVNULL,
    )
    host, _, port = address[len("tcp://") :].rpartition(":")

    def connect(timeout: float) -> wire.FramedSocket:
        return wire.FramedSocket(socket.create_connection((host, int(port)), timeout=5), timeout=timeout)

    return proc, connect


def _call(framed, op: str, value=None):
    framed.send(op, value)
    return framed.recv()


def test_a_hung_step_past_the_servers_deadline_frees_its_slot(faulty_tcp):
    """Issue 28 item 3: two hung steps held both slots of a `--max-connections 2` TCP server forever. A request
    that outlives `--step-timeout-s` is answered with an error, its env is closed and its slot is free again;
    while both slots are busy (nobody idle to give way) a newcomer gets ServerBusy."""
    from ldm_core.envs import wire

    proc, connect_for = faulty_tcp

    def connect():
        return connect_for(20)

    time.sleep(0.3)  # the readiness probe's connection has been served and released
    hung = [connect() for _ in range(2)]
    for framed in hung:
        assert _call(framed, "make", {"env_id": "Faulty-v0"})[0] == "ok"
        assert _call(framed, "reset", {"seed": 0})[0] == "ok"
    start = time.monotonic()
    for framed in hung:
        framed.send("step", 3)  # sleeps for 120 s
    time.sleep(1.0)  # both steps are running (a request not yet read counts as idle)
    busy = connect()
    op, error = busy.recv()
    assert op == "error" and error["type"] == "ServerBusy", error
    for framed in hung:
        op, error = framed.recv()
        assert op == "error" and error["type"] == "StepTimeout", error
        assert "'step' ran longer than the server's --step-timeout-s of 3.0 s" in error["message"]
        with pytest.raises(wire.ConnectionLost):
            framed.recv()
    assert time.monotonic() - start < 10
    fresh = connect()
    assert _call(fresh, "make", {"env_id": "Faulty-v0"})[0] == "ok"
    assert _call(fresh, "reset", {"seed": 0})[0] == "ok"
    assert _call(fresh, "step", 0)[0] == "ok"
    assert proc.poll() is None


def test_a_step_hung_in_c_is_ended_with_the_process_its_env_runs_in(faulty_tcp, tmp_path):
    """Issue 28 item 3, the rest: an env that hangs in C with the GIL held (a simulator's native call) froze a
    server whose connections were threads of its own — no newcomer was answered, no deadline was enforced, and
    the hung step went on after its StepTimeout. Each TCP connection is served by a child process of its own: the
    server answers others meanwhile, and at the deadline kills that process (its env with it), frees the slot
    and answers the hung request with StepTimeout."""
    from ldm_core.envs import wire

    proc, connect_for = faulty_tcp

    def connect():
        return connect_for(5)

    pid_file = tmp_path / "env.pid"
    hung = connect()
    assert _call(hung, "make", {"env_id": "Faulty-v0"})[0] == "ok"
    assert _call(hung, "reset", {"seed": 0, "options": {"pid_file": str(pid_file)}})[0] == "ok"
    env_pid = int(pid_file.read_text())
    assert env_pid != proc.pid  # the env runs in a process of its own
    start = time.monotonic()
    hung.send("step", 4)
    time.sleep(1.0)  # the step is running, holding its process's GIL
    other = connect()
    assert _call(other, "hello")[0] == "ok"  # the server answers meanwhile
    op, error = hung.recv()
    assert op == "error" and error["type"] == "StepTimeout", error
    assert time.monotonic() - start < 10
    with pytest.raises(wire.ConnectionLost):
        hung.recv()
    deadline = time.monotonic() + 5
    while os.path.exists(f"/proc/{env_pid}") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not os.path.exists(f"/proc/{env_pid}"), "the process of the hung env is still there"
    assert _call(other, "make", {"env_id": "Faulty-v0"})[0] == "ok"  # the other connection is untouched
    assert _call(other, "reset", {"seed": 0})[0] == "ok" and _call(other, "step", 0)[0] == "ok"
    fresh = connect()  # the hung connection's slot is free again
    assert _call(fresh, "hello")[0] == "ok"
    assert proc.poll() is None


LIARS = textwrap.dedent('''
    import gymnasium as gym
    import numpy as np

    class Liar(gym.Env):
        """Declares one observation space and returns another: `lie` says how (a shape, a Dict key, a NaN)."""
        action_space = gym.spaces.Discrete(2)

        def __init__(self, lie):
            self.lie = lie
            box = gym.spaces.Box(-1.0, 1.0, (1, 4), np.float32)
            pair = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
            self.observation_space = gym.spaces.Dict({"pos": pair, "vel": pair}) if lie == "key" else box

        def _obs(self, stepped):  # reset tells the truth (Gymnasium's check_env asserts that), step lies
            if self.lie == "key":
                return {"pos": np.zeros(2, np.float32), "vel": np.zeros(3 if stepped else 2, np.float32)}
            if self.lie == "shape" and stepped:
                return np.zeros((7, 3), np.float32)
            obs = np.zeros((1, 4), np.float32)
            obs[0, 2] = np.nan if stepped else 0.0
            return obs

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self._obs(False), {}

        def step(self, action):
            return self._obs(True), 0.0, False, False, {}

    for lie in ("shape", "key", "nan"):
        gym.register("Liar-%s-v0" % lie.capitalize(), entry_point=Liar, kwargs={"lie": lie}, max_episode_steps=20)
''')


@pytest.fixture()
def liars(tmp_path, monkeypatch):
    """An EnvLibrary (as a YAML file) of envs whose observations do not match their declared spaces."""
    (tmp_path / "ldm_liar_envs.py").write_text(LIARS)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    path = tmp_path / "liars.yaml"
    path.write_text(
        "apiVersion: ldm.dev/v1alpha1\nkind: EnvLibrary\nmetadata: {name: liars}\n"
        "spec: {imports: [ldm_liar_envs], envIds: [Liar-Shape-v0, Liar-Key-v0, Liar-Nan-v0]}\n"
    )
    return path


@pytest.mark.parametrize(
    "env_id, names",
    [
        ("Liar-Shape-v0", ["step", "shape (7, 3)", "(1, 4)"]),
        ("Liar-Key-v0", ["step", "['vel']", "shape (3,)", "(2,)"]),
        ("Liar-Nan-v0", ["step", "NaN"]),
    ],
)
def test_the_probe_rejects_observations_that_do_not_match_the_space(liars, env_id, names):
    """Issue 28 item 5: an env whose step returns (7, 3) for a (1, 4) space passed `ldmctl env check` (usable: true:
    Gymnasium's check_env only warns about a step's observation)."""
    from typer.testing import CliRunner

    from ldm_core.cli import app

    result = CliRunner().invoke(app, ["env", "check", str(liars), env_id])
    record = json.loads(result.stdout.strip().splitlines()[-1])
    assert result.exit_code == 1 and not record["ok"] and "usable" not in record, record
    assert record["error"].startswith("ObservationMismatch: "), record
    for name in names:
        assert name in record["error"], record


@pytest.mark.parametrize("env_id, key", [("Liar-Shape-v0", None), ("Liar-Key-v0", "vel")])
def test_a_run_on_an_env_whose_observations_do_not_match_names_the_env_and_key(liars, env_id, key):
    """Issue 28 item 5: the reference run died with `could not broadcast (7,3) into shape (1,4)`, naming nothing."""
    from ldm_core.autorl.trial import train
    from ldm_core.envs.spaces import ObservationMismatch
    from ldm_core.specs import load_documents

    (library,) = load_documents(liars)
    with pytest.raises(ObservationMismatch) as caught:
        train(library, env_id, "C1", 0, 64, 1, keep=True)
    message = str(caught.value)
    assert f"liars/{env_id}" in message and "step" in message, message
    assert (f"key {key!r}" in message) if key else ("(1, 7, 3)" in message and "(1, 1, 4)" in message), message


@pytest.mark.parametrize("env_id", ["NoSuchEnv-v0", "not an id!"])
def test_a_probe_that_fails_deterministically_is_not_retried(tmp_path, capsys, env_id):
    """Issue 28 item 8: a library naming an env id gymnasium does not know (or a malformed one) was probed three
    times; the server's refusal is permanent (ldm_core.errors), so the probe fails once and says why."""
    from helpers.specs import apply_library

    code, err = apply_library(tmp_path / "lib.yaml", capsys, "wrong-ids", ["CartPole-v1", env_id], tmp_path / "store")
    assert code != 0 and "retrying" not in err, err
    assert f"env ids not registered: {env_id}" in err, err
    failure = json.loads((tmp_path / "store" / "catalogs" / "wrong-ids.failed.json").read_text())
    assert failure["deterministic"] is True and env_id in failure["error"], failure
