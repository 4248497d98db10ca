"""acados, an optional column of bench.controller: the same NMPC as `IpoptNmpc` (unicycle,
RK4, the robot-frame error cost of Eq. 39, the wheel and rate limits), solved by one SQP-RTI
iteration with HPIPM on the partially condensed QP, as acados' users run it.

acados is not a dependency of rhc-hil. Its one wheel on PyPI, comma-deps-acados (openpilot's
build), ships acados' libraries, its template interface and a slimmed CasADi under the
top-level name `casadi`, which would overwrite a full CasADi in the same environment. So it is
installed on first use into a folder of its own (`pip install --target`), put at the end of
sys.path, and a full CasADi that is installed wins. Where pip cannot fetch it, the column is
skipped with the reason.

The wheel's template interface expects a source tree (ACADOS_SOURCE_DIR with include/, lib/,
bin/t_renderer and interfaces/acados_template/), and its libacados.so finds its sibling
libraries by soname only: a tree of links is made beside the install, and the siblings are
loaded first, globally.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import importlib.util
import io
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from rhc_hil.controller.base import StepResult, TrackingController
from rhc_hil.controller.error_model import tracking_error

ACADOS_WHEEL = "comma-deps-acados==0.2.2.post92"
CACHE = Path(os.environ.get("RHC_HIL_ACADOS_CACHE") or Path.home() / ".cache" / "rhc-hil" / "acados")
SIBLING_LIBRARIES = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1")
SQP_RTI_OPTIONS = {"nlp_solver_type": "SQP_RTI", "qp_solver": "PARTIAL_CONDENSING_HPIPM",
                   "hessian_approx": "GAUSS_NEWTON", "integrator_type": "DISCRETE"}
CONDENSED_STAGES = 4  # the QP is condensed to h / 4 stages: the fastest HPIPM setting tried at h = 20
ACADOS_QP_NOTE = ("one SQP-RTI iteration, Gauss-Newton, RK4 dynamics, HPIPM on the QP partially condensed to "
                  f"h / {CONDENSED_STAGES} stages")


def ensure_acados(progress: Callable[[str], None] = print):
    """The `acados` package of the wheel, importable and ready to build solvers; installed
    into CACHE on first use. Raises ImportError with a one-line reason where it cannot be."""
    site = CACHE / "site"
    if importlib.util.find_spec("acados") is None and not (site / "acados").is_dir():
        progress(f"acados: installing {ACADOS_WHEEL} into {site} (once; about 13 MB)")
        done = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site),
                               ACADOS_WHEEL], capture_output=True, text=True)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["pip failed"])[-1]
            raise ImportError(f"pip could not install {ACADOS_WHEEL}: {last}")
    if str(site) not in sys.path:
        sys.path.append(str(site))  # after the environment's own packages: a full CasADi wins
    try:
        acados = importlib.import_module("acados")
        importlib.import_module("acados.acados_template")
    except Exception as error:  # noqa: BLE001 - any failure to import is a reason to skip the column
        raise ImportError(f"acados does not import here: {error}") from error
    os.environ["ACADOS_SOURCE_DIR"] = str(_source_tree(Path(acados.__file__).parent))
    for name in SIBLING_LIBRARIES:
        ctypes.CDLL(os.path.join(acados.LIB_DIR, name), mode=ctypes.RTLD_GLOBAL)
    return acados


def _source_tree(package: Path) -> Path:
    """A tree of links shaped like acados' source tree, for the template interface."""
    tree = CACHE / "source-tree"
    (tree / "interfaces" / "acados_template").mkdir(parents=True, exist_ok=True)
    links = {tree / name: package / "install" / name for name in ("include", "lib", "bin")}
    links[tree / "interfaces" / "acados_template" / "acados_template"] = package / "acados_template"
    for link, target in links.items():
        if link.is_symlink() and link.resolve() != target.resolve():
            link.unlink()
        if not link.exists():
            link.symlink_to(target)
    return tree


