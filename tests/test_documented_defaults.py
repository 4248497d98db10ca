"""Every default a document states, and every command-line default a process's typed config
also holds, against the value the code uses: a default changed in one place fails here.

The tests elsewhere pass their own values, so a changed default would pass them all.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import pytest
from rhc_hil.bus.arbiter import DEFAULT_TX_QUEUE
from rhc_hil.bus.secoc import INTRUSION_FAILURES, INTRUSION_WINDOW_S
from rhc_hil.controller.cia402_process import Cia402ControllerConfig
from rhc_hil.controller.config import ControllerConfig
from rhc_hil.firmware_sim.cia402.robot import Cia402Config
from rhc_hil.firmware_sim.cia402.wheel_drive import load_od
from rhc_hil.firmware_sim.process import WATCHDOG_S, FirmwareConfig

from rhc_hil.argtypes import intrusion_threshold
from rhc_hil.campaign.orchestrate import default_workers
from rhc_hil.cli import build_parser
from rhc_hil.params import load_params

ROOT = Path(__file__).resolve().parents[1]
PARAMS = load_params()

# (document, the sentence's words as written there, what the code uses, the documented value).
# The words are matched with any run of white space between them (the documents wrap lines).
DOCUMENTED = [
    ("docs/operations.md", "`rhc-hil foxglove [--host 127.0.0.1] [--port 8765]`",
     lambda: (ns("foxglove").host, ns("foxglove").port), ("127.0.0.1", 8765)),
    ("README.md", "D = 0.56 s injected, figure-eight, 40 s",
     lambda: (ns("run").delay, ns("run").trajectory, ns("run").duration), (0.56, "eight", 40.0)),
    ("docs/guide.md", "`--intrusion-threshold N/WINDOW` (default 8/1s)",
     lambda: (INTRUSION_FAILURES, INTRUSION_WINDOW_S), intrusion_threshold("8/1s")),
    ("docs/protocol.md", "`--intrusion-threshold N/WINDOW` (default 8/1s)",
     lambda: (INTRUSION_FAILURES, INTRUSION_WINDOW_S), intrusion_threshold("8/1s")),
    ("docs/guide.md", "`--on-intrusion stop` (the default)",
     lambda: {ns(c).on_intrusion for c in ("run", "firmware", "controller")}, {"stop"}),
    ("docs/guide.md", "Modes: `robust` (the default)", lambda: {ns(c).mode for c in ("run", "controller")}, {"robust"}),
    ("docs/protocol.md", "the firmware's `--watchdog` (default 0.1 s)", lambda: (ns("firmware").watchdog, WATCHDOG_S),
     (0.1, 0.1)),
    ("docs/protocol.md", "2 ms at the default 500 Hz loop",
     lambda: (ns("firmware").rate, ns("run").firmware_rate), (500.0, 500.0)),
    ("docs/protocol.md", "With `--clock shared` (the default",
     lambda: {ns(c).clock for c in ("run", "controller")}, {"shared"}),
    ("docs/protocol.md", "`clear` (the default) sends ClearErrors", lambda: ns("controller").fault_recovery, "clear"),
    ("docs/operations.md", "a transmit queue of `--tx-queue` frames (default 32)", lambda: DEFAULT_TX_QUEUE, 32),
    ("docs/operations.md", "(default `rhc-ctl`, `rhc-drv`)",
     lambda: re.search(r"^ctl=(\S+); drv=(\S+);", (ROOT / "bus/netns-up.sh").read_text(), re.M).groups(),
     ("rhc-ctl", "rhc-drv")),
    ("docs/operations.md", "`RHC_HIL_VM_CPU` sets qemu's CPU model (default `max`)",
     lambda: re.search(r"RHC_HIL_VM_CPU:-(\w+)", (ROOT / "bus/vm/vcan-vm").read_text()).group(1), "max"),
    ("docs/results.md", "`[rhc] prediction_filter_ratio` (default 1.0)", lambda: PARAMS.rhc.prediction_filter_ratio,
     1.0),
    ("docs/campaigns.md", "`--workers N` (default: one per core; for HIL runs one per 2 cores)",
     lambda: (ns("campaign").workers, default_workers(), default_workers("run")),
     (None, os.cpu_count(), max(1, os.cpu_count() // 2))),
    ("docs/protocol.md", "At the defaults (h = 4, Ts = 0.1 s, D = 0.56 s)",
     lambda: (PARAMS.rhc.horizon, PARAMS.rhc.sample_time_s, ns("run").ts, ns("controller").ts, ns("run").delay),
     (4, 0.1, 0.1, 0.1, 0.56)),
    ("docs/cia402.md", "The default profile, `rhc`", lambda: ns("firmware").profile, "rhc"),
    ("docs/cia402.md", "every 0x1017 ms (100)", lambda: load_od(1)[0x1017].default, 100),
    ("docs/cia402.md", "2 (the EDS's) and 6 at the quick stop deceleration",
     lambda: load_od(1)[0x605A].default, 2),
    ("docs/cia402.md", "1 (the EDS's) a fault", lambda: load_od(1)[0x6007].default, 1),
]


def ns(command: str):
    """The parsed defaults of `rhc-hil COMMAND`."""
    return build_parser().parse_args([command])


def phrase_in(text: str, words: str) -> bool:
    return re.search(r"\s+".join(map(re.escape, words.split())), text) is not None


@pytest.mark.parametrize("document,words,used,documented", DOCUMENTED, ids=[row[1][:40] for row in DOCUMENTED])
def test_a_documented_default_is_the_one_the_code_uses(document, words, used, documented):
    assert phrase_in((ROOT / document).read_text(), words), f"{document} no longer says {words!r}"
    assert used() == documented


@pytest.mark.parametrize("command,config", [("firmware", FirmwareConfig), ("controller", ControllerConfig)])
def test_a_process_s_command_line_defaults_are_its_typed_config_s(command, config):
    parsed = vars(ns(command))
    compared = {f.name: (parsed[f.name], f.default) for f in dataclasses.fields(config)
                if f.name in parsed and f.default is not dataclasses.MISSING}
    assert len(compared) >= 20  # the options are the config's fields, by name
    assert {name: pair for name, pair in compared.items() if pair[0] != pair[1]} == {}


@pytest.mark.parametrize("command,config", [("firmware", Cia402Config), ("controller", Cia402ControllerConfig)])
def test_a_cia402_process_s_command_line_defaults_are_its_typed_config_s(command, config):
    parsed = vars(ns(command))
    compared = {f.name: (parsed[f.name], f.default) for f in dataclasses.fields(config) if f.name in parsed}
    assert len(compared) >= 10
    assert {name: pair for name, pair in compared.items() if pair[0] != pair[1]} == {}


# what `rhc-hil run` passes down to its processes: its own defaults, apart from the main job's
# (delay, duration, out) and the start, which is the trajectory's
RUN_OWN = {"delay", "duration", "out", "start"}


def test_rhc_hil_run_passes_its_processes_their_own_defaults():
    run = vars(ns("run"))
    compared = {}
    for config in (FirmwareConfig, ControllerConfig):
        for f in dataclasses.fields(config):
            name = "firmware_rate" if (config, f.name) == (FirmwareConfig, "rate") else f.name
            if name in run and name not in RUN_OWN and f.default is not dataclasses.MISSING:
                compared[f"{config.__name__}.{f.name}"] = (run[name], f.default)
    assert len(compared) >= 30
    assert {name: pair for name, pair in compared.items() if pair[0] != pair[1]} == {}


def test_ci_runs_the_readme_s_test_command():
    """.ci/run runs the README's second command (adding only --durations, which names the
    slowest tests in CI's output), each lane a statement of its own: under `set -e` a failure
    inside an && list does not end the script, and CI would pass a failed lane."""
    readme = (ROOT / "README.md").read_text()
    command = re.search(r"^# 2\. run the tests.*\n(.*)$", readme, re.M).group(1)
    readme_runs = [part.strip() for part in command.split("&&") if "pytest" in part]
    ci = (ROOT / ".ci/run").read_text()
    assert "set -euo pipefail" in ci
    ci_lines = [line for line in ci.splitlines() if line.startswith("python -m pytest")]
    assert all("&&" not in line and "||" not in line for line in ci_lines)
    ci_runs = [re.sub(r" --durations=\d+", "", line).strip() for line in ci_lines]
    assert readme_runs and ci_runs == readme_runs
