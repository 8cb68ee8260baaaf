"""The live view's server (rtcore.log.live) on loopback: the protocol's messages, a slow client
losing messages and the count of them, and the command lines that start it.

Foxglove's own client on a running loop: tests/test_foxglove_node.py.
"""

from __future__ import annotations

import json
import socket
import struct
import time

import pytest

from rtcore.cli.main import main as rtcore_main
from rtcore.log.live import SUBPROTOCOL, LiveClient, LiveServer


@pytest.fixture
def server():
    srv = LiveServer("127.0.0.1", 0, max_queue=64)
    srv.advertise("/a", "pkg/msg/A", "float64 x\n")
    srv.start()
    yield srv
    srv.close(flush_s=0.0)


def _payload(k: int) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", float(k))


def test_a_client_is_told_the_channels_and_gets_what_it_subscribed_to(server):
    c = LiveClient("127.0.0.1", server.port)
    c.poll(time.monotonic() + 2.0, stop=lambda: bool(c.subscriptions))
    assert c.server_info["op"] == "serverInfo" and c.server_info["name"] == "rtcore"
    assert list(c.channels.values()) == [{"id": 1, "topic": "/a", "encoding": "cdr", "schemaName": "pkg/msg/A",
                                          "schema": "float64 x\n", "schemaEncoding": "ros2msg"}]
    deadline = time.monotonic() + 2.0
    while not server._subscribers.get(1) and time.monotonic() < deadline:    # the subscribe to arrive
        time.sleep(0.01)
    server.publish("/a", [10, 20, 30], [_payload(1), _payload(2), _payload(3)])
    c.poll(time.monotonic() + 2.0, stop=lambda: c.counts["/a"] >= 3)
    assert c.counts["/a"] == 3
    assert c.last["/a"] == (30, _payload(3))                   # log time u64 and the CDR payload
    # A channel advertised later reaches connected clients too.
    server.advertise("/b", "pkg/msg/B", "int32 y\n")
    c.poll(time.monotonic() + 2.0, stop=lambda: len(c.channels) == 2)
    assert c.channels[2]["topic"] == "/b"
    c.close()
    assert server.stats()["sent"] == 3 and server.stats()["dropped"] == 0


def test_a_client_that_does_not_read_loses_the_oldest_messages_counted(server):
    stalled = LiveClient("127.0.0.1", server.port)
    stalled.poll(time.monotonic() + 2.0, stop=lambda: bool(stalled.subscriptions))
    deadline = time.monotonic() + 2.0
    while not server._subscribers.get(1) and time.monotonic() < deadline:
        time.sleep(0.01)
    big = b"\x00\x01\x00\x00" + bytes(60000)
    t0 = time.monotonic()
    n = 2000
    for k in range(n):
        server.publish("/a", [k], [big])                       # never waits for the client
    publish_s = time.monotonic() - t0
    time.sleep(0.3)
    st = server.stats()
    assert st["dropped"] > 0 and st["sent"] + st["dropped"] + st["queued"] == n and st["queued"] <= 64
    assert publish_s < 5.0
    # What it reads later is the newest: the oldest were dropped.
    stalled.poll(time.monotonic() + 5.0, stop=lambda: stalled.counts["/a"] >= st["sent"] + st["queued"])
    assert stalled.last["/a"][0] == n - 1
    stalled.close()


def test_not_a_websocket_upgrade_is_refused(server):
    s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
    assert s.recv(100).startswith(b"HTTP/1.1 400")
    s.close()


def test_the_subprotocol_is_answered(server):
    s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
              b"Sec-WebSocket-Protocol: " + SUBPROTOCOL.encode() + b"\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(4096)
    # RFC 6455's own example key and accept value.
    assert b"Sec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=" in head
    assert f"Sec-WebSocket-Protocol: {SUBPROTOCOL}".encode() in head
    s.close()


def test_live_on_the_command_lines(capsys, tmp_path):
    assert rtcore_main(["sim", "--duration", "0.1", "--live", "0"]) == 2
    assert "--live needs --wall-clock" in capsys.readouterr().err
    for bad in ("70000", "host:x", "localhost:-1"):
        assert rtcore_main(["sim", "--wall-clock", "--duration", "0.1", "--live", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "argument --live" in err[0], err
    # A port already taken: one line naming it.
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        assert rtcore_main(["sim", "--wall-clock", "--duration", "0.1", "--live", str(port)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--live 127.0.0.1:{port}: cannot listen" in err[0], err
    finally:
        taken.close()


def test_a_live_run_without_a_log_serves_and_counts(capsys):
    # rtcore sim --wall-clock --live without --log: the writer process serves, writes no file.
    assert rtcore_main(["sim", "--wall-clock", "--duration", "0.3", "--live", "0", "--json"]) == 0
    out = capsys.readouterr()
    assert "live view on ws://127.0.0.1:" in out.err
    assert json.loads(out.out)["cycles"] > 0
