"""The bit-timed bus as a python-can interface: `can.Bus(interface="rhc-wire", bitrate=...)`.

Every `WiredBus` opened on one channel in one process is a node on one shared bus
(bus/arbiter.py: exact frame times, lowest id first, bounded transmit queues). Hosted in
the fallback bus server (`rhc-hil bus-server --bitrate 500000`), every process of a run is
a node on it, as on a real bus.

The timing is exact in the bus's own time: a frame starts when the wire comes free or when
it was queued, whichever is later, however the host schedules this thread. A frame reaches
the other nodes when its last bit is sent and this thread has woken to hand it on, so a
stalled host adds its stall to what the receivers see, as a late interrupt would. `report`
names a JSON file written every second and when the bus closes.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from queue import Empty, SimpleQueue

import can
from rhc_hil.bus.arbiter import DEFAULT_TX_QUEUE, Arbiter

REPORT_EVERY_S = 1.0
# The thread that hands frames on wakes at most this often: a frame reaches its receivers up
# to this late (its time stamp stays its last bit's), and the host is spared a wake-up per
# frame. A classic 8-byte frame takes 0.25 ms at 500 kbit/s.
WAKE_GRANULARITY_S = 0.0005


class Wire:
    """One shared bus in this process: an Arbiter, the thread that runs it, and its nodes."""

    def __init__(self, channel: str, bitrate: float, data_bitrate: float | None, tx_queue: int,
                 report: str | None) -> None:
        self.channel, self.report_path = channel, report
        self.arbiter = Arbiter(bitrate, data_bitrate, tx_queue)
        self.condition = threading.Condition()
        self.nodes: dict[int, WiredBus] = {}
        self.held = False             # kept open with no node on it (a bus server's wire)
        self._open = True
        self._wakes_at = math.inf     # when the bus's thread wakes next by itself
        self._wall_minus_mono = time.time() - time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"rhc-wire {channel}", daemon=True)
        self._thread.start()

    def attach(self, node: WiredBus) -> int:
        """A new node on this wire; returns its number."""
        with self.condition:
            number = self.arbiter.add_node()
            self.nodes[number] = node
            return number

    def detach(self, number: int) -> None:
        """Node `number` leaves (what it still had queued never goes out); the last node to
        leave an unheld wire closes it."""
        with self.condition:
            self._step(time.monotonic())
            self.arbiter.remove_node(number)
            self.nodes.pop(number, None)
            last = not self.nodes and not self.held
        self.write_report()
        if last:
            _close_wire(self)

    def enqueue(self, number: int, msg: can.Message) -> None:
        """Queue a frame of node `number` now."""
        with self.condition:
            now = time.monotonic()
            self._step(now)
            self.arbiter.enqueue(number, msg, now)
            due = self._step(now)  # on the wire at once if it is idle
            if due is not None and due < self._wakes_at:
                self.condition.notify()  # else the thread wakes in time for it anyway

    def _step(self, now: float) -> float | None:
        """Advance the bus to `now` and hand on what finished (hold the condition)."""
        finished, due = self.arbiter.advance(now)
        for sent in finished:
            stamp = sent.end + self._wall_minus_mono
            msg = sent.msg
            for number, node in self.nodes.items():
                if (number == sent.node and not node.receive_own_messages) or not node.wants(msg):
                    continue  # the filters of a node's controller drop the rest in hardware
                node.rx.put(can.Message(
                    timestamp=stamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                    is_remote_frame=msg.is_remote_frame, dlc=msg.dlc, data=msg.data, is_fd=msg.is_fd,
                    bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator,
                    is_rx=number != sent.node, channel=self.channel))
        return due

    def _run(self) -> None:
        reported_at = time.monotonic()
        with self.condition:
            while self._open:
                now = time.monotonic()
                due = self._step(now)
                if now - reported_at >= REPORT_EVERY_S:
                    reported_at = now
                    self.condition.release()
                    try:
                        self.write_report()
                    finally:
                        self.condition.acquire()
                    continue
                # frames that end within WAKE_GRANULARITY_S of each other are handed on together
                wait = REPORT_EVERY_S if due is None else min(REPORT_EVERY_S, max(WAKE_GRANULARITY_S, due - now))
                self._wakes_at = now + wait
                self.condition.wait(timeout=wait)
                self._wakes_at = math.inf

    def close(self) -> None:
        """Stop the thread that hands frames on."""
        with self.condition:
            self._open = False
            self.condition.notify()
        self._thread.join(timeout=2.0)

    def report(self) -> dict:
        """The bus's figures so far (see Arbiter.report), with its channel."""
        with self.condition:
            now = time.monotonic()
            self._step(now)
            return {"channel": self.channel, **self.arbiter.report(now)}

    def write_report(self) -> None:
        """Replace the report file (if any) with the figures so far, atomically."""
        if self.report_path:
            write_report_file(self.report_path, self.report())


