"""The shared-memory transport to a child server: frames through two mailboxes, the socket as doorbell."""

from __future__ import annotations

import mmap
import os
import socket
import threading
import time

import numpy as np
import pytest

from ldm_core.envs import wire

pytestmark = pytest.mark.skipif(
    not wire.SHARED_MEMORY or not hasattr(os, "memfd_create"), reason="the shared-memory transport is Linux x86-64 only"
)


@pytest.fixture
def channels():
    """A client and a server end over one socketpair and one memfd, each end with its own mapping."""
    made = []

    def make(size: int = 1 << 20, client_spin: float = 0.0, server_spin: float = 0.0, timeout: float = 5.0):
        fd = os.memfd_create("ldm-test", os.MFD_CLOEXEC)
        os.ftruncate(fd, size)
        a, b = socket.socketpair()
        client = wire.SharedChannel(a, mmap.mmap(fd, size), 0, timeout, client_spin)
        server = wire.SharedChannel(b, mmap.mmap(fd, size), 1, None, server_spin)
        os.close(fd)
        made.extend([client, server])
        return client, server

    yield make
    for channel in made:
        channel.close()


def _echo(server: wire.SharedChannel, count: int, delay_s: float = 0.0) -> threading.Thread:
    def run():
        for _ in range(count):
            op, value = server.recv()
            time.sleep(delay_s)
            server.send("ok", value)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("spin", [0.0, 0.002])  # blocking on the doorbell / polling the mailbox first
def test_frames_round_trip_through_the_mailboxes(channels, spin):
    client, server = channels(client_spin=spin, server_spin=spin)
    worker = _echo(server, 300)
    for k in range(300):
        value = [np.full((k % 7 + 1, 3), k, np.float32), np.arange(k % 5), {"k": k, "t": (1, "x")}, []]
        client.send("step", value)
        op, echoed = client.recv()
        assert op == "ok" and echoed[2] == {"k": k, "t": (1, "x")} and echoed[3] == []
        np.testing.assert_array_equal(echoed[0], value[0])
        np.testing.assert_array_equal(echoed[1], value[1])
        echoed[0][0, 0] = -1  # a fresh, writable copy: the mailbox is not touched
    worker.join(timeout=10)
    assert not worker.is_alive()


def test_a_sleeping_reader_is_woken_by_the_doorbell(channels, monkeypatch):
    monkeypatch.setattr(wire.SharedChannel, "RECHECK_S", 5.0)  # so only the doorbell can wake it in time
    client, server = channels()
    worker = _echo(server, 1, delay_s=0.25)
    start = time.perf_counter()
    client.send("step", np.ones(2))
    assert client.recv()[0] == "ok"
    assert time.perf_counter() - start < 2.0
    worker.join(timeout=10)


def test_a_dead_peer_is_reported_not_waited_for(channels, monkeypatch):
    monkeypatch.setattr(wire.SharedChannel, "RECHECK_S", 5.0)
    client, server = channels(timeout=30.0)
    client.send("step", np.ones(2))
    threading.Timer(0.2, server.close).start()
    start = time.perf_counter()
    with pytest.raises(wire.ConnectionLost, match="closed by peer"):
        client.recv()
    assert time.perf_counter() - start < 2.0


def test_a_silent_peer_times_out(channels):
    client, _ = channels(timeout=0.3)
    client.send("step", np.ones(2))
    start = time.perf_counter()
    with pytest.raises(wire.ConnectionLost, match="no answer within 0.3s"):
        client.recv()
    assert time.perf_counter() - start < 2.0


def test_a_frame_larger_than_the_mailbox_is_refused_by_name(channels):
    client, _ = channels(size=2 * 8192)
    with pytest.raises(wire.ProtocolError, match="does not fit the shared mailbox.*LDM_ENV_TRANSPORT=socket"):
        client.send("step", np.zeros(4096, np.float64))
