"""Campaigns for real: `rhc-hil campaign` as a separate process, joblib's worker processes,
and a Dask scheduler and workers started as their own OS processes on 127.0.0.1, one of
them killed mid-campaign."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rhc_hil.bus.connect import free_port

from rhc_hil.campaign.orchestrate import run_campaign
from rhc_hil.campaign.plan import CampaignError, campaign_from, load_campaign
from rhc_hil.sim_spec import SimSpec, SpecError, run_simulation

DASK = Path(sys.executable).with_name("dask")
EIGHT_RUNS = """
kind = "simulate"
metrics = ["rms_position_error_m", "max_position_error_m", "solver_failures"]
expect = "rms<=5cm"
[base]
duration_s = 14
[grid]
delay_s = [0.1, 0.56]
delay_mismatch = [-0.2, 0.0, 0.2, 0.4]
"""


def campaign_cli(*argv: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", "campaign", *argv], capture_output=True, text=True,
                          timeout=timeout, env=env)


def rows(folder: Path) -> list[dict]:
    with (folder / "results.csv").open() as handle:
        return list(csv.DictReader(handle))


class DaskCluster:
    """`dask scheduler` and `dask worker`s as OS processes, everything on 127.0.0.1 with no
    dashboard; each worker without a nanny, so that a killed worker stays dead."""

    def __init__(self, workers: int, scratch: Path) -> None:
        port = free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        self.scheduler = subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                           "--no-dashboard", "--no-show"], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL)
        self.workers = [subprocess.Popen([str(DASK), "worker", self.address, "--host", "127.0.0.1", "--nthreads", "1",
                                          "--no-nanny", "--no-dashboard", "--name", f"w{i}", "--local-directory",
                                          str(scratch)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                        for i in range(workers)]
        from distributed import Client

        with Client(self.address, timeout=30) as client:
            client.wait_for_workers(workers, timeout=60)

    def close(self) -> None:
        for proc in [*self.workers, self.scheduler]:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@pytest.fixture
def cluster(tmp_path):
    made = DaskCluster(2, tmp_path / "dask-scratch")
    yield made
    made.close()


def test_the_same_campaign_on_joblib_and_on_a_dask_cluster_gives_identical_metrics(tmp_path, cluster):
    file = tmp_path / "eight.toml"
    file.write_text(EIGHT_RUNS)
    here = campaign_cli(str(file), "--out", str(tmp_path / "joblib"), "--workers", "2")
    there = campaign_cli(str(file), "--out", str(tmp_path / "dask"), "--scheduler", cluster.address)
    assert here.returncode == 0, here.stderr
    assert there.returncode == 0, there.stderr
    assert "8 done" in here.stderr and "Dask cluster" in there.stderr
    metrics = ("rms_position_error_m", "max_position_error_m", "solver_failures")
    ours = {r["id"]: tuple(r[m] for m in metrics) for r in rows(tmp_path / "joblib")}
    theirs = {r["id"]: tuple(r[m] for m in metrics) for r in rows(tmp_path / "dask")}
    assert len(ours) == 8 and ours == theirs
    # and each run's summary.json, written where the run ran, to the last digit
    for run_id in ours:
        summaries = [json.loads((tmp_path / side / "runs" / run_id / "summary.json").read_text())
                     for side in ("joblib", "dask")]
        assert summaries[0]["rms_position_error_m"] == summaries[1]["rms_position_error_m"]
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "dask" / "results.parquet").to_pylist()
    assert [r["id"] for r in table] == sorted(ours)
    assert all(float(r["rms_position_error_m"]) < 0.05 for r in table)


def test_a_dask_worker_killed_mid_campaign_loses_no_run_and_repeats_none(tmp_path, cluster):
    file = tmp_path / "long.toml"
    # runs of over a second each (6000 steps), so that the kill lands among them
    file.write_text('kind = "simulate"\nrepeats = 2\n[base]\nduration_s = 600\n'
                    '[grid]\ndelay_s = [0.0, 0.3, 0.56]\n')
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "campaign", str(file), "--out", str(out),
                             "--scheduler", cluster.address], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(out.glob("runs/*/row.json"))) < 2:
        time.sleep(0.05)
    finished_before_the_kill = len(list(out.glob("runs/*/row.json")))
    cluster.workers[0].send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert 2 <= finished_before_the_kill < 6  # the kill came mid-campaign
    ids = [r["id"] for r in rows(out)]
    assert sorted(ids) == sorted(f"{cell:04d}-{r}" for cell in range(3) for r in range(2))  # each once
    assert all(r["status"] == "done" for r in rows(out))


def test_ctrl_c_stops_the_workers_keeps_what_ended_and_a_rerun_goes_on(tmp_path):
    file = tmp_path / "long.toml"
    file.write_text('kind = "simulate"\n[base]\nduration_s = 600\n[grid]\ndelay_s = [0.0, 0.1, 0.2, 0.3]\n')
    out = tmp_path / "out"
    # started with SIGINT ignored, as a background job's children are: Ctrl-C must still stop it
    proc = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "campaign", str(file), "--out", str(out),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(out.glob("runs/*/row.json")):
        time.sleep(0.05)
    workers = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert workers  # joblib's worker processes
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err, err
    ended = rows(out)
    assert 1 <= len(ended) < 4 and all(r["status"] == "done" for r in ended)
    # the workers and joblib's resource trackers end with it (they see their pipe close)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and [pid for pid in workers if Path(f"/proc/{pid}").exists()]:
        time.sleep(0.1)
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists()]  # none left behind
    again = campaign_cli(str(file), "--out", str(out), "--workers", "2")
    assert again.returncode == 0 and f"4 done ({len(ended)} of them before)" in again.stderr


@pytest.mark.parametrize("on", ["joblib", "dask"])
def test_a_run_that_fails_is_tried_again_then_recorded_failed_with_its_reason(tmp_path, on, request):
    config = tmp_path / "tuned.toml"
    config.write_text("[rhc]\nhorizon = 6\n")
    campaign = campaign_from({"kind": "simulate", "base": {"duration_s": 12.0},
                              "grid": {"config": [str(config)], "delay_s": [0.1, 0.3]}})
    config.unlink()  # checked when planned, gone when run: each run's spec fails in its worker
    scheduler = request.getfixturevalue("cluster").address if on == "dask" else None
    result = run_campaign(campaign, tmp_path / "out", workers=None if scheduler else 2, scheduler=scheduler,
                          figures=False)
    assert (result.done, result.failed) == (0, 2)
    failed = rows(tmp_path / "out")
    assert [r["status"] for r in failed] == ["failed", "failed"]
    assert all(r["attempts"] == "2" and "SpecError" in r["error"] and "tuned.toml" in r["error"] for r in failed)


@pytest.mark.parametrize("text,named", [
    ('kind = "simulate"\nrepeat = 2\n', "repeat"),                       # a key the schema does not know
    ('kind = "hil"\n', "kind"),
    ('kind = "simulate"\n[grid]\ndelay = [0.1]\n', "delay"),             # not a field of a run
    ('kind = "simulate"\n[grid]\ndelay_s = 0.1\n', "grid.delay_s"),      # not a list
    ('kind = "simulate"\n[grid]\ndelay_s = [0.1, -1.0]\n', "delay_s"),   # a value the run refuses
    ('kind = "simulate"\n[base]\n"rhc.horizon" = 0\n', "rhc.horizon"),
    ('kind = "simulate"\nexpect = "rms<=5parsecs"\n', "expect"),
    ('kind = "simulate"\n[random]\nseed = 1\ndraws = 3\nfields = { delay_s = { uniform = [0.5, 0.1] } }\n',
     "delay_s"),
    ('kind = "simulate"\n[base]\ndelay_s = 0.1\n[grid]\ndelay_s = [0.2]\n', "delay_s"),
    ('kind = "simulate"\n[base\n', "not TOML"),
    ('kind = "run"\n[base]\nout = "x"\n', "out: a campaign sets it"),
    ('kind = "run"\n[grid]\ndelay = [0.1, -1]\n', "delay (--delay)"),
    ('kind = "run"\n[base]\nbogus = 1\n', "bogus: not an option of rhc-hil run"),
    ('kind = "run"\n[base]\n"rhc.horizon" = 0\n', "rhc.horizon"),            # a key the parameter file refuses
    ('kind = "run"\n[grid]\n"rhc.bogus" = [1]\n', "rhc.bogus"),
    ('kind = "run"\n[base]\nrobots = 2\nnode = 3\n', "does not take --node"),
    ('kind = "run"\nmetrics = ["step_time_us_p50"]\n', "step_time_us_p50 is not a figure of a run run"),
    ('kind = "simulate"\nrepeats = 1000\n[grid]\ndelay_s = [' + ", ".join(["0.1"] * 101) + "]\n", "101000 runs"),
])
def test_a_bad_campaign_file_is_one_line_naming_the_key_and_exit_2(tmp_path, text, named):
    file = tmp_path / "bad.toml"
    file.write_text(text)
    proc = campaign_cli(str(file), "--out", str(tmp_path / "out"), timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rhc-hil: error: ") and named in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()  # nothing ran


def test_a_rerun_skips_finished_runs_and_a_changed_file_is_refused_unless_restarted(tmp_path):
    file = tmp_path / "c.toml"
    file.write_text('kind = "simulate"\n[base]\nduration_s = 12\n[grid]\ndelay_s = [0.1, 0.3, 0.5]\n')
    out = tmp_path / "out"
    assert campaign_cli(str(file), "--out", str(out), "--workers", "1").returncode == 0
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}
    again = campaign_cli(str(file), "--out", str(out), "--workers", "1")
    assert again.returncode == 0 and "3 done (3 of them before)" in again.stderr
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")} == stamps  # nothing ran again
    (out / "runs" / "0001-0" / "row.json").unlink()  # as if it had been cut short
    third = campaign_cli(str(file), "--out", str(out), "--workers", "1")
    assert "3 done (2 of them before)" in third.stderr
    file.write_text(file.read_text().replace("0.5]", "0.7]"))
    changed = campaign_cli(str(file), "--out", str(out))
    assert changed.returncode == 2 and "--restart" in changed.stderr and len(changed.stderr.splitlines()) == 1
    restarted = campaign_cli(str(file), "--out", str(out), "--restart", "--workers", "1")
    assert restarted.returncode == 0 and "3 done (0 of them before)" in restarted.stderr
    assert [r["delay_s"] for r in rows(out)] == ["0.1", "0.3", "0.7"]


def test_a_missed_expect_exits_1_and_plot_draws_the_heatmap_again(tmp_path):
    file = tmp_path / "tight.toml"
    file.write_text('kind = "simulate"\nexpect = "rms<=1um"\n[base]\nduration_s = 12\n'
                    '[grid]\ndelay_s = [0.1, 0.5]\ndelay_mismatch = [0.0, 0.3]\n')
    out = tmp_path / "out"
    proc = campaign_cli(str(file), "--out", str(out), "--workers", "2", "--figures")
    assert proc.returncode == 1 and "4 missed their expect" in proc.stderr, proc.stderr
    assert all("rms<=1um missed" in r["expect_missed"] for r in rows(out))
    figure = out / "heatmap-rms_position_error_m-delay_s-delay_mismatch.png"
    assert figure.stat().st_size > 10_000
    figure.unlink()
    again = campaign_cli("--plot", str(out), "--x", "delay_mismatch", "--y", "delay_s")
    assert again.returncode == 0 and (out / "heatmap-rms_position_error_m-delay_mismatch-delay_s.png").exists()
    wrong = campaign_cli("--plot", str(out), "--x", "horizon")
    assert wrong.returncode == 2 and "not a swept field" in wrong.stderr
    empty = campaign_cli("--plot", str(tmp_path))
    assert empty.returncode == 2 and "holds no campaign" in empty.stderr


@pytest.mark.slow  # real-time processes: in the serial lane, away from the unit lane's timing tests
def test_a_hil_campaign_runs_real_runs_side_by_side_each_on_a_bus_of_its_own(tmp_path):
    """Two HIL runs at once (kind "run": rhc_hil.run.run in each worker), each with its drive
    and controller as OS processes on a fallback bus of its own, even where the environment
    names a bus for every run (CAN_INTERFACE, as vcan0 would be)."""
    import os

    from rhc_hil.bus.connect import start_fallback_server

    file = tmp_path / "hil.toml"
    file.write_text('kind = "run"\nmetrics = ["latency_measured_s", "rms_position_error_last10s_m"]\n'
                    '[base]\nduration = 4\n"rhc.horizon" = 6\n[grid]\ndelay = [0.1, 0.3]\n')
    port = free_port()
    common = start_fallback_server(port)
    try:
        proc = campaign_cli(str(file), "--out", str(tmp_path / "out"), "--workers", "2",
                            env={**os.environ, "CAN_INTERFACE": "remote", "CAN_CHANNEL": f"127.0.0.1:{port}"})
    finally:
        common.terminate()
        common.wait(timeout=10)
    assert proc.returncode == 0, proc.stderr
    ran = rows(tmp_path / "out")
    assert [r["status"] for r in ran] == ["done", "done"]
    for row in ran:  # each measured the delay its own drive held, not the other's
        assert float(row["delay"]) <= float(row["latency_measured_s"]) < float(row["delay"]) + 0.1
        folder = tmp_path / "out" / "runs" / row["id"]
        controller, drive = (json.loads((folder / f"{who}.json").read_text()) for who in ("controller", "firmware"))
        # its drive saw its own controller's frames and nobody else's: no bus was shared
        assert 0 < drive["frames_seen"] <= sum(controller["frames_sent"].values())
        assert controller["horizon"] == 6  # the campaign's parameter key, read by the run's controller


def test_a_hil_run_reads_its_parameter_keys_over_its_own_file_and_nothing_is_written_to_check_them(tmp_path):
    import tomllib

    from rhc_hil.campaign.plan import run_spec_of
    from rhc_hil.params import load_params

    user = tmp_path / "user.toml"
    user.write_text("[rhc]\nhorizon = 6\nprediction_filter_ratio = 0.8\n[robot]\nmass_kg = 7.0\n")
    fields = {"config": str(user), "rhc.horizon": 8, "robot.track_width_m": 0.25, "delay": 0.2}
    checked = run_spec_of(fields, str(tmp_path / "checked"))
    assert checked.controller.config == str(user) and not (tmp_path / "checked").exists()
    spec = run_spec_of(fields, str(tmp_path / "run"), write_config=True)
    written = tmp_path / "run" / "params.toml"
    assert spec.controller.config == spec.drive.config == str(written)
    assert tomllib.loads(written.read_text()) == {"rhc": {"horizon": 8, "prediction_filter_ratio": 0.8},
                                                  "robot": {"mass_kg": 7.0, "track_width_m": 0.25}}
    params = load_params(written)
    assert (params.rhc.horizon, params.rhc.prediction_filter_ratio, params.robot.mass_kg,
            params.robot.track_width_m) == (8, 0.8, 7.0, 0.25)
    assert spec.drive.delay == 0.2


def test_the_printed_schema_is_a_valid_json_schema_that_refuses_a_bad_file():
    from jsonschema import Draft202012Validator

    proc = campaign_cli("--schema", timeout=60)
    assert proc.returncode == 0
    schema = json.loads(proc.stdout)
    Draft202012Validator.check_schema(schema)
    validator = Draft202012Validator(schema)
    assert validator.is_valid({"kind": "simulate", "grid": {"delay_s": [0.1], "rhc.horizon": [4, 6]}})
    assert not validator.is_valid({"kind": "simulate", "grid": {"delay_s": 0.1}})


def test_seeded_draws_repeat_with_their_seed_and_only_with_it():
    def draws(seed: int) -> list[dict]:
        campaign = campaign_from({"kind": "simulate", "random": {"seed": seed, "draws": 5, "fields": {
            "delay_s": {"uniform": [0.0, 0.8]}, "rhc.horizon": {"integers": [2, 8]},
            "trajectory": {"choice": ["eight", "circle"]}}}})
        return [run.varied for run in campaign.runs]

    assert draws(3) == draws(3) and draws(3) != draws(4)
    assert all(0.0 <= d["delay_s"] <= 0.8 and 2 <= d["rhc.horizon"] <= 8 for d in draws(3))


def test_a_spec_runs_as_the_command_line_does_and_refuses_bad_fields(tmp_path):
    spec = SimSpec(delay_s=0.3, delay_mismatch=0.2, duration_s=12.0)
    assert spec.plant_delay == pytest.approx(0.36)
    summary = run_simulation(spec).summary
    cli = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "simulate", "--delay", "0.3", "--plant-delay", "0.36",
                          "--duration", "12", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["rms_position_error_m"] == pytest.approx(
        summary["rms_position_error_m"], rel=1e-9)
    for bad, named in [({"mode": "fast"}, "mode"), ({"duration_s": 0.0}, "duration_s"),
                       ({"plant_delay_s": 0.1, "delay_mismatch": 0.1}, "plant_delay_s"),
                       ({"start": (0.0, 1.0)}, "start"), ({"params": {"rhc.nothing": 1}}, "rhc.nothing"),
                       ({"params": {"horizon": 4}}, "horizon"), ({"trajectory": "spiral"}, "spiral"),
                       ({"solver": "codegen", "mode": "paper"}, "codegen"), ({"reverse": 1}, "reverse"),
                       ({"trajectory": 8}, "trajectory")]:
        with pytest.raises(SpecError, match=named):
            SimSpec(**bad)
    with pytest.raises(CampaignError, match="cannot read"):
        load_campaign(tmp_path / "missing.toml")


ROOT = Path(__file__).resolve().parents[1]


def test_the_documented_file_and_the_shipped_examples_are_campaigns():
    import re
    import tomllib

    text = (ROOT / "docs" / "campaigns.md").read_text()
    documented = re.search(r"## The file\n\n```toml\n(.*?)```", text, re.S).group(1)
    campaign = campaign_from(tomllib.loads(documented), source="docs/campaigns.md")
    assert len(campaign.runs) == 2 * 3 * 2 * 20  # grid x cells x draws
    for example in sorted((ROOT / "examples").glob("*.toml")):
        assert load_campaign(example).runs

