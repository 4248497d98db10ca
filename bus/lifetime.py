"""A helper process stops when the process that started it does, even when that one is
killed outright (SIGKILL, an OOM kill) and cannot stop it: Linux's parent-death signal.

The parent starts each child with `child_environment()`; the child calls `stop_with_parent()`
first thing. A drive whose run is gone then gets SIGTERM and stops as on Ctrl-C (wheels
braked, report written), instead of being left running with nobody to stop it."""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PARENT_ENV = "RHC_HIL_PARENT_PID"
# where a key could come from the environment (bus/keys.py): no child inherits these; the
# processes that need a key are given their own with --key
KEY_ENVIRONMENT = ("RHC_HIL_KEY_FILE", "RHC_HIL_KEY")
_PR_SET_PDEATHSIG = 1


def child_environment(environment: dict[str, str] | None = None) -> dict[str, str]:
    """`environment` (default: this process's) naming this process as the parent to stop
    with, less any key (KEY_ENVIRONMENT)."""
    inherited = {k: v for k, v in (os.environ if environment is None else environment).items()
                 if k not in KEY_ENVIRONMENT}
    return {**inherited, PARENT_ENV: str(os.getpid())}


def stop_with_parent() -> None:
    """If started by `child_environment()`, get SIGTERM when that parent ends (at once if it
    already has). The variable is removed, so this process's own children do not take it for
    theirs."""
    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(parent):  # it ended before the signal was asked for
        os.kill(os.getpid(), signal.SIGTERM)
