"""Authenticated frames in the manner of AUTOSAR SecOC: a truncated freshness value and a
truncated AES-128-CMAC for every secured frame. Pure logic: keys, freshness values and
time come in as arguments; loading keys and persisting freshness is bus/keys.py's job.

The layout lives in bus/rhc.dbc:
- A message with the DBC attribute Secured = 1 goes out as its authentic frame, unchanged
  (E2E header and all), followed by an authenticator frame of its sender's role
  (AuthController, AuthFirmware, AuthOperator): Msg = the authentic frame's cmd, Link = its
  E2E counter, Fv = the low FV_BITS of its freshness value, Mac = the top MAC_BITS of
  AES-128-CMAC(stream key, data id (2 bytes) | payload (8 bytes) | full freshness value (8 bytes)),
  all big-endian. The data id is the authentic frame's 11-bit id, so the node is in it.
- A stream is one message from one sender role, with its own key derived from the master
  key (KBKDF in counter mode with CMAC, NIST SP 800-108; the context names the stream).
- A freshness value is epoch << COUNT_BITS | count. The epoch is the sender's start number
  (persisted, one more on every start), the count runs from 0 in each epoch: no value
  repeats under one key. FvSync carries a stream's full value; it goes out before the
  stream's first frame of an epoch and then every SYNC_PERIOD_S.
- The receiver rebuilds a value from its stored one and the Fv bits: up to FORWARD_WINDOW
  ahead is new (the frames between were lost), up to LATE_WINDOW behind and not seen
  before is late (reordered), anything else needs an FvSync. The stored value moves only
  after a MAC verifies.
"""

from __future__ import annotations

import hmac
from collections import Counter, deque
from dataclasses import dataclass, field

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.kdf.kbkdf import KBKDFCMAC, CounterLocation, Mode

KEY_BYTES = 16
FV_BITS = 8                 # freshness bits on the wire
COUNT_BITS = 40             # the per-epoch count in a full freshness value
EPOCH_BITS = 15             # FvSync.Epoch
MAC_BITS = 44               # Auth*.Mac
FORWARD_WINDOW = 240        # a value up to this far ahead of the stored one is taken as new
LATE_WINDOW = 16            # up to this far behind, and not seen before, as late
SYNC_PERIOD_S = 1.0         # each stream's FvSync, after the one before its first frame
STALE_AFTER_S = 2.5         # a stream with nothing verified this long needs a sync again
PENDING_S = 0.2             # an authentic frame waits this long for its authenticator (and back)
# only a frame and an authenticator this close in time are paired: well within the 150 ms in
# which a 100 Hz stream's E2E counter (the link) comes round again, so an old authenticator
# never meets a newer frame with the same link (and, for a robot standing still, the same payload)
PAIR_WINDOW_S = 0.1
# a reader may read a frame up to this long after it reached the bus: pairing and expiry
# go by when each frame arrived (its receive timestamp), so that a reader stalled between a
# frame and its authenticator, both waiting in its socket, still pairs them (a drive under
# attack in a starved emulated VM has read frames 4.2 s after they came)
READ_LAG_MAX_S = 10.0
PENDING_KEPT = 8            # per message (frames) and per stream (authenticators)
# every waiting partner with the link is tried, newest first: a rogue that copies the
# genuine link between a frame and its authenticator must send more than PENDING_KEPT
# frames to push the genuine one out; the MAC rate limit below bounds the work
TRIES_PER_ARRIVAL = PENDING_KEPT
RATE_PER_S = 20000.0        # MACs computed per second at most (a token bucket): ~7 % of a core
RATE_BURST = 2000.0
INTRUSION_FAILURES = 8      # authentication failures within INTRUSION_WINDOW_S make an intrusion
INTRUSION_WINDOW_S = 1.0

ROLES = ("Controller", "Firmware", "Operator")
AUTH_MESSAGE = {role: f"Auth{role}" for role in ROLES}
ROLE_OF_AUTH = {name: role for role, name in AUTH_MESSAGE.items()}
_FV_MASK = (1 << FV_BITS) - 1
_COUNT_MASK = (1 << COUNT_BITS) - 1


class SecOCError(ValueError):
    """A master key that cannot be used."""


