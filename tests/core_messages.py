"""The session core's outputs as the messages the runtime publishes (``server.messages``), for tests
that read WrenchOuts and SessionStates."""

from __future__ import annotations

from typing import Any

from cocarry.server.messages import SessionMessages


def advance(core: Any, n_ticks: int) -> list[tuple[str, Any]]:
    """``core.advance(n_ticks)``, each row made its message."""
    return SessionMessages.of(core).messages(core.advance(n_ticks))


def session_state(core: Any) -> Any:
    """The SessionState of the core's current tick (server_time_ns 0)."""
    return SessionMessages.of(core).session_state(core.state_row())
