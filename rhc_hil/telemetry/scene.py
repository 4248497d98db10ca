"""Our telemetry in Foxglove's well-known schemas: per robot a 3D scene, its frame, and
plottable topics whose field names carry their units.

Pure: each call takes one telemetry payload (and the robot's `RobotScene`, which keeps its
trails) and returns the messages to publish as (topic, message); no I/O, no clock. A
payload's `t` is its process's monotonic clock (the drive's time base for the firmware's
topics); each message is stamped t + `epoch_offset_s`, which the caller measures (wall
clock minus monotonic clock, on the host the processes share), so that Foxglove sees times
since the epoch.

Frames: "world", and one frame per robot, named as the robot, at its fleet offset (the
controller's health carries `offset_m`). A robot's poses are drawn in its own frame, so that
its entities sit where its frame puts them.
"""

from __future__ import annotations

import math
from collections import deque

from foxglove.messages import (
    ArrowPrimitive,
    Color,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from .schemas import SENTINEL, WIRE, is_site

WORLD = "world"
TRAIL_POINTS = 2000  # per trail: 200 s of the drive's state at its default 10 Hz
ROBOT_COLOR = Color(r=0.1, g=0.5, b=0.9, a=1.0)
TRAIL_COLOR = Color(r=0.1, g=0.5, b=0.9, a=0.6)
REFERENCE_COLOR = Color(r=0.9, g=0.4, b=0.1, a=0.8)
PATH_COLOR = Color(r=0.6, g=0.6, b=0.6, a=0.6)

# JSON schemas of the plottable topics: each field's unit is in its name and its description
TRACKING_SCHEMA = {
    "type": "object", "title": "rhc-hil.tracking",
    "properties": {
        "error_x_m": {"type": "number", "description": "x_e: the error along the robot's heading, m (eq. 12)"},
        "error_y_m": {"type": "number", "description": "y_e: the error across it, m (eq. 12)"},
        "error_theta_rad": {"type": "number", "description": "theta_e: the heading error, rad (eq. 12)"},
        "error_position_m": {"type": "number", "description": "distance from the reference point, m"},
        "cmd_v_m_per_s": {"type": "number", "description": "commanded speed, m/s"},
        "cmd_w_rad_per_s": {"type": "number", "description": "commanded turn rate, rad/s"},
        "cmd_wheel_left_rad_per_s": {"type": "number", "description": "left wheel command, rad/s"},
        "cmd_wheel_right_rad_per_s": {"type": "number", "description": "right wheel command, rad/s"},
        "delay_in_use_s": {"type": "number", "description": "D, the delay the plan is timed for, s"},
        "delay_whole_periods": {"type": "integer", "description": "d, where D = (d - 1) Ts + gamma (eq. 25)"},
        "delay_fraction_s": {"type": "number", "description": "gamma, D's part within a period, s (eq. 25)"},
        "latency_measured_s": {"type": ["number", "null"], "description": "the measured latency behind D, s"},
        "step_time_us": {"type": "number", "description": "the whole control step's time, us"},
        "lateness_s": {"type": "number", "description": "how late the loop woke for this period, s"},
        "qp_iterations": {"type": "integer", "description": "OSQP iterations of this step"},
        "qp_solve_time_us": {"type": "number", "description": "OSQP's solve time of this step, us"},
        "loop_rate_hz": {"type": "number", "description": "the control loop's rate, Hz"},
        "overruns": {"type": "integer", "description": "periods missed so far"},
    },
}
DRIVE_SCHEMA = {
    "type": "object", "title": "rhc-hil.drive",
    "properties": {
        "state": {"type": "string", "description": "the drive's state (READY, RUNNING, FAULT, ESTOP, HELD)"},
        "faults": {"type": "integer", "description": "the drive's fault bits"},
        "wheel_left_rad_per_s": {"type": "number", "description": "left wheel speed, rad/s"},
        "wheel_right_rad_per_s": {"type": "number", "description": "right wheel speed, rad/s"},
        "torque_left_n_m": {"type": "number", "description": "left wheel torque, N m"},
        "torque_right_n_m": {"type": "number", "description": "right wheel torque, N m"},
        "applied_delay_s": {"type": ["number", "null"], "description": "the last move's hold, s"},
    },
}
BUS_SCHEMA = {
    "type": "object", "title": "rhc-hil.bus",
    "properties": {
        "bitrate_bit_per_s": {"type": "number", "description": "the bus's nominal bit rate, bit/s"},
        "load_pct_last_window": {"type": ["number", "null"], "description": "bus load over the last window, %"},
        "load_pct_run": {"type": "number", "description": "bus load over the run so far, %"},
        "dropped_frames": {"type": "integer", "description": "frames dropped at full transmit queues so far"},
        "queue_delay_us_p99_worst": {"type": ["number", "null"],
                                     "description": "the worst node's p99 queueing delay, us"},
    },
}
HOST_SCHEMA = {
    "type": "object", "title": "rhc-hil.host",
    "properties": {
        "lateness_max_us": {"type": "number",
                            "description": "the bare sentinel loop's worst wake-up lateness over the last second, us"},
        "gap_max_us": {"type": "number", "description": "its longest gap between two wake-ups in that second, us"},
        "overruns": {"type": "integer", "description": "the sentinel's periods missed so far"},
        "periods": {"type": "integer", "description": "the sentinel's periods so far"},
    },
}
HEALTH_SCHEMA = {
    "type": "object", "title": "rhc-hil.health",
    "properties": {
        "process": {"type": "string"},
        "refused_frames": {"type": "integer", "description": "frames refused so far, all causes"},
        "refusals_by_cause": {"type": "object", "additionalProperties": {"type": "integer"}},
        "authenticated": {"type": ["boolean", "null"],
                          "description": "the process takes authenticated frames only (a key)"},
        "intrusion": {"type": "boolean", "description": "a burst of authentication failures was seen"},
        "intrusions": {"type": "integer"},
    },
}


def stamp(t: float) -> Timestamp:
    """A Foxglove timestamp of `t` seconds."""
    ns = round(t * 1e9)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def heading(theta: float) -> Quaternion:
    """The rotation by `theta` about z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def topic(robot: str, name: str) -> str:
    """The Foxglove topic of one of a robot's views."""
    return f"/{robot}/{name}"


class RobotScene:
    """One robot's view: its frame's offset, the driven trail and the reference's trail."""

    def __init__(self, robot: str, epoch_offset_s: float = 0.0) -> None:
        self.robot = robot
        self.epoch_offset_s = epoch_offset_s
        self.offset_m: tuple[float, float] = (0.0, 0.0)
        self.offset_known = False
        self.trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)      # world x, y, m
        self.reference: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)  # world x, y, m
        self.reference_point: tuple[float, float] | None = None  # world x, y, m
        self.path: list[tuple[float, float]] = []                # the whole reference path, world x, y, m
        self.drive_state: str | None = None
        self.refused: dict[str, int] = {}
        self.intrusion: dict[str, bool] = {}
        self.alive: dict[str, bool] = {}

    def stamp(self, t: float) -> Timestamp:
        """The Foxglove timestamp of the payload time `t`."""
        return stamp(t + self.epoch_offset_s)

    def _frame_id(self) -> str:
        """The frame the robot's entities are drawn in: its own once its offset is known
        (from the controller's health), the world's until then."""
        return self.robot if self.offset_known else WORLD

    def _local(self, x: float, y: float) -> tuple[float, float]:
        dx, dy = self.offset_m if self.offset_known else (0.0, 0.0)
        return x - dx, y - dy

    def _points(self, trail: deque[tuple[float, float]]) -> list[Point3]:
        return [Point3(x=x, y=y, z=0.0) for x, y in (self._local(*p) for p in trail)]

    def frame(self, t: float) -> tuple[str, FrameTransform]:
        """The robot's frame in the world, at its fleet offset."""
        dx, dy = self.offset_m
        return topic(self.robot, "frame"), FrameTransform(
            timestamp=self.stamp(t), parent_frame_id=WORLD, child_frame_id=self.robot,
            translation=Vector3(x=dx, y=dy, z=0.0), rotation=heading(0.0))

    def on_firmware_state(self, payload: dict) -> list[tuple[str, object]]:
        """The drive's pose: the scene (robot, trail, reference), its pose, the drive topic,
        and a Log line when its state changes."""
        t, pose = payload["t"], payload["pose"]
        self.trail.append((pose["x"], pose["y"]))
        x, y = self._local(pose["x"], pose["y"])
        frame_id = self._frame_id()
        at = Pose(position=Vector3(x=x, y=y, z=0.0), orientation=heading(pose["theta"]))
        entity = SceneEntity(
            timestamp=self.stamp(t), frame_id=frame_id, id=self.robot, frame_locked=True,
            arrows=[ArrowPrimitive(pose=at, shaft_length=0.2, shaft_diameter=0.04, head_length=0.08,
                                   head_diameter=0.1, color=ROBOT_COLOR)],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.01, points=self._points(self.trail),
                                 color=TRAIL_COLOR),
                   LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.01,
                                 points=self._points(self.reference), color=REFERENCE_COLOR),
                   LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.005,
                                 points=self._points(self.path), color=PATH_COLOR)],
            spheres=[SpherePrimitive(pose=Pose(position=Vector3(x=rx, y=ry, z=0.0), orientation=heading(0.0)),
                                     size=Vector3(x=0.05, y=0.05, z=0.05), color=REFERENCE_COLOR)
                     for rx, ry in ([self._local(*self.reference_point)] if self.reference_point else [])])
        wheels, torques = payload["wheels"], payload["torques"]
        out: list[tuple[str, object]] = [
            (topic(self.robot, "scene"), SceneUpdate(entities=[entity])),
            (topic(self.robot, "pose"), PoseInFrame(timestamp=self.stamp(t), frame_id=frame_id, pose=at)),
            (topic(self.robot, "drive"), {
                "state": payload["state"], "faults": payload["faults"],
                "wheel_left_rad_per_s": wheels["left"], "wheel_right_rad_per_s": wheels["right"],
                "torque_left_n_m": torques["left"], "torque_right_n_m": torques["right"],
                "applied_delay_s": payload["applied_delay_s"]}),
            self.frame(t)]
        if payload["state"] != self.drive_state:
            level = LogLevel.Info if payload["state"] in ("READY", "RUNNING") else LogLevel.Warning
            out.append(("/log", Log(timestamp=self.stamp(t), level=level, name=f"{self.robot}/firmware",
                                    message=f"drive {payload['state']} (faults 0x{payload['faults']:x})")))
            self.drive_state = payload["state"]
        return out

    def set_path(self, points: list) -> None:
        """The whole reference path (world x, y pairs, m), as its controller answers it."""
        self.path = [(float(x), float(y)) for x, y in points]

    def on_liveliness(self, process: str, alive: bool, t: float) -> list[tuple[str, object]]:
        """A process's liveliness token came (`alive`) or went, at `t` (the caller's monotonic
        clock): a Log line; when the drive goes, its robot leaves the scene."""
        if self.alive.get(process) == alive:
            return []
        self.alive[process] = alive
        out: list[tuple[str, object]] = [("/log", Log(
            timestamp=self.stamp(t), level=LogLevel.Info if alive else LogLevel.Warning,
            name=f"{self.robot}/{process}", message=f"{process} {'joined' if alive else 'LOST'}"))]
        if process == "firmware" and not alive:
            out.append((topic(self.robot, "scene"), SceneUpdate(deletions=[SceneEntityDeletion(
                timestamp=self.stamp(t), type=SceneEntityDeletionType.MatchingId, id=self.robot)])))
            self.drive_state = None
        return out

    def on_controller_state(self, payload: dict) -> list[tuple[str, object]]:
        """The controller's step: the reference's point and trail, and the tracking topic."""
        out: list[tuple[str, object]] = []
        if payload.get("stale") or "ref" not in payload:
            return out
        self.reference_point = (payload["ref"]["x"], payload["ref"]["y"])
        self.reference.append(self.reference_point)
        ex, ey, eth = payload["error"]
        pose, ref = payload["pose"], payload["ref"]
        latency, qp = payload.get("latency", {}), payload.get("qp", {})
        cmd, wheels = payload.get("cmd", {}), payload.get("wheels", {})
        out.append((topic(self.robot, "tracking"), {
            "error_x_m": ex, "error_y_m": ey, "error_theta_rad": eth,
            "error_position_m": math.hypot(pose["x"] - ref["x"], pose["y"] - ref["y"]),
            "cmd_v_m_per_s": cmd.get("v"), "cmd_w_rad_per_s": cmd.get("w"),
            "cmd_wheel_left_rad_per_s": wheels.get("left"), "cmd_wheel_right_rad_per_s": wheels.get("right"),
            "delay_in_use_s": latency.get("delay_s"), "delay_whole_periods": latency.get("d"),
            "delay_fraction_s": latency.get("gamma_s"), "latency_measured_s": latency.get("measured_s"),
            "step_time_us": payload.get("step_time_us"), "lateness_s": payload.get("lateness_s"),
            "qp_iterations": qp.get("iterations"), "qp_solve_time_us": qp.get("solve_time_us"),
            "loop_rate_hz": payload.get("loop_rate_hz"), "overruns": payload.get("overruns")}))
        return out

    def on_health(self, process: str, payload: dict) -> list[tuple[str, object]]:
        """A process's health: the robot's frame (the controller's carries the fleet offset),
        the health topic, and a Log line per cause of refusal that grew."""
        t = payload["t"]
        out: list[tuple[str, object]] = []
        if process == "controller" and "offset_m" in payload:
            self.offset_m = (float(payload["offset_m"][0]), float(payload["offset_m"][1]))
            self.offset_known = True
            out.append(self.frame(t))
        causes = payload.get("refusals_by_cause", {})
        if process not in self.intrusion:  # the first health sample: how it takes frames
            keyed = payload.get("authenticated")
            if keyed is not None:
                out.append(("/log", Log(
                    timestamp=self.stamp(t), level=LogLevel.Info if keyed else LogLevel.Warning,
                    name=f"{self.robot}/{process}",
                    message=f"{process}: " + ("authenticated frames only (SecOC-shaped MACs)" if keyed else
                                              "unauthenticated: E2E only, any node on the bus can drive it"))))
        intrusion = bool(payload.get("intrusion", False))
        if intrusion and not self.intrusion.get(process):
            out.append(("/log", Log(timestamp=self.stamp(t), level=LogLevel.Error, name=f"{self.robot}/{process}",
                                    message=f"INTRUSION: a burst of authentication failures at the {process}")))
        self.intrusion[process] = intrusion
        out.append((topic(self.robot, f"{process}/health"), {
            "process": process, "refused_frames": sum(causes.values()), "refusals_by_cause": causes,
            "authenticated": payload.get("authenticated"),
            "intrusion": payload.get("intrusion", False), "intrusions": payload.get("intrusions", 0)}))
        for cause, count in sorted(causes.items()):
            before = self.refused.get(f"{process}/{cause}", 0)
            if count > before:
                out.append(("/log", Log(timestamp=self.stamp(t), level=LogLevel.Warning, name=f"{self.robot}/{process}",
                                        message=f"{count - before} frame(s) refused: {cause} ({count} in all)")))
            self.refused[f"{process}/{cause}"] = count
        return out


