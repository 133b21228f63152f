"""Session configuration: one nested frozen dataclass tree, loadable from TOML.

Every parameter of a session lives here: payload, virtual robots and motors
(true and estimated), sensor gains, limits, the non-inertial model, the
integrator step. Invariants are checked when a config is built (dm_control
style), never deep in the loop: a config that loads runs.

Defaults, and why (the paper gives no payload mass or inertia):

* payload: 500 kg box 2.0 × 1.5 × 1.0 m (a rack-sized module). With the
  default sensor gains dt1 = 0.06 s, dt2 = 1.4 s the generalized stiffness is
  K = M / (2·dt1·dt2) ≈ 3e3 N/m, so a ±200 N trainee is out-pulled by 6.7 cm and
  the ±400 N one moves the load at 0.8 m/s².
* sensor: dt1, dt2, t3, t4 tuned to beat the paper's Table 2 (see SensorConfig).
* motors: a small geared DC servo (La = 1 mH, Ra = 1 Ω, Cm = Ce = 0.05, gear 50).
  The estimated set is off by a few percent per parameter, so the virtual robot
  lags and errs like a real one (paper §2.2).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .spatial import RotZYX, RpToTrans

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


MAX_WRIST_DEMAND = 3e6
"""N m/(rad s²): the most the virtual wrist can be asked to carry, as the sensor's rotational stiffness at
a proxy times its bandwidth squared, K_θ·ω_s² with ω_s² = 1/(2·dt1·dt2) (the payload's inertia about the
proxy × ω_s⁴). Above it the robot, carrying the sensor wrench as its tip load, limit-cycles. Measured
after a shove with both trainees holding still (tests/test_physics_6d.py keeps cases either side):
at 2.5e6, for (dt1, dt2) = (0.03, 0.5), (0.01, 2), (0.02, 1), (0.06, 0.25) and levers 0–1.5 m, all four
decay; at 4.5e6 two of the four limit-cycle (46 and 77 N p-p)."""


def _vec(value: Any, n: int, name: str) -> tuple[float, ...]:
    if isinstance(value, (int, float)):
        value = (float(value),) * n
    out = tuple(float(v) for v in value)
    if len(out) != n:
        raise ValueError(f"{name}: expected {n} numbers, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name}: values must be finite, got {out}")
    return out


def _positive(value: float, name: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _within(value: Any, name: str, low: float, high: float, unit: str = "", low_open: bool = False) -> float:
    """``value`` as a float if it lies in [low, high] (``(low, high]`` with ``low_open``), else a
    ``ValueError`` naming the key and the bound. Every number a session takes goes through one of
    these at load, and a live ``set_parameter`` rebuilds the config, so it goes through the same."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    above = number > low if low_open else number >= low
    if not (math.isfinite(number) and above and number <= high):
        left = "(" if low_open else "["
        what = "a positive number in" if low_open and low == 0 else "in"
        raise ValueError(f"{name} must be {what} {left}{low:g}, {high:g}]{' ' + unit if unit else ''}, got {value!r}")
    return number


def _all_within(values: tuple[float, ...], name: str, low: float, high: float, unit: str = "", low_open: bool = False) -> None:
    for v in values:
        _within(v, name, low, high, unit, low_open)


# Physically meaningful ranges (the loop's arithmetic is safe inside them: see tests/test_hardening.py, which
# sets every key to 0, -1, 1e-300, 1e300, ±inf, nan and huge integers on a running session).
MAX_POSITION_M = 100.0  # m: no pose of a session lies farther from the station origin (the handles' bound too)
MAX_ANGLE_RAD = 4 * math.pi  # rad: ZYX angles of a configured pose
MASS_RANGE_KG = (0.1, 1e5)  # payload: a tool to a loaded container
SIZE_RANGE_M = (0.01, 50.0)  # payload box edge
TIME_CONSTANT_RANGE_S = (0.0, 100.0)  # sensor time constants (dt1, dt2, t3 also ≥ dt)
FORCE_LIMIT_RANGE_N = (0.01, 1e5)  # a trainee's saturation box (a strong robot pushes ~1e4 N)
TORQUE_LIMIT_RANGE_NM = (0.001, 1e4)
MAX_PROXY_OFFSET_M = 10.0  # a grip more than 10 m from the payload's centre of mass is no grip
ESTIMATE_FACTOR_RANGE = (0.5, 2.0)  # the controller's model of the robot: off by at most a factor of two
MAX_ORBIT_RATE = 0.1  # rad/s (a 63 s orbit; LEO is ≈ 1.1e-3)
MOTOR_RANGES = {  # per parameter: (low, high, unit) of a small servo to a big industrial drive
    "La": (1e-6, 1.0, "H"),
    "Ra": (1e-3, 1e3, "Ω"),
    "Cm": (1e-4, 100.0, "N m/A"),
    "Ce": (1e-4, 100.0, "V s/rad"),
    "Jm": (1e-8, 10.0, "kg m²"),
    "Bm": (0.0, 100.0, "N m s/rad"),
    "gear": (1.0, 1e5, ""),
}
MAX_JOINT_DAMPING = 1e5  # N s/m, N m s/rad
MAX_GRAVITY = 100.0  # m/s² per component (10 g)
MIN_DT, MAX_DT = 1e-5, 0.01  # s, the physics step
MAX_GAIN_DT = (1.5, 0.75, 0.125)  # robot.ka·dt, kd·dt², kp·dt³: a triple pole at 0.5/dt (the default is at 0.25/dt)


