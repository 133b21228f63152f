"""Grade a recording: metrics per trainee and per team, checked against a rubric.

Inputs are the recorded outputs (what the trainees experienced):

* SessionState (60 Hz): payload pose and twist, team and internal wrench,
  each trainee's wrench / saturation / status and its coupling's energy observer;
* WrenchOut per trainee (250 Hz): the finer wrench and saturation series
  (used for per-trainee wrench metrics when present, else the states').

Team metrics (payload, "the move" = straight line from its first recorded
position to the target): time to target, final position / orientation error,
rise time (10-90 %), overshoot, settling time, residual speed on arrival,
steady-state noise; team and internal (squeeze) force, and the internal share.
Trainee metrics: peak / mean / RMS force and torque, time saturated (any,
force, torque), load share, force noise in the steady state, time per status;
the coupling's energy (the last SessionState's: put into / taken out of the
payload, done by the hand, since the session's start or its last reset), its
lowest balance rate and the time it was flagged as generating energy.

The target position comes from (first found): ``--target``, the rubric's
``[target] position``, the scenario's ``[task]`` table as the server recorded
it (``target = { position = [x, y, z] }``, station frame, m), the session
config (``task.target`` / ``payload.target``, a position or a table with
``position``). The report says which (``target``) and which rubric.

The rubric (TOML, see rubrics/default.toml) lists criteria
``{metric = "team.time_to_target_s", max = 30, weight = 2}``; ``metric`` is a
dotted path into the report's ``team`` / ``trainees.<name>`` /
``trainees.*`` (every trainee must pass). Score = weighted share of the
measured criteria met, in percent; ``passed`` = score >= ``pass_score``. A
criterion that cannot be measured on this recording (no target, no states ...)
is reported "not measured" with the reason and left out of the score; one whose
metric is missing because the team did not do it (the payload never arrived)
fails (see :func:`apply_rubric`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..protocol import cocarry_pb2 as pb
from . import metrics as m
from .reader import Recording, condition
from .recorder import OUTPUT_PREFIX

FORCE_BITS = pb.SATURATION_FORCE_X | pb.SATURATION_FORCE_Y | pb.SATURATION_FORCE_Z
TORQUE_BITS = pb.SATURATION_TORQUE_X | pb.SATURATION_TORQUE_Y | pb.SATURATION_TORQUE_Z
STATUS_NAMES = {
    pb.TRAINEE_STATUS_WAITING: "waiting",
    pb.TRAINEE_STATUS_ACTIVE: "active",
    pb.TRAINEE_STATUS_STALE: "stale",
    pb.TRAINEE_STATUS_RELEASED: "released",
}
DEFAULT_RUBRIC = "default.toml"


# ------------------------------------------------------------------ series
def _v3(v: pb.Vec3) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _w6(w: pb.Wrench) -> tuple[float, ...]:
    return (w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z)


@dataclass
class TraineeSeries:
    t: np.ndarray  # s (sim time)
    wrench: np.ndarray  # (T, 6) [f, tau] at / in the proxy frame
    saturation: np.ndarray  # (T,) SaturationBit masks
    status: np.ndarray  # (T,) TraineeStatus
    source: str  # "WrenchOut" or "SessionState"
    # the coupling's energy observer, from the SessionStates (their own times: the wrench's may be WrenchOut's)
    energy_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    energy: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # (S, 5) ENERGY_COLUMNS
    generating: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (S,) generating_energy


ENERGY_COLUMNS = ("energy_to_payload_j", "energy_from_payload_j", "energy_from_hand_j", "energy_stored_j", "energy_balance_rate_w")
"""The TraineeState fields of :attr:`TraineeSeries.energy`, in column order."""


@dataclass
class Series:
    """Time series of one recording, as numpy arrays."""

    t: np.ndarray
    position: np.ndarray  # (T, 3)
    quaternion: np.ndarray  # (T, 4) w x y z
    twist: np.ndarray  # (T, 6) body twist [v, w]
    team: np.ndarray  # (T, 6)
    internal: np.ndarray  # (T, 6)
    trainees: dict[str, TraineeSeries] = field(default_factory=dict)


def load_series(recording: Recording, progress: Callable[[int], None] | None = None) -> Series:
    """Extract the grading series from a recording's outputs (one pass)."""
    st_rows: list[tuple] = []
    per_state: dict[str, list[tuple]] = {}
    per_wrench: dict[str, list[tuple]] = {}
    order: list[str] = []
    parse_wrench_out = pb.WrenchOut.FromString
    for msg in recording.messages(prefixes=[OUTPUT_PREFIX], progress=progress):
        if msg.schema == "cocarry.v1.SessionState":
            st = pb.SessionState()
            st.ParseFromString(msg.data)
            q = st.payload_pose.orientation
            st_rows.append(
                (st.sim_time, *_v3(st.payload_pose.position), q.w, q.x, q.y, q.z,
                 *_v3(st.payload_twist.linear), *_v3(st.payload_twist.angular),
                 *_w6(st.team_wrench), *_w6(st.internal_wrench))
            )  # fmt: skip
            for tr in st.trainees:
                if tr.trainee not in per_state:
                    per_state[tr.trainee] = []
                    order.append(tr.trainee)
                per_state[tr.trainee].append(
                    (st.sim_time, *_w6(tr.wrench), tr.saturation, tr.status, tr.energy_to_payload_j, tr.energy_from_payload_j,
                     tr.energy_from_hand_j, tr.energy_stored_j, tr.energy_balance_rate_w, tr.generating_energy)
                )  # fmt: skip
        elif msg.schema == "cocarry.v1.WrenchOut":  # (~700 a simulated second: attributes read once each)
            w = parse_wrench_out(msg.data)
            rows = per_wrench.get(w.trainee)
            if rows is None:
                if w.trainee not in per_state:
                    order.append(w.trainee)
                rows = per_wrench[w.trainee] = []
            f, tau = w.wrench.force, w.wrench.torque
            rows.append((w.sim_time, f.x, f.y, f.z, tau.x, tau.y, tau.z, w.saturation, w.status))
    a = np.array(st_rows, dtype=float).reshape(-1, 26)
    if len(a):
        a = a[np.argsort(a[:, 0], kind="stable")]
    series = Series(
        t=a[:, 0], position=a[:, 1:4], quaternion=a[:, 4:8], twist=a[:, 8:14], team=a[:, 14:20], internal=a[:, 20:26]
    )
    for name in order:
        e = np.array(per_state.get(name, []), dtype=float).reshape(-1, 15)
        e = e[np.argsort(e[:, 0], kind="stable")]
        if per_wrench.get(name):
            b, source = np.array(per_wrench[name], dtype=float).reshape(-1, 9), "WrenchOut"
            b = b[np.argsort(b[:, 0], kind="stable")]
        else:
            b, source = e[:, :9], "SessionState"
        series.trainees[name] = TraineeSeries(
            t=b[:, 0], wrench=b[:, 1:7], saturation=b[:, 7].astype(np.int64), status=b[:, 8].astype(np.int64), source=source,
            energy_t=e[:, 0], energy=e[:, 9:14], generating=e[:, 14] != 0.0,
        )  # fmt: skip
    return series


