"""The package's layers: each folder imports only the folders below it (docs/architecture.md).

protocol < server < recordings < clients < web < commands. A command may use everything; nothing
imports a command, so the server, the recorder and the dashboard run without any CLI code. Read
from the source with ``ast`` (imports inside functions count too), so a late import cannot hide.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ["protocol", "server", "recordings", "clients", "web", "commands"]


def imported_layers(path: Path, layer: str) -> set[tuple[str, int]]:
    """The cocarry layers a module imports, each with the line of its first import."""
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level == 0:
                parts = (node.module or "").split(".")
                target = parts[1] if parts[0] == "cocarry" and len(parts) > 1 else None
            elif node.level == 1:
                target = layer
            else:  # ``from ..x import`` from a top-level folder
                target = (node.module or "").split(".")[0] or None
        elif isinstance(node, ast.Import):
            names = [a.name.split(".") for a in node.names]
            target = next((n[1] for n in names if n[0] == "cocarry" and len(n) > 1), None)
        else:
            continue
        if target in LAYERS:
            found.setdefault(target, node.lineno)
    return set(found.items())


@pytest.mark.parametrize("layer", LAYERS)
def test_each_layer_imports_only_the_layers_below_it(layer: str) -> None:
    allowed = set(LAYERS[: LAYERS.index(layer) + 1])
    upward = [
        f"{path.relative_to(ROOT)}:{line} imports {target}"
        for path in sorted((ROOT / layer).rglob("*.py"))
        for target, line in imported_layers(path, layer)
        if target not in allowed
    ]
    assert upward == [], f"{layer}/ may import only {sorted(allowed)}; upward imports: {upward}"


def test_the_layer_check_sees_an_upward_import(tmp_path: Path) -> None:
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from ..commands.cli import main\n")
    assert imported_layers(module, "server") == {("commands", 2)}
