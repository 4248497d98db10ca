"""Authenticated frames in the manner of AUTOSAR SecOC: a truncated freshness value and a
truncated AES-128-CMAC for every secured frame. Pure logic: keys, freshness values and
time come in as arguments; loading keys and persisting freshness is bus/keys.py's job.

Two layouts, both described in bus/rhc.dbc:
- Classic CAN: a message with the DBC attribute Secured = 1 goes out as its authentic frame,
  unchanged (E2E header and all), followed by an authenticator frame of its sender's role
  (AuthOperator, AuthController, AuthFirmware: the node's three highest-priority ids, so that
  no frame of the node's other ids can win arbitration between a frame and its
  authenticator): Msg = the authentic frame's cmd, Link = its E2E counter, Fv = the low
  FV_BITS of its freshness value, Mac = the top MAC_BITS of AES-128-CMAC(stream key, data id
  (2 bytes) | payload | full freshness value (8 bytes)), all big-endian.
- CAN FD: one secured frame, as a SecOC secured PDU: payload | Fv (FD_FV_BITS) | Mac
  (FD_MAC_BITS), the trailer FD_TRAILER_BYTES long. Nothing is paired, so nothing can be
  pushed out of a pairing.
The data id is the authentic frame's 11-bit id, so the node is in it.

- A stream is one message from one sender role to one node, with its own key derived from
  the master key (KBKDF in counter mode with CMAC, NIST SP 800-108; the context names role,
  message and node). A process holds only the keys of the streams it sends and verifies
  (see Keyring).
- A freshness value is epoch << COUNT_BITS | count. The epoch is the sender's start number
  (persisted, one more on every start), the count runs from 0 in each epoch: no value
  repeats under one key. FvSync carries a stream's full value; it goes out before the
  stream's first frame of an epoch and then every SYNC_PERIOD_S.
- The receiver rebuilds a value from its stored one and the Fv bits: up to the forward
  window ahead is new (the frames between were lost), up to LATE_WINDOW behind and not seen
  before is late (reordered), the GUARD_WINDOW behind that is stale, and anything else needs
  an FvSync. The stored value moves only after a MAC verifies.
- Freshness is also ordered per sender: once a value of epoch E from a role verified, no
  value of that role below epoch E is taken on any stream (a recording of an older start is
  refused whatever stream it is on, and whether or not that stream was ever verified).
- Evidence of an intruder: a MAC that fails for a new value on a stream in sync, a sync
  whose MAC fails, and a frame pushed out of a pairing on a stream in sync. A pushed-out
  frame is kept a while yet: its authenticator, when it comes, still verifies it. A MAC that fails
  on a stream out of sync is held for SUSPECT_HOLD_S: it is forgiven if the stream's sync
  verifies by then (a sender that restarted), and is evidence otherwise. A burst of evidence
  (the threshold, N within a window) is an intrusion.
"""

from __future__ import annotations

import hmac
from collections import Counter, deque
from dataclasses import dataclass, field

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.kdf.kbkdf import KBKDFCMAC, CounterLocation, Mode

KEY_BYTES = 16
FV_BITS = 8                 # classic: freshness bits in the authenticator frame
MAC_BITS = 44               # classic: Auth*.Mac
FD_FV_BITS = 16             # CAN FD: freshness bits in the secured frame's trailer
FD_MAC_BITS = 48            # CAN FD: MAC bits in the trailer
FD_TRAILER_BYTES = (FD_FV_BITS + FD_MAC_BITS) // 8
COUNT_BITS = 40             # the per-epoch count in a full freshness value
EPOCH_BITS = 15             # FvSync.Epoch
LATE_WINDOW = 16            # up to this far behind, and not seen before, a value is late
GUARD_WINDOW = 32           # the next this many behind are stale: refused, and never evidence


