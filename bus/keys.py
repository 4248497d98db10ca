"""The master key and the persisted freshness state of `--key`.

- A key file holds the 16-byte master key as 32 hex digits. It must be readable by its
  owner only (mode 0600 or stricter): a key that others can read is refused. The
  environment variable RHC_HIL_KEY (32 hex digits) serves where no file is given.
- Freshness state lives in RHC_HIL_STATE_DIR, else $XDG_STATE_HOME/rhc-hil, else
  ~/.local/state/rhc-hil: per key (by its key id, which reveals nothing of the key), node
  and role, the sender's last epoch and the receiver's newest verified values. Keep it: a
  receiver that lost it would take a replay of that key's old frames until a genuine sync.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
from pathlib import Path

from .secoc import KEY_BYTES, READ_LAG_MAX_S, key_id

KEY_ENV = "RHC_HIL_KEY"
STATE_ENV = "RHC_HIL_STATE_DIR"


class KeyFileError(ValueError):
    """A key that cannot be used, said in one line."""


def _parse(text: str, where: str) -> bytes:
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"{where} is not {2 * KEY_BYTES} hex digits") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{where} holds {len(key)} bytes; a key is {KEY_BYTES} ({2 * KEY_BYTES} hex digits)")
    return key


def load_key(path: str | None) -> bytes | None:
    """The master key from `path` (0600), else from RHC_HIL_KEY, else None (unauthenticated)."""
    if path is None:
        value = os.environ.get(KEY_ENV)
        return None if not value else _parse(value, KEY_ENV)
    try:
        info = os.stat(path)
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise KeyFileError(f"key file {path} is not a regular file")
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"key file {path} is readable by others (mode {mode:04o}): chmod 600 {path}")
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc}") from None
    return _parse(text, f"key file {path}")


def write_new_key(path: str, force: bool = False) -> str:
    """Make a fresh random master key at `path` with mode 0600; returns its key id."""
    key = os.urandom(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path} exists: give another --out, or --force to replace it") from None
    except OSError as exc:
        raise KeyFileError(f"cannot write {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w") as handle:
        os.fchmod(handle.fileno(), 0o600)
        handle.write(key.hex() + "\n")
    return key_id(key)


def state_dir() -> Path:
    """Where freshness state is kept."""
    if os.environ.get(STATE_ENV):
        return Path(os.environ[STATE_ENV])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "rhc-hil"


class FreshnessStore:
    """One role's freshness state on one node under one key, as a small JSON file written
    atomically (a temporary file, fsync, rename)."""

    def __init__(self, master: bytes, node: int, role: str, directory: Path | None = None) -> None:
        self.directory = directory or state_dir()
        self.path = self.directory / f"freshness-{key_id(master)}-node{node}-{role.lower()}.json"

    def _read(self) -> dict:
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise KeyFileError(f"freshness state {self.path} is unreadable ({exc}): move it away only "
                               "together with a new key") from None

    def _write(self, state: dict) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        temporary = self.path.with_suffix(".tmp")
        with temporary.open("w") as handle:
            json.dump(state, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, self.path)

    def next_epoch(self) -> int:
        """A new sending epoch, persisted before it is used: one more than the last."""
        self.directory.mkdir(parents=True, exist_ok=True)
        with (self.directory / ".lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            state = self._read()
            epoch = int(state.get("epoch", -1)) + 1
            state["epoch"] = epoch
            self._write(state)
        return epoch

    def floors(self) -> dict[str, int]:
        """The receiver's persisted values ("Role/Message" -> value)."""
        return {k: int(v) for k, v in self._read().get("received", {}).items()}

    def save_floors(self, floors: dict[str, int]) -> None:
        """Persist the receiver's newest verified values (never lowering one)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        with (self.directory / ".lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            state = self._read()
            received = state.setdefault("received", {})
            for key, value in floors.items():
                received[key] = max(int(received.get(key, -1)), int(value))
            self._write(state)


class Security:
    """One process's authentication: its authenticator (a new epoch, persisted first), its
    verifier (with the persisted freshness floors) and the store that keeps both."""

    SAVE_EVERY_S = 1.0
    SWEEP_EVERY_S = 0.1

    def __init__(self, master: bytes, node: int, role: str, accept: frozenset[str],
                 directory: Path | None = None) -> None:
        from .protocol import CMD_NAMES, peer_streams
        from .secoc import Authenticator, Verifier

        self.role = role
        self.key_id = key_id(master)
        self.store = FreshnessStore(master, node, role, directory)
        self.authenticator = Authenticator(master, role, self.store.next_epoch())
        self.verifier = Verifier(master, peer_streams(role, accept), CMD_NAMES, self.store.floors())
        self._saved_at = 0.0
        self._swept_at = 0.0

    def housekeeping(self, now: float, final: bool = False) -> None:
        """Expire what waited too long, and persist the freshness floors now and then (and at
        the end): call it on the thread that decodes (see accepted_frames), and once at the end."""
        if not final and now - self._swept_at < self.SWEEP_EVERY_S:
            return
        self._swept_at = now
        # what arrived within READ_LAG_MAX_S may have its partner still unread in the socket
        self.verifier.sweep(now if final else now - READ_LAG_MAX_S)
        if final or (self.verifier.dirty and now - self._saved_at >= self.SAVE_EVERY_S):
            self._saved_at = now
            self.store.save_floors(self.verifier.floors())

    def summary(self) -> dict:
        """For the process's summary."""
        return {"key_id": self.key_id, "epoch": self.authenticator.epoch,
                "authenticators_sent": self.authenticator.tags_sent, "syncs_sent": self.authenticator.syncs_sent,
                **self.verifier.summary()}


def open_security(key_path: str | None, node: int, role: str, accept: frozenset[str]) -> Security | None:
    """The process's Security from --key (or RHC_HIL_KEY); None when there is no key."""
    master = load_key(key_path)
    return None if master is None else Security(master, node, role, accept)
