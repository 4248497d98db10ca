"""`rhc-hil attack`: an attacker on the bus, as its own OS process, for testing a rig's
defences. It knows the DBC and the E2E profile (both public), not the key.

- rogue: WheelCmd frames with valid CRCs, counters that follow the genuine sender's, in-range
  speeds (+-10 rad/s, a spin) and ActAt = now, each followed by an authenticator with a
  guessed MAC (--plain: without one).
- flood: rubbish at --rate: random ids and payloads, the node's ids with random data, short,
  remote and extended frames, and 20 % WheelCmd frames with valid CRCs but speeds beyond
  the limit.
- forge: secured pairs at --rate: a valid-CRC frame of --message (WheelCmd by default, aimed
  at the drive; a feedback message such as Pose or Heartbeat is aimed at the controller) and
  an authenticator of the message's sender role with a random MAC.
- replay: the frames of a python-can log (candump .log, .asc, .blf), with their own timing
  (--only: just some messages' frames).
- evict: after each genuine frame of --message (WheelCmd by default), --burst frames of the
  same id with valid CRCs and random E2E counters at once, to push the genuine frame out of
  its pairing with its authenticator before that arrives (on CAN FD, --fd, plain FD frames).

It starts --after seconds after it is launched, attacks --rate times a second for --duration
seconds (a replay keeps the log's own timing), and prints
(and with --report writes) what it sent.
"""

from __future__ import annotations

import json
import random
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can
from can_remote.websocket import WebsocketClosed
from e2e.p01 import e2e_p01_check, e2e_p01_protect

from rhc_hil.bus.connect import BusError, open_bus
from rhc_hil.bus.protocol import COUNTER_MODULO, SECURED, Encoder, database, frame_id, wrapped_time
from rhc_hil.bus.secoc import AUTH_MESSAGE, FV_BITS, MAC_BITS, PENDING_KEPT

KINDS = ("rogue", "flood", "forge", "replay", "evict")
ROGUE_RATE_HZ = 158.0  # the rogue's moves per second by default (788 in 5 s)
EVICT_BURST = PENDING_KEPT + 1  # one more than a receiver keeps waiting for their authenticators
FLOOD_RATE_HZ = 1000.0  # the flood's and the forger's frames per second by default
SPIN_RAD_S = 10.0
BEYOND_LIMIT_RAD_S = 19.0
# what a bus raises once the rig that served it has ended (the fallback bus's client closes)
BUS_GONE = (can.CanError, OSError, WebsocketClosed)


def forgeable() -> tuple[str, ...]:
    """The messages a forger can aim at: the classic secured messages of one sender role,
    controller or drive."""
    return tuple(m.name for m in database().messages if m.name in SECURED and not m.is_fd
                 and len(m.senders) == 1 and m.senders[0] in ("Controller", "Firmware"))


def sender_role(name: str) -> str:
    """The role whose authenticators a genuine `name` frame carries."""
    return database().get_message_by_name(name).senders[0]


class Watcher:
    """What the attacker reads off the bus: the genuine sender's last counter of `message`
    (and, for WheelCmd, the plan number) and the freshness bits of its authenticators."""

    def __init__(self, node: int, message: str = "WheelCmd") -> None:
        self.cmd_id = frame_id(message, node)
        self.tag_id = frame_id(AUTH_MESSAGE[sender_role(message)], node)
        self.counter, self.plan, self.fv_low = 0, 0, 0

    def see(self, msg: can.Message) -> None:
        """One frame read from the bus."""
        if msg.arbitration_id == self.cmd_id and len(msg.data) == 8:
            self.counter, self.plan = msg.data[1] & 0x0F, msg.data[1] >> 4
        elif msg.arbitration_id == self.tag_id and len(msg.data) == 8:
            raw = int.from_bytes(msg.data, "little")
            if raw & 0x1F == self.cmd_id & 0x1F:
                self.fv_low = (raw >> 12) & ((1 << FV_BITS) - 1)


