"""The rhc-hil CAN protocol: frames from bus/rhc.dbc, encoded and decoded with cantools,
protected with AUTOSAR E2E Profile 1 (CRC-8 SAE J1850 over the data id and payload in
byte 0, a 4-bit counter 0..14 in byte 1; the `autosar-e2e` package computes the CRC).
With a key, the messages marked Secured in the DBC are also authenticated (bus/secoc.py):
an authenticated frame's freshness value takes the place of its E2E counter check. On
classic CAN each is followed by an authenticator frame; on CAN FD it goes as one secured
frame, its payload followed by the SecOC trailer.

Ids follow ODrive CANSimple: id = node << 5 | cmd. The DBC lists node 1; the data id of
the E2E profile is the node's own 11-bit id, so a frame of one node never passes as
another's.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
from e2e.p01 import e2e_p01_check, e2e_p01_protect

from .secoc import (
    AUTH_MESSAGE,
    FD_TRAILER_BYTES,
    READ_LAG_MAX_S,
    ROLE_OF_AUTH,
    Authenticator,
    Released,
    Verifier,
)

DBC_PATH = Path(__file__).with_name("rhc.dbc")
COUNTER_MODULO = 15       # Profile 1 counter runs 0..14; 15 is invalid
MAX_COUNTER_DELTA = 3     # accept up to 2 lost frames between two received (OK_SOME_LOST)
RESYNC_RUN = 2            # consecutive in-order frames after a break that resynchronise
LATE_WINDOW = 8           # a self-ordered frame up to this many counts behind the newest is late, not wrong
# Messages whose payload orders them: a plan move names its plan and instant, a timing report
# names its move. Jitter on a real link reorders frames, so for these the counter guards
# against repetition only: a frame up to LATE_WINDOW counts behind the newest is taken and
# counted as late (the counter state stays with the newest), one further ahead is taken as
# the newest (it overtook the frames before it, which will come late).
SELF_ORDERED = frozenset({"WheelCmd", "CmdTiming"})

STATE_NAMES = {0: "BOOT", 1: "READY", 2: "RUNNING", 3: "FAULT", 4: "ESTOP", 5: "HELD"}
STATE_CODES = {name: code for code, name in STATE_NAMES.items()}
FAULT_WATCHDOG, FAULT_ESTOP, FAULT_INTRUSION = 1, 2, 4
ESTOP_REASON_OPERATOR, ESTOP_REASON_INTRUSION = 1, 2

_db = cantools.database.load_file(str(DBC_PATH))
_by_cmd = {m.frame_id & 0x1F: m for m in _db.messages}
_by_name = {m.name: m for m in _db.messages}


def _secured(message) -> bool:
    attribute = message.dbc.attributes.get("Secured") if message.dbc else None
    return bool(attribute and attribute.value)


SECURED = frozenset(m.name for m in _db.messages if _secured(m))  # authenticated when there is a key
AUTH_NAMES = frozenset(ROLE_OF_AUTH)
SECOC_NAMES = AUTH_NAMES | {"FvSync"}
CMD_NAMES = {cmd: m.name for cmd, m in _by_cmd.items()}
_E2E = frozenset(m.name for m in _db.messages if any(s.name == "Crc" for s in m.signals))
# what each cause of refusal is, for the summaries and the health telemetry
REFUSAL_CAUSES = {"unknown_id": "id", "auth_without_key": "id", "dlc": "length", "format": "format",
                  "crc": "e2e", "bad_counter": "e2e", "repeated": "e2e", "wrong_sequence": "e2e",
                  "decode": "range", "out_of_range": "range", "mac": "mac", "unauthenticated": "unauthenticated",
                  "freshness": "freshness", "rate": "rate", "evicted": "evicted"}


def refusals_by_cause(rejected: dict) -> dict[str, int]:
    """Rejection counts grouped by cause (id, length, format, e2e, range, mac,
    unauthenticated, freshness, rate)."""
    causes: Counter = Counter()
    for kind, count in rejected.items():
        causes[REFUSAL_CAUSES.get(kind, kind)] += count
    return dict(causes)


def peer_streams(own_role: str, accept: frozenset[str]) -> dict[str, frozenset[str]]:
    """The secured streams a receiver of role `own_role` takes: per sender role (from the
    DBC's transmitters), the messages of `accept` it sends, and its FvSync."""
    streams: dict[str, set[str]] = {}
    for name in accept & SECURED:
        for role in _by_name[name].senders:
            if role != own_role:
                streams.setdefault(role, {"FvSync"}).add(name)
    return {role: frozenset(names) for role, names in streams.items()}


def role_streams(role: str) -> tuple[frozenset[tuple[str, str]], frozenset[tuple[str, str]]]:
    """What a role's process authenticates, from the DBC's senders and receivers: the
    (sender role, message) streams it sends, and those it verifies, FvSync of each included.
    A role's key file holds these streams' keys and no others (`rhc-hil keygen --roles`)."""
    secured = [m for m in _db.messages if m.name in SECURED and m.name != "FvSync"]
    send = {(role, m.name) for m in secured if role in m.senders}
    verify = {(sender, m.name) for m in secured if role in m.receivers for sender in m.senders if sender != role}
    send |= {(role, "FvSync")} if send else set()
    verify |= {(sender, "FvSync") for sender, _ in verify}
    return frozenset(send), frozenset(verify)


_act_at = _by_name["WheelCmd"].get_signal_by_name("ActAt")
TIME_LSB_S = _act_at.scale                        # 0.1 ms: the resolution of the time stamps in frames
TIME_STEPS = 2 ** _act_at.length
TIME_WRAP_S = TIME_LSB_S * TIME_STEPS             # 6.5536 s: their period


# latch numbers as frames name them (Heartbeat.Latch, EstopClear.Latch, ...): 1..65535, 0 is "no latch"
LATCH_NUMBERS = 2 ** _by_name["Heartbeat"].get_signal_by_name("Latch").length - 1
PLAN_MODULO = 2 ** _by_name["WheelCmd"].get_signal_by_name("Plan").length          # plans are numbered mod 16
MAX_PLAN_MOVES = 2 ** _by_name["WheelCmd"].get_signal_by_name("Remaining").length  # 15 can follow a move


def wrapped_time(t: float) -> float:
    """A monotonic time as the frames carry it (WheelCmd.ActAt, CmdTiming, PoseTime, Heartbeat.SendTime):
    rounded to the stamp's resolution, modulo TIME_WRAP_S."""
    return (round(t / TIME_LSB_S) % TIME_STEPS) * TIME_LSB_S


def stamp_key(stamp: float) -> int:
    """A wrapped time stamp as an exact integer (its count of 0.1 ms), to match stamps for equality."""
    return round(stamp / TIME_LSB_S) % TIME_STEPS


def unwrap_time(stamp: float, near: float) -> float:
    """The full time whose wrapped stamp is `stamp`, nearest to the full time `near`."""
    return near + signed_wrapped(stamp - near % TIME_WRAP_S)


def signed_wrapped(difference: float, period: float = TIME_WRAP_S) -> float:
    """`difference` of two times known modulo `period`, mapped into [-period/2, period/2)."""
    return (difference + period / 2) % period - period / 2


def clock_difference(later: float, earlier: float) -> float:
    """later - earlier, either of them a wrapped time stamp, on one shared clock; never negative
    (a stamp read a hair before the other end's counts as zero)."""
    return max(0.0, signed_wrapped(later - earlier))


def database() -> cantools.database.Database:
    """The DBC database."""
    return _db


def frame_id(name: str, node: int) -> int:
    """The 11-bit id of message `name` for `node` (node << 5 | cmd)."""
    if not 0 <= node < 64:
        raise ValueError(f"node id must be in 0..63, got {node}")
    return (node << 5) | (_by_name[name].frame_id & 0x1F)


def cycle_time_s(name: str) -> float | None:
    """The DBC's cycle time of a periodic message (attribute GenMsgCycleTime), None if it is
    sent on events."""
    cycle = _by_name[name].cycle_time
    return cycle / 1000.0 if cycle else None


# the feedback frames for observers (odometry, telemetry, a stop seen by anyone on the bus):
# the controller does not use them, so its filter leaves them out
OBSERVER_FEEDBACK = ("WheelState", "Encoder", "Torques")


def node_filters(node: int, leave_out: tuple[str, ...] = ()) -> list[dict]:
    """python-can filters that pass the 32 standard ids of `node` but those of the messages in
    `leave_out`, and nothing else: applied in the kernel on SocketCAN and by the bus server on
    the fallback bus, so that a process on a shared bus never handles the other nodes' frames,
    nor the frames of its own node that it has no use for. Every other id of the node still
    passes, so that a frame of an unknown id is seen and counted. The ids are grouped into
    aligned blocks, one filter each."""
    frame_id("Heartbeat", node)  # checks the node id
    skipped = {frame_id(name, node) & 0x1F for name in leave_out}
    filters, cmd = [], 0
    while cmd < 32:
        if cmd in skipped:
            cmd += 1
            continue
        size = 1
        while cmd % (2 * size) == 0 and cmd + 2 * size <= 32 and not skipped & set(range(cmd, cmd + 2 * size)):
            size *= 2
        filters.append({"can_id": node << 5 | cmd, "can_mask": 0x7FF & ~(size - 1), "extended": False})
        cmd += size
    return filters


def _unused_bits(message) -> int:
    """The payload bits no signal covers (all signals are little-endian): they must be zero."""
    used = 0
    for signal in message.signals:
        used |= ((1 << signal.length) - 1) << signal.start
    return ((1 << (8 * message.length)) - 1) & ~used


_padding = {m.name: _unused_bits(m) for m in _db.messages}
_signal_ranges = {m.name: {s.name: (s.minimum, s.maximum) for s in m.signals} for m in _db.messages}
_payload_signals = {m.name: frozenset(s.name for s in m.signals) - {"Crc", "Counter"} for m in _db.messages}


class SignalError(ValueError):
    """A frame cannot be built: a signal is missing, unknown or not a finite number."""


def signal_lsb(name: str, signal: str) -> float:
    """The resolution of a signal as the DBC scales it (one least significant bit)."""
    return _by_name[name].get_signal_by_name(signal).scale


def clamp_signal(name: str, signal: str, value: float) -> float:
    """Clip a finite `value` into the DBC range of the signal."""
    low, high = _signal_ranges[name][signal]
    return min(max(value, low), high)


class Encoder:
    """Builds protected frames for one node, each message with its own rolling counter;
    with an authenticator, a secured message also gets its authenticator frame. With `fd`
    every frame goes out as a CAN FD frame with bit rate switching, and the DBC's FD-only
    messages (PoseSample) can be built."""

    def __init__(self, node: int, authenticator: Authenticator | None = None, fd: bool = False) -> None:
        self.node = node
        self.authenticator = authenticator
        self.fd = fd
        self._counters: dict[str, int] = {}
        self.sent = Counter()
        self.refused = Counter()  # frames not built: a missing, unknown or non-finite signal

    def seed_counter(self, name: str, counter: int) -> None:
        """Make the next `name` frame carry counter + 1 (mod 15)."""
        self._counters[name] = counter % COUNTER_MODULO

    def last_counter(self, name: str) -> int | None:
        """The E2E counter of the last `name` frame built (PoseTime pairs with its Pose by it)."""
        return self._counters.get(name)

    def encode(self, name: str, **signals: float) -> can.Message:
        """A CAN frame for `name` with the E2E header filled in. Every payload signal must be
        given as a finite number: anything else raises SignalError and is counted, so no
        frame ever carries a substitute value."""
        message = _by_name[name]
        if name not in _E2E:
            self.refused[name] += 1
            raise SignalError(f"{name} has no E2E header: an authenticator builds it")
        if message.is_fd and not self.fd:
            self.refused[name] += 1
            raise SignalError(f"{name} is a CAN FD frame: it goes only on an FD bus (--fd)")
        given = frozenset(signals)
        if given != _payload_signals[name]:
            self.refused[name] += 1
            missing, unknown = _payload_signals[name] - given, given - _payload_signals[name]
            raise SignalError(f"{name}: " + "; ".join(
                part for part in (f"missing {sorted(missing)}" if missing else "",
                                  f"unknown {sorted(unknown)}" if unknown else "") if part))
        values = {}
        for key, value in signals.items():
            value = float(value)
            if not math.isfinite(value):
                self.refused[name] += 1
                raise SignalError(f"{name}.{key} is not a finite number: {value!r}")
            values[key] = clamp_signal(name, key, value)
        counter = (self._counters.get(name, -1) + 1) % COUNTER_MODULO
        self._counters[name] = counter
        values["Crc"], values["Counter"] = 0, counter
        # strict=False: every value was just clipped into its DBC range, so cantools' own
        # range check would only repeat that, at twice the cost of the packing itself
        data = bytearray(message.encode(values, scaling=True, strict=False))
        arbitration_id = frame_id(name, self.node)
        e2e_p01_protect(data, arbitration_id, increment_counter=False)
        self.sent[name] += 1
        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, is_fd=self.fd,
                           bitrate_switch=self.fd)

    def frames(self, name: str, now: float, **signals: float) -> list[can.Message]:
        """The frames that carry one `name` message at `now`, in sending order: the frame
        itself, and with an authenticator for a secured message its authenticator frame,
        after an FvSync pair when the stream's sync is due. On CAN FD a secured message is
        one frame, its payload followed by the SecOC trailer (after its FvSync, if due)."""
        msg = self.encode(name, **signals)
        auth = self.authenticator
        if auth is None or name not in SECURED:
            return [msg]
        out = []
        if auth.sync_due(name, now):
            fv = auth.next_fv(name)
            sync = self.encode("FvSync", **auth.sync_signals(msg.arbitration_id & 0x1F, fv))
            out += [self._secured(sync, name, fv)] if self.fd else [sync, self._authenticator_frame(sync, name, fv)]
        fv = auth.next_fv(name)
        out += [self._secured(msg, name, fv)] if self.fd else [msg, self._authenticator_frame(msg, name, fv)]
        return out

    def _secured(self, frame: can.Message, stream: str, fv: int) -> can.Message:
        """`frame` as a CAN FD secured frame: its payload, then the trailer (freshness, MAC)."""
        trailer = self.authenticator.trailer(stream, frame.arbitration_id, frame.data, fv)
        return can.Message(arbitration_id=frame.arbitration_id, data=bytes(frame.data) + trailer,
                           is_extended_id=False, is_fd=True, bitrate_switch=True)

    def _authenticator_frame(self, frame: can.Message, stream: str, fv: int) -> can.Message:
        auth = self.authenticator
        signals = auth.tag_signals(stream, frame.arbitration_id & 0x1F, frame.arbitration_id, frame.data,
                                   frame.data[1] & 0x0F, fv)
        name = AUTH_MESSAGE[auth.role]
        self.sent[name] += 1
        return can.Message(arbitration_id=frame_id(name, self.node), data=_by_name[name].encode(signals),
                           is_extended_id=False, is_fd=self.fd, bitrate_switch=self.fd)


