"""Viser instructor dashboard (DESIGN.md §4).

The dashboard is a *pure protocol client* of the authoritative server: it
attaches over Zenoh, learns the sessions from the servers' liveliness tokens
(``cocarry/v1/@servers/*/*``) and from the state broadcasts
(``cocarry/v1/*/state``), reads the running config from the ``config``
queryable and the per-trainee figures from the ``status`` queryable, and acts
on the session only by sending ``Command`` messages to the ``control``
queryable. It never touches the physics objects, so it can run in another
process, on another machine, or next to the server in the demo.

Threads, and why (the physics must never wait for the dashboard):

* Zenoh callbacks only store the latest raw bytes per key (latest wins) and
  return; decoding happens elsewhere.
* one *update* thread decodes the newest SessionState and pushes the scene to
  Viser at ``update_hz`` (≤ 60 Hz) and the uPlot charts at ``plot_hz``;
* one *poller* thread queries ``status`` (~2 Hz) and ``config`` (on selection
  and after every acknowledged parameter change);
* one *command* thread sends the Commands queued by GUI callbacks, coalescing
  slider drags per parameter key so a fast drag sends only the latest value.

Example:
    >>> with Dashboard(connect=["tcp/127.0.0.1:7447"], port=8080) as dash:  # doctest: +SKIP
    ...     print(dash.url)
    ...     dash.pause()

Behind a secured router, pass the instructor's client config of ``cocarry
security init`` (its credentials and TLS files):
``Dashboard(zenoh_config="site/clients/instructor.json5")``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import sys
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser
import viser.transforms as vtf
import viser.uplot
import zenoh
from viser._messages import GuiUpdateMessage

from ..clients.sdk import config_endpoints, load_zenoh_config
from ..protocol import cocarry_pb2 as pb
from ..protocol import keys
from ..server.config import default_session_toml, parse_session_toml
from .access import TOKEN_QUERY, AccessPolicy, hooked_viser_server, new_token

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
"""The embedded default: the server's own peer listens here (DESIGN.md §3)."""

SATURATED_RGB = (230, 20, 20)
"""Colour of an arrow while its part of the wrench (force or torque) is saturated."""
GENERATING_CSS = "rgb(230, 20, 20)"
"""A coupling generating energy is flagged in its trainee's panel in the saturation red."""

TRAINEE_PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 220),  # blue
    (20, 170, 60),  # green
    (150, 80, 210),  # purple
    (0, 170, 190),  # teal
    (225, 150, 0),  # amber
    (120, 90, 60),  # brown
)
"""Per-trainee colours; none of them is red, so red always means saturation."""

PAYLOAD_RGB = (200, 200, 205)
TEAM_RGB = (240, 200, 40)
TRAIL_RGB = (250, 150, 40)

FORCE_ARROW_M_AT_LIMIT = 1.0
"""Force arrow length (m) at the session's *smallest* force limit. One scale for
every trainee, so equal forces look equal (antagonism: sensor 1 ≈ -sensor 2) and
the weakest trainee's saturated arrow is exactly this long."""
TORQUE_ARROW_M_AT_LIMIT = 0.8
"""Torque arrow length (m) at the session's smallest torque limit."""
ARROW_MIN_LENGTH_M = 1e-3
SATURATED_THICKENING = 1.5
"""A saturated arrow is also drawn this much thicker, so it reads at a glance."""
FORCE_ARROW_STYLE = {"shaft_radius": 0.045, "head_radius": 0.1, "head_length": 0.16}
TORQUE_ARROW_STYLE = {"shaft_radius": 0.03, "head_radius": 0.075, "head_length": 0.13}
"""Below this an arrow is hidden (a zero-length arrow has no direction)."""

TRAIL_POINTS = 240
TRAIL_MIN_STEP_M = 0.002
TRAIL_BREAK_M = 0.25  # a payload cannot move this far between two displayed states
PLOT_WINDOW_S = 10.0
PLOT_POINTS = 200
HISTORY_CAPACITY = 2400  # samples kept per session (40 s at 60 Hz)

SATURATION_NAMES = ("Fx", "Fy", "Fz", "τx", "τy", "τz")
FORCE_BITS = pb.SATURATION_FORCE_X | pb.SATURATION_FORCE_Y | pb.SATURATION_FORCE_Z
TORQUE_BITS = pb.SATURATION_TORQUE_X | pb.SATURATION_TORQUE_Y | pb.SATURATION_TORQUE_Z

STATUS_NAMES = {
    pb.TRAINEE_STATUS_UNSPECIFIED: "unknown",
    pb.TRAINEE_STATUS_WAITING: "waiting",
    pb.TRAINEE_STATUS_ACTIVE: "active",
    pb.TRAINEE_STATUS_STALE: "stale",
    pb.TRAINEE_STATUS_RELEASED: "released",
}
ROLE_NAMES = {
    pb.ROLE_UNSPECIFIED: "?",
    pb.ROLE_VR_HANDLE: "VR handle",
    pb.ROLE_REAL_ROBOT: "real robot",
    pb.ROLE_INSTRUCTOR: "instructor",
}
NO_SESSION = "(no session yet)"
READ_ONLY_NOTE = (
    "**Read-only view.** You see the session, but its controls answer only the instructor's page "
    "(the URL with `?token=` that `cocarry dashboard` prints)."
)
PLAYBACK_SPEEDS = ("0.25×", "0.5×", "1×", "2×", "4×", "8×")
SEEK_HOLD_S = 1.0
"""After a seek from the time slider, the slider stops following the playback clock this long (no tug-of-war)."""
VIEWER_REFRESH_S = 1.0
"""How often read-only pages get their controls disabled again (a shared update may have enabled one)."""


@dataclass(frozen=True)
class ParameterSpec:
    """A live-tunable config key shown as a slider (SetParameter ``key``)."""

    key: str
    label: str
    minimum: float
    maximum: float
    step: float
    hint: str


GAIN_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("sensor.dt1", "dt1 [s]", 0.002, 0.2, 0.001, "time to close the pose gap: V_t = log6(T_ph)/dt1"),
    ParameterSpec("sensor.dt2", "dt2 [s]", 0.01, 2.0, 0.01, "time to reach V_t; stiffness K = M/(2·dt1·dt2)"),
    ParameterSpec("sensor.t3", "t3 [s]", 0.001, 1.0, 0.001, "output filter time constant"),
    ParameterSpec("sensor.t4", "t4 [s]", 0.0, 1.0, 0.01, "differential link on the end-effector feedback"),
    ParameterSpec(
        "non_inertial.orbit_rate",
        "station spin [rad/s]",
        0.0,
        0.01,
        1e-5,
        "orbit rate of the station frame (acts when non_inertial.model = 'orbital'; ISS ≈ 1.13e-3)",
    ),
)


def saturation_text(mask: int) -> str:
    """Human-readable saturated components of a SaturationBit mask.

    >>> saturation_text(1 | 8), saturation_text(0)
    ('Fx τx', 'none')
    """
    names = [name for bit, name in enumerate(SATURATION_NAMES) if mask & (1 << bit)]
    return " ".join(names) if names else "none"


def energy_text(ts: pb.TraineeState | None) -> str:
    """The coupling's energy line of a trainee panel: work put into / taken out of the payload since
    the session's start, the balance rate, and a red warning while the coupling generates energy.

    >>> energy_text(pb.TraineeState(energy_to_payload_j=12.34, energy_from_payload_j=0.5, energy_balance_rate_w=0.02))
    '**energy** into payload 12.3 J · out of payload 0.5 J · balance +0.020 W'
    >>> "generating energy" in energy_text(pb.TraineeState(energy_balance_rate_w=-0.5, generating_energy=True))
    True
    """
    if ts is None:
        return "**energy** –"
    text = (
        f"**energy** into payload {ts.energy_to_payload_j:.1f} J · out of payload {ts.energy_from_payload_j:.1f} J"
        f" · balance {ts.energy_balance_rate_w:+.3f} W"
    )
    if ts.generating_energy:
        text += f' · <b style="color: {GENERATING_CSS}">⚠ generating energy</b>'
    return text


def arrow_scale_text(info: "SessionInfo") -> str:
    """The scale of the scene's arrows, as the session panel states it.

    >>> info = SessionInfo.from_toml("s", default_session_toml(n_trainees=2))
    >>> arrow_scale_text(info)
    '**arrows** force 1 m ≙ 200 N · torque 1 m ≙ 37.5 N·m (one scale for every trainee)'
    """
    force = min(t.force_limit for t in info.trainees) / FORCE_ARROW_M_AT_LIMIT
    torque = min(t.torque_limit for t in info.trainees) / TORQUE_ARROW_M_AT_LIMIT
    return f"**arrows** force 1 m ≙ {force:.3g} N · torque 1 m ≙ {torque:.3g} N·m (one scale for every trainee)"


def station_text(info: "SessionInfo") -> str:
    """Whether the station spin acts: only with ``non_inertial.model = "orbital"``.

    >>> station_text(SessionInfo.from_toml("s", default_session_toml(n_trainees=2)))
    '*station spin inactive: non-inertial model none (the station frame is inertial)*'
    """
    rate = info.parameters.get("non_inertial.orbit_rate")
    if info.non_inertial_model == "orbital":
        return f"*station spins at {rate:g} rad/s (non-inertial model orbital)*"
    return f"*station spin inactive: non-inertial model {info.non_inertial_model} (the station frame is inertial)*"