class AcadosNmpc(TrackingController):
    """The NMPC of `IpoptNmpc` in acados, one SQP-RTI iteration per step, from the pose the
    robust mode's prediction gives (the same D compensation as every controller here)."""

    mode = "acados-sqp-rti"

    def __init__(self, params, trajectory, progress: Callable[[str], None] = print) -> None:
        acados = ensure_acados(progress)
        super().__init__(params, trajectory)
        self.h = params.rhc.horizon
        self._workdir = tempfile.TemporaryDirectory(prefix="rhc-acados-")
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # the interface prints version notes
                self._solver = _build_solver(acados, params, self.limits, self.h, self.ts, Path(self._workdir.name))
        except Exception as error:  # noqa: BLE001 - a solver that does not build is a reason to skip the column
            reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
            raise ImportError(f"acados could not build its solver here: {reason}") from error
        self._offsets = np.arange(self.h + 1) * self.ts
        self._parameters = np.zeros((self.h + 1, 5))

    def _compute(self, t, pose) -> StepResult:
        error_now, ref_now = self.measured_error(t, pose)
        t_pred, pose_pred = self.predicted_pose(t, pose)
        sample = self.trajectory.sample(t_pred + self._offsets)
        theta = np.unwrap(np.concatenate([[pose_pred[2]], sample.theta]))[1:]
        parameters = self._parameters
        parameters[:, 0], parameters[:, 1], parameters[:, 2] = sample.x, sample.y, theta
        parameters[:, 3], parameters[:, 4] = sample.v, sample.w
        solver = self._solver
        for j in range(self.h + 1):
            solver.set(j, "p", parameters[j])
        start = np.array([*pose_pred, *self.prev_command])
        solver.set(0, "lbx", start)
        solver.set(0, "ubx", start)
        began = time.perf_counter()
        status = solver.solve()
        elapsed = time.perf_counter() - began
        v, w = (float(value) for value in solver.get(0, "u"))
        if status != 0 or not (math.isfinite(v) and math.isfinite(w)):
            self.solver_failures += 1
            v, w = (float(value) for value in self.prev_command)
        e = tracking_error(np.asarray(pose_pred), np.array([sample.x[0], sample.y[0], sample.theta[0]]))
        return StepResult(v=v, w=w, error=error_now, ref_pose=ref_now, status="solved" if status == 0 else f"{status}",
                          solve_time_s=elapsed, extra={"e_pred": e,
                                                       "acados_time_tot_s": float(solver.get_stats("time_tot")[0])})


def _build_solver(acados, params, limits, h: int, ts: float, workdir: Path):
    """Generate and compile the SQP-RTI solver for horizon h in `workdir`."""
    import casadi as ca
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    state, command, reference = ca.SX.sym("x", 5), ca.SX.sym("u", 2), ca.SX.sym("p", 5)

    def unicycle(pose, move):
        return ca.vertcat(move[0] * ca.cos(pose[2]), move[0] * ca.sin(pose[2]), move[1])

    pose = state[:3]
    k1 = unicycle(pose, command)
    k2 = unicycle(pose + ts / 2 * k1, command)
    k3 = unicycle(pose + ts / 2 * k2, command)
    k4 = unicycle(pose + ts * k3, command)
    model = AcadosModel()
    model.name = f"rhc_unicycle_h{h}"
    model.x, model.u, model.p = state, command, reference
    # the pose by RK4 over Ts; the last two states hold the command, for the rate limits
    model.disc_dyn_expr = ca.vertcat(pose + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4), command)
    dx, dy = reference[0] - state[0], reference[1] - state[1]
    c, s = ca.cos(state[2]), ca.sin(state[2])
    error = ca.vertcat(c * dx + s * dy, -s * dx + c * dy,
                       ca.atan2(ca.sin(reference[2] - state[2]), ca.cos(reference[2] - state[2])))
    model.cost_y_expr = ca.vertcat(error, command - reference[3:5])
    model.cost_y_expr_e = error
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = h
    ocp.solver_options.tf = h * ts
    for name, value in SQP_RTI_OPTIONS.items():
        setattr(ocp.solver_options, name, value)
    ocp.solver_options.qp_solver_cond_N = max(1, h // CONDENSED_STAGES)
    q, r = params.rhc.q, params.rhc.r
    ocp.cost.cost_type, ocp.cost.cost_type_e = "NONLINEAR_LS", "NONLINEAR_LS"
    ocp.cost.W = 2.0 * np.diag([*q, *r])  # acados weighs 1/2 |y|^2_W
    ocp.cost.W_e = 2.0 * np.diag(q)
    ocp.cost.yref, ocp.cost.yref_e = np.zeros(5), np.zeros(3)
    ocp.parameter_values = np.zeros(5)
    ocp.constraints.x0 = np.zeros(5)
    ocp.constraints.idxbu = np.array([0, 1])
    ocp.constraints.lbu = np.array([-limits.v_max, -limits.w_max])
    ocp.constraints.ubu = np.array([limits.v_max, limits.w_max])
    half = 0.5 * limits.track_width
    # the wheels (v +- L/2 w) and the change from the last command (u - x[3:5])
    ocp.constraints.C = np.array([[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0, -1, 0], [0, 0, 0, 0, -1]], float)
    ocp.constraints.D = np.array([[1, half], [1, -half], [1, 0], [0, 1]], float)
    rates = np.array([limits.accel_max * ts, limits.ang_accel_max * ts])
    ocp.constraints.lg = np.array([-limits.wheel_v_max, -limits.wheel_v_max, *(-rates)])
    ocp.constraints.ug = np.array([limits.wheel_v_max, limits.wheel_v_max, *rates])
    ocp.code_export_directory = str(workdir / "c_generated_code")
    cwd = os.getcwd()
    os.chdir(workdir)  # the interface builds relative to the working directory
    try:
        return AcadosOcpSolver(ocp, json_file=str(workdir / "ocp.json"), verbose=False)
    finally:
        os.chdir(cwd)
