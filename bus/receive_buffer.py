"""The kernel's receive queue of a SocketCAN socket: sized for a reader that stalls, and
its overflows counted.

A CAN raw socket holds the frames that its reader has not read yet, up to its receive
buffer (net.core.rmem_default, about 200 KiB: a few hundred frames). A reader that falls
further behind than that loses frames in the kernel, before any check of ours sees them:
on a real rig that is a CAN controller's receive-FIFO overrun. The kernel counts them per
socket (what candump -d reports); SO_MEMINFO reads that count without touching the
frames' own reads.
"""

from __future__ import annotations

import socket
import struct

import can

# ~1300-4000 frames, by the kernel's accounting of each (its size in memory, not its 16
# or 72 bytes): some seconds of a node's traffic, enough for a reader that the host stalls
SOCKETCAN_RECEIVE_BUFFER_BYTES = 1 << 20
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux; root may exceed net.core.rmem_max
_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)          # Linux >= 4.6: the socket's memory counters
_SK_MEMINFO_DROPS = 8                                   # index of the drop count among them
_SK_MEMINFO = struct.Struct("9I")


def kernel_socket(bus: can.BusABC) -> socket.socket | None:
    """The SocketCAN socket beneath `bus`, or None for any other interface."""
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # not Linux
        return None
    return bus.socket if isinstance(bus, SocketcanBus) else None


def enlarge_receive_buffer(sock: socket.socket, size: int = SOCKETCAN_RECEIVE_BUFFER_BYTES) -> int:
    """Ask for a receive buffer of `size` bytes (past net.core.rmem_max if we may); returns
    what the kernel granted."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, size)
    except OSError:  # not root: rmem_max caps it
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def kernel_drops(sock: socket.socket) -> int | None:
    """Frames the kernel dropped for this socket because its receive buffer was full
    (None where the kernel cannot say)."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _SK_MEMINFO.size)
    except OSError:
        return None
    if len(raw) < _SK_MEMINFO.size:
        return None
    return _SK_MEMINFO.unpack(raw)[_SK_MEMINFO_DROPS]