def arrow_color(base: tuple[int, int, int], mask: int, bits: int) -> tuple[int, int, int]:
    """``SATURATED_RGB`` if any of ``bits`` is set in ``mask``, else ``base``.

    >>> arrow_color((0, 0, 255), pb.SATURATION_FORCE_Y, FORCE_BITS)
    (230, 20, 20)
    >>> arrow_color((0, 0, 255), pb.SATURATION_FORCE_Y, TORQUE_BITS)
    (0, 0, 255)
    """
    return SATURATED_RGB if mask & bits else base


def lighter(rgb: tuple[int, int, int], amount: float = 0.45) -> tuple[int, int, int]:
    """``rgb`` blended towards white (torque arrows use the lighter trainee colour)."""
    return tuple(int(round(c + (255 - c) * amount)) for c in rgb)  # type: ignore[return-value]


def pose_parts(pose: pb.Pose) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a protobuf Pose; an unset quaternion reads as identity."""
    q = np.array([pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z])
    norm = float(np.linalg.norm(q))
    q = q / norm if norm > 1e-9 and math.isfinite(norm) else np.array([1.0, 0.0, 0.0, 0.0])
    p = np.array([pose.position.x, pose.position.y, pose.position.z])
    return q, p


def wrench_parts(w: pb.Wrench) -> np.ndarray:
    """[f, τ] 6-vector of a protobuf Wrench (linear-then-angular)."""
    return np.array([w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z])


def arrow_points(origin: np.ndarray, direction_world: np.ndarray, metres_per_unit: float) -> np.ndarray:
    """(1, 2, 3) start/end points of an arrow of length |direction|·metres_per_unit."""
    return np.array([[origin, origin + direction_world * metres_per_unit]], dtype=np.float64)


@dataclass(frozen=True)
class TraineeInfo:
    """What the dashboard shows of one configured trainee."""

    index: int
    name: str
    role: str
    force_limit: float
    torque_limit: float
    color: tuple[int, int, int]


@dataclass(frozen=True)
class SessionInfo:
    """A session's running config, as read from its ``config`` queryable."""

    name: str
    config_toml: str = dataclasses.field(repr=False)
    payload_size: tuple[float, float, float]
    trainees: tuple[TraineeInfo, ...]
    parameters: dict[str, float]
    non_inertial_model: str

    @classmethod
    def from_toml(cls, name: str, text: str) -> "SessionInfo":
        """Parse the server's session TOML (physics config + ``[runtime]`` table); ValueError if refused."""
        cfg, _runtime = parse_session_toml(text)
        trainees = tuple(
            TraineeInfo(
                index=i,
                name=t.name,
                role=t.role,
                force_limit=float(t.force_limit),
                torque_limit=float(t.torque_limit),
                color=TRAINEE_PALETTE[i % len(TRAINEE_PALETTE)],
            )
            for i, t in enumerate(cfg.trainees)
        )
        parameters = {}
        for spec in GAIN_PARAMETERS:
            value = _dotted(cfg, spec.key)
            if isinstance(value, (int, float)):
                parameters[spec.key] = float(value)
        for t in trainees:
            parameters[f"trainees.{t.index}.force_limit"] = t.force_limit
            parameters[f"trainees.{t.index}.torque_limit"] = t.torque_limit
        return cls(
            name=name,
            config_toml=text,
            payload_size=tuple(float(s) for s in cfg.payload.size),  # type: ignore[arg-type]
            trainees=trainees,
            parameters=parameters,
            non_inertial_model=str(getattr(cfg.non_inertial, "model", "?")),
        )


def _dotted(obj: object, key: str) -> object:
    for part in key.split("."):
        obj = obj[int(part)] if part.isdigit() else getattr(obj, part, None)  # type: ignore[index]
        if obj is None:
            return None
    return obj


class _History:
    """Ring buffers of one session's plotted signals (written by the update thread only)."""

    def __init__(self, n_trainees: int, capacity: int = HISTORY_CAPACITY) -> None:
        self.capacity = capacity
        self.n = 0
        self.head = 0
        self.time = np.zeros(capacity)
        self.wrench = np.zeros((capacity, n_trainees, 6))
        self.payload = np.zeros((capacity, 6))  # position xyz, rotation vector xyz
        self.team = np.zeros((capacity, 4))  # |f| team, |f| internal, |τ| team, |τ| internal
        self.energy = np.zeros((capacity, n_trainees, 3))  # per trainee: J into, J out of the payload, balance rate W
        self.last_tick = -1
        self.version = 0

    def clear(self) -> None:
        self.n = self.head = 0
        self.last_tick = -1
        self.version += 1

    def append(self, state: pb.SessionState, wrenches: np.ndarray, payload6: np.ndarray, energy: np.ndarray | None = None) -> None:
        if state.tick < self.last_tick:  # the session was reset: start the plots afresh
            self.clear()
        if state.tick == self.last_tick:
            return
        self.last_tick = state.tick
        i = self.head
        self.time[i] = state.sim_time
        self.wrench[i] = wrenches
        self.payload[i] = payload6
        self.energy[i] = 0.0 if energy is None else energy
        team = wrench_parts(state.team_wrench)
        internal = wrench_parts(state.internal_wrench)
        self.team[i] = (
            np.linalg.norm(team[:3]),
            np.linalg.norm(internal[:3]),
            np.linalg.norm(team[3:]),
            np.linalg.norm(internal[3:]),
        )
        self.head = (i + 1) % self.capacity
        self.n = min(self.n + 1, self.capacity)
        self.version += 1

    def window(self, seconds: float, max_points: int) -> np.ndarray | None:
        """Indices (chronological, decimated) of the last ``seconds`` of samples."""
        if self.n < 2:
            return None
        order = (np.arange(self.n) + (self.head - self.n)) % self.capacity
        times = self.time[order]
        keep = order[times >= times[-1] - seconds]
        if len(keep) > max_points:
            keep = keep[np.linspace(0, len(keep) - 1, max_points).astype(int)]
        return keep


