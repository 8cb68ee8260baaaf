"""The live view: the log's channels served over the Foxglove WebSocket protocol
(``foxglove.websocket.v1``), so that the Foxglove app (or any client of that protocol)
connects to a running controller and plots it as it runs.

The server is a thread of the recorder's writer process (rtcore.log.writer), never of the
control process: the writer hands it each batch of encoded messages (``publish``), the
server thread sends them. Each client has a bounded queue of outgoing messages; when a
client reads more slowly than the loop produces, the oldest queued messages are dropped
and counted (``stats``: per client and in total), so a slow client costs neither the
writer nor the loop anything but the copy into its queue.

The protocol, as the server speaks it: a WebSocket (RFC 6455) upgrade offering the
subprotocol ``foxglove.websocket.v1``; then ``serverInfo`` and ``advertise`` (one channel
per topic: encoding ``cdr``, schema encoding ``ros2msg``, the message definition as text);
the client's ``subscribe`` / ``unsubscribe``; binary MessageData frames (opcode 1, the
subscription id u32, the log time u64 in Unix ns, the CDR payload). Stdlib only.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import hashlib
import json
import selectors
import socket
import struct
import threading
import time

SUBPROTOCOL = "foxglove.websocket.v1"
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
_OP_TEXT, _OP_BINARY, _OP_CLOSE, _OP_PING, _OP_PONG = 0x1, 0x2, 0x8, 0x9, 0xA
_MESSAGE_DATA = 0x01
_MAX_REQUEST = 16384          # bytes of an HTTP upgrade request
_MAX_CLIENT_FRAME = 1 << 20   # a client's control message (JSON) larger than this: disconnect


def _frame(opcode: int, payload: bytes) -> bytes:
    n = len(payload)
    if n < 126:
        head = struct.pack("!BB", 0x80 | opcode, n)
    elif n < 65536:
        head = struct.pack("!BBH", 0x80 | opcode, 126, n)
    else:
        head = struct.pack("!BBQ", 0x80 | opcode, 127, n)
    return head + payload


class _Client:
    def __init__(self, sock: socket.socket, addr, max_queue: int):
        self.sock = sock
        self.addr = f"{addr[0]}:{addr[1]}"
        self.inbuf = bytearray()
        self.handshaken = False
        self.out = collections.deque()         # frames (bytes) not yet sent
        self.control = collections.deque()     # control-plane frames: never dropped
        self.partial = memoryview(b"")
        self.max_queue = max_queue
        self.subs: dict[int, int] = {}         # subscription id -> channel id
        self.sent = 0
        self.dropped = 0
        self.fragments = bytearray()
        self.closing = False


class LiveServer:
    """Foxglove WebSocket server of the log's channels (see the module docstring).

    ``advertise(topic, schema_name, msgdef)`` before or while clients are connected;
    ``publish(topic, log_ns, datas)`` from the writer's thread; ``close()`` at the end.
    ``max_queue``: messages queued per client before the oldest are dropped."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, name: str = "rtcore", max_queue: int = 4096):
        self.host, self.port = host, port
        self.name = name
        self.max_queue = int(max_queue)
        self._lock = threading.Lock()
        self._channels: dict[str, dict] = {}            # topic -> advertised channel
        self._subscribers: dict[int, list] = {}         # channel id -> [(client, subscription id)]
        self._clients: dict[int, _Client] = {}          # fileno -> client
        self._totals = {"clients": 0, "sent": 0, "dropped": 0}
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = False
        self.session_id = str(time.time_ns())

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> tuple[str, int]:
        """Listen and start the server thread; returns the (host, port) bound (port 0: any).
        OSError if the address cannot be bound."""
        fam = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        ls = socket.socket(fam, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            ls.bind((self.host, self.port))
            ls.listen(8)
        except OSError:
            ls.close()
            raise
        ls.setblocking(False)
        self._listener = ls
        self.port = ls.getsockname()[1]
        self._sel.register(ls, selectors.EVENT_READ, "accept")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="rtcore-live", daemon=True)
        self._thread.start()
        return self.host, self.port

    def close(self, flush_s: float = 1.0) -> None:
        """Send what is queued (up to ``flush_s``), then close every connection."""
        deadline = time.monotonic() + flush_s
        while time.monotonic() < deadline:
            with self._lock:
                busy = any(c.out or c.control or len(c.partial) for c in self._clients.values() if c.handshaken)
            if not busy:
                break
            time.sleep(0.01)
        self._stop = True
        self._wake()
        if self._thread is not None:
            self._thread.join(5.0)
        for c in list(self._clients.values()):
            self._drop_client(c)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(self._wake_r)
        if self._listener is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(self._listener)
            self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        self._sel.close()

    def stats(self) -> dict:
        """{address, clients (ever connected), sent, dropped, queued}: messages sent, dropped
        and still queued, over every client (published = sent + dropped + queued)."""
        with self._lock:
            t = dict(self._totals, queued=0)
            for c in self._clients.values():
                t["sent"] += c.sent
                t["dropped"] += c.dropped
                t["queued"] += len(c.out)
        return {"address": f"{self.host}:{self.port}", **t}

    # -- the writer's side ---------------------------------------------------------------------
    def advertise(self, topic: str, schema_name: str, msgdef: str, encoding: str = "cdr",
                  schema_encoding: str = "ros2msg") -> int:
        with self._lock:
            if topic in self._channels:
                return self._channels[topic]["id"]
            ch = {"id": len(self._channels) + 1, "topic": topic, "encoding": encoding, "schemaName": schema_name,
                  "schema": msgdef, "schemaEncoding": schema_encoding}
            self._channels[topic] = ch
            msg = _frame(_OP_TEXT, json.dumps({"op": "advertise", "channels": [ch]}).encode())
            for c in self._clients.values():
                if c.handshaken:
                    c.control.append(msg)
        self._wake()
        return ch["id"]

    def publish(self, topic: str, log_ns, datas) -> None:
        """Queue ``datas`` (CDR payloads) with their log times for every subscriber of ``topic``."""
        ch = self._channels.get(topic)
        subs = self._subscribers.get(ch["id"]) if ch is not None else None
        if not subs:
            return
        times = log_ns.tolist() if hasattr(log_ns, "tolist") else list(log_ns)
        woke = False
        with self._lock:
            for client, sub_id in list(subs):
                q = client.out
                was_empty = not q and not len(client.partial)
                for t, d in zip(times, datas):
                    if len(q) >= client.max_queue:
                        q.popleft()
                        client.dropped += 1
                    q.append(_frame(_OP_BINARY, struct.pack("<BIQ", _MESSAGE_DATA, sub_id, t) + d))
                woke = woke or was_empty
        if woke:
            self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            self._wake_w.send(b"\0")

    # -- the server thread -------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop:
            for key, mask in self._sel.select(timeout=0.5):
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    with contextlib.suppress(BlockingIOError, OSError):
                        self._wake_r.recv(4096)
                else:
                    c = key.data
                    if mask & selectors.EVENT_READ:
                        self._read(c)
                    if mask & selectors.EVENT_WRITE and c.sock.fileno() in self._clients:
                        self._write(c)
            with self._lock:
                clients = list(self._clients.values())
            for c in clients:          # queued by publish: try to send, watch for writability
                if c.sock.fileno() in self._clients:
                    self._write(c)

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = _Client(sock, addr, self.max_queue)
        with self._lock:
            self._clients[sock.fileno()] = c
            self._totals["clients"] += 1
        self._sel.register(sock, selectors.EVENT_READ, c)

    def _drop_client(self, c: _Client) -> None:
        with self._lock:
            if self._clients.pop(c.sock.fileno(), None) is None:
                return
            for ch_id in set(c.subs.values()):
                self._subscribers[ch_id] = [s for s in self._subscribers.get(ch_id, []) if s[0] is not c]
            self._totals["sent"] += c.sent
            self._totals["dropped"] += c.dropped
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.unregister(c.sock)
        c.sock.close()

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop_client(c)
            return
        c.inbuf += data
        if not c.handshaken:
            self._handshake(c)
            return
        self._parse_frames(c)

    def _handshake(self, c: _Client) -> None:
        end = c.inbuf.find(b"\r\n\r\n")
        if end < 0:
            if len(c.inbuf) > _MAX_REQUEST:
                self._drop_client(c)
            return
        head = bytes(c.inbuf[:end]).decode("latin-1").split("\r\n")
        del c.inbuf[:end + 4]
        headers = {}
        for line in head[1:]:
            k, _, v = line.partition(":")
            headers[k.strip().lower()] = v.strip()
        key = headers.get("sec-websocket-key")
        if not head[0].startswith("GET ") or "websocket" not in headers.get("upgrade", "").lower() or not key:
            with contextlib.suppress(OSError):
                c.sock.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            self._drop_client(c)
            return
        accept = base64.b64encode(hashlib.sha1(key.encode() + _GUID).digest()).decode()
        offered = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",")]
        proto = f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n" if SUBPROTOCOL in offered else ""
        reply = ("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 f"Sec-WebSocket-Accept: {accept}\r\n{proto}\r\n").encode()
        info = {"op": "serverInfo", "name": self.name, "capabilities": [], "supportedEncodings": [],
                "metadata": {}, "sessionId": self.session_id}
        with self._lock:
            c.control.append(reply)
            c.control.append(_frame(_OP_TEXT, json.dumps(info).encode()))
            c.control.append(_frame(_OP_TEXT, json.dumps({"op": "advertise",
                                                           "channels": list(self._channels.values())}).encode()))
            c.handshaken = True
        if c.inbuf:
            self._parse_frames(c)

    def _parse_frames(self, c: _Client) -> None:
        buf = c.inbuf
        while True:
            if len(buf) < 2:
                return
            b0, b1 = buf[0], buf[1]
            n, off = b1 & 0x7F, 2
            if n == 126:
                if len(buf) < 4:
                    return
                n, off = struct.unpack_from("!H", buf, 2)[0], 4
            elif n == 127:
                if len(buf) < 10:
                    return
                n, off = struct.unpack_from("!Q", buf, 2)[0], 10
            if n > _MAX_CLIENT_FRAME or not b1 & 0x80:      # too large, or unmasked: not a client
                self._drop_client(c)
                return
            if len(buf) < off + 4 + n:
                return
            mask = buf[off:off + 4]
            payload = bytes(b ^ mask[i % 4] for i, b in enumerate(buf[off + 4:off + 4 + n]))
            del buf[:off + 4 + n]
            opcode, fin = b0 & 0x0F, b0 & 0x80
            if opcode == 0:
                c.fragments += payload
                if not fin:
                    continue
                payload, opcode = bytes(c.fragments[1:]), c.fragments[0]
                c.fragments = bytearray()
            elif not fin:
                c.fragments = bytearray([opcode]) + payload
                continue
            if opcode == _OP_CLOSE:
                with contextlib.suppress(OSError):
                    c.sock.send(_frame(_OP_CLOSE, payload[:2]))
                self._drop_client(c)
                return
            if opcode == _OP_PING:
                with self._lock:
                    c.control.append(_frame(_OP_PONG, payload))
            elif opcode == _OP_TEXT:
                self._on_text(c, payload)

    def _on_text(self, c: _Client, payload: bytes) -> None:
        try:
            msg = json.loads(payload)
        except ValueError:
            return
        op = msg.get("op") if isinstance(msg, dict) else None
        with self._lock:
            ids = {ch["id"] for ch in self._channels.values()}
            if op == "subscribe":
                for s in msg.get("subscriptions", []):
                    sub_id, ch_id = s.get("id"), s.get("channelId")
                    if not isinstance(sub_id, int) or ch_id not in ids or sub_id in c.subs:
                        continue
                    c.subs[sub_id] = ch_id
                    self._subscribers.setdefault(ch_id, []).append((c, sub_id))
            elif op == "unsubscribe":
                for sub_id in msg.get("subscriptionIds", []):
                    ch_id = c.subs.pop(sub_id, None)
                    if ch_id is not None:
                        self._subscribers[ch_id] = [s for s in self._subscribers.get(ch_id, [])
                                                    if not (s[0] is c and s[1] == sub_id)]

    def _write(self, c: _Client) -> None:
        while True:
            if not len(c.partial):
                with self._lock:
                    if c.control:
                        nxt = c.control.popleft()
                    elif c.out and c.handshaken:
                        nxt = c.out.popleft()
                        c.sent += 1
                    else:
                        nxt = None
                if nxt is None:
                    self._watch(c, write=False)
                    return
                c.partial = memoryview(nxt)
            try:
                n = c.sock.send(c.partial)
            except BlockingIOError:
                self._watch(c, write=True)
                return
            except OSError:
                self._drop_client(c)
                return
            c.partial = c.partial[n:]
            if len(c.partial):
                self._watch(c, write=True)
                return

    def _watch(self, c: _Client, *, write: bool) -> None:
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.modify(c.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if write else 0), c)


