"""Suite-wide set-up.

The physics kernels are compiled by numba on first use (per call signature)
and cached on disk (server/__pycache__). Compile them all once here, before any
test starts a server subprocess with a start-up deadline, so a fresh clone's
first server does not spend its deadline compiling.
"""

from __future__ import annotations


def pytest_sessionstart(session) -> None:
    from cocarry.recordings import wire_match
    from cocarry.server import physics

    physics.warm_up()
    wire_match.warm_up()  # replay's bulk comparison, for the same reason
