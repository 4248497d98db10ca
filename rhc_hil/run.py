"""`rhc-hil run`: the main job. Pick a bus, start the firmware and the controller as
separate OS processes, show progress, stop everything cleanly, summarise.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import json
import math
import os
import secrets
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from rhc_hil.bus.connect import (
    FALLBACK_HOST,
    BusError,
    free_port,
    namespace_address,
    namespaces,
    netns_prefix,
    port_open,
    start_fallback_server,
    vcan_exists,
)
from rhc_hil.bus.lifetime import child_environment
from rhc_hil.bus.record import READY as RECORDING
from rhc_hil.controller.config import ControllerConfig
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.firmware_sim.plant import load_plant
from rhc_hil.firmware_sim.process import FirmwareConfig
from rhc_hil.params import load_params
from rhc_hil.telemetry.foxglove_bridge import SERVING

from .argtypes import take_stop_signals
from .child_argv import options_of
from .run_keys import RunKeys, with_run_keys
from .run_spec import BusSpec, RunSpec, RunSummary
from .simulate import SETTLE_TIME_S, tracking_stats

STOP_GRACE_S = 5.0
DEFAULT_NETNS_PORT = 54701     # the bus server's port inside the drive's namespace (its own stack)
NETNS_ZENOH_PORT = 7447
LAST_WINDOW_S = 10.0


def choose_bus(bus: BusSpec, out: Path) -> tuple[str, str, subprocess.Popen | None]:
    """(interface, channel, server process or None): vcan0 if present, else the fallback;
    with a bitrate always a fallback bus of its own, bit-timed (vcan has no bit timing);
    with netns a fallback bus inside the drive's namespace, on its veth address. A bit-timed
    bus reports to out/bus.json."""
    netns = bus.netns
    if netns is not None:
        host, port = namespace_address(netns[1]), bus.port or DEFAULT_NETNS_PORT
        report = str(out / "bus.json") if bus.bitrate else None
        return "remote", f"{host}:{port}", start_fallback_server(
            port, host=host, bitrate=bus.bitrate, data_bitrate=bus.data_bitrate, tx_queue=bus.tx_queue,
            report=report, netns=netns[1])
    if bus.bitrate is not None:
        if bus.interface:
            raise BusError(f"--bitrate times a fallback bus that the run starts itself; drop --interface "
                           f"{bus.interface} (vcan and a server already running have no bit timing)")
        port = bus.port or free_port()
        return "remote", f"{FALLBACK_HOST}:{port}", start_fallback_server(
            port, bitrate=bus.bitrate, data_bitrate=bus.data_bitrate, tx_queue=bus.tx_queue,
            report=str(out / "bus.json"))
    if bus.interface:
        return bus.interface, bus.channel or "", None
    if not bus.shared:
        port = bus.port or free_port()
        return "remote", f"{FALLBACK_HOST}:{port}", start_fallback_server(port)
    if os.environ.get("CAN_INTERFACE"):
        return os.environ["CAN_INTERFACE"], os.environ.get("CAN_CHANNEL", ""), None
    if vcan_exists("vcan0"):
        return "socketcan", "vcan0", None
    port = bus.port or free_port()
    if port_open(FALLBACK_HOST, port):
        return "remote", f"{FALLBACK_HOST}:{port}", None
    server = start_fallback_server(port)
    return "remote", f"{FALLBACK_HOST}:{port}", server


HEARD_FOR_S = 0.35  # how long a run listens for drives already on a bus it joins: 3 heartbeats


def drives_heard(interface: str, channel: str, nodes: list[int], fd: bool = False,
                 listen_s: float = HEARD_FOR_S) -> list[int]:
    """Those of `nodes` whose drive already sends heartbeats on the bus."""
    from rhc_hil.bus.connect import open_bus
    from rhc_hil.bus.protocol import frame_id

    ids = {frame_id("Heartbeat", node): node for node in nodes}
    bus = open_bus(interface, channel, **({"fd": True} if fd else {}))
    heard: set[int] = set()
    try:
        end = time.monotonic() + listen_s
        while time.monotonic() < end:
            msg = bus.recv(timeout=max(0.0, end - time.monotonic()))
            if msg is not None and msg.arbitration_id in ids:
                heard.add(ids[msg.arbitration_id])
    finally:
        bus.shutdown()
    return sorted(heard)


def check_bus_free(spec: RunSpec, interface: str, channel: str) -> None:
    """On a bus the run did not start (vcan0, a server already running), BusError if a drive
    already answers on one of the run's nodes: two runs on one node would drive each other's
    robot."""
    nodes = [spec.node] if spec.robots == 1 else list(range(1, spec.robots + 1))
    taken = drives_heard(interface, channel, nodes, spec.drive.fd)
    if taken:
        raise BusError(f"{interface}:{channel} already carries a drive on node {', '.join(map(str, taken))} "
                       "(another run, or a drive of yours): give the run another --node, or a bus of its own "
                       "(--channel, or --port for a fallback bus of its own)")


def second_bus(interface: str) -> tuple[str, str, subprocess.Popen | None]:
    """The firmware's side of a gateway run: vcan1 next to vcan0, or a second fallback server."""
    if interface == "socketcan":
        if not vcan_exists("vcan1"):
            raise BusError("--gateway on SocketCAN needs vcan1 too: run bus/vcan-up.sh vcan1")
        return "socketcan", "vcan1", None
    if interface == "remote":
        port = free_port()
        return "remote", f"{FALLBACK_HOST}:{port}", start_fallback_server(port)
    raise BusError(f"--gateway needs SocketCAN or the fallback bus, not {interface}")


