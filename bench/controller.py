"""Benchmark of the controller step: ours in Python (OSQP, set up once), ours in generated C
(`rhc-hil codegen`, called through cffi), cvxpy (rebuilt every step) and a CasADi/IPOPT
nonlinear MPC, all in one run and in the same closed loop. acados (the same NMPC by SQP-RTI,
bench/acados_nmpc.py) is an optional column: its wheel is installed into a folder of its own
on first use, and where that fails the column is skipped and says why.

    python -m bench.controller [--quick] [--no-acados]

It prints a table and writes bench/results/controller.json. Timings are medians and p99
over the steps of one closed-loop run on the figure-eight at D = 0.56 s. The ratios that
matter are taken side by side, step after step, in that one run (the machine is shared and
noisy): OSQP's own Python calls on each step's QP (the floor), and the compiled step and acados
on each step's pose, all right after our step and outside its timing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import osqp
from rhc_hil.controller.base import StepResult, TrackingController, timed_step
from rhc_hil.controller.error_model import tracking_error
from rhc_hil.controller.qp import QpSolution
from rhc_hil.controller.rhc import RecedingHorizonController
from rhc_hil.controller.trajectory_file import make_trajectory
from rich.console import Console
from rich.table import Table

from bench.acados_nmpc import ACADOS_QP_NOTE, ACADOS_WHEEL, AcadosNmpc
from bench.docblock import marker
from rhc_hil.params import load_params
from rhc_hil.simulate import position_errors, simulate, tracking_stats

RESULTS = Path(__file__).with_name("results") / "controller.json"
DOC = Path(__file__).resolve().parents[1] / "docs" / "results.md"
BEGIN, END = marker("controller", "python -m bench.controller", "bench/results/controller.json")
ACADOS_BEGIN, ACADOS_END = marker("controller_acados", "python -m bench.controller", "bench/results/controller.json")
OTHERS_BEGIN, OTHERS_END = marker("controller_others", "python -m bench.controller", "bench/results/controller.json")
DELAY_S = 0.56
HORIZONS = (4, 10, 20, 50, 100)
OTHER_HORIZONS = (4, 10, 20)  # cvxpy and IPOPT are run where they finish in reasonable time
CODEGEN_HORIZONS = (4, 10, 20)


class CvxpyQp:
    """The same QP written the way a cvxpy user would: rebuilt from scratch each step."""

    def __init__(self, inner) -> None:
        import cvxpy as cp

        self.cp = cp
        self.inner = inner
        self.nu = inner.nu
        self._args = None

    def update(self, e0, phi, gamma_a, gamma_b, feedforward, prev, pinned) -> None:
        """Keep the values; the problem is built in solve()."""
        self._args = (e0.copy(), phi.copy(), gamma_a.copy(), feedforward.copy(), prev.copy())

    def update_rows(self, e0, rows, feedforward, prev) -> None:
        """`TrackingQp.update_rows`: the delay-free model from its changing rows (ten floats a
        step: rows 0 and 1 of Phi_j, then of Gamma_j; rows 2 are 0 0 1 and 0 -Ts)."""
        per_step = np.asarray(rows, dtype=float).reshape(-1, 10)
        h = per_step.shape[0]
        phi = np.zeros((h, 3, 3))
        gamma = np.zeros((h, 3, 2))
        phi[:, :2, :] = per_step[:, :6].reshape(h, 2, 3)
        phi[:, 2, 2] = 1.0
        gamma[:, :2, :] = per_step[:, 6:].reshape(h, 2, 2)
        gamma[:, 2, 1] = -self.inner.ts
        self.update(np.asarray(e0, dtype=float), phi, gamma, None, np.asarray(feedforward).reshape(-1, 2), prev, None)

    def solve(self) -> QpSolution:
        """Build and solve the cvxpy problem (Eq. 39 with the same limits)."""
        cp, qp = self.cp, self.inner
        e0, phi, gamma, ff, prev = self._args
        h, lim, ts = qp.h, qp.limits, qp.ts
        x = cp.Variable((h + 1, 3))
        u = cp.Variable((h, 2))
        v, w = ff[:, 0] + u[:, 0], ff[:, 1] + u[:, 1]
        half = 0.5 * lim.track_width
        cons = [x[0] == e0]
        cost = 0
        for j in range(h):
            cons.append(x[j + 1] == phi[j] @ x[j] + gamma[j] @ u[j])
            target = np.asarray(qp._q_target[j]) / (-2.0 * qp._q_diag) * e0
            cost += cp.quad_form(x[j + 1] - target, np.diag(qp._q_diag)) + cp.quad_form(u[j], np.diag(qp._r_diag))
        cons += [cp.abs(v) <= lim.v_max, cp.abs(w) <= lim.w_max, cp.abs(v + half * w) <= lim.wheel_v_max,
                 cp.abs(v - half * w) <= lim.wheel_v_max,
                 cp.abs(v[0] - prev[0]) <= lim.accel_max * ts, cp.abs(w[0] - prev[1]) <= lim.ang_accel_max * ts]
        if h > 1:
            cons += [cp.abs(cp.diff(v)) <= lim.accel_max * ts, cp.abs(cp.diff(w)) <= lim.ang_accel_max * ts]
        problem = cp.Problem(cp.Minimize(cost), cons)
        start = time.perf_counter()
        problem.solve(solver=cp.OSQP, eps_abs=1e-5, eps_rel=1e-5, warm_start=False)
        elapsed = time.perf_counter() - start
        solved = problem.status == cp.OPTIMAL and u.value is not None
        return QpSolution(inputs=u.value if solved else np.zeros((h, 2)), solved=solved, status=problem.status,
                          iterations=0, solve_time_s=elapsed)


class IpoptNmpc(TrackingController):
    """Nonlinear MPC in CasADi/IPOPT: unicycle (RK4) over h steps from the predicted pose."""

    mode = "casadi-ipopt"

    def __init__(self, params, trajectory) -> None:
        import casadi as ca

        if not ca.has_nlpsol("ipopt"):  # acados' slimmed CasADi, for one, has none
            raise ImportError(f"CasADi {ca.__version__} here has no IPOPT")
        super().__init__(params, trajectory)
        h, ts, lim = params.rhc.horizon, self.ts, self.limits
        self.h = h
        opti = ca.Opti()
        x = opti.variable(3, h + 1)
        u = opti.variable(2, h)
        x0, ref, uref, prev = opti.parameter(3), opti.parameter(3, h + 1), opti.parameter(2, h), opti.parameter(2)

        def f(state, inp):
            return ca.vertcat(inp[0] * ca.cos(state[2]), inp[0] * ca.sin(state[2]), inp[1])

        q, r = params.rhc.q, params.rhc.r
        cost = 0
        opti.subject_to(x[:, 0] == x0)
        for j in range(h):
            k1 = f(x[:, j], u[:, j])
            k2 = f(x[:, j] + ts / 2 * k1, u[:, j])
            k3 = f(x[:, j] + ts / 2 * k2, u[:, j])
            k4 = f(x[:, j] + ts * k3, u[:, j])
            opti.subject_to(x[:, j + 1] == x[:, j] + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
            dx, dy = ref[0, j + 1] - x[0, j + 1], ref[1, j + 1] - x[1, j + 1]
            c, s = ca.cos(x[2, j + 1]), ca.sin(x[2, j + 1])
            e1, e2 = c * dx + s * dy, -s * dx + c * dy
            e3 = ca.atan2(ca.sin(ref[2, j + 1] - x[2, j + 1]), ca.cos(ref[2, j + 1] - x[2, j + 1]))
            cost += q[0] * e1**2 + q[1] * e2**2 + q[2] * e3**2
            cost += r[0] * (u[0, j] - uref[0, j]) ** 2 + r[1] * (u[1, j] - uref[1, j]) ** 2
            half = 0.5 * lim.track_width
            opti.subject_to(opti.bounded(-lim.v_max, u[0, j], lim.v_max))
            opti.subject_to(opti.bounded(-lim.w_max, u[1, j], lim.w_max))
            opti.subject_to(opti.bounded(-lim.wheel_v_max, u[0, j] + half * u[1, j], lim.wheel_v_max))
            opti.subject_to(opti.bounded(-lim.wheel_v_max, u[0, j] - half * u[1, j], lim.wheel_v_max))
            before = prev if j == 0 else u[:, j - 1]
            opti.subject_to(opti.bounded(-lim.accel_max * ts, u[0, j] - before[0], lim.accel_max * ts))
            opti.subject_to(opti.bounded(-lim.ang_accel_max * ts, u[1, j] - before[1], lim.ang_accel_max * ts))
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-6})
        self._opti, self._vars = opti, (x, u, x0, ref, uref, prev)
        self._offsets = np.arange(h + 1) * self.ts

    def _compute(self, t, pose) -> StepResult:
        error_now, ref_now = self.measured_error(t, pose)
        t_pred, pose_pred = self.predicted_pose(t, pose)
        sample = self.trajectory.sample(t_pred + self._offsets)
        x, u, x0, ref, uref, prev = self._vars
        opti = self._opti
        theta = np.unwrap(np.concatenate([[pose_pred[2]], sample.theta]))[1:]
        opti.set_value(x0, pose_pred)
        opti.set_value(ref, np.vstack([sample.x, sample.y, theta]))
        opti.set_value(uref, np.vstack([sample.v[:-1], sample.w[:-1]]))
        opti.set_value(prev, self.prev_command)
        start = time.perf_counter()
        try:
            sol = opti.solve()
            v, w = sol.value(u)[:, 0]
            status = "solved"
        except RuntimeError:
            self.solver_failures += 1
            v, w = self.prev_command
            status = "failed"
        elapsed = time.perf_counter() - start
        e = tracking_error(np.asarray(pose_pred), np.array([sample.x[0], sample.y[0], sample.theta[0]]))
        return StepResult(v=float(v), w=float(w), error=error_now, ref_pose=ref_now, status=status,
                          solve_time_s=elapsed, extra={"e_pred": e})


def closed_loop(controller, duration: float, floor: OsqpFloor | None = None,
                beside: dict[str, TrackingController] | None = None) -> dict:
    """Run the eight at D = 0.56 s; return timing percentiles and tracking RMS.

    Side by side, step after step, outside the step's own timing: with a `floor`, each
    step's QP is solved again by it; with `beside` (other controllers, by name), each takes
    the same step, from the same pose, and its timings come back under "beside"."""
    traj = controller.trajectory
    beside = beside or {}
    beside_times: dict[str, list[tuple[float, float, float]]] = {name: [] for name in beside}  # (t, step, solver)
    if floor is not None or beside:
        own_step = controller.step

        def step_and_compare(t, pose, pose_age=0.0):
            result = own_step(t, pose, pose_age)
            if floor is not None:
                floor.solve(controller.qp)
            for name, other in beside.items():
                taken = timed_step(other, t, pose, pose_age, time.perf_counter)
                beside_times[name].append((t, taken.step_time_s, taken.solve_time_s))
            return result

        controller.step = step_and_compare
    result = simulate(controller, traj.start_pose, duration, DELAY_S)
    t, err = position_errors(result)
    step_us = result.column("step_time_us")[1:]  # the first step includes OSQP setup
    solve_us = result.column("solve_time_us")[1:]
    settled = result.column("t")[1:] >= 10.0  # after the start, when solves use OSQP's whole iteration budget
    summary = {**_timings(step_us, solve_us, settled),
               "rms_position_error_m": tracking_stats(t, err, 10.0)[0],
               "solver_failures": controller.solver_failures, "capped_solves": controller.capped_solves}
    if beside:
        summary["beside"] = {}
        for name, times in beside_times.items():
            at, other_step, other_solve = (np.array(column) for column in zip(*times[1:], strict=True))
            summary["beside"][name] = _timings(other_step * 1e6, other_solve * 1e6, at >= 10.0)
    return summary


def _timings(step_us: np.ndarray, solve_us: np.ndarray, settled: np.ndarray) -> dict:
    """Percentiles of a run's step and solver times (us)."""
    return {"steps": int(step_us.size), "step_us_p50": float(np.median(step_us)),
            "step_us_p99": float(np.percentile(step_us, 99)),
            "step_us_p99_settled": float(np.percentile(step_us[settled], 99)),
            "solver_us_p50": float(np.median(solve_us))}


