"""A CAN frame's exact length on the wire, bit by bit (ISO 11898-1), classic and FD.

Pure: a frame comes in, its bit count goes out. Stuff bits are counted on the frame's own
bits, so the classic CRC-15 is computed for real; an FD frame's length does not depend on
its CRC (its CRC field has fixed stuff bits), only on its header and data.

Every count here includes the 3-bit interframe space, so that back-to-back frames add up
to the bus's busy time. Check values (11-bit ids unless noted): id 0, DLC 0: 53 bits;
id 0, 8 x 0x00: 127; 0x7FF, 8 x 0xFF: 126; 0x123, 8 x 0x55: 112; 29-bit 0x12345678,
8 x 0x00: 145.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import can

TRAILER_BITS = 13   # CRC delimiter, ACK slot, ACK delimiter, EOF 7, interframe space 3
FD_DLC_BYTES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
CRC15_POLY = 0x4599
STUFF_RUN = 5       # after this many equal bits, one opposite bit


@dataclass(frozen=True)
class FrameBits:
    """A frame's bits on the wire: those at the nominal (arbitration) rate and those at the
    data rate (an FD frame with BRS; 0 otherwise), stuff bits and interframe space included."""

    nominal: int
    data: int = 0

    @property
    def total(self) -> int:
        return self.nominal + self.data

    def seconds(self, bitrate: float, data_bitrate: float | None = None) -> float:
        """Time on the wire at `bitrate` (and `data_bitrate` for the data phase)."""
        return self.nominal / bitrate + (self.data / (data_bitrate or bitrate) if self.data else 0.0)


def _bits(value: int, width: int) -> str:
    return format(value, f"0{width}b") if width else ""


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = (crc << 1) ^ CRC15_POLY if crc & 0x4000 else crc << 1
        table.append(crc & 0x7FFF)
    return tuple(table)


_CRC15 = _crc15_table()
_LONG_RUNS = re.compile(f"0{{{STUFF_RUN - 1},}}|1{{{STUFF_RUN - 1},}}")


def crc15(bits: str) -> int:
    """Classic CAN's CRC-15 (polynomial 0x4599, initial 0) over unstuffed bits ("0"/"1").
    With an initial value of 0 leading zeros change nothing, so the bits are padded at the
    front to whole bytes and run through a byte table."""
    padded = int(bits, 2).to_bytes((len(bits) + 7) // 8, "big") if bits else b""
    crc = 0
    for byte in padded:
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15[((crc >> 7) ^ byte) & 0xFF]
    return crc


def stuff_bit_positions(bits: str) -> list[int]:
    """Indices into `bits` after which the transmitter inserts a stuff bit: after every run of
    STUFF_RUN equal bits, the stuff bit (opposite) starting the next run.

    Worked per run of equal bits. A stuff bit that ends a run is the first bit of the next
    run, so a run takes one stuff bit per STUFF_RUN of its length plus that carried bit;
    runs shorter than STUFF_RUN - 1 can take none and carry none, and are skipped."""
    positions: list[int] = []
    carried_to = -1  # where the run that a carried stuff bit belongs to begins
    for run in _LONG_RUNS.finditer(bits):
        begin, end = run.span()
        carry = 1 if begin == carried_to else 0
        count = (end - begin + carry) // STUFF_RUN
        first = begin + STUFF_RUN - carry - 1
        positions.extend(range(first, first + STUFF_RUN * count, STUFF_RUN))
        if count and (end - begin + carry) % STUFF_RUN == 0:
            carried_to = end
    return positions


def dlc_of(length: int, fd: bool) -> int:
    """The DLC code for a payload of `length` bytes (FD lengths above 8 are padded up)."""
    if length <= 8:
        return length
    if not fd:
        raise ValueError(f"a classic CAN frame carries at most 8 bytes, not {length}")
    for code, size in enumerate(FD_DLC_BYTES):
        if size >= length:
            return code
    raise ValueError(f"a CAN FD frame carries at most 64 bytes, not {length}")


def _header(msg: can.Message, fd: bool) -> str:
    """SOF through DLC."""
    ident = msg.arbitration_id
    remote = "0" if fd or not msg.is_remote_frame else "1"  # FD has no remote frames: RRS is dominant
    if msg.is_extended_id:
        bits = "0" + _bits(ident >> 18, 11) + "11" + _bits(ident & 0x3FFFF, 18) + remote
        bits += "10" if fd else "00"          # FDF, res / r1, r0
    else:
        bits = "0" + _bits(ident, 11) + remote + "0"
        bits += "10" if fd else "0"           # FDF, res / r0
    if fd:
        bits += ("1" if msg.bitrate_switch else "0") + ("1" if msg.error_state_indicator else "0")
    dlc = msg.dlc if not fd and msg.is_remote_frame else dlc_of(len(msg.data), fd)
    return bits + _bits(dlc, 4)


def _payload(msg: can.Message, fd: bool) -> str:
    if msg.is_remote_frame and not fd:
        return ""
    size = FD_DLC_BYTES[dlc_of(len(msg.data), fd)]
    return _bits(int.from_bytes(bytes(msg.data), "big") << 8 * (size - len(msg.data)), 8 * size)


def frame_bits(msg: can.Message) -> FrameBits:
    """The exact number of bits `msg` occupies on the wire, interframe space included."""
    if not msg.is_fd:
        unstuffed = _header(msg, False) + _payload(msg, False)
        unstuffed += _bits(crc15(unstuffed), 15)
        return FrameBits(len(unstuffed) + len(stuff_bit_positions(unstuffed)) + TRAILER_BITS)
    header = _header(msg, True)
    payload = _payload(msg, True)
    dynamic = header + payload
    stuffed_at = stuff_bit_positions(dynamic)
    # A stuff bit due after the last data bit is not sent: the fixed stuff bit that opens the
    # stuff count is opposite to that bit anyway.
    if stuffed_at and stuffed_at[-1] == len(dynamic) - 1:
        stuffed_at.pop()
    crc_width = 17 if len(payload) <= 16 * 8 else 21
    # stuff count (3 Gray-coded bits and parity), the CRC, and a fixed stuff bit before the
    # stuff count and after every 4 bits from there on
    crc_field = 4 + crc_width + (4 + crc_width + 3) // 4
    brs_end = len(header) - 5  # SOF .. BRS: ESI and the DLC are sent at the data rate with BRS
    stuffed_before_switch = sum(1 for i in stuffed_at if i < brs_end)
    nominal_head = brs_end + stuffed_before_switch
    rest = len(dynamic) - brs_end + len(stuffed_at) - stuffed_before_switch + crc_field
    # the CRC delimiter is where the data phase ends; the ACK, EOF and interframe space are nominal
    if msg.bitrate_switch:
        return FrameBits(nominal_head + TRAILER_BITS - 1, rest + 1)
    return FrameBits(nominal_head + rest + TRAILER_BITS)
