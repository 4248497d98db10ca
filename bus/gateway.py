"""`rhc-hil inject --from A --to B`: a latency and fault injection gateway between two buses.

Frames received on one bus are forwarded to the other, per direction with: a delay and
uniform jitter, drop %, corruption % (one random bit flipped: the receiver's CRC catches
it), duplication %, and reordering % (a frame held back and sent after the next one).
Each direction has a receive thread and a send thread; the send thread releases frames
at their due time on the monotonic clock. Counters per direction go to a JSON report.
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import random
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from .connect import BusError, open_bus


@dataclass(frozen=True)
class Impairment:
    """What one direction does to the frames it forwards."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    drop_pct: float = 0.0
    corrupt_pct: float = 0.0
    duplicate_pct: float = 0.0
    reorder_pct: float = 0.0

    def validate(self, name: str) -> None:
        """One-line errors for impossible values."""
        for key in ("delay_s", "jitter_s"):
            if not (math.isfinite(getattr(self, key)) and getattr(self, key) >= 0):
                raise BusError(f"{name} {key.replace('_s', '')} must be >= 0, got {getattr(self, key)}")
        for key in ("drop_pct", "corrupt_pct", "duplicate_pct", "reorder_pct"):
            if not 0 <= getattr(self, key) <= 100:
                raise BusError(f"{name} {key.replace('_pct', '')} must be a percentage 0..100, got "
                               f"{getattr(self, key)}")


@dataclass
class DirectionStats:
    """Counts for one direction."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    corrupted: int = 0
    corrupted_by_id: dict = field(default_factory=dict)  # "0x02B" -> frames corrupted
    duplicated: int = 0
    reordered: int = 0
    send_errors: int = 0
    added_latency_us: list = field(default_factory=list)  # release lateness beyond the intended delay


class Direction:
    """Forwards one way, src -> dst, with an Impairment."""

    def __init__(self, name: str, src: can.BusABC, dst: can.BusABC, impairment: Impairment, seed: int,
                 stop: threading.Event) -> None:
        self.name, self.src, self.dst, self.imp = name, src, dst, impairment
        self.rng = random.Random(seed)
        self.stop = stop
        self.stats = DirectionStats()
        self._heap: list = []
        self._order = itertools.count()
        self._cv = threading.Condition()
        self._held: can.Message | None = None

    def _due(self, now: float) -> float:
        jitter = self.rng.uniform(-self.imp.jitter_s, self.imp.jitter_s) if self.imp.jitter_s else 0.0
        return now + max(0.0, self.imp.delay_s + jitter)

    def _schedule(self, msg: can.Message, due: float, intended: float) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._order), msg, intended))
            self._cv.notify()

    def receive_loop(self) -> None:
        """Take frames from src, impair them, queue them for dst."""
        imp, rng, stats = self.imp, self.rng, self.stats
        while not self.stop.is_set():
            try:
                msg = self.src.recv(timeout=0.05)
            except (can.CanError, OSError):
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            now = time.monotonic()
            stats.received += 1
            if imp.drop_pct and rng.random() * 100 < imp.drop_pct:
                stats.dropped += 1
                continue
            data = bytearray(msg.data)
            if imp.corrupt_pct and data and rng.random() * 100 < imp.corrupt_pct:
                bit = rng.randrange(len(data) * 8)
                data[bit // 8] ^= 1 << (bit % 8)
                stats.corrupted += 1
                ident = f"0x{msg.arbitration_id:03X}"
                stats.corrupted_by_id[ident] = stats.corrupted_by_id.get(ident, 0) + 1
            out = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id,
                              dlc=msg.dlc, is_remote_frame=msg.is_remote_frame)
            due = self._due(now)
            if imp.reorder_pct and self._held is None and rng.random() * 100 < imp.reorder_pct:
                self._held = out  # sent right after the next frame
                stats.reordered += 1
                continue
            self._schedule(out, due, due)
            if self._held is not None:
                self._schedule(self._held, due, due)
                self._held = None
            if imp.duplicate_pct and rng.random() * 100 < imp.duplicate_pct:
                self._schedule(out, due, due)
                stats.duplicated += 1

    def send_loop(self) -> None:
        """Release queued frames to dst at their due time."""
        stats = self.stats
        while not self.stop.is_set():
            with self._cv:
                if not self._heap:
                    self._cv.wait(timeout=0.05)
                    continue
                due = self._heap[0][0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._cv.wait(timeout=min(wait, 0.05))
                    continue
                _, _, msg, intended = heapq.heappop(self._heap)
            try:
                self.dst.send(msg, timeout=0.02)
                stats.forwarded += 1
                if len(stats.added_latency_us) < 100000:
                    stats.added_latency_us.append((time.monotonic() - intended) * 1e6)
            except (can.CanError, OSError):
                stats.send_errors += 1


@dataclass(frozen=True)
class GatewayConfig:
    """What the gateway is told (rhc-hil inject's options)."""

    from_bus: str                          # INTERFACE:CHANNEL of side A (the controller's)
    to_bus: str                            # INTERFACE:CHANNEL of side B (the firmware's)
    forward: Impairment = field(default_factory=Impairment)   # A -> B (commands)
    backward: Impairment = field(default_factory=Impairment)  # B -> A (feedback)
    seed: int = 1
    duration: float = 0.0                  # 0: until stopped
    report: str | None = None              # the counters as JSON, at the end


def _split(spec: str) -> tuple[str, str]:
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise BusError(f"bus must be INTERFACE:CHANNEL, got {spec!r}")
    return interface, channel


def run_gateway(args: GatewayConfig) -> int:
    """Forward both ways until the duration or SIGTERM/SIGINT; write the report."""
    forward, backward = args.forward, args.backward
    forward.validate("--fwd")
    backward.validate("--back")
    if not (math.isfinite(args.duration) and args.duration >= 0):
        raise BusError(f"--duration must be a finite number >= 0, got {args.duration}")
    bus_a = open_bus(*_split(args.from_bus))
    try:
        bus_b = open_bus(*_split(args.to_bus))
    except BusError:
        bus_a.shutdown()
        raise
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    directions = [Direction("a_to_b", bus_a, bus_b, forward, args.seed, stop),
                  Direction("b_to_a", bus_b, bus_a, backward, args.seed + 1, stop)]
    threads = [threading.Thread(target=fn, daemon=True) for d in directions for fn in (d.receive_loop, d.send_loop)]
    for thread in threads:
        thread.start()
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            time.sleep(0.1)
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=1.0)
        bus_a.shutdown()
        bus_b.shutdown()
    report = {}
    for d in directions:
        stats = vars(d.stats).copy()
        lat = sorted(stats.pop("added_latency_us"))
        stats["added_latency_us_p50"] = lat[len(lat) // 2] if lat else None
        stats["added_latency_us_p99"] = lat[int(0.99 * (len(lat) - 1))] if lat else None
        report[d.name] = stats
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report), flush=True)
    return 0
