"""The layer table, enforced: data flows one way (frame -> state -> law -> command -> frame)
and each layer imports only what is below it. Every import counts, including those inside
functions, so a lazy import cannot hide an upward one."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# where each module of the one installed namespace lives in the repository
FOLDERS = {"rhc_hil.controller": ROOT / "controller", "rhc_hil.firmware_sim": ROOT / "firmware_sim",
           "rhc_hil.bus": ROOT / "bus", "rhc_hil": ROOT / "rhc_hil"}
LAW = {f"rhc_hil.controller.{name}" for name in (
    "trajectory", "error_model", "predictor", "delay_id", "limits", "qp", "rhc", "base", "baselines",
    "factory", "kinematics", "latency", "odometry")} | {"rhc_hil.params"}
PROCESS_PREFIXES = ("rhc_hil.firmware_sim", "rhc_hil.controller")  # the controller's modules not in LAW
TOP_PREFIXES = ("rhc_hil.cli", "rhc_hil.argtypes", "rhc_hil.commands", "rhc_hil.run", "rhc_hil.estop",
                "rhc_hil.simulate", "rhc_hil.sim_spec", "rhc_hil.paper", "rhc_hil.figures", "rhc_hil.sentinel",
                "rhc_hil.campaign", "rhc_hil.verdict", "rhc_hil.attack", "rhc_hil.fleet", "rhc_hil.load_telemetry",
                "rhc_hil.codegen", "rhc_hil.step_recording", "rhc_hil.child_argv", "rhc_hil.cia402_run")
# no I/O, no bus, no telemetry, no command line and no clock in the law: time comes in as arguments
LAW_FORBIDS_EXTERNAL = {"argparse", "can", "cantools", "zenoh", "socket", "subprocess", "threading", "signal",
                        "rich", "matplotlib", "e2e", "csv", "json", "time"}
# and the bus server that `python -m` starts in a process of its own
ARGPARSE_ONLY_IN = (*TOP_PREFIXES, "rhc_hil.bus.wire_server")


def layer(module: str) -> str:
    """The layer a module of ours is in."""
    if module in LAW:
        return "law"
    if module == "rhc_hil.bus" or module.startswith("rhc_hil.bus."):
        return "bus"
    if module == "rhc_hil.telemetry" or module.startswith("rhc_hil.telemetry."):
        return "telemetry"
    if module == "rhc_hil.runtime" or module.startswith("rhc_hil.runtime."):
        return "runtime"
    if module.startswith(PROCESS_PREFIXES):
        return "process"
    if module.startswith(TOP_PREFIXES) or module == "rhc_hil":
        return "top"
    raise AssertionError(f"{module} is in no layer: add it to the table")


ALLOWED = {  # what each layer may import of ours
    "runtime": set(),
    "law": {"law"},
    "bus": {"bus"},
    "telemetry": {"telemetry"},
    "process": {"runtime", "law", "bus", "telemetry", "process"},
    "top": {"runtime", "law", "bus", "telemetry", "process", "top"},
}


def modules() -> dict[str, Path]:
    """Every module of the namespace, by its dotted name."""
    found = {}
    for package, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            relative = path.relative_to(folder).with_suffix("")
            parts = [p for p in relative.parts if p != "__init__"]
            name = ".".join([package, *parts])
            if package == "rhc_hil" and parts and parts[0] in ("controller", "firmware_sim", "bus"):
                continue
            found[name] = path
    return found


def imports_of(name: str, path: Path) -> set[str]:
    """Every module `name` imports, anywhere in its body, resolved to absolute names."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return found


MODULES = modules()


def violations(name: str, path: Path) -> list[str]:
    """The imports of one module that break the table."""
    own = layer(name)
    broken = []
    for target in sorted(imports_of(name, path)):
        top = target.split(".")[0]
        if top in ("controller", "firmware_sim", "bus", "bench", "tests"):
            broken.append(f"{target}: import it as rhc_hil.{target}" if top != "bench" else f"{target}: bench")
        elif target.startswith("rhc_hil") and (target in MODULES or target == "rhc_hil"):
            if layer(target) not in ALLOWED[own]:
                broken.append(f"{target} ({layer(target)} layer) from the {own} layer")
        elif own == "law" and top in LAW_FORBIDS_EXTERNAL:
            broken.append(f"{target}: the law does no I/O and knows no bus, telemetry, command line or clock")
        elif top == "argparse" and not name.startswith(ARGPARSE_ONLY_IN):
            broken.append("argparse outside the command line")
    return broken


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_imports_only_downwards(name):
    assert violations(name, MODULES[name]) == []


def test_an_upward_import_is_caught(tmp_path):
    """The check itself can fail: a law module that reached for the bus would."""
    bad = tmp_path / "rhc.py"
    bad.write_text("from rhc_hil.bus.protocol import Encoder\nimport argparse\nimport time\n")
    assert violations("rhc_hil.controller.rhc", bad) == [
        "argparse: the law does no I/O and knows no bus, telemetry, command line or clock",
        "rhc_hil.bus.protocol (bus layer) from the law layer",
        "time: the law does no I/O and knows no bus, telemetry, command line or clock"]


def test_the_layers_cover_the_tree():
    assert {layer(name) for name in MODULES} == {"runtime", "law", "bus", "telemetry", "process", "top"}
    assert LAW <= set(MODULES)


def test_the_drive_imports_nothing_of_the_controller_s():
    """The simulated drive stands on its own, as a real drive does: what both processes use
    (the rig's parameters, the run-time helpers, the bus) lies outside controller/."""
    drive = {name: path for name, path in MODULES.items() if name.startswith("rhc_hil.firmware_sim")}
    assert drive and {name: sorted(t for t in imports_of(name, path) if t.startswith("rhc_hil.controller"))
                      for name, path in drive.items()} == {name: [] for name in drive}