def sample_durations(t: np.ndarray) -> np.ndarray:
    """Duration each sample stands for (until the next one; the last gets the median)."""
    if len(t) == 0:
        return np.zeros(0)
    if len(t) == 1:
        return np.zeros(1)
    d = np.diff(t)
    return np.append(d, np.median(d))


# ------------------------------------------------------------------ rubric
def load_rubric(path: str | Path | None = None) -> dict[str, Any]:
    """A rubric from TOML (``None``: the packaged default)."""
    if path is None:
        # next to this module (packaged as data: pyproject package-data "rubrics/*.toml")
        text = (Path(__file__).parent / "rubrics" / DEFAULT_RUBRIC).read_text()
        where = f"rubrics/{DEFAULT_RUBRIC}"
    else:
        text = Path(path).read_text()
        where = str(path)
    try:
        rubric = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"rubric {where}: not valid TOML: {exc}") from exc
    for i, c in enumerate(rubric.get("criteria", [])):
        if "metric" not in c or not any(k in c for k in ("max", "min", "equals")):
            raise ValueError(f"rubric {where}: criteria[{i}] needs 'metric' and one of max/min/equals, got {c}")
        unknown = set(c) - {"metric", "max", "min", "equals", "tolerance", "weight", "description"}
        if unknown:
            raise ValueError(f"rubric {where}: criteria[{i}] has unknown keys {sorted(unknown)}")
    rubric.setdefault("name", Path(where).stem)
    rubric["source"] = "the packaged default (recordings/rubrics/default.toml)" if path is None else str(path)
    return rubric


