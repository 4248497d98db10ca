"""The keys of a run: the master key stays with `rhc-hil run`, and each process it starts
gets a key file of its own holding only the streams its role sends and verifies on its
node (as `rhc-hil keygen --roles` makes them), in a private folder that lives as long as
the run. No child inherits a key through its environment (bus/lifetime.py)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path


class RunKeys:
    """The master key of a run (None: unauthenticated) and its children's key files."""

    def __init__(self, path: str | None, new_state: bool = False) -> None:
        from rhc_hil.bus.keys import KeyFileError, key_path, load_keyring, load_master, require_key_state

        resolved = key_path(path)
        self.master: bytes | None = None
        if resolved is not None:
            keyring = load_keyring(resolved)
            if not keyring.is_master:
                raise KeyFileError(f"{resolved} is a role's key file: a run starts both the drive and the controller, "
                                   "so give it the master key (a role's key file serves one process)")
            require_key_state(keyring.key_id, new_state)  # before any process starts
            self.master = load_master(resolved)
        self._folder: Path | None = None

    @property
    def keyed(self) -> bool:
        """Whether the run authenticates its frames."""
        return self.master is not None

    def key_file(self, role: str, node: int) -> str | None:
        """One child's key file: its role's for `node` (None unkeyed)."""
        if self.master is None:
            return None
        from rhc_hil.bus.keys import role_file_path, role_file_text, write_private

        if self._folder is None:
            self._folder = Path(tempfile.mkdtemp(prefix="rhc-hil-keys-"))  # 0700
        path = role_file_path(self._folder, role, node)
        if not path.exists():
            write_private(str(path), role_file_text(self.master, role, node))
        return str(path)

    def close(self) -> None:
        """Remove the children's key files."""
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None


def with_run_keys(spec, body):
    """`body(spec, keys)` with the run's keys (a bad key or state is a one-line error here,
    before any process starts), the children's key files removed afterwards."""
    keys = RunKeys(spec.key, spec.drive.new_state)
    try:
        return body(spec, keys)
    finally:
        keys.close()