JSON_TOPICS = {"tracking": TRACKING_SCHEMA, "drive": DRIVE_SCHEMA, "controller/health": HEALTH_SCHEMA,
               "firmware/health": HEALTH_SCHEMA, "load": BUS_SCHEMA, "lateness": HOST_SCHEMA}


def schema_of(foxglove_topic: str) -> dict | None:
    """The JSON schema of one of our plottable topics (None: a well-known type)."""
    return JSON_TOPICS.get(foxglove_topic.split("/", 2)[-1])


class SceneBook:
    """Every robot's RobotScene, as they come: one call per Zenoh sample. With a run's `tag`,
    only that run's robots (robot<k>-<tag>), each under its short name robot<k>, so that one
    layout (docs/foxglove-layout.json) serves every run."""

    def __init__(self, epoch_offset_s: float = 0.0, tag: str | None = None) -> None:
        self.epoch_offset_s = epoch_offset_s
        self.suffix = f"-{tag}" if tag else None
        self.robots: dict[str, RobotScene] = {}

    def on_payload(self, key: str, payload: dict) -> list[tuple[str, object]]:
        """The messages for one sample of rhc/<robot>/<process>/<topic> (none for others)."""
        parts = key.split("/")
        if len(parts) != 4 or parts[0] != "rhc" or not isinstance(payload, dict) or "t" not in payload:
            return []
        robot, process, name = parts[1], parts[2], parts[3]
        if is_site(robot):
            if (process, name) == (WIRE, "state"):
                return self._site(robot, "load", bus_view(payload))
            return self._site(robot, "lateness", host_view(payload)) if (process, name) == (SENTINEL, "state") else []
        scene = self._scene(robot)
        if scene is None:
            return []
        if (process, name) == ("firmware", "state"):
            return scene.on_firmware_state(payload)
        if (process, name) == ("controller", "state"):
            return scene.on_controller_state(payload)
        if name == "health" and process in ("controller", "firmware"):
            return scene.on_health(process, payload)
        return []

    def on_liveliness(self, key: str, alive: bool, t: float) -> list[tuple[str, object]]:
        """A liveliness token rhc/<robot>/<process> came or went at `t` (the caller's
        monotonic clock): RobotScene.on_liveliness."""
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "rhc" or is_site(parts[1]):
            return []
        scene = self._scene(parts[1])
        return [] if scene is None else scene.on_liveliness(parts[2], alive, t)

    def set_path(self, robot: str, points: list) -> None:
        """Robot `robot`'s (its Zenoh name) whole reference path: RobotScene.set_path."""
        scene = self._scene(robot)
        if scene is not None:
            scene.set_path(points)

    def _scene(self, robot: str) -> RobotScene | None:
        """The robot's scene, made on first sight; None for another run's robot."""
        if self.suffix is not None:
            if not robot.endswith(self.suffix):
                return None
            robot = robot.removesuffix(self.suffix)
        scene = self.robots.get(robot)
        if scene is None:
            scene = self.robots[robot] = RobotScene(robot, self.epoch_offset_s)
        return scene

    def _site(self, site: str, view: str, message: dict) -> list[tuple[str, object]]:
        """A bus's or the host's view (rhc/bus-<tag>/..., rhc/host-<tag>/...): /bus/load or
        /host/lateness for the run's own with a tag, /<site>/<view> without (another run's: none)."""
        if self.suffix is not None:
            return [(f"/{site.removesuffix(self.suffix)}/{view}", message)] if site.endswith(self.suffix) else []
        return [(f"/{site}/{view}", message)]


def bus_view(payload: dict) -> dict:
    """A bit-timed bus's load (rhc/bus-<tag>/wire/state) as its /bus/load message."""
    return {"bitrate_bit_per_s": payload.get("bitrate"), "load_pct_last_window": payload.get("load_pct_last_window"),
            "load_pct_run": payload.get("load_pct"), "dropped_frames": payload.get("dropped"),
            "queue_delay_us_p99_worst": payload.get("queue_delay_us_p99_worst")}


def host_view(payload: dict) -> dict:
    """The sentinel's last second (rhc/host-<tag>/sentinel/state) as its /host/lateness message."""
    return {"lateness_max_us": payload["lateness_s_max"] * 1e6, "gap_max_us": payload["gap_s_max"] * 1e6,
            "overruns": payload.get("overruns"), "periods": payload.get("periods")}