def _position_from(value: Any) -> list[float] | None:
    if isinstance(value, dict):
        value = value.get("position")
    if isinstance(value, (list, tuple)) and len(value) == 3:
        try:
            out = [float(v) for v in value]
        except (TypeError, ValueError):
            return None
        return out if all(math.isfinite(v) for v in out) else None
    return None


def target_from_config(config_toml: str) -> list[float] | None:
    """The payload's final-approach target position from a session config, if it names one."""
    try:
        data = tomllib.loads(config_toml)
    except tomllib.TOMLDecodeError:
        return None
    for table, key in (("task", "target"), ("payload", "target"), ("scenario", "target")):
        found = _position_from(data.get(table, {}).get(key)) if isinstance(data.get(table), dict) else None
        if found is not None:
            return found
    return _position_from(data.get("target"))


TARGET_SOURCES = {
    "cli": "--target on the command line",
    "rubric": "the rubric's [target] position",
    "task": "the scenario's [task] target, recorded with the session",
    "config": "the session config's task.target",
}


def task_of(recording: Recording) -> dict[str, Any]:
    """The scenario's ``[task]`` table as the server recorded it (``cocarry.user`` metadata ``task``, JSON),
    or {} (a recording of a scenario without one, or from before tasks were recorded)."""
    import json

    text = recording.user_metadata.get("task", "")
    if not text:
        return {}
    try:
        task = json.loads(text)
    except ValueError:
        return {}
    return task if isinstance(task, dict) else {}


def _orientation_target(rubric_target: dict[str, Any]) -> np.ndarray | None:
    if "orientation_wxyz" in rubric_target:
        q = np.asarray(rubric_target["orientation_wxyz"], dtype=float)
        return q / np.linalg.norm(q)
    return None