def _spawn(argv: list[str], log_path: Path, module: bool = False, netns: str | None = None,
           program: bool = False) -> subprocess.Popen:
    handle = log_path.open("w")
    if program:  # a program of its own (the C controller), not a subcommand
        command = list(argv)
    else:
        command = [sys.executable, *argv] if module else [sys.executable, "-m", "rhc_hil.cli", *argv]
    command = [*netns_prefix(netns), *command]
    return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True, env=child_environment())


def wait_until_said(proc: subprocess.Popen, output: Path, first_words: str, what: str,
                    timeout_s: float = 30.0) -> str:
    """The first line of `output` once it starts with `first_words` (the child `proc` is ready:
    `rhc-hil record-bus` hears the bus, `rhc-hil foxglove` serves). BusError, naming `what`, if
    the child ended first or said nothing within `timeout_s`: a run is not driven without what
    it was asked for."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        said = output.read_text()
        if said.startswith(first_words):
            return said.splitlines()[0]
        if proc.poll() is not None:
            lines = said.strip().splitlines()
            why = next((line for line in reversed(lines) if "error" in line), lines[-1] if lines else
                       f"exit {proc.returncode}")
            raise BusError(f"{what} ended before it was ready: {why.split('error: ', 1)[-1]}")
        time.sleep(0.05)
    raise BusError(f"{what} was not ready within {timeout_s:g} s (see {output})")


class Staller(threading.Thread):
    """Freezes processes with SIGSTOP and thaws them with SIGCONT, at times after each started."""

    def __init__(self, stalls: list[tuple[str, float, float]], processes: dict[str, tuple[subprocess.Popen, float]]):
        super().__init__(daemon=True)
        self.stalls = sorted(stalls, key=lambda s: processes[s[0]][1] + s[1])
        self.processes = processes
        self.done: list[dict] = []
        self.cancel = threading.Event()

    def run(self) -> None:
        """Each stall in time order; a process that has exited is not stalled."""
        for name, at, length in self.stalls:
            proc, started = self.processes[name]
            if self.cancel.wait(max(0.0, started + at - time.monotonic())) or proc.poll() is not None:
                return
            stopped = time.monotonic()
            proc.send_signal(signal.SIGSTOP)
            try:
                self.cancel.wait(length)
            finally:
                proc.send_signal(signal.SIGCONT)
            self.done.append({"process": name, "at_s": at, "duration_s": length, "stopped_monotonic_s": stopped,
                              "resumed_monotonic_s": time.monotonic()})

    def stop(self) -> None:
        """Cancel what is still to come; a frozen process is thawed."""
        self.cancel.set()
        self.join(timeout=5)


def check_netns(spec: RunSpec) -> None:
    """--netns needs root, both namespaces, and the fallback bus (it starts its own)."""
    netns = spec.bus.netns
    if not netns:
        return
    if os.geteuid() != 0:
        raise BusError("--netns runs processes in network namespaces: it needs root")
    missing = [ns for ns in netns if ns not in namespaces()]
    if missing:
        raise BusError(f"no network namespace {', '.join(missing)}: run bus/netns-up.sh {' '.join(netns)}")
    clashing = [flag for flag, given in (("--interface", spec.bus.interface), ("--gateway", spec.gateway),
                                         ("--record-bus", spec.record_bus)) if given]
    if clashing:
        raise BusError(f"--netns starts its own bus across the namespaces; drop {', '.join(clashing)}")


def start_router(netns: str, out: Path) -> tuple[subprocess.Popen, Path]:
    """A Zenoh router in `netns` on its veth address; returns it and the client config file
    that joins it (written by the router once it listens)."""
    host = namespace_address(netns)
    client = out / "zenoh-client.json5"
    client.unlink(missing_ok=True)
    router = _spawn(["zenoh-router", "--listen", f"tcp/{host}:{NETNS_ZENOH_PORT}", "--client-config", str(client)],
                    out / "zenoh-router.out", netns=netns)
    deadline = time.monotonic() + 20.0
    while not client.exists():
        if router.poll() is not None or time.monotonic() > deadline:
            stop_process(router)
            raise BusError(f"the Zenoh router in {netns} did not start: see {out / 'zenoh-router.out'}")
        time.sleep(0.1)
    return router, client


def show_progress(progress: Progress, task, began: float, duration: float) -> None:
    """Move the bar to the time elapsed since `began` (a run of `duration`, 0: open-ended), then
    wait half a second: the processes need the CPU more than the bar does."""
    elapsed = time.monotonic() - began
    progress.update(task, completed=min(elapsed, duration) if duration else elapsed)
    time.sleep(0.5)


def child_failure(name: str, proc: subprocess.Popen | None, log_path: Path, stopped_by_us: bool) -> str | None:
    """One line naming what failed, if the child `name` did; None if it ended as it should.
    Our own SIGTERM ends a child with code 0; anything else is its failure."""
    if proc is None:
        return None
    code = proc.returncode
    if code == 0 or (stopped_by_us and code == -signal.SIGTERM):
        return None
    lines = log_path.read_text(errors="replace").strip().splitlines() if log_path.exists() else []
    how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
    return f"{name} {how}" + (f": {lines[-1].strip()}" if lines else "")


def stop_process(proc: subprocess.Popen | None, grace: float = STOP_GRACE_S) -> None:
    """SIGTERM, wait, then SIGKILL: leave no process behind."""
    stop_processes([proc], grace)


def stop_processes(procs: list[subprocess.Popen | None], grace: float = STOP_GRACE_S) -> None:
    """SIGTERM to all at once, wait up to `grace` for all of them together, then SIGKILL the
    rest: however many there are, stopping takes at most about 2 x grace."""
    live = [p for p in procs if p is not None and p.poll() is None]
    for proc in live:
        proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for proc in live:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
    for proc in live:
        proc.wait(timeout=grace)


@dataclasses.dataclass
class RunFrame:
    """What every run holds around its drives and controllers: its bus and the servers it
    started, the sentinel loop beside them, and its lateness and the bus's load on Zenoh."""

    interface: str
    channel: str
    servers: list[subprocess.Popen | None]
    sentinel: subprocess.Popen | None = None
    publishers: list = dataclasses.field(default_factory=list)  # the sentinel's and the bus's reports on Zenoh

    @property
    def bus_args(self) -> list[str]:
        """The bus, as the processes' options."""
        return ["--interface", self.interface, "--channel", self.channel]

    def watch(self, spec: RunSpec, out: Path, say=print) -> None:
        """Start the sentinel (the host's own timing, beside the run), the publishers of its
        lateness and of the bus's load, the Foxglove bridge if asked (`say` its address), and
        take the stop signals."""
        status = ["--status", str(out / "sentinel-status.json")] if not spec.drive.no_telemetry else []
        if spec.controller.realtime is not None:  # the sentinel at the loops' own scheduling
            status += ["--realtime", spec.controller.realtime]
        self.sentinel = _spawn(["-m", "rhc_hil.sentinel", "--ts", str(spec.controller.ts), "--out",
                                str(out / "sentinel.json"), *status], out / "sentinel.out", module=True)
        take_stop_signals()
        if spec.foxglove is not None and not spec.drive.no_telemetry:
            bridge = _spawn(foxglove_argv(spec), out / "foxglove.out")
            self.servers.append(bridge)
            say(wait_until_said(bridge, out / "foxglove.out", SERVING, "--foxglove: rhc-hil foxglove"))
        if not spec.drive.no_telemetry:
            from .load_telemetry import bus_load_publisher, host_publisher

            self.publishers.append(host_publisher(out / "sentinel-status.json", spec.drive.zenoh_config, spec.tag))
            if spec.bus.bitrate:
                self.publishers.append(bus_load_publisher(out / "bus.json", spec.drive.zenoh_config, spec.tag))
            for publisher in self.publishers:
                publisher.start()


