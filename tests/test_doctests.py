"""Every math function's docstring example runs (ModernRobotics style: the example is a test)."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "cocarry.server.spatial", "cocarry.server.chain", "cocarry.server.robot", "cocarry.server.physics", "cocarry.server.kernels",
    "cocarry.server.layout", "cocarry.server.session", "cocarry.server.config", "cocarry.recordings.wire_match",
    "cocarry.recordings.replay_core", "cocarry.protocol.frames", "cocarry.protocol.zenoh_text", "cocarry.server.outputs",
    "cocarry.server.messages",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} is listed here but has no docstring example"
    assert result.failed == 0