def forward_window(fv_bits: int) -> int:
    """How far ahead of the stored value a value is taken as new: what the late and guard
    windows behind it leave of the 2**fv_bits values the received bits can mean."""
    return (1 << fv_bits) - LATE_WINDOW - GUARD_WINDOW


FORWARD_WINDOW = forward_window(FV_BITS)   # 208 on classic CAN
SYNC_PERIOD_S = 1.0         # each stream's FvSync, after the one before its first frame
STALE_AFTER_S = 2.5         # a stream with nothing verified this long needs a sync again
# a MAC failure on a stream out of sync waits this long for the stream's sync to verify (a
# restarted sender whose sync comes at most SYNC_PERIOD_S after its first frame)
SUSPECT_HOLD_S = SYNC_PERIOD_S + 0.5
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
# a genuine sender's authenticator follows its frame within this (both are queued at once):
# a frame pushed out of its pairing that younger is evidence of an intruder, an older one had
# lost its authenticator already
TAG_FOLLOWS_S = 0.02
# every waiting partner with the link is tried, newest first: a rogue that copies the
# genuine link between a frame and its authenticator must send more than PENDING_KEPT
# frames to push the genuine one out, and that push is evidence; the MAC rate limit below
# bounds the work
TRIES_PER_ARRIVAL = PENDING_KEPT
# a frame pushed out is kept this many deep (per message, within PENDING_S) for an
# authenticator that finds no partner waiting: a pushed genuine move is still taken
PUSHED_KEPT = 64
RATE_PER_S = 20000.0        # MACs computed per second at most (a token bucket): ~7 % of a core
RATE_BURST = 2000.0
INTRUSION_FAILURES = 8      # the default threshold: this much evidence within the window ...
INTRUSION_WINDOW_S = 1.0    # ... is an intrusion (--intrusion-threshold N/WINDOW)

ROLES = ("Controller", "Firmware", "Operator")
AUTH_MESSAGE = {role: f"Auth{role}" for role in ROLES}
ROLE_OF_AUTH = {name: role for role, name in AUTH_MESSAGE.items()}
_COUNT_MASK = (1 << COUNT_BITS) - 1
# a failure's cause, most telling first: a tag tried against several frames keeps the worst
_SEVERITY = {"mac": 3, "suspect": 2, "freshness": 1, "format": 0}


class SecOCError(ValueError):
    """A key that cannot be used, said in one line."""


def aes_cmac(key: bytes, message: bytes) -> bytes:
    """AES-128-CMAC (NIST SP 800-38B, RFC 4493) of `message` under `key`: the 16-byte tag."""
    c = cmac.CMAC(algorithms.AES(key))
    c.update(message)
    return c.finalize()


KDF_LABEL = b"rhc-hil SecOC stream key"


def stream_context(role: str, message: str, node: int) -> bytes:
    """The KDF context that names one stream: its sender role, message and node."""
    return f"{role}/{message}/node{node}".encode()


def derive_key(master: bytes, context: bytes) -> bytes:
    """A 16-byte key derived from the master key: NIST SP 800-108 KDF in counter mode with
    AES-CMAC as the PRF, a 32-bit counter before the fixed input, which is
    label | 0x00 | context | L (32 bits, the output length in bits)."""
    if len(master) != KEY_BYTES:
        raise SecOCError(f"a master key is {KEY_BYTES} bytes, got {len(master)}")
    kdf = KBKDFCMAC(algorithm=algorithms.AES, mode=Mode.CounterMode, length=KEY_BYTES, rlen=4, llen=4,
                    location=CounterLocation.BeforeFixed, label=KDF_LABEL, context=context, fixed=None)
    return kdf.derive(master)


def key_id(master: bytes) -> str:
    """A name for the master key that reveals nothing of it: 16 hex digits of a derived key."""
    return derive_key(master, b"key-id")[:8].hex()


def stream_name(role: str, message: str, node: int) -> str:
    """How a stream is named in key files and summaries: Role/Message/nodeN."""
    return f"{role}/{message}/node{node}"


