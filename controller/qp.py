"""The tracking QP of Eq. 39 in sparse (state and input) form, solved by OSQP.

Decision vector z = [x_1 .. x_h, u_0 .. u_{nu-1}], where x_j is the predicted error
e(k+j) and u_i an error input u_e. The cost is Eq. 39,

    sum_j (x_j - A_r^j e0)' Q (x_j - A_r^j e0) + sum_i u_i' R u_i,

and the LTV prediction of Eq. 30 becomes equality rows. Two layouts:

* single input (nu = h): x_{j+1} = Phi_j x_j + Gamma_j u_j, the delay-free model used by
  the `predictor` and `none` modes;
* two inputs (nu = h + 1): x_{j+1} = Phi_j x_j + Gamma1_j u_j + Gamma0_j u_{j+1}, the
  fractional-delay model of Eq. 26 that the literal `paper` mode optimises (Eq. 31).

Inequality rows hold the velocity box, the wheel-speed polytope of Eq. 51 and the
acceleration limits. Their matrix never changes; only bounds do. The dynamics rows
change every step (LTV), always in the same sparsity pattern, with explicit zeros, so
OSQP is set up once and then only updated (q, l, u, Ax) and warm-started.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from rhc_hil.params import OsqpParams

from .limits import CommandLimits

N_STATE, N_INPUT = 3, 2
SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
# the statuses of a solve that used its whole iteration budget, feasible or nearly so
AT_MAX_ITER = (int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))
ROWS_PER_INPUT = 6  # v box, w box, right wheel, left wheel, dv, dw
MODEL_ROW_VALUES = 10  # per step, the values of the delay-free model that change: rows 0, 1 of Phi_j and Gamma_j


@dataclass(slots=True)
class QpSolution:
    """What one solve returned: the error inputs, the status and OSQP's own figures."""

    inputs: np.ndarray  # (nu, 2) error inputs u_e; valid only if solved
    solved: bool
    status: str
    iterations: int
    solve_time_s: float
    z: np.ndarray | None = None  # the whole decision vector as OSQP returned it, for checks
    status_val: int = 0          # OSQP's status number (1: solved)
    capped: bool = False         # the last iterate of a solve that reached max_iter, taken as its result


