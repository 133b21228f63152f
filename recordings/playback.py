"""Play a recording back into the instructor dashboard, at 1× or faster, with pause and seek.

The player speaks the protocol a server speaks for a read-only session: it
announces the session with a server liveliness token, publishes the recorded
``SessionState`` messages on ``cocarry/v1/<session>/state`` on the recording's
own clock (scaled by the speed), and answers the ``status``, ``config`` and
``control`` queryables. Its Status replies carry a JSON attachment
``{"playback": {"file", "start", "end", "position", "speed", "paused"}}``
(times in simulated seconds): the dashboard reads it, shows the session as a
read-only playback (a time slider, play/pause and speed instead of the
session's controls) and drives the player with Commands:

* ``pause`` / ``resume`` stop and restart the playback clock (resume at the
  end of a recording that does not loop starts it again);
* ``reset`` seeks to the start;
* ``set_parameter playback.time = t`` seeks to ``t`` seconds after the
  recording's first state, ``set_parameter playback.speed = s`` changes the speed;
* anything else is refused with a message (a recording cannot be steered).
"""

from __future__ import annotations

import bisect
import math
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from ..protocol import cocarry_pb2 as pb
from ..protocol import keys
from .reader import Recording
from .replay import OUTPUT_PREFIX

log = logging.getLogger("cocarry.playback")
PUBLISH_HZ = 60.0  # the rate a live server publishes SessionState at
MAX_SPEED = 100.0


@dataclass(frozen=True)
class PlaybackConfig:
    """Where and how to play. ``session`` defaults to ``<recorded session>-playback``."""

    path: Path
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7448",)
    connect: tuple[str, ...] = ()
    session: str | None = None
    speed: float = 1.0
    loop: bool = False

    def __post_init__(self) -> None:
        if not (self.speed > 0):
            raise ValueError(f"playback speed must be > 0, got {self.speed}")