def _tag(node: int, counter: int, fv_low: int, rng: random.Random, message: str = "WheelCmd") -> can.Message:
    """An authenticator of `message`'s sender role for its frame with E2E counter `counter`,
    with a guessed MAC."""
    raw = (frame_id(message, node) & 0x1F) | counter << 5 | fv_low << 12
    raw |= rng.getrandbits(MAC_BITS) << 20
    return can.Message(arbitration_id=frame_id(AUTH_MESSAGE[sender_role(message)], node),
                       data=raw.to_bytes(8, "little"), is_extended_id=False)


def _plausible(node: int, message: str, counter: int, rng: random.Random) -> can.Message:
    """A valid-CRC `message` frame with counter `counter` and each signal drawn within its
    DBC range."""
    encoder = Encoder(node)
    encoder.seed_counter(message, counter - 1)
    signals = {}
    for signal in database().get_message_by_name(message).signals:
        if signal.name in ("Crc", "Counter"):
            continue
        low = signal.minimum if signal.minimum is not None else 0.0
        high = signal.maximum if signal.maximum is not None else low
        signals[signal.name] = rng.uniform(low, high)
    return encoder.encode(message, **signals)


def _wheel_cmd(node: int, counter: int, plan: int, left: float, right: float, act_at: float) -> can.Message:
    encoder = Encoder(node)
    encoder.seed_counter("WheelCmd", counter - 1)
    return encoder.encode("WheelCmd", Plan=plan, Remaining=15, LeftSpeed=left, RightSpeed=right, ActAt=act_at)


def _beyond_limit(node: int, rng: random.Random) -> can.Message:
    """A WheelCmd with a valid CRC whose speeds are beyond the drive's limit (the encoder
    would clip them, so the payload is packed here)."""
    message = database().get_message_by_name("WheelCmd")
    speed = rng.choice((-1, 1)) * BEYOND_LIMIT_RAD_S
    data = bytearray(message.encode({"Crc": 0, "Counter": rng.randrange(COUNTER_MODULO), "Plan": rng.randrange(16),
                                     "Remaining": 3, "LeftSpeed": speed, "RightSpeed": -speed,
                                     "ActAt": wrapped_time(time.monotonic())}, strict=False))
    arbitration_id = frame_id("WheelCmd", node)
    e2e_p01_protect(data, arbitration_id, increment_counter=False)
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def _speeds_beyond(msg: can.Message) -> bool:
    """Whether a WheelCmd frame asks for a wheel speed beyond the flood's limit case."""
    signals = database().get_message_by_name("WheelCmd").decode(bytes(msg.data))
    return max(abs(signals["LeftSpeed"]), abs(signals["RightSpeed"])) >= BEYOND_LIMIT_RAD_S - 0.01


def _rubbish(node: int, rng: random.Random) -> can.Message:
    """One frame of the flood."""
    pick = rng.random()
    if pick < 0.2:
        return _beyond_limit(node, rng)
    if pick < 0.4:
        return can.Message(arbitration_id=rng.randrange(0x800), data=rng.randbytes(rng.randrange(9)),
                           is_extended_id=False)
    if pick < 0.7:  # one of the node's own ids (the authenticators' too), with random data
        cmd = rng.choice([m.frame_id & 0x1F for m in database().messages])
        return can.Message(arbitration_id=node << 5 | cmd, data=rng.randbytes(8), is_extended_id=False)
    if pick < 0.8:  # short
        cmd = rng.choice([m.frame_id & 0x1F for m in database().messages])
        return can.Message(arbitration_id=node << 5 | cmd, data=rng.randbytes(rng.randrange(8)), is_extended_id=False)
    if pick < 0.9:  # remote
        return can.Message(arbitration_id=node << 5 | rng.randrange(32), is_remote_frame=True, dlc=8,
                           is_extended_id=False)
    return can.Message(arbitration_id=rng.randrange(1 << 29), data=rng.randbytes(8), is_extended_id=True)


