"""One CAN bus's arbitration and timing: pure, with time as an argument.

- Each frame takes its exact time on the wire (bus/wire.py).
- One frame is on the wire at a time. Of the frames waiting when the wire comes free, the
  lowest identifier wins (bit by bit, dominant 0: an 11-bit frame beats a 29-bit one of
  its base id); a frame queued while the wire is idle starts at once.
- Each node has a transmit queue of `tx_queue` frames, sent in order. On overflow the
  oldest frame waiting is dropped and counted.
- It counts the load per LOAD_WINDOW_S window, and per identifier the frames, bits, drops
  and the queueing delay (from queued to its first bit on the wire).
"""

from __future__ import annotations

import math
from collections import defaultdict, deque
from dataclasses import dataclass, field

import can
from rhc_hil.bus.wire import FrameBits, frame_bits

LOAD_WINDOW_S = 0.1


def arbitration_key(msg: can.Message) -> tuple[int, ...]:
    """What arbitration compares, in order, as a tuple: the lower wins (dominant bits)."""
    ident = msg.arbitration_id
    remote = int(msg.is_remote_frame and not msg.is_fd)
    if msg.is_extended_id:  # base id, SRR (recessive), IDE (recessive), extension, RTR
        return ident >> 18, 1, 1, ident & 0x3FFFF, remote
    return ident, remote, 0, 0, 0


DEFAULT_TX_QUEUE = 32        # frames a node's controller holds before it drops the oldest


@dataclass
class Queued:
    """A frame waiting in a node's transmit queue."""

    msg: can.Message
    node: int
    queued_at: float
    seq: int
    bits: FrameBits
    seconds: float
    key: tuple[int, ...]


@dataclass
class Sent:
    """A frame whose last bit is on the wire: deliver it."""

    msg: can.Message
    node: int
    start: float
    end: float


@dataclass
class NodeCounts:
    sent: int = 0
    dropped: int = 0
    queue_max: int = 0
    present: bool = True
    queue: deque = field(default_factory=deque)


def percentile(values: list[float], q: float) -> float | None:
    """The q-th percentile (nearest rank) of `values`, None if there are none."""
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100 * len(ordered)) - 1))]


def add_busy(windows: dict[int, float], start: float, end: float, window_s: float) -> None:
    """Add the wire's busy time from `start` to `end` to `windows` (window number -> busy
    seconds, window k covering [k window_s, (k+1) window_s)): a frame across a window's edge
    counts in both, each its part."""
    for window in range(int(start / window_s), int(end / window_s) + 1):
        lo, hi = max(start, window * window_s), min(end, (window + 1) * window_s)
        if hi > lo:
            windows[window] += hi - lo


def window_loads(windows: dict[int, float], window_s: float, until: int) -> list[float]:
    """The load in % of each window from the first busy one up to (not including) window
    number `until`, idle windows in between included."""
    busy = sorted(w for w in windows if w < until)
    return [100.0 * windows.get(w, 0.0) / window_s for w in range(busy[0], until)] if busy else []