def foxglove_argv(spec: RunSpec) -> list[str]:
    """`rhc-hil foxglove` beside a run: on the run's Zenoh network, on its port, on loopback,
    serving the run's own robots under their short names."""
    zenoh = ["--zenoh-config", spec.drive.zenoh_config] if spec.drive.zenoh_config else []
    tag = ["--tag", spec.tag] if spec.tag and not spec.drive.robot else []
    return ["foxglove", "--port", str(spec.foxglove), *tag, *zenoh]


@contextlib.contextmanager
def run_frame(spec: RunSpec, out: Path, console: Console, what: str = ""):
    """The run's bus chosen (and its server started), said; on the way out, whatever happened,
    the sentinel, the servers and the publisher stopped (the body stops its own processes
    first, so that the last moves reach a live bus)."""
    interface, channel, server = choose_bus(spec.bus, out)
    console.print(f"bus: {interface} {channel}" + (" (fallback server started)" if server else "") + what)
    if server is None:
        check_bus_free(spec, interface, channel)
    frame = RunFrame(interface, channel, [server])
    try:
        yield frame
    finally:
        stop_processes([frame.sentinel])
        stop_processes(frame.servers)
        for publisher in frame.publishers:
            publisher.stop()


def start_recorder(spec: RunSpec, frame: RunFrame, out: Path) -> subprocess.Popen | None:
    """With --record-bus, `rhc-hil record-bus` on the run's (the controller's side of the)
    bus, as python-can logs it, hearing before any frame of the run goes out; else None."""
    if not spec.record_bus:
        return None
    recorder = _spawn(["record-bus", *frame.bus_args, "--out", spec.record_bus], out / "record-bus.out")
    wait_until_said(recorder, out / "record-bus.out", RECORDING, "--record-bus: the recorder")
    return recorder


