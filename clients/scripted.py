"""Scripted trainees: deterministic hand motions sent to a cocarry server like a VR client would.

A motion is a function of time ``t`` (s since start) giving a 6-vector offset
``[x, y, z, rx, ry, rz]`` from the trainee's base pose (its proxy point when it
starts): translation in metres in the station frame, rotation as a rotation
vector (rad) in the station frame, applied as ``R = exp([r]) R_base``.

Motions (``MotionSpec.kind``):

* ``hold``: stay at the base pose (the paper's still trainee);
* ``sine``: ``amplitude * sin(2π f t)`` on all six components (paper §3.1);
* ``step``: jump to ``target`` at ``step_time`` (one sample: mind the server's
  0.5 m jump limit);
* ``antagonist``: move to ``target`` along a smooth (minimum-jerk) ramp of
  ``ramp_s`` seconds and hold it there (paper §3.3: trainee 1 wants
  (0.4, 0.4, 0.4 m; 0.4, 0.4, 0.4 rad) while trainee 2 holds still);
* ``csv``: a file with a header naming ``t`` and any of ``x y z rx ry rz``;
  linearly interpolated, held after the last row.

Network realism (seeded, reproducible): send times jitter uniformly within
``±jitter_ms`` around the nominal ``1/rate`` schedule, and each sample is lost
with probability ``loss`` (the seq number is still consumed, as on a real
lossy link, so the server sees the gap).

A *real-robot* trainee (``real_robot=True``) simulates a person moving a
physical robot with a force sensor: the server sends the proxy pose as
``WrenchOut.proxy_command``; the person pulls the robot toward the motion's
target through a spring-damper (``stiffness``, ``damping``; critical damping
for the payload mass by default) and the sensor reading, clipped to the
trainee's limits, is published as MeasuredWrench (at and in the proxy frame).
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import zenoh

from ..protocol import cocarry_pb2 as pb
from ..protocol import codec, frames, keys

MOTIONS = ("sine", "step", "hold", "antagonist", "csv")
CSV_COLUMNS = ("x", "y", "z", "rx", "ry", "rz")
ANTAGONIST_TARGET = (0.4, 0.4, 0.4, 0.4, 0.4, 0.4)

Motion = Callable[[float], np.ndarray]


@dataclass(frozen=True)
class MotionSpec:
    """Which motion and its parameters (see the module docstring)."""

    kind: str = "hold"
    amplitude: tuple[float, ...] = (0.05, 0.05, 0.05, 0.05, 0.05, 0.05)  # sine: m and rad
    frequency_hz: float = 0.5
    target: tuple[float, ...] = ANTAGONIST_TARGET  # step / antagonist
    step_time: float = 0.5
    ramp_s: float = 2.0
    csv_path: Path | None = None

    def __post_init__(self) -> None:
        if self.kind not in MOTIONS:
            raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, got {self.kind!r}")
        for name in ("amplitude", "target"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 6 or not all(math.isfinite(v) for v in value):
                raise ValueError(f"{name} needs 6 finite numbers [x, y, z, rx, ry, rz], got {value}")
            object.__setattr__(self, name, value)
        if self.kind == "csv" and self.csv_path is None:
            raise ValueError("motion csv needs a file: --csv FILE")
        if not (self.frequency_hz > 0 and self.ramp_s > 0 and self.step_time >= 0):
            raise ValueError("need frequency_hz > 0, ramp_s > 0, step_time >= 0")


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def load_csv_motion(path: Path) -> Motion:
    """Motion from a CSV file (header with ``t`` and any of x y z rx ry rz); ValueError names the problem."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise ValueError(f"cannot read motion file {path}: {exc}") from exc
    if not rows:
        raise ValueError(f"{path}: no data rows (need a header line with t and some of {', '.join(CSV_COLUMNS)})")
    header = {h.strip() for h in rows[0].keys() if h is not None}
    if "t" not in header or not header & set(CSV_COLUMNS):
        raise ValueError(f"{path}: header {sorted(header)} must name t and at least one of {', '.join(CSV_COLUMNS)}")
    unknown = header - {"t", *CSV_COLUMNS}
    if unknown:
        raise ValueError(f"{path}: unknown columns {sorted(unknown)}; use t, {', '.join(CSV_COLUMNS)}")
    table = np.zeros((len(rows), 7))
    for i, row in enumerate(rows):
        row = {k.strip(): v for k, v in row.items() if k is not None}
        try:
            table[i, 0] = float(row["t"])
            for j, name in enumerate(CSV_COLUMNS):
                table[i, j + 1] = float(row[name]) if row.get(name) not in (None, "") else 0.0
        except ValueError as exc:
            raise ValueError(f"{path}: row {i + 2}: {exc}") from exc
    if not np.all(np.isfinite(table)):
        raise ValueError(f"{path}: values must be finite")
    if np.any(np.diff(table[:, 0]) <= 0):
        raise ValueError(f"{path}: column t must increase strictly")
    times = table[:, 0]

    def motion(t: float) -> np.ndarray:
        return np.array([np.interp(t, times, table[:, j]) for j in range(1, 7)])

    return motion