def derive_key(master: bytes, role: str, message: str) -> bytes:
    """The key of one stream (a message from one sender role), from the master key."""
    if len(master) != KEY_BYTES:
        raise SecOCError(f"a master key is {KEY_BYTES} bytes, got {len(master)}")
    kdf = KBKDFCMAC(algorithm=algorithms.AES, mode=Mode.CounterMode, length=KEY_BYTES, rlen=4, llen=4,
                    location=CounterLocation.BeforeFixed, label=b"rhc-hil SecOC stream key",
                    context=f"{role}/{message}".encode(), fixed=None)
    return kdf.derive(master)


def key_id(master: bytes) -> str:
    """A name for the master key that reveals nothing of it: 16 hex digits of a derived key."""
    return derive_key(master, "key-id", "key-id")[:8].hex()


def mac_of(cipher: algorithms.AES, data_id: int, payload: bytes, fv: int) -> int:
    """The truncated MAC: the top MAC_BITS of AES-128-CMAC(data id | payload | full FV)."""
    c = cmac.CMAC(cipher)
    c.update(data_id.to_bytes(2, "big") + bytes(payload) + fv.to_bytes(8, "big"))
    return int.from_bytes(c.finalize()[:8], "big") >> (64 - MAC_BITS)


def macs_equal(a: int, b: int) -> bool:
    """Constant-time comparison of two truncated MACs."""
    n = (MAC_BITS + 7) // 8
    return hmac.compare_digest(a.to_bytes(n, "big"), b.to_bytes(n, "big"))


def full_fv(epoch: int, count: int) -> int:
    """A full freshness value."""
    return epoch << COUNT_BITS | count


class Authenticator:
    """The sending side of one role: freshness values per stream and the MACs.

    `epoch` must be new for this key (see bus/keys.FreshnessStore.next_epoch)."""

    def __init__(self, master: bytes, role: str, epoch: int) -> None:
        if not 0 <= epoch < 1 << EPOCH_BITS:
            raise SecOCError(f"the freshness epochs of this key are used up ({epoch}): make a new key")
        self.master, self.role, self.epoch = master, role, epoch
        self._ciphers: dict[str, algorithms.AES] = {}
        self._counts: dict[str, int] = {}
        self._sync_due: dict[str, float] = {}
        self.tags_sent = 0
        self.syncs_sent = 0

    def cipher(self, message: str) -> algorithms.AES:
        """The AES key object of this role's stream `message`."""
        cipher = self._ciphers.get(message)
        if cipher is None:
            cipher = self._ciphers[message] = algorithms.AES(derive_key(self.master, self.role, message))
        return cipher

    def sync_due(self, message: str, now: float) -> bool:
        """Whether an FvSync of `message` goes out before its next frame (and if so, book it)."""
        due = self._sync_due.get(message)
        if due is not None and now < due:
            return False
        self._sync_due[message] = now + SYNC_PERIOD_S
        return True

    def next_fv(self, message: str) -> int:
        """The freshness value of the next frame of `message` (each is used once)."""
        count = self._counts.get(message, 0)
        if count > _COUNT_MASK:
            raise SecOCError("a stream's freshness count ran out: restart the sender")
        self._counts[message] = count + 1
        return full_fv(self.epoch, count)

    def tag_signals(self, message: str, cmd: int, data_id: int, payload: bytes, counter: int,
                    fv: int) -> dict[str, int]:
        """The authenticator frame's signals for a frame of `message` (cmd, id, payload, E2E
        counter) sent with freshness value `fv`; `message` names the stream (FvSync is sent
        under the key of the stream it syncs)."""
        self.tags_sent += 1
        return {"Msg": cmd, "Link": counter, "Reserved": 0, "Fv": fv & _FV_MASK,
                "Mac": mac_of(self.cipher(message), data_id, payload, fv)}

    def sync_signals(self, target_cmd: int, fv: int) -> dict[str, int]:
        """An FvSync's payload signals: the full value `fv` of the stream `target_cmd`."""
        self.syncs_sent += 1
        return {"Msg": target_cmd, "Epoch": fv >> COUNT_BITS, "FvHigh": (fv & _COUNT_MASK) >> FV_BITS}


