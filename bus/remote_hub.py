"""The fallback bus server's engine: one thread serving every python-can-remote client.

The clients are python-can's `remote` interface (python-can-remote), unchanged: each opens a
WebSocket, asks for a bus (`bus_request`, with its `can_filters` and `receive_own_messages`)
and then sends and receives frames in the protocol's binary form (its JSON form works too).
Here, unlike python-can-remote's own server (two threads and a python-can bus per client),
one selector loop reads every client, routes the frames and writes each client's frames out
in one send per wake-up, so that a bus of 30 nodes costs one thread, not 60 contending for the
interpreter.

With an `Arbiter` the clients' frames share one bit-timed bus (bus/arbiter.py): a frame
reaches the others when its last bit is sent. Each CAN node of a client (the node in its
frames' ids, `id >> 5`) has a transmit queue of its own, as each drive of a rack has its own
CAN controller, so a rack of drives in one process arbitrates as separate nodes.

A frame joins its node's transmit queue at the moment its sender stamped it (python-can's
`timestamp`, wall clock, set when it was handed over), not when this loop got to read it:
the frames read in one wake-up are queued in the order of those moments, so that a server
the host stalled does not turn a node's steady traffic into one burst that overflows its
queue. A stamp that is missing, in the future, or more than BACKDATE_MAX_S old counts as now.

Without an `Arbiter`, a frame reaches the others at once, as on python-can's `virtual` bus.
A client's filters drop the frames it does not want here, as a CAN controller's acceptance
filters do in hardware. A client that does not read keeps at most
OUT_BUFFER_MAX bytes waiting here, and its socket's send buffer in the kernel; further frames
for it are dropped and counted under its address, as a receive FIFO overruns.
"""

from __future__ import annotations

import base64
import hashlib
import json
import selectors
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import can
from rhc_hil.bus.arbiter import Arbiter
from rhc_hil.bus.wire_bus import compile_filters, filters_pass

WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
BINARY_PROTOCOL, JSON_PROTOCOL = "can.binary+json.v1", "can.json.v1"
FRAME_HEADER = struct.Struct(">BdIBB")   # type 1, timestamp, arbitration id, dlc, flags
BINARY_MESSAGE = 1
EXTENDED, REMOTE, ERROR, FD, BRS, ESI = 0x1, 0x2, 0x4, 0x8, 0x10, 0x20
OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x1, 0x2, 0x8, 0x9, 0xA
REQUEST_MAX = 16384            # bytes of an HTTP upgrade request
MESSAGE_MAX = 65536            # bytes of one WebSocket message from a client
OUT_BUFFER_MAX = 1 << 20       # bytes waiting for a client that does not read
# each client's socket send buffer (the kernel doubles it; without it the kernel would grow it
# to megabytes): what waits for a client in the kernel, on top of OUT_BUFFER_MAX
SEND_BUFFER_BYTES = 1 << 16
# frames that finish within this of each other are handed on together, up to this late (their
# time stamps stay their last bits'): one wake-up and one send per client for a burst, not per
# frame (a classic 8-byte frame takes 0.25 ms at 500 kbit/s)
WAKE_GRANULARITY_S = 0.001
IDLE_WAKE_S = 0.2
BACKDATE_MAX_S = 0.5           # a sender's stamp older than this is not believed
LATE_ADMISSION_S = 0.02        # frames read this long after their stamp are counted


def accept_key(key: str) -> str:
    """The Sec-WebSocket-Accept value for a client's Sec-WebSocket-Key (RFC 6455)."""
    return base64.b64encode(hashlib.sha1(key.encode("ascii") + WS_GUID).digest()).decode()


def ws_frame(opcode: int, payload: bytes) -> bytes:
    """One unmasked WebSocket frame (a server's frames are never masked)."""
    length = len(payload)
    if length <= 125:
        head = bytes((0x80 | opcode, length))
    elif length <= 0xFFFF:
        head = struct.pack(">BBH", 0x80 | opcode, 126, length)
    else:
        head = struct.pack(">BBQ", 0x80 | opcode, 127, length)
    return head + payload


