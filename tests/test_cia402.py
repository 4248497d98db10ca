"""The simulated CiA 402 wheel drive, checked against python-canopen, which nobody here
wrote: its EDS parser reads our EDS, its State402 tables are the oracle of the power state
machine, and its master (`BaseNode402` on a `canopen.Network`) drives our drive process over
the fallback bus in the slow test."""

from __future__ import annotations

import math
import time

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402, OperationMode, State402
from canopen.sdo import SdoAbortedError
from rhc_hil.bus.cia402_units import WheelUnits
from rhc_hil.bus.connect import ReconnectingBus, free_port, start_fallback_server
from rhc_hil.firmware_sim.cia402.pdo import ABORT_NOT_MAPPABLE, ABORT_PDO_TOO_LONG, check_mapping, entry_of
from rhc_hil.firmware_sim.cia402.power import QUICK_STOP_CODES, Power, next_state, statusword
from rhc_hil.firmware_sim.cia402.wheel_drive import EDS_FILE, MODES, WheelDrive, load_od
from rhc_hil.firmware_sim.transport import TransportDelay

from tests.hil_helpers import rhc_hil

# ----- the EDS --------------------------------------------------------------------------------


def test_the_eds_parses_and_says_the_modes_the_drive_takes():
    od = canopen.import_od(str(EDS_FILE), 5)
    assert od[0x1400][1].default == 0x205 and od[0x1800][1].default == 0x185  # $NODEID resolved
    supported = od[0x6502].default
    implemented = {mode for mode in MODES if mode}
    for name, code in OperationMode.NAME2CODE.items():
        bits = OperationMode.SUPPORTED.get(name, 0)
        if bits:
            assert bool(supported & bits == bits) == (code in implemented), name
    for index in (0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x60FF):
        assert od[index].pdo_mappable, hex(index)


def test_a_bad_eds_is_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000]\nParameterName=Device type\nObjectType=0x7\nDataType=nonsense\n")
    with pytest.raises(ValueError, match="bad.eds") as raised:
        load_od(1, bad)
    assert "\n" not in str(raised.value)


# ----- the power state machine, against python-canopen's tables --------------------------------

NAMES = {state.value: state for state in Power}


@pytest.mark.parametrize(("pair", "controlword"), [
    (pair, word) for pair, word in State402.TRANSITIONTABLE.items()
    if pair[0] in NAMES and pair[1] in NAMES and pair[0] not in ("FAULT", "NOT READY TO SWITCH ON",
                                                                   "FAULT REACTION ACTIVE")
    and pair != ("QUICK STOP ACTIVE", "OPERATION ENABLED")])
def test_each_transition_python_canopen_commands_lands_where_it_says(pair, controlword):
    start, target = NAMES[pair[0]], NAMES[pair[1]]
    # python-canopen's "enable operation" from READY TO SWITCH ON goes through SWITCHED ON
    state = next_state(start, controlword, 0, quick_stop_code=2, ramp_done=False)
    assert state is target


def test_the_automatic_transitions_fault_reset_and_the_quick_stop_codes():
    assert next_state(Power.NOT_READY_TO_SWITCH_ON, 0, 0, 2, False) is Power.SWITCH_ON_DISABLED  # 1
    assert next_state(Power.FAULT_REACTION_ACTIVE, 0x0F, 0, 2, False) is Power.FAULT_REACTION_ACTIVE
    assert next_state(Power.FAULT_REACTION_ACTIVE, 0x0F, 0, 2, True) is Power.FAULT                 # 14
    assert next_state(Power.FAULT, 0x80, 0x00, 2, True) is Power.SWITCH_ON_DISABLED                  # 15
    assert next_state(Power.FAULT, 0x80, 0x80, 2, True) is Power.FAULT  # a level is no edge
    assert next_state(Power.FAULT, 0x0F, 0x00, 2, True) is Power.FAULT  # nothing else leaves FAULT
    for code in (1, 2):  # ramp, then disable by itself
        assert next_state(Power.QUICK_STOP_ACTIVE, 0x02, 0x0F, code, False) is Power.QUICK_STOP_ACTIVE
        assert next_state(Power.QUICK_STOP_ACTIVE, 0x02, 0x0F, code, True) is Power.SWITCH_ON_DISABLED
    for code in (5, 6):  # ramp and stay, until enable operation (16) or disable voltage (12)
        assert next_state(Power.QUICK_STOP_ACTIVE, 0x02, 0x0F, code, True) is Power.QUICK_STOP_ACTIVE
        assert next_state(Power.QUICK_STOP_ACTIVE, 0x0F, 0x02, code, True) is Power.OPERATION_ENABLED
        assert next_state(Power.QUICK_STOP_ACTIVE, 0x00, 0x02, code, False) is Power.SWITCH_ON_DISABLED
    assert next_state(Power.OPERATION_ENABLED, 0x02, 0x0F, 0, False) is Power.SWITCH_ON_DISABLED  # 0: coast
    assert set(QUICK_STOP_CODES) == {0, 1, 2, 5, 6}