@dataclass
class _Stream:
    """What a receiver knows of one stream's freshness."""

    fv: int | None = None       # the newest value verified (or the persisted floor)
    floor_only: bool = False    # fv is a persisted floor: only an FvSync beyond it re-syncs
    seen: set = field(default_factory=set)  # values verified within LATE_WINDOW of fv
    verified_at: float | None = None


def _in_sync(stream: _Stream, now: float) -> bool:
    """Whether a value of `stream` verified within STALE_AFTER_S."""
    return stream.verified_at is not None and now - stream.verified_at < STALE_AFTER_S


@dataclass
class _Frame:
    """An authentic frame waiting for its authenticator."""

    name: str
    cmd: int
    data_id: int
    payload: bytes
    link: int
    signals: dict
    arrived: float


@dataclass
class _Tag:
    """An authenticator waiting for its frame."""

    role: str
    cmd: int
    link: int
    fv_low: int
    mac: int
    arrived: float
    failed: str | None = None   # "freshness" or "mac": why it did not verify against a frame


@dataclass(frozen=True)
class Released:
    """An authentic frame whose MAC verified: hand it on."""

    name: str
    signals: dict
    lost: int     # frames of its stream skipped since the last verified (lost, or their MAC)
    late: bool    # verified behind a newer frame of its stream