# -- a client of the protocol (tests, rtcore bench --live-client) ---------------------------------
class LiveClient:
    """A minimal client of the protocol (stdlib): connects, reads ``serverInfo`` and the
    channels advertised, subscribes to ``topics`` (None: all) and counts the MessageData it
    receives per topic. ``read_delay_s``: sleep this long after each read (a slow client)."""

    def __init__(self, host: str, port: int, *, timeout_s: float = 10.0):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        key = base64.b64encode(hashlib.sha1(str(time.time_ns()).encode()).digest()[:16]).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
        self.buf = bytearray()
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed the connection during the upgrade")
            self.buf += chunk
        head, _, rest = bytes(self.buf).partition(b"\r\n\r\n")
        if not head.startswith(b"HTTP/1.1 101") or SUBPROTOCOL.encode() not in head:
            raise ConnectionError(f"not a {SUBPROTOCOL} server: {head.splitlines()[0]!r}")
        self.buf = bytearray(rest)
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.subscriptions: dict[int, str] = {}      # subscription id -> topic
        self.counts: collections.Counter = collections.Counter()
        self.last: dict[str, tuple[int, bytes]] = {}   # topic -> (log time, payload) of the last message

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = hashlib.sha1(payload + str(time.time_ns()).encode()).digest()[:4]
        n = len(payload)
        head = struct.pack("!BB", 0x80 | opcode, 0x80 | n) if n < 126 else struct.pack("!BBH", 0x80 | opcode, 0xFE, n)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def _frame(self) -> tuple[int, bytes] | None:
        """The next frame (opcode, payload), or None when the server closed the connection."""
        while True:
            if len(self.buf) >= 2:
                n, off = self.buf[1] & 0x7F, 2
                if n == 126 and len(self.buf) >= 4:
                    n, off = struct.unpack_from("!H", self.buf, 2)[0], 4
                elif n == 127 and len(self.buf) >= 10:
                    n, off = struct.unpack_from("!Q", self.buf, 2)[0], 10
                if (n < 126 or off > 2) and len(self.buf) >= off + n:
                    opcode, payload = self.buf[0] & 0x0F, bytes(self.buf[off:off + n])
                    del self.buf[:off + n]
                    return opcode, payload
            chunk = self.sock.recv(65536)
            if not chunk:
                return None
            self.buf += chunk

    def poll(self, until_s: float, *, read_delay_s: float = 0.0, topics=None, stop=None) -> None:
        """Read until ``until_s`` (monotonic) or the connection ends, subscribing as channels
        are advertised. ``stop()``: end early when it returns True."""
        while time.monotonic() < until_s and not (stop is not None and stop()):
            self.sock.settimeout(max(0.01, min(0.5, until_s - time.monotonic())))
            try:
                got = self._frame()
            except TimeoutError:
                continue
            except OSError:
                return
            if got is None:
                return
            opcode, payload = got
            if opcode == _OP_TEXT:
                msg = json.loads(payload)
                if msg.get("op") == "serverInfo":
                    self.server_info = msg
                elif msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                        if topics is None or ch["topic"] in topics:
                            sub_id = len(self.subscriptions) + 1
                            self.subscriptions[sub_id] = ch["topic"]
                            new.append({"id": sub_id, "channelId": ch["id"]})
                    if new:
                        self._send(_OP_TEXT, json.dumps({"op": "subscribe", "subscriptions": new}).encode())
            elif opcode == _OP_BINARY and payload[:1] == bytes([_MESSAGE_DATA]):
                sub_id, log_ns = struct.unpack_from("<IQ", payload, 1)
                topic = self.subscriptions.get(sub_id, "?")
                self.counts[topic] += 1
                self.last[topic] = (log_ns, payload[13:])
            elif opcode == _OP_PING:
                self._send(_OP_PONG, payload)
            elif opcode == _OP_CLOSE:
                return
            if read_delay_s:
                time.sleep(read_delay_s)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._send(_OP_CLOSE, b"\x03\xe8")
        self.sock.close()


def client_main(argv=None) -> int:
    """``python -m rtcore.log.live HOST:PORT [SECONDS] [READ_DELAY_MS]``: subscribe to every
    channel for SECONDS (default 10) and print {topic: messages} as JSON (rtcore bench
    --live-client runs it as a process of its own, away from the control process)."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    host, _, port = args[0].rpartition(":")
    seconds = float(args[1]) if len(args) > 1 else 10.0
    delay = float(args[2]) / 1000.0 if len(args) > 2 else 0.0
    deadline = time.monotonic() + seconds
    client = None
    while client is None:
        try:
            client = LiveClient(host or "127.0.0.1", int(port))
        except OSError:
            if time.monotonic() > deadline:
                print(json.dumps({"error": f"no server at {args[0]}"}))
                return 1
            time.sleep(0.1)
    client.poll(deadline, read_delay_s=delay)
    client.close()
    print(json.dumps({"messages": dict(client.counts)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(client_main())
