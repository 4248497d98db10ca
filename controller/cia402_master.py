"""The controller's side of CiA 402: a CANopen master for one robot's two wheel drives,
on python-canopen's `BaseNode402`.

`WheelDrives.bring_up` does what a master does at start, each step one line of error
(`MasterError`, naming the node and the object) if the drive will not:
- waits for each drive's heartbeat (0x1017) and sets it PRE-OPERATIONAL;
- reads its PDO mapping by SDO and checks it against what the master needs (the controlword
  and target velocity in RPDO1, the statusword in TPDO1, position and velocity actual in
  TPDO2); a mapping that differs is written by SDO, and a drive that refuses it is an error;
- reads its units (the factor group, 0x608F-0x6092) and sets the SYNC period 0x1006;
- starts SYNC, sets the drives OPERATIONAL, in cyclic synchronous velocity, and takes each
  through the power states to OPERATION ENABLED.

Then every SYNC each drive sends its position and velocity; `on_sample` hears both wheels of
one SYNC together, stamped as the first was heard. `command` sends both wheels' speeds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import canopen
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from rhc_hil.bus.cia402_units import WheelUnits

from .odometry import int32_step

# what the master needs in each PDO (python-canopen's names of the maps)
NEEDED_MAPPING = {("rpdo", 1): (0x6040, 0x60FF), ("tpdo", 1): (0x6041,), ("tpdo", 2): (0x6064, 0x606C)}
MAPPING_INDEX = {"rpdo": 0x1600, "tpdo": 0x1A00}
CW_ENABLE, CW_QUICK_STOP = 0x0F, 0x02
STOPPED_RAD_S = 0.05  # a wheel this slow is at rest
BRING_UP_STEP_S = 3.0  # how long one power state or mode may take to show, at start
MOVES_REMEMBERED = 1024  # moves awaiting their sight in force (at Ts = 0.1 s, 100 s of them)


class MasterError(RuntimeError):
    """A drive will not do what the master needs; the message is one line naming the node and
    the object."""


@dataclass(frozen=True)
class WheelSample:
    """Both wheels as sampled at one SYNC: angles (rad), speeds (rad/s), heard at (monotonic s)."""

    heard_at: float
    left_rad: float
    right_rad: float
    left_rad_s: float
    right_rad_s: float


def wheel_nodes(robot: int) -> tuple[int, int]:
    """The node ids of robot `robot`'s left and right wheel drives: 2K-1 and 2K."""
    return 2 * robot - 1, 2 * robot