class Arbiter:
    """The bus: the nodes' transmit queues, the frame on the wire, and the counts."""

    def __init__(self, bitrate: float, data_bitrate: float | None = None, tx_queue: int = DEFAULT_TX_QUEUE) -> None:
        if not bitrate > 0 or (data_bitrate is not None and not data_bitrate > 0) or tx_queue < 1:
            raise ValueError("a bit-timed bus needs bitrate > 0, data_bitrate > 0 and tx_queue >= 1")
        self.bitrate, self.data_bitrate, self.tx_queue = float(bitrate), data_bitrate, tx_queue
        self.nodes: dict[int, NodeCounts] = {}
        self.free_at = -math.inf
        self.on_wire: Queued | None = None
        self.on_wire_until = -math.inf
        # when the last frame won arbitration: a frame queued at or after it, even once the
        # bus has been run past that moment with nothing else waiting, is arbitrated exactly
        # as if it had been queued in time
        self.decided_at = -math.inf
        self._seq = 0
        self.started_at: float | None = None
        self.frames = 0
        self.busy_s = 0.0
        self.bits_nominal = 0
        self.bits_data = 0
        self.dropped = 0
        self.windows: dict[int, float] = defaultdict(float)
        self.per_id: dict[int, dict] = {}
        self.delays: dict[int, list[float]] = defaultdict(list)

    def add_node(self) -> int:
        """A new node; returns its number."""
        number = len(self.nodes) + 1  # numbers are never reused: a node that left keeps its counts
        self.nodes[number] = NodeCounts()
        return number

    def remove_node(self, number: int) -> None:
        """The node leaves: what it still had queued never goes out (nor counts as dropped)."""
        node = self.nodes[number]
        node.present = False
        node.queue.clear()

    def enqueue(self, number: int, msg: can.Message, now: float) -> Queued | None:
        """Queue `msg` on node `number` at `now`; returns the frame dropped to make room, if
        any. Call advance(now) first, so that the wire has taken what it would have by then."""
        node = self.nodes[number]
        bits = frame_bits(msg)
        if self.started_at is None:
            self.started_at = now
        lost = None
        if len(node.queue) >= self.tx_queue:
            lost = node.queue.popleft()
            node.dropped += 1
            self.dropped += 1
            self._id_counts(lost.msg.arbitration_id)["dropped"] += 1
        self._seq += 1
        node.queue.append(Queued(msg, number, now, self._seq, bits, bits.seconds(self.bitrate, self.data_bitrate),
                                 arbitration_key(msg)))
        node.sent += 1
        node.queue_max = max(node.queue_max, len(node.queue))
        return lost

    def advance(self, now: float) -> tuple[list[Sent], float | None]:
        """Run the bus up to `now`: finish the frame on the wire, then arbitrate among the
        frames queued by the time the wire came free, and so on. Returns the frames
        finished, and when the next thing happens (None: nothing waits)."""
        finished: list[Sent] = []
        while True:
            if self.on_wire is not None:
                if self.on_wire_until > now:
                    return finished, self.on_wire_until
                sent = self.on_wire
                finished.append(Sent(sent.msg, sent.node, self.on_wire_until - sent.seconds, self.on_wire_until))
                self.free_at, self.on_wire = self.on_wire_until, None
            heads = [node.queue[0] for node in self.nodes.values() if node.queue]
            if not heads:
                return finished, None
            start = max(self.free_at, min(queued.queued_at for queued in heads))
            if start > now:
                return finished, start
            winner = min((q for q in heads if q.queued_at <= start), key=lambda q: (q.key, q.seq))
            self.nodes[winner.node].queue.popleft()
            self.on_wire, self.on_wire_until, self.decided_at = winner, start + winner.seconds, start
            self._count(winner, start, self.on_wire_until)

    def _count(self, queued: Queued, start: float, end: float) -> None:
        self.frames += 1
        self.busy_s += queued.seconds  # its exact duration: end - start, two large clock readings, rounds
        self.bits_nominal += queued.bits.nominal
        self.bits_data += queued.bits.data
        counts = self._id_counts(queued.msg.arbitration_id)
        counts["frames"] += 1
        counts["bits"] += queued.bits.total
        self.delays[queued.msg.arbitration_id].append(start - queued.queued_at)
        add_busy(self.windows, start, end, LOAD_WINDOW_S)

    def _id_counts(self, arbitration_id: int) -> dict:
        counts = self.per_id.get(arbitration_id)
        if counts is None:
            counts = self.per_id[arbitration_id] = {"frames": 0, "bits": 0, "dropped": 0}
        return counts

    def report(self, now: float) -> dict:
        """The figures so far: the load overall (busy time over the time since the first
        frame was queued) and per LOAD_WINDOW_S window from the first busy one to the last
        full one, in %; per identifier its frames, bits, drops and queueing delay."""
        elapsed = now - self.started_at if self.started_at is not None else 0.0
        loads = window_loads(self.windows, LOAD_WINDOW_S, int(now / LOAD_WINDOW_S))
        ids = {}
        for ident, counts in sorted(self.per_id.items()):
            delays = self.delays.get(ident, [])
            ids[f"0x{ident:03X}"] = {**counts, "queue_delay_us_p50": _us(percentile(delays, 50)),
                                     "queue_delay_us_p99": _us(percentile(delays, 99)),
                                     "queue_delay_us_max": _us(max(delays, default=None))}
        return {"bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "tx_queue": self.tx_queue,
                "elapsed_s": elapsed, "frames": self.frames, "bits_nominal": self.bits_nominal,
                "bits_data": self.bits_data, "busy_s": self.busy_s, "dropped": self.dropped,
                "load_pct": 100.0 * self.busy_s / elapsed if elapsed > 0 else 0.0,
                "load_window_s": LOAD_WINDOW_S, "load_pct_windows": loads,
                "load_pct_window_p50": percentile(loads, 50), "load_pct_window_max": max(loads, default=None),
                "per_id": ids,
                "nodes": [{"node": n, "sent": c.sent, "dropped": c.dropped, "queue_max": c.queue_max,
                           "present": c.present}
                          for n, c in self.nodes.items()]}


def _us(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e6
