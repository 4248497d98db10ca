"""One simulated wheel drive as a CiA 402 device: python-canopen's LocalNode (SDO server,
NMT, heartbeat, EMCY) with the drive's own glue around it (firmware_sim.cia402.pdo).

`on_frame` only queues what the bus brings, with the instant it was heard (it runs on the
bus's thread); `step(now, ...)` does the rest on the loop's, in arrival order:
- RPDOs write their mapped objects once the injected transport delay (firmware_sim.transport)
  is over; SYNC latches 0x60FF for cyclic synchronous velocity and sends the TPDOs due on it,
  each sampled at that step;
- the controlword runs the power state machine (firmware_sim.cia402.power);
- the watchdogs: SYNC missing for 3 communication cycles (0x1006), an RPDO missing for
  its event timer (0x140x:05), the consumer heartbeat (0x1016); each sends its EMCY and
  reacts as 0x6007 says;
- the velocity demand for the wheel's speed loop: 0x60FF at the last SYNC (mode 9) or
  ramped at 0x6083/0x6084 (mode 3), down the quick stop ramp (0x6085) when stopping, or
  None when the power stage is off and the wheel coasts.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError
from rhc_hil.bus.cia402_units import WheelUnits

from ..transport import TransportDelay
from .pdo import (
    RPDO_COMMUNICATION,
    RPDO_MAPPING,
    TPDO_COMMUNICATION,
    TPDO_MAPPING,
    check_mapping,
    entry_of,
    pack,
    read_pdo,
    unpack,
)
from .power import ABORT_CODES, QUICK_STOP_CODES, Power, drives_torque, next_state, statusword

EDS_FILE = Path(__file__).with_name("wheel_drive.eds")
# SYNC missing this many communication cycles (0x1006) is a loss: three, so that a master's
# late SYNC on a shared host (a few ms) is no loss, while a master gone is one within 30 ms
SYNC_LOST_CYCLES = 3.0
STOPPED_BELOW_RAD_S = 0.05    # the ramp of a stop is over once the wheel is slower than this
MODE_PROFILE_VELOCITY, MODE_CSV = 3, 9
MODES = (0, MODE_PROFILE_VELOCITY, MODE_CSV)  # 0x6060's values taken; 0x6502 in the EDS says the same
# EMCY error codes (CiA 301 and 402)
EMCY_RESET = 0x0000
EMCY_HEARTBEAT = 0x8130       # life guard or heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC_LOST = 0x8100       # communication, generic: no SYNC within its cycle
EMCY_PDO_LENGTH = 0x8210      # PDO not processed: length error
ERROR_REGISTER_GENERIC, ERROR_REGISTER_COMMUNICATION = 0x01, 0x10
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 129, 130
NMT_PRE_OPERATIONAL = 127
HISTORY_LENGTH = 8            # 0x1003's standard error fields


def load_od(node_id: int, eds: str | Path = EDS_FILE) -> canopen.ObjectDictionary:
    """The drive's object dictionary for `node_id` from its EDS; a file that does not parse
    is a ValueError naming it."""
    if not Path(eds).is_file():
        raise ValueError(f"EDS {eds}: no such file")
    try:
        return canopen.import_od(str(eds), node_id)
    except Exception as exc:  # import_od raises what its parser meets
        raise ValueError(f"EDS {eds}: {exc}") from None


class _DriveNode(canopen.LocalNode):
    """A LocalNode that tells its drive after each write has been stored."""

    def __init__(self, node_id: int, od: canopen.ObjectDictionary) -> None:
        super().__init__(node_id, od)
        self.written = 0  # how many writes have been stored

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        self.written += 1


class WheelDrive:
    """One wheel's drive on the bus as CiA 402 node `node_id`."""

    def __init__(self, node_id: int, network: canopen.Network, eds: str | Path = EDS_FILE,
                 transport: TransportDelay | None = None) -> None:
        self.od = load_od(node_id, eds)
        self.node = _DriveNode(node_id, self.od)
        self.id = node_id
        self.network = network
        self._inbox: deque[tuple[float, int, bytes]] = deque()
        self.transport = transport or TransportDelay()
        self._in_transit: deque[tuple[float, int, bytes]] = deque()  # RPDOs on their way to the drive
        self.node.add_write_callback(self._check_write)
        network.add_node(self.node)
        network.subscribe(0x000, self._hear)          # NMT, to tell its two resets apart
        self._rpdo_cob_ids: set[int] = set()
        self._consumer_heartbeat: tuple[int, float] | None = None
        self._written = -1
        self._refresh()
        self.power = Power.NOT_READY_TO_SWITCH_ON
        self._previous_controlword = 0
        self.csv_target = 0.0            # feed/s, latched at the last SYNC
        self.demand_rad_s = 0.0
        self.last_sync: float | None = None
        self.syncs = 0
        self._rpdo_seen: dict[int, float] = {}
        self._heartbeat_seen: float | None = None
        self.emcy_sent: list[int] = []
        self.faults = 0
        self._heartbeat_due: float | None = None
        self.safe_torque_off = False     # the STO input open: the drive stays in SWITCH ON DISABLED

    # ----- bus thread -----------------------------------------------------------------------
    def on_frame(self, can_id: int, data: bytes, heard_at: float) -> None:
        """A frame the drive listens to, heard at `heard_at` (monotonic s): queued for `step`."""
        self._inbox.append((heard_at, can_id, bytes(data)))

    def _hear(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """The bus thread's callback: the frame, stamped on the monotonic clock as it is heard
        (python-can's own timestamp is wall-clock time)."""
        self.on_frame(can_id, data, time.monotonic())

    def _refresh(self) -> None:
        """Read the PDOs, SYNC's COB-ID, the units and the consumer heartbeat as they stand
        once anything was written, and listen on the COB-IDs they name."""
        if self._written == self.node.written:
            return
        self._written = self.node.written
        self.rpdos = [read_pdo(self.value, RPDO_COMMUNICATION, RPDO_MAPPING, k) for k in (1, 2)]
        self.tpdos = [read_pdo(self.value, TPDO_COMMUNICATION, TPDO_MAPPING, k) for k in (1, 2)]
        self.units = WheelUnits.from_objects(self.value)
        self.sync_cob_id = self.value(0x1005) & 0x7FF
        wanted = {pdo.cob_id for pdo in self.rpdos if pdo.valid} | {self.sync_cob_id}
        heartbeat = self.value(0x1016, 1)
        producer = (heartbeat >> 16) & 0x7F
        if producer:
            wanted.add(0x700 + producer)
        for cob_id in self._rpdo_cob_ids - wanted:
            self.network.unsubscribe(cob_id, self._hear)
        for cob_id in wanted - self._rpdo_cob_ids:
            self.network.subscribe(cob_id, self._hear)
        self._rpdo_cob_ids = wanted
        timeout_ms = heartbeat & 0xFFFF
        self._consumer_heartbeat = (0x700 + producer, timeout_ms / 1000.0) if producer and timeout_ms else None

    def _check_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """A master's SDO write the drive refuses raises the SDO abort it answers with."""
        if RPDO_MAPPING <= index < RPDO_MAPPING + 0x200 or TPDO_MAPPING <= index < TPDO_MAPPING + 0x200:
            if subindex == 0:
                count = data[0]
                entries = [entry_of(self.value(index, k)) for k in range(1, count + 1)]
                if count > 8:
                    raise SdoAbortedError(0x0609_0031)  # value too high
                code = check_mapping(entries, self._mappable)
                if code is not None:
                    raise SdoAbortedError(code)
            elif self._mappable(*entry_of(int.from_bytes(data, "little"))[:2]) is None:
                raise SdoAbortedError(0x0604_0041)
        if index in (0x608F, 0x6090, 0x6091, 0x6092) and subindex and not int.from_bytes(data, "little"):
            raise SdoAbortedError(0x0609_0032)  # value too low: a ratio needs two positive numbers
        if index == 0x605A and int.from_bytes(data, "little", signed=True) not in QUICK_STOP_CODES:
            raise SdoAbortedError(0x0609_0030)  # value range exceeded
        if index == 0x6007 and int.from_bytes(data, "little", signed=True) not in ABORT_CODES:
            raise SdoAbortedError(0x0609_0030)

    def _mappable(self, index: int, subindex: int) -> int | None:
        try:
            obj = self.od[index]
            obj = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]
        except KeyError:
            return None
        return len(obj) if obj.pdo_mappable else None

    # ----- objects ----------------------------------------------------------------------------
    def _variable(self, index: int, subindex: int = 0):
        obj = self.od[index]
        return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]

    def value(self, index: int, subindex: int = 0) -> int:
        """An object's value as the drive holds it now."""
        return self._variable(index, subindex).decode_raw(self.node.get_data(index, subindex))

    def store(self, index: int, value: int, subindex: int = 0) -> None:
        """Set an object the drive itself updates (no write callbacks)."""
        self.node.data_store.setdefault(index, {})[subindex] = self._variable(index, subindex).encode_raw(value)

    # ----- faults ---------------------------------------------------------------------------
    def emcy(self, code: int, register: int) -> None:
        """Send an EMCY and record it in 0x1001, 0x1003 and 0x603F."""
        history = [self.value(0x1003, k) for k in range(1, HISTORY_LENGTH)]
        for k, old in enumerate([code, *history], start=1):
            self.store(0x1003, old, k)
        self.store(0x1003, min(HISTORY_LENGTH, self.value(0x1003, 0) + 1), 0)
        self.store(0x1001, self.value(0x1001) | register | ERROR_REGISTER_GENERIC)
        self.store(0x603F, code)
        self.node.emcy.send(code, self.value(0x1001))
        self.emcy_sent.append(code)

    def _connection_lost(self, code: int) -> None:
        """A lost SYNC, RPDO or heartbeat: its EMCY, then the reaction 0x6007 asks for."""
        if self.power not in (Power.OPERATION_ENABLED, Power.QUICK_STOP_ACTIVE):
            return
        self.emcy(code, ERROR_REGISTER_COMMUNICATION)
        reaction = self.value(0x6007)
        if reaction == 1:
            self.power = Power.FAULT_REACTION_ACTIVE
            self.faults += 1
        elif reaction == 2:
            self.power = Power.SWITCH_ON_DISABLED
        elif reaction == 3 and self.power is Power.OPERATION_ENABLED:
            self.power = Power.QUICK_STOP_ACTIVE

    # ----- the loop -------------------------------------------------------------------------
    def start(self, now: float) -> None:
        """Boot: the boot-up message and PRE-OPERATIONAL, then the heartbeat (0x1017) from one
        heartbeat period later, as CiA 301 has it. (python-canopen's NmtSlave would send its
        first heartbeat at once, back to back with the boot-up, and a master waiting for the
        boot-up can wake to the heartbeat instead.)"""
        nmt = self.node.nmt
        nmt.stop_heartbeat()
        nmt.send_command(NMT_RESET_NODE)  # the boot-up message
        nmt._state = NMT_PRE_OPERATIONAL  # entered by itself, without starting the heartbeat yet
        self._heartbeat_due = now + self.value(0x1017) / 1000.0

    def _reset(self, command: int, now: float) -> None:
        """NMT reset node (every object back to the EDS) or reset communication (0x1000-0x1FFF)."""
        store = self.node.data_store
        for index in list(store):
            if command == NMT_RESET_NODE or index < 0x2000:
                del store[index]
        if command == NMT_RESET_NODE:
            self.power = Power.NOT_READY_TO_SWITCH_ON
        self._rpdo_seen.clear()
        self.last_sync = None
        self._written = -1
        self._refresh()
        self.start(now)

    def step(self, now: float, speed_rad_s: float, angle_rad: float) -> None:
        """Take what the bus brought up to `now`, with the wheel at `speed_rad_s` and
        `angle_rad` (its TPDOs sample these), then read the controlword."""
        self._refresh()  # a master may have remapped the PDOs or changed the units over SDO
        self.transport.step(now)
        units = self.units
        self._publish_actuals(units, speed_rad_s, angle_rad)
        if self._heartbeat_due is not None and now >= self._heartbeat_due:
            self._heartbeat_due = None
            self.node.nmt.start_heartbeat(self.value(0x1017))
        while self._inbox:
            heard, can_id, data = self._inbox.popleft()
            if can_id == 0:
                if data[:1] and data[0] in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION) and data[1:2] in (b"\0",
                                                                                                   bytes([self.id])):
                    self._reset(data[0], now)
                continue
            if self._consumer_heartbeat and can_id == self._consumer_heartbeat[0]:
                self._heartbeat_seen = heard
                continue
            if self.node.nmt.state != "OPERATIONAL":
                continue
            if can_id == self.sync_cob_id:
                self._arrived(heard)  # what reached the drive before this SYNC counts at it
                self._on_sync(heard)
            else:
                self._in_transit.append((self.transport.available_at(heard), can_id, data))
        self._arrived(now)
        if self.node.nmt.state == "OPERATIONAL":
            self._watch(now)
        controlword = self.value(0x6040)
        ramp_done = abs(self.demand_rad_s) == 0.0 and abs(speed_rad_s) < STOPPED_BELOW_RAD_S
        state = next_state(self.power, controlword, self._previous_controlword, self.value(0x605A), ramp_done,
                           self.safe_torque_off)
        if self.power is Power.FAULT and state is Power.SWITCH_ON_DISABLED:
            self.store(0x1001, 0)
            self.store(0x603F, 0)
            self.node.emcy.reset()
            self.emcy_sent.append(EMCY_RESET)
        if state is Power.OPERATION_ENABLED and self.power is not Power.OPERATION_ENABLED:
            self.demand_rad_s = speed_rad_s  # bumpless: the demand starts where the wheel is
            self.csv_target = float(self.value(0x60FF))  # and CSV from what the master asks now
        self.power = state
        self._previous_controlword = controlword
        mode = self.value(0x6060)
        if mode in MODES:
            self.store(0x6061, mode)
        self.store(0x6041, statusword(self.power, self._target_reached(units, speed_rad_s)))

    def _publish_actuals(self, units: WheelUnits, speed_rad_s: float, angle_rad: float) -> None:
        self.store(0x6063, _int32(units.increments(angle_rad)))
        self.store(0x6064, _int32(units.feed(angle_rad)))
        self.store(0x606C, _int32(units.feed(speed_rad_s)))

    def _on_sync(self, heard: float) -> None:
        self.last_sync = heard
        self.syncs += 1
        self.csv_target = float(self.value(0x60FF))
        self.store(0x2001, self.value(0x2000))  # the move taken with it, for the master to time
        for pdo in self.tpdos:
            if pdo.valid and pdo.on_sync and self.syncs % pdo.transmission_type == 0:
                self.network.send_message(pdo.cob_id, pack(pdo, self.node.get_data))

    def _arrived(self, now: float) -> None:
        """The RPDOs whose injected transport delay is over, in the order they came."""
        transit = self._in_transit
        while transit and transit[0][0] <= now:
            reached, can_id, data = transit.popleft()
            self._on_rpdo(can_id, data, reached)

    def _on_rpdo(self, can_id: int, data: bytes, reached: float) -> None:
        for pdo in self.rpdos:
            if pdo.valid and pdo.cob_id == can_id:
                try:
                    values = unpack(pdo, data)
                except ValueError:
                    self.emcy(EMCY_PDO_LENGTH, ERROR_REGISTER_COMMUNICATION)
                    return
                for index, subindex, raw in values:
                    self.node.data_store.setdefault(index, {})[subindex] = raw
                self._rpdo_seen[pdo.number] = reached

    def _watch(self, now: float) -> None:
        cycle_s = self.value(0x1006) / 1e6
        if cycle_s > 0 and self.last_sync is not None and now - self.last_sync > SYNC_LOST_CYCLES * cycle_s:
            self.last_sync = None  # one loss, one EMCY: armed again by the next SYNC
            self._connection_lost(EMCY_SYNC_LOST)
        for pdo in self.rpdos:
            seen = self._rpdo_seen.get(pdo.number)
            if pdo.valid and pdo.event_timer_ms and seen is not None and now - seen > pdo.event_timer_ms / 1000:
                del self._rpdo_seen[pdo.number]
                self._connection_lost(EMCY_RPDO_TIMEOUT)
        if self._consumer_heartbeat and self._heartbeat_seen is not None \
                and now - self._heartbeat_seen > self._consumer_heartbeat[1]:
            self._heartbeat_seen = None
            self._connection_lost(EMCY_HEARTBEAT)

    def demand(self, dt: float) -> float | None:
        """The velocity demand (rad/s) for the next `dt` seconds of the wheel's speed loop,
        the ramps advanced by `dt`; None when the power stage is off and the wheel coasts."""
        units = self.units
        if not drives_torque(self.power):
            self.demand_rad_s = 0.0
            return None
        limit = units.radians(self.value(0x607F))
        if self.power is Power.OPERATION_ENABLED:
            mode = self.value(0x6061)
            if mode == MODE_CSV:
                target = units.radians(self.csv_target)
                self.demand_rad_s = max(-limit, min(limit, target))
            elif mode == MODE_PROFILE_VELOCITY:
                target = max(-limit, min(limit, units.radians(self.value(0x60FF))))
                speeding_up = abs(target) > abs(self.demand_rad_s) and target * self.demand_rad_s >= 0
                rate = units.radians(self.value(0x6083 if speeding_up else 0x6084))
                self.demand_rad_s = _toward(self.demand_rad_s, target, rate * dt)
            else:
                self.demand_rad_s = _toward(self.demand_rad_s, 0.0, units.radians(self.value(0x6085)) * dt)
            return self.demand_rad_s
        # quick stop or fault reaction: down the ramp the option code names
        code = self.value(0x605A)
        ramp = 0x6084 if self.power is Power.QUICK_STOP_ACTIVE and code in (1, 5) else 0x6085
        self.demand_rad_s = _toward(self.demand_rad_s, 0.0, units.radians(self.value(ramp)) * dt)
        return self.demand_rad_s

    def _target_reached(self, units: WheelUnits, speed_rad_s: float) -> bool:
        if self.power is Power.QUICK_STOP_ACTIVE:
            return abs(speed_rad_s) < STOPPED_BELOW_RAD_S
        if self.power is not Power.OPERATION_ENABLED:
            return False
        target = units.radians(self.csv_target if self.value(0x6061) == MODE_CSV else self.value(0x60FF))
        return abs(speed_rad_s - target) < STOPPED_BELOW_RAD_S


def _int32(value: float) -> int:
    """A value as an INTEGER32, wrapped as a drive's counter wraps."""
    return (int(round(value)) + 2**31) % 2**32 - 2**31


def _toward(value: float, target: float, step: float) -> float:
    """`value` moved toward `target` by at most `step`."""
    if value < target:
        return min(target, value + step)
    return max(target, value - step)