def outcome(out: Path, failures: list[str], interrupted: bool, summary: dict | None,
            missed: list[str] = ()) -> RunSummary:
    """The run's RunSummary: 130 when interrupted, 1 (each failure said in a line) when a
    process failed or a bound was missed, else 0."""
    if interrupted:
        return RunSummary.read(out, 130, failures, [], summary)
    for failure in failures:
        print(f"rhc-hil run: error: {failure}", file=sys.stderr)
    return RunSummary.read(out, 1 if failures or missed else 0, failures, list(missed), summary)


def drive_for(spec: RunSpec, node: int, start: tuple[float, float, float], out: Path, key: str | None,
              zenoh_config: str | None, interface: str | None = None, channel: str | None = None) -> FirmwareConfig:
    """One drive's config: the spec's, with this process's bus, node, start, folder, key file
    and Zenoh config (`interface` None: a rack's drive, whose process holds the bus)."""
    return dataclasses.replace(spec.drive, interface=interface, channel=channel, node=node, start=start, out=str(out),
                               key=key, zenoh_config=zenoh_config, robot=spec.robot(node))


def controller_for(spec: RunSpec, node: int, out: Path, key: str | None, zenoh_config: str | None, interface: str,
                   channel: str, offset: tuple[float, float] = (0.0, 0.0),
                   begin_on_signal: bool = False) -> ControllerConfig:
    """One controller's config: the spec's, with this process's bus, node, folder, key file,
    Zenoh config, offset and stale rule."""
    return dataclasses.replace(spec.controller, interface=interface, channel=channel, node=node, out=str(out),
                               key=key, zenoh_config=zenoh_config, offset=offset, begin_on_signal=begin_on_signal,
                               robot=spec.robot(node), stale_periods=stale_periods_for(spec))


def stale_periods_for(spec: RunSpec) -> int:
    """The control periods without a pose before the controller holds: its own count, or as
    many periods as three of the drive's pose periods span if that is more (a 1 kHz
    controller hears a 100 Hz drive's pose every 10 periods)."""
    control = spec.controller
    return max(control.stale_periods, math.ceil(3 / (spec.drive.feedback_rate * control.ts) - 1e-9))


def with_compiled(spec: RunSpec, say) -> RunSpec:
    """The spec, with the C code it needs built (once, before any process starts; `say`
    hears the build): the C step for solver codegen, rhc-controller for program c."""
    if spec.controller.solver != "codegen" and spec.program != "c":
        return spec
    from rhc_hil.controller.compiled import check_compiled_mode

    from .codegen import ensure_built

    check_compiled_mode(spec.controller.mode)
    library, _ = ensure_built(load_params(spec.controller.config), say)
    return dataclasses.replace(spec, c_controller=str(library.parent / "rhc-controller"))


def spec_of(argv: list[str], **changes) -> RunSpec:
    """The spec that `rhc-hil run ARGV` stands for, with `changes` made (report=False, say):
    a bench writes each case as the command line its document shows. SpecError names what
    does not fit; a bad option is argparse's own error."""
    from .argtypes import wants_figures
    from .cli import build_parser
    from .run_spec import spec_from_options

    options = build_parser().parse_args(["run", *argv])
    return dataclasses.replace(spec_from_options(options, figures=wants_figures(options)), **changes)


def run_quietly(spec: RunSpec) -> RunSummary:
    """`run(spec)` with no table and no build output, whatever went wrong as a RunSummary: a
    refused spec or a bus that could not be had is exit 2 with its one line as the failure."""
    from .cli import one_line_errors

    try:
        return run(with_compiled(dataclasses.replace(spec, report=False), lambda _: None))
    except one_line_errors() as exc:
        return RunSummary.read(Path(spec.out or "."), 2, [str(exc)], [], None)


def fresh_tag() -> str:
    """A run's own tag: 6 hex digits, drawn at random (two runs share one in 16 million)."""
    return secrets.token_hex(3)


def with_identity(spec: RunSpec) -> RunSpec:
    """The spec with its tag (its robots' Zenoh names, RunSpec.robot) and folder: the ones
    given, else a fresh tag and out/run-<tag>."""
    tag = spec.tag or fresh_tag()
    return dataclasses.replace(spec, tag=tag, out=spec.out or f"out/run-{tag}")


