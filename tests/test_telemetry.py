"""Zenoh telemetry during real HIL runs: separate OS processes, real Zenoh, no mocks."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator
from rhc_hil.bus.connect import free_port, start_fallback_server

from bench.foxglove import message_class
from rhc_hil.telemetry.schemas import SCHEMAS, schema_name
from tests.bounds import LOST_WITHIN_S, RATE_TOL
from tests.hil_helpers import distance_to_path, rhc_hil

pytestmark = pytest.mark.slow
HERE = Path(__file__).parent
NOMINAL_RATE_HZ = 10.0   # default telemetry rate = the control rate 1/Ts (controller), 10 Hz (firmware)


def _run_args(out: Path, duration: float, *extra: str) -> list[str]:
    return [sys.executable, "-m", "rhc_hil.cli", "run", "--duration", str(duration), "--out", str(out), *extra]


def _rate(samples: list[dict]) -> float:
    times = sorted(s["payload"]["t"] for s in samples)
    return (len(times) - 1) / (times[-1] - times[0])


@pytest.fixture(scope="module")
def observed_run(tmp_path_factory):
    """One 12 s run heard by a plain Zenoh subscriber (tests/plain_zenoh_check.py, no rhc-hil
    code) and by `rhc-hil record` at once, with a second `rhc-hil run` of its own beside it on
    the same host and Zenoh network: (run folder, the subscriber's report, the MCAP file, the
    recorder's counts, the second run's folder)."""
    base = tmp_path_factory.mktemp("observed")
    report, mcap_path = base / "plain.json", base / "telemetry.mcap"
    checker = subprocess.Popen([sys.executable, str(HERE / "plain_zenoh_check.py"), "11", str(report)])
    recorder = rhc_hil("record", "--out", str(mcap_path), "--duration", "13", stdout=subprocess.PIPE, text=True)
    beside = subprocess.Popen(_run_args(base / "beside", 12, "--no-figures"), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        run = subprocess.run(_run_args(base / "run", 12), capture_output=True, text=True, timeout=120)
        checker.wait(timeout=60)
        counts = json.loads(recorder.communicate(timeout=60)[0])["messages"]
        beside_err = beside.communicate(timeout=60)[1]
    finally:
        for proc in (checker, recorder, beside):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert run.returncode == 0, run.stderr
    assert beside.returncode == 0, beside_err
    return base / "run", json.loads(report.read_text()), mcap_path, counts, base / "beside"


def test_plain_zenoh_subscriber_sees_every_field_at_the_control_rate(observed_run):
    run, data, _, _, beside = observed_run
    robot = json.loads((run / "summary.json").read_text())["robot"]
    other = json.loads((beside / "summary.json").read_text())["robot"]
    # each run publishes under a name of its own; the one beside was heard too, apart
    assert robot.startswith("robot1-") and other.startswith("robot1-") and robot != other
    assert any(s["key"].startswith(f"rhc/{other}/") for s in data["samples"])
    by_key: dict[str, list] = {}
    for sample in data["samples"]:
        by_key.setdefault(sample["key"], []).append(sample)
    assert {f"rhc/{robot}/controller/state", f"rhc/{robot}/firmware/state", f"rhc/{robot}/controller/health",
            f"rhc/{robot}/firmware/health"} <= set(by_key)
    assert all(s["encoding"] == "application/json" for s in data["samples"])
    # every payload, stale or not, against the schema it names, with a real JSON Schema validator
    validators = {schema_name(*k): Draft202012Validator(v) for k, v in SCHEMAS.items()}
    for sample in data["samples"]:
        validators[sample["payload"]["schema"]].validate(sample["payload"])
    ctrl = [s for s in by_key[f"rhc/{robot}/controller/state"] if not s["payload"]["stale"]]
    for sample in ctrl:
        p = sample["payload"]
        assert p["schema"] == "rhc-hil.controller.state.v4"
        assert all(isinstance(p["pose"][k], float) for k in ("x", "y", "theta"))
        assert all(isinstance(p["ref"][k], float) for k in ("x", "y", "theta"))
        assert len(p["error"]) == 3 and all(isinstance(e, float) for e in p["error"])
        assert isinstance(p["cmd"]["v"], float) and isinstance(p["wheels"]["left"], float)
        assert isinstance(p["qp"]["status"], str) and isinstance(p["qp"]["iterations"], int)
        assert isinstance(p["latency"]["delay_s"], float) and isinstance(p["latency"]["d"], int)
        assert isinstance(p["overruns"], int)
    fw = by_key[f"rhc/{robot}/firmware/state"]
    for sample in fw:
        p = sample["payload"]
        assert p["schema"] == "rhc-hil.firmware.state.v4" and isinstance(p["state"], str)
        assert isinstance(p["torques"]["left"], float) and isinstance(p["faults"], int)
    for samples in (ctrl, fw):  # this run's own, not the one beside it as well
        assert abs(_rate(samples) - NOMINAL_RATE_HZ) <= RATE_TOL * NOMINAL_RATE_HZ
    assert {f"rhc/{robot}/controller", f"rhc/{robot}/firmware"} <= {t["key"] for t in data["tokens"]}
    assert data["config"] and data["config"][0]["params"]["rhc"]["horizon"] == 4


def test_monitor_marks_killed_firmware_lost_and_controller_holds(tmp_path):
    port = free_port()
    server = start_fallback_server(port)
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    monitor = rhc_hil("monitor", "--json", "--duration", "60", stdout=subprocess.PIPE, text=True)
    time.sleep(1.0)
    firmware = rhc_hil("firmware", *bus, "--start=-0.4,0.1,0")
    controller = rhc_hil("controller", *bus, "--trajectory", "eight", "--out", str(tmp_path))
    try:
        time.sleep(5.0)  # both up, and the controller driving
        firmware.kill()
        killed_at = time.time()
        time.sleep(LOST_WITHIN_S + 0.5)
        monitor.send_signal(signal.SIGINT)  # it prints what it saw, as on Ctrl-C
        report = json.loads(monitor.communicate(timeout=60)[0])
        controller.send_signal(signal.SIGTERM)
        controller.wait(timeout=30)
    finally:
        for proc in (firmware, controller, server):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    lost = [e for e in report["events"] if e["process"] == "firmware" and not e["alive"]]
    assert lost and lost[0]["time"] - killed_at <= LOST_WITHIN_S
    assert report["robots"]["robot1"]["controller"]["alive"]
    summary = json.loads((tmp_path / "controller.json").read_text())
    assert summary["stale_periods"] > 0  # no pose: the controller held with zero wheel speeds
    rows = (tmp_path / "log.csv").read_text().splitlines()
    header = rows[0].split(",")
    last = dict(zip(header, rows[-1].split(","), strict=False))
    assert last["stale"] == "1" and float(last["v"]) == 0.0 and float(last["w"]) == 0.0


def test_mcap_recording_reads_back_and_plots(observed_run, tmp_path):
    from mcap.reader import make_reader

    run, _, mcap_path, counts, _ = observed_run
    with mcap_path.open("rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        by_topic = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert by_topic == counts
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            if channel.topic.startswith("rhc/") or channel.message_encoding == "json":
                assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
            else:  # the Foxglove views in its well-known schemas
                assert (channel.message_encoding, schema.encoding) == ("protobuf", "protobuf")
                assert schema.name.startswith("foxglove.")
        robot = json.loads((run / "summary.json").read_text())["robot"]
        host = f"/host-{robot.split('-', 1)[1]}/lateness"  # the run's sentinel, beside its robot
        assert {f"/{robot}/scene", f"/{robot}/frame", f"/{robot}/pose", f"/{robot}/tracking", host} <= set(counts)
        read, last_scene, log_lines, lateness = 0, None, [], []
        for schema, channel, message in reader.iter_messages():
            read += 1
            if channel.message_encoding == "protobuf":  # decodes with the descriptors the file holds
                decoded = message_class(schema.name, schema.data).FromString(message.data)
                if channel.topic == f"/{robot}/scene" and decoded.entities:
                    last_scene = decoded
                elif channel.topic == "/log":
                    log_lines.append((decoded.name, decoded.message))
            else:
                Draft202012Validator(json.loads(schema.data)).validate(json.loads(message.data))
                if channel.topic == host:
                    lateness.append(json.loads(message.data)["lateness_max_us"])
    assert read == sum(counts.values())
    # as the live bridge: the processes' comings (the recording ends before the run does), and
    # the host's lateness once a second
    assert {(f"{robot}/{p}", f"{p} joined") for p in ("controller", "firmware")} <= set(log_lines)
    assert len(lateness) >= 8 and all(0.0 <= us < 1e6 for us in lateness)
    # the scene's driven trail lies on the path the controller's log shows (the drive's poses
    # at 10 Hz against the poses the controller used at 10 Hz: the same path, sampled apart;
    # a 5 cm chord on the eight's tightest turn is within 1 mm of it, and Pose is in whole mm)
    (entity,) = last_scene.entities
    trail = [(p.x, p.y) for p in entity.lines[0].points]
    with (run / "log.csv").open() as handle:
        logged = [(float(r["x"]), float(r["y"])) for r in csv.DictReader(handle) if r["stale"] == "0"]
    assert len(trail) > 50
    assert max(distance_to_path(point, logged) for point in trail) <= 0.005
    # and the whole reference path, which the recorder asked the controller for: the robot's
    # last pose on it (the run's tracking bound is millimetres; 1 cm as the live test's)
    path = [(p.x, p.y) for p in entity.lines[2].points]
    assert len(path) > 100 and distance_to_path(trail[-1], path) <= 0.01
    # it holds the run beside too: a plot names the robot it draws, or is refused in one line
    refused = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "plot", str(mcap_path)], capture_output=True,
                             text=True, timeout=120)
    assert refused.returncode == 2 and robot in refused.stderr and refused.stderr.count("\n") == 1
    from rhc_hil.telemetry.record import rows_from_mcap

    assert 0 < len(rows_from_mcap(mcap_path, robot)) <= counts[f"rhc/{robot}/controller/state"]  # its own only
    plot = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "plot", str(mcap_path), "--robot", robot, "--out",
                           str(tmp_path / "plots")], capture_output=True, text=True, timeout=120)
    assert plot.returncode == 0, plot.stderr
    assert (tmp_path / "plots" / "path.png").stat().st_size > 1000


def test_bad_zenoh_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ 12 ] }")
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "monitor", "--json", "--duration", "1",
                           "--zenoh-config", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "zenoh config" in proc.stderr


def test_the_monitor_shows_the_bus_load_under_its_robots_and_not_as_a_robot():
    from rhc_hil.telemetry.monitor import bus_line, render

    state = {"load_pct": 41.5, "load_pct_last_window": 44.0, "load_pct_window_max": 52.0, "frames": 1000,
             "dropped": 3, "queue_delay_us_p99_worst": 812.0, "bitrate": 500000.0, "data_bitrate": None}
    other = {**state, "load_pct": 12.0, "dropped": 0}
    snapshot = {"robots": {"robot1": {}, "bus-a1": {"wire": {"alive": True, "last_state": state}},
                           "bus-b2": {"wire": {"alive": False, "last_state": other}}}}
    first, second = bus_line(snapshot).splitlines()  # a line per bus: two runs' buses, apart
    assert first.startswith("bus-a1") and "41.5 %" in first and "44.0 %" in first and "dropped 3" in first
    assert "812 us" in first and second.startswith("bus-b2") and "12.0 %" in second and "LOST" in second
    assert render(snapshot).row_count == 1  # robot1 only
    sentinel = {"lateness_s_max": 0.0042, "periods": 120, "overruns": 2}
    snapshot["robots"]["host-a1"] = {"sentinel": {"alive": True, "last_state": sentinel}}
    host = bus_line(snapshot).splitlines()[-1]
    assert host.startswith("host-a1 sentinel") and "4.2 ms" in host and "2 of 120" in host
    assert render(snapshot).row_count == 1  # the host is no robot either
    assert bus_line({"robots": {"robot1": {}}}) is None


def test_the_monitor_shows_each_process_s_refused_frames_and_their_commonest_cause():
    from rich.console import Console

    from rhc_hil.telemetry.monitor import refused, render

    firmware = {"alive": True, "last_health": {"refusals_by_cause": {"mac": 12, "e2e": 3, "rate": 0},
                                               "intrusion": True}}
    controller = {"alive": True, "last_health": {"refusals_by_cause": {}, "intrusion": False}}
    assert refused(firmware) == "[red]15 (mac 12, ...) intrusion[/]"
    assert refused(controller) == "0" and refused({"alive": True}) == "-"
    console = Console(record=True, width=200)
    console.print(render({"robots": {"robot1": {"controller": controller, "firmware": firmware}}}))
    assert "0 / 15 (mac 12, ...) intrusion" in console.export_text()