class Keyring:
    """The stream keys a process may use: all of them from a master key, or the ones a
    role's key file holds (`rhc-hil keygen --roles`). Asked for a key it does not hold, it
    raises SecOCError: a process cannot compute a frame of a stream it was not given."""

    def __init__(self, key_id_: str, master: bytes | None = None, keys: dict[str, bytes] | None = None,
                 role: str | None = None) -> None:
        self.key_id = key_id_
        self._master = master
        self._keys = dict(keys or {})
        self.role = role   # the role a key file was made for; None for a master
        self._ciphers: dict[str, algorithms.AES] = {}

    @classmethod
    def from_master(cls, master: bytes) -> Keyring:
        """Every stream's key, derived on use."""
        return cls(key_id(master), master=master)

    @property
    def is_master(self) -> bool:
        """Whether this is the master key (every stream) rather than a role's keys."""
        return self._master is not None

    def holds(self, role: str, message: str, node: int) -> bool:
        """Whether the key of this stream is here."""
        return self._master is not None or stream_name(role, message, node) in self._keys

    def key(self, role: str, message: str, node: int) -> bytes:
        """The key of one stream."""
        name = stream_name(role, message, node)
        if self._master is not None:
            return derive_key(self._master, stream_context(role, message, node))
        try:
            return self._keys[name]
        except KeyError:
            raise SecOCError(f"the key file of role {self.role} holds no key for {name}") from None

    def cipher(self, role: str, message: str, node: int) -> algorithms.AES:
        """The AES key object of one stream (made once)."""
        name = stream_name(role, message, node)
        cipher = self._ciphers.get(name)
        if cipher is None:
            cipher = self._ciphers[name] = algorithms.AES(self.key(role, message, node))
        return cipher


def mac_of(cipher: algorithms.AES, data_id: int, payload: bytes, fv: int, mac_bits: int = MAC_BITS) -> int:
    """The truncated MAC: the top `mac_bits` of AES-128-CMAC(data id | payload | full FV)."""
    c = cmac.CMAC(cipher)
    c.update(data_id.to_bytes(2, "big") + bytes(payload) + fv.to_bytes(8, "big"))
    return int.from_bytes(c.finalize()[:8], "big") >> (64 - mac_bits)


def macs_equal(a: int, b: int, mac_bits: int = MAC_BITS) -> bool:
    """Constant-time comparison of two truncated MACs."""
    n = (mac_bits + 7) // 8
    return hmac.compare_digest(a.to_bytes(n, "big"), b.to_bytes(n, "big"))


def full_fv(epoch: int, count: int) -> int:
    """A full freshness value."""
    return epoch << COUNT_BITS | count


def epoch_of(fv: int) -> int:
    """The epoch of a full freshness value."""
    return fv >> COUNT_BITS


def synced_value(epoch: int, fv_high: int, fv_low: int, fv_bits: int) -> int:
    """The full value an FvSync carries: its Epoch and FvHigh (count bits 8 and up) with the
    low `fv_bits` from its authentication (on CAN FD those overlap FvHigh's lowest byte, and
    the authentication's bits stand)."""
    mask = (1 << fv_bits) - 1
    return epoch << COUNT_BITS | (((fv_high << FV_BITS) & _COUNT_MASK) & ~mask) | fv_low


def split_trailer(trailer: bytes) -> tuple[int, int]:
    """A CAN FD secured frame's trailer: (low freshness bits, truncated MAC)."""
    value = int.from_bytes(trailer, "big")
    return value >> FD_MAC_BITS, value & ((1 << FD_MAC_BITS) - 1)


