"""The flat records are declared once (server/layout.py); everything else comes from that table."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cocarry.server import layout, layout_accessors
from cocarry.server.config import default_config
from cocarry.server.layout import COMMANDS, CONSTANTS, STATE
from cocarry.server.physics import HandleCommands, SessionModel, pack_commands

ROOT = Path(__file__).resolve().parents[1]


def test_the_checked_in_accessors_are_the_ones_the_table_generates() -> None:
    # Edit the table, forget to regenerate: this fails, naming the command that fixes it.
    assert layout.GENERATED.read_text() == layout.accessor_source(), "run: python -m cocarry.server.layout"


def test_no_offset_is_counted_by_hand_in_the_compiled_path() -> None:
    # The patterns the hand-counted layouts had: "40 * n + 8", "22 + 18 * n", fparams[3], iparams[2], row[40 * n ...].
    hand = re.compile(r"\b\d+ \* n \+ \d+\b|\b\d+ \+ \d+ \* n\b|\b[fi]params\[\d+\]|\brow\[\d+ \* n")
    for name in ("server/kernels.py", "server/physics.py", "server/session.py", "recordings/compiled_inputs.py", "recordings/replay_core.py", "recordings/replay.py"):
        hits = [line.strip() for line in (ROOT / name).read_text().splitlines() if hand.search(line)]
        assert not hits, f"{name} counts offsets by hand: {hits}"


@pytest.mark.parametrize("n", [1, 2, 5])
def test_python_views_and_numba_views_see_the_same_values_by_name(n: int) -> None:
    nj = 6
    for record in layout.RECORDS:
        numba_views = getattr(layout_accessors, f"{record.name}_views")
        buf = np.arange(record.size(n, nj), dtype=float)
        py = record.views(buf, n=n, nj=nj)
        nb = numba_views(buf, n, nj)
        assert sum(np.asarray(getattr(py, p.name)).size for p in record.parts) == buf.size  # the parts tile the record
        assert getattr(layout_accessors, f"{record.name}_size")(n, nj) == record.size(n, nj)
        for part in record.parts:
            assert np.array_equal(np.asarray(getattr(nb, part.name)).ravel(), np.asarray(getattr(py, part.name)).ravel()), part.name
        # a stack's member index (the generated constant) picks the member Python names
        for part in record.parts:
            if isinstance(part, layout.Stack):
                for member in part.members:
                    k = getattr(layout_accessors, f"{record.name.upper()}_{member.upper()}")
                    assert np.array_equal(getattr(nb, part.name)[k], getattr(py, member)), member


def test_views_write_in_place_and_pack_round_trips() -> None:
    buf = np.zeros(STATE.size(n=2))
    STATE.views(buf, n=2).handle_T[1] = np.eye(4) * 3.0
    assert STATE.unpack(buf, n=2)["handle_T"][1, 0, 0] == 3.0
    values = STATE.unpack(np.random.default_rng(0).normal(size=STATE.size(n=3)), n=3)
    assert np.array_equal(STATE.pack(n=3, **values), np.concatenate([np.ravel(v) for v in values.values()]))
    with pytest.raises(ValueError, match="missing fields .*energy"):
        STATE.pack(n=3, **{k: v for k, v in values.items() if k != "energy"})
    with pytest.raises(ValueError, match="layout has"):
        STATE.views(np.zeros(7), n=2)


def test_a_model_flattens_by_the_table_and_packs_commands_by_name() -> None:
    model = SessionModel(default_config(2))
    state = model.initial_state()
    flat = model.flatten(state)
    assert flat.shape == (STATE.size(n=2),)
    for name in STATE.field_names:  # every PhysicsState field of the table, where the table says
        assert np.array_equal(STATE.unpack(flat, n=2)[name], np.asarray(getattr(state, name), dtype=float)), name
    c = HandleCommands(np.array([True, False]), np.tile(np.eye(4), (2, 1, 1)), state.proxy_T.copy(), np.ones((2, 3)),
                       np.zeros((2, 3)), np.array([5, 6]), 0.05, np.arange(6.0), 9)  # fmt: skip
    row = COMMANDS.unpack(pack_commands(c), n=2)
    assert row["active"].tolist() == [1.0, 0.0] and row["since_tick"].tolist() == [5.0, 6.0] and row["kick_until"] == 9.0
    assert row["kick"].tolist() == list(range(6)) and row["max_extrapolation_s"] == 0.05
    consts = CONSTANTS.unpack(model.fused_constants, n=2, nj=6)
    assert consts["dt"] == model.dt and consts["payload"][0] == model.payload.mass
    assert np.array_equal(consts["G_p"], model.sensors.G_p) and np.array_equal(consts["true_decay"], model.current_decay)


def test_structured_records_name_every_field_the_input_path_reads() -> None:
    # The compiled input path reads its parameters and slots by field name: each name is declared once.
    source = (ROOT / "recordings/compiled_inputs.py").read_text()
    for field in layout.INPUT_PARAMS.names:
        assert re.search(rf"\bp\.{field}\b", source), f"INPUT_PARAMS.{field} is declared but never read"
    for field in layout.SLOT.names:
        assert re.search(rf"\bsl\.{field}\b", source), f"SLOT.{field} is declared but never used"
