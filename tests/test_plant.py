"""The simulated robot has parameters of its own (firmware_sim/plant.toml), apart from the
controller's model of it: a model error shows as a mismatch, scored from the drive's side."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rhc_hil.firmware_sim.plant import PLANT_FILE, load_plant

from bench.spread import SCENARIOS
from rhc_hil.params import ConfigError, load_params
from tests.bounds import DRIVE_LOG_AGREE_M, scenario_bound, scenario_option
from tests.hil_helpers import tracking_from_bus, tracking_from_log

ROBOT = "[robot]\nmass_kg = 5.0\ninertia_kg_m2 = 0.05\ntrack_width_m = {track}\nwheel_radius_m = {radius}\n"
REPO = Path(__file__).resolve().parents[1]


def test_the_shipped_plant_is_the_controller_s_robot_read_from_its_own_file():
    model = load_params()
    assert PLANT_FILE.name == "plant.toml" and PLANT_FILE.parent.name == "firmware_sim"
    assert load_plant(model).robot == model.robot


@pytest.mark.parametrize("body,needle", [
    ("[robot]\nmass_kg = 5.0\n", "needs exactly"),
    ("[limits]\nv_max = 1.0\n", "holds [robot] alone"),
    (ROBOT.format(track=0.2, radius=0.03) + "wheel_diameter_m = 0.06\n", "check wheel_diameter_m"),
    (ROBOT.format(track=0.2, radius=-0.03), "must be a number > 0"),
    ("[robot\n", "plant file"),
])
def test_a_bad_plant_file_names_what_is_wrong(tmp_path, body, needle):
    path = tmp_path / "plant.toml"
    path.write_text(body)
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
        load_plant(load_params(), path)


def test_a_bad_plant_file_stops_a_run_before_anything_starts(tmp_path):
    path = tmp_path / "plant.toml"
    path.write_text("[robot]\nmass_kg = 5.0\n")
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--plant", str(path), "--duration", "2",
                           "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "plant file" in proc.stderr, proc.stderr
    assert not (tmp_path / "run" / "firmware.json").exists()


@pytest.mark.slow
def test_a_plant_5_percent_off_the_controller_s_model_shows_as_a_mismatch(tmp_path):
    """bench.spread's plant_off5: wheel radius and track width 5 % off the controller's model
    (bench/plants/off5.toml), scored from the drive's side."""
    plant = REPO / scenario_option("plant_off5", "--plant")
    assert load_plant(load_params(), plant).robot.wheel_radius_m == pytest.approx(1.05 * load_params().robot
                                                                                   .wheel_radius_m)
    out = tmp_path / "run"
    wall_minus_monotonic_s = time.time() - time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", *SCENARIOS["plant_off5"][1],
                           "--no-telemetry", "--record-bus", str(out / "capture.log"), "--out", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    controller = json.loads((out / "controller.json").read_text())
    assert summary["watchdog_trips_mid_run"] == 0 and summary["solver_failures"] == 0
    drive = tracking_from_bus(out / "capture.log", controller["start_monotonic_s"], wall_minus_monotonic_s)
    # the drive moved the robot it was given: beyond what the matched plant ever reads ...
    assert drive["rms_last10s_m"] > scenario_bound("clean", "rms_last10s_mm")
    # ... and the controller, with no integral action, holds the error it makes bounded
    assert drive["rms_last10s_m"] <= scenario_bound("plant_off5", "rms_last10s_mm")
    logged = tracking_from_log(out)
    # the two sides differed by 0.23-0.24 mm at this error (1.3 %) in those runs
    assert abs(logged["rms_last10s_m"] - drive["rms_last10s_m"]) <= DRIVE_LOG_AGREE_M + 0.02 * drive["rms_last10s_m"]
