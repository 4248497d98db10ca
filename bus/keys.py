"""Keys and the persisted freshness state of `--key`.

- A key file is either a master key (16 bytes as 32 hex digits, `rhc-hil keygen --out`) or
  one role's keys on one node (`rhc-hil keygen --roles DIR`): a JSON object with the key id
  of its master and the keys of just the streams that role sends and verifies there. A key
  file must be a regular file (not a link), owned by the user reading it, readable by that
  user only (mode 0600 or 0400); it is opened without following links and checked on the
  open file.
- RHC_HIL_KEY_FILE names a key file where no --key is given. A key in the environment
  itself (RHC_HIL_KEY) is refused: every child would inherit it, and /proc shows it.
- Freshness state lives in RHC_HIL_STATE_DIR, else $XDG_STATE_HOME/rhc-hil, else
  ~/.local/state/rhc-hil: a folder per key (by its key id, which reveals nothing of the key)
  made by `rhc-hil keygen`, and in it two files per node and role: what it sends with (its
  last epoch, a drive's latch numbers) and what it has verified (the newest value per
  stream and epoch per sender role). It fails closed: a process whose key has no state
  here, or one of whose files is gone, refuses to start; --new-state starts a missing part
  afresh. Every write goes to a temporary file, is fsynced, renamed over, and the folder
  fsynced.
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import stat
import tempfile
import time
from pathlib import Path

from .lifetime import KEY_ENVIRONMENT
from .secoc import KEY_BYTES, READ_LAG_MAX_S, Floors, Keyring, SecOCError, key_id, stream_name

KEY_FILE_ENV, RAW_KEY_ENV = KEY_ENVIRONMENT
STATE_ENV = "RHC_HIL_STATE_DIR"
ROLE_FILE_FORMAT = "rhc-hil role keys"
ROLE_FILE_VERSION = 1


class KeyFileError(ValueError):
    """A key that cannot be used, said in one line."""


class StateError(KeyFileError):
    """Freshness state that is missing, unreadable or cannot be written, said in one line."""


# ----- key files --------------------------------------------------------------------------
def read_private_file(path: str) -> str:
    """The text of a secret file, opened without following links and checked on the open
    file: a regular file, owned by this user, readable by nobody else (0600 or 0400)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == 40:  # ELOOP: the last part of the path is a symbolic link
            raise KeyFileError(f"key file {path} is a symbolic link: give the file itself") from None
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise KeyFileError(f"key file {path} is not a regular file")
        if info.st_uid != os.geteuid():
            raise KeyFileError(f"key file {path} belongs to uid {info.st_uid}, not to this user "
                               f"({os.geteuid()}): a key must be its user's own")
        mode = stat.S_IMODE(info.st_mode)
        if mode & 0o177:
            raise KeyFileError(f"key file {path} may be read or run by others (mode {mode:04o}): chmod 600 {path}")
        with os.fdopen(fd, "rb", closefd=False) as handle:
            data = handle.read(65536)
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}") from None
    finally:
        os.close(fd)
    try:
        return data.decode("ascii")
    except UnicodeDecodeError:
        raise KeyFileError(f"key file {path} is not text") from None


def _parse_master(text: str, where: str) -> bytes:
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"{where} is not {2 * KEY_BYTES} hex digits") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{where} holds {len(key)} bytes; a key is {KEY_BYTES} ({2 * KEY_BYTES} hex digits)")
    return key


def _parse_role_file(text: str, where: str) -> Keyring:
    try:
        content = json.loads(text)
        if content.get("format") != ROLE_FILE_FORMAT or content.get("version") != ROLE_FILE_VERSION:
            raise ValueError(f"not a version {ROLE_FILE_VERSION} {ROLE_FILE_FORMAT!r} file")
        keys = {name: bytes.fromhex(value) for name, value in content["keys"].items()}
        if not all(len(k) == KEY_BYTES for k in keys.values()):
            raise ValueError("a stream key that is not 16 bytes")
        return Keyring(str(content["key_id"]), keys=keys, role=str(content["role"]))
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise KeyFileError(f"{where} is neither a master key nor a role's key file: {exc}") from None


def key_path(path: str | None) -> str | None:
    """The key file to use: `path` (--key), else RHC_HIL_KEY_FILE, else None. A key in the
    environment itself is refused."""
    if os.environ.get(RAW_KEY_ENV):
        raise KeyFileError(f"{RAW_KEY_ENV} holds a key in the environment, where every child process inherits it "
                           f"and /proc shows it: put it in a file (rhc-hil keygen) and set {KEY_FILE_ENV} to its path")
    return path or os.environ.get(KEY_FILE_ENV) or None


