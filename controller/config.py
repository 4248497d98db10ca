"""What the controller process is told: its typed configuration and its defaults."""

from __future__ import annotations

from dataclasses import dataclass

HEARTBEAT_WAIT_S = 10.0
TS_RANGE_S = (0.01, 0.1)  # the control periods the Python controller supports, s
# and the C controller's (rhc-controller): its step at h = 40 takes about 0.2 ms, so 1 kHz
C_TS_RANGE_S = (0.001, 0.1)
# The plan's first move acts this long after the measured latency: room for the step's own
# computation and the drive's loop tick, so that each move acts at the instant planned.
PLAN_LEAD_S = 0.005


@dataclass(frozen=True)
class ControllerConfig:
    """What the controller process is told (rhc-hil controller's options)."""

    interface: str | None = None
    channel: str | None = None
    node: int = 1
    trajectory: str = "eight"
    offset: tuple[float, float] = (0.0, 0.0)   # the trajectory moved by (dx, dy), m (a fleet's robots)
    mode: str = "robust"
    ts: float = 0.1
    duration: float = 0.0                 # 0: run until stopped
    initial_delay: float = 0.0            # latency assumed until it is measured
    plan_lead: float = PLAN_LEAD_S
    latency_window: int = 20
    latency_change_run: int = 5
    latency_threshold: float = 0.005
    stale_periods: int = 3
    clock: str = "shared"                 # shared | separate
    fault_recovery: str = "clear"         # clear | hold
    heartbeat_timeout: float = HEARTBEAT_WAIT_S
    config: str | None = None             # TOML parameter file
    out: str | None = None
    progress: bool = False
    zenoh_config: str | None = None
    robot: str | None = None
    telemetry_rate: float = 0.0
    no_telemetry: bool = False
    key: str | None = None                # key file (None: RHC_HIL_KEY_FILE, else unauthenticated)
    on_intrusion: str = "stop"            # stop | count
    intrusion_threshold: tuple[int, float] | None = None  # (evidence, window s); None: bus.secoc's default
    new_state: bool = False               # start the freshness state afresh (fail closed otherwise)
    fd: bool = False                      # a CAN FD bus: FD frames, the pose in one PoseSample
    begin_on_signal: bool = False         # once ready, hold the robot still until SIGUSR1 (a fleet's start)
    solver: str = "osqp"                  # osqp | codegen
    compiled_library: str | None = None   # the built C step (librhc_step.so) when solver is codegen
    realtime: str | None = None           # --realtime's value (rhc_hil.runtime.realtime); None: normal priority
    cpu: int | None = None                # the loop thread's CPU (None: any)
    spin_after: float = 0.0               # a test's runaway: each step spins past its period from this s (0: off)