@contextlib.contextmanager
def held_folder(out: Path):
    """`out`, made and held for one run: BusError if another live run holds it (its files
    would be written over while it writes them)."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / ".run.lock").open("a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BusError(f"--out {out} is the folder of a run still going: give another --out") from None
        yield out


def run(spec: RunSpec) -> RunSummary:
    """Run the spec's drives and controllers over CAN (a fleet when it has several robots),
    then write log.csv, summary.json and the figures; what it measured."""
    spec = with_identity(spec)
    from .runtime.realtime import request_of, require_privilege

    require_privilege(request_of(spec.controller.realtime, None))
    with held_folder(Path(spec.out)):  # made, and this run's alone
        if spec.profile == "cia402":
            from .cia402_run import run_cia402

            return run_cia402(spec)
        if spec.robots > 1:
            from .fleet import run_fleet

            return with_run_keys(spec, run_fleet)
        return with_run_keys(spec, _run)


def _run(spec: RunSpec, keys: RunKeys) -> RunSummary:
    console = Console(stderr=True, quiet=not spec.report)
    out = Path(spec.out)
    # a bad file is a one-line error here, before any process starts
    load_plant(load_params(spec.drive.config), spec.drive.plant)
    trajectory = make_trajectory(spec.controller.trajectory)
    start = spec.start or trajectory.start_pose
    check_netns(spec)
    netns = spec.bus.netns
    firmware = controller = gateway = recorder = staller = None
    interrupted = False
    ended_early: set[str] = set()
    where = f"; controller in {netns[0]}, drive in {netns[1]}" if netns else ""
    with run_frame(spec, out, console, where) as frame:
        interface, channel = frame.interface, frame.channel
        firmware_bus = (interface, channel)
        gateway_argv = None
        if spec.gateway is not None:  # controller on one bus, firmware on a second, the gateway between
            second_interface, second_channel, second_server = second_bus(interface)
            frame.servers.append(second_server)
            firmware_bus = (second_interface, second_channel)
            console.print(f"gateway: {interface}:{channel} <-> {second_interface}:{second_channel}: {spec.gateway}")
            gateway_argv = ["inject", "--from", f"{interface}:{channel}", "--to",
                            f"{second_interface}:{second_channel}", "--report", str(out / "gateway.json"),
                            *shlex.split(spec.gateway)]
        zenoh_config = spec.drive.zenoh_config
        if netns and not spec.drive.no_telemetry and not zenoh_config:
            router, client = start_router(netns[1], out)
            frame.servers.append(router)
            zenoh_config = str(client)
            console.print(f"telemetry: through the Zenoh router in {netns[1]} ({client})")
        if not spec.drive.no_telemetry:
            console.print(f"telemetry: rhc/{spec.robot(spec.node)}/** on Zenoh")
        if not keys.keyed:
            console.print("unauthenticated: E2E only (no --key, no RHC_HIL_KEY_FILE): any node on the bus can "
                          "drive the robot")
        frame.watch(spec, out, console.print)
        try:
            if gateway_argv:
                gateway = _spawn(gateway_argv, out / "gateway.out")
            recorder = start_recorder(spec, frame, out)
            drive = drive_for(spec, spec.node, start, out, keys.key_file("Firmware", spec.node), zenoh_config,
                              *firmware_bus)
            firmware = _spawn(["firmware", *options_of("firmware", drive)], out / "firmware.out",
                              netns=netns[1] if netns else None)
            firmware_started = time.monotonic()
            if spec.program == "c":
                controller = _spawn(c_controller_argv(spec, interface, channel, out), out / "controller.out",
                                    netns=netns[0] if netns else None, program=True)
            else:
                control = controller_for(spec, spec.node, out, keys.key_file("Controller", spec.node), zenoh_config,
                                         interface, channel)
                controller = _spawn(["controller", *options_of("controller", control)], out / "controller.out",
                                    netns=netns[0] if netns else None)
            if spec.stall:
                staller = Staller(list(spec.stall), {"controller": (controller, time.monotonic()),
                                                     "firmware": (firmware, firmware_started)})
                staller.start()
            columns = [TextColumn("[progress.description]{task.description}"), BarColumn(), TimeRemainingColumn()]
            # one refresh a second: the bar moves in whole seconds, and the processes need the CPU
            with Progress(*columns, console=console, transient=True, refresh_per_second=1) as progress:
                task = progress.add_task("HIL run" if spec.duration else "HIL run (until Ctrl-C)",
                                         total=spec.duration or None)
                began = time.monotonic()
                while controller.poll() is None:
                    if firmware.poll() is not None:
                        ended_early.add("firmware")
                        break
                    show_progress(progress, task, began, spec.duration)
        except KeyboardInterrupt:
            interrupted = True
            console.print("interrupted: stopping the processes")
        finally:
            if staller is not None:
                staller.stop()
            # the controller first, so that its last move (a stop) reaches a live firmware
            stop_process(controller)
            stop_processes([firmware, gateway, recorder])
    failures = [f for f in (
        child_failure("controller", controller, out / "controller.out", stopped_by_us=interrupted),
        child_failure("firmware", firmware, out / "firmware.out", stopped_by_us="firmware" not in ended_early),
        child_failure("gateway", gateway, out / "gateway.out", stopped_by_us=True)) if f]
    if "firmware" in ended_early and not failures:
        failures.append("firmware ended before the controller")
    summary = write_run_summary(out, spec, staller.done if staller else [])
    if summary is None and not failures:
        text = (out / "controller.out").read_text().strip().splitlines() if (out / "controller.out").exists() else []
        failures.append("controller wrote no summary" + (f": {text[-1]}" if text else ""))
    if summary is not None:
        if not summary.get("latency_samples"):
            failures.append("the firmware never reported a move it applied")
        if spec.report:
            print_summary(summary)
        for line in intrusion_lines(summary):
            if spec.controller.on_intrusion == "stop":
                failures.append(line)
            else:
                print(f"rhc-hil run: {line} (--on-intrusion count: it drove on)", file=sys.stderr)
    if interrupted or failures:
        return outcome(out, failures, interrupted, summary)
    return outcome(out, failures, interrupted, summary, judged(spec, summary, out / "summary.json", console))


def judged(spec: RunSpec, summary: dict, summary_path: Path, console: Console) -> list[str]:
    """The bounds of --expect that `summary` missed, each said in a line (none: said so), and
    the verdict written into the summary at `summary_path`; [] without --expect."""
    if not spec.expect:
        return []
    from .verdict import check

    missed = check(list(spec.expect), summary)
    summary["expect"] = {"bounds": [b.text for b in spec.expect], "missed": missed}
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    for line in missed:
        print(f"rhc-hil run: expectation not met: {line}", file=sys.stderr)
    if not missed:
        console.print(f"every expectation met: {', '.join(b.text for b in spec.expect)}")
    return missed


def length_text(value: float | None) -> str:
    """A length in m as a table shows it: mm with two decimals, or n/a."""
    return "n/a" if value is None else f"{value * 1e3:.2f} mm"


C_HEARTBEAT_WAIT_S = 180.0


def c_controller_argv(spec: RunSpec, interface: str, channel: str, out: Path) -> list[str]:
    """The C controller's command line for this run (`rhc-hil codegen` built it)."""
    if interface == "socketcan":
        bus = ["--channel", channel]
    elif interface == "remote":
        bus = ["--remote", channel]
    else:
        raise BusError(f"the C controller speaks SocketCAN and the fallback bus, not {interface!r}")
    # it is up at once, the Python drive beside it may take many seconds to import (minutes under
    # emulation): the wait for its heartbeat is long, and the run sees a drive that died
    control = spec.controller
    return [spec.c_controller, *bus, "--node", str(spec.node), "--trajectory", control.trajectory,
            "--ts", str(control.ts), "--duration", str(control.duration), "--stale-periods",
            str(stale_periods_for(spec)), "--heartbeat-timeout",
            str(C_HEARTBEAT_WAIT_S), "--out", str(out),
            *(["--realtime", control.realtime] if control.realtime is not None else [])]


