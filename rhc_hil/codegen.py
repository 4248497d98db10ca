"""Generate, build and size the embedded step: OSQP's generated C for the tracking QP of one
horizon, the step of controller/c/ around it, and a CMake tree that builds with no Python.

    DIR/c/osqp/          the generated solver (matrices mode: the LTV rows change every step)
    DIR/c/rhc_layout.h   the problem's sizes; rhc_layout_data.h the fixed pattern it fills
    DIR/c/*.c, CMakeLists.txt   the step library and the replay check
    DIR/build/           librhc_step.a, librhc_step.so, replay, rhc-controller, protocol_check,
                         loop_core_check

The QP's weights, its pattern and OSQP's settings are frozen into the generated code; Ts,
the limits and the path are the step's run-time configuration.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

import rhc_hil.controller as controller_package
from rhc_hil.bus.protocol import DBC_PATH
from rhc_hil.controller.error_model import discretise
from rhc_hil.controller.limits import CommandLimits
from rhc_hil.controller.qp import ROWS_PER_INPUT, TrackingQp
from rhc_hil.controller.trajectory import Line
from rhc_hil.params import Params

C_SOURCES = Path(controller_package.__file__).resolve().parent / "c"
STEP_FILES = ("rhc_step.c", "rhc_step.h", "replay.c", "CMakeLists.txt", "rhc_controller.c", "can_link.c", "can_link.h",
              "rhc_protocol.c", "rhc_protocol.h", "timeline.c", "timeline.h", "timeline_step.c", "timeline_step.h",
              "latency.c", "latency.h", "rhc_moves.c", "rhc_moves.h", "protocol_check.c", "controller_core.c",
              "controller_core.h", "loop_core_check.c")
TOOLS = {"cmake": "cmake", "cc": "gcc", "size": "binutils"}  # tool -> the Debian package that has it
CACHE_ENV = "RHC_HIL_CODEGEN_CACHE"
# the CPU features of x86-64 level 3 (AVX2, FMA, BMI2 ...), as /proc/cpuinfo names them
X86_64_V3_FEATURES = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"})
X86_64_V3_FLAGS = "-march=x86-64-v3"


class CodegenError(ValueError):
    """Generating or building the step failed; the message is one line."""


def frozen_part(params: Params) -> dict:
    """What the generated code freezes: the horizon, the weights, the pattern's one constant
    (the track width) and OSQP's settings."""
    rhc = params.rhc
    return {"horizon": rhc.horizon, "q": list(rhc.q), "r": list(rhc.r), "a_r": list(rhc.a_r),
            "track_width_m": params.robot.track_width_m, **dataclasses.asdict(params.osqp)}


def cpu_target_flags(machine: str, cpu_flags: str) -> str:
    """The code-generation flags for a CPU: -march=x86-64-v3 on an x86-64 (`machine`, as
    platform.machine() names it) whose `cpu_flags` (the "flags" line of /proc/cpuinfo) hold
    every feature of that level, else none (the compiler's baseline).

    Not -march=native: on an AVX-512 host its vectorised solver gave other iterates than the
    Python step's on the capped first solves, and replay failed."""
    if machine not in ("x86_64", "AMD64"):
        return ""
    return X86_64_V3_FLAGS if X86_64_V3_FEATURES <= set(cpu_flags.split()) else ""


@functools.cache
def host_target_flags() -> str:
    """`cpu_target_flags` of this host, where its C compiler takes them (GCC before 11 has no
    x86-64-v3); else none."""
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    cpu_flags = next((line.split(":", 1)[1] for line in cpuinfo.splitlines() if line.startswith("flags")), "")
    flags = cpu_target_flags(platform.machine(), cpu_flags)
    if not flags or shutil.which("cc") is None:
        return ""
    taken = subprocess.run(["cc", *flags.split(), "-x", "c", "-E", "-"], input="", capture_output=True, text=True)
    return flags if taken.returncode == 0 else ""


def resolve_target_flags(target_flags: str | None) -> str:
    """The flags a build uses: `target_flags`, or the host's where they are None."""
    return host_target_flags() if target_flags is None else target_flags


def build_key(params: Params, target_flags: str | None = None) -> str:
    """A name for one generated step: its frozen part, the target flags it is built with (the
    host's by default), the step's own sources and the headers generated beside them."""
    flags = resolve_target_flags(target_flags)
    digest = hashlib.sha256(json.dumps({**frozen_part(params), "target_flags": flags}, sort_keys=True).encode())
    for name in STEP_FILES:
        digest.update((C_SOURCES / name).read_bytes())
    digest.update(constants_header().encode())
    digest.update(params_header(params).encode())
    return f"h{params.rhc.horizon}-{digest.hexdigest()[:12]}"


