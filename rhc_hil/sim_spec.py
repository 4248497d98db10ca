"""An offline run as a typed value: `SimSpec` names every input of `rhc-hil simulate`, checks
them on construction, and `run_simulation(spec)` runs it. The command line and the campaigns
build specs; nothing else assembles an offline run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from rhc_hil.controller.trajectory import Trajectory, TrajectoryError
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.params import MODES, ConfigError, Params, load_params

from .simulate import SimResult, simulate

SOLVERS = ("osqp", "codegen")
MAX_DURATION_S = 3600.0


class SpecError(ValueError):
    """A field of a run's spec is unusable; the message is one line naming it."""


@dataclass(frozen=True)
class SimSpec:
    """The offline closed loop's inputs. The plant delays every command by `plant_delay_s`,
    or, when that is None, by delay_s * (1 + delay_mismatch): the controller plans for D =
    delay_s (Section 4). `params` overrides keys of the TOML file, "section.key" = value."""

    trajectory: str = "eight"
    reverse: bool = False
    mode: str = "robust"
    delay_s: float = 0.0
    plant_delay_s: float | None = None
    delay_mismatch: float = 0.0
    duration_s: float = 60.0
    start: tuple[float, float, float] | None = None
    wheel_dynamics: bool = False
    config: str | None = None
    solver: str = "osqp"
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("reverse", "wheel_dynamics"):
            if not isinstance(getattr(self, name), bool):
                raise SpecError(f"{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("trajectory", "config"):
            if not isinstance(getattr(self, name), str) and not (name == "config" and self.config is None):
                raise SpecError(f"{name} must be text, got {getattr(self, name)!r}")
        if self.mode not in MODES:
            raise SpecError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.solver not in SOLVERS:
            raise SpecError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.solver == "codegen":
            from rhc_hil.controller.compiled import CompiledStepError, check_compiled_mode

            try:
                check_compiled_mode(self.mode)
            except CompiledStepError as exc:
                raise SpecError(f"solver codegen: {exc}") from None
        for name in ("delay_s", "delay_mismatch", "duration_s"):
            if not _finite(getattr(self, name)):
                raise SpecError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        if not 0.0 < self.duration_s <= MAX_DURATION_S:
            raise SpecError(f"duration_s must be in (0, {MAX_DURATION_S:g}] s, got {self.duration_s:g}")
        if self.plant_delay_s is not None:
            if not _finite(self.plant_delay_s) or self.plant_delay_s < 0:
                raise SpecError(f"plant_delay_s must be >= 0 s, got {self.plant_delay_s!r}")
            if self.delay_mismatch:
                raise SpecError("give plant_delay_s or delay_mismatch, not both")
        if not self.delay_mismatch >= -1.0:
            raise SpecError(f"delay_mismatch must be >= -1 (the plant's delay is D (1 + mismatch)), "
                            f"got {self.delay_mismatch:g}")
        if self.start is not None:
            if len(self.start) != 3 or not all(_finite(v) for v in self.start):
                raise SpecError(f"start must be three finite numbers X, Y, THETA, got {self.start!r}")
            object.__setattr__(self, "start", tuple(float(v) for v in self.start))
        self.resolve()  # the delay, the parameters and the trajectory, checked now

    @property
    def plant_delay(self) -> float:
        """The plant's delay, s."""
        return self.delay_s * (1.0 + self.delay_mismatch) if self.plant_delay_s is None else self.plant_delay_s

    def resolve(self) -> tuple[Params, Trajectory]:
        """The parameters (the file, its overrides, D and the mode) and the trajectory;
        SpecError naming what is wrong."""
        try:
            params = load_params(self.config, self.params)
            params = params.replace("rhc", delay_s=self.delay_s, mode=self.mode)
            trajectory = make_trajectory(self.trajectory, reverse=self.reverse)
        except (ConfigError, TrajectoryError, OSError, TypeError) as exc:
            raise SpecError(str(exc).splitlines()[0]) from None
        return params, trajectory


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def run_simulation(spec: SimSpec, say=lambda line: None) -> SimResult:
    """Run the offline closed loop of `spec` (rhc_hil.simulate.simulate); `say` hears the
    build's lines when the solver is the generated C step."""
    params, trajectory = spec.resolve()
    if spec.solver == "codegen":
        from .codegen import compiled_controller

        controller = compiled_controller(params, trajectory, spec.mode, say)
    else:
        from rhc_hil.controller.factory import make_controller

        controller = make_controller(params, trajectory, spec.mode)
    start = spec.start if spec.start is not None else trajectory.start_pose
    return simulate(controller, start, spec.duration_s, spec.plant_delay, wheel_dynamics=spec.wheel_dynamics)
