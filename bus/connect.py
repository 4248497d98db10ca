"""Opening a bus the python-can way, and the loopback fallback bus.

`open_bus` takes --interface/--channel when given; otherwise python-can's own
configuration applies (CAN_INTERFACE / CAN_CHANNEL, then the config file). Failures are
one-line `BusError`s.

The fallback, for kernels without CAN: a python-can-remote server (bus/wire_server.py) on
127.0.0.1 only, and every process opens python-can's interface `remote` with channel
HOST:PORT. Nothing leaves the host and nothing multicasts.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
from rhc_hil.bus.lifetime import child_environment
from rhc_hil.bus.receive_buffer import enlarge_receive_buffer, kernel_drops, kernel_socket

FALLBACK_HOST = "127.0.0.1"
FALLBACK_PORT = 54701
RECONNECT_RETRY_S = 0.5  # how long a ReconnectingBus waits between tries to reopen a bus that went away


class BusError(RuntimeError):
    """The bus cannot be opened or has gone; the message is one line."""


def vcan_exists(channel: str = "vcan0") -> bool:
    """True if the kernel has a network interface of that name (SocketCAN)."""
    return Path("/sys/class/net", channel).exists()


def resolve_bus(interface: str | None = None, channel: str | None = None, fd: bool = False) -> tuple[str, str | None]:
    """The (interface, channel) a bus would open on (python-can's configuration fills what is
    not given), checked as far as can be without opening it: a SocketCAN channel that does
    not exist, or carries classic frames only for CAN FD, is a BusError now."""
    config = {}
    if interface:
        config["interface"] = interface
    if channel:
        config["channel"] = channel
    try:
        resolved = can.util.load_config(config=config)
    except can.CanInterfaceNotImplementedError as exc:
        raise BusError(f"CAN interface not available: {exc}") from None
    except Exception as exc:
        raise BusError(f"bad CAN configuration: {exc}") from None
    iface, chan = resolved.get("interface"), resolved.get("channel")
    if iface is None:
        raise BusError("no CAN interface given: use --interface/--channel, CAN_INTERFACE/CAN_CHANNEL "
                       "or a python-can config file")
    if iface == "socketcan" and chan and not vcan_exists(str(chan)):
        raise BusError(f"{chan} does not exist: run bus/vcan-up.sh {chan}")
    if iface == "socketcan" and chan and fd:
        mtu = Path(f"/sys/class/net/{chan}/mtu")
        if mtu.exists() and int(mtu.read_text()) < 72:
            raise BusError(f"{chan} carries classic frames only (mtu {int(mtu.read_text())}); CAN FD needs mtu 72: "
                           f"run bus/vcan-up.sh {chan} --fd")
    return iface, chan


def named_bus_can_be_there(args, program: str) -> bool:
    """For a bus named by --interface: whether it can be there (resolve_bus); if not, print
    one line for `program` and say False. A process checks this before it starts anything
    (a Zenoh session, the solver), so that it ends at once, in one line."""
    try:
        if args.interface:
            resolve_bus(args.interface, args.channel, args.fd)
        return True
    except BusError as exc:
        print(f"rhc-hil {program}: error: {exc}", flush=True)
        return False


def open_bus(interface: str | None = None, channel: str | None = None, **kwargs) -> can.BusABC:
    """Open a python-can bus; interface/channel default to python-can's configuration."""
    iface, chan = resolve_bus(interface, channel, bool(kwargs.get("fd")))
    try:
        return can.Bus(interface=iface, channel=chan, **kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        hint = " (is the fallback bus server running? rhc-hil bus-server)" if iface == "remote" else ""
        raise BusError(f"cannot open CAN bus {iface}:{chan}: {first_line}{hint}") from None


def port_open(host: str, port: int, timeout: float = 0.2) -> bool:
    """True if something accepts TCP connections at host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def start_fallback_server(port: int = FALLBACK_PORT, host: str = FALLBACK_HOST, wait_s: float = 10.0,
                          bitrate: int | None = None, data_bitrate: int | None = None, tx_queue: int | None = None,
                          report: str | None = None, netns: str | None = None) -> subprocess.Popen:
    """Start the fallback bus server (bus/wire_server.py) on host:port; wait until it listens.

    Without `bitrate` every frame reaches the other clients at once, at any load. With it, a
    bit-timed bus (bus/arbiter.py): each frame its exact time at
    `bitrate` (`data_bitrate` for FD data phases), lowest id first, each client a node
    with a `tx_queue`-frame transmit queue; `report` names the JSON file of its load and
    queueing delays. `netns` runs it inside that network namespace (bus/netns-up.sh), on
    `host`, an address of the namespace's own; otherwise it listens on loopback only."""
    if netns is None and not host.startswith("127.") and host != "::1":
        raise BusError(f"the fallback bus listens on loopback only, not {host}")
    argv = ["-m", "rhc_hil.bus.wire_server", "--host", host, "--port", str(port)]
    for flag, value in (("--bitrate", bitrate), ("--data-bitrate", data_bitrate), ("--tx-queue", tx_queue),
                        ("--report", report)):
        if value is not None:
            argv += [flag, str(value)]
    proc = subprocess.Popen([*netns_prefix(netns), sys.executable, *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=child_environment({**os.environ, "PYTHONUNBUFFERED": "1"}))
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise BusError(f"fallback bus server exited with code {proc.returncode} (port {port} in use?)")
        if (port_open(host, port) if netns is None else listening_in(netns, host, port)):
            return proc
        time.sleep(0.05)
    proc.kill()
    raise BusError(f"fallback bus server did not listen on {host}:{port} within {wait_s:.0f} s")


def netns_prefix(netns: str | None) -> list[str]:
    """The command prefix that runs a program inside network namespace `netns` (none: here)."""
    return ["ip", "netns", "exec", netns] if netns else []


def namespaces() -> set[str]:
    """The network namespaces that `ip netns` knows."""
    try:
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10).stdout
    except OSError:
        return set()
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def namespace_address(netns: str) -> str:
    """The first IPv4 address of `netns` that is not loopback (its veth end)."""
    out = subprocess.run(["ip", "-n", netns, "-4", "-o", "addr", "show"], capture_output=True, text=True,
                         timeout=10).stdout
    for line in out.splitlines():
        address = line.split()[3].split("/")[0]
        if not address.startswith("127."):
            return address
    raise BusError(f"network namespace {netns} has no address but loopback: run bus/netns-up.sh")


def listening_in(netns: str, host: str, port: int) -> bool:
    """Whether a TCP socket listens on host:port inside `netns`."""
    out = subprocess.run([*netns_prefix(netns), "ss", "-Hltn"], capture_output=True, text=True, timeout=10).stdout
    return any(line.split()[3] == f"{host}:{port}" for line in out.splitlines() if len(line.split()) > 3)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as sock:
        sock.bind((FALLBACK_HOST, 0))
        return sock.getsockname()[1]


def start_receiver(stop_event, rx_loop) -> threading.Thread:
    """Make SIGTERM and SIGINT set stop_event, and run rx_loop on a daemon thread."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop_event.set())
    thread = threading.Thread(target=rx_loop, daemon=True)
    thread.start()
    return thread


def open_bus_or_report(args, program: str, can_filters=None, fd: bool = False) -> ReconnectingBus | None:
    """A ReconnectingBus from --interface/--channel; on failure print one line for `program`, return None."""
    try:
        return ReconnectingBus(args.interface, args.channel, can_filters=can_filters, fd=fd)
    except BusError as exc:
        print(f"rhc-hil {program}: error: {exc}", flush=True)
        return None


class ReconnectingBus(can.BusABC):
    """A python-can bus that reopens itself when the bus goes away and comes back (the
    fallback server restarted, vcan taken down and up). While it is down, recv returns None
    and send raises can.CanError, so callers count and carry on.

    It is a real `can.BusABC`: python-can's Notifier, listeners, loggers and `can_filters`
    work on it. Filters are handed to the bus beneath when it opens (SocketCAN applies them
    in the kernel; python-can-remote hands them to the server, which drops the other
    frames before they cross the socket), and again after every reconnection; recv checks
    them too, since not every interface beneath applies them."""

    def __init__(self, interface: str | None, channel: str | None, retry_s: float = RECONNECT_RETRY_S,
                 can_filters=None, fd: bool = False, **kwargs) -> None:
        self.interface, self._channel, self.retry_s = interface, channel, retry_s
        self.fd = fd
        self._lock = threading.Lock()
        self._inner_filters = can_filters
        self._dropped_before = 0  # kernel drops on the sockets already closed
        self._socketcan = False
        self._bus: can.BusABC | None = self._open()
        self._next_try = 0.0
        self.reconnects = 0
        self.outages = 0
        self.channel_info = f"reconnecting {interface or 'configured'}:{channel or ''}"
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _open(self) -> can.BusABC:
        kwargs = {"can_filters": self._inner_filters} if self._inner_filters else {}
        if self.fd:
            kwargs["fd"] = True  # SocketCAN: take and send FD frames (the interface needs mtu 72)
        bus = open_bus(self.interface, self._channel, **kwargs)
        sock = kernel_socket(bus)
        if sock is not None:
            enlarge_receive_buffer(sock)
            self._socketcan = True
        return bus

    @property
    def kernel_drops(self) -> int | None:
        """Frames the kernel dropped, its receive queue full, before we read them (SocketCAN
        only; None on other interfaces)."""
        if not self._socketcan:
            return None
        sock = kernel_socket(self._bus) if self._bus is not None else None
        return self._dropped_before + ((kernel_drops(sock) or 0) if sock is not None else 0)

    def _count_drops_of(self, bus: can.BusABC) -> None:
        """Keep the drops of a socket about to close."""
        sock = kernel_socket(bus)
        if sock is not None:
            self._dropped_before += kernel_drops(sock) or 0

    def _apply_filters(self, filters) -> None:
        """Filters go to the bus beneath too, where it can apply them in the kernel."""
        self._inner_filters = filters
        bus = self._bus
        if bus is not None:
            bus.set_filters(filters)

    def _drop(self, bus: can.BusABC) -> None:
        with self._lock:
            if self._bus is bus:
                self._bus = None
                self.outages += 1
                self._count_drops_of(bus)
                self._next_try = time.monotonic() + self.retry_s
        try:
            bus.shutdown()
        except Exception:  # the connection is already gone
            pass

    def _reopen(self) -> can.BusABC | None:
        with self._lock:
            if self._bus is not None or time.monotonic() < self._next_try:
                return self._bus
            try:
                bus = self._open()
                bus.set_filters(self._inner_filters)
                self._bus = bus
                self.reconnects += 1
            except BusError:
                self._next_try = time.monotonic() + self.retry_s
            return self._bus

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """A frame from the bus beneath (to be checked against the filters), or None while it is down."""
        bus = self._bus or self._reopen()
        if bus is None:
            time.sleep(min(timeout, self.retry_s) if timeout is not None else self.retry_s)
            return None, True
        try:
            return bus.recv(timeout=timeout), False
        except Exception:  # python-can and its plugins raise CanError, OSError or their own types
            self._drop(bus)
            return None, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send, or raise can.CanError while the bus is down. The frame is stamped with the
        moment it was handed over (wall clock, as python-can stamps): the bit-timed bus server
        queues it at that moment, as a CAN controller takes a transmit request, however late
        the server itself gets to read it."""
        bus = self._bus or self._reopen()
        if bus is None:
            raise can.CanError("bus is down")
        msg.timestamp = time.time()
        try:
            bus.send(msg, timeout=timeout)
        except Exception as exc:
            self._drop(bus)
            raise can.CanError(f"bus lost: {exc}") from None

    def shutdown(self) -> None:
        """Close the bus beneath if it is open."""
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is not None:
            self._count_drops_of(bus)
            try:
                bus.shutdown()
            except (OSError, can.CanError):
                pass  # the bus went first (a server that stopped): nothing is left to close
        super().shutdown()