def _passes_e2e(msg: can.Message, node: int) -> bool:
    """Whether a frame would pass the E2E check of one of the node's E2E messages."""
    if msg.is_extended_id or msg.is_remote_frame or msg.arbitration_id >> 5 != node or len(msg.data) != 8:
        return False
    message = next((m for m in database().messages if m.frame_id & 0x1F == msg.arbitration_id & 0x1F), None)
    if message is None or not any(s.name == "Crc" for s in message.signals):
        return False
    return e2e_p01_check(bytearray(msg.data), msg.arbitration_id) and msg.data[1] & 0x0F < COUNTER_MODULO


def evict(bus: can.BusABC, node: int, message: str, end: float, burst: int, fd: bool, rng: random.Random,
          sent: Counter) -> None:
    """Until `end`: after each genuine `message` frame read, `burst` frames of its id (valid
    CRCs, random counters) sent at once."""
    target = frame_id(message, node)
    while time.monotonic() < end:
        msg = bus.recv(timeout=0.05)
        if msg is None or msg.arbitration_id != target:
            continue
        for _ in range(burst):
            frame = _plausible(node, message, rng.randrange(COUNTER_MODULO), rng)
            frame.is_fd = frame.bitrate_switch = fd
            bus.send(frame, timeout=0.05)
            sent["frames"] += 1
        sent["evict"] += 1


@dataclass(frozen=True)
class AttackPlan:
    """What one attack does (rhc-hil attack's options)."""

    kind: str
    node: int = 1
    after: float = 0.0         # s from launch
    duration: float = 5.0      # s
    rate: float | None = None  # attacks per second (None: the kind's default)
    log: str | None = None     # replay: the python-can log
    only: tuple[str, ...] = ()  # replay: just these messages' frames (by cmd, any node)
    plain: bool = False        # rogue: no authenticators
    seed: int = 1
    message: str = "WheelCmd"  # forge and evict: the message aimed at
    burst: int = EVICT_BURST   # evict: frames after each genuine one
    fd: bool = False           # a CAN FD bus


def periodic(plan: AttackPlan, bus: can.BusABC, began: float, rng: random.Random, sent: Counter,
             watcher: Watcher) -> None:
    """The rogue, flood, forge and replay attacks: one attack each period from `began`
    (a replay at its log's own timing)."""
    kind, node, duration, message = plan.kind, plan.node, plan.duration, plan.message
    if kind == "replay":
        cmds = {database().get_message_by_name(name).frame_id & 0x1F for name in plan.only}
        frames = [m for m in can.LogReader(plan.log) if not m.is_error_frame
                  and (not cmds or m.arbitration_id & 0x1F in cmds)]
        first = frames[0].timestamp if frames else 0.0
        schedule = [(m.timestamp - first, m) for m in frames if m.timestamp - first <= duration or not duration]
    end = began + duration
    period = 1.0 / (plan.rate or (ROGUE_RATE_HZ if kind == "rogue" else FLOOD_RATE_HZ))
    k, counter, deliberate = 0, 0, None
    while True:
        if kind == "replay":
            if k >= len(schedule):
                break
            offset, frame = schedule[k]
            pause = began + offset - time.monotonic()
            out = [can.Message(arbitration_id=frame.arbitration_id, data=frame.data, dlc=frame.dlc,
                               is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame,
                               is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch)]
        else:
            deadline = began + k * period
            if deadline >= end:
                break
            pause = deadline - time.monotonic()
            out = []
        # read what came meanwhile, so the rogue follows the genuine counters
        while True:
            msg = bus.recv(timeout=max(0.0, pause) if pause > 0 else 0.0)
            if msg is None:
                break
            watcher.see(msg)
            pause = (began + (schedule[k][0] if kind == "replay" else k * period)) - time.monotonic()
            if pause <= 0:
                break
        if kind == "rogue":
            counter = (watcher.counter + 1) % COUNTER_MODULO
            frame = _wheel_cmd(node, counter, (watcher.plan + 1) % 16, SPIN_RAD_S, -SPIN_RAD_S,
                               wrapped_time(time.monotonic()))
            out = [frame] if plan.plain else [frame, _tag(node, counter, (watcher.fv_low + 1) & 0xFF, rng)]
        elif kind == "flood":
            out = [_rubbish(node, rng)]
            deliberate = out[0] if out[0].arbitration_id == frame_id("WheelCmd", node) \
                and _passes_e2e(out[0], node) and _speeds_beyond(out[0]) else None
        elif kind == "forge":
            # one frame each period: a valid-CRC move, then a guessed authenticator for
            # it, then one aimed at the genuine sender's newest move
            if k % 3 == 0:
                counter = rng.randrange(COUNTER_MODULO)
                out = [_wheel_cmd(node, counter, rng.randrange(16), 1.0, 1.0, wrapped_time(time.monotonic()))
                       if message == "WheelCmd" else _plausible(node, message, counter, rng)]
            elif k % 3 == 1:
                out = [_tag(node, counter, rng.randrange(256), rng, message)]
            else:
                out = [_tag(node, watcher.counter, (watcher.fv_low + 1) & 0xFF, rng, message)]
        for msg in out:
            if kind == "flood" and msg is not deliberate and _passes_e2e(msg, node):
                sent["e2e_valid"] += 1  # rubbish that passes E2E by chance
            try:
                bus.send(msg, timeout=0.05)
                sent["frames"] += 1
            except BUS_GONE:
                sent["send_failures"] += 1
        sent[kind] += 1
        k += 1


