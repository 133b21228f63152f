"""The MuJoCo peer of ``cocarry bench physics --peer mujoco``: an equivalent scene, built and timed.

Not the same method. cocarry runs the paper's virtual robots: per trainee a virtual force sensor
between the handle and a motor-driven 3P3R robot (inverse-system controller, DC motors), and the
payload integrated on SE(3) under the sensors' wrenches. MuJoCo instead solves constraints: the
robots are passive chains welded to the payload and pulled by their handles through soft welds.
Both advance the same bodies, joints and couplings by 1 ms, so the ratio of the two times is the
ratio of cost per simulated millisecond of an equivalent scene, not of two solvers of one model.

What maps to what (:func:`build_scene`, all values from the :class:`SessionConfig`):

* payload → one free body ``payload`` at ``payload.initial_pose``, mass ``payload.mass``, principal
  inertia ``payload.inertia`` at its CoM, a box geom of ``payload.size`` (contacts are off: cocarry has none).
* trainee i → a 3P3R chain ``t{i}_px, t{i}_py, t{i}_pz`` (slide x, y, z) then ``t{i}_rz, t{i}_ry,
  t{i}_rx`` (hinge z, y, x), as server/robot.py's Pinocchio model: carriage masses as 0.3 × 0.3 × 0.1 m
  boxes, wrist masses with their CoM off the axis by ``robot.link_com_offset`` and isotropic
  ``robot.wrist_inertia``, ``robot.wrist_offsets`` between the wrist joints and to the end effector,
  damping ``robot.joint_damping + Bm·gear²`` and armature ``Jm·gear²`` (the motors seen at the joint).
  Its base sits where cocarry puts it, so the home configuration q = 0 holds the trainee's proxy.
* the robot's end effector ``t{i}_ee`` → welded (MuJoCo's default, stiff weld) to the payload at the
  proxy point ``trainees[i].proxy``: the grasp.
* the trainee's VR handle → a mocap body ``t{i}_handle`` at the proxy, and a soft weld from it to the
  end effector with ``solref = (√(2·dt1·dt2), 1)`` — the virtual sensor's time constant, critically
  damped — and ``solimp = (0.9, 0.95, 0.001)`` (MuJoCo's default impedance).
* ``dt`` → ``timestep``; gravity ``robot.gravity`` (a weightless station by default); MuJoCo's default
  integrator (Euler) and solver (Newton; :func:`time_steps` can pick CG or PGS, which solve this
  scene's equality-only problem to the same answer: over 1 s they agree to within 4e-5 m).

So the scene has ``6·N + 6`` degrees of freedom (``6·N + 7`` qpos), ``2·N`` weld equalities and ``N``
mocap bodies. :func:`time_steps` times ``mj_step`` on it with every handle held 1 cm off its proxy
along x, the handle command of the bench's own compiled case; the bench times each of MuJoCo's stock
solvers and compares with the fastest (at 32 trainees CG is ~4× faster than the default Newton here).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..server.config import SessionConfig
from ..server.spatial import TransInv

INSTALL_HINT = "pip install mujoco  (or, in a checkout: pip install -e '.[test]')"
HANDLE_OFFSET_M = 0.01  # along station x, as bench_physics._compiled_us_per_tick holds its handles
WARMUP_STEPS = 50  # as the compiled case: 50 ticks before the timed ones


def import_mujoco():
    """The ``mujoco`` module, or ``ImportError`` with a message that says how to install it."""
    try:
        import mujoco
    except ImportError as exc:
        raise ImportError(f"MuJoCo is not installed in this Python ({exc}); install it with: {INSTALL_HINT}") from exc
    return mujoco


def _f(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(values))


def _quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def _pose(T: np.ndarray) -> str:
    return f'pos="{_f(T[:3, 3])}" quat="{_f(_quat(T[:3, :3]))}"'


def scene_xml(cfg: SessionConfig, n_trainees: int | None = None) -> str:
    """The MJCF text of the equivalent scene for the first ``n_trainees`` of ``cfg`` (all by default)."""
    n = len(cfg.trainees) if n_trainees is None else int(n_trainees)
    if not 1 <= n <= len(cfg.trainees):
        raise ValueError(f"the session config has {len(cfg.trainees)} trainees; asked for {n}")
    robot, payload, sensor = cfg.robot, cfg.payload, cfg.sensor
    gear = np.array(robot.motor.gear)
    damping = np.array(robot.joint_damping) + np.array(robot.motor.Bm) * gear**2
    armature = np.array(robot.motor.Jm) * gear**2
    o1, o2, o3 = (np.array(o, dtype=float) for o in robot.wrist_offsets)
    T_E_home = np.eye(4)
    T_E_home[:3, 3] = o1 + o2 + o3  # forward kinematics at q = 0 (identity wrist rotations)
    T_blc0 = cfg.payload.initial_pose.matrix()
    box = lambda m, x, y, z: (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)  # noqa: E731
    com_dirs = (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]))  # robot.build_model's
    soft = f'solref="{math.sqrt(2 * sensor.dt1 * sensor.dt2):.17g} 1" solimp="0.9 0.95 0.001"'
    bodies, handles, welds = [], [], []
    for i in range(n):
        T_lcp = cfg.trainees[i].proxy.matrix()
        T_bp = T_blc0 @ T_lcp
        T_bs = T_bp @ TransInv(T_E_home)
        c = robot.carriage_masses
        w = robot.wrist_masses
        wi = robot.wrist_inertia
        lines = [f'<body name="t{i}_cx" {_pose(T_bs)}>']
        for k, axis in enumerate(("1 0 0", "0 1 0", "0 0 1")):
            if k:
                lines.append(f'<body name="t{i}_c{"xyz"[k]}">')
            lines.append(f'<inertial pos="0 0 0" mass="{c[k]:.17g}" diaginertia="{_f(box(c[k], 0.3, 0.3, 0.1))}"/>')
            lines.append(
                f'<joint name="t{i}_p{"xyz"[k]}" type="slide" axis="{axis}" damping="{damping[k]:.17g}" armature="{armature[k]:.17g}"/>'
            )
        for k, (axis, place) in enumerate((("0 0 1", np.zeros(3)), ("0 1 0", o1), ("1 0 0", o2))):
            j = 3 + k
            lines.append(f'<body name="t{i}_w{k + 1}" pos="{_f(place)}">')
            com = com_dirs[k] * robot.link_com_offset[k]
            lines.append(f'<inertial pos="{_f(com)}" mass="{w[k]:.17g}" diaginertia="{_f([wi[k]] * 3)}"/>')
            lines.append(
                f'<joint name="t{i}_r{"zyx"[k]}" type="hinge" axis="{axis}" damping="{damping[j]:.17g}" armature="{armature[j]:.17g}"/>'
            )
        lines.append(f'<body name="t{i}_ee" pos="{_f(o3)}"/>')
        lines.append("</body>" * 6)
        bodies.append("\n".join(lines))
        handles.append(f'<body name="t{i}_handle" mocap="true" {_pose(T_bp)}/>')
        # the grasp: stiff (MuJoCo's default softness), satisfied in the reference configuration
        welds.append(f'<weld name="t{i}_grasp" body1="t{i}_ee" body2="payload"/>')
        welds.append(f'<weld name="t{i}_handle" body1="t{i}_handle" body2="t{i}_ee" {soft}/>')
    half = np.array(payload.size) / 2
    return f"""<mujoco model="cocarry peer: payload + {n} 3P3R robots">
  <option timestep="{cfg.dt:.17g}" gravity="{_f(robot.gravity)}">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="payload" {_pose(T_blc0)}>
      <freejoint name="payload"/>
      <inertial pos="0 0 0" mass="{payload.mass:.17g}" diaginertia="{_f(payload.inertia)}"/>
      <geom type="box" size="{_f(half)}" contype="0" conaffinity="0" mass="0"/>
    </body>
{chr(10).join(bodies)}
{chr(10).join(handles)}
  </worldbody>
  <equality>
{chr(10).join(welds)}
  </equality>