def load_keyring(path: str | None) -> Keyring | None:
    """The keys of `path` (or RHC_HIL_KEY_FILE): a master's or a role's; None without a key
    (unauthenticated)."""
    path = key_path(path)
    if path is None:
        return None
    text = read_private_file(path)
    where = f"key file {path}"
    return _parse_role_file(text, where) if text.lstrip().startswith("{") else Keyring.from_master(
        _parse_master(text, where))


def load_master(path: str) -> bytes:
    """The master key of `path`; a role's key file is refused (it cannot derive others)."""
    text = read_private_file(path)
    if text.lstrip().startswith("{"):
        raise KeyFileError(f"{path} is a role's key file, not a master key")
    return _parse_master(text, f"key file {path}")


def fsync_directory(directory: Path) -> None:
    """Make a rename in `directory` durable."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_private(path: str, text: str, force: bool = False) -> None:
    """Write a secret file, mode 0600, atomically: a temporary file in the same folder, then
    linked into place (refused if `path` exists), or with `force` renamed over it, which
    replaces a symbolic link itself and never writes through it."""
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    try:
        fd, temporary = tempfile.mkstemp(dir=directory, prefix=f".{target.name}.")
    except OSError as exc:
        raise KeyFileError(f"cannot write {path}: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "w") as handle:
            os.fchmod(handle.fileno(), 0o600)
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        if force:
            os.replace(temporary, target)
        else:
            try:
                os.link(temporary, target)
            except FileExistsError:
                raise KeyFileError(f"{path} exists: give another --out, or --force to replace it") from None
        fsync_directory(directory)
    except OSError as exc:
        raise KeyFileError(f"cannot write {path}: {exc.strerror}") from None
    finally:
        if os.path.lexists(temporary):
            os.unlink(temporary)


def write_new_key(path: str, force: bool = False, directory: Path | None = None) -> str:
    """Make a fresh random master key at `path` (mode 0600) and the freshness state of its
    key id; returns the key id."""
    key = os.urandom(KEY_BYTES)
    identity = key_id(key)
    create_key_state(identity, directory)
    write_private(path, key.hex() + "\n", force)
    return identity


def role_keys(master: bytes, role: str, node: int) -> dict[str, bytes]:
    """The stream keys of one role on one node: those it sends with and those it verifies."""
    from .protocol import role_streams

    keyring = Keyring.from_master(master)
    send, verify = role_streams(role)
    return {stream_name(r, m, node): keyring.key(r, m, node) for r, m in sorted(send | verify)}


def role_file_text(master: bytes, role: str, node: int) -> str:
    """A role's key file for one node."""
    return json.dumps({"format": ROLE_FILE_FORMAT, "version": ROLE_FILE_VERSION, "key_id": key_id(master),
                       "role": role, "node": node,
                       "keys": {name: key.hex() for name, key in role_keys(master, role, node).items()}},
                      indent=1) + "\n"


ROLE_FILES = {"controller": "Controller", "firmware": "Firmware", "operator": "Operator"}


def role_file_path(directory: Path, role: str, node: int) -> Path:
    """Where `keygen --roles` puts a role's key file for a node."""
    return directory / f"node{node}-{role.lower()}.key"


def write_role_keys(master: bytes, directory: str, nodes: list[int], force: bool = False) -> list[Path]:
    """Each role's key file for each node in `directory` (made 0700 if new); returns them."""
    folder = Path(directory)
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise KeyFileError(f"cannot make {directory}: {exc.strerror}") from None
    written = []
    for node in nodes:
        for role in ROLE_FILES.values():
            path = role_file_path(folder, role, node)
            write_private(str(path), role_file_text(master, role, node), force)
            written.append(path)
    return written


# ----- freshness state ---------------------------------------------------------------------
def state_dir() -> Path:
    """Where freshness state is kept."""
    if os.environ.get(STATE_ENV):
        return Path(os.environ[STATE_ENV])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "rhc-hil"


def key_state_dir(identity: str, directory: Path | None = None) -> Path:
    """The folder of one key's freshness state."""
    return (directory or state_dir()) / f"key-{identity}"


def _write_json(path: Path, content: dict) -> None:
    """Atomically: a temporary file, fsync, rename, fsync of the folder."""
    temporary = path.with_name(path.name + ".tmp")
    with temporary.open("w") as handle:
        json.dump(content, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)
    fsync_directory(path.parent)


def _state_failure(what: str, exc: OSError) -> StateError:
    return StateError(f"cannot {what}: {exc.strerror or exc}")