# ----------------------------------------------------------------- metrics
def team_metrics(s: Series, target: Sequence[float] | None, tgt: dict[str, Any]) -> dict[str, Any]:
    """Payload / team metrics (see module docstring)."""
    tol = float(tgt.get("tolerance_m", 0.05))
    hold = float(tgt.get("hold_s", 0.5))
    band = float(tgt.get("settle_band", 0.05))
    out: dict[str, Any] = {"samples": int(len(s.t)), "tolerance_m": tol, "hold_s": hold}
    # a metric without a value: {"name": [status, reason]}, status "not measured" (the recording cannot
    # tell: no target, no states ...) or "failed" (it tells: the payload never arrived)
    missing: dict[str, list[str]] = {}
    out["missing"] = missing
    if len(s.t) == 0:
        out["note"] = "no SessionState in the recording"
        for name in TEAM_METRICS:
            missing[name] = ["not measured", "the recording holds no SessionState"]
        return out
    t0 = float(s.t[0])
    out["duration_s"] = float(s.t[-1] - t0)
    out["start_position_m"] = s.position[0].tolist()
    out["final_position_m"] = s.position[-1].tolist()
    out["path_length_m"] = float(np.sum(np.linalg.norm(np.diff(s.position, axis=0), axis=1)))
    speed = np.linalg.norm(s.twist[:, :3], axis=1)
    out["peak_speed_m_s"] = float(speed.max())
    arrival_abs = math.nan
    progress: np.ndarray | None = None  # metres along the move, when there is one
    if target is not None:
        target = np.asarray(target, dtype=float)
        move = target - s.position[0]
        dist = float(np.linalg.norm(move))
        out["target_m"] = target.tolist()
        out["move_distance_m"] = dist
        out["time_to_target_s"] = m.time_to_target(s.t, s.position, target, tol=tol, hold=hold)
        arrival_abs = t0 + out["time_to_target_s"] if not math.isnan(out["time_to_target_s"]) else math.nan
        if math.isnan(arrival_abs):
            closest = float(np.min(np.linalg.norm(s.position - target, axis=1)))
            missing["time_to_target_s"] = ["failed", f"the payload never stayed within {tol:g} m of the target for "
                                           f"{hold:g} s (closest {closest:.3g} m)"]  # fmt: skip
            missing["residual_speed_m_s"] = ["failed", "the payload never arrived"]
            missing["residual_angular_speed_rad_s"] = ["failed", "the payload never arrived"]
        out["final_position_error_m"] = m.final_error(s.position, target)
        out["min_position_error_m"] = float(np.min(np.linalg.norm(s.position - target, axis=1)))
        out["residual_speed_m_s"] = m.residual_velocity(s.t, s.twist[:, :3], arrival_abs)
        out["residual_angular_speed_rad_s"] = m.residual_velocity(s.t, s.twist[:, 3:], arrival_abs)
        if dist > 1e-6:
            u = move / dist
            progress = (s.position - s.position[0]) @ u  # metres along the move
            out["rise_time_s"] = m.rise_time(s.t, progress, dist, start=0.0)
            out["overshoot"] = m.overshoot(progress, dist, start=0.0)
            out["settling_time_s"] = m.settling_time(s.t, progress, dist, band=band, start=0.0)
            lateral = s.position - s.position[0] - np.outer(progress, u)
            out["max_lateral_deviation_m"] = float(np.max(np.linalg.norm(lateral, axis=1)))
        else:
            out["note"] = "payload starts at the target: step metrics undefined"
            for name in STEP_METRICS:
                missing[name] = ["not measured", "the payload starts at the target: there is no move to measure"]
    else:
        out["note"] = "no target (pass --target x,y,z, a rubric [target] position, or a scenario [task] target)"
        for name in TARGET_METRICS + STEP_METRICS:
            missing[name] = ["not measured", "no target: pass --target x,y,z, or give the rubric a [target] position "
                             "or the scenario a [task] target"]  # fmt: skip
    if "rise_time_s" in out and math.isnan(out["rise_time_s"]):
        missing["rise_time_s"] = ["failed", "the payload never covered 90 % of the move"]
    if "settling_time_s" in out and math.isnan(out["settling_time_s"]):
        missing["settling_time_s"] = ["failed", "the payload never settled within the band of the target"]
    q_target = _orientation_target(tgt)
    if q_target is not None:
        out["final_orientation_error_rad"] = m.orientation_error(s.quaternion[-1], q_target)
    # steady state: after arrival + hold if the payload arrived, else the last quarter
    steady_from = float(tgt.get("steady_from_s", math.nan))
    if math.isnan(steady_from):
        steady_from = arrival_abs + hold if not math.isnan(arrival_abs) else t0 + 0.75 * out["duration_s"]
    else:
        steady_from += t0
    out["steady_from_s"] = steady_from - t0
    if progress is not None:
        out["position_noise_m"] = m.noise_value(progress, s.t, steady_from)
    f_team, f_int = s.team[:, :3], s.internal[:, :3]
    out["team_force_peak_n"] = m.peak(f_team)
    out["team_force_mean_n"] = m.mean_abs(f_team)
    out["team_torque_peak_nm"] = m.peak(s.team[:, 3:])
    out["internal_force_peak_n"] = m.peak(f_int)
    out["internal_force_mean_n"] = m.mean_abs(f_int)
    out["internal_torque_mean_nm"] = m.mean_abs(s.internal[:, 3:])
    out["internal_force_fraction"] = m.internal_fraction(f_int, f_team)
    if math.isnan(out["internal_force_fraction"]):
        missing["internal_force_fraction"] = ["not measured", "no force on the payload at all"]
    return out


TARGET_METRICS = ("time_to_target_s", "final_position_error_m", "min_position_error_m", "residual_speed_m_s",
                  "residual_angular_speed_rad_s")  # fmt: skip
STEP_METRICS = ("rise_time_s", "overshoot", "settling_time_s", "max_lateral_deviation_m", "position_noise_m")
TEAM_METRICS = (*TARGET_METRICS, *STEP_METRICS, "internal_force_fraction", "team_force_peak_n")


