"""`rhc-hil monitor`: a live dashboard of every robot seen on Zenoh.

It subscribes to rhc/** and to the liveliness tokens rhc/*/*. A process whose token
disappears is marked lost at once (the liveliness DELETE arrives within the session's
lease, immediately when the peer's TCP link drops). `--json --duration S` prints a
machine-readable summary instead of the dashboard.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from .schemas import SENTINEL, WIRE, is_site

RATE_WINDOW_S = 2.0


@dataclass
class ProcessView:
    """What the monitor knows of one process of one robot."""

    alive: bool = False
    seen_at: float | None = None
    lost_at: float | None = None
    messages: int = 0
    arrivals: deque = field(default_factory=lambda: deque(maxlen=500))
    last: dict = field(default_factory=dict)

    def rate_hz(self, now: float) -> float:
        """State messages per second over the last RATE_WINDOW_S."""
        recent = [t for t in self.arrivals if now - t <= RATE_WINDOW_S]
        return len(recent) / RATE_WINDOW_S


class Monitor:
    """Collects telemetry and liveliness into ProcessViews, keyed (robot, process)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.views: dict[tuple[str, str], ProcessView] = {}
        self.events: list[dict] = []

    def _view(self, robot: str, process: str) -> ProcessView:
        return self.views.setdefault((robot, process), ProcessView())

    def on_sample(self, sample) -> None:
        """A telemetry sample on rhc/<robot>/<process>/<topic>."""
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4:
            return
        _, robot, process, topic = parts
        try:
            payload = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        now = time.time()
        with self.lock:
            view = self._view(robot, process)
            view.messages += 1
            if topic == "state":
                view.arrivals.append(now)
            view.last[topic] = payload

    def on_liveliness(self, sample) -> None:
        """A liveliness token rhc/<robot>/<process> appeared (PUT) or went (DELETE)."""
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3:
            return
        _, robot, process = parts
        now = time.time()
        alive = "DELETE" not in str(sample.kind)
        with self.lock:
            view = self._view(robot, process)
            view.alive = alive
            if alive:
                view.seen_at, view.lost_at = now, None
            else:
                view.lost_at = now
            self.events.append({"time": now, "robot": robot, "process": process, "alive": alive})

    def snapshot(self) -> dict:
        """Everything seen, as plain data."""
        now = time.time()
        robots: dict = {}
        with self.lock:
            for (robot, process), view in sorted(self.views.items()):
                state = view.last.get("state", {})
                entry = {"alive": view.alive, "lost_at": view.lost_at, "seen_at": view.seen_at,
                         "messages": view.messages, "state_rate_hz": view.rate_hz(now), "last_state": state,
                         "last_health": view.last.get("health", {})}
                robots.setdefault(robot, {})[process] = entry
            return {"time": now, "robots": robots, "events": list(self.events)}


def _row(robot: str, processes: dict) -> list[str]:
    ctrl, fw = processes.get("controller", {}), processes.get("firmware", {})
    cstate, fstate = ctrl.get("last_state", {}), fw.get("last_state", {})
    error = cstate.get("error")
    err_mm = f"{math.hypot(error[0], error[1]) * 1e3:.1f}" if error else "-"
    latency = cstate.get("latency", {}).get("delay_s")

    def status(entry):
        if not entry:
            return "-"
        return "[green]alive[/]" if entry["alive"] else "[red]LOST[/]"

    return [robot, status(ctrl), status(fw), err_mm, "-" if latency is None else f"{latency * 1e3:.1f}",
            f"{cstate.get('loop_rate_hz', 0):.1f}" if cstate else "-", str(cstate.get("overruns", "-")),
            f"{fstate.get('state', '-')}" + (f" faults={fstate['faults']}" if fstate.get("faults") else ""),
            f"{refused(ctrl)} / {refused(fw)}"]


def refused(entry: dict) -> str:
    """A process's refused frames from its last health sample: the count, then its commonest
    cause (e2e, mac, freshness, rate, ...); an intrusion in red. "-" before any health sample."""
    health = (entry or {}).get("last_health") or {}
    if not health:
        return "-"
    causes = {cause: count for cause, count in (health.get("refusals_by_cause") or {}).items() if count}
    text = "0"
    if causes:
        commonest = max(causes, key=causes.get)
        text = f"{sum(causes.values())} ({commonest} {causes[commonest]}" + (", ..." if len(causes) > 1 else "") + ")"
    return f"[red]{text} intrusion[/]" if health.get("intrusion") else text


def render(snapshot: dict):
    """The dashboard table."""
    from rich.table import Table

    table = Table(title="rhc-hil monitor (Zenoh rhc/**)", caption=bus_line(snapshot))
    for col in ("robot", "controller", "firmware", "error [mm]", "latency [ms]", "loop [Hz]", "overruns",
                "driver state", "refused (ctl / fw)"):
        table.add_column(col)
    for robot, processes in snapshot["robots"].items():
        if not is_site(robot):
            table.add_row(*_row(robot, processes))
    return table


def bus_line(snapshot: dict) -> str | None:
    """Each bit-timed bus's load, drops and worst queueing delay (rhc/<bus>/wire/state), and
    the host's sentinel lateness (rhc/<host>/sentinel/state), a line each, if one publishes."""
    lines = []
    for name, processes in snapshot["robots"].items():
        sentinel = (processes.get(SENTINEL) or {}).get("last_state")
        if sentinel:
            lines.append(f"{name} sentinel: wake-up lateness up to {sentinel['lateness_s_max'] * 1e3:.1f} ms in the "
                         f"last second; {sentinel['overruns']} of {sentinel['periods']} periods overran")
        wire = processes.get(WIRE)
        state = (wire or {}).get("last_state")
        if not state:
            continue
        last, worst = state.get("load_pct_last_window"), state.get("queue_delay_us_p99_worst")
        lines.append(f"{name} {state['bitrate'] / 1e3:g} kbit/s: load {state['load_pct']:.1f} % over the run, "
                     f"{'-' if last is None else f'{last:.1f}'} % in the last 100 ms; dropped {state['dropped']}; "
                     f"worst queueing p99 {'-' if worst is None else f'{worst:.0f}'} us"
                     + ("" if wire["alive"] else " [red](LOST)[/]"))
    return "\n".join(lines) or None


def run_monitor(zenoh_config: str | None, duration: float, as_json: bool) -> int:
    """Run the monitor until `duration` (0: on) or Ctrl-C: a live table, or with `as_json` a
    machine-readable snapshot at the end."""
    from .session import open_session

    monitor = Monitor()
    session = open_session(zenoh_config)
    sub = session.declare_subscriber("rhc/**", monitor.on_sample)
    live = session.liveliness().declare_subscriber("rhc/**", handler=monitor.on_liveliness, history=True)
    end = time.monotonic() + duration if duration else None
    try:
        if as_json:
            while end is None or time.monotonic() < end:
                time.sleep(0.1)
            print(json.dumps(monitor.snapshot(), indent=2))
        else:
            from rich.live import Live

            with Live(render(monitor.snapshot()), refresh_per_second=4) as screen:
                while end is None or time.monotonic() < end:
                    time.sleep(0.25)
                    screen.update(render(monitor.snapshot()))
    except KeyboardInterrupt:
        if as_json:
            print(json.dumps(monitor.snapshot(), indent=2))
    finally:
        sub.undeclare()
        live.undeclare()
        session.close()
    return 0
