"""The README's headline figures, one line per capability, generated from bench/results (each
line names the bench that measured it). Written by `python -m bench.report`."""

from __future__ import annotations

import statistics
from pathlib import Path

from bench.docblock import Block, marker

ROOT = Path(__file__).resolve().parents[1]
RESULTS = tuple(ROOT / "bench" / "results" / f"{name}.json" for name in (
    "repeat", "hil", "injection-combined", "khz", "cia402", "fleet", "attacks", "campaign_speedup", "mutants"))


def render(results: dict) -> str:
    """A line per capability, with its figure."""
    repeat, hil, combined = results["repeat"], results["hil"], results["injection-combined"]
    fleet, attacks, speedup, mutants = (results[n] for n in ("fleet", "attacks", "campaign_speedup", "mutants"))
    rms, run = repeat["spread"]["rms_mm"], repeat["command"]
    runs_100hz = [r for r in hil["rows"] if "error" not in r]
    beyond = max(r["overrun_share_over_sentinel"] for r in runs_100hz) * 100
    met = sum(1 for r in combined["combined"] if not r["missed"])
    knees = ", ".join(f"{variant} CAN at {k['robots']} robots ({k['limit']})" for variant, k in fleet["knee"].items())
    variants = sorted({"fd" if c["fd"] else "classic" for c in fleet["cases"]})
    most = max(c["robots"] for c in fleet["cases"])
    carried = [v for v in variants if v not in fleet["knee"]]
    keyed = [c for c in attacks["cases"] if "no key" not in c["case"]]
    taken = sum(c["moves_taken_beyond_the_controllers"] + c["moves_applied_not_sent_by_the_controller"] for c in keyed)
    caught, partial = mutants["counts"].get("caught", 0), mutants.get("partial_runs", [])
    khz = results["khz"]["headline"]
    canopen_runs = [r for r in results["cia402"]["runs"] if "error" not in r]
    fleet_run = results["cia402"].get("fleet") or {}
    fleet_cases = [c for c in fleet_run.get("cases", [])
                   if c["profile"] == "cia402" and "error" not in c and not c["failures"]]
    canopen_fleet = "".join(f"; {fleet_run['robots']} robots ({2 * fleet_run['robots']} drives) at "
                            f"{str(fleet_run['bitrate']).replace('k', ' k')}bit/s: {c['load_pct']:.0f} % bus load, "
                            f"the worst robot "
                            f"{c['worst_rms_m'] * 1e3:.2f} mm RMS over t >= 10 s" for c in fleet_cases)
    return "\n".join([
        f"- the main job (D = {run['delay_s']:g} s, Ts = {run['ts_s']:g} s, {run['duration_s']:g} s runs): "
        f"{rms['median']:.2f} mm RMS over t >= 10 s at the median, {rms['min']:.2f}-{rms['max']:.2f} over "
        f"{len(repeat['runs'])} runs (`bench.repeat`);",
        f"- at 100 Hz, {len(runs_100hz)} runs of both solvers: at most {beyond:.2f} % of the periods overran beyond "
        f"the sentinel's (`bench.hil`);",
        f"- the C controller at 1 kHz for {results['khz']['duration_s']:g} s: {khz['overrun_pct']:.2f} % of its "
        f"deadlines overran (its FIFO sentinel {khz['sentinel_overrun_pct']:.2f} %), {khz['rms_last10s_mm']:.2f} mm "
        f"RMS over the last 10 s (`bench.khz`);" if "error" not in khz else
        f"- the C controller at 1 kHz: failed, {khz['error']} (`bench.khz`);",
        f"- the controller as the CANopen master of two CiA 402 drives, on wheel odometry (D = 0.56 s): "
        f"{statistics.median(r['rms_last10s_mm'] for r in canopen_runs):.2f} mm RMS over the last 10 s at the median "
        f"of {len(canopen_runs)} runs{canopen_fleet} (`bench.cia402`);" if canopen_runs else
        "- the controller as the CANopen master of two CiA 402 drives: every run failed (`bench.cia402`);",
        f"- combined link impairments: {met} of {len(combined['combined'])} runs met "
        f"`{combined['combined_expect']}` (`bench.injection`);",
        f"- a fleet on a 500 kbit/s bus: the knee of {knees}; "
        + (f"{' and '.join(carried)} carries {most} within every bound " if carried else "")
        + "(`bench.fleet`);",
        f"- {len(keyed)} attacks on a keyed rig: {taken} of the attacker's moves taken (`bench.attacks`);",
        f"- campaigns: {speedup['speedup']:.2f}x on {speedup['cores']} joblib workers, identical figures "
        f"(`bench.campaign_speedup`);",
        f"- the suite: {caught} of {sum(mutants['counts'].values())} planted defects caught by its lanes "
        f"(`bench.mutants`: a whole run at {mutants['commit'][:7]}"
        + (f"; the new or moved ones in {len(partial)} runs since, the last at {partial[-1]['commit'][:7]}"
           if partial else "") + ")."])


BLOCK = Block("headlines", ROOT / "README.md",
              *marker("headlines", "python -m bench.report", "bench/results"), RESULTS, render)
