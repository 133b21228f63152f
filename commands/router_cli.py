"""``cocarry router``: a Zenoh router (a Python Zenoh session in router mode) for tests and small sites.

Servers (``cocarry serve --connect EP``), trainees and dashboards connect to
it instead of to one server; several routers connect to each other with
``--connect`` (one per room / site). Large sites run ``zenohd`` with the same
JSON5 config instead (docs/deployment.md).

Examples::

    cocarry router                                        # tcp/127.0.0.1:7447
    cocarry router --listen tcp/0.0.0.0:7447 --connect tcp/hq.example:7447
    cocarry router --config site/router.json5             # from `cocarry security init`

Once listening it prints one line on stdout (with ``--json``: one JSON object
``{"zid", "mode", "listen", "connect", "locators", "config", "access_control",
"usrpwd", "tls"}``) so scripts can wait for it. SIGINT/SIGTERM close the
session and exit 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry router``."""
    parser.description = (
        "Run a Zenoh router: cocarry servers, trainees and dashboards connect to it (and routers to each other). "
        f"Default: listen on {DEFAULT_ROUTER_LISTEN}, multicast scouting off."
    )
    parser.add_argument("--listen", action="append", default=[], metavar="EP", help="endpoint to listen on (repeatable; overrides the config's list)")
    parser.add_argument("--connect", action="append", default=[], metavar="EP", help="another router to connect to (repeatable; overrides the config's list)")
    parser.add_argument("--config", type=Path, metavar="FILE", help="Zenoh JSON5 config (e.g. router.json5 of `cocarry security init`: usrpwd, ACL, TLS)")
    parser.add_argument("--adminspace", action="store_true", help="enable Zenoh's admin space (lets the router report its real locators, e.g. for port 0)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--json", action="store_true", help="print one JSON object describing the running router on stdout")


def _json_list(items: list[str]) -> str:
    return json.dumps(list(items))


def build_config(args: argparse.Namespace) -> zenoh.Config:
    """The router's zenoh.Config (ValueError naming the problem)."""
    if args.config is not None:
        try:
            conf = zenoh.Config.from_file(str(args.config))
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
            raise ValueError(f"zenoh config {args.config}: {exc}") from exc
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", _json_list([DEFAULT_ROUTER_LISTEN]))
    try:
        conf.insert_json5("mode", '"router"')
        if args.listen:
            conf.insert_json5("listen/endpoints", _json_list(args.listen))
        if args.connect:
            conf.insert_json5("connect/endpoints", _json_list(args.connect))
        if args.adminspace:
            conf.insert_json5("adminspace/enabled", "true")
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"bad endpoint: {exc}") from exc
    return conf


def _get(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # noqa: BLE001 - absent keys
        return None


def _endpoints(value: Any) -> list[str]:
    """Endpoint lists are either a list or a per-mode dict in Zenoh configs."""
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(v) for v in value or []]


def _locators(session: zenoh.Session) -> list[str]:
    """The router's real locators from its admin space (empty when the admin space is off)."""
    zid = str(session.info.zid())
    try:
        for reply in session.get(f"@/{zid}/router", timeout=1.0):
            if reply.ok is not None:
                return [str(x) for x in json.loads(reply.ok.payload.to_string()).get("locators", [])]
    except Exception:  # noqa: BLE001 - admin space disabled or denied
        pass
    return []


def describe(session: zenoh.Session, conf: zenoh.Config, config_path: Path | None) -> dict[str, Any]:
    """What is running: zid, endpoints, and which security features the config turns on."""
    tls = _get(conf, "transport/link/tls") or {}
    usrpwd = _get(conf, "transport/auth/usrpwd") or {}
    acl = _get(conf, "access_control") or {}
    admin = (_get(conf, "adminspace") or {}).get("enabled", False)
    return {
        "zid": str(session.info.zid()),
        "mode": "router",
        "listen": _endpoints(_get(conf, "listen/endpoints")),
        "connect": _endpoints(_get(conf, "connect/endpoints")),
        "locators": _locators(session) if admin else [],
        "config": str(config_path) if config_path else None,
        "access_control": bool(acl.get("enabled")),
        "usrpwd": bool(usrpwd.get("dictionary_file")),
        "tls": bool(tls.get("listen_certificate")),
        "mtls": bool(tls.get("enable_mtls")),
    }


def run(args: argparse.Namespace) -> int:
    """Run the router until a signal or ``--duration``; 0 on a clean stop."""
    try:
        conf = build_config(args)
    except ValueError as exc:
        print(f"cocarry router: {exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"cocarry router: cannot start ({exc}); is the port already in use, or a certificate path wrong?", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        info = describe(session, conf, args.config)
        if args.json:
            print(json.dumps(info), flush=True)
        else:
            extras = [name for name in ("usrpwd", "access_control", "tls", "mtls") if info[name]]
            where = ", ".join(info["locators"] or info["listen"]) or "(nothing)"
            print(
                f"cocarry router: zid {info['zid']} listening on {where}"
                + (f"; connecting to {', '.join(info['connect'])}" if info["connect"] else "")
                + (f"; security: {', '.join(extras)}" if extras else "; security: none (loopback/trusted network only)"),
                flush=True,
            )
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic())))
    finally:
        try:
            session.close()
        except zenoh.ZError:
            pass
    print("cocarry router: stopped", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cocarry router")
    configure_parser(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