def make_motion(spec: MotionSpec) -> Motion:
    """The offset function ``t -> [x, y, z, rx, ry, rz]`` of a MotionSpec."""
    amplitude, target = np.array(spec.amplitude), np.array(spec.target)
    if spec.kind == "hold":
        return lambda t: np.zeros(6)
    if spec.kind == "sine":
        w = 2.0 * math.pi * spec.frequency_hz
        return lambda t: amplitude * math.sin(w * t)
    if spec.kind == "step":
        return lambda t: target.copy() if t >= spec.step_time else np.zeros(6)
    if spec.kind == "antagonist":
        return lambda t: target * _min_jerk(t / spec.ramp_s)
    assert spec.csv_path is not None
    return load_csv_motion(spec.csv_path)


def offset_pose(base_T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``base_T`` moved by ``offset``: position + offset[:3], rotation exp([offset[3:]]) R_base."""
    T = base_T.copy()
    T[:3, 3] = base_T[:3, 3] + offset[:3]
    T[:3, :3] = pin.exp3(np.asarray(offset[3:], dtype=float)) @ base_T[:3, :3]
    return T


@dataclass(frozen=True)
class ScriptedTraineeConfig:
    """One scripted trainee: who, how it moves, how its network behaves."""

    session: str
    trainee: str
    motion: MotionSpec = field(default_factory=MotionSpec)
    rate_hz: float = 90.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    seed: int = 1
    duration: float | None = None
    connect: tuple[str, ...] = ()  # empty: the zenoh_config file's endpoints, else the SDK default tcp/127.0.0.1:7447
    zenoh_config: Path | None = None  # Zenoh JSON5 file (a secured router's client config); connect replaces its endpoints
    real_robot: bool = False
    join: bool = True
    stiffness: tuple[float, float] = (2000.0, 400.0)  # real robot: N/m, N m/rad of the person's grip
    damping: tuple[float, float] | None = None  # None: critical for the payload mass / inertia
    wait_for_server_s: float = 5.0
    linger_s: float = 0.1

    def __post_init__(self) -> None:
        keys.check_name(self.session, "session")
        keys.check_name(self.trainee, "trainee")
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 2000):
            raise ValueError(f"rate must be in (0, 2000] Hz, got {self.rate_hz}")
        if not 0 <= self.jitter_ms < 500.0 / self.rate_hz:
            raise ValueError(f"jitter must be >= 0 and below half the period ({500.0 / self.rate_hz:.3g} ms)")
        if not 0 <= self.loss < 1:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if self.duration is not None and not self.duration > 0:
            raise ValueError("duration must be > 0")
        if self.zenoh_config is not None:
            from .sdk import client_config

            client_config(self.connect or None, None, None, self.zenoh_config)  # unreadable file or bad mode: ValueError now


@dataclass
class ScriptedStats:
    """What a scripted trainee did (returned by :meth:`ScriptedTrainee.run`)."""

    sent: int = 0
    lost: int = 0  # not sent on purpose (the simulated network loss, ``loss``)
    received_by_server: int | None = None  # of those sent, how many the server took in (its Status); None: not counted
    publisher_lost: int | None = None  # sent but never reached the server (Zenoh dropped them, or the link)
    wrenches: int = 0
    errors: int = 0
    round_trips_ms: list[float] = field(default_factory=list)
    final_status: str = ""
    last_wrench: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        rt = np.array(self.round_trips_ms) if self.round_trips_ms else np.zeros(0)
        return {
            "sent": self.sent,
            "lost": self.lost,
            "received_by_server": self.received_by_server,
            "publisher_lost": self.publisher_lost,
            "wrenches": self.wrenches,
            "errors": self.errors,
            "round_trip_ms": {
                "n": int(rt.size),
                "p50": float(np.percentile(rt, 50)) if rt.size else None,
                "p99": float(np.percentile(rt, 99)) if rt.size else None,
                "max": float(rt.max()) if rt.size else None,
            },
            "final_status": self.final_status,
            "last_wrench": self.last_wrench,
        }


class ScriptedTrainee:
    """Drives one trainee through the client SDK (``cocarry.clients.sdk.TraineeClient``).

    Inputs go out on an express publisher of the SDK's Zenoh session (so lost
    samples can keep their seq numbers); wrenches, state, errors and round
    trips come from the SDK.
    """

    def __init__(self, config: ScriptedTraineeConfig) -> None:
        self.config = config
        self.motion = make_motion(config.motion)
        self.rng = np.random.default_rng(config.seed)
        self.stats = ScriptedStats()
        self._seq = 0
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def run(self, stop: threading.Event | None = None) -> ScriptedStats:
        """Connect, join, send until ``duration`` or ``stop``; returns the stats. Raises ServerUnavailable."""
        from .sdk import TraineeClient

        cfg = self.config
        role = pb.ROLE_REAL_ROBOT if cfg.real_robot else pb.ROLE_VR_HANDLE
        stop = stop or self._stop
        client = TraineeClient(cfg.session, cfg.trainee, list(cfg.connect) or None, role=role,
                               zenoh_config=cfg.zenoh_config, client_name="cocarry-scripted")
        with client:
            limits, mass_props = (None, None)
            if cfg.join:
                reply = client.join(timeout=cfg.wait_for_server_s)
                if not reply.accepted:
                    raise RuntimeError(f"server refused the join of {cfg.trainee!r}: {reply.reason}")
                limits, mass_props = _limits_from_config(reply.config_toml, cfg.trainee)
            state = client.wait_for_state(timeout=cfg.wait_for_server_s)
            mine = client.my_state(state)
            base_T = frames.pose_to_matrix(mine.proxy) if mine is not None else np.eye(4)
            key = keys.measured_wrench_key(cfg.session, cfg.trainee) if cfg.real_robot else keys.handle_key(cfg.session, cfg.trainee)
            # BLOCK (SPEC.md, "Congestion control"): a scripted trainee's every pose is meant to arrive; a put waits
            # only while Zenoh's queue is full. What goes missing all the same is counted against the server's Status.
            publisher = client.zenoh_session.declare_publisher(
                key, express=True, priority=zenoh.Priority.INTERACTIVE_HIGH, congestion_control=zenoh.CongestionControl.BLOCK
            )
            try:
                robot = _RealRobotHand(cfg, limits, mass_props) if cfg.real_robot else None
                try:
                    base = client.server_received(timeout=cfg.wait_for_server_s)
                except Exception:  # noqa: BLE001 - no Status (an old server): loss is not counted
                    base = None
                self._loop(client, publisher, base_T, robot, stop)
                time.sleep(cfg.linger_s)  # collect the answers to the last samples before closing
                last = client.latest_wrench()  # (before the count below, which may outlast the release timeout)
                if base is not None:
                    from .sdk import delivery_count

                    try:
                        count = delivery_count(self.stats.sent, lambda: client.server_received(timeout=2.0) - base)
                        self.stats.received_by_server, self.stats.publisher_lost = count["received_by_server"], count["lost"]
                    except Exception:  # noqa: BLE001 - the server went away at the end: not counted
                        pass
            finally:
                publisher.undeclare()
            self.stats.wrenches = client.wrenches_received
            self.stats.errors = len(client.errors)
            self.stats.round_trips_ms = [ns * 1e-6 for ns in client.round_trips_ns]
            if last is not None:
                self.stats.final_status = pb.TraineeStatus.Name(last.status)
                self.stats.last_wrench = frames.msg_to_wrench(last.wrench).tolist()
        return self.stats

    def _loop(self, client: Any, publisher: zenoh.Publisher, base_T: np.ndarray, robot: "_RealRobotHand | None", stop: threading.Event) -> None:
        cfg = self.config
        period = 1.0 / cfg.rate_hz
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            nominal = start + k * period
            if cfg.duration is not None and nominal - start >= cfg.duration:
                break
            jitter = self.rng.uniform(-cfg.jitter_ms, cfg.jitter_ms) * 1e-3 if cfg.jitter_ms else 0.0
            lost = cfg.loss > 0 and self.rng.random() < cfg.loss
            send_at = nominal + jitter
            delay = send_at - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            t = nominal - start
            target_T = offset_pose(base_T, self.motion(t))
            self._seq += 1
            if robot is None:
                msg = make_handle_pose(cfg.session, cfg.trainee, self._seq, target_T)
            else:
                msg = make_measured_wrench(cfg.session, cfg.trainee, self._seq, robot.wrench(target_T, client.latest_wrench()))
            if lost:
                self.stats.lost += 1
            else:
                publisher.put(codec.encode(msg))
                self.stats.sent += 1
            k += 1


def make_handle_pose(session: str, trainee: str, seq: int, T: np.ndarray, tracking_valid: bool = True) -> pb.HandlePose:
    """A HandlePose for pose ``T`` stamped with the wall clock now."""
    return pb.HandlePose(
        schema_version=keys.SCHEMA_VERSION,
        session=session,
        trainee=trainee,
        seq=seq,
        client_time_ns=time.time_ns(),
        pose=frames.matrix_to_pose(T),
        tracking_valid=tracking_valid,
    )


def make_measured_wrench(session: str, trainee: str, seq: int, w6: np.ndarray) -> pb.MeasuredWrench:
    """A MeasuredWrench [f, τ] stamped with the wall clock now."""
    return pb.MeasuredWrench(
        schema_version=keys.SCHEMA_VERSION,
        session=session,
        trainee=trainee,
        seq=seq,
        client_time_ns=time.time_ns(),
        wrench=frames.wrench_to_msg(w6),
    )


def _limits_from_config(config_toml: str, trainee: str) -> tuple[np.ndarray | None, tuple[float, float] | None]:
    """(wrench limits [f, τ] of ``trainee``, (payload mass, smallest principal inertia)) from a JoinReply's TOML."""
    try:
        from ..server.config import parse_session_toml

        cfg, _params = parse_session_toml(config_toml)
    except Exception:  # noqa: BLE001 - a client must not depend on the server's exact config layout
        return None, None
    limits = next((t.limits for t in cfg.trainees if t.name == trainee), None)
    return limits, (cfg.payload.mass, min(cfg.payload.inertia))