def test_with_its_safe_torque_off_input_open_a_drive_does_not_leave_switch_on_disabled():
    shutdown, enable = State402.CW_SHUTDOWN, State402.CW_OPERATION_ENABLED
    assert next_state(Power.SWITCH_ON_DISABLED, shutdown, 0, 2, False) is Power.READY_TO_SWITCH_ON  # 2
    for word in (shutdown, State402.CW_SWITCH_ON, enable):
        assert next_state(Power.SWITCH_ON_DISABLED, word, 0, 2, False, torque_off=True) is Power.SWITCH_ON_DISABLED
    # a fault is still reset into SWITCH ON DISABLED, and stays there
    assert next_state(Power.FAULT, 0x80, 0x00, 2, True, torque_off=True) is Power.SWITCH_ON_DISABLED


@pytest.mark.parametrize("state", list(Power))
def test_each_statusword_reads_as_its_state_in_python_canopen(state):
    word = statusword(state)
    read = [name for name, (mask, bits) in State402.SW_MASK.items() if word & mask == bits]
    assert read[0] == state.value  # BaseNode402.state takes the first that matches


# ----- units and mappings ----------------------------------------------------------------------


def test_the_factor_group_is_honoured():
    objects = {(0x608F, 1): 2048, (0x608F, 2): 1, (0x6091, 1): 15, (0x6091, 2): 2, (0x6092, 1): 36000,
               (0x6092, 2): 1}
    units = WheelUnits.from_objects(lambda index, sub: objects[(index, sub)])
    assert units.increments(2 * math.pi) == pytest.approx(2048 * 7.5)  # one wheel turn, 7.5 motor turns
    assert units.feed(math.pi / 2) == pytest.approx(9000)               # feed: 36000 a turn
    assert units.radians(units.feed(1.234)) == pytest.approx(1.234)
    objects[(0x6091, 2)] = 0
    with pytest.raises(ValueError, match="0x6091"):
        WheelUnits.from_objects(lambda index, sub: objects[(index, sub)])


def test_a_mapping_of_an_unmappable_object_or_past_eight_bytes_is_refused():
    od = load_od(1)

    def mappable(index, sub):
        obj = od[index] if isinstance(od[index], canopen.objectdictionary.ODVariable) else od[index][sub]
        return len(obj) if obj.pdo_mappable else None

    assert check_mapping([entry_of(0x60400010), entry_of(0x60FF0020)], mappable) is None
    assert check_mapping([entry_of(0x10060020)], mappable) == ABORT_NOT_MAPPABLE    # not mappable
    assert check_mapping([entry_of(0x60FF0010)], mappable) == ABORT_NOT_MAPPABLE    # wrong length
    assert check_mapping([entry_of(0x60FF0020)] * 3, mappable) == ABORT_PDO_TOO_LONG


# ----- python-canopen's master drives the drive process over the bus ---------------------------

CYCLE_S = 0.01          # the master's SYNC period, and 0x1006
TARGET_FEED_S = 10000   # 15.3 rad/s with the EDS's 4096 feed a turn: below the wheel limit
QUICK_STOP_FEED_S2 = 40000  # the EDS's 0x6085


class Recorder:
    """Every TPDO pair (statusword, position, velocity) the master hears, in order, with the
    master's own monotonic time of reception."""

    def __init__(self, node: BaseNode402) -> None:
        self.samples: list[tuple[float, int, int, int]] = []
        self.statuswords: list[tuple[float, int]] = []
        self._status = 0
        node.tpdo[1].add_callback(self._on_status)
        node.tpdo[2].add_callback(self._on_motion)

    def _on_status(self, pdo) -> None:
        self._status = pdo["Statusword"].raw
        self.statuswords.append((time.monotonic(), self._status))

    def _on_motion(self, pdo) -> None:
        self.samples.append((time.monotonic(), self._status, pdo["Position actual value"].raw,
                             pdo["Velocity actual value"].raw))

    def since(self, t: float) -> list[tuple[float, int, int, int]]:
        """The samples heard after `t`."""
        return [s for s in self.samples if s[0] > t]


