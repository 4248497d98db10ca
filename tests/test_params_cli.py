"""Parameter files and the offline command line: one-line errors, the promised outputs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from rhc_hil.cli import main
from rhc_hil.params import ConfigError, load_params
from tests.bounds import OFFLINE_FIGURES_M, OFFLINE_REL_TOL

REQUIRED_COLUMNS = "t,x,y,theta,x_ref,y_ref,theta_ref,e1,e2,e3,v,w,wheel_left,wheel_right".split(",")
REQUIRED_SUMMARY = ["rms_position_error_m", "max_position_error_m", "constraint_violations", "solver_failures",
                    "step_time_us_p50", "step_time_us_p99"]


def test_defaults_are_section_5_2_and_eq_54():
    p = load_params()
    assert (p.robot.mass_kg, p.robot.inertia_kg_m2, p.robot.track_width_m, p.robot.wheel_radius_m) == (5, .05, .2, .03)
    assert (p.rhc.sample_time_s, p.rhc.horizon, p.rhc.q, p.rhc.r) == (0.1, 4, (4, 40, .1), (.001, .001))
    assert (p.limits.v_max, p.limits.w_max) == (0.5, 5.0)
    assert p.limits.wheel_speed_max == pytest.approx(p.limits.v_max / p.robot.wheel_radius_m)


@pytest.mark.parametrize("body,needle", [
    ("[rhc]\nhorizn = 4\n", "unknown key rhc.horizn"),
    ("[rhcc]\nhorizon = 4\n", "unknown section [rhcc]"),
    ("[rhc]\nhorizon = 'four'\n", "rhc.horizon must be an integer"),
    ("[rhc]\na_r = [0.65, 1.5, 0.65]\n", "rhc.a_r[1] must be in (0, 1)"),
    ("[limits]\nv_max = -1\n", "limits.v_max must be > 0"),
    ("[rhc\n", "not valid TOML"),
])
def test_bad_config_names_the_key(tmp_path, body, needle):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_cli_bad_config_is_one_line_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[rhc]\nmode = 'fast'\n")
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "simulate", "--config", str(path),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "rhc.mode" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv,needle", [
    (["--delay", "-1"], "--delay"), (["--start", "1,2"], "--start"), (["--trajectory", "nope"], "unknown trajectory")])
def test_cli_bad_values(tmp_path, capsys, argv, needle):
    try:
        code = main(["simulate", "--out", str(tmp_path), "--duration", "1", *argv])
    except SystemExit as exc:  # argparse's own one-line usage error
        code = exc.code
    assert code == 2
    assert needle in capsys.readouterr().err


def test_simulate_writes_log_summary_and_figures(tmp_path):
    assert main(["simulate", "--trajectory", "circle", "--delay", "0.56", "--duration", "12", "--out",
                 str(tmp_path), "--figures"]) == 0
    with (tmp_path / "log.csv").open() as handle:
        reader = csv.DictReader(handle)
        rows = list(reader)
    assert set(REQUIRED_COLUMNS) <= set(reader.fieldnames)
    assert len(rows) == 121  # 12 s at Ts = 0.1 s, both ends
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(REQUIRED_SUMMARY) <= set(summary)
    for name in ("path.png", "inputs.png", "errors.png", "torques.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_simulate_with_wheel_dynamics_still_tracks(tmp_path):
    assert main(["simulate", "--trajectory", "eight", "--duration", "20", "--wheel-dynamics",
                 "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    # PI wheel loops (~60 rad/s bandwidth) lag the kinematic plant slightly: deterministic, so
    # held to its exact figure
    assert summary["rms_position_error_m"] == pytest.approx(OFFLINE_FIGURES_M[("eight-wheel-dynamics", "robust", 0.0)],
                                                            rel=OFFLINE_REL_TOL)


def test_the_console_script_runs_a_bench_from_the_repository(tmp_path):
    """`rhc-hil bench NAME` as the manual gives it: the console script does not put the working
    directory on the path (python -m would), so it finds bench/ itself."""
    from pathlib import Path

    script = Path(sys.executable).with_name("rhc-hil")
    if not script.exists():
        pytest.skip(f"no console script beside {sys.executable}")
    root = Path(__file__).resolve().parents[1]
    for cwd in (root, tmp_path):  # from the checkout, and from anywhere with this editable install
        done = subprocess.run([str(script), "bench", "controller", "--help"], cwd=cwd, capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0 and "python -m bench.controller" in done.stdout, done.stderr