def default_dir(params: Params, target_flags: str | None = None) -> Path:
    """Where `--solver codegen` keeps the step it built for these parameters."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "rhc-hil" / "codegen")
    return root / build_key(params, target_flags)


def check_tools() -> None:
    """Raise a one-line error naming the Debian package of the first tool missing."""
    for tool, package in TOOLS.items():
        if shutil.which(tool) is None:
            raise CodegenError(f"{tool} not found: install it with `apt-get install {package}`")


def tracking_qp(params: Params) -> TrackingQp:
    """The single-input tracking QP of the run, filled with one typical step (equality rows
    for the prediction, inequalities for the limits) and set up, as the Python step sets it up."""
    rhc = params.rhc
    qp = TrackingQp(rhc.horizon, False, rhc.q, rhc.r, rhc.a_r, CommandLimits.from_params(params),
                    rhc.sample_time_s, params.osqp)
    v_r, w_r = np.full(rhc.horizon, 0.2), np.full(rhc.horizon, 0.3)
    phi, _, gamma = discretise(v_r, w_r, rhc.sample_time_s, 0.0, fractional=False)
    feedforward = np.column_stack([v_r, w_r])
    qp.update(np.array([0.01, 0.02, 0.03]), phi, gamma, None, feedforward, np.zeros(2), None)
    qp.setup()
    return qp


def layout_headers(qp: TrackingQp) -> tuple[str, str]:
    """rhc_layout.h (sizes) and rhc_layout_data.h (the pattern the step fills), as text."""
    sizes = {"RHC_H": qp.h, "RHC_NU": qp.nu, "RHC_NX": qp.nx, "RHC_NZ": qp.nz, "RHC_NROWS": qp.n_rows,
             "RHC_NNZ_A": qp.nnz_a, "RHC_PHI_SLOT": qp.phi_slot, "RHC_GAMMA_SLOT": qp.gamma_slot,
             "RHC_ROWS_PER_INPUT": ROWS_PER_INPUT,
             "RHC_USE_CAPPED_ITERATE": int(qp.settings.on_max_iter == "iterate")}
    layout = ["/* Generated by rhc-hil codegen: the sizes of the tracking QP, and whether a solve that",
              " * reaches max_iter gives its last iterate (1) or counts as failed (0). */", "#ifndef RHC_LAYOUT_H",
              "#define RHC_LAYOUT_H", *(f"#define {name} {value}" for name, value in sizes.items()),
              "#endif", ""]

    def numbers(values, fmt: str) -> str:
        items = [fmt.format(float(v) if "r" in fmt else int(v)) for v in values]
        return ",\n  ".join(", ".join(items[i:i + 8]) for i in range(0, len(items), 8))

    csc_from_coo, a_coo, q_target = qp.pattern()
    data = ["/* Generated by rhc-hil codegen: the fixed pattern of A and the cost's target weights. */",
            "#ifndef RHC_LAYOUT_DATA_H", "#define RHC_LAYOUT_DATA_H", '#include "rhc_layout.h"',
            "/* CSC position k of A takes entry rhc_csc_from_coo[k] of the entries in build order */",
            f"static const int rhc_csc_from_coo[RHC_NNZ_A] = {{\n  {numbers(csc_from_coo, '{:d}')}}};",
            "/* the entries in build order: constants, and zeros where Phi_j and Gamma_j go */",
            f"static const double rhc_a_coo_init[RHC_NNZ_A] = {{\n  {numbers(a_coo, '{!r}')}}};",
            "/* q_x = rhc_q_target[j] * e0: -2 Q A_r^(j+1) (Eq. 39) */",
            "static const double rhc_q_target[RHC_H][3] = {\n  "
            + ",\n  ".join("{" + numbers(row, "{!r}") + "}" for row in q_target) + "};",
            "#endif", ""]
    return "\n".join(layout), "\n".join(data)


def params_header(params: Params) -> str:
    """rhc_params.h: the robot and its limits, compiled into the C controller as an embedded
    target's configuration is."""
    robot, lim, rhc = params.robot, params.limits, params.rhc
    values = {"RHC_PARAM_WHEEL_RADIUS_M": robot.wheel_radius_m, "RHC_PARAM_TRACK_WIDTH_M": robot.track_width_m,
              "RHC_PARAM_V_MAX": lim.v_max, "RHC_PARAM_W_MAX": lim.w_max,
              "RHC_PARAM_WHEEL_SPEED_MAX": lim.wheel_speed_max, "RHC_PARAM_ACCEL_MAX": lim.accel_max,
              "RHC_PARAM_ANG_ACCEL_MAX": lim.ang_accel_max, "RHC_PARAM_FILTER_RATIO": rhc.prediction_filter_ratio,
              "RHC_PARAM_LINE_SPEED": Line().vx, "RHC_PARAM_PLAN_MOVES": rhc.plan_moves}
    lines = ["/* Generated by rhc-hil codegen: the robot, its limits and the robust filter, from the",
             " * parameter file. */", "#ifndef RHC_PARAMS_H", "#define RHC_PARAMS_H",
             *(f"#define {name} {float(value)!r}" for name, value in values.items()), "#endif", ""]
    return "\n".join(lines)


