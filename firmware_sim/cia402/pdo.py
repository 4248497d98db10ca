"""The drive side of CiA 301's PDOs, read from the node's own object dictionary: what
python-canopen's LocalNode does not do (its RPDOs do not write its objects, its TPDOs are
not sent on SYNC, and a mapping written over SDO is not followed).

A PDO's communication parameter (0x1400+k receive, 0x1800+k transmit) gives its COB-ID
(bit 31 set: not valid), its transmission type (1..240: every n-th SYNC; 254, 255: on
event) and its event timer; its mapping parameter (0x1600+k, 0x1A00+k) lists the objects
it carries, each as index << 16 | subindex << 8 | bits. Every use reads them again, so a
master's remapping takes effect at once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

RPDO_COMMUNICATION, RPDO_MAPPING = 0x1400, 0x1600
TPDO_COMMUNICATION, TPDO_MAPPING = 0x1800, 0x1A00
COB_ID_INVALID = 0x8000_0000
PDO_BYTES = 8
# SDO abort codes (CiA 301) this side answers with
ABORT_NOT_MAPPABLE = 0x0604_0041     # the object cannot be mapped to the PDO
ABORT_PDO_TOO_LONG = 0x0604_0042     # the number and length of the objects would exceed the PDO


@dataclass(frozen=True)
class Pdo:
    """One PDO as its parameters stand now."""

    number: int                                 # 1-based
    cob_id: int
    valid: bool
    transmission_type: int
    event_timer_ms: int
    entries: tuple[tuple[int, int, int], ...]   # (index, subindex, bits)

    @property
    def on_sync(self) -> bool:
        """Sent on SYNC (transmission types 1..240)."""
        return 1 <= self.transmission_type <= 240


def entry_of(word: int) -> tuple[int, int, int]:
    """(index, subindex, bits) of a mapping entry."""
    return word >> 16, (word >> 8) & 0xFF, word & 0xFF


def read_pdo(read: Callable[[int, int], int], communication: int, mapping: int, number: int) -> Pdo:
    """PDO `number` from `read(index, subindex)`."""
    comm, mapped = communication + number - 1, mapping + number - 1
    cob_id = read(comm, 1)
    count = read(mapped, 0)
    entries = tuple(entry_of(read(mapped, k)) for k in range(1, count + 1))
    return Pdo(number=number, cob_id=cob_id & 0x7FF, valid=not cob_id & COB_ID_INVALID,
               transmission_type=read(comm, 2), event_timer_ms=read(comm, 5), entries=entries)


def check_mapping(entries: list[tuple[int, int, int]], mappable: Callable[[int, int], int | None]) -> int | None:
    """The SDO abort code for a mapping the drive refuses, or None. `mappable(index,
    subindex)` is the object's length in bits if it may be mapped, else None."""
    bits = 0
    for index, subindex, length in entries:
        if mappable(index, subindex) != length:
            return ABORT_NOT_MAPPABLE
        bits += length
    return ABORT_PDO_TOO_LONG if bits > 8 * PDO_BYTES else None


def unpack(pdo: Pdo, data: bytes) -> list[tuple[int, int, bytes]]:
    """The (index, subindex, raw bytes) a received PDO carries; a frame shorter than its
    mapping is a ValueError (CiA 301 EMCY 0x8210)."""
    values, offset = [], 0
    for index, subindex, bits in pdo.entries:
        size = bits // 8
        if offset + size > len(data):
            raise ValueError(f"RPDO {pdo.number}: {len(data)} bytes, its mapping needs {offset + size}")
        values.append((index, subindex, bytes(data[offset:offset + size])))
        offset += size
    return values


def pack(pdo: Pdo, raw: Callable[[int, int], bytes]) -> bytes:
    """The data of a transmitted PDO, each mapped object's raw bytes in order."""
    return b"".join(raw(index, subindex) for index, subindex, _ in pdo.entries)