def trainee_metrics(ts: TraineeSeries, steady_from_s: float) -> dict[str, Any]:
    """One trainee's wrench metrics; ``steady_from_s`` is absolute sim time."""
    f, tau = ts.wrench[:, :3], ts.wrench[:, 3:]
    dt = sample_durations(ts.t)
    # saturation counts while the trainee is active (a waiting or stale trainee's limits are not theirs to
    # meet), so every time_*saturated_s is at most time_active_s
    sat = np.where(ts.status == pb.TRAINEE_STATUS_ACTIVE, ts.saturation, 0)
    active_s = float(np.sum(dt[ts.status == pb.TRAINEE_STATUS_ACTIVE]))
    out: dict[str, Any] = {
        "source": ts.source,
        "samples": int(len(ts.t)),
        "force_peak_n": m.peak(f),
        "force_mean_n": m.mean_abs(f),
        "force_rms_n": m.rms(f),
        "torque_peak_nm": m.peak(tau),
        "torque_mean_nm": m.mean_abs(tau),
        "torque_rms_nm": m.rms(tau),
        "time_saturated_s": m.time_saturated(sat, dt),
        "time_force_saturated_s": m.time_saturated(sat & FORCE_BITS, dt),
        "time_torque_saturated_s": m.time_saturated(sat & TORQUE_BITS, dt),
    }
    out["saturated_fraction"] = out["time_saturated_s"] / active_s if active_s > 0 else math.nan
    window = ts.t >= steady_from_s
    out["force_noise_n"] = (
        max(m.noise_value(f[:, k], ts.t, steady_from_s) for k in range(3)) if np.any(window) else math.nan
    )
    for code, name in STATUS_NAMES.items():
        out[f"time_{name}_s"] = float(np.sum(dt[ts.status == code]))
    out.update(energy_metrics(ts))
    missing: dict[str, list[str]] = {}
    if active_s == 0:
        missing["saturated_fraction"] = ["not measured", "the trainee was never active"]
    if len(ts.energy_t) == 0:
        for k in (*ENERGY_COLUMNS[:3], "energy_balance_rate_min_w", "time_generating_energy_s"):
            missing[k] = ["not measured", "no SessionState carries this trainee's energy observer"]
    if not np.any(window):
        missing["force_noise_n"] = ["not measured", "no sample in the steady state"]
    out["missing"] = missing
    return out


def energy_metrics(ts: TraineeSeries) -> dict[str, float]:
    """The coupling's passivity observer: the last SessionState's cumulative energies (J, since the
    session's start or its last reset), the lowest balance rate (W) and the time the coupling was
    flagged as generating energy (the SessionStates' intervals with ``generating_energy``); NaN
    without SessionStates."""
    if len(ts.energy_t) == 0:
        return {**{k: math.nan for k in ENERGY_COLUMNS[:3]}, "energy_balance_rate_min_w": math.nan, "time_generating_energy_s": math.nan}
    last = ts.energy[-1]
    out = {k: float(last[c]) for c, k in enumerate(ENERGY_COLUMNS[:3])}
    out["energy_balance_rate_min_w"] = float(np.min(ts.energy[:, 4]))
    out["time_generating_energy_s"] = float(np.sum(sample_durations(ts.energy_t)[ts.generating]))
    return out


# ------------------------------------------------------------------ rubric
def _lookup(report: dict[str, Any], path: str) -> list[tuple[str, Any]]:
    """Values at a dotted path; ``trainees.*.x`` expands to every trainee."""
    parts = path.split(".")
    nodes: list[tuple[str, Any]] = [("", report)]
    for part in parts:
        nxt: list[tuple[str, Any]] = []
        for where, node in nodes:
            if not isinstance(node, dict):
                continue
            if part == "*":
                nxt.extend((f"{where}.{k}".lstrip("."), v) for k, v in node.items())
            elif part in node:
                nxt.append((f"{where}.{part}".lstrip("."), node[part]))
        nodes = nxt
    return nodes


def _why_missing(report: dict[str, Any], where: str) -> tuple[str, str]:
    """(status, reason) of a metric without a value: the report's own ``missing`` entry beside it,
    else "not measured"."""
    parent, _, leaf = where.rpartition(".")
    found = _lookup(report, parent) if parent else [("", report)]
    node = found[0][1] if found else None
    entry = node.get("missing", {}).get(leaf) if isinstance(node, dict) and isinstance(node.get("missing"), dict) else None
    if entry:
        return str(entry[0]), str(entry[1])
    if _lookup(report, where):
        return "not measured", "the recording does not give this metric"
    return "not measured", "no such metric in this report (no trainee of that name, or a misspelt metric?)"


