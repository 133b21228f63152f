"""Foxglove well-known messages built from a SessionState.

The recorder writes these next to the cocarry messages so a recording opens in
Foxglove's 3D panel without any cocarry code:

* ``/tf``    foxglove.FrameTransforms: station -> payload, payload -> proxy/<i>,
  station -> handle/<i>, station -> ee/<i>;
* ``/scene`` foxglove.SceneUpdate: the payload box (its configured size), and
  per trainee a force arrow and a torque arrow at its proxy (drawn in the
  proxy frame, where the wrench is expressed), red when saturated, plus a
  small sphere at the handle (the commanded pose, a "ghost").

Frame names are shared with the rest of the system (WrenchOut.frame is
"proxy/<trainee>"). Quaternions: cocarry is (w, x, y, z); Foxglove's messages
have named x, y, z, w fields, so only field names are mapped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Pose_pb2 import Pose as FoxglovePose
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from google.protobuf.timestamp_pb2 import Timestamp

from ..protocol import cocarry_pb2 as pb

STATION_FRAME = "station"
PAYLOAD_FRAME = "payload"

FORCE_BITS = pb.SATURATION_FORCE_X | pb.SATURATION_FORCE_Y | pb.SATURATION_FORCE_Z
TORQUE_BITS = pb.SATURATION_TORQUE_X | pb.SATURATION_TORQUE_Y | pb.SATURATION_TORQUE_Z

PAYLOAD_COLOR = (0.6, 0.6, 0.65, 0.5)
FORCE_COLOR = (0.1, 0.45, 0.95, 1.0)
TORQUE_COLOR = (0.1, 0.75, 0.3, 1.0)
SATURATED_COLOR = (0.95, 0.1, 0.1, 1.0)
HANDLE_COLOR = (0.9, 0.8, 0.2, 0.6)


def proxy_frame(trainee: str) -> str:
    return f"proxy/{trainee}"


def handle_frame(trainee: str) -> str:
    return f"handle/{trainee}"


def ee_frame(trainee: str) -> str:
    return f"ee/{trainee}"


def _timestamp(ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(ns))
    return ts


Vec = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _quat(p: pb.Pose) -> Quat:
    """(w, x, y, z) of a pose; an unset orientation (all zero) reads as identity."""
    o = p.orientation
    n = math.sqrt(o.w * o.w + o.x * o.x + o.y * o.y + o.z * o.z)
    return (1.0, 0.0, 0.0, 0.0) if n == 0.0 else (o.w / n, o.x / n, o.y / n, o.z / n)


def _pos(p: pb.Pose) -> Vec:
    return (p.position.x, p.position.y, p.position.z)


# Plain-float quaternion helpers: these run for every recorded SessionState,
# and numpy's per-call overhead dominates on 4-element arrays.
def quat_mul(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Sequence[float]) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_rotate(q: Sequence[float], v: Sequence[float]) -> Vec:
    """Rotate vector v by unit quaternion q (w, x, y, z)."""
    r = quat_mul(quat_mul(q, (0.0, v[0], v[1], v[2])), quat_conj(q))
    return (r[1], r[2], r[3])


def quat_from_x_to(direction: Sequence[float]) -> Quat:
    """Unit quaternion turning +x onto ``direction`` (Foxglove arrows point along +x)."""
    dx, dy, dz = (float(v) for v in direction)
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n == 0.0:
        return (1.0, 0.0, 0.0, 0.0)
    dx, dy, dz = dx / n, dy / n, dz / n
    if dx < -1.0 + 1e-12:  # opposite of +x: half turn about z
        return (0.0, 0.0, 0.0, 1.0)
    # half-way quaternion: (1 + x.d, x cross d), normalised
    w, x, y, z = 1.0 + dx, 0.0, -dz, dy
    m = math.sqrt(w * w + y * y + z * z)
    return (w / m, x, y / m, z / m)


def _fg_pose(position: Sequence[float], q_wxyz: Sequence[float]) -> FoxglovePose:
    pose = FoxglovePose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = (float(v) for v in q_wxyz)
    return pose


def _transform(parent: str, child: str, t_ns: int, position: Sequence[float], q_wxyz: Sequence[float]) -> FrameTransform:
    tf = FrameTransform(parent_frame_id=parent, child_frame_id=child, timestamp=_timestamp(t_ns))
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in position)
    tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = (float(v) for v in q_wxyz)
    return tf


def frame_transforms(state: pb.SessionState, timestamp_ns: int) -> FrameTransforms:
    """The /tf message for one SessionState (see module docstring for the tree)."""
    out = FrameTransforms()
    p_lc, q_lc = _pos(state.payload_pose), _quat(state.payload_pose)
    out.transforms.append(_transform(STATION_FRAME, PAYLOAD_FRAME, timestamp_ns, p_lc, q_lc))
    q_lc_inv = quat_conj(q_lc)
    for tr in state.trainees:
        # proxy is given in the station frame; Foxglove wants it relative to the payload
        pp = _pos(tr.proxy)
        p_rel = quat_rotate(q_lc_inv, (pp[0] - p_lc[0], pp[1] - p_lc[1], pp[2] - p_lc[2]))
        q_rel = quat_mul(q_lc_inv, _quat(tr.proxy))
        out.transforms.append(_transform(PAYLOAD_FRAME, proxy_frame(tr.trainee), timestamp_ns, p_rel, q_rel))
        out.transforms.append(
            _transform(STATION_FRAME, handle_frame(tr.trainee), timestamp_ns, _pos(tr.handle), _quat(tr.handle))
        )
        out.transforms.append(
            _transform(
                STATION_FRAME, ee_frame(tr.trainee), timestamp_ns, _pos(tr.end_effector), _quat(tr.end_effector)
            )
        )
    return out


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _arrow(vector: Vec, scale: float, color: tuple[float, float, float, float]) -> ArrowPrimitive:
    length = math.sqrt(vector[0] ** 2 + vector[1] ** 2 + vector[2] ** 2) * scale
    head = min(0.05, 0.3 * length)
    return ArrowPrimitive(
        pose=_fg_pose((0.0, 0.0, 0.0), quat_from_x_to(vector)),
        shaft_length=max(0.0, length - head),
        shaft_diameter=0.015,
        head_length=head,
        head_diameter=0.04,
        color=_color(color),
    )


def scene_update(
    state: pb.SessionState,
    payload_size: Sequence[float],
    timestamp_ns: int,
    force_scale: float = 1.0 / 400.0,
    torque_scale: float = 1.0 / 60.0,
) -> SceneUpdate:
    """The /scene message for one SessionState.

    Arrow lengths are ``|f| * force_scale`` and ``|tau| * torque_scale`` metres
    (defaults: a saturating 400 N / 60 Nm is drawn 1 m long).
    """
    ts = _timestamp(timestamp_ns)
    update = SceneUpdate()
    payload = SceneEntity(timestamp=ts, frame_id=PAYLOAD_FRAME, id="payload", frame_locked=True)
    payload.cubes.append(
        CubePrimitive(
            pose=_fg_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            size=dict(zip("xyz", (float(v) for v in payload_size))),
            color=_color(PAYLOAD_COLOR),
        )
    )
    update.entities.append(payload)
    for tr in state.trainees:
        f = (tr.wrench.force.x, tr.wrench.force.y, tr.wrench.force.z)
        tau = (tr.wrench.torque.x, tr.wrench.torque.y, tr.wrench.torque.z)
        wrench = SceneEntity(timestamp=ts, frame_id=proxy_frame(tr.trainee), id=f"wrench/{tr.trainee}", frame_locked=True)
        wrench.arrows.append(_arrow(f, force_scale, SATURATED_COLOR if tr.saturation & FORCE_BITS else FORCE_COLOR))
        wrench.arrows.append(_arrow(tau, torque_scale, SATURATED_COLOR if tr.saturation & TORQUE_BITS else TORQUE_COLOR))
        update.entities.append(wrench)
        ghost = SceneEntity(timestamp=ts, frame_id=handle_frame(tr.trainee), id=f"handle/{tr.trainee}", frame_locked=True)
        ghost.spheres.append(
            SpherePrimitive(
                pose=_fg_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
                size=dict(x=0.06, y=0.06, z=0.06),
                color=_color(HANDLE_COLOR),
            )
        )
        update.entities.append(ghost)
    return update


def arrow_direction(arrow: ArrowPrimitive) -> np.ndarray:
    """Unit direction an arrow points in its entity's frame (for tests and viewers)."""
    o = arrow.pose.orientation
    return np.array(quat_rotate((o.w, o.x, o.y, o.z), (1.0, 0.0, 0.0)))


def payload_size_from_toml(config_toml: str, default: Sequence[float] = (1.0, 1.0, 1.0)) -> tuple[float, float, float]:
    """Payload box size from a session config, tolerant of configs without one."""
    try:
        from ..server.config import SessionConfig  # the lead's config (preferred: validated)

        size = SessionConfig.from_toml(config_toml).payload.size
        return (float(size[0]), float(size[1]), float(size[2]))
    except Exception:  # noqa: BLE001 - fall back to the raw TOML; a bad config must not stop recording
        pass
    try:
        import tomllib

        size = tomllib.loads(config_toml).get("payload", {}).get("size")
        if size is not None and len(size) == 3 and all(math.isfinite(float(v)) for v in size):
            return (float(size[0]), float(size[1]), float(size[2]))
    except Exception:  # noqa: BLE001
        pass
    return (float(default[0]), float(default[1]), float(default[2]))
