"""The robot the simulated drive moves: its physical parameters, read from a plant file of
their own (firmware_sim/plant.toml, or the user's), apart from the controller's model of the
same robot (rhc_hil/defaults.toml [robot])."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from rhc_hil.params import ConfigError, Params, RobotParams

PLANT_FILE = Path(__file__).with_name("plant.toml")


def load_plant(params: Params, path: str | Path | None = None) -> Params:
    """`params` with its [robot] section read from the plant file (PLANT_FILE unless `path`).
    A plant file holds [robot] alone, with every key of it; ConfigError names what is wrong."""
    path = Path(path) if path is not None else PLANT_FILE
    try:
        with path.open("rb") as handle:
            table = tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"plant file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, OSError) as exc:
        raise ConfigError(f"plant file {path}: {exc}") from None
    if set(table) != {"robot"} or not isinstance(table["robot"], dict):
        raise ConfigError(f"plant file {path}: holds [robot] alone, not {sorted(table) or 'nothing'}")
    robot = table["robot"]
    keys = {f.name for f in dataclasses.fields(RobotParams)}
    if set(robot) != keys:
        wrong = sorted(set(robot) - keys) or sorted(keys - set(robot))
        raise ConfigError(f"plant file {path}: [robot] needs exactly {sorted(keys)}; check {wrong[0]}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) and v > 0 for v in robot.values()):
        raise ConfigError(f"plant file {path}: every [robot] value must be a number > 0")
    return params.replace("robot", **{k: float(v) for k, v in robot.items()})