class Authenticator:
    """The sending side of one role on one node: freshness values per stream and the MACs.

    `epoch` must be new for this key (see bus/keys.FreshnessStore.next_epoch)."""

    def __init__(self, keyring: Keyring, role: str, node: int, epoch: int) -> None:
        if not 0 <= epoch < 1 << EPOCH_BITS:
            raise SecOCError(f"the freshness epochs of this key are used up ({epoch}): make a new key")
        self.keyring, self.role, self.node, self.epoch = keyring, role, node, epoch
        self._counts: dict[str, int] = {}
        self._sync_due: dict[str, float] = {}
        self.tags_sent = 0
        self.syncs_sent = 0

    def cipher(self, message: str) -> algorithms.AES:
        """The AES key object of this role's stream `message`."""
        return self.keyring.cipher(self.role, message, self.node)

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
        return {"Msg": cmd, "Link": counter, "Reserved": 0, "Fv": fv & ((1 << FV_BITS) - 1),
                "Mac": mac_of(self.cipher(message), data_id, payload, fv)}

    def trailer(self, message: str, data_id: int, payload: bytes, fv: int) -> bytes:
        """A CAN FD secured frame's trailer: the low FD_FV_BITS of `fv`, then the MAC."""
        self.tags_sent += 1
        mac = mac_of(self.cipher(message), data_id, payload, fv, FD_MAC_BITS)
        low = fv & ((1 << FD_FV_BITS) - 1)
        return (low << FD_MAC_BITS | mac).to_bytes(FD_TRAILER_BYTES, "big")

    def sync_signals(self, target_cmd: int, fv: int) -> dict[str, int]:
        """An FvSync's payload signals: the full value `fv` of the stream `target_cmd`."""
        self.syncs_sent += 1
        return {"Msg": target_cmd, "Epoch": fv >> COUNT_BITS, "FvHigh": (fv & _COUNT_MASK) >> FV_BITS}


@dataclass
class _Stream:
    """What a receiver knows of one stream's freshness."""

    fv: int | None = None       # the newest value verified (or the persisted floor)
    seen: set = field(default_factory=set)  # values verified within LATE_WINDOW of fv
    verified_at: float | None = None
    resynced_at: float | None = None  # when it last came back in sync after being out of it
    fresh_above: int = -1       # a persisted floor: no value at or below it is new, late or not


def _in_sync(stream: _Stream | None, now: float) -> bool:
    """Whether a value of `stream` verified within STALE_AFTER_S."""
    return stream is not None and stream.verified_at is not None and now - stream.verified_at < STALE_AFTER_S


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
    failed: str | None = None   # why it did not verify against a frame: mac, suspect or freshness
    stream: str | None = None   # the stream of a suspect failure


@dataclass(frozen=True)
class Released:
    """An authentic frame whose MAC verified: hand it on."""

    name: str
    signals: dict
    lost: int     # frames of its stream skipped since the last verified (lost, or their MAC)
    late: bool    # verified behind a newer frame of its stream
    role: str = ""  # the sender role it verified as


@dataclass(frozen=True)
class Floors:
    """What a receiver persists: the newest value verified per stream ("Role/Message") and
    the newest epoch verified per sender role."""

    streams: dict[str, int] = field(default_factory=dict)
    epochs: dict[str, int] = field(default_factory=dict)