class OsqpFloor:
    """The bare OSQP Python calls (update + solve) on the closed loop's problems, in their
    order, warm-started as the loop is, by a solver of its own set up with the controller's
    settings: nothing of ours runs in between. This is the floor that any Python caller of
    OSQP pays on the same problems, to set against the whole step."""

    def __init__(self) -> None:
        self.solver: osqp.OSQP | None = None
        self.walls: list[float] = []
        self.reported: list[float] = []

    def solve(self, qp) -> None:
        """Solve the problem `qp` holds now; time it from the second problem on."""
        q, lower, upper, a_values = qp.values()
        if self.solver is None:  # set up on the first problem, as the controller is
            p_matrix, _, a_matrix, _, _ = qp.matrices()
            self.solver = osqp.OSQP()
            self.solver.setup(P=p_matrix, q=q, A=a_matrix, l=lower, u=upper, **qp.osqp_settings())
            self.solver.solve(raise_error=False)
            return
        start = time.perf_counter()
        self.solver.update(q=q, l=lower, u=upper, Ax=a_values)
        result = self.solver.solve(raise_error=False)
        self.walls.append(time.perf_counter() - start)
        self.reported.append(result.info.solve_time)

    def summary(self, qp, repeats: int = 2000) -> dict:
        """Medians over the problems timed; and, for comparison, the same calls on the last
        problem repeated in a tight loop (each solve warm-started from its own answer, so it
        stops at OSQP's first termination check, with the caches hot)."""
        q, lower, upper, a_values = qp.values()
        repeated = []
        for _ in range(repeats):
            start = time.perf_counter()
            self.solver.update(q=q, l=lower, u=upper, Ax=a_values)
            self.solver.solve(raise_error=False)
            repeated.append(time.perf_counter() - start)
        return {"update_plus_solve_wall_us_p50": float(np.median(self.walls) * 1e6),
                "update_plus_solve_wall_us_p99": float(np.percentile(self.walls, 99) * 1e6),
                "reported_solve_us_p50": float(np.median(self.reported) * 1e6), "problems": len(self.walls),
                "last_problem_repeated_wall_us_p50": float(np.median(repeated) * 1e6)}


