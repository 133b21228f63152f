"""What users are told: help texts, error messages, `cocarry status`, the demo's lines, --version.

Every check runs the real command (in process, or as a subprocess where it opens Zenoh or a port).
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from cocarry.commands.bench_replay import synthesize_recording
from cocarry.commands.cli import COMMANDS, main, plain
from cocarry.protocol.zenoh_text import zenoh_error
from tests.test_runtime import endpoint, free_port, make_server, wait_until

COCARRY = [sys.executable, "-m", "cocarry.commands.cli"]
RST = re.compile(r"``|:(?:mod|func|class|meth|attr|data):`|`[^`]+`_")


def help_of(argv: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()), pytest.raises(SystemExit) as stop:
        main([*argv, "--help"])
    assert stop.value.code == 0, argv
    return out.getvalue()


def every_help() -> dict[str, str]:
    texts = {}
    for name in COMMANDS:
        text = help_of([name])
        texts[name] = text
        if name == "bench":
            for sub in ("physics", "latency", "replay", "dashboard"):
                texts[f"bench {sub}"] = help_of([name, sub])
    return texts


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    return every_help()


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("msg") / "rec.mcap"
    assert synthesize_recording(path, seconds=0.3, n_trainees=2, seed=1)["error"] is None
    return path


def test_top_level_help_lists_every_command_bench_dashboard_and_a_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for name in COMMANDS:
        assert re.search(rf"^\s+{name}\b", text, re.M), name
    assert "status" in COMMANDS and "bench dashboard" in text and "dashboard" in text.split("bench", 1)[1]
    assert "--version" in text
    assert main(["--version"]) == 0
    assert re.fullmatch(r"cocarry \S+ \(wire schema v\d+, physics version \d+\)\n", capsys.readouterr().out)


def test_no_help_shows_docstring_markup(helps: dict[str, str]) -> None:
    bad = {name: RST.findall(text) for name, text in helps.items() if RST.search(text)}
    assert not bad, bad
    assert plain(":mod:`cocarry.x` and ``y`` and `z <http://a>`_") == "cocarry.x and y and z"


def test_metavars_are_the_same_for_the_same_thing(helps: dict[str, str]) -> None:
    for name, text in helps.items():
        for option, metavar in re.findall(r"(--[\w-]+) ([A-Z][A-Z0-9_]*)", text):
            if option in ("--duration", "--seconds", "--warmup") or option.endswith("-s"):
                assert metavar == "S", (name, option, metavar)
            elif option.endswith("-ms"):
                assert metavar == "MS", (name, option, metavar)
            elif option.endswith("-hz"):
                assert metavar == "HZ", (name, option, metavar)
            elif option in ("--connect", "--listen"):
                assert metavar == "EP", (name, option, metavar)
    assert "DURATION" not in " ".join(helps.values()) and "JITTER_MS" not in " ".join(helps.values())


def test_every_option_with_a_default_says_it(helps: dict[str, str]) -> None:
    # argparse's own view: an option whose default is a value, whose help does not mention it, is a miss
    import argparse

    from cocarry.commands.cli import plain_help

    missing = []
    for name, (module_name, _help) in COMMANDS.items():
        import importlib

        parser = argparse.ArgumentParser(prog=f"cocarry {name}")
        importlib.import_module(module_name).configure_parser(parser)
        plain_help(parser)
        parsers = [parser] + [p for a in parser._actions if isinstance(a, argparse._SubParsersAction) for p in a.choices.values()]
        for p in parsers:
            for a in p._actions:
                if a.option_strings and a.nargs != 0 and a.default not in (None, False, [], argparse.SUPPRESS) and a.help:
                    if "default" not in a.help:
                        missing.append((p.prog, a.option_strings[-1]))
    assert not missing, missing
    assert "(default out/experiments)" in helps["experiment"] and "--out DIR" in helps["experiment"]


def test_a_bad_set_value_names_the_key_and_what_to_give(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(recording), "--set", "runtime.state_rate_hz=abc"]) == 2
    err = capsys.readouterr().err
    assert "runtime.state_rate_hz" in err and "takes a number" in err and "could not convert" not in err
    assert main(["replay", str(recording), "--set", "sensor.dt1=abc"]) == 2
    err = capsys.readouterr().err
    assert "sensor.dt1" in err and "could not convert" not in err and "Traceback" not in err
    assert main(["replay", str(recording), "--set", "sensor.nope=1"]) == 2
    assert "sensor.nope" in capsys.readouterr().err


def test_a_counterfactual_equal_to_the_recording_says_no_change(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import tomllib

    from cocarry.recordings.reader import Recording

    dt1 = tomllib.loads(Recording(recording).config_toml)["sensor"]["dt1"]
    assert main(["replay", str(recording), "--set", f"sensor.dt1={dt1}", "--out", str(tmp_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["counterfactual"] == "no change" and not list(tmp_path.iterdir())
    assert main(["replay", str(recording), "--set", f"sensor.dt1={dt1}", "--out", str(tmp_path)]) == 0
    assert "no change" in capsys.readouterr().out


def test_not_a_recording_is_said_so_by_replay_and_grade(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "photo.mcap"
    junk.write_bytes(b"\xff\xd8\xff\xe0 not an mcap" * 10)
    assert main(["replay", str(junk)]) == 2
    assert capsys.readouterr().out.startswith("NOT A RECORDING")
    assert main(["grade", str(junk), "--out", str(tmp_path / "g")]) == 2
    assert "NOT A RECORDING" in capsys.readouterr().err


def test_a_port_in_use_is_said_without_rust_source_paths(tmp_path: Path) -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        out = subprocess.run([*COCARRY, "serve", "--listen", endpoint(port), "--no-record", "--duration", "1"],
                             capture_output=True, text=True, timeout=120, cwd=tmp_path)  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert f"cannot listen on {endpoint(port)}: the address is already in use" in out.stderr
    assert ".rs:" not in out.stderr and ".cargo" not in out.stderr and "Traceback" not in out.stderr
    assert zenoh_error("x [y at /a/b.rs:3.] at /c/d.rs:9.") == "x [y]"


def test_status_names_the_session_and_each_trainee(capsys: pytest.CaptureFixture[str]) -> None:
    from cocarry.clients.sdk import TraineeClient

    port = free_port()
    with make_server(port) as server, TraineeClient("rt", "trainee1", [endpoint(port)]) as client:
        client.join(timeout=5.0)
        client.wait_for_state(timeout=5.0)
        wait_until(lambda: server.status("rt").trainees, timeout=5, what="a status")
        assert main(["status", "rt", "--connect", endpoint(port)]) == 0
        text = capsys.readouterr().out
        assert text.startswith("session 'rt' on server test-") and "not recording" in text
        assert re.search(r"^  trainee1 \(vr_handle\): \w+", text, re.M) and re.search(r"^  trainee2 \(vr_handle\): waiting", text, re.M)
        assert main(["status", "--connect", endpoint(port), "--json"]) == 0  # every session
        doc = json.loads(capsys.readouterr().out)
        assert set(doc["sessions"]) == {"rt"} and set(doc["sessions"]["rt"]["trainees"]) == {"trainee1", "trainee2"}
        assert main(["status", "nosuch", "--connect", endpoint(port), "--timeout", "0.5"]) == 1
        assert "no answer for session 'nosuch'" in capsys.readouterr().err


def test_the_demo_names_each_trainee_and_points_to_cocarry_status(tmp_path: Path) -> None:
    port = free_port()
    out = subprocess.run(
        [*COCARRY, "demo", "--listen", endpoint(port), "--duration", "3", "--no-dashboard", "--record", str(tmp_path)],
        capture_output=True, text=True, timeout=180, cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    err = out.stderr
    assert f"status: cocarry status --connect {endpoint(port)} demo" in err and "zenoh get" not in err
    assert "trainee1: leads, moving its hand by (0.5, 0.3, 0) m over 4 s" in err
    summary = [line for line in err.splitlines() if re.match(r"cocarry demo: trainee\d: (active|waiting|stale|released),", line)]
    assert [line.split(":")[1].strip() for line in summary] == ["trainee1", "trainee2"], err
    assert "cocarry grade " in err


def test_readme_and_docs_link_only_files_in_the_repository() -> None:
    repo = Path(__file__).resolve().parents[1]
    tracked = set(subprocess.run(["git", "ls-files"], cwd=repo, capture_output=True, text=True, check=True).stdout.split())
    tracked_dirs = {str(Path(f).parent) for f in tracked} | {str(p) for f in tracked for p in Path(f).parents}
    docs = ["README.md", "docs/architecture.md", "docs/instructor.md"]
    missing = []
    for doc in docs:
        text = (repo / doc).read_text()
        links = re.findall(r"\]\(([^)#\s]+)", text)  # markdown links
        paths = re.findall(r"`((?:\.\./)?(?:server|recordings|protocol|clients|web|docs|tests)/[\w./-]+|README\.md|pyproject\.toml)`", text)
        for target in links + paths:
            if target.startswith(("http://", "https://", "mailto:")):
                continue
            rel = str((Path(doc).parent / target) if target.startswith("../") else Path(target))
            rel = str(Path(rel)).rstrip("/")
            if "*" in rel or "<" in rel:
                continue
            if rel not in tracked and rel not in tracked_dirs:
                missing.append((doc, target))
    assert not missing, missing
