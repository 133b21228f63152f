"""The Unity package's plain-C# part (clients/unity/Runtime), compiled with Mono's mcs and run
under mono, P/Invoking the real native library (clients/native) against a real ``cocarry serve``.

No Unity editor here: ``CocarryClient``, ``Frames`` and ``Native`` use no UnityEngine type, so they
compile and run as they are. The check program is ``clients/unity/Tests~/ClientCheck.cs``; it
prints one JSON object and the assertions are here. ``CocarryHandle`` (the MonoBehaviour) is
compiled against a stub of the UnityEngine types it uses, which checks that it compiles, not Unity.

A missing Mono (mcs, mono) is a failure that says what to install, never a skip.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from test_native_client import RELEASE, ROOT, build_native, tool
from test_sdk import cocarry_serve

UNITY = ROOT / "clients" / "unity"
PLAIN = [UNITY / "Runtime" / "Native.cs", UNITY / "Runtime" / "CocarryClient.cs", UNITY / "Runtime" / "Frames.cs"]
MONO_HINT = "run `make setup` (installs Debian's mono-mcs and mono-runtime) or `apt-get install mono-mcs mono-runtime`"


@pytest.fixture(scope="module")
def check_exe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    build_native()
    mcs = tool("mcs", MONO_HINT)
    out = tmp_path_factory.mktemp("cs") / "ClientCheck.exe"
    proc = subprocess.run([mcs, "-warnaserror", f"-out:{out}", *map(str, PLAIN), str(UNITY / "Tests~" / "ClientCheck.cs")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, f"mcs failed:\n{proc.stdout}\n{proc.stderr}"
    return out


def run_check(exe: Path, *args: str, timeout: float = 240) -> dict:
    mono = tool("mono", MONO_HINT)
    proc = subprocess.run([mono, str(exe), *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "LD_LIBRARY_PATH": str(RELEASE)})
    assert proc.returncode == 0, f"ClientCheck {args[0]} failed:\n{proc.stderr[-4000:]}"
    return json.loads(proc.stdout)


def test_plain_csharp_uses_no_unityengine() -> None:
    # (compiling them with mcs and no UnityEngine assembly, as check_exe does, is the real proof)
    for path in PLAIN:
        code = re.sub(r"//[^\n]*", "", path.read_text())
        assert "UnityEngine" not in code, f"{path.name} must stay plain C# (no UnityEngine)"


def test_monobehaviour_compiles_against_the_unityengine_surface(tmp_path: Path) -> None:
    mcs = tool("mcs", MONO_HINT)
    files = [*PLAIN, UNITY / "Runtime" / "Unity" / "CocarryHandle.cs", UNITY / "Tests~" / "UnityEngineStub.cs"]
    proc = subprocess.run([mcs, "-target:library", "-define:UNITY_5_3_OR_NEWER", "-warnaserror",
                           f"-out:{tmp_path / 'handle.dll'}", *map(str, files)], capture_output=True, text=True)
    assert proc.returncode == 0, f"CocarryHandle does not compile:\n{proc.stdout}\n{proc.stderr}"


def test_frame_conversion_in_csharp(check_exe: Path) -> None:
    out = run_check(check_exe, "frames", str(ROOT / "protocol" / "SPEC.md"))
    assert out["example_checks"] == 10  # every line pair of the worked example, both ways
    assert out["random_rotations"] == out["native_agree"] == 2000
    assert out["worst_rotation_error"] < 1e-9
    assert out["library_version"]


def test_two_trainees_from_csharp_against_a_real_server(check_exe: Path) -> None:
    with cocarry_serve("unitycs") as ep:
        out = run_check(check_exe, "live", ep, "unitycs")
    # refusals
    assert out["stranger_join"] == "Refused" and "trainee1" in out["stranger_reason"]
    assert out["bad_name_status"] == "InvalidArgument"
    # join, config, discovery
    assert out["joined"] and out["config_has_trainee2"] and out["servers"]
    assert out["grabbed"]
    # half force: trainee 1 pulls 0.1 m, each sensor sees K * 0.1 / 2 in opposite directions
    expect = out["half_expected_n"]
    assert out["half_settled"], out
    assert out["half_t1_fx"] == pytest.approx(-expect, rel=0.1)
    assert out["half_t2_fx"] == pytest.approx(expect, rel=0.1)
    assert out["half_t1_unity_fz"] == out["half_t1_fx"]  # server x is Unity z
    assert out["half_t1_sat"] == 0 and out["half_t2_sat"] == 0
    assert out["half_payload_x"] < 0  # the payload followed trainee 1
    assert out["state_has_self"] == 1 and out["state_trainees"] == 2
    # antagonism: trainee 2 (200 N limit) saturates in fx
    assert out["antagonism_saturated"], out
    assert out["anta_t2_sat"] & 1 and abs(out["anta_t2_fx"]) <= 200.0 + 1e-6
    assert out["anta_t1_fx"] < 0 < out["anta_t2_fx"]
    # round trips were measured
    assert out["latency_count"] > 0 and 0 < out["latency_p50_ms"] <= out["latency_max_ms"]
    # a bad input: refused locally, then the server's code 2 read and cleared
    assert out["local_check"] == "InvalidArgument" and "ERROR_NON_UNIT_QUATERNION" in out["local_check_message"]
    assert out["server_error_code"] == 2 and out["server_error_count"] >= 1 and out["server_error_message"]
    assert out["errors_cleared"]
    assert out["t1_wrenches"] > 0 and out["t1_rejoins"] == 0
    assert out["disposed_throws"]


def test_negotiated_wrench_rate_from_csharp(check_exe: Path) -> None:
    """CocarryClient.WrenchRateHz through the native library: a bad rate is refused before anything is
    sent, 5000 Hz (above 1 / dt) by the server naming the bound, and 90 Hz is granted the nearest whole
    number of ticks, the periodic wrenches arriving on multiples of it."""
    with cocarry_serve("unityrate") as ep:
        out = run_check(check_exe, "rate", ep, "unityrate")
    assert out["granted_before_join"] is False and out["ticks_before_join"] == 0
    for bad in ("nan", "negative", "infinite"):
        assert out[bad].startswith("InvalidArgument: ") and "finite and >= 0" in out[bad], out[bad]
    assert out["rate_after_refusals"] == 0.0
    fastest = f"{1.0 / out['dt']:g}"  # 1000 at dt = 1 ms
    assert out["too_fast"].startswith("Refused: ") and fastest in out["too_fast"] and "Hz" in out["too_fast"], out["too_fast"]
    assert out["ticks_after_refused_join"] == 0  # no Join was accepted yet
    every = round(1.0 / (out["asked_hz"] * out["dt"]))  # 11 at dt = 1 ms
    assert out["asked_hz"] == 90.0 and out["granted_every_ticks"] == every
    assert out["granted_hz"] == pytest.approx(1.0 / (every * out["dt"]))
    assert out["periodic"] >= 30, out
    assert out["periodic_off_grid"] == 0, out