def unmask(payload: bytes | bytearray | memoryview, mask: bytes) -> bytes:
    """A client frame's payload XORed with its 4-byte mask, word-wide rather than byte by byte."""
    n = len(payload)
    if n == 0:
        return b""
    key = int.from_bytes((mask * (n // 4 + 1))[:n], "little")
    return (int.from_bytes(payload, "little") ^ key).to_bytes(n, "little")


def message_bytes(msg: can.Message) -> bytes:
    """A frame in the protocol's binary form."""
    flags = ((EXTENDED if msg.is_extended_id else 0) | (REMOTE if msg.is_remote_frame else 0)
             | (ERROR if msg.is_error_frame else 0) | (FD if msg.is_fd else 0)
             | (BRS if msg.bitrate_switch else 0) | (ESI if msg.error_state_indicator else 0))
    return FRAME_HEADER.pack(BINARY_MESSAGE, msg.timestamp, msg.arbitration_id, msg.dlc, flags) + bytes(msg.data)


def message_from_bytes(data: bytes) -> can.Message | None:
    """A frame from the protocol's binary form; None if it is not one."""
    if len(data) < FRAME_HEADER.size or data[0] != BINARY_MESSAGE:
        return None
    _, timestamp, arbitration_id, dlc, flags = FRAME_HEADER.unpack_from(data)
    return can.Message(timestamp=timestamp, arbitration_id=arbitration_id, dlc=dlc,
                       is_extended_id=bool(flags & EXTENDED), is_remote_frame=bool(flags & REMOTE),
                       is_error_frame=bool(flags & ERROR), is_fd=bool(flags & FD),
                       bitrate_switch=bool(flags & BRS), error_state_indicator=bool(flags & ESI),
                       data=data[FRAME_HEADER.size:], check=False)


def message_event(msg: can.Message) -> bytes:
    """A frame as the protocol's JSON `message` event."""
    payload = {"timestamp": msg.timestamp, "arbitration_id": msg.arbitration_id, "is_extended_id": msg.is_extended_id,
               "is_remote_frame": msg.is_remote_frame, "is_error_frame": msg.is_error_frame, "dlc": msg.dlc,
               "data": list(msg.data)}
    if msg.is_fd:
        payload.update(is_fd=True, bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator)
    return json.dumps({"type": "message", "payload": payload}).encode()


class ClientError(ValueError):
    """A client broke the protocol: it is told why, then disconnected."""


@dataclass
class Client:
    """One connection: its bytes in and out, and, once it has asked for the bus, its node."""

    sock: socket.socket
    address: str
    inbox: bytearray = field(default_factory=bytearray)
    outbox: bytearray = field(default_factory=bytearray)
    upgraded: bool = False
    binary: bool = True
    ident: int | None = None         # its number, once it has asked for the bus
    queues: dict = field(default_factory=dict)  # its CAN node (id >> 5) -> the arbiter's node number
    filters: list = field(default_factory=list)
    accepts: dict = field(default_factory=dict)  # (id, extended) -> whether its filters pass it
    receive_own: bool = False
    closing: bool = False
    writing: bool = False            # registered for EVENT_WRITE: its socket's buffer was full
    fragments: bytearray | None = None
    fragment_opcode: int = 0


class RemoteHub:
    """A python-can-remote server on one bus, in one thread (see the module's docstring).

    `arbiter` None delivers every frame at once; `on_report` is called with the bus's
    figures every `report_every_s` and when the hub stops."""

    def __init__(self, host: str, port: int, channel_info: str, arbiter: Arbiter | None = None,
                 fd: bool = False, on_report: Callable[[dict], None] | None = None,
                 report_every_s: float = 1.0) -> None:
        self.arbiter, self.fd, self.channel_info = arbiter, fd, channel_info
        self.on_report, self.report_every_s = on_report, report_every_s
        self.listener = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET,
                                             backlog=64)
        self.listener.setblocking(False)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.clients: dict[int, Client] = {}      # by socket file number
        self.by_client: dict[int, Client] = {}    # the clients that asked for the bus, by number
        self.queue_owner: dict[int, tuple[Client, int]] = {}  # arbiter node -> (client, CAN node)
        self._next_client = 0
        self.refused: dict[str, int] = {}          # frames not put on the bus, by cause
        self._incoming: list[tuple[float, int, int, can.Message]] = []  # read in this wake-up
        self.dropped_by_client: Counter[str] = Counter()  # frames dropped for a client that did not read, by address
        self.admitted_late = 0                     # frames read LATE_ADMISSION_S or more after their stamp
        self.admission_lag_max_s = 0.0
        self._wall_minus_mono = time.time() - time.monotonic()

    @property
    def port(self) -> int:
        """The port it listens on."""
        return self.listener.getsockname()[1]

    def serve(self, should_stop: Callable[[], bool]) -> None:
        """Serve until `should_stop()` is true (checked at least every IDLE_WAKE_S)."""
        reported_at = time.monotonic()
        due = None
        while not should_stop():
            now = time.monotonic()
            wait = IDLE_WAKE_S if due is None else min(IDLE_WAKE_S, max(WAKE_GRANULARITY_S, due - now))
            for key, events in self.selector.select(wait):
                if key.data is None:
                    self._accept()
                    continue
                client = key.data
                if events & selectors.EVENT_READ:
                    self._read(client)
                if events & selectors.EVENT_WRITE and client.sock.fileno() in self.clients:
                    self._flush(client)
            due = self._admit(time.monotonic())
            for client in list(self.clients.values()):
                if client.outbox:
                    self._flush(client)
                elif client.closing:
                    self._drop(client)
            now = time.monotonic()
            if self.on_report is not None and now - reported_at >= self.report_every_s:
                reported_at = now
                self.on_report(self.report())

    def report(self) -> dict:
        """The bus's figures (the arbiter's, for a bit-timed bus) and what the hub dropped."""
        figures = self.arbiter.report(time.monotonic()) if self.arbiter is not None else {}
        for entry in figures.get("nodes", ()):  # which client's which CAN node each queue is
            client, can_node = self.queue_owner[entry["node"]]
            entry.update(client=client.address, can_node=can_node)
        return {**figures, "clients": len(self.by_client), "refused_by_cause": dict(self.refused),
                "dropped_for_slow_readers": self.dropped_by_client.total(),
                "dropped_for_slow_readers_by_client": dict(self.dropped_by_client),
                "admitted_late": self.admitted_late, "admission_lag_max_s": self.admission_lag_max_s}

    def close(self) -> None:
        """Close every connection and the listener; a last report."""
        for client in list(self.clients.values()):
            self._drop(client)
        self.selector.unregister(self.listener)
        self.listener.close()
        self.selector.close()
        if self.on_report is not None:
            self.on_report(self.report())

    # connections

    def _accept(self) -> None:
        try:
            sock, address = self.listener.accept()
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        client = Client(sock, f"{address[0]}:{address[1]}")
        self.clients[sock.fileno()] = client
        self.selector.register(sock, selectors.EVENT_READ, client)

    def _drop(self, client: Client) -> None:
        fileno = client.sock.fileno()
        if fileno in self.clients:
            del self.clients[fileno]
            self.selector.unregister(client.sock)
        if client.ident is not None:
            self.by_client.pop(client.ident, None)
            for number in client.queues.values():
                self.arbiter.remove_node(number)
            client.ident = None
        client.sock.close()

    def _read(self, client: Client) -> None:
        try:
            chunk = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(client)
            return
        client.inbox += chunk
        try:
            if not client.upgraded:
                self._upgrade(client)
            if client.upgraded:
                self._messages(client)
        except ClientError as error:
            self._refuse_client(client, str(error))

    def _refuse_client(self, client: Client, reason: str) -> None:
        if client.upgraded:
            self._tell(client, reason)
            self._queue(client, ws_frame(OP_CLOSE, struct.pack(">H", 1011) + reason.encode()[:120]))
        else:
            body = reason.encode()
            self._queue(client, b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain\r\nContent-Length: "
                        + str(len(body)).encode() + b"\r\nConnection: close\r\n\r\n" + body)
        client.inbox.clear()
        client.closing = True

    def _upgrade(self, client: Client) -> None:
        end = client.inbox.find(b"\r\n\r\n")
        if end < 0:
            if len(client.inbox) > REQUEST_MAX:
                raise ClientError("request headers too long")
            return
        head = bytes(client.inbox[:end]).decode("latin-1")
        del client.inbox[:end + 4]
        lines = head.split("\r\n")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        if not lines[0].startswith("GET ") or headers.get("upgrade", "").lower() != "websocket" \
                or "sec-websocket-key" not in headers:
            raise ClientError("this is a CAN bus server: connect with python-can's remote interface")
        offered = [p.strip() for p in headers.get("sec-websocket-protocol", JSON_PROTOCOL).split(",")]
        protocol = BINARY_PROTOCOL if BINARY_PROTOCOL in offered else JSON_PROTOCOL
        client.binary = protocol == BINARY_PROTOCOL
        self._queue(client, ("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                             f"Sec-WebSocket-Accept: {accept_key(headers['sec-websocket-key'])}\r\n"
                             f"Sec-WebSocket-Protocol: {protocol}\r\n\r\n").encode())
        client.upgraded = True

    def _messages(self, client: Client) -> None:
        """Every whole WebSocket frame in the client's inbox."""
        buffer = client.inbox
        offset = 0
        now = time.monotonic()
        while not client.closing:
            if len(buffer) - offset < 2:
                break
            b1, b2 = buffer[offset], buffer[offset + 1]
            length, at = b2 & 0x7F, offset + 2
            if length == 126:
                if len(buffer) - at < 2:
                    break
                (length,), at = struct.unpack_from(">H", buffer, at), at + 2
            elif length == 127:
                if len(buffer) - at < 8:
                    break
                (length,), at = struct.unpack_from(">Q", buffer, at), at + 8
            if length > MESSAGE_MAX:
                raise ClientError(f"a message of {length} bytes")
            masked = b2 & 0x80
            if len(buffer) - at < (4 if masked else 0) + length:
                break
            if masked:
                mask, at = bytes(buffer[at:at + 4]), at + 4
                payload = unmask(memoryview(buffer)[at:at + length], mask)
            else:
                payload = bytes(buffer[at:at + length])
            offset = at + length
            self._frame(client, b1 & 0x80, b1 & 0x0F, payload, now)
        del buffer[:offset]

    def _frame(self, client: Client, final: int, opcode: int, payload: bytes, now: float) -> None:
        if opcode == 0x0:  # a continuation
            if client.fragments is None:
                raise ClientError("a continuation frame with nothing to continue")
            client.fragments += payload
            if len(client.fragments) > MESSAGE_MAX:
                raise ClientError("a fragmented message too long")
            if not final:
                return
            opcode, payload, client.fragments = client.fragment_opcode, bytes(client.fragments), None
        elif opcode in (OP_TEXT, OP_BINARY) and not final:
            client.fragments, client.fragment_opcode = bytearray(payload), opcode
            return
        if opcode == OP_BINARY:
            msg = message_from_bytes(payload)
            if msg is None:
                raise ClientError("a binary message that is not a CAN frame")
            self._offer(client, msg, now)
        elif opcode == OP_TEXT:
            self._event(client, payload, now)
        elif opcode == OP_PING:
            self._queue(client, ws_frame(OP_PONG, payload))
        elif opcode == OP_CLOSE:
            self._queue(client, ws_frame(OP_CLOSE, payload[:2]))
            client.closing = True
        elif opcode != OP_PONG:
            raise ClientError(f"WebSocket opcode {opcode}")

    def _event(self, client: Client, payload: bytes, now: float) -> None:
        try:
            event = json.loads(payload)
            kind = event["type"]
        except (ValueError, KeyError, TypeError) as error:
            raise ClientError(f"not a protocol event: {error}") from error
        if kind == "bus_request":
            if client.ident is not None:
                raise ClientError("a second bus_request")
            config = (event.get("payload") or {}).get("config") or {}
            try:
                client.filters = compile_filters(config.get("can_filters"))
            except (KeyError, TypeError) as error:
                raise ClientError(f"can_filters: {error}") from error
            client.receive_own = bool(config.get("receive_own_messages", False))
            self._next_client += 1
            client.ident = self._next_client
            self.by_client[client.ident] = client
            reply = {"type": "bus_response", "payload": {"channel_info": self.channel_info}}
            self._queue(client, ws_frame(OP_TEXT, json.dumps(reply).encode()))
        elif kind == "message":
            try:
                msg = can.Message(**event["payload"])
            except (KeyError, TypeError, ValueError) as error:
                raise ClientError(f"a message event: {error}") from error
            self._offer(client, msg, now)
        elif kind in ("periodic_start", "periodic_stop"):
            self._tell(client, "periodic sends are not served by this bus server: send each frame")
        else:
            self._tell(client, f"unknown event type {kind!r}")

    def _tell(self, client: Client, text: str) -> None:
        """An `error` event, which the client raises as a RemoteError on its next receive."""
        self._queue(client, ws_frame(OP_TEXT, json.dumps({"type": "error", "payload": text}).encode()))

    # frames

    def _offer(self, client: Client, msg: can.Message, now: float) -> None:
        """A frame from a client, for the bus: delivered at once without an arbiter, else
        kept to be queued, in the order of the senders' stamps, once this wake-up's reads are done."""
        if client.ident is None:
            raise ClientError("a frame before the bus_request")
        if msg.is_fd and not self.fd:
            self.refused["fd_on_classic"] = self.refused.get("fd_on_classic", 0) + 1
            self._tell(client, "an FD frame on a classic bus (start the server with a data bit rate)")
            return
        stamped = msg.timestamp - self._wall_minus_mono
        queued_at = stamped if 0.0 <= now - stamped <= BACKDATE_MAX_S else now
        lag = now - queued_at
        if lag >= LATE_ADMISSION_S:
            self.admitted_late += 1
        self.admission_lag_max_s = max(self.admission_lag_max_s, lag)
        if self.arbiter is None:
            msg.timestamp = now + self._wall_minus_mono
            self._deliver(msg, client.ident)
            return
        self._incoming.append((queued_at, len(self._incoming), client, msg))

    def _admit(self, now: float) -> float | None:
        """Queue the frames read in this wake-up, each at its moment (the bus run up to it
        first), then run the bus to `now`; when it next finishes a frame."""
        if self.arbiter is None:
            return None
        incoming, self._incoming = self._incoming, []
        incoming.sort()
        for queued_at, _, client, msg in incoming:
            if client.ident is None:  # it left in this wake-up
                continue
            # not before the bus's last decision: up to there, what happened stands
            queued_at = max(queued_at, self.arbiter.decided_at)
            self._run_to(queued_at)
            can_node = msg.arbitration_id >> 5
            number = client.queues.get(can_node)
            if number is None:
                number = client.queues[can_node] = self.arbiter.add_node()
                self.queue_owner[number] = (client, can_node)
            self.arbiter.enqueue(number, msg, queued_at)
        return self._run_to(now)

    def _run_to(self, t: float) -> float | None:
        """Run the bus to `t` and hand on the frames it finished; when it next finishes one.
        `t` may lie before a time it was run to already, when nothing happened in between."""
        finished, due = self.arbiter.advance(t)
        for sent in finished:
            sent.msg.timestamp = sent.end + self._wall_minus_mono
            self._deliver(sent.msg, self.queue_owner[sent.node][0].ident)
        return due

    def _deliver(self, msg: can.Message, sender: int | None) -> None:
        binary = text = None
        ident = (msg.arbitration_id, msg.is_extended_id)
        for number, client in self.by_client.items():
            if number == sender and not client.receive_own:
                continue
            accepted = client.accepts.get(ident)
            if accepted is None:
                accepted = client.accepts[ident] = filters_pass(client.filters, msg)
            if not accepted:
                continue
            if len(client.outbox) > OUT_BUFFER_MAX:
                self.dropped_by_client[client.address] += 1
                continue
            if client.binary:
                if binary is None:
                    binary = ws_frame(OP_BINARY, message_bytes(msg))
                client.outbox += binary
            else:
                if text is None:
                    text = ws_frame(OP_TEXT, message_event(msg))
                client.outbox += text

    def _queue(self, client: Client, data: bytes) -> None:
        client.outbox += data

    def _flush(self, client: Client) -> None:
        try:
            sent = client.sock.send(client.outbox)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.outbox[:sent]
        if client.closing and not client.outbox:
            self._drop(client)
            return
        if bool(client.outbox) != client.writing:  # wait for room in its socket, or stop waiting
            client.writing = bool(client.outbox)
            self.selector.modify(client.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if client.writing else 0),
                                 client)