@dataclass
class _CounterState:
    last: int | None = None
    candidate: int | None = None
    run: int = 0


@dataclass
class Decoded:
    """An accepted frame: the message name and its signals."""

    name: str
    signals: dict
    lost: int = 0
    resynced: bool = False  # accepted after a counter break: the sender restarted, say
    late: bool = False      # a self-ordered frame that arrived behind a newer one


@dataclass
class Decoder:
    """Checks and decodes frames from one node; counts every rejection by kind.

    A rejected frame is never returned. Counter rules (Profile 1): delta 0 is REPEATED,
    delta 1..MAX_COUNTER_DELTA is OK (some lost), larger is WRONG_SEQUENCE. After a
    break, RESYNC_RUN frames in order with each other resynchronise (a restarted peer).
    A SELF_ORDERED message is never out of sequence: behind the newest it is late, ahead of
    it by more than MAX_COUNTER_DELTA it is the newest.
    A rejected or late frame leaves the counter state as it was: every check of content
    comes before the counter's.
    `limits` maps "Message.Signal" to the (low, high) range the receiver can use, tighter
    than the DBC's (a wheel command beyond w~max, say): a value outside is OUT_OF_RANGE.
    """

    node: int
    accept: frozenset[str] | None = None
    limits: dict[str, tuple[float, float]] = field(default_factory=dict)
    verifier: Verifier | None = None   # with a key: secured messages are taken only once authenticated
    fd: bool = False       # on a CAN FD bus: FD frames are taken too (and the FD-only messages)
    rejected: Counter = field(default_factory=Counter)
    received: Counter = field(default_factory=Counter)
    lost: int = 0
    late: int = 0          # self-ordered frames accepted behind a newer one
    seen: int = 0          # every frame handed to decode
    other_node: int = 0    # frames of other nodes: not ours, not errors
    read_lag_max_s: float = 0.0  # the longest a frame waited to be read (see accepted_frames)
    read_lag_s: float = 0.0      # how long the latest frame waited
    _states: dict = field(default_factory=dict)
    _limits_by_message: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        # "Message.Signal" -> per message [(signal, low, high)], so decode looks up nothing per signal
        for key, (low, high) in self.limits.items():
            name, _, signal = key.partition(".")
            self._limits_by_message.setdefault(name, []).append((signal, low, high))
        if self.verifier is not None:
            self.verifier.refused = self.rejected  # one count of refusals, whoever refused

    def decode(self, msg: can.Message, now: float = 0.0) -> Decoded | None:
        """The decoded frame, or None (and a counted rejection). With a verifier, a secured
        frame comes out when its MAC verifies: on the frame or on its authenticator,
        whichever of the two arrived second. `now` is the arrival time (monotonic)."""
        self.seen += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or (msg.is_fd and not self.fd):
            return self._reject("unknown_id")
        if msg.arbitration_id >> 5 != self.node:
            self.other_node += 1
            return None  # another node's traffic: not ours, not an error
        message = _by_cmd.get(msg.arbitration_id & 0x1F)
        name = message.name if message is not None else None
        if name in SECOC_NAMES:
            if self.verifier is None:
                return self._reject("auth_without_key")  # the peer authenticates; we have no key
            if name in AUTH_NAMES and ROLE_OF_AUTH[name] not in self.verifier.streams:
                return self._reject("unknown_id")
        elif message is None or (self.accept is not None and name not in self.accept):
            return self._reject("unknown_id")
        if self.fd and name in SECURED:
            if self.verifier is not None:
                return self._secured_fd(message, msg, now)
            if len(msg.data) == message.length + FD_TRAILER_BYTES:
                return self._reject("auth_without_key")  # a secured FD frame: the peer authenticates
        if msg.dlc != message.length or len(msg.data) != message.length or (message.is_fd and not msg.is_fd):
            return self._reject("dlc")
        data = bytearray(msg.data)
        if name in AUTH_NAMES:  # no E2E header: the MAC is its integrity
            if self.fd:
                return self._reject("format")  # on CAN FD a secured frame carries its own
            return self._released(self.verifier.on_tag(ROLE_OF_AUTH[name], message.decode(bytes(data)), now))
        signals = self._content(message, data, msg.arbitration_id)
        if signals is None:
            return None
        if self.verifier is not None and name in SECURED:
            return self._released(self.verifier.on_frame(name, msg.arbitration_id & 0x1F, msg.arbitration_id,
                                                         bytes(data), signals, now))
        return self._sequenced(name, data[1] & 0x0F, signals)

    def _secured_fd(self, message, msg: can.Message, now: float) -> Decoded | None:
        """A secured message on CAN FD with a key: payload | trailer in one FD frame. The
        payload alone (a sender without the key) is unauthenticated."""
        length = message.length
        if len(msg.data) == length and msg.dlc == length:
            return self._reject("unauthenticated")
        if len(msg.data) != length + FD_TRAILER_BYTES or msg.dlc != length + FD_TRAILER_BYTES or not msg.is_fd:
            return self._reject("dlc")
        data = bytearray(msg.data[:length])
        signals = self._content(message, data, msg.arbitration_id)
        if signals is None:
            return None
        return self._released(self.verifier.on_secured(message.name, msg.arbitration_id, bytes(data), signals,
                                                       bytes(msg.data[length:]), now))

    def _content(self, message, data: bytearray, arbitration_id: int) -> dict | None:
        """The checks that need no state: CRC, counter value, decoding, ranges."""
        if not e2e_p01_check(data, arbitration_id):
            return self._reject("crc")
        if data[1] & 0x0F >= COUNTER_MODULO:
            return self._reject("bad_counter")
        if int.from_bytes(data, "little") & _padding[message.name]:
            return self._reject("format")  # a bit no signal uses is set: not a frame we built
        try:
            signals = message.decode(bytes(data), decode_choices=False)
        except Exception:  # cantools raises several types for malformed payloads
            return self._reject("decode")
        if not all(math.isfinite(float(v)) for v in signals.values()):
            return self._reject("decode")
        for signal, low, high in self._limits_by_message.get(message.name, ()):
            if not low <= signals[signal] <= high:
                return self._reject("out_of_range")
        return signals

    def _sequenced(self, name: str, counter: int, signals: dict) -> Decoded | None:
        """The E2E counter rules for a frame whose content passed; the state moves only
        for a frame that is taken, and not for a late one."""
        state = self._states.setdefault(name, _CounterState())
        lost, resynced, late = 0, False, False
        if state.last is not None:
            delta = (counter - state.last) % COUNTER_MODULO
            if delta == 0:
                return self._reject("repeated")
            if delta > MAX_COUNTER_DELTA:
                if name in SELF_ORDERED:
                    # behind the newest: late; further ahead: it overtook the frames before it
                    late = COUNTER_MODULO - delta <= LATE_WINDOW
                else:
                    resynced = self._resync(state, counter)
                    if not resynced:
                        return self._reject("wrong_sequence")
            else:
                lost = delta - 1
        if late:
            self.late += 1
        else:
            state.last, state.candidate, state.run = counter, None, 0
        self.lost += lost
        self.received[name] += 1
        return Decoded(name, signals, lost, resynced, late)

    def _released(self, released: Released | None) -> Decoded | None:
        """An authenticated frame: its freshness value did what the E2E counter does."""
        if released is None:
            return None
        self.lost += released.lost
        self.late += released.late
        self.received[released.name] += 1
        return Decoded(released.name, released.signals, released.lost, False, released.late)

    @staticmethod
    def _resync(state: _CounterState, counter: int) -> bool:
        """A counter break: whether RESYNC_RUN frames have now come in order with each other."""
        if state.candidate is not None and (counter - state.candidate) % COUNTER_MODULO == 1:
            state.run += 1
        else:
            state.run = 1
        state.candidate = counter
        return state.run >= RESYNC_RUN

    def _reject(self, kind: str) -> None:
        self.rejected[kind] += 1
        return None

    def rejected_total(self) -> int:
        """All rejections so far."""
        return sum(self.rejected.values())