class _SessionView:
    """Scene nodes and per-session GUI of the selected session (update thread only)."""

    def __init__(self, server: viser.ViserServer, info: SessionInfo, tabs: dict[str, viser.GuiTabHandle]) -> None:
        self.info = info
        self.server = server
        self.history = _History(len(info.trainees))
        self.trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self.camera_placed = False
        self.plotted_version = -1
        self.plotted_range: tuple[float, float] | None = None  # session times of the charts' last data
        self.status_text_cache: dict[str, str] = {}
        self.limit_sliders: dict[str, viser.GuiSliderHandle] = {}
        scene = server.scene
        root = f"/cocarry/{info.name}"
        self.root = root
        self.nodes: dict[str, object] = {}
        size = info.payload_size
        self.nodes["payload"] = scene.add_box(
            f"{root}/payload", color=PAYLOAD_RGB, dimensions=size, opacity=0.4, cast_shadow=False
        )
        self.nodes["payload_axes"] = scene.add_frame(
            f"{root}/payload/axes", axes_length=0.3 * min(size) + 0.1, axes_radius=0.015
        )
        self.nodes["trail"] = scene.add_line_segments(
            f"{root}/trail", points=np.zeros((1, 2, 3)), colors=TRAIL_RGB, thickness=0.015, visible=False
        )
        self.nodes["team_force"] = scene.add_arrows(
            f"{root}/team_force",
            points=np.zeros((1, 2, 3)),
            colors=TEAM_RGB,
            **FORCE_ARROW_STYLE,
            visible=False,
        )
        for t in info.trainees:
            base = f"{root}/trainees/{t.name}"
            self.nodes[f"{t.name}/proxy"] = scene.add_frame(
                f"{base}/proxy", axes_length=0.2, axes_radius=0.012, origin_color=t.color
            )
            # The trainee's name beside its grip (a child of the proxy frame: it moves with it).
            self.nodes[f"{t.name}/name"] = scene.add_label(
                f"{base}/proxy/name", t.name, position=(0.0, 0.0, 0.18), anchor="bottom-center"
            )
            self.nodes[f"{t.name}/ghost"] = scene.add_box(
                f"{base}/ghost",
                color=t.color,
                dimensions=(0.12, 0.12, 0.22),
                opacity=0.3,
                cast_shadow=False,
                receive_shadow=False,
                visible=False,
            )
            self.nodes[f"{t.name}/end_effector"] = scene.add_icosphere(
                f"{base}/end_effector", radius=0.05, color=lighter(t.color, 0.2), visible=False
            )
            self.nodes[f"{t.name}/force"] = scene.add_arrows(
                f"{base}/force",
                points=np.zeros((1, 2, 3)),
                colors=t.color,
                **FORCE_ARROW_STYLE,
                visible=False,
            )
            self.nodes[f"{t.name}/torque"] = scene.add_arrows(
                f"{base}/torque",
                points=np.zeros((1, 2, 3)),
                colors=lighter(t.color),
                **TORQUE_ARROW_STYLE,
                visible=False,
            )
        # Per-session panels live in the "Trainees" and "Team" tabs.
        self.gui_items: list = []
        self.trainee_md: dict[str, viser.GuiMarkdownHandle] = {}
        self.trainee_plots: dict[str, viser.GuiUplotHandle] = {}
        self.energy_plots: dict[str, viser.GuiUplotHandle] = {}
        with tabs["trainees"]:
            for t in info.trainees:
                folder = server.gui.add_folder(f"{t.name} ({t.role})")
                self.gui_items.append(folder)
                with folder:
                    self.trainee_md[t.name] = server.gui.add_markdown(self._trainee_markdown(t, None, None))
                    self.trainee_plots[t.name] = _wrench_plot(server, f"{t.name}: wrench at its proxy, proxy frame")
                    self.energy_plots[t.name] = _energy_plot(server, f"{t.name}: energy its coupling puts into / takes out of the payload")
            self.limits_folder = server.gui.add_folder("Limits", expand_by_default=False)
            self.gui_items.append(self.limits_folder)
        with tabs["team"]:
            self.team_md = server.gui.add_markdown("*waiting for the first state…*")
            self.team_plot = _team_plot(server)
            self.payload_plot = _payload_plot(server)
            self.gui_items += [self.team_md, self.team_plot, self.payload_plot]

    # ---- state ------------------------------------------------------------------
    def apply_state(self, state: pb.SessionState) -> None:
        """Move every node to the state's poses (call inside ``server.atomic()``)."""
        q_payload, p_payload = pose_parts(state.payload_pose)
        R_payload = vtf.SO3(q_payload)
        nodes = self.nodes
        nodes["payload"].wxyz = q_payload
        nodes["payload"].position = p_payload
        if not self.camera_placed:
            # Place the camera once so the payload and its arrows fill the view.
            distance = 1.5 * float(max(self.info.payload_size)) + 1.5
            direction = np.array([0.25, -1.0, 0.45]) / np.linalg.norm([0.25, -1.0, 0.45])
            self.server.initial_camera.position = tuple(p_payload + direction * distance)
            self.server.initial_camera.look_at = tuple(p_payload)
            self.server.initial_camera.up = (0.0, 0.0, 1.0)
            self.camera_placed = True
        if self.trail and np.linalg.norm(self.trail[-1] - p_payload) > TRAIL_BREAK_M:
            self.trail.clear()  # a reset (or a teleport) starts a new trail instead of a long streak
            nodes["trail"].visible = False
        if not self.trail or np.linalg.norm(self.trail[-1] - p_payload) >= TRAIL_MIN_STEP_M:
            self.trail.append(p_payload.copy())
            if len(self.trail) >= 2:
                pts = np.asarray(self.trail)
                nodes["trail"].points = np.stack([pts[:-1], pts[1:]], axis=1)
                nodes["trail"].visible = True
        by_name = {ts.trainee: ts for ts in state.trainees}
        wrenches = np.zeros((len(self.info.trainees), 6))
        energy = np.zeros((len(self.info.trainees), 3))
        force_scale = FORCE_ARROW_M_AT_LIMIT / min(t.force_limit for t in self.info.trainees)
        torque_scale = TORQUE_ARROW_M_AT_LIMIT / min(t.torque_limit for t in self.info.trainees)
        for t in self.info.trainees:
            ts = by_name.get(t.name)
            if ts is None:
                continue
            q_proxy, p_proxy = pose_parts(ts.proxy)
            nodes[f"{t.name}/proxy"].wxyz = q_proxy
            nodes[f"{t.name}/proxy"].position = p_proxy
            ee_node = nodes[f"{t.name}/end_effector"]
            if ts.HasField("end_effector"):
                ee_node.position = pose_parts(ts.end_effector)[1]
                ee_node.visible = True
            ghost = nodes[f"{t.name}/ghost"]
            if ts.HasField("handle") and ts.status in (pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE):
                q_h, p_h = pose_parts(ts.handle)
                ghost.wxyz = q_h
                ghost.position = p_h
                ghost.visible = True
            else:
                ghost.visible = False
            w = wrench_parts(ts.wrench)
            wrenches[t.index] = w
            energy[t.index] = (ts.energy_to_payload_j, ts.energy_from_payload_j, ts.energy_balance_rate_w)
            R_proxy = vtf.SO3(q_proxy)
            self._set_arrow(
                nodes[f"{t.name}/force"],
                p_proxy,
                R_proxy.apply(w[:3]),
                force_scale,
                arrow_color(t.color, ts.saturation, FORCE_BITS),
                FORCE_ARROW_STYLE["shaft_radius"] * (SATURATED_THICKENING if ts.saturation & FORCE_BITS else 1.0),
            )
            self._set_arrow(
                nodes[f"{t.name}/torque"],
                p_proxy,
                R_proxy.apply(w[3:]),
                torque_scale,
                arrow_color(lighter(t.color), ts.saturation, TORQUE_BITS),
                TORQUE_ARROW_STYLE["shaft_radius"] * (SATURATED_THICKENING if ts.saturation & TORQUE_BITS else 1.0),
            )
        team = wrench_parts(state.team_wrench)
        self._set_arrow(
            nodes["team_force"], p_payload, R_payload.apply(team[:3]), force_scale, TEAM_RGB
        )
        payload6 = np.concatenate([p_payload, R_payload.log()])
        self.history.append(state, wrenches, payload6, energy)

    @staticmethod
    def _set_arrow(
        node, origin: np.ndarray, vector: np.ndarray, metres_per_unit: float, color, shaft_radius: float | None = None
    ) -> None:
        length = float(np.linalg.norm(vector)) * metres_per_unit
        if not math.isfinite(length) or length < ARROW_MIN_LENGTH_M:
            node.visible = False
            return
        node.points = arrow_points(origin, vector, metres_per_unit)
        node.colors = np.asarray(color, dtype=np.uint8)
        if shaft_radius is not None and node.shaft_radius != shaft_radius:
            node.shaft_radius = shaft_radius
            node.head_radius = shaft_radius * 2.3
        node.visible = True

    # ---- text panels --------------------------------------------------------------
    def _trainee_markdown(
        self, t: TraineeInfo, ts: pb.TraineeState | None, report: pb.TraineeStatusReport | None
    ) -> str:
        status = STATUS_NAMES.get(report.status if report else (ts.status if ts else 0), "unknown")
        role = ROLE_NAMES.get(report.role, t.role) if report and report.role else t.role
        rate = f"{report.receive_rate_hz:.1f} Hz" if report else "–"
        latency = f"{report.latency_ms:.1f} ms" if report else "–"
        # (an older server leaves it 0: nothing to say)
        wrench_rate = f" · **wrench rate** {report.wrench_rate_hz:.4g} Hz + answers" if report and report.wrench_rate_hz > 0 else ""
        saturation = saturation_text(ts.saturation) if ts else "–"
        rejected = ", ".join(f"{r.reason} {r.count}" for r in report.rejected) if report and report.rejected else "none"
        accepted = str(report.accepted) if report else "–"
        if ts is not None:
            w = wrench_parts(ts.wrench)
            wrench = f"f = ({w[0]:+.0f}, {w[1]:+.0f}, {w[2]:+.0f}) N, τ = ({w[3]:+.1f}, {w[4]:+.1f}, {w[5]:+.1f}) N·m"
        else:
            wrench = "–"
        return (
            f"**role** {role} · **status** {status}  \n"
            f"**receive rate** {rate} · **latency** {latency}{wrench_rate}  \n"
            f"**saturation** {saturation} (limits ±{t.force_limit:g} N / ±{t.torque_limit:g} N·m)  \n"
            f"**wrench** {wrench}  \n"
            f"{energy_text(ts)}  \n"
            f"**accepted** {accepted} · **rejected** {rejected}"
        )

    def apply_text(self, state: pb.SessionState | None, status: pb.Status | None) -> None:
        """Refresh the markdown panels (only sends what changed)."""
        by_name = {ts.trainee: ts for ts in state.trainees} if state else {}
        reports = {r.trainee: r for r in status.trainees} if status else {}
        for t in self.info.trainees:
            self._set_md(self.trainee_md[t.name], t.name, self._trainee_markdown(t, by_name.get(t.name), reports.get(t.name)))
        if state is not None:
            team = wrench_parts(state.team_wrench)
            internal = wrench_parts(state.internal_wrench)
            text = (
                "**combined (team) wrench** at the payload CoM, payload frame  \n"
                f"f = ({team[0]:+.0f}, {team[1]:+.0f}, {team[2]:+.0f}) N, "
                f"τ = ({team[3]:+.1f}, {team[4]:+.1f}, {team[5]:+.1f}) N·m  \n"
                "**internal (squeeze) wrench**  \n"
                f"f = ({internal[0]:+.0f}, {internal[1]:+.0f}, {internal[2]:+.0f}) N, "
                f"τ = ({internal[3]:+.1f}, {internal[4]:+.1f}, {internal[5]:+.1f}) N·m"
            )
            self._set_md(self.team_md, "__team__", text)

    def _set_md(self, handle: viser.GuiMarkdownHandle, key: str, text: str) -> None:
        if self.status_text_cache.get(key) != text:
            self.status_text_cache[key] = text
            handle.content = text

    # ---- plots ---------------------------------------------------------------------
    def push_plots(self) -> None:
        h = self.history
        if h.version == self.plotted_version:
            return
        idx = h.window(PLOT_WINDOW_S, PLOT_POINTS)
        if idx is None:
            return
        self.plotted_version = h.version
        t = h.time[idx]
        self.plotted_range = (float(t[0]), float(t[-1]))
        for tr in self.info.trainees:
            w = h.wrench[idx, tr.index]
            self.trainee_plots[tr.name].data = (t, *(_plotted(w[:, k], WRENCH_RESOLUTION) for k in range(6)))
            e = h.energy[idx, tr.index]
            self.energy_plots[tr.name].data = (t, *(_plotted(e[:, k], ENERGY_RESOLUTION) for k in range(3)))
        self.team_plot.data = (t, *(_plotted(h.team[idx, k], WRENCH_RESOLUTION) for k in range(4)))
        self.payload_plot.data = (t, *(_plotted(h.payload[idx, k], POSE_RESOLUTION) for k in range(6)))

    def remove(self) -> None:
        names = {handle.name for handle in self.nodes.values()}
        for handle in self.nodes.values():
            # Removing a node removes its children (the payload's axes): remove only the tops.
            if not any(handle.name.startswith(parent + "/") for parent in names):
                handle.remove()
        self.nodes.clear()
        for slider in self.limit_sliders.values():
            slider.remove()
        for item in reversed(self.gui_items):
            item.remove()
        self.gui_items.clear()


AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")  # x y z, the usual axis colours
WRENCH_RESOLUTION = 1e-3  # N, N·m
ENERGY_RESOLUTION = 1e-4  # J, W
POSE_RESOLUTION = 1e-6  # m, rad
"""Plotted values are rounded to these: a signal that is zero up to float noise (a torque of 1e-16 N·m) is drawn
as a flat zero line, not as full-height zigzags on an auto-scaled axis."""


def _plotted(values: np.ndarray, resolution: float) -> np.ndarray:
    """``values`` rounded to ``resolution`` (a copy: the history ring is written on).

    >>> _plotted(np.array([1e-16, -2e-15, 0.12349]), 1e-3).tolist()
    [0.0, 0.0, 0.123]
    """
    out = np.round(values / resolution) * resolution
    out[out == 0.0] = 0.0  # no -0.0 ("-0" ticks)
    return out


def _uplot(
    server: viser.ViserServer,
    title: str,
    left: tuple[str, Sequence[tuple[str, str]]],
    right: tuple[str, Sequence[tuple[str, str]]],
) -> viser.GuiUplotHandle:
    """A time chart with two y scales: ``(unit, [(label, colour), ...])`` left (solid) and right (dashed)."""
    series = [viser.uplot.Series(label="t [s]")]
    for (unit, lines), dash in ((left, None), (right, (4.0, 3.0))):
        for label, color in lines:
            style = viser.uplot.Series(label=f"{label} [{unit}]", stroke=color, width=1.5, scale=unit)
            if dash is not None:
                style["dash"] = dash
            series.append(style)
    return server.gui.add_uplot(
        data=tuple(np.zeros(2) for _ in series),
        series=tuple(series),
        title=title,
        scales={"x": viser.uplot.Scale(time=False, auto=True), left[0]: viser.uplot.Scale(auto=True), right[0]: viser.uplot.Scale(auto=True)},
        axes=(viser.uplot.Axis(label="t [s]"), viser.uplot.Axis(scale=left[0], label=left[0], side=3), viser.uplot.Axis(scale=right[0], label=right[0], side=1)),
        aspect=1.6,
    )


def _wrench_plot(server: viser.ViserServer, title: str) -> viser.GuiUplotHandle:
    return _uplot(
        server,
        title,
        ("N", [(f"F{a}", c) for a, c in zip("xyz", AXIS_COLORS)]),
        ("N·m", [(f"τ{a}", c) for a, c in zip("xyz", AXIS_COLORS)]),
    )


def _energy_plot(server: viser.ViserServer, title: str) -> viser.GuiUplotHandle:
    """The coupling's passivity observer: the work it has done on the payload since the session's start,
    in and out (J), and its energy balance's rate (W; below zero it generates energy)."""
    return _uplot(
        server,
        title,
        ("J", [("into payload", "#e0a800"), ("out of payload", "#1f77b4")]),
        ("W", [("balance rate", "#9467bd")]),
    )


def _team_plot(server: viser.ViserServer) -> viser.GuiUplotHandle:
    return _uplot(
        server,
        "team: combined vs internal (squeeze) wrench",
        ("N", [("|F| team", "#e0a800"), ("|F| internal", "#9467bd")]),
        ("N·m", [("|τ| team", "#e0a800"), ("|τ| internal", "#9467bd")]),
    )


def _payload_plot(server: viser.ViserServer) -> viser.GuiUplotHandle:
    return _uplot(
        server,
        "payload pose (position, rotation vector)",
        ("m", [(a, c) for a, c in zip("xyz", AXIS_COLORS)]),
        ("rad", [(f"r{a}", c) for a, c in zip("xyz", AXIS_COLORS)]),
    )


@dataclass
class CommandRecord:
    """One Command the dashboard sent and what the server answered."""

    label: str
    session: str
    ok: bool
    message: str


@dataclass
class PlaybackControls:
    """The GUI handles of a played-back recording (shown instead of the session's controls)."""

    folder: viser.GuiFolderHandle
    text: viser.GuiMarkdownHandle
    time: viser.GuiSliderHandle
    play: viser.GuiButtonHandle
    pause: viser.GuiButtonHandle
    speed: viser.GuiDropdownHandle


@dataclass
class Controls:
    """The GUI handles that act on the server (exposed for tests and the demo)."""

    session: viser.GuiDropdownHandle
    pause: viser.GuiButtonHandle
    resume: viser.GuiButtonHandle
    reset: viser.GuiButtonHandle
    start_recording: viser.GuiButtonHandle
    stop_recording: viser.GuiButtonHandle
    kick: viser.GuiButtonHandle
    kick_force: viser.GuiVector3Handle
    kick_torque: viser.GuiVector3Handle
    kick_duration: viser.GuiNumberHandle
    parameters: dict[str, viser.GuiSliderHandle] = dataclasses.field(default_factory=dict)