class Verifier:
    """The receiving side on one node: pairs authentic frames with authenticators (classic
    CAN) or takes secured frames whole (CAN FD), rebuilds freshness, verifies MACs, and counts
    every refusal by cause. A refused frame changes nothing but the counts: not the stored
    freshness, not what the receiver acts on.

    `streams` maps a sender role to the secured messages taken from it; `cmds` maps cmd to
    message name. `floors` are persisted (see FreshnessStore): a value at or below its
    stream's floor, or of an epoch below its role's, is never taken. `threshold` is the
    intrusion threshold: (evidence count, window in s)."""

    def __init__(self, keyring: Keyring, node: int, streams: dict[str, frozenset[str]], cmds: dict[int, str],
                 floors: Floors | None = None,
                 threshold: tuple[int, float] = (INTRUSION_FAILURES, INTRUSION_WINDOW_S)) -> None:
        self.keyring = keyring
        self.node = node
        self.streams = streams
        self.cmds = cmds
        self.threshold = threshold
        self._state: dict[tuple[str, str], _Stream] = {}
        floors = floors or Floors()
        for key, value in floors.streams.items():
            role, _, message = key.partition("/")
            if message in streams.get(role, ()):
                self._state[role, message] = _Stream(fv=int(value), fresh_above=int(value))
        self.role_epochs: dict[str, int] = {r: int(e) for r, e in floors.epochs.items() if r in streams}
        self._frames: dict[str, deque[_Frame]] = {}
        self._pushed: dict[str, deque[_Frame]] = {}   # frames pushed out of their pairing, newest last
        self._tags: dict[tuple[str, str], deque[_Tag]] = {}
        self.refused = Counter()        # mac, freshness, rate, unauthenticated, evicted, format
        self.verified = Counter()       # per message
        self.synced = Counter()         # FvSyncs taken, per stream
        self.unpaired_tags = 0          # authenticators whose frame never came (lost, or an attacker's)
        self.lost = 0
        self.late = 0
        self.evictions = 0              # frames and authenticators pushed out of a pairing, in sync
        self.recovered = 0              # pushed-out frames that their authenticator still verified
        self.stale_epochs: Counter = Counter()  # per role: MACs that verified on a value below its epoch
        self.dirty = False              # a stored value moved since floors() was last read
        self._tokens = RATE_BURST
        self._tokens_at: float | None = None
        self._failures: deque[float] = deque()
        self._suspects: dict[tuple[str, str], list[float]] = {}
        self.suspects_forgiven = 0
        self.intrusions: list[float] = []   # when each intrusion was detected
        self._armed_from: float | None = -float("inf")  # None: disarmed until rearm()
        self.failures_total = 0

    @property
    def intrusion_at(self) -> float | None:
        """When the latest intrusion was detected (None: none yet)."""
        return self.intrusions[-1] if self.intrusions else None

    # ----- in: classic CAN -----------------------------------------------------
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
            pushed = frames.popleft()
            if now - pushed.arrived <= TAG_FOLLOWS_S and self._message_in_sync(name, now):
                self._evicted(now)
            kept = self._pushed.setdefault(name, deque())
            self._expire_frames(kept, now)
            kept.append(pushed)
            if len(kept) > PUSHED_KEPT:
                kept.popleft()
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
        for waiting in (self._frames.get(name), self._pushed.get(name)):
            if waiting:
                self._expire_frames(waiting, now)
                paired, released = self._pair(waiting, tag.link, now, lambda frame: self._try(frame, tag, now))
                if paired:
                    self.recovered += waiting is self._pushed.get(name)
                    return released
        tags = self._tags.setdefault((role, name), deque())
        self._expire_tags(tags, now)
        tags.append(tag)
        if len(tags) > PENDING_KEPT:
            pushed = tags.popleft()
            self._drop_tag(pushed, now)
            stream = name if name != "FvSync" else None
            if now - pushed.arrived <= TAG_FOLLOWS_S and stream and _in_sync(self._state.get((role, stream)), now):
                self._evicted(now)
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

    def _try(self, frame: _Frame, tag: _Tag, now: float) -> Released | None | bool:
        """Verify one pairing. False: it did not verify (the pair may still be wrong, the
        authenticator is kept, with why it failed); None: verified and consumed (an FvSync);
        else the frame."""
        if frame.name == "FvSync":
            outcome = self._sync(tag.role, frame.data_id, frame.payload, frame.signals, tag.fv_low, tag.mac,
                                 FV_BITS, MAC_BITS, now)
        else:
            outcome = self._value(tag.role, frame.name, frame.data_id, frame.payload, frame.signals, tag.fv_low,
                                  tag.mac, FV_BITS, MAC_BITS, now)
        if isinstance(outcome, str):
            if outcome not in ("rate", "format") and _SEVERITY[outcome] > _SEVERITY.get(tag.failed or "", 0):
                tag.failed = outcome
                tag.stream = frame.name
            return False
        return outcome

    # ----- in: CAN FD ------------------------------------------------------------
    def on_secured(self, name: str, data_id: int, payload: bytes, signals: dict, trailer: bytes,
                   now: float) -> Released | None:
        """A CAN FD secured frame of `name`, its payload already past its id, length, CRC and
        range checks, with its trailer (FD_TRAILER_BYTES). Returns it if it verifies as a
        frame of any role that sends it. A refusal is counted at once."""
        fv_low, mac = split_trailer(trailer)
        target = self.cmds.get(int(signals["Msg"])) if name == "FvSync" else name
        roles = [role for role, messages in self.streams.items() if target in messages and name in messages]
        if not roles or target == "FvSync":
            self.refused["format"] += 1
            return None
        worst, worst_role = None, None
        for role in roles:
            if name == "FvSync":
                outcome = self._sync(role, data_id, payload, signals, fv_low, mac, FD_FV_BITS, FD_MAC_BITS, now)
            else:
                outcome = self._value(role, name, data_id, payload, signals, fv_low, mac, FD_FV_BITS, FD_MAC_BITS,
                                      now)
            if not isinstance(outcome, str):
                return outcome
            if outcome in ("rate", "format"):
                return None
            if _SEVERITY[outcome] > _SEVERITY.get(worst or "", 0):
                worst, worst_role = outcome, role
        self._count_failure(worst, worst_role, target, now)
        return None

    # ----- verification ------------------------------------------------------
    def _value(self, role: str, name: str, data_id: int, payload: bytes, signals: dict, fv_low: int, mac: int,
               fv_bits: int, mac_bits: int, now: float) -> Released | str:
        """A frame of stream (role, name) with the low freshness bits and MAC it came with:
        the Released frame, or why not (mac, suspect, freshness, rate)."""
        stream = self._state.get((role, name))
        if stream is None or stream.fv is None:
            return "freshness"  # never synced: nothing to check against (its sync comes first)
        primary, late = self._candidate(stream, fv_low, fv_bits)
        # after the one value the low bits can mean: a sender that restarted (its FvSync
        # lost) sends the next epoch from count 0, so its first frames have small counts
        restarted = ((epoch_of(stream.fv) + 1) << COUNT_BITS | fv_low) if fv_low < LATE_WINDOW else None
        floor = self.role_epochs.get(role, 0)
        tried = False
        for value in (primary, restarted):
            if value is None or epoch_of(value) < floor:
                continue
            tried = True
            ok = self._verify(role, name, data_id, payload, mac, value, mac_bits, now)
            if ok is None:
                return "rate"
            if ok:
                late = late and value == primary
                lost = 0 if late else value - stream.fv - 1 if epoch_of(value) == epoch_of(stream.fv) else 0
                self._advance(role, name, stream, value, now)
                self.lost += lost
                self.late += late
                self.verified[name] += 1
                return Released(name, signals, lost, late, role)
        if not tried or late:
            # no value to try (a replay, or beyond the windows), one below the role's epoch, or
            # one behind the newest: an old authenticator may meet a newer frame with the same
            # link (the E2E counter repeats every 15 frames)
            return "freshness"
        return "mac" if _in_sync(stream, now) else "suspect"

    def _sync(self, role: str, data_id: int, payload: bytes, signals: dict, fv_low: int, mac: int, fv_bits: int,
              mac_bits: int, now: float) -> None | str:
        """An FvSync from `role`: None when it verified (the stream it names is in sync again),
        else why not."""
        target = self.cmds.get(int(signals["Msg"]))
        if target is None or target == "FvSync" or target not in self.streams.get(role, ()):
            self.refused["format"] += 1
            return "format"
        fv = synced_value(int(signals["Epoch"]), int(signals["FvHigh"]), fv_low, fv_bits)
        stream = self._state.get((role, target))
        below_epoch = epoch_of(fv) < self.role_epochs.get(role, 0)
        if (stream is not None and stream.fv is not None and fv <= stream.fv) or below_epoch:
            if below_epoch:
                # verified anyway, for the hint: a recording of an older start, or a sender that
                # lost its freshness state and repeats values (refused either way)
                if self._verify(role, target, data_id, payload, mac, fv, mac_bits, now):
                    self.stale_epochs[role] += 1
            return "freshness"  # stale: a replay, or overtaken by its stream's frames
        ok = self._verify(role, target, data_id, payload, mac, fv, mac_bits, now)
        if ok is None:
            return "rate"
        if not ok:
            return "mac"  # a sync is checked against its own full value: always evidence
        stream = self._state.setdefault((role, target), _Stream())
        self._advance(role, target, stream, fv, now)
        self.synced[f"{role}/{target}"] += 1
        return None

    def _verify(self, role: str, stream_name_: str, data_id: int, payload: bytes, mac: int, fv: int, mac_bits: int,
                now: float) -> bool | None:
        """The MAC check; None if the rate limit refused to compute it."""
        if not self._take_token(now):
            self.refused["rate"] += 1
            return None
        cipher = self.keyring.cipher(role, stream_name_, self.node)
        return macs_equal(mac_of(cipher, data_id, payload, fv, mac_bits), mac, mac_bits)

    @staticmethod
    def _candidate(stream: _Stream, fv_low: int, fv_bits: int) -> tuple[int | None, bool]:
        """The one full value the low bits can mean: (value, late), or (None, _) if none."""
        modulo = 1 << fv_bits
        delta = (fv_low - stream.fv) & (modulo - 1)
        if 1 <= delta <= forward_window(fv_bits):
            return stream.fv + delta, False
        behind = modulo - delta if delta else 0
        candidate = stream.fv - behind
        if behind < LATE_WINDOW and candidate > stream.fresh_above and candidate not in stream.seen:
            return candidate, True
        return None, behind < LATE_WINDOW + GUARD_WINDOW

    def _advance(self, role: str, name: str, stream: _Stream, fv: int, now: float) -> None:
        if not _in_sync(stream, now):
            # back in sync: the failures before were a sender that restarted, say
            stream.resynced_at = now
            self.suspects_forgiven += len(self._suspects.pop((role, name), ()))
        if stream.fv is None or fv > stream.fv:
            stream.fv = fv
            stream.seen = {v for v in stream.seen if v > fv - LATE_WINDOW}
        stream.seen.add(fv)
        stream.verified_at = now
        if epoch_of(fv) > self.role_epochs.get(role, -1):
            self.role_epochs[role] = epoch_of(fv)
        self.dirty = True

    def _message_in_sync(self, name: str, now: float) -> bool:
        return any(_in_sync(self._state.get((role, name)), now) for role, messages in self.streams.items()
                   if name in messages)

    def _take_token(self, now: float) -> bool:
        if self._tokens_at is not None:
            self._tokens = min(RATE_BURST, self._tokens + (now - self._tokens_at) * RATE_PER_S)
        self._tokens_at = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    # ----- pending, failures and intrusions ----------------------------------------
    def _expire_frames(self, frames: deque[_Frame], now: float) -> None:
        while frames and now - frames[0].arrived > PENDING_S:
            frames.popleft()
            self.refused["unauthenticated"] += 1

    def _expire_tags(self, tags: deque[_Tag], now: float) -> None:
        while tags and now - tags[0].arrived > PENDING_S:
            self._drop_tag(tags.popleft(), now)

    def _drop_tag(self, tag: _Tag, now: float) -> None:
        """An authenticator that never verified: refused for why it failed against a frame,
        else unpaired (its frame was lost, or never sent)."""
        if tag.failed is None:
            self.unpaired_tags += 1
            return
        self._count_failure(tag.failed, tag.role, tag.stream, tag.arrived)

    def _count_failure(self, cause: str | None, role: str | None, name: str | None, arrived: float) -> None:
        """A refusal for `cause` of what arrived at `arrived`: a MAC failure is evidence at
        once; a suspect one waits for its stream's sync (see sweep), and is forgiven if the
        stream came back in sync since."""
        if cause is None:
            return
        if cause == "suspect":
            stream = self._state.get((role, name))
            if stream is not None and stream.resynced_at is not None and arrived <= stream.resynced_at:
                self.suspects_forgiven += 1
                return
            self._suspects.setdefault((role, name), []).append(arrived)
            return
        self.refused[cause] += 1
        if cause == "mac":
            self._failure(arrived)

    def _evicted(self, now: float) -> None:
        """A frame or authenticator pushed out of its pairing on a stream in sync: a genuine
        sender never sends that many of one message unpaired."""
        self.evictions += 1
        self.refused["evicted"] += 1
        self._failure(now)

    def _failure(self, now: float) -> None:
        self.failures_total += 1
        failures = self._failures
        if failures and now < failures[-1]:
            now = failures[-1]  # a suspect promoted late: counted as of the newest evidence
        failures.append(now)
        count, window = self.threshold
        while failures and now - failures[0] > window:
            failures.popleft()
        armed = self._armed_from is not None and now >= self._armed_from
        if armed and len(failures) >= count:
            self.intrusions.append(now)
            self._armed_from = None
            failures.clear()

    def rearm(self, at: float) -> None:
        """Detect intrusions again from `at` on (after the operator cleared the last one, or
        once its window passed); the evidence before counts no more."""
        self._armed_from = at
        self._failures.clear()

    def sweep(self, now: float, judged_at: float | None = None) -> None:
        """Expire what waited since before `now` too long, and make evidence of each suspect
        failure whose stream did not sync within SUSPECT_HOLD_S of it by `judged_at` (default
        `now`; each a time on the arrival clock that frames are stamped with). Call now and
        then: failures are counted on expiry."""
        for frames in (*self._frames.values(), *self._pushed.values()):
            self._expire_frames(frames, now)
        for tags in self._tags.values():
            self._expire_tags(tags, now)
        judged_at = now if judged_at is None else judged_at
        for key in list(self._suspects):
            times = self._suspects[key]
            due = [t for t in times if judged_at - t > SUSPECT_HOLD_S]
            if not due:
                continue
            for _ in due:
                self.refused["mac"] += 1
                self._failure(judged_at)
            rest = times[len(due):]
            if rest:
                self._suspects[key] = rest
            else:
                del self._suspects[key]

    # ----- out -----------------------------------------------------------------
    def floors(self) -> Floors:
        """The stored value of every stream and the epoch of every role, to persist."""
        self.dirty = False
        return Floors({f"{role}/{message}": s.fv for (role, message), s in self._state.items() if s.fv is not None},
                      dict(self.role_epochs))

    def synced_streams(self, now: float) -> set[str]:
        """The streams with a value verified within STALE_AFTER_S."""
        return {f"{role}/{message}" for (role, message), s in self._state.items() if _in_sync(s, now)}

    def summary(self) -> dict:
        """Counts for the summaries."""
        return {"verified": dict(self.verified), "refused": dict(self.refused), "syncs": dict(self.synced),
                "unpaired_authenticators": self.unpaired_tags, "lost": self.lost, "late": self.late,
                "evictions": self.evictions, "recovered_after_eviction": self.recovered,
                "stale_epochs": dict(self.stale_epochs),
                "suspects_forgiven": self.suspects_forgiven,
                "authentication_failures": self.failures_total,
                "intrusion_threshold": {"failures": self.threshold[0], "window_s": self.threshold[1]},
                "intrusions_at_monotonic_s": list(self.intrusions),
                "intrusion_at_monotonic_s": self.intrusion_at}