def split_watchdog_trips(firmware: dict, controller: dict) -> tuple[list[dict], list[dict]]:
    """(mid-run trips, trips after the controller stopped). A trip is mid-run if it fired
    before the controller's loop ended, or the drive was driven again after it; both
    processes stamp CLOCK_MONOTONIC of one host."""
    events = firmware.get("watchdog_events", [])
    started, ended = firmware.get("started_monotonic_s"), controller.get("loop_ended_monotonic_s")
    if started is None or ended is None:
        return list(events), []
    mid = [e for e in events if started + e["fired_at_s"] <= ended or e.get("resumed_at_s") is not None]
    return mid, [e for e in events if e not in mid]


def _stalls_on_trajectory_time(stalls: list[dict], ctrl: dict) -> list[dict]:
    """Each stall with where it fell in the log's time t (seconds since the control loop began)."""
    start = ctrl.get("start_monotonic_s") or 0.0
    return [{**s, "t_start": s["stopped_monotonic_s"] - start, "t_end": s["resumed_monotonic_s"] - start}
            for s in stalls]


def fifo_state(realtime: dict) -> str:
    """How a loop ran, from its summary's realtime part: at its priority, demoted, or not at all."""
    if not realtime.get("granted"):
        return "no (not privileged)" if realtime.get("asked_priority") else "no"
    return "demoted (it ran away)" if realtime.get("demoted_at_monotonic_s") else f"yes, {realtime['asked_priority']}"


def write_run_summary(out: Path, spec: RunSpec, stalls: list[dict] = (),
                      shared: Path | None = None) -> dict | None:
    """Merge controller.json and firmware.json, add tracking errors; figures from log.csv.
    The sentinel's and the bus's figures are read from `shared` (a fleet's folder), else `out`."""
    shared = shared or out
    try:
        ctrl = json.loads((out / "controller.json").read_text())
    except (OSError, ValueError):
        return None
    try:
        fw = json.loads((out / "firmware.json").read_text())
    except (OSError, ValueError):
        fw = {}
    try:
        gateway = json.loads((out / "gateway.json").read_text())
    except (OSError, ValueError):
        gateway = None
    try:
        host = json.loads((shared / "sentinel.json").read_text())
    except (OSError, ValueError):
        host = None
    try:
        bus = json.loads((shared / "bus.json").read_text()) if spec.bus.bitrate else None
    except (OSError, ValueError):
        bus = None
    rows = []
    if (out / "log.csv").exists():
        with (out / "log.csv").open() as handle:
            rows = [r for r in csv.DictReader(handle) if r.get("stale") == "0"]
    t = np.array([float(r["t"]) for r in rows])
    err = np.array([math.hypot(float(r["x"]) - float(r["x_ref"]), float(r["y"]) - float(r["y_ref"])) for r in rows])
    t_end = float(t[-1]) if t.size else 0.0
    rms, worst = (_none_if_nan(v) for v in tracking_stats(t, err, SETTLE_TIME_S))
    rms_last, worst_last = (_none_if_nan(v) for v in tracking_stats(t, err, t_end - LAST_WINDOW_S))
    summary = {**ctrl, "rms_position_error_m": rms, "max_position_error_m": worst,
               "rms_position_error_last10s_m": rms_last, "max_position_error_last10s_m": worst_last,
               "max_position_error_whole_run_m": float(err.max()) if err.size else None,
               "position_error_first_m": float(err[0]) if err.size else None,
               "injected_delay_s": spec.drive.delay, "firmware": fw,
               "firmware_hold_delay_s_p50": fw.get("hold_delay_s_p50"), "gateway": gateway, "host": host,
               "bus": bus, "netns": list(spec.bus.netns) if spec.bus.netns else None,
               "stalls": _stalls_on_trajectory_time(list(stalls), ctrl),
               "watchdog_trips": len(fw.get("watchdog_events", []))}
    mid_run, at_end = split_watchdog_trips(fw, ctrl)
    summary["watchdog_trips_mid_run"], summary["watchdog_trips_at_end"] = len(mid_run), len(at_end)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if rows and spec.figures:
        from .figures import plot_run

        for r in rows:
            r.setdefault("torque_left", 0.0)
            r.setdefault("torque_right", 0.0)
        plot_run(rows, out, f"HIL {ctrl.get('trajectory')} / {ctrl.get('mode')}")
    return summary