def create_key_state(identity: str, directory: Path | None = None) -> Path:
    """The freshness state folder of a key, with its record (kept if it exists)."""
    folder = key_state_dir(identity, directory)
    record = folder / "key.json"
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        with (folder / ".lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not record.exists():
                _write_json(record, {"key_id": identity, "created_unix_s": time.time(), "stores": []})
    except OSError as exc:
        raise _state_failure(f"make the freshness state {folder}", exc) from None
    return folder


def require_key_state(identity: str, new_state: bool = False, directory: Path | None = None) -> None:
    """Fail closed on a key with no freshness state here: one line, unless `new_state`
    (then the state is made)."""
    folder = key_state_dir(identity, directory)
    if (folder / "key.json").exists():
        return
    if not new_state:
        raise StateError(
            f"no freshness state for key {identity} in {folder.parent}: this key was made on another host, or its "
            "state was deleted. Without it a receiver would take a replay and a sender repeat freshness values: run "
            "`rhc-hil keygen` here for a new key, or give --new-state if starting afresh is meant")
    create_key_state(identity, directory)


class FreshnessStore:
    """One role's freshness state on one node under one key, as two small JSON files: what
    it sends with (its epoch, and a drive's latch numbers) and what it has verified (the
    newest value per stream and epoch per sender role). Either missing fails closed."""

    PARTS = ("send", "receive")

    def __init__(self, identity: str, node: int, role: str, directory: Path | None = None) -> None:
        self.key_id = identity
        self.folder = key_state_dir(identity, directory)
        self.name = f"node{node}-{role.lower()}"
        self.paths = {part: self.folder / f"{self.name}.{part}.json" for part in self.PARTS}
        self.node, self.role = node, role

    def open(self, new_state: bool = False) -> None:
        """Fail closed: refuse a key with no state here, or a part of this process's state
        gone, unless `new_state`; then make and register what is missing."""
        record = self.folder / "key.json"
        require_key_state(self.key_id, new_state, self.folder.parent)
        try:
            with (self.folder / ".lock").open("w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                content = self._read(record)
                stores = content.setdefault("stores", [])
                for part, path in self.paths.items():
                    entry = f"{self.name}.{part}"
                    if entry in stores and not path.exists() and not new_state:
                        what = "sending" if part == "send" else "receiving"
                        raise StateError(
                            f"the {what} freshness state of node {self.node}'s {self.role.lower()} under key "
                            f"{self.key_id} is gone ({path}): it was deleted or lost. "
                            + ("A sender without it repeats freshness values, which its receivers refuse: "
                               "restore it, or make a new key for every process (rhc-hil keygen)"
                               if part == "send" else
                               "A receiver without it takes a replay of what it verified before: restore it, or "
                               "give --new-state if starting afresh is meant"))
                    if entry not in stores:
                        stores.append(entry)
                        _write_json(record, content)
                    if not path.exists():
                        _write_json(path, {})
        except OSError as exc:
            raise _state_failure(f"write the freshness state {self.folder}", exc) from None

    @staticmethod
    def _read(path: Path) -> dict:
        try:
            content = json.loads(path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise StateError(f"freshness state {path} is unreadable ({exc}): move it away only together with a "
                             "new key") from None
        if not isinstance(content, dict):
            raise StateError(f"freshness state {path} is not a JSON object")
        return content

    def _update(self, part: str, change) -> object:
        """Read, change and write one part of this store's state under the key's lock;
        returns what `change(state)` returned. OSError becomes a one-line StateError."""
        path = self.paths[part]
        try:
            with (self.folder / ".lock").open("w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                state = self._read(path)
                result = change(state)
                _write_json(path, state)
            return result
        except OSError as exc:
            raise _state_failure(f"write the freshness state {path}", exc) from None

    def next_epoch(self) -> int:
        """A new sending epoch, persisted before it is used: one more than the last."""
        def bump(state: dict) -> int:
            state["epoch"] = int(state.get("epoch", -1)) + 1
            return state["epoch"]

        return int(self._update("send", bump))

    def floors(self) -> Floors:
        """The receiver's persisted values."""
        state = self._read(self.paths["receive"])
        return Floors({k: int(v) for k, v in state.get("received", {}).items()},
                      {k: int(v) for k, v in state.get("epochs", {}).items()})

    def save_floors(self, floors: Floors) -> None:
        """Persist the receiver's newest verified values and epochs (never lowering one)."""
        def merge(state: dict) -> None:
            for section, values in (("received", floors.streams), ("epochs", floors.epochs)):
                kept = state.setdefault(section, {})
                for key, value in values.items():
                    kept[key] = max(int(kept.get(key, -1)), int(value))

        self._update("receive", merge)

    def reserve_latches(self, count: int) -> int:
        """`count` latch numbers no start has used under this state: returns the first. A
        new sending state begins at a random one of the 65535 numbers a frame can name, so
        that a reset recorded before names the drive's new latches only by chance."""
        def reserve(state: dict) -> int:
            from .protocol import LATCH_NUMBERS

            first = int(state.get("latch_next", secrets.randbelow(LATCH_NUMBERS) + 1))
            state["latch_next"] = first + count
            return first

        return int(self._update("send", reserve))


class Security:
    """One process's authentication: its authenticator (a new epoch, persisted first), its
    verifier (with the persisted freshness floors) and the store that keeps both."""

    SAVE_EVERY_S = 1.0
    SWEEP_EVERY_S = 0.1

    def __init__(self, keyring: Keyring, node: int, role: str, accept: frozenset[str],
                 directory: Path | None = None, new_state: bool = False,
                 threshold: tuple[int, float] | None = None) -> None:
        from .protocol import CMD_NAMES, peer_streams, role_streams
        from .secoc import INTRUSION_FAILURES, INTRUSION_WINDOW_S, Authenticator, Verifier

        self.role = role
        self.key_id = keyring.key_id
        if keyring.role is not None and keyring.role != role:
            raise KeyFileError(f"the key file is the {keyring.role.lower()}'s, not the {role.lower()}'s")
        streams = peer_streams(role, accept)
        sent, _ = role_streams(role)
        needed = sorted(sent | {(r, m) for r, messages in streams.items() for m in messages})
        missing = [stream_name(r, m, node) for r, m in needed if not keyring.holds(r, m, node)]
        if missing:
            raise SecOCError(f"the key file holds no key for {missing[0]} (it is for another node?)")
        self.store = FreshnessStore(keyring.key_id, node, role, directory)
        self.store.open(new_state)
        self.new_state = new_state
        self.authenticator = Authenticator(keyring, role, node, self.store.next_epoch())
        self.verifier = Verifier(keyring, node, streams, CMD_NAMES, self.store.floors(),
                                 threshold or (INTRUSION_FAILURES, INTRUSION_WINDOW_S))
        self._saved_at = 0.0
        self._swept_at = 0.0
        self.state_errors = 0           # writes of the state that failed mid-run
        self.state_error: str | None = None

    def housekeeping(self, now: float, read_lag_s: float = 0.0, final: bool = False) -> None:
        """Expire what waited too long, judge suspect failures, and persist the freshness
        floors now and then (and at the end): call it on the thread that decodes (see
        accepted_frames), and once at the end. `read_lag_s` is how long the latest frame
        waited to be read. A failed write is counted (state_errors), never raised."""
        if not final and now - self._swept_at < self.SWEEP_EVERY_S:
            return
        self._swept_at = now
        # what arrived within READ_LAG_MAX_S may have its partner still unread in the socket
        self.verifier.sweep(now if final else now - READ_LAG_MAX_S, judged_at=now - read_lag_s)
        if final or (self.verifier.dirty and now - self._saved_at >= self.SAVE_EVERY_S):
            self._saved_at = now
            self.guarded(lambda: self.store.save_floors(self.verifier.floors()))

    def guarded(self, write):
        """Run a write of the state; a failure is counted and remembered, and None returned."""
        try:
            return write()
        except StateError as exc:
            self.state_errors += 1
            self.state_error = str(exc)
            return None

    def summary(self) -> dict:
        """For the process's summary."""
        return {"key_id": self.key_id, "epoch": self.authenticator.epoch, "new_state": self.new_state,
                "authenticators_sent": self.authenticator.tags_sent, "syncs_sent": self.authenticator.syncs_sent,
                "state_errors": self.state_errors, "state_error": self.state_error,
                **self.verifier.summary()}


def stale_epoch_hint(role: str, epoch: int) -> str:
    """What a receiver says when a role's frames verify but carry freshness below `epoch`,
    the newest it took from that role."""
    return (f"frames of the {role.lower()} verify but carry freshness older than its epoch {epoch}, the newest "
            f"taken from it: a recording is being replayed, or the {role.lower()}'s freshness state was lost "
            "(--new-state) and it repeats old values. They are refused; if the state was lost, give every process "
            "a new key (rhc-hil keygen)")


def open_security(path: str | None, node: int, role: str, accept: frozenset[str], new_state: bool = False,
                  threshold: tuple[int, float] | None = None) -> Security | None:
    """The process's Security from --key (or RHC_HIL_KEY_FILE); None when there is no key."""
    keyring = load_keyring(path)
    return None if keyring is None else Security(keyring, node, role, accept, new_state=new_state,
                                                 threshold=threshold)