def constants_header() -> str:
    """rhc_constants.h: what the C controller shares with the Python one, from the DBC and
    the Python modules that hold it: the E2E counter rules, the time stamps' resolution, the
    plan's numbering and length, the rejoin's search, the learning's patience, the periods it
    supports and the log's columns. Nothing of it is copied by hand."""
    from rhc_hil.bus import protocol
    from rhc_hil.controller import firmware_policy, process, runlog
    from rhc_hil.controller.config import C_TS_RANGE_S
    from rhc_hil.runtime import realtime

    values = {"RHC_COUNTER_MODULO": protocol.COUNTER_MODULO, "RHC_MAX_COUNTER_DELTA": protocol.MAX_COUNTER_DELTA,
              "RHC_RESYNC_RUN": protocol.RESYNC_RUN, "RHC_LATE_WINDOW": protocol.LATE_WINDOW,
              "RHC_TIME_LSB_S": float(protocol.TIME_LSB_S), "RHC_TIME_STEPS": protocol.TIME_STEPS,
              "RHC_TIME_WRAP_S": float(protocol.TIME_WRAP_S), "RHC_PLAN_MODULO": protocol.PLAN_MODULO,
              "RHC_MAX_PLAN_MOVES": protocol.MAX_PLAN_MOVES, "RHC_REJOIN_WINDOW_S": float(process.REJOIN_WINDOW_S),
              "RHC_REJOIN_SPAN_S": float(process.REJOIN_SPAN_S), "RHC_MAX_LATENCY_S": float(process.MAX_LATENCY_S),
              "RHC_FIRMWARE_POLL_S": float(process.FIRMWARE_POLL_S),
              "RHC_CLEAR_AGAIN_S": float(firmware_policy.CLEAR_AGAIN_S),
              "RHC_RUNAWAY_S": float(realtime.RUNAWAY_S), "RHC_DEFAULT_PRIORITY": realtime.DEFAULT_PRIORITY,
              "RHC_TS_MIN_S": float(C_TS_RANGE_S[0]), "RHC_TS_MAX_S": float(C_TS_RANGE_S[1])}
    lines = ["/* Generated by rhc-hil codegen: the constants the C controller shares with the Python one",
             " * (bus/rhc.dbc, bus/protocol.py, controller/process.py, config.py, firmware_policy.py, runlog.py,",
             " * rhc_hil/runtime/realtime.py). */",
             "#ifndef RHC_CONSTANTS_H", "#define RHC_CONSTANTS_H",
             *(f"#define {name} {value!r}" for name, value in values.items()),
             f"#define RHC_LOG_COLUMNS \"{','.join(runlog.LOG_COLUMNS)}\"", "#endif", ""]
    return "\n".join(lines)