def write_report_file(path: str, figures: dict) -> None:
    """Replace the JSON file `path` with `figures`, atomically: a reader never sees half."""
    target = Path(path)
    partial = target.with_name(target.name + ".part")
    partial.write_text(json.dumps(figures, indent=1) + "\n")
    os.replace(partial, target)


def compile_filters(filters) -> list[tuple[int, int, bool | None]]:
    """python-can `can_filters` as (id & mask, mask, extended or None) triples."""
    return [(f["can_id"] & f["can_mask"], f["can_mask"], f.get("extended")) for f in filters or ()]


def filters_pass(compiled: list[tuple[int, int, bool | None]], msg: can.Message) -> bool:
    """Whether `msg` passes compiled filters, as a CAN controller's acceptance filters would
    (no filters pass everything)."""
    if not compiled:
        return True
    ident = msg.arbitration_id
    return any(ident & mask == can_id and (extended is None or extended == msg.is_extended_id)
               for can_id, mask, extended in compiled)


_wires: dict[str, Wire] = {}
_wires_lock = threading.Lock()


def _wire_for(channel: str, bitrate: float, data_bitrate: float | None, tx_queue: int, report: str | None) -> Wire:
    with _wires_lock:
        wire = _wires.get(channel)
        if wire is None:
            wire = _wires[channel] = Wire(channel, bitrate, data_bitrate, tx_queue, report)
        elif (wire.arbiter.bitrate, wire.arbiter.data_bitrate) != (float(bitrate), data_bitrate):
            raise can.CanInitializationError(
                f"rhc-wire channel {channel} runs at {wire.arbiter.bitrate:g}/{wire.arbiter.data_bitrate} bit/s, "
                f"not {bitrate}/{data_bitrate}")
        return wire


def hold_wire(channel: str, bitrate: float, data_bitrate: float | None = None, tx_queue: int = DEFAULT_TX_QUEUE,
              report: str | None = None) -> Wire:
    """Open the wire of `channel` and keep it open with no node on it, so that its counts
    run for as long as the caller (a bus server) lives; release it with `release_wire`."""
    wire = _wire_for(channel, bitrate, data_bitrate, tx_queue, report)
    wire.held = True
    return wire


def release_wire(wire: Wire) -> None:
    """Write the held wire's last report and close it."""
    wire.held = False
    wire.write_report()
    _close_wire(wire)


def _close_wire(wire: Wire) -> None:
    with _wires_lock:
        if _wires.get(wire.channel) is wire:
            del _wires[wire.channel]
    wire.close()


class WiredBus(can.BusABC):
    """One node on a bit-timed wire (see the module's docstring)."""

    def __init__(self, channel: str = "rhc-wire", bitrate: int = 500_000, data_bitrate: int | None = None,
                 fd: bool = False, tx_queue: int = DEFAULT_TX_QUEUE, report: str | None = None,
                 receive_own_messages: bool = False, **kwargs) -> None:
        data = f", data {data_bitrate}" if data_bitrate else ""
        self.channel_info = f"rhc-wire {channel} at {bitrate} bit/s{data}"
        self.fd = bool(fd or data_bitrate)
        self.receive_own_messages = receive_own_messages
        self.rx: SimpleQueue[can.Message] = SimpleQueue()
        try:
            self.wire = _wire_for(str(channel), bitrate, data_bitrate, int(tx_queue), report)
        except ValueError as error:
            raise can.CanInitializationError(str(error)) from error
        self.number = self.wire.attach(self)
        super().__init__(channel=channel, **kwargs)

    def _apply_filters(self, filters) -> None:
        self._wanted = compile_filters(filters)

    def wants(self, msg: can.Message) -> bool:
        """Whether this node's filters pass `msg` (all pass without filters)."""
        return filters_pass(getattr(self, "_wanted", None), msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue `msg` for the wire; it never blocks (a full queue drops its oldest frame)."""
        if msg.is_fd and not self.fd:
            raise can.CanOperationError("an FD frame on a classic rhc-wire bus (give it a data_bitrate)")
        self.wire.enqueue(self.number, msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return (self.rx.get_nowait() if timeout == 0 else self.rx.get(timeout=timeout)), False
        except Empty:
            return None, False

    def shutdown(self) -> None:
        if getattr(self, "_is_shutdown", False):
            return
        self.wire.detach(self.number)
        super().shutdown()