def _none_if_nan(value: float) -> float | None:
    return None if math.isnan(value) else value


def intrusion_lines(summary: dict) -> list[str]:
    """One line per process that met an intrusion (a burst of authentication failures)."""
    lines = []
    for who, part in (("firmware", summary.get("firmware") or {}), ("controller", summary)):
        intrusions = part.get("intrusions") or []
        if intrusions:
            auth = part.get("authentication") or {}
            times = f"{len(intrusions)} intrusions: " if len(intrusions) > 1 else ""
            lines.append(f"INTRUSION seen by the {who}: {times}{auth.get('authentication_failures', '?')} "
                         f"authentication failures, refusals {part.get('refusals_by_cause', {})}")
    return lines


def print_summary(summary: dict) -> None:
    """The run summary as a rich table."""
    mm = length_text
    table = Table(title="rhc-hil run")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_row("tracking RMS / max (t >= 10 s)",
                  f"{mm(summary['rms_position_error_m'])} / {mm(summary['max_position_error_m'])}")
    table.add_row("tracking RMS (last 10 s)", mm(summary["rms_position_error_last10s_m"]))
    p50, p99 = summary.get("latency_s_p50"), summary.get("latency_s_p99")
    table.add_row("latency p50 / p99 (controller)",
                  "n/a" if p50 is None else f"{p50 * 1e3:.1f} / {p99 * 1e3:.1f} ms")
    hold = summary.get("firmware_hold_delay_s_p50")
    table.add_row("injected / firmware-measured delay",
                  f"{summary['injected_delay_s'] * 1e3:.1f} / {'n/a' if hold is None else f'{hold * 1e3:.1f}'} ms")
    measured = summary.get("latency_measured_s")
    table.add_row("latency measured / D used at the end",
                  f"{'n/a' if measured is None else f'{measured * 1e3:.1f}'} / "
                  f"{summary['delay_s'] * 1e3:.1f} ms")
    host = summary.get("host") or {}
    # of the deadlines due: those served and those skipped (a whole period or more behind)
    host_overruns = f" (sentinel {host['overruns']} of {host['periods'] + host['overruns']})" if host else ""
    table.add_row("overruns", f"{summary['overruns']} of {summary['periods'] + summary['overruns']} deadlines"
                  f"{host_overruns}")
    step = [summary.get(f"{name}_time_us_p{q}") for name in ("step", "identify") for q in (50, 99)]
    scoring = "" if None in step[2:] else f", {step[2]:.0f} / {step[3]:.0f} us"
    table.add_row("step / hidden-delay scoring after it, p50 / p99",
                  "n/a" if None in step[:2] else f"{step[0]:.0f} / {step[1]:.0f} us{scoring}")
    late, host_late = summary.get("lateness_s_p99"), host.get("lateness_s_p99")
    table.add_row("wake-up lateness p99 (controller / sentinel)",
                  f"{'n/a' if late is None else f'{late * 1e3:.2f}'} / "
                  f"{'n/a' if host_late is None else f'{host_late * 1e3:.2f}'} ms")
    loops = (summary.get("realtime") or {}, (summary.get("firmware") or {}).get("realtime") or {})
    if any(loop.get("asked_priority") for loop in loops):
        table.add_row("loops at SCHED_FIFO (controller / drive)", " / ".join(fifo_state(loop) for loop in loops))
    if host:
        table.add_row("host stalls (longest gap, gaps > 20 ms)",
                      f"{host['gap_max_s'] * 1e3:.1f} ms, {host['stalls_over_20ms']}")
    table.add_row("watchdog trips (mid-run / after the controller stopped)",
                  f"{summary.get('watchdog_trips_mid_run', 0)} / {summary.get('watchdog_trips_at_end', 0)}")
    for stall in summary.get("stalls", []):
        table.add_row(f"stall of {stall['process']}", f"{stall['duration_s']:g} s at t = {stall['t_start']:.2f} s")
    table.add_row("solver failures", str(summary["solver_failures"]))
    capped, capped_last = summary.get("capped_solves", 0), summary.get("capped_last_t_s")
    table.add_row("solves capped at osqp.max_iter", f"{capped} (the last at t = {capped_last:.1f} s)"
                  if capped and capped_last is not None else str(capped))
    table.add_row("stale poses (each sent a stop)", str(summary.get("stale_periods", 0)))
    if "hidden_delay_s" in summary:
        trusted = "identified" if summary.get("hidden_delay_trusted") else "not identified now"
        table.add_row("hidden delay (robust mode)", f"{summary['hidden_delay_s'] * 1e3:+.1f} ms ({trusted})")
    fw = summary.get("firmware", {})
    table.add_row("frames sent (controller / firmware)",
                  f"{sum(summary['frames_sent'].values())} / {sum(fw.get('frames_sent', {}).values())}")
    table.add_row("frames received (controller / firmware)",
                  f"{sum(summary['frames_received'].values())} / {sum(fw.get('frames_received', {}).values())}")
    kernel = summary.get("frames_dropped_by_kernel"), fw.get("frames_dropped_by_kernel")
    if kernel != (None, None):  # SocketCAN: a reader that fell behind its socket's queue
        table.add_row("frames dropped by the kernel, queue full (controller / firmware)",
                      " / ".join("n/a" if n is None else str(n) for n in kernel))
    refused = fw.get("plan_moves_refused", {})
    table.add_row("frames late, taken (controller / firmware)",
                  f"{summary.get('frames_late', 0)} / {fw.get('frames_late', 0)}")
    table.add_row("plan moves refused by the drive", ", ".join(f"{k}={v}" for k, v in refused.items() if v) or "none")
    rejected = {**{f"ctrl.{k}": v for k, v in summary["frames_rejected"].items()},
                **{f"fw.{k}": v for k, v in fw.get("frames_rejected", {}).items()}}
    table.add_row("frames rejected", ", ".join(f"{k}={v}" for k, v in rejected.items()) or "none")
    auth, fw_auth = summary.get("authentication"), fw.get("authentication")
    if auth or fw_auth:
        table.add_row("authenticated frames verified (controller / firmware)",
                      f"{sum((auth or {}).get('verified', {}).values())} / "
                      f"{sum((fw_auth or {}).get('verified', {}).values())}")
        table.add_row("authentication failures (controller / firmware)",
                      f"{(auth or {}).get('authentication_failures', 0)} / "
                      f"{(fw_auth or {}).get('authentication_failures', 0)}")
        table.add_row("frames pushed out of a pairing, evidence; of them taken after all (controller / firmware)",
                      " / ".join(f"{a.get('evictions', 0)}; {a.get('recovered_after_eviction', 0)}"
                                 for a in (auth or {}, fw_auth or {})))
        table.add_row("intrusions", ", ".join(f"{w} {len(p['intrusions'])}" for w, p in
                                              (("controller", summary), ("firmware", fw)) if p.get("intrusions"))
                      or "none")
        errors = [(w, a) for w, a in (("controller", auth), ("firmware", fw_auth)) if a and a.get("state_errors")]
        if errors:
            table.add_row("freshness state writes failed", ", ".join(f"{w} {a['state_errors']}" for w, a in errors))
    else:
        table.add_row("authentication", "none (no --key): E2E only")
    if fw.get("resets_refused"):
        table.add_row("resets refused by the drive", ", ".join(f"{k}={v}" for k, v in fw["resets_refused"].items()))
    if summary.get("reference_paused_s"):
        table.add_row("reference paused while held", f"{summary['reference_paused_s']:.2f} s")
    bus = summary.get("bus")
    if bus:
        for row in bus_rows(bus):
            table.add_row(*row)
    Console().print(table)


