"""The session core's common input path, compiled (numba), for replay.

A two-trainee recording holds ~180 HandlePoses and ~700 WrenchOuts a simulated second. Python
spends more on each accepted pose (decode, validate, rate limit, velocity estimate) and on each
quiet stretch between two of them (commands, due outputs) than the physics spends on the ticks.
Replay knows every input ahead, so :func:`run_handle_poses` takes a run of them at once: the
accepted, in-order poses of tracked handles, and the ticks between them, exactly as
:class:`cocarry.server.session.SessionCore` would (its ``_submit`` and ``advance``), producing

- the stretches of ticks with one set of handle commands each (``physics.pack_commands`` rows),
  for ``SessionModel.advance_flat_batch``;
- the WrenchOuts due (as the columns of ``session.WrenchRows``, the wrench taken from the traces);
- the ticks SessionStates are due at, and the stretch whose end state each shows.

Trainees going stale and being let go (the status changes of ``SessionCore._update_status``) happen
here too. It stops, before touching anything, at the first input that is not of that kind (a
rejection of any sort, a turn within a hair of the rotation-jump limit, a lost track, a
re-anchoring, another key); the core then goes on in Python from there. The decoder accepts only
what protobuf parses to the same values: known fields, each at most once, with their wire types;
anything else is left to protobuf.
Bit for bit with the Python path: ``tests/test_compiled_inputs.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from ..protocol import cocarry_pb2 as pb
from ..server import kernels
from ..server.kernels import drop_stale_cache, pack_commands_into

# why run_handle_poses stopped
STOP_END = 0  # every input taken
STOP_INPUT = 1  # at an input the Python path must take
STOP_FULL = 2  # the ticks asked for run, or an output buffer full (call again)

_ACTIVE = pb.TRAINEE_STATUS_ACTIVE  # (numba takes these as constants when it compiles)
_STALE = pb.TRAINEE_STATUS_STALE
_RELEASED = pb.TRAINEE_STATUS_RELEASED

_TURN_MARGIN = 1e-9  # rad: how near max_rotation_jump_rad a turn is left to Python

# HandlePose fields, as the decoder returns them (indices into its ``ints``)
F_SCHEMA, F_SEQ, F_CLIENT, F_TRACKING = 0, 1, 2, 3

# The field numbers the decoder reads, from the messages' descriptors (cocarry.proto), not written here
_HANDLE = {f.name: f.number for f in pb.HandlePose.DESCRIPTOR.fields}
_SCHEMA_N, _SESSION_N, _TRAINEE_N = _HANDLE["schema_version"], _HANDLE["session"], _HANDLE["trainee"]
_SEQ_N, _CLIENT_N, _POSE_N, _TRACKING_N = _HANDLE["seq"], _HANDLE["client_time_ns"], _HANDLE["pose"], _HANDLE["tracking_valid"]
_MAX_HANDLE_N = max(_HANDLE.values())
_POSITION_N, _ORIENTATION_N = pb.Pose.DESCRIPTOR.fields_by_name["position"].number, pb.Pose.DESCRIPTOR.fields_by_name["orientation"].number
_MAX_POSE_N = max(f.number for f in pb.Pose.DESCRIPTOR.fields)
# _decode_doubles puts field k at k - 1: it needs the components numbered 1.. in the order x y z and w x y z
if [f.number for f in pb.Vec3.DESCRIPTOR.fields] != [1, 2, 3] or [f.name for f in pb.Vec3.DESCRIPTOR.fields] != ["x", "y", "z"] or \
        [f.number for f in pb.Quaternion.DESCRIPTOR.fields] != [1, 2, 3, 4] or [f.name for f in pb.Quaternion.DESCRIPTOR.fields] != ["w", "x", "y", "z"]:
    raise ImportError("cocarry.proto's Vec3/Quaternion numbering changed: recordings/compiled_inputs.py decodes them by number")


@njit(cache=True)
def _varint(buf, pos, end, limit):  # noqa: ANN001, ANN202
    """(value, position after it); position -1 if it runs past ``end`` or over ``limit`` bytes.
    protobuf takes tags and lengths of at most 5 bytes (32 bits) and values of 10; the 10th byte of
    a value is taken only as 0 or 1 (the 64th bit), anything odder is left to protobuf."""
    value = np.uint64(0)
    for k in range(limit):
        if pos >= end:
            return value, -1
        b = buf[pos]
        pos += 1
        if k == 9 and b > 1:
            return value, -1
        value |= np.uint64(b & 0x7F) << np.uint64(7 * k)
        if b < 0x80:
            return value, pos
    return value, -1


_TAG, _VALUE = 5, 10  # the longest varints protobuf takes for a tag or length, and for a value


@njit(cache=True)
def _next_field(buf, pos, end, max_field, seen):  # noqa: ANN001, ANN202
    """(field, wire type, position after its tag, ``seen`` with it); position -1 for a bad tag, a field
    outside 1..``max_field`` or one ``seen`` before (repeated: protobuf's to merge)."""
    tag, pos = _varint(buf, pos, end, _TAG)
    if pos < 0 or tag > np.uint64(max_field << 3 | 7) or tag < np.uint64(8):
        return np.int64(0), np.int64(0), np.int64(-1), seen
    field = np.int64(tag >> np.uint64(3))  # (int64 in both returns: numba would make a mix of them float)
    if (seen >> field) & 1:
        return np.int64(0), np.int64(0), np.int64(-1), seen
    return field, np.int64(tag & np.uint64(7)), pos, seen | (np.int64(1) << field)


@njit(cache=True)
def _length(buf, pos, end):  # noqa: ANN001, ANN202
    """(length, position after it) of a length-delimited field; position -1 if it does not fit before ``end``."""
    n, pos = _varint(buf, pos, end, _TAG)
    if pos < 0 or n > np.uint64(end - pos):
        return np.int64(0), np.int64(-1)
    return np.int64(n), pos


@njit(cache=True)
def _double(buf, pos, bits):  # noqa: ANN001, ANN202
    """The little-endian float64 at ``pos`` (``bits``: a 1-element uint64 scratch with a float64 view)."""
    v = np.uint64(0)
    for i in range(8):
        v |= np.uint64(buf[pos + i]) << np.uint64(8 * i)
    bits[0] = v


@njit(cache=True)
def _same_bytes(buf, pos, n, expected, expected_len):  # noqa: ANN001, ANN202
    if n != expected_len:
        return False
    for i in range(n):
        if buf[pos + i] != expected[i]:
            return False
    return True


@njit(cache=True)
def _decode_doubles(buf, pos, end, count, out, o, bits, as_float):  # noqa: ANN001, ANN202
    """A Vec3 (count 3) or Quaternion (count 4): fixed64 fields 1..count, each at most once,
    into ``out[o:o+count]`` (absent ones 0.0). False for anything else."""
    seen = 0
    for i in range(count):
        out[o + i] = 0.0
    while pos < end:
        field, wire, pos, seen = _next_field(buf, pos, end, count, seen)
        if pos < 0 or wire != 1 or pos + 8 > end:
            return False
        _double(buf, pos, bits)
        out[o + field - 1] = as_float[0]
        pos += 8
    return pos == end


@njit(cache=True)
def decode_handle_pose(buf, start, end, session, trainee, trainee_len, ints, pose, bits, as_float):  # noqa: ANN001, ANN201
    """Decode one serialized HandlePose in ``buf[start:end]``: True and ``ints`` (schema_version, seq,
    client_time_ns, tracking_valid) and ``pose`` (position x y z, orientation w x y z), or False if
    protobuf must decide (an unknown or repeated field, a wrong wire type, a bad length, no pose,
    a session other than ``session`` or none, a trainee other than ``trainee`` or none)."""
    pos = start
    seen = 0
    ints[F_SCHEMA] = 0
    ints[F_SEQ] = 0
    ints[F_CLIENT] = 0
    ints[F_TRACKING] = 0
    while pos < end:
        field, wire, pos, seen = _next_field(buf, pos, end, _MAX_HANDLE_N, seen)
        if pos < 0:
            return False
        if field == _SCHEMA_N or field == _SEQ_N or field == _CLIENT_N or field == _TRACKING_N:
            if wire != 0:
                return False
            value, pos = _varint(buf, pos, end, _VALUE)
            if pos < 0:
                return False
            if field == _SCHEMA_N:
                if value > np.uint64(0xFFFFFFFF):  # uint32: protobuf would keep the low bits
                    return False
                ints[F_SCHEMA] = np.int64(value)
            elif field == _SEQ_N:
                ints[F_SEQ] = np.int64(value)  # the bits of the uint64
            elif field == _CLIENT_N:
                ints[F_CLIENT] = np.int64(value)  # int64: two's complement
            else:
                if value > np.uint64(1):
                    return False
                ints[F_TRACKING] = np.int64(value)
            continue
        if wire != 2:
            return False
        m, pos = _length(buf, pos, end)
        if pos < 0:
            return False
        if field == _SESSION_N:  # (any other text, valid UTF-8 or not, is protobuf's and the Python path's)
            if m != 0 and not _same_bytes(buf, pos, m, session, session.shape[0]):
                return False
        elif field == _TRAINEE_N:
            if m != 0 and not _same_bytes(buf, pos, m, trainee, trainee_len):
                return False
        else:  # the Pose
            p, p_end = pos, pos + m
            inner = 0
            for i in range(7):
                pose[i] = 0.0
            while p < p_end:
                f, w, p, inner = _next_field(buf, p, p_end, _MAX_POSE_N, inner)
                if p < 0 or w != 2:
                    return False
                k, p = _length(buf, p, p_end)
                if p < 0:
                    return False
                if not _decode_doubles(buf, p, p + k, 3 if f == _POSITION_N else 4, pose, 0 if f == _POSITION_N else 3, bits, as_float):
                    return False
                p += k
        pos += m
    return pos == end and (seen >> _POSE_N) & 1 == 1


@njit(cache=True)
def _status_of(age, stale_ticks, release_ticks):  # noqa: ANN001, ANN202
    if age > release_ticks:
        return _RELEASED
    if age > stale_ticks:
        return _STALE
    return _ACTIVE


@njit(cache=True)
def run_handle_poses(
    apply_tick, slot_of, receive_ns, payload, offsets, i0, tick0, session, trainee_names, trainee_lens,
    params, slots, kick, state_slot, stretches, st_packed, wrench_rows, state_rows, s_status, s_seq,
):  # noqa: ANN001, ANN201
    """Take the inputs from ``i0`` at the core's tick ``tick0`` (see the module docstring).

    ``params``: one :data:`cocarry.server.layout.INPUT_PARAMS`; ``slots``: each trainee's
    :data:`~cocarry.server.layout.SLOT`, updated in place (``grip`` only read: a grasp is made only in
    Python, at a re-anchoring); ``state_slot`` (1 element) too.
    Out: ``stretches`` (:data:`~cocarry.server.layout.STRETCH`) with their commands ``st_packed``
    (:data:`~cocarry.server.layout.COMMANDS` rows); ``wrench_rows`` (:data:`~cocarry.server.layout.WRENCH_ROW`);
    ``state_rows`` (:data:`~cocarry.server.layout.STATE_ROW`) with each trainee's status and last
    sequence number at it (``s_status``, ``s_seq``, (rows, N)).
    Returns (inputs taken up to, tick reached, stretches, WrenchOut rows, SessionState rows, why
    stopped). A stretch's ticks are its rows in the traces, in order; a WrenchOut row's ``trace_row``
    is the trace row of its tick; a SessionState shows the end state of its ``stretch``.
    """
    n = slots.shape[0]
    m_inputs = apply_tick.shape[0]
    p = params[0]
    dt, max_jump, max_speed, max_rate, burst, refill = p.dt, p.max_jump_m, p.max_extrapolation_speed, p.max_extrapolation_rate, p.burst, p.refill_per_s
    max_h, state_rate, q_tol, max_pos = p.max_extrapolation_s, p.state_rate_hz, p.quaternion_tolerance, p.max_position_m
    # a turn within a hair of the limit is left to Python: whatever a libm's last bit, this path
    # never accepts a pose SessionCore._submit_handle refuses with ERROR_ROTATION_JUMP
    max_turn = p.max_rotation_jump_rad - _TURN_MARGIN
    stale_ticks, release_ticks, promptly = p.stale_ticks, p.release_ticks, p.answer_promptly
    kick_until, max_bytes, max_ticks = p.kick_until, p.max_message_bytes, p.max_ticks
    grip = np.empty((n, 4, 4))
    raw_T = np.empty((n, 4, 4))
    velocity = np.empty((n, 3))
    omega = np.empty((n, 3))
    for s in range(n):  # (the commands' arrays, kept current for pack_commands_into)
        sl = slots[s]
        grip[s] = sl.grip
        raw_T[s] = sl.raw_T
        velocity[s] = sl.velocity
        omega[s] = sl.omega
    ints = np.zeros(4, dtype=np.int64)
    pose = np.zeros(7)
    bits = np.zeros(1, dtype=np.uint64)
    as_float = bits.view(np.float64)
    active = np.zeros(n, dtype=np.bool_)
    since = np.zeros(n, dtype=np.int64)
    cap_st, cap_w, cap_s = stretches.shape[0], wrench_rows.shape[0], state_rows.shape[0]
    n_st = 0
    n_w = 0
    n_s = 0
    t = tick0
    i = i0
    start = t  # the open stretch's first tick
    changed = True
    stop = STOP_END
    while True:
        # the inputs applied before tick t is stepped
        while i < m_inputs and apply_tick[i] == t:
            s = slot_of[i]
            if s < 0:
                stop = STOP_INPUT
                break
            sl = slots[s]
            if not sl.has_raw or sl.needs_anchor:
                stop = STOP_INPUT
                break
            r = receive_ns[i]
            if r < sl.last_appended_ns:  # a clock stepped back: the one-second window is Python's to cut
                stop = STOP_INPUT
                break
            if r > 0 and sl.bucket_time_ns > 0:
                elapsed = max(0, r - sl.bucket_time_ns) * 1e-9
            else:
                elapsed = (t - sl.bucket_tick) * dt
            new_tokens = min(burst, sl.tokens + elapsed * refill)
            if new_tokens < 1.0:
                stop = STOP_INPUT
                break
            a, b = offsets[i], offsets[i + 1]
            if b - a == 0 or b - a > max_bytes:
                stop = STOP_INPUT
                break
            if not decode_handle_pose(payload, a, b, session, trainee_names[s], trainee_lens[s], ints, pose, bits, as_float):
                stop = STOP_INPUT
                break
            if ints[F_SCHEMA] != 1 or ints[F_TRACKING] != 1:
                stop = STOP_INPUT
                break
            px, py, pz, qw, qx, qy, qz = pose[0], pose[1], pose[2], pose[3], pose[4], pose[5], pose[6]
            if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz) and math.isfinite(qw)
                    and math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)):  # fmt: skip
                stop = STOP_INPUT
                break
            norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            if abs(norm - 1.0) > q_tol or math.sqrt(px * px + py * py + pz * pz) > max_pos:
                stop = STOP_INPUT
                break
            seq = np.uint64(ints[F_SEQ])
            if sl.has_seq and seq <= sl.last_seq:
                stop = STOP_INPUT
                break
            dx, dy, dz = px - raw_T[s, 0, 3], py - raw_T[s, 1, 3], pz - raw_T[s, 2, 3]
            if math.sqrt(dx * dx + dy * dy + dz * dz) > max_jump:
                stop = STOP_INPUT
                break
            w, x, y, z = qw / norm, qx / norm, qy / norm, qz / norm
            # spatial.RotationVectorBetween(raw_quat, (w, x, y, z)): the rotation checked, then the rate
            wa, xa, ya, za = sl.raw_quat[0], sl.raw_quat[1], sl.raw_quat[2], sl.raw_quat[3]
            rw = wa * w + xa * x + ya * y + za * z
            rx = wa * x - xa * w - ya * z + za * y
            ry = wa * y + xa * z - ya * w - za * x
            rz = wa * z - xa * y + ya * x - za * w
            if rw < 0.0:
                rw, rx, ry, rz = -rw, -rx, -ry, -rz
            sn = math.sqrt(rx * rx + ry * ry + rz * rz)
            if sn == 0.0:
                wx, wy, wz = 0.0, 0.0, 0.0
            else:
                kk = 2.0 * math.atan2(sn, rw) / sn
                wx, wy, wz = kk * rx, kk * ry, kk * rz
            if not math.sqrt(wx * wx + wy * wy + wz * wz) <= max_turn:  # (ERROR_ROTATION_JUMP, or nearly)
                stop = STOP_INPUT
                break
            # accepted: what _take_token, _mark_accepted, _submit_handle and _mark_fresh do
            sl.tokens = new_tokens - 1.0
            sl.bucket_tick = t
            if r > sl.bucket_time_ns:
                sl.bucket_time_ns = r
            sl.last_appended_ns = r
            client = ints[F_CLIENT]
            sl.last_seq = seq
            sl.has_seq = True
            sl.accepted += 1
            sl.last_client_time_ns = client
            sl.last_receive_time_ns = r
            sample_time = client * 1e-9 if client > 0 else t * dt
            dt_s = sample_time - sl.raw_time
            if client <= 0 or not (1e-4 <= dt_s <= 0.25):
                dt_s = (t - (sl.last_input_tick if sl.has_input_tick else 0)) * dt
            if 1e-4 <= dt_s <= 0.25:
                v0, v1, v2 = dx / dt_s, dy / dt_s, dz / dt_s
                w0, w1, w2 = wx / dt_s, wy / dt_s, wz / dt_s
                speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
                rate = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                if speed > max_speed:
                    scale = max_speed / speed
                    v0, v1, v2 = v0 * scale, v1 * scale, v2 * scale
                if rate > max_rate:
                    scale = max_rate / rate
                    w0, w1, w2 = w0 * scale, w1 * scale, w2 * scale
                velocity[s, 0], velocity[s, 1], velocity[s, 2] = v0, v1, v2
                omega[s, 0], omega[s, 1], omega[s, 2] = w0, w1, w2
            else:
                for c in range(3):
                    velocity[s, c] = 0.0
                    omega[s, c] = 0.0
            # frames.pose_to_matrix_quaternion_unchecked
            R = raw_T[s]
            R[0, 0], R[0, 1], R[0, 2], R[0, 3] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), px
            R[1, 0], R[1, 1], R[1, 2], R[1, 3] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), py
            R[2, 0], R[2, 1], R[2, 2], R[2, 3] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), pz
            R[3, 0], R[3, 1], R[3, 2], R[3, 3] = 0.0, 0.0, 0.0, 1.0
            sl.raw_quat[0], sl.raw_quat[1], sl.raw_quat[2], sl.raw_quat[3] = w, x, y, z
            sl.raw_time = sample_time
            sl.last_input_tick = t
            sl.has_input_tick = True
            sl.status = _ACTIVE
            sl.answer_pending = True
            changed = True
            i += 1
        if stop != STOP_END:
            break
        if i == m_inputs:
            break
        if t - tick0 >= max_ticks or n_w + n > cap_w or n_s >= cap_s or n_st + 2 > cap_st:
            stop = STOP_FULL  # (before the status update: the core at tick t is where Python's advance would leave it)
            break
        # SessionCore._update_status before tick t is stepped
        for s in range(n):
            sl = slots[s]
            if sl.has_input_tick:
                now = _status_of(t - sl.last_input_tick, stale_ticks, release_ticks)
                if now != sl.status:
                    if now == _RELEASED:  # let go: the next pose re-anchors; a restarted client may number from scratch
                        sl.needs_anchor = True
                        sl.has_seq = False
                    sl.status = now
                    changed = True
        if changed:
            if t > start:  # close the open stretch
                stretches[n_st].tick, stretches[n_st].ticks = start, t - start
                n_st += 1
                start = t
            for s in range(n):
                sl = slots[s]
                active[s] = (sl.status == _ACTIVE or sl.status == _STALE) and sl.has_raw
                since[s] = sl.last_input_tick
            pack_commands_into(st_packed[n_st], active, grip, raw_T, velocity, omega, since, max_h, kick, kick_until)
            changed = False
        t += 1  # tick t − 1 stepped: its outputs
        for s in range(n):
            sl = slots[s]
            if t % sl.wrench_every_ticks == 0 or (promptly and sl.answer_pending):
                sl.answer_pending = False
                w = wrench_rows[n_w]
                w.slot, w.tick, w.trace_row = s, t, t - tick0 - 1
                w.seq = sl.last_seq if sl.has_seq else np.uint64(0)
                w.client_time_ns, w.status = sl.last_client_time_ns, sl.status
                n_w += 1
        slot_no = math.floor(t * dt * state_rate + 1e-9)  # SessionCore._state_slot_at
        if slot_no > state_slot[0]:
            state_slot[0] = slot_no
            stretches[n_st].tick, stretches[n_st].ticks = start, t - start  # a SessionState shows this piece's end
            st_packed[n_st + 1, :] = st_packed[n_st, :]
            state_rows[n_s].tick, state_rows[n_s].stretch = t, n_st
            for s in range(n):
                sl = slots[s]
                s_status[n_s, s] = sl.status
                s_seq[n_s, s] = sl.last_seq if sl.has_seq else np.uint64(0)
            n_s += 1
            n_st += 1
            start = t
    if t > start:
        stretches[n_st].tick, stretches[n_st].ticks = start, t - start
        n_st += 1
    for s in range(n):  # the poses taken
        sl = slots[s]
        sl.raw_T[:, :] = raw_T[s]
        sl.velocity[:] = velocity[s]
        sl.omega[:] = omega[s]
    return i, t, n_st, n_w, n_s, stop


def drop_stale_caches() -> bool:
    """Drop :func:`run_handle_poses`' cached machine code if :mod:`cocarry.server.kernels` changed since
    (it compiles ``kernels.pack_commands_into`` into itself; numba checks only this file). ``wire_match.warm_up`` calls it."""
    try:
        return drop_stale_cache(Path(run_handle_poses._cache._cache_path), Path(kernels.__file__),
                                "compiled_inputs.*.nb[ic]", "compiled_inputs.kernels-sha256")  # fmt: skip
    except (AttributeError, OSError):  # another numba, or no writable cache folder
        return False
