"""Helpers for tests that run real processes over a real bus."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# Tracking bounds over the last 10 s of a HIL run on the fallback bus, set from measured
# spread. Ten runs in a row of the main job (`python -m bench.repeat --runs 10`, D = 0.56 s)
# read 0.78-0.92 mm RMS, with host stalls of up to 111 ms among them; with two CPU hogs
# beside it, 0.84 mm. A fault-free run is held to 5 mm, over 5x the worst of those.
CLEAN_HIL_RMS_BOUND_M = 0.005
# Under injected faults (frame loss, corruption, reordering, a restarted peer) runs read up
# to 2.6 mm at 20 % loss; 2 cm leaves room for a lost plan now and then. A lost track is
# 0.8 m or more.
HIL_RMS_BOUND_M = 0.02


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
