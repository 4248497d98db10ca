"""Helpers for tests that run real processes over a real bus."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def processes_mentioning(marker: str) -> list[int]:
    """PIDs of live processes whose command line contains `marker`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            status = (entry / "status").read_text()
        except OSError:
            continue
        if marker in cmdline and "State:\tZ" not in status:
            found.append(int(entry.name))
    return found


def rhc_hil(*argv: str, **kwargs) -> subprocess.Popen:
    """Start `rhc-hil ARGV` as a separate OS process."""
    return subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", *argv], **kwargs)