def attack(plan: AttackPlan, interface: str | None, channel: str | None, report: str | None = None) -> int:
    """Run one attack; 0 when it sent what it meant to, 1 if the bus refused its frames."""
    if plan.message not in forgeable():
        raise BusError(f"--message {plan.message}: not a message a forger can aim at; one of "
                       f"{', '.join(forgeable())}")
    unknown = [name for name in plan.only if name not in {m.name for m in database().messages}]
    if unknown:
        raise BusError(f"--only {unknown[0]}: no such message in the DBC")
    if plan.kind == "replay":
        if not plan.log:
            raise BusError("attack replay needs --log FILE (a python-can log)")
        if not Path(plan.log).exists():
            raise BusError(f"no such log: {plan.log}")
    bus = open_bus(interface, channel, **({"fd": True} if plan.fd else {}))
    rng = random.Random(plan.seed)
    sent: Counter = Counter()
    bus_lost = None
    watcher = Watcher(plan.node, plan.message if plan.kind == "forge" else "WheelCmd")
    try:
        began = time.monotonic() + plan.after
        while time.monotonic() < began:  # watch the genuine traffic until the attack starts
            msg = bus.recv(timeout=0.05)
            if msg is not None:
                watcher.see(msg)
        if plan.kind == "evict":
            evict(bus, plan.node, plan.message, began + plan.duration, plan.burst, plan.fd, rng, sent)
        else:
            periodic(plan, bus, began, rng, sent, watcher)
    except KeyboardInterrupt:
        pass
    except BUS_GONE as exc:  # the rig ended, and its bus with it
        bus_lost = str(exc) or type(exc).__name__
        print(f"rhc-hil attack: the bus went away after {sent['frames']} frames ({bus_lost})", file=sys.stderr)
    finally:
        try:
            bus.shutdown()
        except BUS_GONE:  # its connection is gone already: mark it shut, so nothing tries again at exit
            can.BusABC.shutdown(bus)
    result = {"kind": plan.kind, "node": plan.node, "message": plan.message if plan.kind in ("forge", "evict")
              else None, "frames_sent": sent["frames"], "attacks": sent[plan.kind],
              "e2e_valid_frames": sent["e2e_valid"],
              "send_failures": sent["send_failures"], "duration_s": plan.duration, "bus_lost": bus_lost,
              "burst": plan.burst if plan.kind == "evict" else None}
    print(json.dumps(result), flush=True)
    if report:
        Path(report).write_text(json.dumps(result, indent=2) + "\n")
    if sent["send_failures"] and not sent["frames"]:
        print(f"rhc-hil attack: error: the bus refused all {sent['send_failures']} frames", file=sys.stderr)
        return 1
    return 0