def apply_rubric(report: dict[str, Any], rubric: dict[str, Any]) -> dict[str, Any]:
    """Pass/fail per criterion (one per trainee for ``trainees.*``) and the score.

    Each criterion's ``status`` is "passed", "failed" or "not measured" (with its ``reason``). A
    criterion that could not be measured (no target for a target metric, no states ...) is left out
    of the score, and said so; one whose metric is missing because the team did not do it (the
    payload never arrived) fails. ``score`` = weighted share of the measured criteria met, in percent
    (None when none could be measured, which does not pass).
    """
    results: list[dict[str, Any]] = []
    for c in rubric.get("criteria", []):
        weight = float(c.get("weight", 1.0))
        found = _lookup(report, c["metric"])
        if not found:
            found = [(c["metric"], None)]
        for where, value in found:
            bounds = {k: c[k] for k in ("max", "min", "equals", "tolerance") if k in c}
            entry = {"metric": where, "value": value, "weight": weight / len(found), **bounds}
            if "description" in c:
                entry["description"] = c["description"]
            if value is None or (isinstance(value, float) and math.isnan(value)):
                status, reason = _why_missing(report, where)
                entry.update(status=status, passed=False if status == "failed" else None, reason=reason)
            else:
                passed, reason = _check(c, value)
                entry.update(status="passed" if passed else "failed", passed=passed, reason=reason)
            results.append(entry)
    measured = [r for r in results if r["status"] != "not measured"]
    total = sum(r["weight"] for r in measured)
    got = sum(r["weight"] for r in measured if r["passed"])
    score = 100.0 * got / total if total > 0 else None
    pass_score = float(rubric.get("pass_score", 100.0))
    return {
        "name": rubric.get("name", "rubric"),
        "source": rubric.get("source", ""),
        "criteria": results,
        "measured": len(measured),
        "not_measured": len(results) - len(measured),
        "score": score,
        "pass_score": pass_score,
        "passed": score is not None and score >= pass_score - 1e-9,
    }


def _check(c: dict[str, Any], value: Any) -> tuple[bool, str]:
    if not isinstance(value, (int, float)):
        return False, f"not a number: {value!r}"
    v = float(value)
    if "equals" in c:
        tol = float(c.get("tolerance", 0.0))
        ok = abs(v - float(c["equals"])) <= tol
        return ok, f"|{v:.4g} - {c['equals']}| {'<=' if ok else '>'} {tol}"
    if "max" in c and v > float(c["max"]):
        return False, f"{v:.4g} > max {c['max']}"
    if "min" in c and v < float(c["min"]):
        return False, f"{v:.4g} < min {c['min']}"
    bounds = " and ".join(f"{k} {c[k]}" for k in ("min", "max") if k in c)
    return True, f"{v:.4g} within {bounds}"


# ------------------------------------------------------------------- grade
class NotARecording(ValueError):
    """The file given is no cocarry recording (not MCAP, or without the session's metadata)."""