class Dashboard:
    """The instructor dashboard: a Viser server fed by Zenoh, acting through Commands.

    Args:
        connect: Zenoh endpoints to connect to (the server's peer or routers;
            default :data:`DEFAULT_CONNECT`, or the ``zenoh_config`` file's).
        zenoh_config: a Zenoh JSON5 file used as is (mode, credentials, TLS;
            e.g. ``clients/instructor.json5`` of ``cocarry security init``),
            with ``connect``, when given, replacing its connect endpoints.
            Without it the dashboard is a peer listening on loopback only.
        host, port: where the web page is served (loopback by default; port 0
            picks a free one; a busy port moves to the next free one).
        session: session to show first (default: the first one discovered).
        zenoh_session: reuse an open Zenoh session instead of opening one (it
            is then left open on ``stop()``).
        update_hz: scene push rate (capped at 60 Hz so a browser never slows
            the server's host); plot_hz: chart rate; status_hz: status polls.
        access_token: who may act through the page. ``True`` (default): a
            fresh random token per start, carried by :attr:`url`; a string:
            that token (e.g. one a reverse proxy injects); ``False``: no
            token, every page allowed by the Origin check controls. Without
            the token a page is a read-only viewer (:attr:`viewer_url`).
        allowed_origins: origins besides the dashboard's own allowed to open
            its websocket, e.g. ``("https://lab.example.org",)`` behind a
            reverse proxy (docs/dashboard.md). Any other Origin is refused.
    """

    def __init__(
        self,
        connect: Sequence[str] | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        session: str | None = None,
        *,
        zenoh_config: str | Path | None = None,
        zenoh_session: zenoh.Session | None = None,
        update_hz: float = 30.0,
        plot_hz: float = 10.0,
        status_hz: float = 2.0,
        query_timeout_s: float = 1.0,
        label: str = "cocarry instructor",
        access_token: str | bool = True,
        allowed_origins: Sequence[str] = (),
    ) -> None:
        if session is not None:
            keys.check_name(session, "session")
        if not 0 < update_hz <= 60:
            raise ValueError(f"update_hz must be in (0, 60], got {update_hz}")
        if not 0 < plot_hz <= update_hz:
            raise ValueError(f"plot_hz must be in (0, update_hz], got {plot_hz}")
        self._connect_arg = tuple(connect) if connect else None
        self.zenoh_config = None if zenoh_config is None else Path(zenoh_config)
        # read the file now: a missing or invalid one is a ValueError before anything starts
        file_endpoints = tuple(config_endpoints(load_zenoh_config(self.zenoh_config))) if self.zenoh_config else ()
        self.connect = self._connect_arg or file_endpoints or DEFAULT_CONNECT
        """The endpoints the dashboard connects to (given, from the config file, or the default)."""
        self.host = host
        self.requested_port = port
        self.update_hz = float(update_hz)
        self.plot_hz = float(plot_hz)
        self.status_hz = float(status_hz)
        self.query_timeout_s = float(query_timeout_s)
        self.label = label
        if isinstance(access_token, str) and len(access_token) < 8:
            raise ValueError("an access token must have at least 8 characters (or pass access_token=True for a random one)")
        self._access_token_arg = access_token
        self.allowed_origins = tuple(allowed_origins)
        for origin in self.allowed_origins:
            parts = urllib.parse.urlsplit(origin)
            if parts.scheme not in ("http", "https") or not parts.netloc or parts.path not in ("", "/"):
                raise ValueError(f"allowed origin {origin!r} is not scheme://host[:port] (e.g. https://lab.example.org)")
        self.token: str | None = None
        """This start's access token (None when the dashboard runs without one)."""
        self.access: AccessPolicy | None = None
        self._wanted_session = session
        self._external_zenoh = zenoh_session
        self._zenoh: zenoh.Session | None = None
        self._zenoh_handles: list = []
        self.server: viser.ViserServer | None = None
        self.controls: Controls | None = None
        self.playback_controls: PlaybackControls | None = None
        self._live_folders: list = []
        self._station_md: viser.GuiMarkdownHandle | None = None
        self._showing_playback: bool | None = None
        self._seek_sent_at = -math.inf
        self._command_md: viser.GuiMarkdownHandle | None = None
        self._session_md: viser.GuiMarkdownHandle | None = None
        self._tabs: dict[str, viser.GuiTabHandle] = {}

        self._lock = threading.Lock()
        # Latest-wins stores written by Zenoh callbacks (raw bytes, never decoded there).
        self._state_bytes: dict[str, bytes] = {}
        self._state_seq: dict[str, int] = {}
        self._state_seen_at: dict[str, float] = {}
        self._errors: dict[str, deque[bytes]] = {}
        self._server_tokens: dict[str, set[str]] = {}  # session -> server ids
        # Written by the poller thread.
        self._status: dict[str, pb.Status] = {}
        self._playback: dict[str, dict] = {}  # session -> the player's description (a Status attachment)
        self._info: dict[str, SessionInfo] = {}
        self._config_dirty: set[str] = set()
        self._selected: str | None = None
        self._view: _SessionView | None = None
        # Commands: ordered pending dict (coalescing key -> (label, session, command)).
        self._pending: dict[str, tuple[str, str, pb.Command]] = {}
        self._pending_event = threading.Event()
        self._command_ids = itertools.count()
        self.command_log: deque[CommandRecord] = deque(maxlen=100)
        self.counters = {"states": 0, "bad_states": 0, "bad_status": 0, "bad_config": 0, "query_failures": 0, "commands": 0, "frames": 0, "update_errors": 0,
                         "refused_inputs": 0}

        self._refreshing = threading.local()  # marks GUI updates the dashboard makes itself
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._stopped = False

    # ---- lifetime ------------------------------------------------------------------
    def __enter__(self) -> "Dashboard":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> "Dashboard":
        """Open Zenoh, serve the page, start the threads. Returns self."""
        if self._started:
            return self
        if self._stopped:
            raise RuntimeError("a Dashboard runs once; create a new one to start again")
        self._started = True
        try:
            self._zenoh = self._external_zenoh or zenoh.open(self._zenoh_config())
        except zenoh.ZError as exc:
            self._started, self._stopped = False, True
            hint = (f"check the credentials and certificates in {self.zenoh_config}" if self.zenoh_config
                    else "is a server or router there? A secured router needs zenoh_config / --zenoh-config FILE")
            raise RuntimeError(f"cannot connect to {', '.join(self.connect)}: {exc}; {hint}") from exc
        try:
            # Viser prints a banner (and later "Server stopped") on stdout even with
            # verbose=False; stdout belongs to the caller (`cocarry dashboard` prints
            # its URL there, --json commands one JSON object), so send it to stderr.
            with contextlib.redirect_stdout(sys.stderr):
                arg = self._access_token_arg
                self.token = new_token() if arg is True else (arg or None)
                self.access = AccessPolicy(self.token, self.host, lambda: self.server.get_port() if self.server else 0,
                                           self.allowed_origins)
                self.server = hooked_viser_server(self.access, host=self.host, port=self.requested_port, label=self.label,
                                                  verbose=False)
        except BaseException:
            if self._external_zenoh is None:
                self._zenoh.close()
            self._zenoh, self._started, self._stopped = None, False, True
            raise
        self.server.scene.set_up_direction("+z")
        self._guard_inputs()
        self._build_static_gui()
        z = self._zenoh
        self._zenoh_handles = [
            z.declare_subscriber(f"{keys.PREFIX}/*/{keys.STATE}", self._on_state),
            z.declare_subscriber(f"{keys.PREFIX}/*/{keys.ERROR}", self._on_error),
            z.liveliness().declare_subscriber(keys.all_servers(), self._on_server_token, history=True),
        ]
        for name, target in (("update", self._update_loop), ("poller", self._poll_loop), ("commands", self._command_loop)):
            thread = threading.Thread(target=target, name=f"cocarry-dashboard-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self) -> None:
        """Stop the threads, the web server and (if it opened it) the Zenoh session."""
        if not self._started:
            return
        self._started = False
        self._stopped = True
        self._stop.set()
        self._pending_event.set()
        for thread in self._threads:
            thread.join(timeout=5.0)
        self._threads.clear()
        for handle in self._zenoh_handles:
            try:
                handle.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closing
                pass
        self._zenoh_handles.clear()
        if self.server is not None:
            with contextlib.redirect_stdout(sys.stderr):
                self.server.stop()
                time.sleep(0.05)  # let the web thread print its goodbye while stdout is redirected
        if self._zenoh is not None and self._external_zenoh is None:
            self._zenoh.close()
        self._zenoh = None

    def _zenoh_config(self) -> zenoh.Config:
        if self.zenoh_config is not None:
            conf = load_zenoh_config(self.zenoh_config)
            if self._connect_arg:
                conf.insert_json5("connect/endpoints", "[" + ",".join(f'"{ep}"' for ep in self._connect_arg) + "]")
            return conf
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        # Listen on loopback only (a peer's default listener binds every interface).
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("connect/endpoints", "[" + ",".join(f'"{ep}"' for ep in self.connect) + "]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        return conf

    # ---- public read side ----------------------------------------------------------
    @property
    def port(self) -> int:
        """The port actually bound (may differ from the requested one)."""
        assert self.server is not None, "start() the dashboard first"
        return self.server.get_port()

    @property
    def viewer_url(self) -> str:
        """The page without the token: a read-only view (scene, plots; controls disabled)."""
        host = self.host if self.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"http://{host}:{self.port}/"

    @property
    def url(self) -> str:
        """The page with this start's access token: the instructor's URL (controls enabled)."""
        if self.token is None:
            return self.viewer_url
        return f"{self.viewer_url}?{TOKEN_QUERY}={urllib.parse.quote(self.token)}"

    @property
    def sessions(self) -> tuple[str, ...]:
        """Sessions seen: with a live server token, or a state within the last 5 s."""
        now = time.monotonic()
        with self._lock:
            live = {s for s, ids in self._server_tokens.items() if ids}
            live |= {s for s, t in self._state_seen_at.items() if now - t < 5.0}
        return tuple(sorted(live))

    @property
    def selected_session(self) -> str | None:
        return self._selected

    def session_info(self, session: str | None = None) -> SessionInfo | None:
        """The parsed config of ``session`` (default: the selected one), once fetched."""
        with self._lock:
            return self._info.get(session or self._selected or "")

    @property
    def plotted_range(self) -> tuple[float, float] | None:
        """The session times (first, last) of the data last sent to the shown session's charts; None before."""
        view = self._view
        return None if view is None else view.plotted_range

    def latest_state(self, session: str | None = None) -> pb.SessionState | None:
        with self._lock:
            data = self._state_bytes.get(session or self._selected or "")
        if data is None:
            return None
        state = pb.SessionState()
        state.ParseFromString(data)
        return state

    def playback_info(self, session: str | None = None) -> dict | None:
        """The player's description of a played-back session (file, start, end, position, speed, paused),
        or None for a live session."""
        with self._lock:
            return self._playback.get(session or self._selected or "")

    def latest_status(self, session: str | None = None) -> pb.Status | None:
        with self._lock:
            return self._status.get(session or self._selected or "")

    def recent_errors(self, session: str | None = None) -> list[pb.Error]:
        """The last few Error broadcasts of ``session`` (default: the selected one), oldest first."""
        with self._lock:
            raw = list(self._errors.get(session or self._selected or "", ()))
        out = []
        for data in raw:
            error = pb.Error()
            try:
                error.ParseFromString(data)
            except Exception:  # noqa: BLE001 - a corrupt broadcast is skipped, not fatal
                continue
            out.append(error)
        return out

    def trainee_text(self, trainee: str) -> str:
        """The markdown of a trainee's panel as last shown (empty if not shown)."""
        view = self._view
        return "" if view is None else view.status_text_cache.get(trainee, "")

    def node(self, name: str):
        """Scene node handle of the shown session by short name, e.g. "payload", "trainee2/force"."""
        view = self._view
        return None if view is None else view.nodes.get(name)

    def select_session(self, session: str) -> None:
        """Show ``session`` (as the session picker does)."""
        keys.check_name(session, "session")
        self._wanted_session = session
        with self._lock:
            self._selected = session
            self._config_dirty.add(session)

    # ---- commands ------------------------------------------------------------------
    def send_command(self, command: pb.Command, session: str | None = None, timeout_s: float | None = None) -> pb.CommandReply:
        """Send one Command to the session's control queryable and wait for the reply.

        A missing or unreadable reply comes back as ``CommandReply(ok=False)``
        with the reason, never as an exception (the GUI shows it).
        """
        target = session or self._selected
        if not target:
            return pb.CommandReply(schema_version=keys.SCHEMA_VERSION, ok=False, message="no session selected")
        command.schema_version = keys.SCHEMA_VERSION
        command.session = target
        z = self._zenoh
        if z is None:
            return pb.CommandReply(ok=False, message="dashboard not started")
        self.counters["commands"] += 1
        try:
            replies = z.get(keys.control_key(target), payload=command.SerializeToString(), timeout=timeout_s or self.query_timeout_s * 2)
            for reply in replies:
                if reply.ok is None:
                    continue
                out = pb.CommandReply()
                out.ParseFromString(reply.ok.payload.to_bytes())
                if (command.HasField("set_parameter") and out.ok) or command.HasField("reset"):
                    with self._lock:
                        self._config_dirty.add(target)
                return out
        except Exception as exc:  # noqa: BLE001 - any transport or decode failure is reported, not raised
            self.counters["query_failures"] += 1
            return pb.CommandReply(ok=False, message=f"control query failed: {exc}")
        self.counters["query_failures"] += 1
        return pb.CommandReply(ok=False, message=f"no reply from {keys.control_key(target)} (is the server running?)")

    def pause(self) -> pb.CommandReply:
        return self.send_command(pb.Command(pause=True))

    def resume(self) -> pb.CommandReply:
        return self.send_command(pb.Command(resume=True))

    def reset(self) -> pb.CommandReply:
        return self.send_command(pb.Command(reset=True))

    def set_parameter(self, key: str, value: float) -> pb.CommandReply:
        return self.send_command(pb.Command(set_parameter=pb.SetParameter(key=key, value=float(value))))

    def kick(self, wrench: Sequence[float], duration_s: float) -> pb.CommandReply:
        """Kick the payload with ``wrench`` [f, τ] at its CoM in its frame for ``duration_s``."""
        return self.send_command(pb.Command(kick=_kick(wrench, duration_s)))

    def start_recording(self) -> pb.CommandReply:
        return self.send_command(pb.Command(start_recording=True))

    def stop_recording(self) -> pb.CommandReply:
        return self.send_command(pb.Command(stop_recording=True))

    def _enqueue(self, label: str, command: pb.Command, coalesce: str | None = None) -> None:
        """Queue a command for the command thread (GUI callbacks must not block)."""
        session = self._selected
        if not session:
            self._record(CommandRecord(label, "", False, "no session selected"))
            return
        key = coalesce or f"#{next(self._command_ids)}"
        with self._lock:
            self._pending[key] = (label, session, command)
        self._pending_event.set()

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            self._pending_event.wait(timeout=0.5)
            while True:
                with self._lock:
                    if not self._pending:
                        self._pending_event.clear()
                        break
                    key = next(iter(self._pending))
                    label, session, command = self._pending.pop(key)
                reply = self.send_command(command, session=session)
                self._record(CommandRecord(label, session, reply.ok, reply.message))
                if self._stop.is_set():
                    return

    def _record(self, record: CommandRecord) -> None:
        self.command_log.append(record)
        if self.server is not None and self._command_md is not None:
            verdict = "ok" if record.ok else "REFUSED"
            self._command_md.content = f"**last command** {record.label}: **{verdict}** {record.message}"

    # ---- access: read-only viewers ------------------------------------------------------
    def _guard_inputs(self) -> None:
        """Refuse every input of a connection without the token, before viser's GUI sees it."""
        server = self.server
        assert server is not None
        ws = server._websock_server
        inner = ws._handle_incoming_message

        async def guarded(client_id, message) -> None:
            if not self._may_control(client_id):
                self.counters["refused_inputs"] += 1
                if isinstance(message, GuiUpdateMessage):
                    self._restore_for(client_id, message.uuid)
                return
            await inner(client_id, message)

        ws._handle_incoming_message = guarded  # looked up per message by viser's connection handler
        server.on_client_connect(self._on_client_connect)

    def _may_control(self, client_id: int) -> bool:
        assert self.server is not None and self.access is not None
        connection = self.server._websock_server._live_connections.get(client_id)
        return connection is not None and self.access.may_control(connection)

    def may_control(self, client_id: int) -> bool:
        """Whether the page connected as ``client_id`` presented the token (its inputs count)."""
        return self._may_control(client_id)

    def _control_handles(self) -> list:
        """Every GUI input that acts on a session (or a playback)."""
        c = self.controls
        if c is None:
            return []
        handles = [c.session, c.pause, c.resume, c.reset, c.start_recording, c.stop_recording, c.kick,
                   c.kick_force, c.kick_torque, c.kick_duration, *c.parameters.values()]
        if self.playback_controls is not None:
            p = self.playback_controls
            handles += [p.time, p.play, p.pause, p.speed]
        view = self._view
        if view is not None:
            handles += list(view.limit_sliders.values())
        return handles

    def _send_to(self, client_id: int, uuid: str, updates: dict) -> None:
        """Queue a GUI update for one page only. Pushed from viser's event loop: a push wakes the page's
        sender through an asyncio.Event, which is not thread-safe (from another thread it can fail with
        "deque mutated during iteration")."""
        assert self.server is not None
        client = self.server.get_clients().get(client_id)
        loop = self.server._websock_server._background_event_loop
        if client is None or loop is None:
            return
        message = GuiUpdateMessage(uuid, updates)
        with contextlib.suppress(RuntimeError):  # the loop closed: the dashboard is stopping
            loop.call_soon_threadsafe(client._websock_connection.queue_message, message)

    def _disable_for(self, client_id: int) -> None:
        for handle in self._control_handles():
            with contextlib.suppress(Exception):  # a handle removed meanwhile
                self._send_to(client_id, handle._impl.uuid, {"disabled": True})

    def _restore_for(self, client_id: int, uuid: str) -> None:
        """Undo a read-only viewer's local edit: send it the shared value back, still disabled."""
        assert self.server is not None
        handle = self.server.gui._gui_input_handle_from_uuid.get(uuid)
        if handle is None:
            return
        updates: dict = {"disabled": True}
        if not isinstance(handle, viser.GuiButtonHandle):
            updates["value"] = handle.value
        self._send_to(client_id, uuid, updates)

    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        if self._may_control(client.client_id):
            return
        client.gui.add_markdown(READ_ONLY_NOTE)
        self._disable_for(client.client_id)

    def _refresh_viewers(self) -> None:
        """Re-assert the disabled controls on every read-only page (a shared update may have enabled one)."""
        assert self.server is not None
        for client_id in list(self.server.get_clients()):
            if not self._may_control(client_id):
                self._disable_for(client_id)

    # ---- GUI -------------------------------------------------------------------------
    def _build_static_gui(self) -> None:
        server = self.server
        assert server is not None
        server.scene.add_frame("/station", axes_length=0.6, axes_radius=0.02)
        # No floor in weightlessness: the grid is only a depth cue, set below the usual work volume.
        server.scene.add_grid("/station/grid", width=12.0, height=12.0, plane="xy", cell_size=0.5, section_size=2.0, position=(0.0, 0.0, -1.5))
        server.scene.add_label("/station/label", "station frame b", position=(0.0, 0.0, -1.45))
        tab_group = server.gui.add_tab_group()
        self._tabs = {
            "control": tab_group.add_tab("Control", viser.Icon.ADJUSTMENTS),
            "trainees": tab_group.add_tab("Trainees", viser.Icon.USERS),
            "team": tab_group.add_tab("Team", viser.Icon.CHART_LINE),
        }
        with self._tabs["control"]:
            session = server.gui.add_dropdown("Session", (NO_SESSION,), hint="sessions found over Zenoh")
            self._session_md = server.gui.add_markdown("*looking for servers…*")
            self._command_md = server.gui.add_markdown("**last command** –")
            with server.gui.add_folder("Playback", visible=False) as playback_folder:
                playback_md = server.gui.add_markdown("*playback*")
                playback_time = server.gui.add_slider("time [s]", 0.0, 1.0, 0.01, 0.0,
                                                     hint="seek: seconds of simulated time from the recording's first state")
                playback_play = server.gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
                playback_pause = server.gui.add_button("Pause playback", icon=viser.Icon.PLAYER_PAUSE)
                playback_speed = server.gui.add_dropdown("speed", PLAYBACK_SPEEDS, initial_value="1×", hint="playback speed, × real time")
            with server.gui.add_folder("Session control") as session_folder:
                pause = server.gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
                resume = server.gui.add_button("Resume", icon=viser.Icon.PLAYER_PLAY)
                reset = server.gui.add_button("Reset", icon=viser.Icon.REFRESH, color="gray")
                start_rec = server.gui.add_button("Start recording", icon=viser.Icon.PLAYER_RECORD, color="teal")
                stop_rec = server.gui.add_button("Stop recording", icon=viser.Icon.PLAYER_STOP, color="gray", disabled=True)
            with server.gui.add_folder("Sensor gains & station") as gains_folder:
                parameters = {}
                for spec in GAIN_PARAMETERS:
                    parameters[spec.key] = server.gui.add_slider(
                        spec.label, spec.minimum, spec.maximum, spec.step, spec.minimum, hint=f"{spec.key}: {spec.hint}", disabled=True
                    )
                self._station_md = server.gui.add_markdown("")
            with server.gui.add_folder("Kick", expand_by_default=False) as kick_folder:
                kick_force = server.gui.add_vector3("force [N]", (500.0, 0.0, 0.0), step=10.0)
                kick_torque = server.gui.add_vector3("torque [N·m]", (0.0, 0.0, 50.0), step=1.0)
                kick_duration = server.gui.add_number("duration [s]", 0.2, min=0.001, max=5.0, step=0.01)
                kick = server.gui.add_button("Kick", icon=viser.Icon.BOLT, color="orange")
        self.controls = Controls(
            session=session,
            pause=pause,
            resume=resume,
            reset=reset,
            start_recording=start_rec,
            stop_recording=stop_rec,
            kick=kick,
            kick_force=kick_force,
            kick_torque=kick_torque,
            kick_duration=kick_duration,
            parameters=parameters,
        )
        self._live_folders = [session_folder, gains_folder, kick_folder]
        self.playback_controls = PlaybackControls(
            folder=playback_folder, text=playback_md, time=playback_time, play=playback_play, pause=playback_pause,
            speed=playback_speed,
        )
        playback_play.on_click(lambda _: self._enqueue("play", pb.Command(resume=True)))
        playback_pause.on_click(lambda _: self._enqueue("pause playback", pb.Command(pause=True)))

        @playback_time.on_update
        def _(_: object) -> None:
            if getattr(self._refreshing, "playback", False):
                return  # our own refresh following the playback clock
            self._seek_sent_at = time.monotonic()
            command = pb.Command(set_parameter=pb.SetParameter(key="playback.time", value=float(playback_time.value)))
            self._enqueue(f"seek to {playback_time.value:.2f} s", command, coalesce="playback.time")

        @playback_speed.on_update
        def _(_: object) -> None:
            if getattr(self._refreshing, "playback", False):
                return
            speed = float(playback_speed.value.rstrip("×"))
            self._enqueue(f"speed {speed:g}×", pb.Command(set_parameter=pb.SetParameter(key="playback.speed", value=speed)),
                          coalesce="playback.speed")

        pause.on_click(lambda _: self._enqueue("pause", pb.Command(pause=True)))
        resume.on_click(lambda _: self._enqueue("resume", pb.Command(resume=True)))
        reset.on_click(lambda _: self._enqueue("reset", pb.Command(reset=True)))
        start_rec.on_click(lambda _: self._enqueue("start recording", pb.Command(start_recording=True)))
        stop_rec.on_click(lambda _: self._enqueue("stop recording", pb.Command(stop_recording=True)))

        def on_kick(_: object) -> None:
            wrench = (*kick_force.value, *kick_torque.value)
            self._enqueue("kick", pb.Command(kick=_kick(wrench, float(kick_duration.value))))

        kick.on_click(on_kick)
        for key, slider in parameters.items():
            self._bind_parameter_slider(key, slider)

        @session.on_update
        def _(_: object) -> None:
            # Our own option/value refresh (same thread, synchronous callback) is not a pick.
            if getattr(self._refreshing, "picker", False):
                return
            if session.value != NO_SESSION and session.value != self._selected:
                self.select_session(session.value)

    def _bind_parameter_slider(self, key: str, slider: viser.GuiSliderHandle) -> None:
        def on_update(_: object) -> None:
            info = self.session_info()
            current = None if info is None else info.parameters.get(key)
            # A value equal to the server's is our own refresh echoing back: send nothing.
            if current is not None and math.isclose(float(slider.value), current, rel_tol=1e-9, abs_tol=1e-12):
                return
            self._enqueue(f"set {key} = {slider.value:g}", pb.Command(set_parameter=pb.SetParameter(key=key, value=float(slider.value))), coalesce=f"param:{key}")

        slider.on_update(on_update)

    def _sync_sliders(self, info: SessionInfo) -> None:
        """Show the server's parameter values (skipping keys with a command in flight)."""
        assert self.controls is not None
        with self._lock:
            pending = {k.removeprefix("param:") for k in self._pending}
        sliders = dict(self.controls.parameters)
        if self._view is not None:
            sliders.update(self._view.limit_sliders)
        for key, slider in sliders.items():
            value = info.parameters.get(key)
            if value is None:
                slider.disabled = True
                continue
            # The station spin acts only in the orbital model: shown, but not offered as a knob otherwise.
            slider.disabled = key == "non_inertial.orbit_rate" and info.non_inertial_model != "orbital"
            if key in pending:
                continue
            # Widen a range that does not hold the server's value (configs may differ from the defaults).
            if value > slider.max:
                slider.max = float(value) * 2.0
            if value < slider.min:
                slider.min = float(value) / 2.0
            slider.value = float(value)

    def _add_limit_sliders(self, view: _SessionView) -> None:
        server = self.server
        assert server is not None
        with view.limits_folder:
            for t in view.info.trainees:
                for kind, limit, step in (("force_limit", t.force_limit, 1.0), ("torque_limit", t.torque_limit, 0.5)):
                    key = f"trainees.{t.index}.{kind}"
                    unit = "N" if kind == "force_limit" else "N·m"
                    slider = server.gui.add_slider(
                        f"{t.name} {kind.replace('_', ' ')} [{unit}]",
                        step,
                        max(4.0 * limit, 10.0),
                        step,
                        float(limit),
                        hint=key,
                    )
                    self._bind_parameter_slider(key, slider)
                    view.limit_sliders[key] = slider

    # ---- Zenoh callbacks (store only) --------------------------------------------------
    def _on_state(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_session_key(str(sample.key_expr))
        if parsed is None:
            return
        data = sample.payload.to_bytes()
        with self._lock:
            self._state_bytes[parsed[0]] = data
            self._state_seq[parsed[0]] = self._state_seq.get(parsed[0], 0) + 1
            self._state_seen_at[parsed[0]] = time.monotonic()

    def _on_error(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_session_key(str(sample.key_expr))
        if parsed is None:
            return
        with self._lock:
            self._errors.setdefault(parsed[0], deque(maxlen=5)).append(sample.payload.to_bytes())

    def _on_server_token(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_server_token_key(str(sample.key_expr))
        if parsed is None:
            return
        server_id, session = parsed
        with self._lock:
            ids = self._server_tokens.setdefault(session, set())
            if sample.kind == zenoh.SampleKind.DELETE:
                ids.discard(server_id)
            else:
                ids.add(server_id)

    # ---- poller thread ------------------------------------------------------------------
    def _poll_loop(self) -> None:
        period = 1.0 / self.status_hz
        while not self._stop.is_set():
            started = time.monotonic()
            session = self._selected
            if session:
                with self._lock:
                    need_config = session not in self._info or session in self._config_dirty
                    self._config_dirty.discard(session)
                if need_config:
                    self._fetch_config(session)
                self._fetch_status(session)
            self._stop.wait(max(0.05, period - (time.monotonic() - started)))

    def _query_one(self, key: str) -> bytes | None:
        sample = self._query_sample(key)
        return None if sample is None else sample.payload.to_bytes()

    def _query_sample(self, key: str) -> zenoh.Sample | None:
        z = self._zenoh
        if z is None:
            return None
        try:
            for reply in z.get(key, timeout=self.query_timeout_s):
                if reply.ok is not None:
                    return reply.ok
        except Exception:  # noqa: BLE001 - a closing session or transport error: try again next poll
            pass
        self.counters["query_failures"] += 1
        return None

    def _fetch_config(self, session: str) -> None:
        data = self._query_one(keys.config_key(session))
        if data is None:
            with self._lock:
                self._config_dirty.add(session)
            return
        try:
            reply = pb.JoinReply()
            reply.ParseFromString(data)
            info = SessionInfo.from_toml(session, reply.config_toml)
        except Exception as exc:  # noqa: BLE001 - a bad config must not kill the poller
            self.counters["bad_config"] += 1
            print(f"cocarry dashboard: unreadable config of session {session!r}: {exc}", file=sys.stderr)
            return
        with self._lock:
            self._info[session] = info

    def _fetch_status(self, session: str) -> None:
        sample = self._query_sample(keys.status_key(session))
        if sample is None:
            return
        status = pb.Status()
        try:
            status.ParseFromString(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            self.counters["bad_status"] += 1
            return
        playback = _playback_attachment(sample)
        with self._lock:
            self._status[session] = status
            if playback is not None:
                self._playback[session] = playback
            else:
                self._playback.pop(session, None)

    # ---- update thread ------------------------------------------------------------------
    def _update_loop(self) -> None:
        period = 1.0 / self.update_hz
        plot_period = 1.0 / self.plot_hz
        next_plot = 0.0
        next_text = 0.0
        next_viewers = 0.0
        last_seq = -1
        last_info: SessionInfo | None = None
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self._refresh_session_picker()
                session = self._selected
                info = self.session_info(session) if session else None
                if info is not None and (self._view is None or _layout(self._view.info) != _layout(info)):
                    self._rebuild_view(info)
                    last_seq, last_info = -1, None
                view = self._view
                if view is not None and info is not None:
                    if info is not last_info:
                        view.info = info  # new limits rescale the arrows; same layout, same nodes
                        view.nodes["payload"].dimensions = info.payload_size
                        self._sync_sliders(info)
                        last_info = info
                    with self._lock:
                        seq = self._state_seq.get(view.info.name, 0)
                        data = self._state_bytes.get(view.info.name)
                    state = None
                    if data is not None and seq != last_seq:
                        last_seq = seq
                        state = pb.SessionState()
                        try:
                            state.ParseFromString(data)
                        except Exception:  # noqa: BLE001 - count and skip a corrupt broadcast
                            self.counters["bad_states"] += 1
                            state = None
                        if state is not None:
                            with self.server.atomic():
                                view.apply_state(state)
                            self.counters["states"] += 1
                    now = time.monotonic()
                    if now >= next_plot:
                        next_plot = now + plot_period
                        view.push_plots()
                    if now >= next_text:
                        next_text = now + 0.2
                        status = self.latest_status(view.info.name)
                        current = self.latest_state(view.info.name)
                        view.apply_text(current, status)
                        self._refresh_mode(view, current)
                        self._refresh_session_text(view.info.name, current, status)
                now = time.monotonic()
                if now >= next_viewers:
                    next_viewers = now + VIEWER_REFRESH_S
                    self._refresh_viewers()
                self.counters["frames"] += 1
            except Exception as exc:  # noqa: BLE001 - the dashboard must keep running; say what broke
                self.counters["update_errors"] += 1
                n = self.counters["update_errors"]
                if n == 1 or n % 100 == 0:  # say it, but do not flood stderr at 30 Hz
                    print(f"cocarry dashboard: update failed ({n} so far): {exc!r}", file=sys.stderr)
            self._stop.wait(max(0.0, period - (time.monotonic() - started)))

    def _rebuild_view(self, info: SessionInfo) -> None:
        assert self.server is not None
        if self._view is not None:
            self._view.remove()
        self._view = _SessionView(self.server, info, self._tabs)
        self._add_limit_sliders(self._view)
        self._showing_playback = None  # a new limits folder: show or hide it afresh

    def _refresh_session_picker(self) -> None:
        assert self.controls is not None
        found = self.sessions
        if self._selected is None:
            wanted = self._wanted_session
            if wanted is not None and wanted in found:
                self.select_session(wanted)
            elif wanted is None and found:
                self.select_session(found[0])
        options = tuple(found) or (NO_SESSION,)
        if self._selected and self._selected not in options:
            options = (*options, self._selected)  # keep showing a session that went quiet
        picker = self.controls.session
        self._refreshing.picker = True
        try:
            if tuple(picker.options) != options:
                picker.options = options
            if self._selected and picker.value != self._selected:
                picker.value = self._selected
        finally:
            self._refreshing.picker = False

    def _refresh_station_text(self, info: SessionInfo) -> None:
        text = station_text(info)
        if self._station_md is not None and self._station_md.content != text:
            self._station_md.content = text

    def _refresh_mode(self, view: _SessionView, state: pb.SessionState | None) -> None:
        """Live session: its controls, the recording buttons as the state says. Playback: only the player's
        controls (time slider, play/pause, speed); nothing that would act on a live session is shown."""
        assert self.controls is not None and self.playback_controls is not None
        playback = self.playback_info(view.info.name)
        is_playback = playback is not None
        if is_playback != self._showing_playback:
            for folder in (*self._live_folders, view.limits_folder):
                folder.visible = not is_playback
            self.playback_controls.folder.visible = is_playback
            self._showing_playback = is_playback
        if not is_playback:
            if state is not None:
                self.controls.start_recording.disabled = bool(state.recording)
                self.controls.stop_recording.disabled = not state.recording
            return
        pc = self.playback_controls
        start, end = float(playback.get("start", 0.0)), float(playback.get("end", 1.0))
        position = state.sim_time if state is not None else float(playback.get("position", start))
        speed = float(playback.get("speed", 1.0))
        self._refreshing.playback = True
        try:
            # The slider counts from the recording's start; its end (rounded up to a step) seeks to the last state.
            span = max(math.ceil((end - start) / pc.time.step - 1e-9) * pc.time.step, pc.time.step)
            if (pc.time.min, pc.time.max) != (0.0, span):
                pc.time.min, pc.time.max = 0.0, span
            with self._lock:
                seeking = "playback.time" in self._pending
            if not seeking and time.monotonic() - self._seek_sent_at > SEEK_HOLD_S:
                pc.time.value = min(max(round(position - start, 2), 0.0), span)
            label = f"{speed:g}×"
            if label in pc.speed.options and pc.speed.value != label:
                pc.speed.value = label
        finally:
            self._refreshing.playback = False
        paused = bool(playback.get("paused", False))
        at_end = not playback.get("loop", False) and position >= end - 1e-9
        phase = "paused" if paused else ("at the end (Play starts it again)" if at_end else "playing")
        pc.play.disabled = not (paused or at_end)
        pc.pause.disabled = paused
        text = (
            f"**playback** of `{playback.get('file', '?')}` (read-only: a recording cannot be steered)  \n"
            f"**t** {position - start:.2f} / {end - start:.2f} s · {speed:g}× · **{phase}**"
        )
        if pc.text.content != text:
            pc.text.content = text

    def _refresh_session_text(self, session: str, state: pb.SessionState | None, status: pb.Status | None) -> None:
        with self._lock:
            servers = sorted(self._server_tokens.get(session, set()))
        errors = self.recent_errors(session)
        lines = [f"**session** `{session}` · server {', '.join(servers) or '?'}"]
        playback = self.playback_info(session)
        if playback is not None:
            lines.append(f"**recording played back** `{playback.get('file', '?')}`")
            if state is not None:
                lines.append(f"**tick** {state.tick} · **t** {state.sim_time:.2f} s (recorded)")
        else:
            if state is not None:
                lines.append(
                    f"**tick** {state.tick} · **t** {state.sim_time:.2f} s · "
                    f"**{'PAUSED' if state.paused else 'running'}** · recording {'on' if state.recording else 'off'}"
                )
            if status is not None:
                lines.append(f"**tick rate** {status.tick_rate_hz:.0f} Hz · **overruns** {status.tick_overruns}")
                if status.recording_path:
                    lines.append(f"**recording** `{status.recording_path}`")
        info = self.session_info(session)
        if info is not None:
            lines.append(f"**non-inertial model** {info.non_inertial_model}")
            lines.append(arrow_scale_text(info))
            self._refresh_station_text(info)
        if errors:
            last = errors[-1]
            code = pb.ErrorCode.Name(last.code) if last.code in pb.ErrorCode.values() else str(last.code)
            lines.append(f"**last error** {code} ({last.trainee or 'session'}, ×{last.count}): {last.message}")
        text = "  \n".join(lines)
        if self._session_md is not None and self._session_md.content != text:
            self._session_md.content = text


def _playback_attachment(sample: zenoh.Sample) -> dict | None:
    """The ``playback`` object a player attaches to its Status replies (recordings/playback.py), if any."""
    attachment = sample.attachment
    if attachment is None:
        return None
    try:
        data = json.loads(attachment.to_bytes())
    except (ValueError, UnicodeDecodeError):
        return None
    playback = data.get("playback") if isinstance(data, dict) else None
    return playback if isinstance(playback, dict) else None


def _layout(info: SessionInfo) -> tuple:
    """What forces a rebuild of the scene and panels: the session and its trainees (not their limits)."""
    return (info.name, tuple((t.name, t.role) for t in info.trainees))


def _kick(wrench: Iterable[float], duration_s: float) -> pb.Kick:
    w = [float(v) for v in wrench]
    if len(w) != 6:
        raise ValueError(f"a kick wrench has 6 components [f, τ], got {len(w)}")
    kick = pb.Kick(duration=float(duration_s))
    kick.wrench.force.x, kick.wrench.force.y, kick.wrench.force.z = w[:3]
    kick.wrench.torque.x, kick.wrench.torque.y, kick.wrench.torque.z = w[3:]
    return kick


__all__ = [
    "Controls",
    "CommandRecord",
    "Dashboard",
    "GAIN_PARAMETERS",
    "ParameterSpec",
    "SATURATED_RGB",
    "SessionInfo",
    "TRAINEE_PALETTE",
    "saturation_text",
    "energy_text",
]
