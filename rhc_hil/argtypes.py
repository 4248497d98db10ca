"""Command-line values and the option groups several subcommands share. Every parser here
turns a bad value into one line (argparse.ArgumentTypeError), never a traceback."""

from __future__ import annotations

import argparse
import math
import os
import sys


class UsageError(ValueError):
    """A bad command-line value; the message is one line."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, with a bad value reported in one line (exit 2) instead of usage + error.
    Subcommand parsers inherit it."""

    def error(self, message: str):
        """Print `prog: error: message` alone and exit 2."""
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def raise_interrupt(*_) -> None:
    """A signal handler that stops as Ctrl-C does (for SIGTERM: the finally blocks run)."""
    raise KeyboardInterrupt


def take_stop_signals() -> None:
    """SIGTERM stops a command as cleanly as Ctrl-C, and Ctrl-C stops it even where it was
    started with SIGINT ignored (a background job, whose children inherit that). Only the
    main thread can take signals: a call from another thread is stopped by its caller."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, raise_interrupt)
        signal.signal(signal.SIGINT, signal.default_int_handler)


def parse_pose(text: str) -> tuple[float, float, float]:
    """Parse 'X,Y,THETA' into three finite floats."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--start must be X,Y,THETA numbers, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UsageError(f"--start must be three finite numbers X,Y,THETA, got {text!r}")
    return values  # type: ignore[return-value]


def offset_xy(text: str) -> tuple[float, float]:
    """argparse type: 'DX,DY', two finite numbers (m)."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DX,DY numbers, got {text!r}") from None
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected two finite numbers DX,DY, got {text!r}")
    return values  # type: ignore[return-value]


def _finite(text: str, what: str, low: float = 0.0, high: float = math.inf, above: bool = False) -> float:
    """A finite float in [low, high] (or (low, high] with `above`), else a one-line error."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < low or (above and value == low) or value > high:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def clock_offset_seconds(text: str) -> float:
    """argparse type: a finite offset in seconds, either sign, of at most 1e6 s."""
    return _finite(text, "a finite number of seconds within +-1e6", low=-1e6, high=1e6)


def nonnegative_seconds(text: str) -> float:
    """argparse type: a finite number of seconds >= 0."""
    return _finite(text, "a finite number >= 0")


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0."""
    return _finite(text, "a finite number > 0", above=True)


def _whole(text: str, low: int, high: int | None, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < low or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"{what} must be in {low}..{'' if high is None else high}, got {value}")
    return value


def burst_size(text: str) -> int:
    """argparse type: frames in one burst, 1..64."""
    return _whole(text, 1, 64, "a burst")


def node_id(text: str) -> int:
    """argparse type: a CAN node id, 0..63 (id = node << 5 | cmd)."""
    return _whole(text, 0, 63, "a node id")


def node_list(text: str) -> list[int]:
    """argparse type: node ids, N or N-M, comma-separated (1-4,9)."""
    nodes: list[int] = []
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        low = node_id(first)
        nodes += list(range(low, node_id(last) + 1)) if dash else [low]
    if not nodes:
        raise argparse.ArgumentTypeError(f"no nodes in {text!r}")
    return sorted(set(nodes))


MAX_ROBOTS = 16  # robots on one bus: nodes 1..16
RUN_DELAY_S = 0.56     # the main job's injected delay: the paper's D (Section 5)
RUN_DURATION_S = 40.0  # and its length


def robot_count(text: str) -> int:
    """argparse type: how many robots share the bus, 1..MAX_ROBOTS."""
    return _whole(text, 1, MAX_ROBOTS, "a robot count")


def port_number(text: str) -> int:
    """argparse type: a TCP port, 0 (pick a free one) .. 65535."""
    return _whole(text, 0, 65535, "a port")


def positive_count(text: str) -> int:
    """argparse type: a whole number >= 1."""
    return _whole(text, 1, None, "a count")


def nonnegative_count(text: str) -> int:
    """argparse type: a whole number >= 0."""
    return _whole(text, 0, None, "a count")


def parse_delay_step(text: str) -> tuple[float, float]:
    """argparse type for --delay-step: 'T:D', both finite seconds >= 0."""
    at, sep, delay = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"must be T:D (seconds after start : new delay), got {text!r}")
    return nonnegative_seconds(at), nonnegative_seconds(delay)


STALL_TARGETS = ("controller", "firmware")


def parse_stall(text: str) -> tuple[str, float, float]:
    """argparse type for --stall: 'PROCESS:T:S', PROCESS controller or firmware, T >= 0, S > 0."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in STALL_TARGETS:
        raise argparse.ArgumentTypeError(f"must be PROCESS:T:S with PROCESS one of {', '.join(STALL_TARGETS)}, "
                                         f"got {text!r}")
    return parts[0], nonnegative_seconds(parts[1]), positive_seconds(parts[2])




