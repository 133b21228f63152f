"""``cocarry security``: write a site's Zenoh credentials, access-control list and (m)TLS certificates.

Examples::

    # one router for two rooms' sessions, passwords + ACL
    cocarry security init --out site --listen tcp/0.0.0.0:7447 --connect-to tcp/router.lab:7447 \\
        --session room1=server/scenarios/antagonism.toml --session room2
    # the same over mTLS (test CA; the router certificate is valid for these names/addresses)
    cocarry security init --out site --listen tls/0.0.0.0:7447 --connect-to tls/router.lab:7447 \\
        --tls mtls --host router.lab --host 10.0.0.5 --session room1

    cocarry router --config site/router.json5
    cocarry serve  --zenoh-config site/clients/server.json5 --session room1=... --no-unknown-session-reports

Then give each trainee machine its ``site/clients/<session>.<trainee>.json5``
(it holds that trainee's password, and with mTLS points at its certificate).
``--json`` prints one JSON object (paths and user names, never passwords).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..server import security as sec


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry security``."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = sub.add_parser("init", help="write credentials, router config with ACL, client configs, certificates")
    init.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory to write (created; files holding secrets are 0600)")
    init.add_argument("--session", action="append", default=[], metavar="NAME[=CONFIG.toml]", help="a session (repeatable); default config: --trainees trainees")
    init.add_argument("--trainees", type=int, default=2, metavar="N", help="trainees of sessions given without a config (default 2)")
    init.add_argument("--listen", action="append", default=[], metavar="EP", help="router endpoint (repeatable; default tcp/127.0.0.1:7447)")
    init.add_argument("--connect-to", action="append", default=None, metavar="EP", help="endpoint clients use to reach the router (default: --listen)")
    init.add_argument("--instructor", action="append", default=None, metavar="USER", help="instructor users (default: instructor)")
    init.add_argument("--server", action="append", default=None, metavar="USER", help="server users (default: server)")
    init.add_argument("--router", action="append", default=[], metavar="USER", help="peer routers (rooms/sites) that may join this router")
    init.add_argument("--tls", choices=sec.TLS_MODES, default="none", help="none (default), tls (server certificate), mtls (client certificates too)")
    init.add_argument("--host", action="append", default=None, metavar="NAME|IP", help="names/addresses the router certificate covers (default localhost, 127.0.0.1)")
    init.add_argument("--identify-by", choices=("usernames", "cert_common_names", "both"), default="usernames",
                      help="how the ACL recognises a connection (both: password user AND certificate CN must match)")
    init.add_argument("--json", action="store_true", help="print one JSON object (paths, users; no passwords)")


def run(args: argparse.Namespace) -> int:
    """Write the site; 0 on success, 2 on bad input."""
    from ..server.runtime import SessionSpec

    try:
        specs = [SessionSpec.parse(text) for text in args.session] or [SessionSpec("demo")]
        sessions, input_rates = {}, {}
        for spec in specs:
            spec = spec if spec.config_path is not None else SessionSpec(spec.name, n_trainees=args.trainees)
            cfg, params = spec.load()
            sessions[spec.name] = cfg
            input_rates.update(sec.input_rate_limits(spec.name, cfg, params))  # the router's downsampling per trainee key
        identify = ("usernames", "cert_common_names") if args.identify_by == "both" else (args.identify_by,)
        if "cert_common_names" in identify and args.tls != "mtls":
            raise ValueError("--identify-by cert_common_names/both needs --tls mtls (only client certificates carry a CN)")
        listen = args.listen or ["tcp/127.0.0.1:7447"]
        if args.tls != "none" and not all(ep.startswith(("tls/", "quic/")) for ep in listen):
            raise ValueError(f"--tls {args.tls} needs tls/... listen endpoints only (a tcp/ endpoint would be a plaintext side door): {listen}")
        site = sec.write_site(
            args.out, sessions, listen,
            connect_to=args.connect_to,
            instructors=tuple(args.instructor or ("instructor",)),
            servers=tuple(args.server or ("server",)),
            routers=tuple(args.router),
            tls=args.tls,
            hosts=tuple(args.host or ("localhost", "127.0.0.1")),
            identify_by=identify,
            input_rates=input_rates,
        )
    except (ValueError, OSError) as exc:
        print(f"cocarry security: {exc}", file=sys.stderr)
        return 2
    summary = site.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"cocarry security: wrote {site.directory}", file=sys.stderr)
        print(f"  router:      cocarry router --config {site.router_config}", file=sys.stderr)
        for p in site.principals:
            if p.role == sec.ROLE_SERVER:
                print(f"  server:      cocarry serve --zenoh-config {site.client_configs[p.user]} --session ... --no-unknown-session-reports", file=sys.stderr)
        for user in summary["users"]:
            print(f"  {user['role']:<10} {user['user']:<28} {user['config']}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cocarry security")
    configure_parser(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