def wait_until(predicate, timeout_s: float) -> bool:
    """Whether `predicate()` came true within `timeout_s` (polled every SYNC period)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(CYCLE_S)
    return True


def state_of(word: int) -> str:
    """The state python-canopen reads in a statusword."""
    return next(name for name, (mask, bits) in State402.SW_MASK.items() if word & mask == bits)


def base_node_402_session(interface: str, channel: str, firmware_args: tuple[str, ...] = (),
                          startup_s: float = 30.0) -> dict:
    """One drive process (robot 1: nodes 1 and 2) on the bus `interface`:`channel`, and
    BaseNode402 on node 1 taking it through everything the checks below look at; the facts.
    `startup_s`: how long the drive may take to boot."""
    network = canopen.Network(ReconnectingBus(interface, channel))
    network.connect()
    node = BaseNode402(1, str(EDS_FILE))
    network.add_node(node)
    firmware = rhc_hil("firmware", "--profile", "cia402", "--interface", interface, "--channel", channel,
                       *firmware_args)
    facts: dict = {}
    try:
        node.nmt.wait_for_bootup(startup_s)
        node.nmt.state = "PRE-OPERATIONAL"
        node.setup_402_state_machine()
        try:
            node.sdo[0x1600][1].raw = 0x10060020  # the cycle period: not mappable
        except SdoAbortedError as exc:
            facts["refused_mapping"] = exc.code
        node.sdo[0x1006].raw = int(CYCLE_S * 1e6)
        recorder = Recorder(node)
        network.sync.start(CYCLE_S)
        node.nmt.state = "OPERATIONAL"
        node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
        facts["mode"] = node.op_mode
        node.rpdo[1]["Target velocity"].raw = 0
        node.state = "OPERATION ENABLED"
        facts["enabled"] = node.state
        # cyclic synchronous velocity: the target, taken at the next SYNC
        node.rpdo[1]["Target velocity"].raw = TARGET_FEED_S
        facts["target_sent"] = time.monotonic()
        node.rpdo[1].transmit()
        time.sleep(1.0)
        facts["following"] = recorder.since(facts["target_sent"])
        # quick stop (0x605A = 2: down the 0x6085 ramp, then SWITCH ON DISABLED)
        quick_stop = time.monotonic()
        facts["states_seen"] = [state_of(word) for _, word in recorder.statuswords]
        node.controlword = State402.CW_QUICK_STOP
        wait_until(lambda: state_of(recorder.samples[-1][1]) == "SWITCH ON DISABLED", 3.0)
        facts["stopping"] = recorder.since(quick_stop - 2 * CYCLE_S)
        # enabled again, driving, then SYNC stops
        node.state = "OPERATION ENABLED"
        node.rpdo[1]["Target velocity"].raw = TARGET_FEED_S // 2
        node.rpdo[1].transmit()
        time.sleep(0.3)
        network.sync.stop()  # the TPDOs stop with it: the statusword is read by SDO from here
        facts["emcy"] = node.emcy.wait(timeout=2.0)
        wait_until(lambda: state_of(node.sdo[0x6041].raw) == "FAULT", 2.0)  # after the fault reaction's ramp
        facts["after_sync_lost"] = state_of(node.sdo[0x6041].raw)
        facts["error_register"] = node.sdo[0x1001].raw
        facts["history"] = node.sdo[0x1003][1].raw
        node.controlword = 0x80  # fault reset, a rising bit 7
        wait_until(lambda: state_of(node.sdo[0x6041].raw) != "FAULT", 1.0)
        facts["after_reset"] = state_of(node.sdo[0x6041].raw)
        facts["error_register_after_reset"] = node.sdo[0x1001].raw
        return facts
    finally:
        network.sync.stop()
        network.disconnect()
        firmware.terminate()
        firmware.wait(timeout=10)


def check_states(facts: dict) -> None:
    """Through the power states, one by one, to OPERATION ENABLED in CSV."""
    assert facts["mode"] == "CYCLIC SYNCHRONOUS VELOCITY"
    assert facts["enabled"] == "OPERATION ENABLED"
    seen = list(dict.fromkeys(facts["states_seen"]))
    assert seen == ["SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"]


def check_refused_mapping(facts: dict) -> None:
    """A mapping the drive cannot take answered with its SDO abort."""
    assert facts["refused_mapping"] == ABORT_NOT_MAPPABLE


def check_following(facts: dict) -> None:
    """The actual velocity follows 0x60FF."""
    samples = facts["following"]
    start = facts["target_sent"]
    settled = [s for s in samples if s[0] - start > 0.5]
    assert settled, "no TPDO heard after the target"
    # the speed loop's ~60 rad/s bandwidth settles a 15 rad/s step well inside 0.5 s; the
    # encoder's feed unit is 1/4096 of a turn
    assert all(abs(s[3] - TARGET_FEED_S) <= 0.01 * TARGET_FEED_S for s in settled)
    assert settled[-1][2] > settled[0][2]  # and the wheel turns


def check_quick_stop(facts: dict) -> None:
    """A quick stop within the closed-form distance of 0x6085."""
    samples = facts["stopping"]
    ramping = [k for k, s in enumerate(samples) if state_of(s[1]) == "QUICK STOP ACTIVE"]
    assert ramping and ramping[0] > 0, "no TPDO showed QUICK STOP ACTIVE after one in OPERATION ENABLED"
    before, first = samples[ramping[0] - 1], samples[ramping[0]]
    last = samples[-1]
    assert state_of(last[1]) == "SWITCH ON DISABLED" and abs(last[3]) < 0.01 * TARGET_FEED_S
    # A ramp of deceleration a stops a wheel at speed v in v^2 / 2a. The drive took the quick
    # stop between the last sample in OPERATION ENABLED and the first in QUICK STOP ACTIVE, so
    # from the last, at v, the wheel goes on up to one SYNC period at v before its ramp starts.
    # The speed loop (a PI loop on an inertia) tracks a ramp without a lasting lag, and makes up
    # the lag of its start on the way down: over 6 runs the wheel stopped at 0.99 of v^2 / 2a
    # from the last sample, hence the 10 % below. A brake 30 % weaker goes 1.43 times as far.
    v, a = before[3], QUICK_STOP_FEED_S2
    closed_form = v * v / (2 * a)
    travelled = last[2] - before[2]
    assert 0.9 * closed_form <= travelled <= closed_form + v * CYCLE_S, (travelled, closed_form)
    assert first[3] < v  # and the ramp had begun by the first sample that said so


def check_sync_lost(facts: dict) -> None:
    """Lost SYNC faults the drive per 0x6007, with its EMCY; a fault reset clears it."""
    assert facts["emcy"] is not None and facts["emcy"].code == 0x8100
    assert facts["after_sync_lost"] == "FAULT"  # 0x6007 = 1 in the EDS: a fault
    assert facts["error_register"] & 0x11 == 0x11 and facts["history"] == 0x8100
    assert facts["after_reset"] == "SWITCH ON DISABLED" and facts["error_register_after_reset"] == 0


CHECKS = (check_states, check_refused_mapping, check_following, check_quick_stop, check_sync_lost)


@pytest.fixture(scope="module")
def driven():
    """The session on a fallback bus of its own."""
    port = free_port()
    server = start_fallback_server(port)
    try:
        yield base_node_402_session("remote", f"127.0.0.1:{port}")
    finally:
        server.kill()
        server.wait(timeout=10)


@pytest.mark.slow
def test_base_node_402_takes_the_drive_to_operation_enabled_in_csv(driven):
    check_states(driven)


@pytest.mark.slow
def test_a_mapping_the_drive_cannot_take_is_refused_with_its_sdo_abort(driven):
    check_refused_mapping(driven)


@pytest.mark.slow
def test_the_actual_velocity_follows_0x60ff(driven):
    check_following(driven)


@pytest.mark.slow
def test_a_quick_stop_stops_within_the_closed_form_distance_of_0x6085(driven):
    check_quick_stop(driven)


@pytest.mark.slow
def test_lost_sync_faults_the_drive_per_0x6007_with_its_emcy_and_a_reset_clears_it(driven):
    check_sync_lost(driven)


# ----- the drive's core on a simulated clock ---------------------------------------------------
# A drive on python-can's in-process virtual bus: its frames out are real, and the frames in
# are handed to `on_frame` with the time the test says; `step(now, ...)` is the loop core.

SYNC, RPDO1 = 0x080, 0x201


@pytest.fixture()
def core():
    """Node 1 on a virtual bus, a listener on the same channel, and the wheel at rest."""
    import can

    channel = f"cia402-{time.monotonic_ns()}"
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.NOTIFIER_CYCLE = 0.05  # its reader's poll: a quick disconnect
    network.connect()
    listener = can.Bus(interface="virtual", channel=channel)
    drive = WheelDrive(1, network)
    drive.start(0.0)
    yield drive, listener
    network.disconnect()
    listener.shutdown()


def enable_csv(drive, listener, t: float = 0.0) -> float:
    """NMT OPERATIONAL (a real NMT frame), mode 9 and the controlword sequence to OPERATION
    ENABLED; the time after."""
    import can

    listener.send(can.Message(arbitration_id=0x000, data=[1, 1], is_extended_id=False))
    assert wait_until(lambda: drive.node.nmt.state == "OPERATIONAL", 2.0)
    drive.node.sdo[0x6060].raw = 9
    for word in (0x00, 0x06, 0x07, 0x0F):  # NOT READY TO SWITCH ON leaves by itself
        drive.node.sdo[0x6040].raw = word
        drive.step(t, 0.0, 0.0)
        t += CYCLE_S
    assert drive.power is Power.OPERATION_ENABLED
    return t


def rpdo1(controlword: int, target: int, move: int = 0) -> bytes:
    """RPDO1 as the EDS maps it: controlword, target velocity, move number."""
    return controlword.to_bytes(2, "little") + target.to_bytes(4, "little", signed=True) + move.to_bytes(2, "little")


def test_csv_takes_its_target_at_sync_and_not_before(core):
    drive, listener = core
    t = enable_csv(drive, listener)
    drive.on_frame(RPDO1, rpdo1(0x0F, 4096, move=7), t)  # one turn a second
    drive.step(t, 0.0, 0.0)
    assert drive.demand(0.002) == 0.0 and drive.value(0x2001) == 0
    drive.on_frame(SYNC, b"", t + 0.001)
    drive.step(t + 0.001, 0.0, 0.0)
    assert drive.demand(0.002) == pytest.approx(2 * math.pi)
    assert drive.value(0x2001) == 7  # the move in force, for the master to time it


def test_a_lost_sync_is_one_emcy_and_the_reaction_of_0x6007(core):
    drive, listener = core
    t = enable_csv(drive, listener)
    for _ in range(5):
        drive.on_frame(SYNC, b"", t)
        drive.step(t + 0.008, 0.0, 0.0)  # the loop comes to it later: the SYNC counts when heard
        last_sync, t = t, t + CYCLE_S
    drive.step(last_sync + 2.9 * CYCLE_S, 5.0, 0.0)  # 0x1006 is 10 ms in the EDS: not lost yet
    assert drive.power is Power.OPERATION_ENABLED and not drive.emcy_sent
    drive.step(last_sync + 3.1 * CYCLE_S, 5.0, 0.0)  # the wheel turning: its stop takes a while
    assert drive.emcy_sent == [0x8100] and drive.power is Power.FAULT_REACTION_ACTIVE
    drive.demand(0.002)
    drive.step(last_sync + 0.1, 0.0, 0.0)  # at rest: the reaction is over
    assert drive.power is Power.FAULT and drive.demand(0.002) is None
    frames, deadline = [], time.monotonic() + 0.5  # what was sent so far (the heartbeat goes on)
    while time.monotonic() < deadline and (frame := listener.recv(0.1)) is not None:
        frames.append(frame)
    emcy = [f for f in frames if f.arbitration_id == 0x081]
    assert emcy and emcy[0].data[:2] == bytes([0x00, 0x81]) and emcy[0].data[2] & 0x11 == 0x11


@pytest.mark.parametrize(("reaction", "state"), [(2, Power.SWITCH_ON_DISABLED), (3, Power.QUICK_STOP_ACTIVE),
                                                 (0, Power.OPERATION_ENABLED)])
def test_an_rpdo_missing_past_its_event_timer_reacts_as_0x6007_says(core, reaction, state):
    drive, listener = core
    drive.node.sdo[0x1400][5].raw = 50
    drive.node.sdo[0x6007].raw = reaction
    t = enable_csv(drive, listener)
    drive.on_frame(RPDO1, rpdo1(0x0F, 0), t)
    drive.step(t, 0.0, 0.0)
    drive.step(t + 0.049, 5.0, 0.0)
    assert drive.power is Power.OPERATION_ENABLED
    drive.step(t + 0.051, 5.0, 0.0)  # the wheel turning: a quick stop takes a while
    assert drive.emcy_sent == [0x8250] and drive.power is state


def test_the_consumer_heartbeat_of_the_master(core):
    drive, listener = core
    drive.node.sdo[0x1016][1].raw = (0x7F << 16) | 100  # node 127's heartbeat, 100 ms
    drive.node.sdo[0x6007].raw = 2
    t = enable_csv(drive, listener)
    drive.on_frame(0x77F, bytes([5]), t)
    drive.step(t, 0.0, 0.0)
    drive.step(t + 0.09, 0.0, 0.0)
    assert not drive.emcy_sent
    drive.step(t + 0.11, 0.0, 0.0)
    assert drive.emcy_sent == [0x8130] and drive.power is Power.SWITCH_ON_DISABLED


def test_a_remapped_pdo_is_followed_and_reset_communication_restores_the_eds(core):
    drive, listener = core
    drive.node.sdo[0x1600][0].raw = 0
    drive.node.sdo[0x1600][1].raw = 0x60FF0020  # the target velocity alone
    drive.node.sdo[0x1600][0].raw = 1
    with pytest.raises(SdoAbortedError):
        drive.node.sdo[0x1600][1].raw = 0x10060020
    t = enable_csv(drive, listener)
    drive.on_frame(RPDO1, (2048).to_bytes(4, "little", signed=True), t)
    drive.on_frame(SYNC, b"", t)
    drive.step(t, 0.0, 0.0)
    assert drive.value(0x60FF) == 2048 and drive.demand(0.002) == pytest.approx(math.pi)
    drive.on_frame(0x000, bytes([130, 1]), t + 0.01)  # reset communication
    drive.step(t + 0.01, 0.0, 0.0)
    assert drive.node.nmt.state == "PRE-OPERATIONAL"
    assert [e[0] for e in drive.rpdos[0].entries] == [0x6040, 0x60FF, 0x2000]
    assert drive.power is Power.OPERATION_ENABLED  # the application's state is kept (a reset node would not)


def test_profile_velocity_ramps_at_0x6083(core):
    drive, listener = core
    t = enable_csv(drive, listener)
    drive.node.sdo[0x6060].raw = 3
    drive.node.sdo[0x60FF].raw = 4096
    drive.step(t, 0.0, 0.0)
    accel = drive.units.radians(drive.value(0x6083))
    assert drive.demand(0.01) == pytest.approx(accel * 0.01)
    assert drive.demand(10.0) == pytest.approx(2 * math.pi)  # and stops at the target


def test_an_injected_delay_holds_each_rpdo_back_and_csv_takes_it_at_the_first_sync_after(core):
    drive, listener = core
    drive.transport = TransportDelay(delay_s=0.1)
    t = enable_csv(drive, listener)
    drive.on_frame(RPDO1, rpdo1(0x0F, 4096), t)   # heard at t: reaches the drive at t + 0.1
    drive.step(t, 0.0, 0.0)
    drive.on_frame(SYNC, b"", t + 0.05)
    drive.step(t + 0.05, 0.0, 0.0)
    assert drive.demand(0.002) == 0.0 and drive.value(0x60FF) == 0
    drive.on_frame(SYNC, b"", t + 0.11)
    drive.step(t + 0.11, 0.0, 0.0)
    assert drive.demand(0.002) == pytest.approx(2 * math.pi)


# ----- our controller as the master of two of our CiA 402 drives -------------------------------

MASTER_DELAY_S = 0.56     # the main job's injected delay
MASTER_DURATION_S = 16.0  # as the clean scenario whose bounds it is held to, judged over its last 10 s


@pytest.fixture(scope="module")
def mastered(tmp_path_factory):
    """`rhc-hil run --profile cia402` as a library call: our master driving two of our drives
    (D = 0.56 s injected, from the eight's start) on a fallback bus of its own, with the bus
    recorded; its RunSummary."""
    from rhc_hil.run import run, spec_of

    base = tmp_path_factory.mktemp("cia402-run")
    spec = spec_of(["--profile", "cia402", "--delay", str(MASTER_DELAY_S), "--duration", str(MASTER_DURATION_S),
                    "--no-telemetry", "--no-figures", "--record-bus", str(base / "bus.log"), "--out",
                    str(base / "run")], report=False)
    summary = run(spec)
    assert summary.exit_code == 0, summary.failures
    return summary


def eight_at(t: float) -> tuple[float, float]:
    """The paper's figure-eight in closed form (Section 5), written here from the paper."""
    return 0.8 * math.sin(4 * math.pi * t / 30), math.sin(2 * math.pi * t / 30)


@pytest.mark.slow
def test_our_master_tracks_two_cia402_drives_within_the_rhc_profile_s_bound(mastered):
    import csv
    import json

    from tests.bounds import scenario_bound

    # the drive's true pose (its pose.csv, on its own process's clock) against the closed-form
    # eight from the instant the master started the reference, over the master's last 10 s
    folder = mastered.out
    t0 = json.loads((folder / "controller.json").read_text())["reference_start_monotonic_s"]
    with (folder / "log.csv").open() as handle:
        end = float(list(csv.DictReader(handle))[-1]["t"])
    with (folder / "pose.csv").open() as handle:
        errors = [math.hypot(float(r["x"]) - eight_at(t)[0], float(r["y"]) - eight_at(t)[1])
                  for r in csv.DictReader(handle) if end - 10.0 <= (t := float(r["monotonic_s"]) - t0) <= end]
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    assert len(errors) > 900  # 10 s of the drive's 10 ms poses
    assert rms <= scenario_bound("clean", "rms_last10s_mm"), rms
    assert max(errors) <= scenario_bound("clean", "max_last10s_mm"), max(errors)
    # and the run's own summary says the same
    assert mastered.rms_last10s_m == pytest.approx(rms, rel=0.02)
    assert mastered.max_last10s_m == pytest.approx(max(errors), rel=0.02)


@pytest.mark.slow
def test_the_master_measures_the_injected_latency_from_the_moves_in_force(mastered):
    # a move waits for the first SYNC after it reaches the drive: up to one SYNC period more
    # than the injected delay, and a few ms of the bus and the drive's 2 ms loop on top
    extra_s = mastered.latency_measured_s - MASTER_DELAY_S
    assert 0.0 <= extra_s <= mastered.summary["sync_period_s"] + 0.005, extra_s
    assert mastered.summary["moves_timed"] >= MASTER_DURATION_S / 0.1


@pytest.mark.slow
def test_the_sync_period_on_the_bus_is_within_1_percent_of_0x1006(mastered):
    assert mastered.summary["syncs"] > 1000
    # the producer's own schedule, over the run
    period = mastered.summary["sync_period_on_bus_s"]
    assert abs(period - 0.010) <= 0.01 * 0.010, period


@pytest.mark.slow
def test_the_odometry_stays_with_the_drive_s_true_pose(mastered):
    # 16 s of 10 ms samples of 4096-a-turn encoders, integrated as arcs: 0.1 mm measured at the
    # end; along the run each sample is compared with the truth at the instant it was heard,
    # up to a few ms after the drive sampled it (0.3 mm/ms at the eight's top speed)
    figures = mastered.summary
    assert figures["odometry_end_error_m"] < 1e-3
    assert figures["odometry_end_heading_error_rad"] < 1e-3
    assert figures["odometry_worst_along_m"] < 3e-3


@pytest.mark.slow
def test_a_frozen_master_stops_sync_and_its_drives_fault_and_the_run_fails_naming_them(tmp_path):
    from rhc_hil.run import run, spec_of

    # SIGSTOP on the master 7 s after its start (its drives up and the robot driving by then):
    # SYNC stops with it, and a drive faults after 3 SYNC periods without one, as real drives do
    result = run(spec_of(["--profile", "cia402", "--delay", "0", "--duration", "5", "--stall", "controller:7:0.5",
                          "--no-telemetry", "--no-figures", "--out", str(tmp_path)], report=False))
    assert result.exit_code == 1
    assert result.failures == tuple(f"robot 1: node {n} sent EMCY 0x8100 and ended in FAULT" for n in (1, 2))
    assert result.summary["watchdog_trips_mid_run"] == 2


STANDARD_COB_IDS = {0x000, 0x080} | {base + n for n in (1, 2) for base in (
    0x080, 0x180, 0x200, 0x280, 0x300, 0x380, 0x400, 0x480, 0x500, 0x580, 0x600, 0x700)}


@pytest.mark.slow
def test_the_recorded_bus_is_candump_and_python_canopen_decodes_the_drives_from_it(mastered):
    import can

    # what `rhc-hil run --record-bus` wrote, read by python-can and decoded by python-canopen's
    # own PDO maps, taken from the EDS: a network with no bus, fed the log
    frames = list(can.LogReader(str(mastered.out.parent / "bus.log")))
    assert {f.arbitration_id for f in frames} <= STANDARD_COB_IDS
    assert not any(f.is_extended_id or f.is_fd for f in frames)
    network = canopen.Network()
    nodes = [network.add_node(canopen.RemoteNode(n, canopen.import_od(str(EDS_FILE), n))) for n in (1, 2)]
    states: dict[int, set[str]] = {1: set(), 2: set()}
    positions: dict[int, list[int]] = {1: [], 2: []}
    for node in nodes:
        node.tpdo.read(from_od=True)
        node.tpdo[1].add_callback(lambda pdo, n=node.id: states[n].add(state_of(pdo["Statusword"].raw)))
        node.tpdo[2].add_callback(lambda pdo, n=node.id: positions[n].append(pdo["Position actual value"].raw))
    for frame in frames:
        network.notify(frame.arbitration_id, frame.data, frame.timestamp)
    syncs = sum(1 for f in frames if f.arbitration_id == 0x080)
    assert abs(syncs - mastered.summary["syncs"]) <= 0.01 * syncs  # the recorder and the run heard one bus
    for n in (1, 2):
        assert {"SWITCH ON DISABLED", "OPERATION ENABLED"} <= states[n], states[n]
        # a TPDO2 at each SYNC, from the first the drive sent (once OPERATIONAL) on
        first = next(f.timestamp for f in frames if f.arbitration_id == 0x280 + n)
        assert len(positions[n]) >= 0.99 * sum(1 for f in frames if f.arbitration_id == 0x080 and f.timestamp >= first)
        # the eight drives both wheels forwards: 16 s of it turns each wheel many times
        assert positions[n][-1] - positions[n][0] > 10 * 4096


def unmappable_target_eds(path) -> str:
    """Our EDS with RPDO1 mapping only the controlword and the move number, and 0x60FF not
    mappable: a drive the master cannot map as it needs."""
    import re

    text = EDS_FILE.read_text()
    for section, key, value in (("1600sub0", "DefaultValue", "2"), ("1600sub2", "DefaultValue", "0x20000010"),
                                ("1600sub3", "DefaultValue", "0"), ("60FF", "PDOMapping", "0")):
        text, count = re.subn(rf"(\[{section}\][^\[]*?\n{key}=)[^\n]*", rf"\g<1>{value}", text)
        assert count == 1, section
    path.write_text(text)
    return str(path)


@pytest.mark.slow
def test_a_master_whose_drive_is_not_there_has_a_bad_eds_refuses_its_mapping_or_stays_disabled_says_so(tmp_path):
    import csv
    import subprocess

    port = free_port()
    server = start_fallback_server(port)
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000]\nParameterName=x\nObjectType=0x7\nDataType=nonsense\n")
    # robot 1's drives have their safe torque off inputs open: they answer, map and boot, but
    # their power stages never switch on; robot 2's cannot map the target velocity
    drives = [rhc_hil("firmware", "--profile", "cia402", *bus, *extra, "--start=0,0,0", "--out",
                      str(tmp_path / f"robot{k}"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
              for k, extra in ((1, ["--safe-torque-off"]),
                               (2, ["--node", "2", "--eds", unmappable_target_eds(tmp_path / "map.eds")]))]
    try:
        for extra, expected in (
                (["--eds", str(bad)], "bad.eds"),
                (["--node", "3", "--heartbeat-timeout", "1"], "node 5: no heartbeat (0x1017) within 1 s"),
                (["--node", "2"], "node 3: 0x1600: the drive refuses the mapping"),
                ([], "node 1: 0x6041 says SWITCH ON DISABLED: the drive does not go to READY TO SWITCH ON")):
            done = rhc_hil("controller", "--profile", "cia402", *bus, *extra, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
            stdout, stderr = done.communicate(timeout=60)
            assert done.returncode == 1, stderr
            lines = [line for line in stderr.splitlines() if line.strip()]
            assert len(lines) == 1 and expected in lines[0] and "Traceback" not in stderr, stderr
    finally:
        for drive in drives:
            drive.terminate()
            drive.wait(timeout=15)
        server.kill()
        server.wait(timeout=10)
    for k in (1, 2):  # and nothing moved
        with (tmp_path / f"robot{k}" / "pose.csv").open() as handle:
            poses = list(csv.DictReader(handle))
        assert len(poses) > 100 and all(float(r["x"]) == float(r["y"]) == float(r["theta"]) == 0.0 for r in poses)


@pytest.mark.parametrize("command", ["firmware", "controller"])
def test_a_cia402_command_line_is_refused_in_one_line_where_the_profile_cannot_keep_it(command):
    from rhc_hil.argtypes import cia402_refusal
    from rhc_hil.cli import build_parser

    parser = build_parser()

    def refusal(*argv: str, key: str | None = None):
        args = parser.parse_args([command, "--profile", "cia402", *argv])
        if key is not None:
            args.key = key  # as a key file that loaded would leave it
        return cia402_refusal(args, args.parser, import_options(command))

    assert refusal() is None and refusal("--node", "3") is None
    assert "CANopen has no authentication" in refusal(key="some.key")
    assert refusal("--node", "0").startswith("--node 0: robot K's drives are nodes 2K-1 and 2K")
    assert refusal("--fd") == "--fd is not implemented with --profile cia402"


def import_options(command: str) -> tuple[str, ...]:
    """The options a CiA 402 process implements, as its command module lists them."""
    from rhc_hil.commands import controller, firmware

    return (firmware if command == "firmware" else controller).CIA402_OPTIONS


@pytest.mark.parametrize(("argv", "said"), [
    ([], "CANopen has no authentication"),  # with a key file
    (["--fd", "--bitrate", "500k", "--data-bitrate", "2M"], "--fd is not implemented with --profile cia402"),
    (["--watchdog", "0.5"], "--watchdog is not implemented"),
    (["--feedback-rate", "50"], "--feedback-rate is not implemented"),
    (["--clock", "separate"], "--clock is not implemented"),
    (["--solver", "codegen"], "--solver is not implemented"),
    (["--realtime"], "--realtime is not implemented"),
    (["--gateway", "--fwd-delay 0.1"], "--gateway is not implemented"),
    (["--controller", "c"], "--controller c is not implemented"),
])
def test_a_cia402_run_refuses_in_one_line_what_the_profile_does_not_implement(argv, said):
    from rhc_hil.run import spec_of
    from rhc_hil.sim_spec import SpecError

    with pytest.raises(SpecError) as refused:
        spec_of(["--profile", "cia402", *argv], **({} if argv else {"key": "some.key"}))
    assert said in str(refused.value) and "\n" not in str(refused.value)
    spec = spec_of(["--profile", "cia402", "--delay", "0.3", "--firmware-rate", "200", "--robots", "4",
                    "--bitrate", "500k", "--no-telemetry"])
    assert (spec.profile, spec.robots, spec.drive.rate) == ("cia402", 4, 200.0)


@pytest.mark.parametrize(("command", "argv"), [("run", ["--eds", "x.eds"]), ("run", ["--sync-divisor", "5"]),
                                               ("controller", ["--robots", "2"]), ("controller", ["--start=0,0,0"]),
                                               ("firmware", ["--safe-torque-off"])])
def test_an_option_of_the_cia402_profile_alone_is_refused_without_it(command, argv):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "rhc_hil.cli", command, *argv, "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "is for --profile cia402" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_four_robots_of_two_cia402_drives_each_track_on_one_bit_timed_bus_under_one_master(tmp_path):
    import json

    from bench.spread import SCENARIOS
    from rhc_hil.run import run, spec_of
    from tests.bounds import scenario_bound

    # 8 drives and one master (one SYNC producer for the network) at 500 kbit/s, D = 0.56 s
    delay_s, options = SCENARIOS["cia402_fleet4"]
    result = run(spec_of([*options, "--no-telemetry", "--no-figures", "--out", str(tmp_path)], report=False))
    assert result.exit_code == 0, result.failures
    fleet = json.loads((tmp_path / "fleet.json").read_text())
    assert fleet["profile"] == "cia402" and fleet["count"] == 4
    for k in range(1, 5):
        robot = json.loads((tmp_path / f"robot{k}" / "summary.json").read_text())
        assert robot["nodes"] == [2 * k - 1, 2 * k]
        assert robot["rms_position_error_last10s_m"] <= scenario_bound("cia402_fleet4", "rms_last10s_mm"), k
        assert robot["max_position_error_last10s_m"] <= scenario_bound("cia402_fleet4", "max_last10s_mm"), k
        assert all(not d["emcy"] and d["power"] == "SWITCH ON DISABLED" for d in robot["firmware"]["drives"]), k
        # never below the injected delay: a move is in force at the first SYNC after it arrives
        error_s = robot["latency_measured_s"] - delay_s
        assert 0.0 <= error_s <= scenario_bound("cia402_fleet4", "latency_error_ms"), k
    bus = fleet["bus"]
    assert bus["bitrate"] == 500_000 and bus["dropped"] == 0 and 0 < bus["load_pct"] < 100
    period = robot["sync_period_s"]  # 0x1006, as the master set it
    assert abs(fleet["sync_period_on_bus_s"] - period) <= 0.01 * period