class _RealRobotHand:
    """A person pulling a real robot toward a target; the robot's force sensor reads the spring-damper wrench."""

    def __init__(self, cfg: ScriptedTraineeConfig, limits: np.ndarray | None, mass_props: tuple[float, float] | None) -> None:
        self.k_lin, self.k_rot = cfg.stiffness
        if cfg.damping is not None:
            self.d_lin, self.d_rot = cfg.damping
        else:
            mass, inertia = mass_props or (500.0, 100.0)
            self.d_lin = 2.0 * math.sqrt(self.k_lin * mass)
            self.d_rot = 2.0 * math.sqrt(self.k_rot * inertia)
        self.limits = limits if limits is not None else np.array([400.0] * 3 + [60.0] * 3)
        self._last: tuple[float, np.ndarray] | None = None
        self._twist = np.zeros(6)  # proxy body twist estimate [v (station), ω (proxy frame)]

    def wrench(self, target_T: np.ndarray, wrench_out: pb.WrenchOut | None) -> np.ndarray:
        """Sensor reading [f, τ] at and in the proxy frame (zero until the server sent a proxy pose)."""
        if wrench_out is None or not wrench_out.HasField("proxy_command"):
            return np.zeros(6)
        P = frames.pose_to_matrix(wrench_out.proxy_command)
        if self._last is not None and wrench_out.sim_time > self._last[0]:
            dt = wrench_out.sim_time - self._last[0]
            prev = self._last[1]
            self._twist = np.concatenate([(P[:3, 3] - prev[:3, 3]) / dt, pin.log3(prev[:3, :3].T @ P[:3, :3]) / dt])
        if self._last is None or wrench_out.sim_time > self._last[0]:
            self._last = (wrench_out.sim_time, P)
        R = P[:3, :3]
        force_station = self.k_lin * (target_T[:3, 3] - P[:3, 3]) - self.d_lin * self._twist[:3]
        torque_proxy = self.k_rot * pin.log3(R.T @ target_T[:3, :3]) - self.d_rot * self._twist[3:]
        w = np.concatenate([R.T @ force_station, torque_proxy])
        return np.clip(w, -self.limits, self.limits)