class TrackingQp:
    """Set up once, update values in place, solve: the OSQP life cycle for Eq. 39."""

    def __init__(self, horizon: int, two_input: bool, q_diag, r_diag, a_r_diag,
                 limits: CommandLimits, ts: float, settings: OsqpParams) -> None:
        self.h = horizon
        self.two_input = two_input
        self.nu = horizon + 1 if two_input else horizon
        self.nx = N_STATE * horizon
        self.nz = self.nx + N_INPUT * self.nu
        self.limits = limits
        self.ts = ts
        self.settings = settings
        self._q_diag = np.asarray(q_diag, dtype=float)
        self._r_diag = np.asarray(r_diag, dtype=float)
        powers = np.asarray(a_r_diag, dtype=float)[None, :] ** np.arange(1, horizon + 1)[:, None]
        self._q_target = -2.0 * self._q_diag[None, :] * powers  # (h, 3): q_x = this * e0
        self._build_pattern()
        # q, l and u after each other: each step writes all three with one product (`_build_vector_map`)
        self._vectors = np.zeros(self.nz + 2 * self.n_rows)
        self._q = self._vectors[:self.nz]
        self._lower = self._vectors[self.nz:self.nz + self.n_rows]
        self._upper = self._vectors[self.nz + self.n_rows:]
        self._build_vector_map()
        self._solver: osqp.OSQP | None = None
        self._usable = (SOLVED, *AT_MAX_ITER) if settings.on_max_iter == "iterate" else (SOLVED,)
        self.last: QpSolution | None = None
        self._status_texts: dict[int, str] = {}  # OSQP's status text by status number

    # ----- pattern -------------------------------------------------------------
    def _x(self, j: int) -> int:
        """Column of the first entry of x_j, j = 1..h."""
        return N_STATE * (j - 1)

    def _u(self, i: int) -> int:
        """Column of the first entry of u_i, i = 0..nu-1."""
        return self.nx + N_INPUT * i

    def _build_pattern(self) -> None:
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []

        def add(r: int, c: int, v: float) -> None:
            rows.append(r)
            cols.append(c)
            vals.append(v)

        h = self.h
        # dynamics: Phi_j x_j + G u - x_{j+1} = rhs_j (rhs_0 = -Phi_0 e0)
        for j in range(h):
            for a in range(N_STATE):
                add(N_STATE * j + a, self._x(j + 1) + a, -1.0)
        self._phi_slot = len(vals)
        for j in range(1, h):
            for a in range(N_STATE):
                for b in range(N_STATE):
                    add(N_STATE * j + a, self._x(j) + b, 0.0)
        self._gamma_slot = len(vals)
        offsets = (0, 1) if self.two_input else (0,)
        for offset in offsets:
            for j in range(h):
                for a in range(N_STATE):
                    for b in range(N_INPUT):
                        add(N_STATE * j + a, self._u(j + offset) + b, 0.0)
        self._gamma_end = len(vals)
        # inequality rows, one block of ROWS_PER_INPUT per input
        half_track = 0.5 * self.limits.track_width
        base = self.nx
        for i in range(self.nu):
            r0 = base + ROWS_PER_INPUT * i
            cu = self._u(i)
            add(r0, cu, 1.0)
            add(r0 + 1, cu + 1, 1.0)
            add(r0 + 2, cu, 1.0)
            add(r0 + 2, cu + 1, half_track)
            add(r0 + 3, cu, 1.0)
            add(r0 + 3, cu + 1, -half_track)
            add(r0 + 4, cu, 1.0)
            add(r0 + 5, cu + 1, 1.0)
            if i > 0:
                add(r0 + 4, self._u(i - 1), -1.0)
                add(r0 + 5, self._u(i - 1) + 1, -1.0)
        self._fix_row = base + ROWS_PER_INPUT * self.nu
        if self.two_input:  # rows pinning u_0 to the input already chosen (Eq. 44)
            add(self._fix_row, self._u(0), 1.0)
            add(self._fix_row + 1, self._u(0) + 1, 1.0)
        self.n_rows = self._fix_row + (2 if self.two_input else 0)
        ids = np.arange(1, len(vals) + 1, dtype=float)
        pattern = sp.csc_matrix((ids, (rows, cols)), shape=(self.n_rows, self.nz))
        self._csc_from_coo = pattern.data.astype(np.int64) - 1  # csc position -> coo entry
        self._a_coo = np.array(vals)
        nnz = self._a_coo.size
        # A's values in CSC order, and after them one scratch slot per entry of Phi_0 (which
        # is not in A: it enters the first equality rows' bounds), for `update_rows`
        self._a_work = np.zeros(nnz + 2 * N_STATE)
        self._a_csc = self._a_work[:nnz]
        self._a_csc[:] = self._a_coo[self._csc_from_coo]
        csc_at = np.argsort(self._csc_from_coo)  # build-order entry -> csc position
        self._phi_at = csc_at[self._phi_slot:self._gamma_slot]
        self._gamma_at = csc_at[self._gamma_slot:self._gamma_end]
        self._rows_at = self._model_rows_positions(csc_at, nnz)
        self._a_indices, self._a_indptr = pattern.indices.copy(), pattern.indptr.copy()
        diag = np.concatenate([np.tile(2.0 * self._q_diag, h), np.tile(2.0 * self._r_diag, self.nu)])
        self._p = sp.diags(diag, format="csc")

    def _model_rows_positions(self, csc_at: np.ndarray, nnz: int) -> np.ndarray:
        """The CSC position of each value of `update_rows`' rows, ten per step j: rows 0 and 1
        of Phi_j then of Gamma_j; Phi_0's go to the scratch slots after A's values."""
        h = self.h
        at = np.zeros((h, MODEL_ROW_VALUES), dtype=np.int64)
        for j in range(h):
            for a in range(2):
                for b in range(N_STATE):
                    phi_entry = self._phi_slot + N_STATE * N_STATE * (j - 1) + N_STATE * a + b
                    at[j, N_STATE * a + b] = csc_at[phi_entry] if j > 0 else nnz + N_STATE * a + b
                for b in range(N_INPUT):
                    gamma_entry = self._gamma_slot + N_STATE * N_INPUT * j + N_INPUT * a + b
                    at[j, 2 * N_STATE + N_INPUT * a + b] = csc_at[gamma_entry]
        return at.reshape(-1)

    def _build_vector_map(self) -> None:
        """q and l as one affine map, [q; l] = G [s; 1], of this step's values
        s = [e0 (3), Phi_0 e0 (3), the feed-forward flattened (2 nu), the previous command (2)],
        the constant as G's last column; u is l plus a constant width (0 on equality rows).

        q of the states is the cost's target term, q_target * e0; the first equality rows'
        bounds are -Phi_0 e0 and the others' 0. Each limit row bounds its own combination of
        the feed-forward (v, w, v + w L/2, v - w L/2, the steps of v and w) between the
        limit's constants less that combination, and the first input's acceleration rows add
        the previous command. The rows pinning u_0 in the two-input layout are written
        after the product (`_update_vectors`)."""
        lim, nu, h = self.limits, self.nu, self.h
        half = 0.5 * lim.track_width
        dv, dw = lim.accel_max * self.ts, lim.ang_accel_max * self.ts
        wheel = lim.wheel_v_max
        e0_at, rhs_at, ff_at, prev_at = 0, N_STATE, 2 * N_STATE, 2 * N_STATE + 2 * nu
        one_at = prev_at + 2  # the constant's column
        lower_at = self.nz
        g = np.zeros((lower_at + self.n_rows, one_at + 1))  # [q; l] = g [s; 1]
        width = np.zeros(self.n_rows)                       # u - l of each row
        for j in range(h):
            for a in range(N_STATE):
                g[N_STATE * j + a, e0_at + a] = self._q_target[j, a]
        for a in range(N_STATE):
            g[lower_at + a, rhs_at + a] = -1.0
        for i in range(nu):
            r, v, w = self.nx + ROWS_PER_INPUT * i, ff_at + 2 * i, ff_at + 2 * i + 1
            combination = {r: {v: 1.0}, r + 1: {w: 1.0}, r + 2: {v: 1.0, w: half}, r + 3: {v: 1.0, w: -half},
                           r + 4: {v: 1.0}, r + 5: {w: 1.0}}
            if i > 0:
                combination[r + 4][v - 2] = -1.0
                combination[r + 5][w - 2] = -1.0
            else:
                combination[r + 4][prev_at] = -1.0
                combination[r + 5][prev_at + 1] = -1.0
            limits = (lim.v_max, lim.w_max, wheel, wheel, dv, dw)
            for k, (row, terms) in enumerate(combination.items()):
                for column, weight in terms.items():
                    g[lower_at + row, column] = -weight
                g[lower_at + row, one_at] = -limits[k]
                width[row] = 2.0 * limits[k]
        self._vector_map, self._bound_width = g, width
        self._q_and_lower = self._vectors[:lower_at + self.n_rows]
        self._step_values = np.zeros(one_at + 1)
        self._step_values[-1] = 1.0

    # ----- per-step update ------------------------------------------------------
    def update(self, e0: np.ndarray, phi: np.ndarray, gamma_a: np.ndarray, gamma_b: np.ndarray | None,
               feedforward: np.ndarray, prev_command: np.ndarray, pinned: np.ndarray | None) -> None:
        """Write this step's values into the fixed pattern.

        e0: (3,) initial error; phi: (h,3,3) Phi_j; gamma_a: (h,3,2) input matrix of u_j
        (Gamma_j, or Gamma1_j in the two-input layout); gamma_b: (h,3,2) Gamma0_j of u_{j+1}
        (two-input only); feedforward: (nu,2) the reference inputs that u_e is added to;
        prev_command: (2,) last sent (v, w); pinned: (2,) u_e of u_0 in the two-input
        layout, or None to leave u_0 free.
        """
        a = self._a_csc
        a[self._phi_at] = phi[1:].reshape(-1)
        gamma_block = N_STATE * N_INPUT * self.h
        a[self._gamma_at[:gamma_block]] = gamma_a.reshape(-1)
        if self.two_input:
            a[self._gamma_at[gamma_block:]] = gamma_b.reshape(-1)
        e1, e2, e3 = e0
        first = phi[0]
        self._update_vectors(e0, (first[0, 0] * e1 + first[0, 1] * e2 + first[0, 2] * e3,
                                  first[1, 0] * e1 + first[1, 1] * e2 + first[1, 2] * e3,
                                  first[2, 0] * e1 + first[2, 1] * e2 + first[2, 2] * e3),
                             feedforward.reshape(-1), prev_command, pinned)

    def update_rows(self, e0: tuple[float, float, float], rows, feedforward, prev_command: np.ndarray) -> None:
        """`update` for the single-input layout from the rows of the delay-free model that
        change (`error_model.delay_free_rows`, flat): per step j, rows 0 and 1 of Phi_j then
        of Gamma_j, ten floats. Row 2 of each (0 0 1 and 0 -Ts) is the one the last `update`
        wrote: write the whole model with `update` once first. The feed-forward comes
        flattened, (v, w) of each input after each other."""
        if self.two_input:
            raise ValueError("update_rows is for the single-input layout")
        self._a_work[self._rows_at] = rows
        e1, e2, e3 = e0
        c, s, p02, ms, c1, p12 = rows[:6]
        self._update_vectors(e0, (c * e1 + s * e2 + p02 * e3, ms * e1 + c1 * e2 + p12 * e3, e3),
                             feedforward, prev_command, None)

    def _update_vectors(self, e0, first_rhs: tuple[float, float, float], feedforward: np.ndarray,
                        prev_command, pinned: np.ndarray | None) -> None:
        """q of the cost and the bounds (`_build_vector_map`), from e0, Phi_0 e0 (`first_rhs`),
        the feed-forward (flattened) and the previous command; then the pinning rows, if any."""
        values = self._step_values
        values[:2 * N_STATE] = (*e0, *first_rhs)
        values[2 * N_STATE:-N_INPUT - 1] = feedforward
        values[-N_INPUT - 1:-1] = prev_command
        np.matmul(self._vector_map, values, out=self._q_and_lower)
        np.add(self._lower, self._bound_width, out=self._upper)
        if self.two_input:
            if pinned is None:
                self._lower[self._fix_row:] = -osqp.constant("OSQP_INFTY")
                self._upper[self._fix_row:] = osqp.constant("OSQP_INFTY")
            else:
                self._lower[self._fix_row:] = pinned
                self._upper[self._fix_row:] = pinned

    def solve(self) -> QpSolution:
        """Solve with the values of the last update (the first call sets OSQP up)."""
        if self._solver is None:
            self.setup()
        else:  # the compiled solver's own calls: what osqp.OSQP.update() and solve() make
            self._ext.update_data_vec(q=self._q, l=self._lower, u=self._upper)
            self._ext.update_data_mat(P_x=None, P_i=None, A_x=self._a_csc, A_i=None)
        ext = self._ext
        ext.solve()
        info = ext.info
        status_val = info.status_val
        solved = status_val in self._usable
        x = ext.solution.x
        if solved and not math.isfinite(x.sum()):  # a NaN or an infinity anywhere makes the sum so
            solved = False
        inputs = x[self.nx:].reshape(self.nu, N_INPUT) if solved else np.zeros((self.nu, N_INPUT))
        status = self._status_texts.get(status_val)
        if status is None:
            status = self._status_texts[status_val] = str(info.status)
        self.last = QpSolution(inputs=inputs, solved=solved, status=status, iterations=int(info.iter),
                               solve_time_s=float(info.solve_time), z=x, status_val=int(status_val),
                               capped=solved and status_val != SOLVED)
        return self.last

    def setup(self) -> None:
        """Set OSQP up on the values of the last update (solve does it on its first call)."""
        a = sp.csc_matrix((self._a_csc.copy(), self._a_indices, self._a_indptr), shape=(self.n_rows, self.nz))
        self._solver = osqp.OSQP()
        self._solver.setup(P=self._p, q=self._q, A=a, l=self._lower, u=self._upper, **self.osqp_settings())
        self._ext = self._solver._solver  # the compiled solver object behind osqp.OSQP (osqp 1.x)

    def osqp_settings(self) -> dict:
        """The settings OSQP is set up with (osqp.OSQP.setup's keywords)."""
        return {"verbose": False, "polishing": False, "warm_starting": True, "eps_abs": self.settings.eps_abs,
                "eps_rel": self.settings.eps_rel, "max_iter": self.settings.max_iter,
                "scaling": self.settings.scaling, "check_termination": self.settings.check_termination}

    def solver_handle(self) -> osqp.OSQP:
        """The OSQP object (set up), for code generation."""
        if self._solver is None:
            self.setup()
        return self._solver

    @property
    def nnz_a(self) -> int:
        """Entries of A, explicit zeros included."""
        return self._a_coo.size

    @property
    def phi_slot(self) -> int:
        """Index, in build order, of the first Phi_j entry (j = 1..h-1, row-major)."""
        return self._phi_slot

    @property
    def gamma_slot(self) -> int:
        """Index, in build order, of the first Gamma_j entry (j = 0..h-1, row-major)."""
        return self._gamma_slot

    def pattern(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(CSC position -> build-order entry, the entries in build order with zeros where the
        LTV values go, the cost's target weights q_target (h, 3)): what a C step fills."""
        a = self._a_coo.copy()
        a[self._phi_slot:self._gamma_end] = 0.0
        return self._csc_from_coo.copy(), a, self._q_target.copy()

    def values(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q, l, u, A's values in CSC order) of the current problem, copies: what an update changes."""
        return self._q.copy(), self._lower.copy(), self._upper.copy(), self._a_csc.copy()

    def matrices(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """(P, q, A, l, u) of the current problem, copies, for independent checks."""
        q, lower, upper, a_values = self.values()
        a = sp.csc_matrix((a_values, self._a_indices, self._a_indptr), shape=(self.n_rows, self.nz))
        return self._p.copy(), q, a, lower, upper