def bus_rows(bus: dict) -> list[tuple[str, str]]:
    """The bit-timed bus's figures as table rows: its load, its worst queueing delay, its drops."""
    rate = f"{bus['bitrate'] / 1e3:g} kbit/s" + (f", data {bus['data_bitrate'] / 1e3:g}" if bus["data_bitrate"] else "")
    worst = max(bus["per_id"].items(), key=lambda kv: kv[1]["queue_delay_us_p99"] or 0.0, default=None)
    windows = f"{bus['load_pct_window_p50'] or 0:.1f} / {bus['load_pct_window_max'] or 0:.1f}"
    rows = [(f"bus load ({rate}): whole run / per 100 ms p50 / max", f"{bus['load_pct']:.1f} / {windows} %")]
    if worst:
        rows.append(("bus queueing delay p99 (worst id)", f"{worst[1]['queue_delay_us_p99']:.0f} us ({worst[0]})"))
    rows.append(("frames dropped by the bus (transmit queues full)", str(bus["dropped"])))
    if "admitted_late" in bus:  # the server's own lateness: it queues each frame at its sender's stamp
        rows.append(("frames the bus server read >= 20 ms after they were sent (its longest lag)",
                     f"{bus['admitted_late']} ({1e3 * bus['admission_lag_max_s']:.0f} ms)"))
    return rows