</mujoco>
"""


def build_scene(cfg: SessionConfig, n_trainees: int | None = None):
    """``(model, data)`` of the equivalent MuJoCo scene (pure: a new model from ``cfg``, nothing on disk).

    The handles start at their proxies (every weld satisfied); move ``data.mocap_pos`` /
    ``data.mocap_quat`` (row i: trainee i) to pull the payload.
    """
    mujoco = import_mujoco()
    model = mujoco.MjModel.from_xml_string(scene_xml(cfg, n_trainees))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


SOLVERS = ("Newton", "CG", "PGS")
"""MuJoCo's stock constraint solvers (Newton is its default); the bench times each and reports the fastest."""


def step_timer(cfg: SessionConfig, n_trainees: int, ticks: int, solver: str = "Newton"):
    """A function that runs ``ticks`` steps of the scene, solved by ``solver``, and returns the seconds per
    step. Every handle is held ``HANDLE_OFFSET_M`` off its proxy along x; each call starts from the same
    state, ``WARMUP_STEPS`` steps in, and runs one ``mj_step(nstep=ticks)`` (no Python per step, as the
    compiled case runs its ticks in one call)."""
    mujoco = import_mujoco()
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    model, data = build_scene(cfg, n_trainees)
    model.opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{solver.upper()}")
    data.mocap_pos[:, 0] += HANDLE_OFFSET_M
    mujoco.mj_step(model, data, nstep=WARMUP_STEPS)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    start = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, start, spec)

    def run() -> float:
        mujoco.mj_setState(model, data, start, spec)
        t0 = time.perf_counter()
        mujoco.mj_step(model, data, nstep=ticks)
        seconds = (time.perf_counter() - t0) / ticks
        if not np.all(np.isfinite(data.qpos)):
            raise RuntimeError(f"the MuJoCo scene with {n_trainees} trainees diverged under {solver} (non-finite state)")
        return seconds

    return run


def time_steps(cfg: SessionConfig, n_trainees: int, ticks: int, repeats: int, solver: str = "Newton") -> float:
    """µs per ``mj_step`` of :func:`step_timer`'s run: the best of ``repeats``."""
    run = step_timer(cfg, n_trainees, ticks, solver)
    return min(run() for _ in range(repeats)) * 1e6
