"""Build a controller by mode name."""

from __future__ import annotations

from rhc_hil.params import MODES, Params

from .base import TrackingController
from .baselines import KanayamaController, OneStepNonlinearController
from .rhc import RHC_MODES, RecedingHorizonController
from .trajectory import Trajectory


def make_controller(params: Params, trajectory: Trajectory, mode: str | None = None) -> TrackingController:
    """A controller for `mode` (default: params.rhc.mode): predictor, paper, none, kanayama, nonlinear."""
    mode = mode or params.rhc.mode
    if mode in RHC_MODES:
        return RecedingHorizonController(params, trajectory, mode)
    if mode == "kanayama":
        return KanayamaController(params, trajectory)
    if mode == "nonlinear":
        return OneStepNonlinearController(params, trajectory)
    raise ValueError(f"unknown mode {mode!r}: use one of {', '.join(MODES)}")