def percentage(text: str) -> float:
    """argparse type: a finite percentage 0..100."""
    return _finite(text, "a percentage 0..100", high=100.0)


def nonnegative_hz(text: str) -> float:
    """argparse type: a finite rate >= 0, in Hz (0: the default rate)."""
    return _finite(text, "a finite rate >= 0 Hz")


def positive_hz(text: str) -> float:
    """argparse type: a finite rate > 0, in Hz."""
    return _finite(text, "a finite rate > 0 Hz", above=True)


def bit_rate(text: str) -> int:
    """argparse type: a CAN bit rate, 10 kbit/s .. 8 Mbit/s (written 500000, 500k or 2M)."""
    scale = {"k": 1_000, "m": 1_000_000}.get(text[-1:].lower(), 1)
    try:
        value = float(text[:-1] if scale > 1 else text) * scale
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 10_000 <= value <= 8_000_000 and value == int(value)):
        raise argparse.ArgumentTypeError(f"a bit rate is a whole number of bit/s from 10k to 8M, not {text!r}")
    return int(value)


def add_wire_arguments(parser: argparse.ArgumentParser) -> None:
    """--bitrate, --data-bitrate and --tx-queue: the fallback bus as a bit-timed wire."""
    parser.add_argument("--bitrate", type=bit_rate, default=None,
                        help="time the fallback bus at this bit rate: exact frame times, lowest id first, "
                             "bounded transmit queues (default: untimed)")
    parser.add_argument("--data-bitrate", type=bit_rate, default=None, help="the CAN FD data phase's bit rate")
    parser.add_argument("--tx-queue", type=positive_count, default=None,
                        help="frames each node's transmit queue holds before it drops the oldest (default 32)")


def add_solver_argument(parser: argparse.ArgumentParser) -> None:
    """--solver: the Python step on OSQP, or the generated C step (built once, then cached)."""
    parser.add_argument("--solver", choices=("osqp", "codegen"), default="osqp",
                        help="osqp: the Python step; codegen: the robust step in generated C (rhc-hil codegen, "
                             "built on first use)")


def figures_by_default() -> bool:
    """Whether runs draw their figures when neither --figures nor --no-figures is given: yes,
    unless the environment has RHC_HIL_FIGURES=0 (a test suite or a batch of runs)."""
    return os.environ.get("RHC_HIL_FIGURES", "1").strip().lower() not in ("0", "no", "off", "false")


def add_figures_argument(parser: argparse.ArgumentParser) -> None:
    """--figures / --no-figures: the PNGs drawn from log.csv at the end of a run."""
    parser.add_argument("--figures", action=argparse.BooleanOptionalAction, default=None,
                        help="draw path.png, inputs.png, errors.png and torques.png from log.csv "
                             "(default: yes, unless RHC_HIL_FIGURES=0)")


def wants_figures(args: argparse.Namespace) -> bool:
    """--figures, --no-figures, or the default (`figures_by_default`)."""
    chosen = getattr(args, "figures", None)
    return figures_by_default() if chosen is None else bool(chosen)


def add_fd_argument(parser: argparse.ArgumentParser) -> None:
    """--fd: the CAN FD variant of the protocol."""
    parser.add_argument("--fd", action="store_true",
                        help="CAN FD: every frame an FD frame with bit rate switching, the pose and its instant in "
                             "one PoseSample frame (SocketCAN needs mtu 72: bus/vcan-up.sh --fd)")