def acados_step(params, console: Console):
    """The NMPC of IpoptNmpc in acados (SQP-RTI), its wheel installed on first use. Raises
    ImportError with the reason where acados cannot run here."""
    return AcadosNmpc(params, make_trajectory("eight"), lambda line: console.print(line, style="dim"))


def compiled_step(params, console: Console):
    """The robust controller with its step in generated C (built once per horizon, then
    cached). Its solver time is the C call alone, QP solve included."""
    from rhc_hil.codegen import compiled_controller

    return compiled_controller(params, make_trajectory("eight"), "robust",
                               lambda line: console.print(line, style="dim"))


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write the JSON."""
    parser = argparse.ArgumentParser(prog="python -m bench.controller")
    parser.add_argument("--quick", action="store_true", help="shorter runs (for a smoke check)")
    parser.add_argument("--no-acados", action="store_true",
                        help="skip the acados column (its wheel is installed on first use)")
    args = parser.parse_args(argv)
    duration, other_duration = (15.0, 12.0) if args.quick else (60.0, 20.0)
    base = load_params().replace("rhc", delay_s=DELAY_S)
    rows = []
    console = Console()
    acados_skipped = "acados: skipped (--no-acados)" if args.no_acados else ""
    skipped: dict[str, str] = {}  # column -> why it is not in the table
    for h in HORIZONS:
        params = base.replace("rhc", horizon=h)
        ctrl = RecedingHorizonController(params, make_trajectory("eight"), "robust")
        floor = OsqpFloor()
        beside = {}
        if h in CODEGEN_HORIZONS:
            beside["codegen"] = compiled_step(params, console)
            if not acados_skipped:
                try:
                    beside["acados"] = acados_step(params, console)
                except ImportError as error:
                    acados_skipped = f"acados: skipped ({error})"
        ours = closed_loop(ctrl, duration, floor, beside)
        row = {"horizon": h, "ours": ours, "osqp_floor": floor.summary(ctrl.qp)}
        timed_beside = ours.pop("beside", {})  # timed beside ours; tracking from their own closed loops
        if "codegen" in timed_beside:
            row["codegen"] = {**closed_loop(compiled_step(params, console), duration), **timed_beside["codegen"]}
        if h in CODEGEN_HORIZONS:
            row["acados"] = ({**closed_loop(acados_step(params, console), duration), **timed_beside["acados"]}
                             if "acados" in timed_beside else None)
        if h in OTHER_HORIZONS:
            try:
                ctrl = RecedingHorizonController(params, make_trajectory("eight"), "robust")
                ctrl.qp = CvxpyQp(ctrl.qp)
                row["cvxpy"] = closed_loop(ctrl, other_duration)
            except ImportError as error:
                row["cvxpy"] = None
                skipped["cvxpy"] = str(error)
            try:
                row["casadi_ipopt"] = closed_loop(IpoptNmpc(params, make_trajectory("eight")), other_duration)
            except ImportError as error:
                row["casadi_ipopt"] = None
                skipped["casadi_ipopt"] = str(error)
        rows.append(row)
        console.print(f"h = {h} done", style="dim")
    by_h = {r["horizon"]: r for r in rows}
    targets = {
        "step_h4_over_osqp_solve": by_h[4]["ours"]["step_us_p50"] / by_h[4]["ours"]["solver_us_p50"],
        "osqp_python_floor_h4_over_reported_solve": by_h[4]["osqp_floor"]["update_plus_solve_wall_us_p50"]
        / by_h[4]["osqp_floor"]["reported_solve_us_p50"],
        "step_h100_over_h10": by_h[100]["ours"]["step_us_p50"] / by_h[10]["ours"]["step_us_p50"],
    }
    for h in CODEGEN_HORIZONS:
        ours, floor = by_h[h]["ours"], by_h[h]["osqp_floor"]["update_plus_solve_wall_us_p50"]
        targets[f"python_step_over_osqp_floor_h{h}"] = ours["step_us_p50"] / floor
        targets[f"python_step_over_repeated_problem_floor_h{h}"] = (
            ours["step_us_p50"] / by_h[h]["osqp_floor"]["last_problem_repeated_wall_us_p50"])
        targets[f"python_step_p99_over_p50_h{h}"] = ours["step_us_p99"] / ours["step_us_p50"]
        targets[f"osqp_floor_p99_over_p50_h{h}"] = (by_h[h]["osqp_floor"]["update_plus_solve_wall_us_p99"]
                                                   / by_h[h]["osqp_floor"]["update_plus_solve_wall_us_p50"])
        targets[f"python_step_settled_p99_over_p50_h{h}"] = ours["step_us_p99_settled"] / ours["step_us_p50"]
        compiled = by_h[h]["codegen"]
        targets[f"codegen_step_over_python_step_h{h}"] = compiled["step_us_p50"] / ours["step_us_p50"]
        targets[f"codegen_c_call_over_python_step_h{h}"] = compiled["solver_us_p50"] / ours["step_us_p50"]
        targets[f"codegen_c_call_over_osqp_floor_h{h}"] = compiled["solver_us_p50"] / floor
        targets[f"codegen_step_settled_p99_over_p50_h{h}"] = compiled["step_us_p99_settled"] / compiled["step_us_p50"]
        acados = by_h[h].get("acados")
        if acados:  # both timed beside ours, on the same poses: the C calls, then the Python steps
            targets[f"codegen_c_call_over_acados_rti_h{h}"] = compiled["solver_us_p50"] / acados["solver_us_p50"]
            targets[f"codegen_step_over_acados_step_h{h}"] = compiled["step_us_p50"] / acados["step_us_p50"]
    for name in ("cvxpy", "casadi_ipopt"):
        for h in OTHER_HORIZONS:
            if by_h[h].get(name):
                targets[f"{name}_over_ours_h{h}"] = by_h[h][name]["step_us_p50"] / by_h[h]["ours"]["step_us_p50"]
    table = Table(title=f"controller step, eight, D = {DELAY_S} s (medians within one run; capped: solves that "
                        "used OSQP's whole iteration budget)")
    for col in ("h", "solver", "step p50 [us]", "step p99 [us]", "p99 t >= 10 s [us]", "solver p50 [us]",
                "OSQP floor p50 [us]", "capped", "RMS [mm]"):
        table.add_column(col, justify="right")
    for r in rows:
        for name in ("ours", "codegen", "acados", "cvxpy", "casadi_ipopt"):
            m = r.get(name)
            if m:
                floor = f"{r['osqp_floor']['update_plus_solve_wall_us_p50']:.0f}" if name == "ours" else ""
                table.add_row(str(r["horizon"]), name, f"{m['step_us_p50']:.0f}", f"{m['step_us_p99']:.0f}",
                              f"{m['step_us_p99_settled']:.0f}", f"{m['solver_us_p50']:.0f}", floor,
                              str(m["capped_solves"]), f"{m['rms_position_error_m'] * 1e3:.2f}")
    console.print(table)
    acados_note = acados_skipped or (f"acados: {ACADOS_WHEEL}, {ACADOS_QP_NOTE}; its solver column is the "
                                     "solve() call, timed beside ours on the same poses")
    console.print(acados_note)
    for name, reason in skipped.items():
        console.print(f"{name}: skipped ({reason})")
    for key, value in targets.items():
        console.print(f"{key}: {value:.2f}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"delay_s": DELAY_S, "rows": rows, "ratios": targets,
                                   "acados": acados_note, "skipped": skipped,
                                   "python": sys.version.split()[0]}, indent=2, default=_json_safe) + "\n")
    console.print(f"wrote {RESULTS}")
    return 0


def by_horizon(rows: list[dict], table: list[tuple]) -> list[str]:
    """A markdown table with a column per horizon: each (label, pick(row, h)) a line, "-"
    where a row lacks the figure."""
    def cells(pick) -> str:
        out = []
        for r in rows:
            try:
                out.append(pick(r, r["horizon"]))
            except (KeyError, TypeError):
                out.append("-")
        return " | ".join(out)

    return ["| | " + " | ".join(f"h = {r['horizon']}" for r in rows) + " |", "|---|" + "---|" * len(rows),
            *(f"| {label} | {cells(pick)} |" for label, pick in table)]


def doc_block(results: dict) -> str:
    """The step's table in docs/results.md: a column per horizon, each figure of one run."""
    rows = [r for r in results["rows"] if r["horizon"] in (4, 10, 20)]
    ratio = results["ratios"]

    def q(name: str, h: int) -> float:
        return ratio[f"{name}_h{h}"]

    table = [
        ("step p50, Python", lambda r, h: f"{r['ours']['step_us_p50']:.0f} us"),
        ("OSQP's own Python update + solve on the same QP, beside it (the floor)",
         lambda r, h: f"{r['osqp_floor']['update_plus_solve_wall_us_p50']:.0f} us"),
        ("**Python step / floor**", lambda r, h: f"**{q('python_step_over_osqp_floor', h):.2f}**"),
        ("the floor on the last QP repeated alone, and the step over it",
         lambda r, h: f"{r['osqp_floor']['last_problem_repeated_wall_us_p50']:.0f} us, "
                      f"{q('python_step_over_repeated_problem_floor', h):.2f}"),
        ("step p50, compiled through cffi, beside it", lambda r, h: f"{r['codegen']['step_us_p50']:.0f} us"),
        ("of which the C call, QP solve included", lambda r, h: f"{r['codegen']['solver_us_p50']:.0f} us"),
        ("compiled step / Python step (the C call alone / Python)",
         lambda r, h: f"{q('codegen_step_over_python_step', h):.2f} ({q('codegen_c_call_over_python_step', h):.2f})"),
        ("the C call / floor", lambda r, h: f"{q('codegen_c_call_over_osqp_floor', h):.2f}"),
        ("step p99 / p50, Python: all steps / t >= 10 s (the floor's, all)",
         lambda r, h: f"{q('python_step_p99_over_p50', h):.2f} / {q('python_step_settled_p99_over_p50', h):.2f} "
                      f"({q('osqp_floor_p99_over_p50', h):.2f})"),
        ("step p99 / p50, compiled: t >= 10 s", lambda r, h: f"{q('codegen_step_settled_p99_over_p50', h):.2f}"),
        ("acados' `solve()` p50 beside it, and the C call / acados",
         lambda r, h: f"{r['acados']['solver_us_p50']:.0f} us, {q('codegen_c_call_over_acados_rti', h):.2f}"),
        ("solves capped at the budget", lambda r, h: str(r["ours"]["capped_solves"])),
        ("RMS t >= 10 s, Python / compiled / acados (each its own closed loop)",
         lambda r, h: " / ".join(f"{r[k]['rms_position_error_m'] * 1e3:.3f}" for k in ("ours", "codegen", "acados"))
                      + " mm"),
    ]
    caption = f"Python {results.get('python', '?')}, D = {results['delay_s']:g} s."
    return "\n".join([*by_horizon(rows, table), "", caption])


