"""The rig's parameters, read by the controller and the drive alike (so that neither imports
the other's): one TOML file whose defaults are the paper's Section 5.2 and Eq. 54.

Every key has a type and a valid range. `load_params` reads a user file on top
of the shipped defaults and raises `ConfigError` with a one-line message that
names the offending key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULTS_FILE = Path(__file__).with_name("defaults.toml")
HIDDEN_DELAY_GRID_S = 0.02  # the robust mode's hidden-delay candidates are this far apart
ON_MAX_ITER = ("iterate", "fallback")  # what a solve that reaches osqp.max_iter gives
MODES = ("robust", "predictor", "paper", "none", "kanayama", "nonlinear")


class ConfigError(ValueError):
    """A configuration value or file is unusable; the message is one line."""


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class RobotParams:
    """Physical robot of Eq. 8: mass, yaw inertia, track width and wheel radius."""

    mass_kg: float = 5.0
    inertia_kg_m2: float = 0.05
    track_width_m: float = 0.2
    wheel_radius_m: float = 0.03


@dataclass(frozen=True)
class LimitParams:
    """Velocity limits of Eqs. 51 and 54, plus acceleration limits between steps."""

    v_max: float = 0.5
    w_max: float = 5.0
    wheel_speed_max: float = 0.5 / 0.03
    accel_max: float = 2.0
    ang_accel_max: float = 20.0

# A plan's moves are numbered by how many follow each, in WheelCmd's 4-bit Remaining (bus/rhc.dbc)
PLAN_MOVES_MAX = 16


@dataclass(frozen=True)
class RhcParams:
    """Receding-horizon settings: Ts, h, the delay D and the weights of Eqs. 35 and 39."""

    sample_time_s: float = 0.1
    horizon: int = 4
    mode: str = "robust"
    delay_s: float = 0.0
    a_r: tuple[float, float, float] = (0.65, 0.65, 0.65)
    q: tuple[float, float, float] = (4.0, 40.0, 0.1)
    r: tuple[float, float] = (0.001, 0.001)
    prediction_filter_ratio: float = 1.0
    hidden_delay_max_s: float = 0.5
    plan_moves: int = 16      # moves of each plan put on the bus, a frame each


@dataclass(frozen=True)
class OsqpParams:
    """OSQP tolerances and the iteration budget of one solve.

    on_max_iter says what a solve that uses its whole budget gives: "iterate", its last ADMM
    iterate (a real-time budget; the guard then bounds the command), or "fallback", a failed
    solve (the previous plan, then the feed-forward). scaling is OSQP's number of Ruiz
    equilibration passes and check_termination how many ADMM iterations pass between
    convergence tests; both are frozen into the generated C step too."""

    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 100
    on_max_iter: str = "iterate"
    scaling: int = 0
    check_termination: int = 5


@dataclass(frozen=True)
class KanayamaParams:
    """Gains of the Kanayama et al. (1990) tracking law."""

    kx: float = 2.0
    ky: float = 25.0
    ktheta: float = 10.0


@dataclass(frozen=True)
class NonlinearParams:
    """Weights of the one-step nonlinear optimal controller, cost J of Section 5.3."""

    q: tuple[float, float, float] = (4.0, 40.0, 0.1)
    r: tuple[float, float] = (0.001, 0.001)


@dataclass(frozen=True)
class Params:
    """All parameters, one field per TOML section."""

    robot: RobotParams = field(default_factory=RobotParams)
    limits: LimitParams = field(default_factory=LimitParams)
    rhc: RhcParams = field(default_factory=RhcParams)
    osqp: OsqpParams = field(default_factory=OsqpParams)
    kanayama: KanayamaParams = field(default_factory=KanayamaParams)
    nonlinear: NonlinearParams = field(default_factory=NonlinearParams)

    def replace(self, section: str, **values: Any) -> Params:
        """Return a copy with some keys of one section changed, validated."""
        new_section = dataclasses.replace(getattr(self, section), **values)
        params = dataclasses.replace(self, **{section: new_section})
        validate(params)
        return params


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Check `value` has the shape and type of `default` and return it converted."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{name} must be finite, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple) or len(value) != len(default):
            raise ConfigError(f"{name} must be a list of {len(default)} numbers, got {value!r}")
        return tuple(_coerce(f"{name}[{i}]", v, float(d)) for i, (v, d) in enumerate(zip(value, default, strict=True)))
    raise ConfigError(f"{name}: unsupported type")  # pragma: no cover


def validate(params: Params) -> None:
    """Check ranges that types alone do not catch; raise ConfigError naming the key."""
    for section in ("robot", "limits"):
        for f in dataclasses.fields(getattr(params, section)):
            _positive(f"{section}.{f.name}", getattr(getattr(params, section), f.name))
    rhc = params.rhc
    _positive("rhc.sample_time_s", rhc.sample_time_s)
    if not 1 <= rhc.horizon <= 200:
        raise ConfigError(f"rhc.horizon must be in 1..200, got {rhc.horizon}")
    if not 2 <= rhc.plan_moves <= PLAN_MOVES_MAX:  # the drive learns a plan's step from two of its moves
        raise ConfigError(f"rhc.plan_moves must be in 2..{PLAN_MOVES_MAX}, got {rhc.plan_moves}")
    if rhc.mode not in MODES:
        raise ConfigError(f"rhc.mode must be one of {', '.join(MODES)}, got {rhc.mode!r}")
    if not 0 <= rhc.delay_s <= 5.0:
        raise ConfigError(f"rhc.delay_s must be in [0, 5] s, got {rhc.delay_s}")
    if not 0 <= rhc.prediction_filter_ratio <= 10.0:
        raise ConfigError(f"rhc.prediction_filter_ratio must be in [0, 10], got {rhc.prediction_filter_ratio}")
    if not (rhc.hidden_delay_max_s == 0 or HIDDEN_DELAY_GRID_S * 2 <= rhc.hidden_delay_max_s <= 2.0):
        raise ConfigError(f"rhc.hidden_delay_max_s must be 0 (off) or in [{HIDDEN_DELAY_GRID_S * 2:g}, 2] s, "
                          f"got {rhc.hidden_delay_max_s}")
    for i, a in enumerate(rhc.a_r):
        if not 0 < a < 1:
            raise ConfigError(f"rhc.a_r[{i}] must be in (0, 1) (Eq. 35), got {a}")
    for name, weights in (("rhc.q", rhc.q), ("rhc.r", rhc.r), ("nonlinear.q", params.nonlinear.q)):
        for i, w in enumerate(weights):
            if w < 0:
                raise ConfigError(f"{name}[{i}] must be >= 0, got {w}")
    for name, weights in (("rhc.r", rhc.r), ("nonlinear.r", params.nonlinear.r)):
        for i, w in enumerate(weights):
            if not w > 0:
                raise ConfigError(f"{name}[{i}] must be > 0, got {w}")
    _positive("osqp.eps_abs", params.osqp.eps_abs)
    _positive("osqp.eps_rel", params.osqp.eps_rel)
    _positive("osqp.max_iter", params.osqp.max_iter)
    _positive("osqp.check_termination", params.osqp.check_termination)
    if not 0 <= params.osqp.scaling <= 100:
        raise ConfigError(f"osqp.scaling must be in [0, 100] (Ruiz equilibration passes), got {params.osqp.scaling}")
    if params.osqp.on_max_iter not in ON_MAX_ITER:
        raise ConfigError(f"osqp.on_max_iter must be one of {', '.join(ON_MAX_ITER)}, "
                          f"got {params.osqp.on_max_iter!r}")


def params_from_dict(data: dict[str, Any], source: str = "config") -> Params:
    """Build Params from a parsed TOML table; unknown sections or keys are errors."""
    sections: dict[str, Any] = {}
    defaults = Params()
    known = {f.name for f in dataclasses.fields(Params)}
    for section_name, table in data.items():
        if section_name not in known:
            raise ConfigError(f"{source}: unknown section [{section_name}] (known: {', '.join(sorted(known))})")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section_name}] must be a table")
        default_section = getattr(defaults, section_name)
        fields = {f.name: getattr(default_section, f.name) for f in dataclasses.fields(default_section)}
        values = {}
        for key, value in table.items():
            if key not in fields:
                raise ConfigError(f"{source}: unknown key {section_name}.{key}")
            values[key] = _coerce(f"{section_name}.{key}", value, fields[key])
        sections[section_name] = dataclasses.replace(default_section, **values)
    params = dataclasses.replace(defaults, **sections)
    try:
        validate(params)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return params


def load_params(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Params:
    """Read the shipped defaults, then the user's TOML file on top (Section 5.2, Eq. 54),
    then `overrides` ("section.key" = value) on top of both."""
    base = _merged(_read_toml(DEFAULTS_FILE), _read_toml(Path(path)) if path is not None else {})
    source = str(path) if path else str(DEFAULTS_FILE)
    if overrides:
        base = _merged(base, override_tables(overrides))
        source = f"{source} with {', '.join(overrides)}"
    return params_from_dict(base, source=source)


def override_tables(overrides: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """"section.key" = value pairs as TOML tables; ConfigError for a key not of that shape."""
    tables: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        if not section or not name or "." in name:
            raise ConfigError(f"{key!r} is not SECTION.KEY of the TOML file (e.g. rhc.horizon)")
        tables.setdefault(section, {})[name] = value
    return tables


def config_with(path: str | Path | None, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The user's TOML file (none: empty) with `overrides` on top, as tables to write out as
    a file of its own; checked as load_params would read it."""
    load_params(path, overrides)
    return _merged(_read_toml(Path(path)) if path is not None else {}, override_tables(overrides))


def _merged(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """`top`'s tables over `base`'s, key by key."""
    merged = dict(base)
    for section, table in top.items():
        if isinstance(table, dict) and isinstance(merged.get(section), dict):
            merged[section] = {**merged[section], **table}
        else:
            merged[section] = table
    return merged


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def params_as_dict(params: Params) -> dict[str, Any]:
    """The parameters as plain nested dicts (for summaries and the config query)."""
    return dataclasses.asdict(params)