def wire_problem(fd: bool | None, bitrate: int | None, data_bitrate: int | None, tx_queue: int | None) -> str | None:
    """What does not fit together in a bit-timed bus's options, in one line; None if they do
    (`fd` None: a command without --fd)."""
    if fd is not None and data_bitrate is not None and not fd:
        return "--data-bitrate is the CAN FD data phase's: give --fd too"
    if fd and bitrate is not None and data_bitrate is None:
        return "--fd on a bit-timed bus needs --data-bitrate (e.g. --bitrate 500k --data-bitrate 2M)"
    if bitrate is None and (data_bitrate is not None or tx_queue is not None):
        return "--data-bitrate and --tx-queue need --bitrate"
    if data_bitrate is not None and data_bitrate < bitrate:
        return f"--data-bitrate ({data_bitrate}) is below --bitrate ({bitrate})"
    return None


def check_wire_arguments(args: argparse.Namespace, program: str) -> None:
    """The combinations argparse cannot check; a one-line error and exit 2."""
    problem = wire_problem(getattr(args, "fd", None), args.bitrate, args.data_bitrate, args.tx_queue)
    if problem:
        print(f"{program}: error: {problem}", file=sys.stderr)
        raise SystemExit(2)


def add_watchdog_argument(parser: argparse.ArgumentParser) -> None:
    """--watchdog: how long the drive holds the last move of a plan that ran out."""
    from rhc_hil.firmware_sim.process import WATCHDOG_S

    parser.add_argument("--watchdog", type=positive_seconds, default=WATCHDOG_S,
                        help="how long the drive holds the last move of a plan that ran out before FAULT, s")


def add_clock_offset_argument(parser: argparse.ArgumentParser) -> None:
    """--clock-offset: the drive's time base moved, to test --clock separate on one host."""
    parser.add_argument("--clock-offset", type=clock_offset_seconds, default=0.0, metavar="S",
                        help="add S to the drive's time base, as a drive with a clock of its own would have "
                             "(the controller needs --clock separate)")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """--interface and --channel, the python-can way."""
    parser.add_argument("--interface", default=None,
                        help="python-can interface (socketcan, remote, virtual, ...); default: python-can config")
    parser.add_argument("--channel", default=None, help="channel, e.g. vcan0 or 127.0.0.1:54701 for remote")