class Player:
    """A recording's session states served over Zenoh as a read-only session (``with`` lifetime)."""

    def __init__(self, config: PlaybackConfig):
        self.config = config
        recording = Recording(config.path)
        self.config_toml = recording.config_toml
        self.recorded_session = recording.session
        self.session = keys.check_name(config.session or f"{recording.session}-playback", "session")
        self.times: list[float] = []
        self.states: list[bytes] = []
        for m in recording.messages(prefixes=[OUTPUT_PREFIX]):
            if m.schema == "cocarry.v1.SessionState":
                st = pb.SessionState()
                st.ParseFromString(m.data)
                st.session = self.session
                self.times.append(st.sim_time)
                self.states.append(st.SerializeToString())
        if not self.states:
            raise ValueError(f"{config.path}: no SessionState messages to play back")
        self.duration = self.times[-1] - self.times[0]
        self._lock = threading.Lock()
        self._position = self.times[0]  # playback clock, simulated seconds
        self._speed = config.speed
        self._paused = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._zenoh: zenoh.Session | None = None
        self._declared: list = []
        self.published = 0

    # ---- clock -------------------------------------------------------------------
    @property
    def position(self) -> float:
        with self._lock:
            return self._position

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def seek(self, t: float) -> None:
        """Move the playback clock to simulated time ``t`` (clamped to the recording)."""
        with self._lock:
            self._position = min(max(t, self.times[0]), self.times[-1])

    def _index(self, t: float) -> int:
        return max(0, bisect.bisect_right(self.times, t) - 1)

    # ---- protocol -----------------------------------------------------------------
    def _status(self) -> pb.Status:
        with self._lock:
            i = self._index(self._position)
            st = pb.SessionState()
            st.ParseFromString(self.states[i])
            return pb.Status(
                schema_version=keys.SCHEMA_VERSION,
                session=self.session,
                server_id=f"playback:{Path(self.config.path).name}",
                tick=st.tick,
                sim_time=st.sim_time,
                paused=self._paused,
                tick_rate_hz=1000.0 * self._speed if not self._paused else 0.0,
                recording=False,
                recording_path=str(self.config.path),
            )

    def command(self, cmd: pb.Command) -> pb.CommandReply:
        """Apply one instructor command to the player."""
        which = cmd.WhichOneof("action")
        ok, message = True, ""
        if which == "pause":
            with self._lock:
                self._paused = True
            message = "playback paused"
        elif which == "resume":
            with self._lock:
                self._paused = False
                if not self.config.loop and self._position >= self.times[-1]:
                    self._position = self.times[0]  # at the end: play it again
            message = "playback resumed"
        elif which == "reset":
            self.seek(self.times[0])
            message = "playback at the start"
        elif which == "set_parameter" and cmd.set_parameter.key == "playback.time":
            if not math.isfinite(cmd.set_parameter.value):
                return pb.CommandReply(schema_version=keys.SCHEMA_VERSION, ok=False, message="playback.time must be finite")
            self.seek(self.times[0] + cmd.set_parameter.value)
            message = f"playback at t = {self.position - self.times[0]:.3f} s"
        elif which == "set_parameter" and cmd.set_parameter.key == "playback.speed":
            if math.isfinite(cmd.set_parameter.value) and 0 < cmd.set_parameter.value <= MAX_SPEED:
                with self._lock:
                    self._speed = cmd.set_parameter.value
                message = f"playback speed {cmd.set_parameter.value:g}×"
            else:
                ok, message = False, f"playback.speed must be in (0, {MAX_SPEED:g}]"
        else:
            ok = False
            message = (
                f"{which or 'empty command'} refused: this session is a recording played back; it accepts "
                "pause, resume, reset and set_parameter playback.time / playback.speed"
            )
        return pb.CommandReply(schema_version=keys.SCHEMA_VERSION, ok=ok, message=message)

    def describe(self) -> dict:
        """What the Status replies attach: the file, its time span, the clock (simulated seconds)."""
        with self._lock:
            return {
                "file": Path(self.config.path).name,
                "start": self.times[0],
                "end": self.times[-1],
                "position": self._position,
                "speed": self._speed,
                "paused": self._paused,
                "loop": self.config.loop,
            }

    def _on_status(self, query: zenoh.Query) -> None:
        attachment = json.dumps({"playback": self.describe()}).encode()
        query.reply(query.key_expr, self._status().SerializeToString(), attachment=attachment)

    def _on_config(self, query: zenoh.Query) -> None:
        reply = pb.JoinReply(schema_version=keys.SCHEMA_VERSION, accepted=True, config_toml=self.config_toml)
        query.reply(query.key_expr, reply.SerializeToString())

    def _on_control(self, query: zenoh.Query) -> None:
        cmd = pb.Command()
        try:
            cmd.ParseFromString(query.payload.to_bytes() if query.payload is not None else b"")
            reply = self.command(cmd)
        except Exception as exc:  # malformed bytes: answer, never die
            reply = pb.CommandReply(schema_version=keys.SCHEMA_VERSION, ok=False, message=f"bad command: {exc}")
        query.reply(query.key_expr, reply.SerializeToString())

    # ---- lifetime -------------------------------------------------------------------
    def start(self) -> "Player":
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        if self.config.listen:
            conf.insert_json5("listen/endpoints", _json_list(self.config.listen))
        if self.config.connect:
            conf.insert_json5("connect/endpoints", _json_list(self.config.connect))
        self._zenoh = z = zenoh.open(conf)
        s = self.session
        self._publisher = z.declare_publisher(keys.state_key(s))
        self._declared = [
            z.declare_queryable(keys.status_key(s), self._on_status),
            z.declare_queryable(keys.config_key(s), self._on_config),
            z.declare_queryable(keys.control_key(s), self._on_control),
            z.liveliness().declare_token(keys.server_token_key("playback", s)),
        ]
        self._thread = threading.Thread(target=self._run, name="cocarry-playback", daemon=True)
        self._thread.start()
        log.info("playing %s as session %s (%.1f s, %g×)", self.config.path, s, self.duration, self._speed)
        return self

    def _run(self) -> None:
        last = time.monotonic()
        period = 1.0 / PUBLISH_HZ
        last_index = -1
        while not self._stop.wait(period):
            now = time.monotonic()
            with self._lock:
                if not self._paused:
                    self._position += (now - last) * self._speed
                    if self._position > self.times[-1]:
                        self._position = self.times[0] if self.config.loop else self.times[-1]
                i = self._index(self._position)
                data = self.states[i]
            last = now
            if i != last_index or self.paused:  # paused: keep the picture alive for late viewers
                self._publisher.put(data)
                self.published += 1
                last_index = i

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for d in self._declared:
            d.undeclare()
        self._declared = []
        if self._zenoh is not None:
            self._zenoh.close()
            self._zenoh = None

    def __enter__(self) -> "Player":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _json_list(items: tuple[str, ...]) -> str:
    import json

    return json.dumps(list(items))