def generate(params: Params, out: Path, progress: Callable[[str], None] = print,
             target_flags: str | None = None) -> dict:
    """Generate the QP and the step's C tree in out/c, build it in out/build with
    `target_flags` (the host's by default, `host_target_flags`), and size it."""
    check_tools()
    flags = resolve_target_flags(target_flags)
    out = Path(out)
    tree, build = out / "c", out / "build"
    tree.mkdir(parents=True, exist_ok=True)
    progress(f"generating the tracking QP for h = {params.rhc.horizon} (OSQP, matrices mode)")
    qp = tracking_qp(params)
    try:
        qp.solver_handle().codegen(str(tree / "osqp"), parameters="matrices", extension_name=None,
                                   force_rewrite=True)
    except (AssertionError, OSError) as exc:
        raise CodegenError(f"OSQP code generation failed: {exc}") from None
    layout, data = layout_headers(qp)
    (tree / "rhc_layout.h").write_text(layout)
    (tree / "rhc_layout_data.h").write_text(data)
    (tree / "rhc_params.h").write_text(params_header(params))
    (tree / "rhc_constants.h").write_text(constants_header())
    for name in STEP_FILES:
        shutil.copyfile(C_SOURCES / name, tree / name)
    progress("generating the frames' C pack and unpack code from the DBC (cantools)")
    run_tool([sys.executable, "-m", "cantools", "generate_c_source", "--database-name", "rhc_dbc", "--use-round",
              "-o", str(tree), str(DBC_PATH)], "cantools generate_c_source")
    (tree / "frozen.json").write_text(json.dumps(frozen_part(params), indent=2) + "\n")
    progress(f"building with cmake (-Wall -Wextra -Werror{', ' + flags if flags else ''})")
    run_tool(["cmake", "-S", str(tree), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release",
              f"-DRHC_TARGET_FLAGS={flags}"], "cmake configure")
    run_tool(["cmake", "--build", str(build), "-j", "2"], "cmake build")
    run_tool([str(build / "protocol_check")], "the C frames' known answers (protocol_check)")
    run_tool([str(build / "loop_core_check")], "the C loop core on a simulated clock (loop_core_check)")
    report = {"horizon": params.rhc.horizon, "dir": str(out), "library": str(build / "librhc_step.so"),
              "replay": str(build / "replay"), "controller": str(build / "rhc-controller"),
              "target_flags": flags, **memory_report(build / "librhc_step.a")}
    (out / "codegen.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


RECORDING = "recording.bin"


def checked_build(params: Params, out: Path, *, record_steps: int = 1000, passes: int = 100,
                  target_flags: str | None = None, delay_s: float = 0.56,
                  progress: Callable[[str], None] = print) -> dict:
    """Generate and build the step (`generate`), record `record_steps` closed-loop steps of
    the Python step on the eight at D = `delay_s`, and replay them `passes` times in C: the
    build's report with the replay's (its agreement, sizes and step times) as
    `replay_check`, also written as out/codegen.json. CodegenError if the replay cannot run."""
    from rhc_hil.controller.trajectory import FigureEight
    from rhc_hil.step_recording import record_run, write_recording

    out = Path(out)
    report = generate(params, out, progress, target_flags)
    progress(f"recording {record_steps} closed-loop steps of the Python step (eight, D = {delay_s} s)")
    recording = out / "c" / RECORDING
    write_recording(record_run(params, FigureEight(), record_steps, delay_s), recording)
    progress(f"replaying them {passes} times in C")
    done = subprocess.run([report["replay"], str(recording), "--passes", str(passes)], capture_output=True, text=True)
    if done.returncode not in (0, 1) or not done.stdout.strip():
        raise CodegenError(f"replay failed: {done.stderr.strip() or done.returncode}")
    report["replay_check"] = json.loads(done.stdout)
    (out / "codegen.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def run_tool(argv: list[str], what: str) -> None:
    """Run a build tool; its failure is one line with the last line it printed."""
    done = subprocess.run(argv, capture_output=True, text=True)
    if done.returncode != 0:
        lines = [line.strip() for line in (done.stderr + done.stdout).splitlines() if line.strip()]
        errors = [line for line in lines if "error" in line.lower()]
        shown = (errors or lines or [f"exit {done.returncode}"])[0]
        raise CodegenError(f"{what} failed: {shown}")


def memory_report(archive: Path) -> dict:
    """Code size and static memory of the step library, from `size` of each object in it:
    text (code and constants), data and bss; the solver's workspace alone is workspace.c.o."""
    done = subprocess.run(["size", str(archive)], capture_output=True, text=True, check=True)
    total = {"text": 0, "data": 0, "bss": 0}
    workspace = step = 0
    for line in done.stdout.splitlines()[1:]:
        fields = line.split()
        if len(fields) < 6:
            continue
        text, data, bss = (int(v) for v in fields[:3])
        total["text"] += text
        total["data"] += data
        total["bss"] += bss
        name = fields[5]  # "NAME.c.o (ex ARCHIVE)"
        if name.startswith("workspace"):
            workspace = data + bss
        if name.startswith("rhc_step"):
            step = data + bss
    return {"code_bytes": total["text"], "static_bytes": total["data"] + total["bss"],
            "workspace_static_bytes": workspace, "step_static_bytes": step}


def compiled_controller(params: Params, trajectory, mode: str, progress: Callable[[str], None] = print):
    """The robust (or predictor) controller with its step in C, built first if need be."""
    from rhc_hil.controller.compiled import CompiledRhc, StepLibrary, check_compiled_mode

    check_compiled_mode(mode)
    library, horizon = ensure_built(params, progress)
    return CompiledRhc(params, trajectory, StepLibrary(library, horizon), mode)


def ensure_built(params: Params, progress: Callable[[str], None] = print) -> tuple[Path, int]:
    """(path of librhc_step.so, horizon) for these parameters, generated and built once."""
    out = default_dir(params)
    library = out / "build" / "librhc_step.so"
    if not library.is_file():
        progress(f"no compiled step for these parameters yet: building it in {out} (about 15 s)")
        generate(params, out, progress)
    return library, params.rhc.horizon
