"""A HIL run as a typed value. `RunSpec` holds what the drives and the controllers are told
(their own typed configs, `FirmwareConfig` and `ControllerConfig`), the bus, the gateway,
the robots, the folder and the verdict, and checks them together on construction;
`rhc_hil.run.run(spec)` runs it and returns a `RunSummary`. `rhc-hil run` only builds a spec
from its options.

The per-process fields of the two configs (the bus, the node, the start, the folder, the key
file) are the run's to set for each process; the spec's own `node` and `start` say where a
single robot is.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from rhc_hil.controller.config import C_TS_RANGE_S, TS_RANGE_S, ControllerConfig
from rhc_hil.firmware_sim.process import FirmwareConfig
from rhc_hil.params import MODES

from .argtypes import (
    MAX_ROBOTS,
    NO_KEY_IN_CANOPEN,
    RUN_DELAY_S,
    RUN_DURATION_S,
    UsageError,
    parse_pose,
    wire_problem,
)
from .sim_spec import SpecError
from .verdict import Bound

# what a run's drives and controllers are told alike
SHARED = ("config", "zenoh_config", "robot", "telemetry_rate", "no_telemetry", "on_intrusion", "intrusion_threshold",
          "new_state", "fd", "realtime")
PROGRAMS = ("python", "c")
PROFILES = ("rhc", "cia402")
# what a --profile cia402 run's drives and master take from its options (besides PER_PROCESS)
CIA402_DRIVE = frozenset({"delay", "jitter", "delay_step", "seed", "rate", "config", "plant", "no_telemetry",
                          "duration"})
CIA402_CONTROLLER = frozenset({"trajectory", "mode", "ts", "duration", "config", "plan_lead", "latency_window",
                               "heartbeat_timeout", "no_telemetry"})


@dataclass(frozen=True)
class BusSpec:
    """The run's bus: an interface and channel given, or (None) vcan0 where it exists, else a
    fallback bus of the run's own on `port` (0: a free one); with `bitrate`, always a
    bit-timed fallback bus; with `netns`, the controller in one namespace and the drive, its
    bus and a Zenoh router in the other."""

    interface: str | None = None
    channel: str | None = None
    port: int = 0
    bitrate: int | None = None
    data_bitrate: int | None = None
    tx_queue: int | None = None
    netns: tuple[str, str] | None = None
    shared: bool = True               # False: never a bus others are on (vcan0, $CAN_INTERFACE), always one's own


@dataclass(frozen=True)
class RunSpec:
    """One run: a drive and a controller per robot (nodes 1..robots, or `node` alone)."""

    drive: FirmwareConfig = field(default_factory=lambda: FirmwareConfig(delay=RUN_DELAY_S))
    controller: ControllerConfig = field(default_factory=lambda: ControllerConfig(duration=RUN_DURATION_S))
    bus: BusSpec = field(default_factory=BusSpec)
    node: int = 1
    start: tuple[float, float, float] | None = None   # None: the trajectory's start (Section 5)
    robots: int = 1
    drive_rack: bool = True           # a fleet's drives in one process, as a rack on one bus connection
    gateway: str | None = None        # `rhc-hil inject` options between the controller and the drive
    stall: tuple[tuple[str, float, float], ...] = ()  # (process, s after its start, s frozen)
    record_bus: str | None = None     # the controller's side of the bus, as python-can logs it
    foxglove: int | None = None       # serve the run live to Foxglove on this port (`rhc-hil foxglove`; 0: a free one)
    out: str | None = None            # None: out/run-<tag>
    tag: str | None = None            # the run's own: its robots' Zenoh names, robot<k>-<tag> (None: a fresh one)
    expect: tuple[Bound, ...] = ()
    figures: bool = True
    program: str = "python"           # the controller process: python, or c (rhc-controller)
    c_controller: str | None = None   # the built rhc-controller, for program c
    key: str | None = None            # the master key file (None: RHC_HIL_KEY_FILE, else unauthenticated)
    report: bool = True               # show progress and the summary's table (a campaign's runs do not)
    profile: str = "rhc"              # rhc: bus/rhc.dbc's frames; cia402: a CiA 402 drive per wheel, one master
    eds: str | None = None            # cia402: the drives' EDS (None: firmware_sim/cia402/wheel_drive.eds)
    sync_divisor: int = 10            # cia402: SYNC every Ts / sync_divisor

    def __post_init__(self) -> None:
        drive, control = self.drive, self.controller
        differ = [name for name in SHARED if getattr(drive, name) != getattr(control, name)]
        if differ:
            raise SpecError(f"the drive and the controller are told different {differ[0]}: the processes of a run "
                            "share it")
        low, high = C_TS_RANGE_S if self.program == "c" else TS_RANGE_S
        if not low <= control.ts <= high + 1e-12:
            which = " with --controller c" if self.program == "c" else " (--controller c: from 0.001 s)"
            raise SpecError(f"--ts must be between {low} and {high} s{which}, got {control.ts:g}")
        if control.mode not in MODES:
            raise SpecError(f"--mode must be one of {', '.join(MODES)}, got {control.mode!r}")
        if not (math.isfinite(control.duration) and control.duration >= 0):
            raise SpecError(f"--duration must be >= 0 s (0: until stopped), got {control.duration!r}")
        if not 1 <= self.robots <= MAX_ROBOTS:
            raise SpecError(f"--robots must be 1..{MAX_ROBOTS}, got {self.robots}")
        if drive.clock_offset and control.clock == "shared":
            raise SpecError("--clock-offset gives the drive a clock of its own: add --clock separate")
        if self.program not in PROGRAMS:
            raise SpecError(f"--controller must be one of {', '.join(PROGRAMS)}, got {self.program!r}")
        self._check_bus()
        self._check_profile()
        if self.program == "c":
            self._check_c()
        if self.robots > 1:
            self._check_fleet()
        for process, at, length in self.stall:
            if process not in ("controller", "firmware") or not (at >= 0 and length > 0):
                raise SpecError(f"a --stall is PROCESS:T:S (controller or firmware, T >= 0, S > 0), "
                                f"got {process}:{at:g}:{length:g}")

    def _check_bus(self) -> None:
        problem = wire_problem(self.drive.fd, self.bus.bitrate, self.bus.data_bitrate, self.bus.tx_queue)
        if problem:
            raise SpecError(problem)

    def _check_profile(self) -> None:
        if self.profile not in PROFILES:
            raise SpecError(f"--profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        if not (isinstance(self.sync_divisor, int) and self.sync_divisor >= 1):
            raise SpecError(f"--sync-divisor must be a whole number >= 1, got {self.sync_divisor!r}")
        if self.profile == "rhc":
            given = [flag for flag, asked in (("--eds", self.eds), ("--sync-divisor", self.sync_divisor != 10))
                     if asked]
            if given:
                raise SpecError(f"{given[0]} is for --profile cia402")
            return
        if self.key or self.drive.key:
            raise SpecError(NO_KEY_IN_CANOPEN)
        beyond = [f"--{RUN_OPTION_OF.get((type(config), name), name).replace('_', '-')}"
                  for config, allowed in ((self.drive, CIA402_DRIVE), (self.controller, CIA402_CONTROLLER))
                  for name in (f.name for f in fields(config))
                  if name not in allowed | PER_PROCESS and getattr(config, name) != getattr(type(config)(), name)]
        beyond += [flag for flag, given in (("--gateway", self.gateway), ("--foxglove", self.foxglove is not None),
                                            ("--netns", self.bus.netns), ("--controller c", self.program != "python"))
                   if given]
        if beyond:
            raise SpecError(f"{beyond[0]} is not implemented with --profile cia402")

    def _check_c(self) -> None:
        control = self.controller
        missing = [what for what, asked in (
            ("--key (it sends and takes unauthenticated frames only)", self.key or os.environ.get("RHC_HIL_KEY_FILE")),
            ("--fd", control.fd), ("--clock separate", control.clock != "shared"), ("--robots", self.robots > 1),
            (f"--mode {control.mode}", control.mode != "robust")) if asked]
        if missing:
            raise SpecError(f"the C controller does not take {missing[0]}")

    def _check_fleet(self) -> None:
        clashing = [name for name, given in (
            ("--gateway", self.gateway), ("--stall", self.stall), ("--start", self.start),
            ("--record-bus", self.record_bus), ("--expect", self.expect), ("--robot", self.drive.robot),
            ("--netns", self.bus.netns), ("--plant", self.drive.plant), ("--node", self.node != 1)) if given]
        if clashing:
            raise SpecError(f"--robots {self.robots} does not take {', '.join(clashing)} "
                            "(each robot k is node k, at its own offset)")

    def robot(self, node: int) -> str:
        """The name of node `node`'s robot in the Zenoh keys: the one given, else robot<node>-<tag>,
        so that runs side by side on one host never publish under one name."""
        return self.drive.robot or (f"robot{node}-{self.tag}" if self.tag else f"robot{node}")

    @property
    def duration(self) -> float:
        """The run's length, s (the controllers'; 0: until stopped)."""
        return self.controller.duration


@dataclass(frozen=True)
class RunSummary:
    """What a run measured, read once from its summary.json: its exit code and why it
    failed, tracking (RMS and max over t >= 10 s and over the last 10 s), the latency
    against what was injected, mid-run watchdog trips, solver failures, frames rejected on
    either side, the bounds it missed, and the whole summary."""

    exit_code: int
    out: Path
    failures: tuple[str, ...]
    expect_missed: tuple[str, ...]
    rms_m: float | None = None
    max_m: float | None = None
    rms_last10s_m: float | None = None
    max_last10s_m: float | None = None
    latency_measured_s: float | None = None
    injected_delay_s: float | None = None
    watchdog_trips_mid_run: int = 0
    solver_failures: int = 0
    frames_rejected: int = 0
    summary: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def read(cls, out: Path, exit_code: int, failures: list[str], missed: list[str],
             summary: dict[str, Any] | None) -> RunSummary:
        """The typed figures of a run's summary (none where the run wrote none)."""
        if summary is None:
            return cls(exit_code, out, tuple(failures), tuple(missed))
        firmware = summary.get("firmware") or {}
        rejected = sum(summary.get("frames_rejected", {}).values()) + sum(firmware.get("frames_rejected", {}).values())
        return cls(exit_code, out, tuple(failures), tuple(missed), rms_m=summary.get("rms_position_error_m"),
                   max_m=summary.get("max_position_error_m"),
                   rms_last10s_m=summary.get("rms_position_error_last10s_m"),
                   max_last10s_m=summary.get("max_position_error_last10s_m"),
                   latency_measured_s=summary.get("latency_measured_s"),
                   injected_delay_s=summary.get("injected_delay_s"),
                   watchdog_trips_mid_run=summary.get("watchdog_trips_mid_run", 0),
                   solver_failures=summary.get("solver_failures", 0), frames_rejected=rejected, summary=summary)