def grade(
    path: str | Path,
    rubric: dict[str, Any] | None = None,
    target: Sequence[float] | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """The full report (JSON-safe) of one recording."""
    return grade_with_series(path, rubric, target, progress)[0]


def grade_with_series(
    path: str | Path,
    rubric: dict[str, Any] | None = None,
    target: Sequence[float] | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, Any], Series]:
    """:func:`grade` plus the series it was computed from (for plots)."""
    rubric = load_rubric() if rubric is None else rubric
    recording = Recording(path)
    try:
        config_toml, session = recording.config_toml, recording.session
    except ValueError as exc:
        cond = condition(recording)
        raise NotARecording(f"{path} is not an MCAP file, so not a cocarry recording" if cond["not_mcap"] else str(exc)) from None
    series = load_series(recording, progress)
    cond = condition(recording)
    tgt = dict(rubric.get("target", {}))
    source = "cli"
    if target is None:
        target = _position_from(tgt.get("position"))
        source = "rubric"
    task = task_of(recording)
    if target is None:
        target = _position_from(task.get("target"))
        source = "task"
    if target is None:
        target = target_from_config(config_toml)
        source = "config"
    if target is None:
        source = None
    team = team_metrics(series, target, tgt)
    steady_abs = (float(series.t[0]) if len(series.t) else 0.0) + float(team.get("steady_from_s", 0.0))
    trainees = {name: trainee_metrics(ts, steady_abs) for name, ts in series.trainees.items()}
    shares = m.load_share([ts.wrench[:, :3] * sample_durations(ts.t)[:, None] for ts in series.trainees.values()])
    for (name, tm), share in zip(trainees.items(), shares, strict=True):
        tm["load_share"] = float(share)
    report: dict[str, Any] = {
        "file": str(path),
        "session": session,
        "target_source": source,
        "target": {"position_m": None if target is None else [float(v) for v in target], "source": source,
                   "described_as": TARGET_SOURCES.get(source, "none: the target metrics are not measured")},
        "task": task,
        "team": team,
        "trainees": trainees,
        "recording": {k: cond[k] for k in ("complete", "incomplete_parts", "damaged", "damage", "summary")},
        "issues": cond["issues"],
    }
    report["rubric"] = apply_rubric(report, rubric)
    return m.json_safe(report), series


def format_table(report: dict[str, Any]) -> str:
    """Human-readable report: team metrics, a trainee x metric table, the rubric."""
    lines = [f"grade of {report['file']} (session {report['session']!r})"]

    def fmt(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, list):
            return "[" + ", ".join(f"{x:.3f}" if isinstance(x, float) else str(x) for x in v) + "]"
        return str(v)

    target = report.get("target", {})
    if target.get("position_m") is not None:
        lines.append(f"target: {fmt(target['position_m'])} m, from {target['described_as']}")
    else:
        lines.append("target: none (pass --target x,y,z, or give the rubric a [target] position or the scenario a [task] "
                     "target): the target metrics are not measured")  # fmt: skip
    team = {k: v for k, v in report["team"].items() if k != "missing"}
    lines.append("team:")
    width = max((len(k) for k in team), default=10)
    for k, v in team.items():
        lines.append(f"  {k:<{width}}  {fmt(v)}")
    names = list(report["trainees"])
    if names:
        keys = [k for k in report["trainees"][names[0]].keys() if k != "missing"]
        kw = max(len(k) for k in keys)
        cw = max(10, *(len(n) for n in names))
        lines.append("trainees:")
        lines.append("  " + " " * kw + "".join(f"  {n:>{cw}}" for n in names))
        for k in keys:
            lines.append(f"  {k:<{kw}}" + "".join(f"  {fmt(report['trainees'][n].get(k)):>{cw}}" for n in names))
    rub = report.get("rubric")
    if rub:
        score = "no criterion could be measured" if rub["score"] is None else f"score {rub['score']:.1f} / 100"
        skipped = f", {rub['not_measured']} not measured (left out of the score)" if rub.get("not_measured") else ""
        lines.append(f"rubric {rub['name']} ({rub.get('source') or 'given'}): {score} (pass at {rub['pass_score']:g}"
                     f"{skipped}): {'PASS' if rub['passed'] else 'FAIL'}")  # fmt: skip
        marks = {"passed": "[x]", "failed": "[ ]", "not measured": "[-]"}
        for c in rub["criteria"]:
            status = c.get("status", "passed" if c["passed"] else "failed")
            note = f" (not measured: {c['reason']})" if status == "not measured" else f": {c['reason']}"
            lines.append(f"  {marks[status]} {c['metric']}{note}")
    summary = report.get("recording", {}).get("summary")
    if summary:
        lines.append(("WARNING: " if report["recording"].get("damaged") else "note: ") + summary)
    for issue in report.get("issues", []):
        lines.append(f"issue: {issue}")
    return "\n".join(lines)