@dataclass(frozen=True)
class PoseConfig:
    """A pose: position (m) and ZYX angles ``zyx = (θz, θy, θx)`` (rad), R = Rz(θz) Ry(θy) Rx(θx)."""

    position: Vec3 = (0.0, 0.0, 0.0)
    zyx: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, 3, "pose.position"))
        object.__setattr__(self, "zyx", _vec(self.zyx, 3, "pose.zyx"))
        _all_within(self.position, "pose.position", -MAX_POSITION_M, MAX_POSITION_M, "m")
        _all_within(self.zyx, "pose.zyx", -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")

    def matrix(self) -> np.ndarray:
        """4×4 homogeneous transform."""
        return RpToTrans(RotZYX(*self.zyx), np.array(self.position))


@dataclass(frozen=True)
class PayloadConfig:
    """The shared rigid body. ``inertia`` is the principal inertia at the CoM (kg m²); 0 → solid box."""

    mass: float = 500.0
    size: Vec3 = (2.0, 1.5, 1.0)
    inertia: Vec3 = (0.0, 0.0, 0.0)
    initial_pose: PoseConfig = field(default_factory=PoseConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass", _within(self.mass, "payload.mass", *MASS_RANGE_KG, "kg"))
        size = _vec(self.size, 3, "payload.size")
        _all_within(size, "payload.size", *SIZE_RANGE_M, "m")
        object.__setattr__(self, "size", size)
        inertia = _vec(self.inertia, 3, "payload.inertia")
        # 0 (derived from the box) or a rigid body's: at most that of the whole mass 50 m from the axis
        _all_within(inertia, "payload.inertia", 0.0, self.mass * 2500.0, "kg m²")
        if inertia == (0.0, 0.0, 0.0):
            a, b, c = size
            m = self.mass
            inertia = (m * (b * b + c * c) / 12, m * (a * a + c * c) / 12, m * (a * a + b * b) / 12)
        Ixx, Iyy, Izz = inertia
        if min(inertia) < self.mass * 1e-6:  # (an inertia below m·(1 mm)² about every axis is a point mass)
            raise ValueError(f"payload.inertia {inertia} is below mass × (1 mm)² = {self.mass * 1e-6:g} kg m² about an axis")
        if min(inertia) <= 0 or Ixx + Iyy < Izz or Iyy + Izz < Ixx or Ixx + Izz < Iyy:
            raise ValueError(f"payload.inertia {inertia} violates the triangle inequality of a rigid body")
        object.__setattr__(self, "inertia", inertia)


@dataclass(frozen=True)
class SensorConfig:
    """Virtual force sensor gains (paper §2.4). K = M / (2·dt1·dt2)."""

    # Defaults measured for the 500 kg payload (README "Physics"): the Table 2 step (0.4 m in x,
    # handle noise white Gaussian σ = 1 mm on x, sampled at the VR rate of 90 Hz and held) rises
    # in 1.30 s (paper 1.3795 s) with 3.50 N of noise (paper 5.5 N; 1.45 N with a new draw every
    # tick) and no overshoot; a one-trainee 57° turn in 2 s overshoots 8.3 %. The paper's
    # dt1 = 0.02 s, dt2 = 0.5 s with t4 = 0.15 s overshot the step 46 %: the lead t4 must exceed
    # the time a saturated trainee needs to brake what it set moving.
    dt1: float = 0.06  # s: time to close the pose gap, V_t = log6(T_ph) / dt1
    dt2: float = 1.4  # s: time to reach V_t, Vdot = (V_t - V) / (2·dt2)
    t3: float = 0.1  # s: first-order output filter time constant
    t4: float = 0.74  # s: differential link on the end-effector feedback
    # How a wrench outside the trainee's box is limited. "project": the wrench in the box
    # nearest the sensor's in the payload's mobility metric G_p⁻¹ (each component held to its
    # own limit, the others free to do what they can: stable and fair, see
    # kernels.project_box_into). "clip" clips each component alone (the paper's literal box;
    # not passive with a proxy off the centre of mass); "scale" shrinks the whole 6-D wrench
    # (a twist then caps the trainee's force). The last two are kept to compare against.
    saturation: str = "project"

    def __post_init__(self) -> None:
        if self.saturation not in ("project", "clip", "scale"):
            raise ValueError(f"sensor.saturation must be 'project', 'clip' or 'scale', got {self.saturation!r}")
        for name in ("dt1", "dt2", "t3"):
            object.__setattr__(self, name, _within(getattr(self, name), f"sensor.{name}", *TIME_CONSTANT_RANGE_S, "s", low_open=True))
        object.__setattr__(self, "t4", _within(self.t4, "sensor.t4", *TIME_CONSTANT_RANGE_S, "s"))


@dataclass(frozen=True)
class MotorConfig:
    """One DC motor + gearbox per joint (paper §2.2). Six values each, joint order PX PY PZ RZ RY RX."""

    La: Vec6 = (1e-3,) * 6  # H
    Ra: Vec6 = (1.0,) * 6  # Ω
    Cm: Vec6 = (0.05,) * 6  # N m / A
    Ce: Vec6 = (0.05,) * 6  # V s / rad
    Jm: Vec6 = (1e-4,) * 6  # kg m² (rotor)
    Bm: Vec6 = (1e-4,) * 6  # N m s / rad (rotor)
    # transmission ratio i: motor rad per joint unit (rad/m for the ball-screw prismatic joints)
    gear: Vec6 = (300.0, 300.0, 300.0, 100.0, 100.0, 100.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            values = _vec(getattr(self, f.name), 6, f"motor.{f.name}")
            low, high, unit = MOTOR_RANGES[f.name]
            _all_within(values, f"motor.{f.name}", low, high, unit, low_open=low == 0.0 and f.name != "Bm")
            object.__setattr__(self, f.name, values)

    def scaled(self, factors: "MotorConfig | dict[str, float]") -> "MotorConfig":
        """This motor with each parameter multiplied by ``factors[name]`` (estimated-parameter sets)."""
        items = factors if isinstance(factors, dict) else {}
        return replace(self, **{k: tuple(v * items.get(k, 1.0) for v in getattr(self, k)) for k in items})


@dataclass(frozen=True)
class RobotConfig:
    """The paper's 3P3R virtual robot: prismatic x, y, z then revolute z, y, x (spherical wrist by default).

    ``wrist_offsets`` are the translations RZ→RY, RY→RX, RX→end effector (m);
    the paper's screw axes carry offsets a1, a2 whose signs disagree between
    s4, s5 and s6, so we take a spherical wrist (all zero) as the default and
    keep the offsets configurable. ``link_com_offset`` moves each wrist link's
    centre of mass off its axis, so M(θ) is configuration dependent and the
    joints are coupled (what the inverse system decouples).
    """

    carriage_masses: Vec3 = (8.0, 6.0, 4.0)  # kg, prismatic stages x, y, z
    wrist_masses: Vec3 = (1.5, 1.0, 0.5)  # kg, links after RZ, RY, RX
    wrist_inertia: Vec3 = (0.01, 0.008, 0.005)  # kg m², per wrist link (isotropic)
    wrist_offsets: tuple[Vec3, Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    link_com_offset: Vec3 = (0.03, 0.02, 0.01)  # m, along the next axis' normal
    joint_damping: Vec6 = (5.0, 5.0, 5.0, 0.05, 0.05, 0.05)  # N s/m, N m s/rad
    gravity: Vec3 = (0.0, 0.0, 0.0)  # weightless station
    # Loop closure on the decoupled triple integrator (see robot.py for why eq. 6 needs ka):
    # e⃛ + ka·ë + kd·ė + kp·e = 0, here a triple pole at -250 rad/s. The robot is virtual, so its
    # bandwidth is ours to choose: at -120 rad/s its lag, carrying the sensor wrench as tip load,
    # limit-cycled a 3 t payload held 1 m off the CoM after a shove (105 N p-p for a minute);
    # at -250 rad/s it decays (tests/test_physics_6d.py), and Table 2 is unchanged.
    kp: Vec6 = (1.5625e7,) * 6  # 1/s³
    kd: Vec6 = (1.875e5,) * 6  # 1/s²
    ka: Vec6 = (750.0,) * 6  # 1/s
    motor: MotorConfig = field(default_factory=MotorConfig)
    # Estimated parameters = true × factor (the controller's model, paper eq. 13 "~").
    # Cm and Ra are off by the same factor: the static torque-per-volt Cm/Ra of a motor is
    # what a bench test measures well. A static gain error ε makes the robot yield
    # ≈ ε·(Ra/La)/(M·kp) per unit of load, and the sensor's stiffness at the proxy
    # (K ≈ 1e5 N/m, ≈ 1.4e5 N m/rad with the 1 m lever) turns that yield back into load:
    # with ε of a few percent that loop gain exceeds 1 and the pair robot + sensor
    # oscillates (tests/test_physics.py keeps the default inside the stable region).
    estimate_motor: dict[str, float] = field(
        default_factory=lambda: {"La": 1.05, "Ra": 1.04, "Cm": 1.04, "Ce": 0.97, "Jm": 1.05, "Bm": 1.1}
    )
    estimate_mass: float = 1.10  # link masses and inertias
    estimate_damping: float = 0.9
    singular_min_cos: float = 0.05  # |cos θ2| below this counts as near the wrist singularity
    # The fastest a wrist joint's reference may turn (rad/s): at θ2 = ±π/2 the IK's θ1 would race
    # (kernels.ik_references_into); a hand turns a payload at ~1 rad/s, a flick at ~10.
    max_wrist_rate: float = 20.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "carriage_masses", _vec(self.carriage_masses, 3, "robot.carriage_masses"))
        object.__setattr__(self, "wrist_masses", _vec(self.wrist_masses, 3, "robot.wrist_masses"))
        object.__setattr__(self, "wrist_inertia", _vec(self.wrist_inertia, 3, "robot.wrist_inertia"))
        object.__setattr__(self, "link_com_offset", _vec(self.link_com_offset, 3, "robot.link_com_offset"))
        offsets = tuple(_vec(o, 3, "robot.wrist_offsets") for o in self.wrist_offsets)
        if len(offsets) != 3:
            raise ValueError("robot.wrist_offsets: expected three 3-vectors")
        object.__setattr__(self, "wrist_offsets", offsets)
        for name in ("joint_damping", "kp", "kd", "ka"):
            object.__setattr__(self, name, _vec(getattr(self, name), 6, f"robot.{name}"))
        object.__setattr__(self, "gravity", _vec(self.gravity, 3, "robot.gravity"))
        _all_within(self.carriage_masses, "robot.carriage_masses", 1e-2, 1e4, "kg")
        _all_within(self.wrist_masses, "robot.wrist_masses", 1e-3, 1e3, "kg")
        _all_within(self.wrist_inertia, "robot.wrist_inertia", 1e-6, 1e2, "kg m²")
        for offset in offsets:
            _all_within(offset, "robot.wrist_offsets", -2.0, 2.0, "m")
        _all_within(self.link_com_offset, "robot.link_com_offset", -1.0, 1.0, "m")
        _all_within(self.joint_damping, "robot.joint_damping", 0.0, MAX_JOINT_DAMPING, "N s/m or N m s/rad")
        _all_within(self.gravity, "robot.gravity", -MAX_GRAVITY, MAX_GRAVITY, "m/s²")
        if min(self.kp) <= 0 or min(self.kd) <= 0 or min(self.ka) <= 0:
            raise ValueError("robot.kp, kd and ka must be positive")
        if any(a * d <= p for a, d, p in zip(self.ka, self.kd, self.kp)):
            raise ValueError("robot gains: ka·kd must exceed kp (Routh–Hurwitz) or the robot diverges")
        unknown = set(self.estimate_motor) - {f.name for f in fields(MotorConfig)}
        if unknown:
            raise ValueError(f"robot.estimate_motor: unknown motor parameters {sorted(unknown)}")
        object.__setattr__(self, "estimate_motor", {
            k: _within(v, f"robot.estimate_motor.{k}", *ESTIMATE_FACTOR_RANGE, "× the true value") for k, v in self.estimate_motor.items()
        })  # fmt: skip
        object.__setattr__(self, "estimate_mass", _within(self.estimate_mass, "robot.estimate_mass", *ESTIMATE_FACTOR_RANGE, "× the true value"))
        object.__setattr__(
            self, "estimate_damping", _within(self.estimate_damping, "robot.estimate_damping", *ESTIMATE_FACTOR_RANGE, "× the true value")
        )
        if not 0 < self.singular_min_cos < 1:
            raise ValueError("robot.singular_min_cos must be in (0, 1)")
        if not (math.isfinite(self.max_wrist_rate) and 1.0 <= self.max_wrist_rate <= 1000.0):
            raise ValueError(f"robot.max_wrist_rate must be in [1, 1000] rad/s, got {self.max_wrist_rate!r}")

    def exact(self) -> "RobotConfig":
        """The same robot with estimated = true parameters (paper eq. 15: exact following)."""
        return replace(self, estimate_motor={}, estimate_mass=1.0, estimate_damping=1.0)


@dataclass(frozen=True)
class TraineeConfig:
    """One trainee: a VR handle (virtual sensor + virtual robot) or a real robot (measured wrench)."""

    name: str
    role: str = "vr"  # "vr" | "real"
    proxy: PoseConfig = field(default_factory=PoseConfig)  # T_lcp: proxy point in the payload CoM frame
    force_limit: float = 400.0  # N, per component (saturation box)
    torque_limit: float = 60.0  # N m, per component

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or "*" in self.name or "$" in self.name:
            raise ValueError(f"trainee name {self.name!r} must be non-empty without '/', '*', '$'")
        if self.role not in ("vr", "real"):
            raise ValueError(f"trainee {self.name}: role must be 'vr' or 'real', got {self.role!r}")
        object.__setattr__(self, "force_limit", _within(self.force_limit, f"trainee {self.name}: force_limit", *FORCE_LIMIT_RANGE_N, "N"))
        object.__setattr__(
            self, "torque_limit", _within(self.torque_limit, f"trainee {self.name}: torque_limit", *TORQUE_LIMIT_RANGE_NM, "N m")
        )
        offset = math.sqrt(sum(c * c for c in self.proxy.position))
        if offset > MAX_PROXY_OFFSET_M:
            raise ValueError(f"trainee {self.name}: proxy.position is {offset:.3g} m from the payload's centre of mass (at most {MAX_PROXY_OFFSET_M:g} m)")

    @property
    def limits(self) -> np.ndarray:
        """Saturation box as a wrench [f, τ]."""
        return np.array([self.force_limit] * 3 + [self.torque_limit] * 3)


@dataclass(frozen=True)
class NonInertialConfig:
    """The station frame's non-inertial wrench F_ni on the payload.

    ``model = "none"``: an inertial station frame. ``model = "orbital"``: the
    station frame is Hill's frame (x radial outward, y along-track, z orbit
    normal) of a circular orbit with rate ``orbit_rate`` (rad/s; ISS ≈ 1.13e-3):
    Clohessy–Wiltshire Coriolis + centrifugal + tidal force and the
    gravity-gradient and frame-rotation torques.
    """

    model: str = "none"
    orbit_rate: float = 1.13e-3

    def __post_init__(self) -> None:
        if self.model not in ("none", "orbital"):
            raise ValueError(f"non_inertial.model must be 'none' or 'orbital', got {self.model!r}")
        object.__setattr__(self, "orbit_rate", _within(self.orbit_rate, "non_inertial.orbit_rate", 0.0, MAX_ORBIT_RATE, "rad/s"))


@dataclass(frozen=True)
class SessionConfig:
    """Everything one session needs. ``dt`` is the physics step (1 ms default)."""

    trainees: tuple[TraineeConfig, ...]
    dt: float = 1e-3
    payload: PayloadConfig = field(default_factory=PayloadConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    non_inertial: NonInertialConfig = field(default_factory=NonInertialConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "trainees", tuple(self.trainees))
        if not self.trainees:
            raise ValueError("a session needs at least one trainee")
        names = [t.name for t in self.trainees]
        if len(set(names)) != len(names):
            raise ValueError(f"trainee names must be unique, got {names}")
        _positive(self.dt, "dt")
        if self.dt > MAX_DT:
            raise ValueError(f"dt = {self.dt} s is too coarse for the motors (La/Ra = 1 ms); use ≤ {MAX_DT:g} s")
        _within(self.dt, "dt", MIN_DT, MAX_DT, "s")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be an integer in [0, 2^63), got {self.seed!r}")
        # The robot's loop e⃛ + ka·ë + kd·ė + kp·e = 0 runs at the physics step: its poles must stay well inside
        # 1/dt (the default's triple pole at 250 rad/s is 0.25/dt at 1 ms); these bounds allow a pole at 0.5/dt.
        for name, power, high in (("ka", 1, MAX_GAIN_DT[0]), ("kd", 2, MAX_GAIN_DT[1]), ("kp", 3, MAX_GAIN_DT[2])):
            worst = max(getattr(self.robot, name))
            if worst * self.dt**power > high:
                raise ValueError(
                    f"robot.{name} up to {worst:.4g} is too fast for the physics step dt = {self.dt:g} s: "
                    f"{name}·dt^{power} must be at most {high:g} (here {name} ≤ {high / self.dt**power:.4g})"
                )
        if self.sensor.dt1 < self.dt or self.sensor.dt2 < self.dt or self.sensor.t3 < self.dt:
            raise ValueError("sensor.dt1, dt2 and t3 must each be at least one physics step dt")
        demand = self.wrist_demand()
        if demand > MAX_WRIST_DEMAND:
            raise ValueError(
                f"the virtual sensor asks {demand:.3g} N m/(rad s²) of the virtual wrist (rotational stiffness "
                f"{max(self.rotational_stiffness(t) for t in self.trainees):.3g} N m/rad at a proxy × bandwidth² "
                f"1/(2·dt1·dt2) = {1 / (2 * self.sensor.dt1 * self.sensor.dt2):.3g} 1/s²), above the "
                f"{MAX_WRIST_DEMAND:.0e} it carries without a limit cycle (payload.mass {self.payload.mass:g} kg, "
                f"proxies up to {max(float(np.linalg.norm(t.proxy.position)) for t in self.trainees):.2g} m off the CoM): "
                f"raise sensor.dt1 or sensor.dt2 (the demand falls with (dt1·dt2)²) or grip nearer the CoM; "
                f"`cocarry experiment stability` maps the region")

    @property
    def trainee_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.trainees)

    def rotational_stiffness(self, trainee: TraineeConfig) -> float:
        """The largest rotational stiffness of the virtual sensor at the trainee's proxy (N m/rad): the
        biggest eigenvalue of the payload's rotational inertia about the proxy point, I + m(|r|²1 − r rᵀ),
        over 2·dt1·dt2."""
        r = np.array(trainee.proxy.position)
        inertia = np.diag(self.payload.inertia) + self.payload.mass * (r @ r * np.eye(3) - np.outer(r, r))
        return float(np.linalg.eigvalsh(inertia)[-1]) / (2 * self.sensor.dt1 * self.sensor.dt2)

    def wrist_demand(self) -> float:
        """K_θ·ω_s² (N m/(rad s²)) at the stiffest proxy: see :data:`MAX_WRIST_DEMAND`."""
        omega_squared = 1.0 / (2 * self.sensor.dt1 * self.sensor.dt2)
        return max(self.rotational_stiffness(t) for t in self.trainees) * omega_squared

    @property
    def stiffness(self) -> float:
        """Generalized translational stiffness K = M / (2·dt1·dt2) of the virtual sensor (N/m)."""
        return self.payload.mass / (2 * self.sensor.dt1 * self.sensor.dt2)

    # ---- TOML -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SessionConfig":
        return _from_plain(cls, data, "")

    @classmethod
    def from_toml(cls, text: str) -> "SessionConfig":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"session config is not valid TOML: {exc}") from exc
        return cls.from_dict(data)

    def with_overrides(self, overrides: dict[str, Any]) -> "SessionConfig":
        """A copy with dotted keys replaced, e.g. ``{"sensor.dt1": 0.04, "trainees.1.force_limit": 200}``.

        Raises ``ValueError`` naming the key on an unknown key or a value that
        breaks an invariant.
        """
        data = self.to_dict()
        # An inertia derived from the box (inertia = 0 at load) follows a new mass or size; a given one stays.
        derived = self.payload.inertia == PayloadConfig(mass=self.payload.mass, size=self.payload.size).inertia
        if derived and "payload.inertia" not in overrides and {"payload.mass", "payload.size"} & set(overrides):
            data["payload"]["inertia"] = [0.0, 0.0, 0.0]
        for key, value in overrides.items():
            node: Any = data
            parts = key.split(".") if isinstance(key, str) else [""]
            for part in parts[:-1]:
                node = _child(node, part, key)
            last = parts[-1]
            if isinstance(node, list):
                index = _index(last, node, key)
                old = node[index]
                if isinstance(old, list):
                    raise ValueError(f"config key {key!r} names a vector; set one component, e.g. {key}.0")
                node[index] = _number_like(old, value, key)
                continue
            if not isinstance(node, dict) or last not in node:
                known = sorted(node) if isinstance(node, dict) else []
                raise ValueError(f"unknown config key {key!r}" + (f"; known here: {known}" if known else ""))
            old = node[last]
            if isinstance(old, list) and not isinstance(value, (list, tuple)):
                comps = "x, y, z" if len(old) == 3 else f"0..{len(old) - 1}"
                raise ValueError(
                    f"config key {key!r} names a {len(old)}-vector, not a number; set one component with "
                    f"{key}.0 … {key}.{len(old) - 1} ({comps})"
                )
            node[last] = _number_like(old, value, key)
        try:
            return SessionConfig.from_dict(data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"override {overrides} rejected: {exc}") from exc


def _index(part: str, node: list, key: str) -> int:
    """A list index spelt canonically (``0``, ``12``; never ``-1``, ``+1``, ``01``) inside ``node``."""
    if not (part.isdigit() and part.isascii() and (part == "0" or not part.startswith("0"))) or int(part) >= len(node):
        raise ValueError(f"unknown config key {key!r}: {part!r} is not an index 0..{len(node) - 1}")
    return int(part)


def _child(node: Any, part: str, key: str) -> Any:
    if isinstance(node, list):
        return node[_index(part, node, key)]
    if isinstance(node, dict) and part in node:
        return node[part]
    raise ValueError(f"unknown config key {key!r}")


def _number_like(old: Any, value: Any, key: str) -> Any:
    """``value`` for a field now holding ``old``: numbers for numbers (a string parsed), kept otherwise."""
    if isinstance(old, (int, float)) and not isinstance(old, bool) and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            raise ValueError(f"config key {key!r} takes a number, got {value!r}") from None
    if isinstance(old, str) and not isinstance(value, str):
        raise ValueError(f"config key {key!r} takes a name ({old!r} now), not {value!r}")
    if isinstance(old, int) and not isinstance(old, bool) and isinstance(value, float):
        if not (math.isfinite(value) and value == int(value)):
            raise ValueError(f"config key {key!r} takes an integer, got {value!r}")
        return int(value)
    return value


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    return obj


def _from_plain(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"config section {where or '<root>'} must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"unknown config key(s) {sorted(where + k for k in unknown)}")
    kwargs: dict[str, Any] = {}
    hints = {
        "payload": PayloadConfig,
        "sensor": SensorConfig,
        "robot": RobotConfig,
        "non_inertial": NonInertialConfig,
        "motor": MotorConfig,
        "initial_pose": PoseConfig,
        "proxy": PoseConfig,
    }
    for name, value in data.items():
        if name in hints and isinstance(value, dict):
            kwargs[name] = _from_plain(hints[name], value, f"{where}{name}.")
        elif name == "trainees":
            kwargs[name] = tuple(_from_plain(TraineeConfig, t, f"trainees.{i}.") for i, t in enumerate(value))
        elif name == "wrist_offsets":
            kwargs[name] = tuple(tuple(v) for v in value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def load_config(path: str | Path) -> SessionConfig:
    """Load a session config from a TOML file (errors name the file)."""
    try:
        return SessionConfig.from_toml(Path(path).read_text())
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def default_config(n_trainees: int = 2, overrides: dict[str, Any] | None = None) -> SessionConfig:
    """A payload with ``n_trainees`` VR trainees at proxy points spread over its faces.

    Trainee 0 grips the −x face, trainee 1 the +x face, more trainees go round
    the ±y faces. The first keeps ±400 N / ±60 Nm, the others ±200 N / ±30 Nm
    (the paper's two testers).
    """
    if n_trainees < 1:
        raise ValueError("n_trainees must be ≥ 1")
    size = PayloadConfig().size
    anchors = [
        (-size[0] / 2, 0.0, 0.0),
        (size[0] / 2, 0.0, 0.0),
        (0.0, -size[1] / 2, 0.0),
        (0.0, size[1] / 2, 0.0),
    ]
    trainees = []
    for i in range(n_trainees):
        base = anchors[i % 4]
        lift = 0.2 * (i // 4)
        trainees.append(
            TraineeConfig(
                name=f"trainee{i + 1}",
                proxy=PoseConfig(position=(base[0], base[1], base[2] + lift)),
                force_limit=400.0 if i == 0 else 200.0,
                torque_limit=60.0 if i == 0 else 30.0,
            )
        )
    cfg = SessionConfig(trainees=tuple(trainees))
    return cfg.with_overrides(overrides) if overrides else cfg


RUNTIME_RANGES: dict[str, tuple[float, float, str]] = {
    # [runtime] keys (CoreParams, below): (low, high, unit); the loop's schedule arithmetic is safe inside them
    "wrench_every_ticks": (1, 1000, "ticks"),
    "state_rate_hz": (0.1, 1e9, "Hz"),  # (above the tick rate: one SessionState a tick)
    "max_extrapolation_s": (0.0, 1.0, "s"),
    "max_extrapolation_speed": (0.0, 100.0, "m/s"),
    "max_extrapolation_rate": (0.0, 100.0, "rad/s"),
    "stale_after_s": (1e-4, 10.0, "s"),
    "release_timeout_s": (1e-4, 60.0, "s"),
    "max_jump_m": (1e-4, 10.0, "m"),
    "max_rotation_jump_rad": (1e-4, math.pi, "rad"),
    "nominal_rate_hz": (1.0, 1e4, "Hz"),
    "real_nominal_rate_hz": (1.0, 1e4, "Hz"),
    "rate_limit_factor": (1.0, 100.0, "× nominal"),
    "burst": (1.0, 1e4, "messages"),
    "error_interval_s": (1e-3, 60.0, "s"),
}
RUNTIME_FLAGS = ("answer_promptly", "reanchor", "recording")
"""Boolean [runtime] keys: a set_parameter value must be 0 or 1."""


def check_runtime_values(values: dict[str, Any]) -> None:
    """The ranges of the ``[runtime]`` table (``SessionCore``'s ``CoreParams`` calls this when built, so a
    TOML and a live set_parameter meet the same bounds). ``ValueError`` names the key and the bound."""
    for name, (low, high, unit) in RUNTIME_RANGES.items():
        if name in values:
            value = values[name]
            if isinstance(value, bool):
                raise ValueError(f"runtime.{name} must be a number, got {value!r}")
            _within(value, f"runtime.{name}", low, high, unit)
    for name in RUNTIME_FLAGS:
        if name in values and not isinstance(values[name], bool):
            raise ValueError(f"runtime.{name} must be true or false, got {values[name]!r}")


OUTPUT_ENVELOPE = {
    # What a session may publish (session.SessionCore._output_fault): beyond it the session pauses itself and
    # says why. A handle cannot be sent farther than MAX_POSITION_M, so neither can the payload be carried there.
    "position_m": MAX_POSITION_M,  # payload CoM from the station origin
    "speed_m_s": 50.0,  # payload linear speed (a carried load moves at ~1 m/s)
    "spin_rad_s": 50.0,  # payload angular speed
    "wrench": 1e6,  # N or N m, per component of a real robot's wrench (a VR trainee's: its own box)
}


# ---- the session file: a SessionConfig, its [runtime] (CoreParams) and [task] ----------------------
RUNTIME_TABLE = "runtime"
"""Name of the TOML table holding :class:`CoreParams` next to a SessionConfig."""
TASK_TABLE = "task"
"""Name of a session TOML's table describing its task for grading (target ...): recorded with the session, not physics."""


def session_task(text: str) -> dict:
    """The ``[task]`` table of a session TOML ({} if none; the TOML's errors are parse_session_toml's)."""
    try:
        task = tomllib.loads(text).get(TASK_TABLE, {})
    except tomllib.TOMLDecodeError:
        return {}
    return task if isinstance(task, dict) else {}


@dataclass(frozen=True)
class CoreParams:
    """Server-side session behaviour that is not physics (rates, timeouts, limits).

    Stored in the ``[runtime]`` table of a session TOML (see
    :func:`parse_session_toml`), so a recording's config reproduces it.
    """

    wrench_every_ticks: int = 4  # WrenchOut period in ticks (4 x 1 ms = 250 Hz)
    state_rate_hz: float = 60.0  # SessionState rate (tick-based schedule)
    answer_promptly: bool = True  # also send a WrenchOut on the tick after a new input
    max_extrapolation_s: float = 0.05  # extrapolate a pose at most this far, then hold it
    max_extrapolation_speed: float = 2.0  # m/s cap on the extrapolation velocity
    max_extrapolation_rate: float = 6.0  # rad/s cap on the extrapolation angular velocity
    stale_after_s: float = 0.03  # ACTIVE -> STALE after this silence (~3 VR frames)
    release_timeout_s: float = 0.5  # STALE -> RELEASED (zero wrench) after this silence
    max_jump_m: float = 0.5  # largest handle displacement between two accepted samples
    # Largest handle rotation between two accepted samples. A hand turning a held handle fast
    # (~10 rad/s, more than a wrist does while carrying) turns it 0.33 rad between two samples at
    # 30 Hz, 0.11 rad at 90 Hz; a tracking flip (an axis swapped or mirrored, a controller
    # mistaken for the other) turns it by 90° (1.57 rad) or 180° in one sample. 1 rad lies well
    # between. Like max_jump_m it compares with the last accepted pose, however old (a pose after
    # a tracking gap included); a trainee refused for it is re-anchored after release_timeout_s.
    max_rotation_jump_rad: float = 1.0
    nominal_rate_hz: float = 90.0  # expected VR pose rate
    real_nominal_rate_hz: float = 250.0  # expected real-robot measured-wrench rate
    rate_limit_factor: float = 3.0  # sustained rate above factor x nominal is rejected
    burst: float = 30.0  # token-bucket depth (messages): absorbs network bunching
    error_interval_s: float = 0.1  # min spacing of Error broadcasts per (trainee, reason)
    reanchor: bool = True  # map the first pose after WAITING/RELEASED/reset onto the held pose
    recording: bool = False  # initial value of SessionState.recording (runtime sets it)

    def __post_init__(self) -> None:
        if not (isinstance(self.wrench_every_ticks, int) and self.wrench_every_ticks >= 1):
            raise ValueError(f"runtime.wrench_every_ticks must be an integer >= 1, got {self.wrench_every_ticks!r}")
        positive = (
            "state_rate_hz",
            "stale_after_s",
            "release_timeout_s",
            "max_jump_m",
            "nominal_rate_hz",
            "real_nominal_rate_hz",
            "rate_limit_factor",
            "error_interval_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"runtime.{name} must be a positive finite number, got {value!r}")
        for name in ("max_extrapolation_s", "max_extrapolation_speed", "max_extrapolation_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"runtime.{name} must be >= 0, got {value!r}")
        if not (math.isfinite(self.burst) and self.burst >= 1):
            raise ValueError(f"runtime.burst must be >= 1 message, got {self.burst!r}")
        value = self.max_rotation_jump_rad
        if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 < value <= math.pi):
            raise ValueError(f"runtime.max_rotation_jump_rad must be a finite angle in (0, π] rad, got {value!r}")
        if self.stale_after_s > self.release_timeout_s:
            raise ValueError("runtime.stale_after_s must not exceed runtime.release_timeout_s")
        check_runtime_values(dataclasses.asdict(self))  # the ranges, with the config's (server/config.py)

    def with_value(self, name: str, value: Any) -> "CoreParams":
        """A copy with one field replaced (``ValueError`` on an unknown name or bad value)."""
        known = {f.name: f for f in dataclasses.fields(self)}
        if name not in known:
            raise ValueError(f"unknown config key 'runtime.{name}'; known: {sorted(known)}")
        old = getattr(self, name)
        if isinstance(old, bool):
            if value not in (0, 1):  # (True, False, 0, 1, 0.0, 1.0)
                raise ValueError(f"runtime.{name} is a flag: 0 (false) or 1 (true), got {value!r}")
            value = bool(value)
        elif isinstance(old, int):
            if not (math.isfinite(float(value)) and float(value) == int(value)):
                raise ValueError(f"runtime.{name} must be an integer, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        return dataclasses.replace(self, **{name: value})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "CoreParams":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config key(s) {sorted('runtime.' + k for k in unknown)}")
        return cls(**data)


def parse_session_toml(text: str) -> tuple[SessionConfig, CoreParams]:
    """Split a session TOML into the physics config and the ``[runtime]`` table.

    >>> cfg, params = parse_session_toml(session_toml(*parse_session_toml(default_session_toml())))
    >>> params.wrench_every_ticks
    4
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"session config is not valid TOML: {exc}") from exc
    runtime = data.pop(RUNTIME_TABLE, {})
    if not isinstance(runtime, dict):
        raise ValueError("[runtime] must be a table")
    if not isinstance(data.pop(TASK_TABLE, {}), dict):  # (see session_task)
        raise ValueError("[task] must be a table")
    return SessionConfig.from_dict(data), CoreParams.from_dict(runtime)


def session_toml(cfg: SessionConfig, params: CoreParams) -> str:
    """The TOML of a session: the physics config plus a ``[runtime]`` table."""
    import tomli_w

    data = cfg.to_dict()
    data[RUNTIME_TABLE] = params.to_dict()
    return tomli_w.dumps(data)


def default_session_toml(n_trainees: int = 2) -> str:
    """TOML of ``default_config(n_trainees)`` with default runtime parameters."""
    from .config import default_config

    return session_toml(default_config(n_trainees=n_trainees), CoreParams())