# the options of `rhc-hil run` that a process's config field takes under another name
RUN_OPTION_OF = {(FirmwareConfig, "rate"): "firmware_rate"}
# what the run sets for each process itself (drive_for, controller_for), whatever its options say;
# and the run's --duration, which is its controllers' (a run's drive runs until stopped)
PER_PROCESS = frozenset({"interface", "channel", "node", "start", "out", "key"})
NOT_FROM_RUN = {FirmwareConfig: PER_PROCESS | {"duration"}, ControllerConfig: PER_PROCESS}


def process_config(config_type, options):
    """A process's config from `rhc-hil run`'s options: every field the run has an option for,
    by its name (RUN_OPTION_OF where the run's differs), but the ones set per process. So a
    field of the config and its option in the run's parser are all a new option needs."""
    values = {}
    for f in fields(config_type):
        name = RUN_OPTION_OF.get((config_type, f.name), f.name)
        if f.name not in NOT_FROM_RUN[config_type] and hasattr(options, name):
            value = getattr(options, name)
            values[f.name] = tuple(value) if isinstance(value, list) else value
    return config_type(**values)


def spec_from_options(options, figures: bool = True) -> RunSpec:
    """The run that `rhc-hil run`'s parsed options stand for (by their names); SpecError
    names what does not fit together."""
    try:
        start = parse_pose(options.start) if isinstance(options.start, str) else options.start
    except UsageError as exc:
        raise SpecError(str(exc)) from None
    bus = BusSpec(interface=options.interface, channel=options.channel, port=options.port, bitrate=options.bitrate,
                  data_bitrate=options.data_bitrate, tx_queue=options.tx_queue, netns=options.netns)
    return RunSpec(drive=process_config(FirmwareConfig, options), controller=process_config(ControllerConfig, options),
                   bus=bus, node=options.node, start=start, robots=options.robots,
                   drive_rack=options.drive_rack, gateway=options.gateway, stall=tuple(options.stall or ()),
                   record_bus=options.record_bus, foxglove=options.foxglove, out=options.out,
                   expect=tuple(options.expect or ()),
                   figures=figures, program=options.controller, key=options.key, profile=options.profile,
                   eds=options.eds, sync_divisor=options.sync_divisor)