class WheelDrives:
    """Robot `robot`'s two CiA 402 drives on `network`, driven in cyclic synchronous velocity."""

    def __init__(self, network: canopen.Network, robot: int, eds: str, cycle_s: float) -> None:
        self.network = network
        self.cycle_s = cycle_s
        try:
            self.nodes = tuple(BaseNode402(node, canopen.import_od(eds, node)) for node in wheel_nodes(robot))
        except Exception as exc:  # import_od raises what its parser meets
            raise MasterError(f"EDS {eds}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        for node in self.nodes:
            network.add_node(node)
            # BaseNode402 waits 0.4-0.8 s for a state or a mode to show; over a link that holds
            # each RPDO back by the injected delay (up to seconds) that is too short to come up
            node.TIMEOUT_SWITCH_OP_MODE = node.TIMEOUT_SWITCH_STATE_SINGLE = BRING_UP_STEP_S
            node.TIMEOUT_SWITCH_STATE_FINAL = 4 * BRING_UP_STEP_S
        self.units: dict[int, WheelUnits] = {}
        self._last: dict[int, tuple[float, int, int]] = {}
        self._unwrapped: dict[int, tuple[int, int]] = {}  # node: (last raw position, the count it unwraps to)
        self._lock = threading.Lock()
        self.listener: Callable[[WheelSample], None] | None = None
        self.samples = 0
        self._sent: dict[int, float] = {}     # move number: when it was sent (monotonic s)
        self._in_force = 0
        self.latencies: list[float] = []      # each move's time from sent to seen in force

    # ----- start ------------------------------------------------------------------------------
    def bring_up(self, timeout_s: float = 10.0) -> None:
        """Everything a master does at start, up to both drives in OPERATION ENABLED."""
        for node in self.nodes:
            try:
                node.nmt.wait_for_heartbeat(timeout_s)
            except canopen.nmt.NmtError:
                raise MasterError(f"node {node.id}: no heartbeat (0x1017) within {timeout_s:g} s") from None
            node.nmt.state = "PRE-OPERATIONAL"
            self._check_mapping(node)
            try:
                self.units[node.id] = WheelUnits.from_objects(lambda index, sub, n=node: n.sdo[index][sub].raw)
                node.sdo[0x1006].raw = round(self.cycle_s * 1e6)
            except ValueError as exc:
                raise MasterError(f"node {node.id}: {exc}") from None
            except (SdoAbortedError, SdoCommunicationError) as exc:
                raise MasterError(f"node {node.id}: the units or 0x1006: {exc}") from None
            node.setup_pdos(upload=False)  # BaseNode402's own view of the maps just checked
            node.tpdo[2].add_callback(self._heard)
        if any(v.index == 0x2001 for v in self.nodes[0].tpdo[1]):
            self.nodes[0].tpdo[1].add_callback(self._move_seen)
        self.network.sync.start(self.cycle_s)
        for node in self.nodes:
            node.nmt.state = "OPERATIONAL"
            node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
            if node.op_mode != "CYCLIC SYNCHRONOUS VELOCITY":
                raise MasterError(f"node {node.id}: 0x6061 shows {node.op_mode}, not CYCLIC SYNCHRONOUS VELOCITY")
            node.rpdo[1]["Target velocity"].raw = 0
            try:
                node.state = "OPERATION ENABLED"
            except RuntimeError:
                raise MasterError(f"node {node.id}: 0x6041 says {node.state}: the drive never reached "
                                  "OPERATION ENABLED") from None

    def _check_mapping(self, node: BaseNode402) -> None:
        """The PDO mapping as the drive holds it, read by SDO; written where it lacks an object."""
        try:
            node.pdo.read()
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise MasterError(f"node {node.id}: its PDO mapping cannot be read: {exc}") from None
        for (kind, number), needed in NEEDED_MAPPING.items():
            pdo = getattr(node, kind)[number]
            if all(index in {v.index for v in pdo} for index in needed) and pdo.enabled:
                continue
            index = MAPPING_INDEX[kind] + number - 1
            pdo.clear()
            for wanted in needed:
                pdo.add_variable(wanted)
            pdo.enabled = True
            if kind == "tpdo":
                pdo.trans_type = 1
            try:
                pdo.save()
            except (SdoAbortedError, SdoCommunicationError) as exc:
                raise MasterError(f"node {node.id}: 0x{index:04X}: the drive refuses the mapping ({exc})") from None

    # ----- samples and commands ---------------------------------------------------------------
    def _heard(self, pdo) -> None:
        """A TPDO2 (position, velocity) of one drive; both of one SYNC make a sample."""
        heard = time.monotonic()
        node_id = pdo.pdo_node.node.id
        position, velocity = pdo["Position actual value"].raw, pdo["Velocity actual value"].raw
        with self._lock:
            self._last[node_id] = (heard, self._unwrap(node_id, position), velocity)
            left, right = (self._last.get(node.id) for node in self.nodes)
            if left is None or right is None or abs(left[0] - right[0]) > 0.5 * self.cycle_s:
                return
            del self._last[self.nodes[0].id], self._last[self.nodes[1].id]
        units_left, units_right = self.units[self.nodes[0].id], self.units[self.nodes[1].id]
        sample = WheelSample(heard_at=min(left[0], right[0]), left_rad=units_left.radians(left[1]),
                             right_rad=units_right.radians(right[1]), left_rad_s=units_left.radians(left[2]),
                             right_rad_s=units_right.radians(right[2]))
        self.samples += 1
        if self.listener is not None:
            self.listener(sample)

    def _unwrap(self, node_id: int, raw: int) -> int:
        """A 32-bit position as a count that does not wrap."""
        last, count = self._unwrapped.get(node_id, (raw, raw))
        count += int32_step(raw, last)
        self._unwrapped[node_id] = (raw, count)
        return count

    def _move_seen(self, pdo) -> None:
        """TPDO1 of the left drive: a move newly in force is one latency sample."""
        heard = time.monotonic()
        move = pdo["Move in force"].raw
        if move != self._in_force:
            self._in_force = move
            sent = self._sent.pop(move, None)
            if sent is not None:
                self.latencies.append(heard - sent)

    def command(self, left_rad_s: float, right_rad_s: float, move: int = 0) -> None:
        """Both wheels' speeds, as target velocities in RPDO1 (taken at the next SYNC), under
        the move number `move` (1..65535; 0: not timed)."""
        sent = time.monotonic()
        for node, speed in zip(self.nodes, (left_rad_s, right_rad_s), strict=True):
            rpdo = node.rpdo[1]
            rpdo["Controlword"].raw = CW_ENABLE
            rpdo["Target velocity"].raw = round(self.units[node.id].feed(speed))
            if move and any(v.index == 0x2000 for v in rpdo):
                rpdo["Move number"].raw = move
            rpdo.transmit()
        if move:
            self._sent[move] = sent
            if len(self._sent) > MOVES_REMEMBERED:
                self._sent.pop(next(iter(self._sent)))

    def stop(self, timeout_s: float = 2.0) -> None:
        """Both wheels to rest together (target 0, so the robot does not turn as one wheel
        coasts), then a quick stop of each, still sampled at SYNC until they stand (or
        `timeout_s`), then SYNC stops."""
        deadline = time.monotonic() + timeout_s
        self.command(0.0, 0.0)
        while time.monotonic() < deadline and not self._at_rest():
            time.sleep(self.cycle_s)
        for node in self.nodes:
            node.rpdo[1]["Target velocity"].raw = 0
            node.controlword = CW_QUICK_STOP
        while time.monotonic() < deadline and any(n.state == "QUICK STOP ACTIVE" for n in self.nodes):
            time.sleep(self.cycle_s)
        time.sleep(2 * self.cycle_s)  # the last samples, at rest
        self.network.sync.stop()

    def _at_rest(self) -> bool:
        """Both wheels' last velocity actual below STOPPED_RAD_S."""
        speeds = [(node.tpdo_values.get(0x606C), self.units[node.id]) for node in self.nodes]
        return all(speed is not None and abs(units.radians(speed)) < STOPPED_RAD_S for speed, units in speeds)
