"""The receive-queue helpers on this kernel's real sockets. A CAN raw socket keeps its
queue and its drop count the way every socket does, so a UDP socket on loopback shows
the same counters here, where AF_CAN is missing; tests/test_vcan.py reads them on vcan0."""

from __future__ import annotations

import socket
from pathlib import Path

import can
from rhc_hil.bus.receive_buffer import (
    SOCKETCAN_RECEIVE_BUFFER_BYTES,
    enlarge_receive_buffer,
    kernel_drops,
    kernel_socket,
)


def _udp_pair() -> tuple[socket.socket, socket.socket]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    return rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM)


def test_what_a_full_queue_dropped_is_counted_and_adds_up_with_what_was_read():
    rx, tx = _udp_pair()
    with rx, tx:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)  # the kernel's floor: a few datagrams
        assert kernel_drops(rx) == 0
        sent = 300
        for _ in range(sent):
            tx.sendto(bytes(16), rx.getsockname())
        rx.setblocking(False)
        read = 0
        try:
            while True:
                rx.recv(64)
                read += 1
        except BlockingIOError:
            pass
        drops = kernel_drops(rx)
        assert read > 0 and drops > 0
        assert read + drops == sent  # loopback loses nothing else


def test_the_buffer_grows_to_what_was_asked_or_to_the_kernels_cap():
    rx, tx = _udp_pair()
    with rx, tx:
        granted = enlarge_receive_buffer(rx)
        cap = int(Path("/proc/sys/net/core/rmem_max").read_text())
        # root may pass the cap (SO_RCVBUFFORCE); the kernel books twice what is asked
        assert granted >= min(SOCKETCAN_RECEIVE_BUFFER_BYTES, cap)


def test_only_a_socketcan_bus_has_a_kernel_socket():
    bus = can.Bus(interface="virtual", channel="receive-buffer-test")
    try:
        assert kernel_socket(bus) is None
    finally:
        bus.shutdown()