def key_file(text: str) -> str:
    """--key: a key file that loads (a master key, or a role's key file; 0600, this user's,
    not a link); the path."""
    from rhc_hil.bus.keys import KeyFileError, load_keyring

    try:
        load_keyring(text)
    except KeyFileError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def intrusion_threshold(text: str) -> tuple[int, float]:
    """--intrusion-threshold N/WINDOW: N pieces of evidence within WINDOW seconds (a trailing
    s is allowed) make an intrusion."""
    count, slash, window = text.partition("/")
    try:
        n, seconds = int(count), float(window.strip().removesuffix("s"))
    except ValueError:
        n, seconds = 0, math.nan
    if not slash or n < 1 or not (math.isfinite(seconds) and seconds > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not N/WINDOW: a count >= 1 and a window > 0 s, e.g. 8/1s")
    return n, seconds


def add_security_arguments(parser: argparse.ArgumentParser, intrusion: bool = True) -> None:
    """--key and --new-state (and --on-intrusion, --intrusion-threshold for the processes that
    receive frames they act on)."""
    from rhc_hil.bus.secoc import INTRUSION_FAILURES, INTRUSION_WINDOW_S

    parser.add_argument("--key", type=key_file, default=None, metavar="FILE",
                        help="authenticate frames with this key file: a master key or a role's keys (0600; "
                             "`rhc-hil keygen`); default: the file RHC_HIL_KEY_FILE names, else unauthenticated")
    parser.add_argument("--new-state", action="store_true",
                        help="start this key's freshness state afresh where it is missing (otherwise refused: "
                             "a receiver without it takes a replay, a sender repeats freshness values)")
    if intrusion:
        parser.add_argument("--on-intrusion", choices=("stop", "count"), default="stop",
                            help="a burst of authentication failures: stop latches an intrusion stop "
                                 "(the operator clears it); count drives on and reports it")
        parser.add_argument("--intrusion-threshold", type=intrusion_threshold, default=None, metavar="N/WINDOW",
                            help=f"this much evidence (MAC failures, frames pushed out of a pairing) within WINDOW "
                                 f"s is an intrusion (default {INTRUSION_FAILURES}/{INTRUSION_WINDOW_S:g}s): what a "
                                 "forger must send to stop the robot with --on-intrusion stop")


def robot_name(text: str) -> str:
    """argparse type: a robot's name, one chunk of a Zenoh key expression (rhc/<robot>/...)."""
    if not text or any(c in text for c in "/*$#?") or text.startswith("@"):
        raise argparse.ArgumentTypeError(f"a robot name is one key chunk (no / * $ # ? and no leading @), got {text!r}")
    from .telemetry.schemas import SITES, is_site

    if is_site(text):
        raise argparse.ArgumentTypeError(f"a robot name may not be {' or '.join(SITES)}, alone or before a '-' "
                                         f"(those keys are the bus's and the host's), got {text!r}")
    return text


def realtime_option(text: str) -> str:
    """argparse type: --realtime's value (a priority 1-99, require, require:PRIORITY), as given."""
    from .runtime.realtime import parse_realtime

    try:
        parse_realtime(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def cpu_number(text: str) -> int:
    """argparse type: a CPU this process may run on."""
    import os

    try:
        cpu = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a CPU number, got {text!r}") from None
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise argparse.ArgumentTypeError(f"CPU {cpu} is not one this process may run on ({allowed})")
    return cpu


def add_realtime_arguments(parser: argparse.ArgumentParser, cpu: bool = True) -> None:
    """--realtime [PRIORITY|require|require:PRIORITY] and, for one process, --cpu N."""
    from .runtime.realtime import DEFAULT_PRIORITY, RUNAWAY_S

    parser.add_argument("--realtime", nargs="?", const=str(DEFAULT_PRIORITY), default=None, type=realtime_option,
                        metavar="PRIORITY|require",
                        help=f"run the loop thread at SCHED_FIFO PRIORITY (default {DEFAULT_PRIORITY}) with memory "
                             "locked; unprivileged, one line says so and it runs on at normal priority "
                             f"(require: exit 2 instead). A loop behind its deadlines for {RUNAWAY_S:g} s "
                             "in a row goes back to normal priority")
    if cpu:
        parser.add_argument("--cpu", type=cpu_number, default=None, help="the loop thread on this CPU only")


def add_telemetry_arguments(parser: argparse.ArgumentParser, publisher: bool = True) -> None:
    """--zenoh-config (all); --robot, --telemetry-rate, --no-telemetry (publishing processes)."""
    parser.add_argument("--zenoh-config", default=None,
                        help="Zenoh json5 config (router, TLS, access control); default: peer on 127.0.0.1")
    if publisher:
        parser.add_argument("--robot", type=robot_name, default=None,
                            help="robot name in the key expressions (default robotN; under `rhc-hil run`, "
                                 "robotN-TAG, the run's own)")
        parser.add_argument("--telemetry-rate", type=nonnegative_hz, default=0.0,
                            help="state messages per second (default: the control rate; firmware 10 Hz)")
        parser.add_argument("--no-telemetry", action="store_true", help="publish nothing on Zenoh")


def config_from(args: argparse.Namespace, config_type):
    """A process's typed config dataclass from the parsed options of the same names."""
    from dataclasses import fields

    return config_type(**{f.name: getattr(args, f.name) for f in fields(config_type) if hasattr(args, f.name)})


def expectations(text: str):
    """argparse type: an --expect expression (rhc_hil.verdict), as its list of bounds."""
    from .verdict import parse_expectations

    try:
        return parse_expectations(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


IMPAIRMENT_DIRECTIONS = (("fwd", "A -> B (commands)"), ("back", "B -> A (feedback)"))
IMPAIRMENT_KEYS = ("delay", "jitter", "drop", "corrupt", "duplicate", "reorder")


def add_impairment_arguments(parser: argparse.ArgumentParser) -> None:
    """The gateway's impairments of each direction (rhc-hil inject, and run --gateway)."""
    for prefix, label in IMPAIRMENT_DIRECTIONS:
        parser.add_argument(f"--{prefix}-delay", type=nonnegative_seconds, default=0.0, help=f"{label}: delay, s")
        parser.add_argument(f"--{prefix}-jitter", type=nonnegative_seconds, default=0.0,
                            help=f"{label}: +- uniform jitter, s")
        parser.add_argument(f"--{prefix}-drop", type=percentage, default=0.0, help=f"{label}: drop %%")
        parser.add_argument(f"--{prefix}-corrupt", type=percentage, default=0.0, help=f"{label}: one-bit flip %%")
        parser.add_argument(f"--{prefix}-duplicate", type=percentage, default=0.0, help=f"{label}: duplicate %%")
        parser.add_argument(f"--{prefix}-reorder", type=percentage, default=0.0, help=f"{label}: reorder %%")
    parser.add_argument("--seed", type=int, default=1)


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message: str):
        raise argparse.ArgumentTypeError(message)


def gateway_options(text: str) -> str:
    """argparse type for run --gateway: `rhc-hil inject` impairment options, checked now (so a
    bad one is a one-line error before anything starts); the text itself is passed on."""
    import shlex

    parser = _RaisingParser(prog="--gateway", add_help=False)
    add_impairment_arguments(parser)
    try:
        parser.parse_args(shlex.split(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not inject options: {exc}") from None
    return text


def option_given_beyond(args: argparse.Namespace, parser: argparse.ArgumentParser,
                        allowed: tuple[str, ...]) -> str | None:
    """The first option on the command line (as --name) that is not in `allowed` (by dest) and
    differs from its default, or None: what a profile that does not implement it refuses."""
    defaults = parser.parse_args([])
    for name, value in vars(args).items():
        if name not in (*allowed, "func", "parser") and value != getattr(defaults, name, value):
            return "--" + name.replace("_", "-")
    return None


def cia402_only_refusal(args: argparse.Namespace, cia402_only: tuple[str, ...]) -> str | None:
    """Why an `rhc` profile command line refuses an option that only --profile cia402 takes
    (`cia402_only`, by dest), given differing from its default; None if it gave none."""
    defaults = args.parser.parse_args([])
    given = [name for name in cia402_only if getattr(args, name) != getattr(defaults, name)]
    return f"--{given[0].replace('_', '-')} is for --profile cia402" if given else None


CIA402_MAX_ROBOT = 63  # robot K's drives are nodes 2K-1 and 2K, and CANopen's node ids end at 127
NO_KEY_IN_CANOPEN = ("--key: CANopen has no authentication, so a CiA 402 drive cannot check one (docs/cia402.md); "
                     "run without --key, knowing that any node on the bus can drive it")


def cia402_refusal(args: argparse.Namespace, parser: argparse.ArgumentParser, allowed: tuple[str, ...]) -> str | None:
    """Why a --profile cia402 process refuses its command line, in one line, or None: an
    option it does not implement (`allowed` holds those it does, by dest), --key (CANopen has
    no authentication), or a robot number whose drives would not be nodes 1..127."""
    option = option_given_beyond(args, parser, (*allowed, "profile"))
    if option == "--key":
        return NO_KEY_IN_CANOPEN
    if option:
        return f"{option} is not implemented with --profile cia402"
    last = args.node + getattr(args, "robots", 1) - 1
    if args.node < 1 or last > CIA402_MAX_ROBOT:
        return (f"--node {args.node}: robot K's drives are nodes 2K-1 and 2K, so K is 1..{CIA402_MAX_ROBOT} with "
                f"--profile cia402" + (f" (--robots {args.robots} goes to {last})" if last != args.node else ""))
    return None