def acados_block(results: dict) -> str:
    """acados' SQP-RTI solve beside our compiled step, from the same run."""
    rows = [r for r in results["rows"] if r["horizon"] in (4, 10, 20) and "acados" in r]
    if not rows:
        return "Not in the last run: " + "; ".join(f"{k} ({v})" for k, v in results.get("skipped", {}).items())
    ratio = results["ratios"]
    table = [
        ("acados `solve()` p50", lambda r, h: f"{r['acados']['solver_us_p50']:.0f} us"),
        ("our C call p50, beside it", lambda r, h: f"{r['codegen']['solver_us_p50']:.0f} us"),
        ("**C call / acados solve**", lambda r, h: f"**{ratio[f'codegen_c_call_over_acados_rti_h{h}']:.2f}**"),
        ("compiled step / acados step (each with its Python)",
         lambda r, h: f"{ratio[f'codegen_step_over_acados_step_h{h}']:.2f}"),
        ("RMS t >= 10 s, acados / ours (each its own closed loop)",
         lambda r, h: " / ".join(f"{r[k]['rms_position_error_m'] * 1e3:.2f}" for k in ("acados", "ours")) + " mm"),
    ]
    return "\n".join(by_horizon(rows, table))


def others_block(results: dict) -> str:
    """cvxpy and CasADi/IPOPT beside our step, where the bench extra was installed."""
    rows = [r for r in results["rows"] if "cvxpy" in r or "casadi_ipopt" in r]
    if not rows:
        return "Not in the last run: " + "; ".join(f"{k} ({v})" for k, v in results.get("skipped", {}).items())
    lines = ["| h | cvxpy (rebuilt), and its ratio to our Python step | CasADi/IPOPT NMPC, and its ratio |",
             "|---|---|---|"]
    for r in rows:
        h = r["horizon"]
        cells = [f"{r[k]['step_us_p50'] / 1e3:.1f} ms ({results['ratios'][f'{k}_over_ours_h{h}']:.0f}x)"
                 if k in r else "-" for k in ("cvxpy", "casadi_ipopt")]
        lines.append(f"| {h} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _json_safe(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    return float(value)


if __name__ == "__main__":
    sys.exit(main())
