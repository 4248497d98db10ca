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


def crc15(bits: str) -> int:
    """Classic CAN's CRC-15 (polynomial 0x4599, initial 0) over unstuffed bits ("0"/"1").
    With an initial value of 0 leading zeros change nothing, so the bits are padded at the
    front to whole bytes and run through a byte table."""
    padded = int(bits, 2).to_bytes((len(bits) + 7) // 8, "big") if bits else b""
    crc = 0
    for byte in padded:
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15[((crc >> 7) ^ byte) & 0xFF]
    return crc


def _stuff_step(state: int, bit: str) -> tuple[int, bool]:
    """One bit through the stuffing rule. A state is 0 (nothing sent yet) or the run so far:
    1..4 zeros, or 5..8 for 1..4 ones. Returns the new state and whether a stuff bit follows
    this bit (the stuff bit, opposite, then starts a run of one)."""
    zero = bit == "0"
    run = (state if 1 <= state <= 4 else 0) if zero else (state - 4 if state >= 5 else 0)
    run += 1
    if run == STUFF_RUN:
        return (5 if zero else 1), True
    return (run if zero else run + 4), False


def _stuff_tables() -> list[dict[str, tuple[int, int, bool]]]:
    """Per state, every chunk of 1..8 bits: (stuff bits in it, the state after it, whether a
    stuff bit follows its last bit)."""
    tables = []
    for state in range(9):
        table = {}
        for width in range(1, 9):
            for value in range(1 << width):
                chunk = format(value, f"0{width}b")
                current, count, last = state, 0, False
                for bit in chunk:
                    current, last = _stuff_step(current, bit)
                    count += last
                table[chunk] = (count, current, last)
        tables.append(table)
    return tables


_STUFF = _stuff_tables()


def stuff_bits(bits: str, state: int = 0) -> tuple[int, int, bool]:
    """How many stuff bits the transmitter inserts into `bits` ("0"/"1"): after every run of
    STUFF_RUN equal bits, one opposite bit, which starts the next run. Returns (count, the
    state to carry into the bits that follow, whether a stuff bit follows the last bit).
    Worked 8 bits at a time through precomputed tables."""
    count, last = 0, False
    for start in range(0, len(bits), 8):
        added, state, last = _STUFF[state][bits[start:start + 8]]
        count += added
    return count, state, last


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
        return FrameBits(len(unstuffed) + stuff_bits(unstuffed)[0] + TRAILER_BITS)
    header = _header(msg, True)
    payload = _payload(msg, True)
    brs_end = len(header) - 5  # SOF .. BRS: ESI and the DLC are sent at the data rate with BRS
    before_switch, state, _ = stuff_bits(header[:brs_end])
    after_switch, _, last = stuff_bits(header[brs_end:] + payload, state)
    # A stuff bit due after the last data bit is not sent: the fixed stuff bit that opens the
    # stuff count is opposite to that bit anyway.
    after_switch -= last
    crc_width = 17 if len(payload) <= 16 * 8 else 21
    # stuff count (3 Gray-coded bits and parity), the CRC, and a fixed stuff bit before the
    # stuff count and after every 4 bits from there on
    crc_field = 4 + crc_width + (4 + crc_width + 3) // 4
    nominal_head = brs_end + before_switch
    rest = len(header) - brs_end + len(payload) + after_switch + crc_field
    # the CRC delimiter is where the data phase ends; the ACK, EOF and interframe space are nominal
    if msg.bitrate_switch:
        return FrameBits(nominal_head + TRAILER_BITS - 1, rest + 1)
    return FrameBits(nominal_head + rest + TRAILER_BITS)