def send_frame(bus: can.BusABC, encoder: Encoder, name: str, timeout: float, **signals: float) -> bool:
    """Build and send one message (with its authenticator frames, if any); False if the bus
    refused a frame or a signal was refused (the encoder counts those), so a sender counts
    its failures and carries on."""
    try:
        for frame in encoder.frames(name, time.monotonic(), **signals):
            bus.send(frame, timeout=timeout)
        return True
    except (can.CanError, OSError, SignalError):
        return False


def arrival_time(stamp: float, read_at: float, wall_at: float) -> float:
    """When a frame reached the bus, on the monotonic clock that read it at `read_at`: that
    time less the frame's age, its receive timestamp `stamp` (python-can's, wall-clock)
    against `wall_at`, the wall clock at the read. The age is held to 0..READ_LAG_MAX_S: a
    stamp from a clock that disagrees with ours shifts every frame alike, so the times
    between frames, which the pairing uses, still hold."""
    return read_at - min(max(wall_at - stamp, 0.0), READ_LAG_MAX_S)


def accepted_frames(bus: can.BusABC, decoder: Decoder, stop_event, poll_s: float = 0.05, housekeeping=None):
    """Yield (Decoded, monotonic read time) for each accepted frame until stop_event is set.
    The decoder is handed each frame's arrival_time instead: its checks that go by time ask
    when the frame was on the bus, not when this reader got to it.

    Rejected frames are counted by the decoder and never yielded; a bus error pauses
    briefly instead of ending the loop (the bus may come back). `housekeeping(now)`, if
    given, runs on this thread between frames (the authentication state is this thread's),
    as housekeeping(now, read lag of the latest frame).
    """
    for _, frame, received in accepted_frames_of(bus, {decoder.node: decoder}, stop_event, poll_s, housekeeping):
        yield frame, received


def accepted_frames_of(bus: can.BusABC, decoders: dict[int, Decoder], stop_event, poll_s: float = 0.05,
                       housekeeping=None):
    """accepted_frames for the nodes of one process on one bus (a rack of drives): yields
    (node, Decoded, monotonic read time). Each frame goes to the decoder of the node in its
    id; a frame of no node here goes to the first decoder, which counts it."""
    fallback = next(iter(decoders.values()))
    while not stop_event.is_set():
        if housekeeping is not None:
            housekeeping(time.monotonic(), max(d.read_lag_s for d in decoders.values()))
        try:
            msg = bus.recv(timeout=poll_s)
        except (can.CanError, OSError):
            time.sleep(poll_s)
            continue
        if msg is None:
            continue
        received, wall = time.monotonic(), time.time()
        decoder = decoders.get(msg.arbitration_id >> 5, fallback)
        decoder.read_lag_s = min(max(wall - msg.timestamp, 0.0), READ_LAG_MAX_S)
        decoder.read_lag_max_s = max(decoder.read_lag_max_s, wall - msg.timestamp)
        frame = decoder.decode(msg, arrival_time(msg.timestamp, received, wall))
        if frame is not None:
            yield decoder.node, frame, received