class Verifier:
    """The receiving side: pairs authentic frames with authenticators, rebuilds freshness,
    verifies MACs, and counts every refusal by cause. A refused frame changes nothing but
    the counts: not the stored freshness, not what the receiver acts on.

    `streams` maps a sender role to the secured messages taken from it; `cmds` maps cmd
    to message name. `floors` are persisted freshness values (see FreshnessStore): a value
    at or below its floor is never taken again."""

    def __init__(self, master: bytes, streams: dict[str, frozenset[str]], cmds: dict[int, str],
                 floors: dict[str, int] | None = None) -> None:
        self.master = master
        self.streams = streams
        self.cmds = cmds
        self._ciphers: dict[tuple[str, str], algorithms.AES] = {}
        self._state: dict[tuple[str, str], _Stream] = {}
        for key, value in (floors or {}).items():
            role, _, message = key.partition("/")
            if message in streams.get(role, ()):
                self._state[role, message] = _Stream(fv=int(value), floor_only=True)
        self._frames: dict[str, deque[_Frame]] = {}
        self._tags: dict[tuple[str, str], deque[_Tag]] = {}
        self.refused = Counter()        # mac, freshness, rate, unauthenticated, format
        self.verified = Counter()       # per message
        self.synced = Counter()         # FvSyncs taken, per stream
        self.unpaired_tags = 0          # authenticators whose frame never came (lost, or an attacker's)
        self.lost = 0
        self.late = 0
        self.dirty = False              # a stored value moved since floors() was last read
        self._tokens = RATE_BURST
        self._tokens_at: float | None = None
        self._failures: deque[float] = deque()
        self.intrusion_at: float | None = None
        self.failures_total = 0

    # ----- in ----------------------------------------------------------------
    def on_frame(self, name: str, cmd: int, data_id: int, payload: bytes, signals: dict,
                 now: float) -> Released | None:
        """An authentic frame of a secured message, already past its id, length, CRC and
        range checks. Returns it if an authenticator that came first verifies it."""
        frame = _Frame(name, cmd, data_id, bytes(payload), int(signals["Counter"]), signals, now)
        for role, messages in self.streams.items():
            if name not in messages:
                continue
            tags = self._tags.get((role, name))
            if not tags:
                continue
            self._expire_tags(tags, now)
            paired, released = self._pair(tags, frame.link, now, lambda tag: self._try(frame, tag, now))
            if paired:
                return released
        frames = self._frames.setdefault(name, deque())
        self._expire_frames(frames, now)
        frames.append(frame)
        if len(frames) > PENDING_KEPT:
            frames.popleft()
            self.refused["unauthenticated"] += 1
        return None

    def on_tag(self, role: str, signals: dict, now: float) -> Released | None:
        """An authenticator frame from `role`. Returns the frame it verifies, if that came first."""
        cmd, reserved = int(signals["Msg"]), int(signals["Reserved"])
        name = self.cmds.get(cmd)
        if reserved or name is None or name not in self.streams.get(role, ()):
            self.refused["format"] += 1
            return None
        tag = _Tag(role, cmd, int(signals["Link"]), int(signals["Fv"]), int(signals["Mac"]), now)
        frames = self._frames.get(name)
        if frames:
            self._expire_frames(frames, now)
            paired, released = self._pair(frames, tag.link, now, lambda frame: self._try(frame, tag, now))
            if paired:
                return released
        tags = self._tags.setdefault((role, name), deque())
        self._expire_tags(tags, now)
        tags.append(tag)
        if len(tags) > PENDING_KEPT:
            self._drop_tag(tags.popleft(), now)
        return None

    @staticmethod
    def _pair(waiting: deque, link: int, now: float, attempt) -> tuple[bool, Released | None]:
        """Try the newest TRIES_PER_ARRIVAL of `waiting` (frames or authenticators) with this
        E2E link and within PAIR_WINDOW_S; the first that `attempt` does not refuse is taken off
        `waiting`. Returns (paired, what attempt released)."""
        matching = [item for item in reversed(waiting)
                    if item.link == link and now - item.arrived <= PAIR_WINDOW_S][:TRIES_PER_ARRIVAL]
        for item in matching:
            released = attempt(item)
            if released is not False:
                waiting.remove(item)
                return True, released
        return False, None

    # ----- verification ------------------------------------------------------
    def _try(self, frame: _Frame, tag: _Tag, now: float) -> Released | None | bool:
        """Verify one pairing. False: it did not verify (the pair may still be wrong, the
        authenticator is kept); None: verified and consumed (an FvSync); else the frame."""
        if frame.name == "FvSync":
            return self._try_sync(frame, tag, now)
        stream = self._state.get((tag.role, frame.name))
        if stream is None or stream.floor_only or stream.fv is None:
            tag.failed = tag.failed or "freshness"  # not synced yet: nothing to check against
            return False
        primary, late = self._candidate(stream, tag.fv_low)
        # after the one value the low bits can mean: a sender that restarted (its FvSync
        # lost) sends the next epoch from count 0, so its first frames have small counts
        restarted = ((stream.fv >> COUNT_BITS) + 1) << COUNT_BITS | tag.fv_low if tag.fv_low < LATE_WINDOW else None
        candidate = None
        for value in (primary, restarted):
            if value is None:
                continue
            ok = self._verify(tag.role, frame.name, frame, tag, value, now)
            if ok is None:
                return False
            if ok:
                candidate, late = value, late and value == primary
                break
        if candidate is None:
            # A MAC that fails for a new value on a stream in sync is evidence. On a stale
            # stream it may be a sender whose sync has not come yet. For a value behind the
            # newest it may be an old authenticator meeting a newer frame with the same
            # link (the E2E counter repeats every 15 frames). With no value to try, a replay.
            evidence = _in_sync(stream, now) and primary is not None and not late
            tag.failed = "mac" if evidence else tag.failed or "freshness"
            return False
        lost = 0 if late else candidate - stream.fv - 1 if candidate >> COUNT_BITS == stream.fv >> COUNT_BITS else 0
        self._advance(stream, candidate, now)
        self.lost += lost
        self.late += late
        self.verified[frame.name] += 1
        return Released(frame.name, frame.signals, lost, late)

    def _try_sync(self, frame: _Frame, tag: _Tag, now: float) -> None | bool:
        target = self.cmds.get(int(frame.signals["Msg"]))
        if target is None or target == "FvSync" or target not in self.streams.get(tag.role, ()):
            self.refused["format"] += 1
            return False
        fv = int(frame.signals["Epoch"]) << COUNT_BITS | int(frame.signals["FvHigh"]) << FV_BITS | tag.fv_low
        stream = self._state.setdefault((tag.role, target), _Stream())
        if stream.fv is not None and fv <= stream.fv:
            tag.failed = tag.failed or "freshness"  # stale: a replay, or overtaken by its stream's frames
            return False
        ok = self._verify(tag.role, target, frame, tag, fv, now)
        if not ok:
            if ok is not None:
                tag.failed = "mac"  # a sync is checked against its own full value: always evidence
            return False
        self._advance(stream, fv, now)
        stream.floor_only = False
        self.synced[f"{tag.role}/{target}"] += 1
        return None

    def _verify(self, role: str, stream_name: str, frame: _Frame, tag: _Tag, fv: int, now: float) -> bool | None:
        """The MAC check; None if the rate limit refused to compute it."""
        if not self._take_token(now):
            self.refused["rate"] += 1
            return None
        cipher = self._ciphers.get((role, stream_name))
        if cipher is None:
            cipher = self._ciphers[role, stream_name] = algorithms.AES(derive_key(self.master, role, stream_name))
        return macs_equal(mac_of(cipher, frame.data_id, frame.payload, fv), tag.mac)

    @staticmethod
    def _candidate(stream: _Stream, fv_low: int) -> tuple[int | None, bool]:
        """The one full value the low bits can mean: (value, late), or (None, _) if none."""
        delta = (fv_low - stream.fv) & _FV_MASK
        if 1 <= delta <= FORWARD_WINDOW:
            return stream.fv + delta, False
        behind = (1 << FV_BITS) - delta if delta else 0
        candidate = stream.fv - behind
        if behind < LATE_WINDOW and candidate >= 0 and candidate not in stream.seen:
            return candidate, True
        return None, False

    def _advance(self, stream: _Stream, fv: int, now: float) -> None:
        if stream.fv is None or fv > stream.fv:
            stream.fv = fv
            stream.seen = {v for v in stream.seen if v > fv - LATE_WINDOW}
        stream.seen.add(fv)
        stream.verified_at = now
        self.dirty = True

    def _take_token(self, now: float) -> bool:
        if self._tokens_at is not None:
            self._tokens = min(RATE_BURST, self._tokens + (now - self._tokens_at) * RATE_PER_S)
        self._tokens_at = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    # ----- pending and failures ------------------------------------------------
    def _expire_frames(self, frames: deque[_Frame], now: float) -> None:
        while frames and now - frames[0].arrived > PENDING_S:
            frames.popleft()
            self.refused["unauthenticated"] += 1

    def _expire_tags(self, tags: deque[_Tag], now: float) -> None:
        while tags and now - tags[0].arrived > PENDING_S:
            self._drop_tag(tags.popleft(), now)

    def _drop_tag(self, tag: _Tag, now: float) -> None:
        """An authenticator that never verified: refused for why it failed against a frame
        (a MAC failure is evidence of an intruder), else unpaired (its frame was lost, or never
        sent)."""
        if tag.failed is None:
            self.unpaired_tags += 1
            return
        self.refused[tag.failed] += 1
        if tag.failed == "mac":
            self._failure(now)

    def _failure(self, now: float) -> None:
        self.failures_total += 1
        failures = self._failures
        failures.append(now)
        while failures and now - failures[0] > INTRUSION_WINDOW_S:
            failures.popleft()
        if self.intrusion_at is None and len(failures) >= INTRUSION_FAILURES:
            self.intrusion_at = now

    def sweep(self, now: float) -> None:
        """Expire what waited too long (call now and then: failures are counted on expiry)."""
        for frames in self._frames.values():
            self._expire_frames(frames, now)
        for tags in self._tags.values():
            self._expire_tags(tags, now)

    # ----- out -----------------------------------------------------------------
    def floors(self) -> dict[str, int]:
        """The stored value of every stream, to persist ("Role/Message" -> value)."""
        self.dirty = False
        return {f"{role}/{message}": s.fv for (role, message), s in self._state.items() if s.fv is not None}

    def synced_streams(self, now: float) -> set[str]:
        """The streams with a value verified within STALE_AFTER_S."""
        return {f"{role}/{message}" for (role, message), s in self._state.items() if _in_sync(s, now)}

    def summary(self) -> dict:
        """Counts for the summaries."""
        return {"verified": dict(self.verified), "refused": dict(self.refused), "syncs": dict(self.synced),
                "unpaired_authenticators": self.unpaired_tags, "lost": self.lost, "late": self.late,
                "authentication_failures": self.failures_total,
                "intrusion_at_monotonic_s": self.intrusion_at}