def plot_report(s: Series, report: dict[str, Any], out_dir: str | Path, stem: str) -> list[str]:
    """PNG plots ``<stem>.payload.png`` / ``<stem>.wrench.png`` / ``<stem>.energy.png`` (when the states carry
    the couplings' energy observers) into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    if len(s.t):
        t = s.t - s.t[0]
        fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
        for j, axis in enumerate("xyz"):
            axes[0].plot(t, s.position[:, j], color=f"C{j}", label=axis)
        target = report["team"].get("target_m")
        if target is not None:
            for j in range(3):
                axes[0].axhline(target[j], color=f"C{j}", ls=":", lw=1)
            dist = np.linalg.norm(s.position - np.asarray(target), axis=1)
            axes[1].plot(t, dist, color="k", label="distance to target")
            tol = report["team"].get("tolerance_m")
            if tol is not None:
                axes[1].axhline(tol, color="g", ls=":", lw=1, label=f"tolerance {tol:g} m")
            arrival = report["team"].get("time_to_target_s")
            if arrival is not None:
                axes[1].axvline(arrival, color="g", ls="--", label=f"arrived {arrival:.2f} s")
            axes[1].set_ylabel("m")
        axes[1].plot(t, np.linalg.norm(s.twist[:, :3], axis=1), color="C4", label="speed (m/s)")
        axes[0].set_ylabel("payload position (m)")
        written.append(_save(fig, axes, f"{stem}: payload", out_dir / f"{stem}.payload.png"))
    if s.trainees:
        fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
        t0 = float(s.t[0]) if len(s.t) else min(float(ts.t[0]) for ts in s.trainees.values() if len(ts.t))
        for i, (name, ts) in enumerate(s.trainees.items()):
            tt = ts.t - t0
            axes[0].plot(tt, np.linalg.norm(ts.wrench[:, :3], axis=1), color=f"C{i}", label=f"{name} |f|")
            sat = ts.saturation != 0
            if np.any(sat):
                axes[0].fill_between(tt, 0, 1, where=sat, color=f"C{i}", alpha=0.15,
                                     transform=axes[0].get_xaxis_transform(), label=f"{name} saturated")  # fmt: skip
            axes[1].plot(tt, np.linalg.norm(ts.wrench[:, 3:], axis=1), color=f"C{i}", label=f"{name} |tau|")
        if len(s.t):
            axes[0].plot(s.t - t0, np.linalg.norm(s.team[:, :3], axis=1), color="k", lw=1, label="team |f|")
            axes[0].plot(s.t - t0, np.linalg.norm(s.internal[:, :3], axis=1), color="k", ls="--", lw=1,
                         label="internal |f|")  # fmt: skip
        axes[0].set_ylabel("force (N)")
        axes[1].set_ylabel("torque (N m)")
        written.append(_save(fig, axes, f"{stem}: wrenches", out_dir / f"{stem}.wrench.png"))
    observed = {name: ts for name, ts in s.trainees.items() if len(ts.energy_t) and np.any(ts.energy != 0.0)}
    if observed:
        from ..server.kernels import GENERATION_FLAG_W

        fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
        t0 = float(s.t[0]) if len(s.t) else min(float(ts.energy_t[0]) for ts in observed.values())
        for i, name in enumerate(s.trainees):
            ts = observed.get(name)
            if ts is None:
                continue
            tt = ts.energy_t - t0
            axes[0].plot(tt, ts.energy[:, 0], color=f"C{i}", label=f"{name} into payload")
            axes[0].plot(tt, ts.energy[:, 1], color=f"C{i}", ls="--", label=f"{name} out of payload")
            axes[1].plot(tt, ts.energy[:, 4], color=f"C{i}", label=f"{name} balance rate")
            if np.any(ts.generating):
                axes[1].fill_between(tt, 0, 1, where=ts.generating, color="red", alpha=0.15,
                                     transform=axes[1].get_xaxis_transform(), label=f"{name} generating energy")  # fmt: skip
        axes[1].axhline(-GENERATION_FLAG_W, color="red", ls=":", lw=1, label=f"flag below -{GENERATION_FLAG_W:g} W")
        axes[0].set_ylabel("energy since start (J)")
        axes[1].set_ylabel("balance rate (W)")
        written.append(_save(fig, axes, f"{stem}: coupling energy (passivity)", out_dir / f"{stem}.energy.png"))
    return written


def _save(fig: Any, axes: Any, title: str, path: Path) -> str:
    import matplotlib.pyplot as plt

    axes[-1].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
