"""The controller's side of CiA 402: a CANopen master of robots with two wheel drives each,
on python-canopen's `BaseNode402`.

`bring_up` does what a master does at start, each step one line of error (`MasterError`,
naming the node and the object) if a drive will not:
- waits for each drive's heartbeat (0x1017) and sets it PRE-OPERATIONAL;
- reads its PDO mapping by SDO and checks it against what the master needs (the controlword
  and target velocity in RPDO1, the statusword in TPDO1, position and velocity actual in
  TPDO2); a mapping that differs is written by SDO, and a drive that refuses it is an error;
- reads its units (the factor group, 0x608F-0x6092) and sets the SYNC period 0x1006;
- starts SYNC (one producer for the whole network), sets the drives OPERATIONAL, in cyclic
  synchronous velocity, and takes each through the power states to OPERATION ENABLED, one
  state at a time for all drives together, so that a drive that stays put is named with the
  state it stays in.

Then every SYNC each drive sends its position and velocity; a robot's `WheelDrives` hears
both wheels of one SYNC together, stamped as the first was heard, and `command` sends both
wheels' speeds. `stop` brings every robot to rest and then stops SYNC.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import canopen
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from rhc_hil.bus.cia402_units import WheelUnits

from .odometry import int32_step

# what the master needs in each PDO (python-canopen's names of the maps)
NEEDED_MAPPING = {("rpdo", 1): (0x6040, 0x60FF), ("tpdo", 1): (0x6041,), ("tpdo", 2): (0x6064, 0x606C)}
MAPPING_INDEX = {"rpdo": 0x1600, "tpdo": 0x1A00}
CW_ENABLE, CW_QUICK_STOP = 0x0F, 0x02
STOPPED_RAD_S = 0.05  # a wheel this slow is at rest
BRING_UP_STEP_S = 3.0  # how long one power state or mode may take to show, at start
POWER_UP = ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED")  # transitions 2, 3, 4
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
            # BaseNode402 waits 0.5 s for a mode to show; over a link that holds each frame back
            # by the injected delay (up to seconds) that is too short to come up
            node.TIMEOUT_SWITCH_OP_MODE = BRING_UP_STEP_S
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
    def configure(self, timeout_s: float = 10.0) -> None:
        """What a master does before SYNC starts: each drive's heartbeat awaited, its PDO
        mapping checked (and written where it lacks an object), its units read, 0x1006 set."""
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

    def operational(self) -> None:
        """Once SYNC runs: both drives OPERATIONAL, in cyclic synchronous velocity, target 0."""
        for node in self.nodes:
            node.nmt.state = "OPERATIONAL"
            node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
            if node.op_mode != "CYCLIC SYNCHRONOUS VELOCITY":
                raise MasterError(f"node {node.id}: 0x6061 shows {node.op_mode}, not CYCLIC SYNCHRONOUS VELOCITY")
            node.rpdo[1]["Target velocity"].raw = 0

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

    def quick_stop(self) -> None:
        """Target 0 and a quick stop (0x6040 bit 2 cleared) to each drive."""
        for node in self.nodes:
            node.rpdo[1]["Target velocity"].raw = 0
            node.controlword = CW_QUICK_STOP

    def enabled(self) -> bool:
        """Whether a drive still shows OPERATION ENABLED or QUICK STOP ACTIVE (its statusword
        as last heard)."""
        return any(n.state in ("OPERATION ENABLED", "QUICK STOP ACTIVE") for n in self.nodes)

    def at_rest(self) -> bool:
        """Both wheels' last velocity actual below STOPPED_RAD_S."""
        speeds = [(node.tpdo_values.get(0x606C), self.units[node.id]) for node in self.nodes]
        return all(speed is not None and abs(units.radians(speed)) < STOPPED_RAD_S for speed, units in speeds)


def bring_up(network: canopen.Network, robots: list[WheelDrives], cycle_s: float, timeout_s: float) -> None:
    """Every robot's drives configured, SYNC started (one producer for the network), then
    each drive to OPERATION ENABLED; MasterError in one line if one will not."""
    for drives in robots:
        drives.configure(timeout_s)
    network.sync.start(cycle_s)
    for drives in robots:
        drives.operational()
    power_up([node for drives in robots for node in drives.nodes], cycle_s)


def power_up(nodes: list[BaseNode402], cycle_s: float) -> None:
    """Every drive through READY TO SWITCH ON and SWITCHED ON to OPERATION ENABLED, all of
    them a state at a time (a link's delay is waited for once per state, not once per drive);
    MasterError naming the first drive that does not show a state within BRING_UP_STEP_S, and
    the state it shows instead."""
    for state in POWER_UP:
        for node in nodes:
            if node.state != state:
                try:
                    node.controlword = State402.TRANSITIONTABLE[(node.state, state)]
                except KeyError:
                    raise MasterError(f"node {node.id}: 0x6041 says {node.state}: the drive cannot go to "
                                      f"{state}") from None
        deadline = time.monotonic() + BRING_UP_STEP_S
        while time.monotonic() < deadline and any(node.state != state for node in nodes):
            time.sleep(cycle_s)
        stuck = next((node for node in nodes if node.state != state), None)
        if stuck is not None:
            raise MasterError(f"node {stuck.id}: 0x6041 says {stuck.state}: the drive does not go to {state}")


def stop(network: canopen.Network, robots: list[WheelDrives], cycle_s: float, timeout_s: float = 2.0) -> None:
    """Every robot's wheels to rest together (target 0, so no robot turns as one wheel
    coasts), then a quick stop of each drive, still sampled at SYNC until every drive shows
    it has left OPERATION ENABLED and QUICK STOP ACTIVE (or `timeout_s`, which must cover
    the link's delay twice), then SYNC stops: a drive still enabled would fault on the lost
    SYNC."""
    deadline = time.monotonic() + timeout_s
    for drives in robots:
        drives.command(0.0, 0.0)
    while time.monotonic() < deadline and not all(d.at_rest() for d in robots):
        time.sleep(cycle_s)
    for drives in robots:
        drives.quick_stop()
    while time.monotonic() < deadline and any(d.enabled() for d in robots):
        time.sleep(cycle_s)
    time.sleep(2 * cycle_s)  # the last samples, at rest
    network.sync.stop()
