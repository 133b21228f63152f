"""Zenoh authentication, access control and TLS for a cocarry site, generated from session configs.

What it makes (all plain Zenoh 1.x configuration, verified against eclipse-zenoh 1.10):

* **Principals**: one Zenoh user per trainee (``<session>.<trainee>``), one per
  instructor dashboard, one per server process and one per peer router, each
  with a random password (:func:`make_principals`).
* **Credentials file**: the ``user:password`` dictionary a router reads from
  ``transport/auth/usrpwd/dictionary_file`` (:func:`dictionary_text`). A
  client without credentials or with a wrong password cannot open a session
  with that router at all.
* **Access control** (:func:`access_control`): the ``access_control`` block of
  the router config, ``default_permission: "deny"``, so a trainee may only

  - put its own ``cocarry/v1/<session>/<trainee>/handle`` and ``.../measured_wrench``;
  - declare its own presence token ``cocarry/v1/@presence/<session>/<trainee>``;
  - query its session's ``status`` and ``config`` and its own ``join``;
  - subscribe to (and receive) its own ``wrench`` and its session's ``state`` and ``error``.

  An instructor (dashboard) may subscribe to everything under ``cocarry/v1``,
  query every session's ``status``/``config``/``control`` and watch the
  ``@servers``/``@presence`` liveliness tokens, but cannot put any input. A
  server (or a peer router) may do everything under ``cocarry/v1``.

  The ACL runs in the router every client connects to: a denied put is
  dropped there, so it never reaches a server's physics. Rules list exact keys
  wherever possible (Zenoh matches exact keys fastest). Keys under
  ``@presence``/``@servers`` are verbatim chunks, which ``**`` does not match,
  so they are listed explicitly.
* **TLS / mTLS** (:func:`make_test_ca`, :func:`make_certificate`,
  :func:`tls_listen_fragment`, :func:`tls_connect_fragment`): a test CA and
  site certificates (``cryptography``), and the ``transport/link/tls``
  snippets for listeners (``listen_certificate``, ``listen_private_key``,
  ``enable_mtls``) and connectors (``root_ca_certificate``,
  ``connect_certificate``, ``connect_private_key``).
* :func:`write_site` writes a whole site directory: credentials, router
  config, one client config per principal (for ``cocarry serve
  --zenoh-config``, dashboards and trainee machines), certificates.

Config dicts are plain JSON (valid JSON5); :func:`zenoh_config` turns one into
a ``zenoh.Config``.
"""

from __future__ import annotations

import copy
import datetime
import ipaddress
import json
import os
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..protocol import keys

ROLE_TRAINEE = "trainee"
ROLE_INSTRUCTOR = "instructor"
ROLE_SERVER = "server"
ROLE_ROUTER = "router"
ROLES = (ROLE_TRAINEE, ROLE_INSTRUCTOR, ROLE_SERVER, ROLE_ROUTER)

# Every ACL message type of Zenoh 1.x (from the config parser's own error message).
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
IDENTITIES = ("usernames", "cert_common_names")

ALL_COCARRY = f"{keys.PREFIX}/**"
ALL_PRESENCE = f"{keys.PREFIX}/{keys.PRESENCE_CHUNK}/**"
ALL_SERVER_TOKENS = f"{keys.PREFIX}/{keys.SERVERS_CHUNK}/**"
ALL_BENCH = f"{keys.PREFIX}/@bench/**"


@dataclass(frozen=True)
class Principal:
    """One Zenoh identity of a site: a user name, its password and what it may do."""

    user: str
    password: str
    role: str
    session: str | None = None  # trainees only
    trainee: str | None = None  # trainees only

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {', '.join(ROLES)}, got {self.role!r}")
        # ':' separates user and password in the dictionary file; whitespace would be trimmed away
        for what, value in (("user", self.user), ("password", self.password)):
            if not value or ":" in value or any(c.isspace() for c in value):
                raise ValueError(f"{what} {value!r} must be non-empty, without ':' or whitespace")
        if self.role == ROLE_TRAINEE:
            if self.session is None or self.trainee is None:
                raise ValueError(f"trainee principal {self.user!r} needs a session and a trainee name")
            keys.check_name(self.session, "session")
            keys.check_name(self.trainee, "trainee")

    def public(self) -> dict[str, Any]:
        """Everything but the password (for listings)."""
        return {"user": self.user, "role": self.role, "session": self.session, "trainee": self.trainee}


def trainee_user(session: str, trainee: str) -> str:
    """The Zenoh user name of a trainee: ``<session>.<trainee>``."""
    return f"{keys.check_name(session, 'session')}.{keys.check_name(trainee, 'trainee')}"


def new_password(n_bytes: int = 18) -> str:
    """A random URL-safe password (``secrets``; ``n_bytes`` of entropy)."""
    return secrets.token_urlsafe(n_bytes)


def trainee_names(cfg: Any) -> tuple[str, ...]:
    """Trainee names of a SessionConfig (or of anything with ``.trainees[i].name``)."""
    return tuple(t.name for t in cfg.trainees)


INPUT_DOWNSAMPLE_FACTOR = 8.0
"""Zenoh's downsampling lets a trainee key through at this × the session's rate limit (3 × 90 Hz for a VR
trainee: 2,160 Hz). It drops the excess in Zenoh, before any Python runs, with a minimum interval per key:
the session's own token bucket (which counts what it refuses) stays the rule below it, and a burst of
honest poses bunched closer than 1/2,160 s is all that it could ever drop."""


def input_rate_limits(session: str, cfg: Any, params: Any = None) -> dict[str, float]:
    """Each input key of ``session`` (handle of a VR trainee, measured_wrench of a real robot) -> the most
    messages a second Zenoh lets through (:data:`INPUT_DOWNSAMPLE_FACTOR` × the session's limit)."""
    if params is None:
        from .config import CoreParams

        params = CoreParams()
    out: dict[str, float] = {}
    for t in cfg.trainees:
        if t.role == "real":
            out[keys.measured_wrench_key(session, t.name)] = INPUT_DOWNSAMPLE_FACTOR * params.rate_limit_factor * params.real_nominal_rate_hz
        else:
            out[keys.handle_key(session, t.name)] = INPUT_DOWNSAMPLE_FACTOR * params.rate_limit_factor * params.nominal_rate_hz
    return out


def input_interceptors(rates: Mapping[str, float], size_limit: int | None = None, rule_id: str = "cocarry-inputs") -> dict[str, Any]:
    """Zenoh ingress interceptors for trainee inputs: ``downsampling`` one rule per input key (``rates``: key
    -> Hz) and, with ``size_limit``, a ``low_pass_filter`` dropping input puts bigger than that many bytes
    (at a router: the server never sees them, so it cannot count them; keep it above codec.MAX_MESSAGE_BYTES
    so that the oversized inputs a server counts still reach it)."""
    conf: dict[str, Any] = {}
    if rates:
        conf["downsampling"] = [{
            "id": rule_id, "flows": ["ingress"], "messages": ["put"],
            "rules": [{"key_expr": key, "freq": float(freq)} for key, freq in sorted(rates.items())],
        }]  # fmt: skip
        if size_limit is not None:
            conf["low_pass_filter"] = [{
                "id": f"{rule_id}-size", "flows": ["ingress"], "messages": ["put"], "key_exprs": sorted(rates), "size_limit": int(size_limit),
            }]  # fmt: skip
    return conf


def make_principals(
    sessions: Mapping[str, Any],
    instructors: Sequence[str] = ("instructor",),
    servers: Sequence[str] = ("server",),
    routers: Sequence[str] = (),
    password: Any = new_password,
) -> tuple[Principal, ...]:
    """Principals for ``sessions`` (name -> SessionConfig): every trainee, plus the given instructors, servers, routers.

    ``password`` is called with no argument for each principal (tests pass a
    deterministic one). Raises ValueError on duplicate user names.
    """
    out: list[Principal] = []
    for session, cfg in sessions.items():
        for trainee in trainee_names(cfg):
            out.append(Principal(trainee_user(session, trainee), password(), ROLE_TRAINEE, session, trainee))
    for role, users in ((ROLE_INSTRUCTOR, instructors), (ROLE_SERVER, servers), (ROLE_ROUTER, routers)):
        out.extend(Principal(user, password(), role) for user in users)
    seen: set[str] = set()
    for p in out:
        if p.user in seen:
            raise ValueError(f"user name {p.user!r} is used twice; rename a session, trainee or role user")
        seen.add(p.user)
    return tuple(out)


def dictionary_text(principals: Iterable[Principal]) -> str:
    """The usrpwd dictionary file: one ``user:password`` line per principal."""
    return "".join(f"{p.user}:{p.password}\n" for p in principals)


def write_private(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` readable by the owner only (0600), creating parent directories."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # also when the file already existed with wider rights
    return path


# ---- access control ---------------------------------------------------------------------
def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(key_exprs)}


def _trainee_rules(p: Principal) -> list[dict[str, Any]]:
    s, t = p.session, p.trainee
    assert s is not None and t is not None
    inputs = [keys.handle_key(s, t), keys.measured_wrench_key(s, t)]
    reads = [keys.wrench_key(s, t), keys.state_key(s), keys.error_key(s)]
    queries = [keys.status_key(s), keys.config_key(s), keys.join_key(s, t)]
    u = p.user
    return [
        _rule(f"{u}/in/put", "ingress", ["put"], inputs),
        _rule(f"{u}/in/token", "ingress", ["liveliness_token"], [keys.presence_key(s, t)]),
        _rule(f"{u}/in/query", "ingress", ["query"], queries),
        _rule(f"{u}/in/subscribe", "ingress", ["declare_subscriber"], reads),
        _rule(f"{u}/out/data", "egress", ["put"], reads),
        _rule(f"{u}/out/reply", "egress", ["reply"], queries),
    ]


def _instructor_rules() -> list[dict[str, Any]]:
    queries = [f"{keys.PREFIX}/*/{leaf}" for leaf in (keys.STATUS, keys.CONFIG, keys.CONTROL)]
    tokens = [ALL_SERVER_TOKENS, ALL_PRESENCE]
    return [
        _rule("instructor/in/subscribe", "ingress", ["declare_subscriber"], [ALL_COCARRY]),
        _rule("instructor/in/query", "ingress", ["query"], queries),
        _rule("instructor/in/liveliness", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], tokens),
        _rule("instructor/out/data", "egress", ["put", "delete"], [ALL_COCARRY]),
        _rule("instructor/out/reply", "egress", ["reply"], queries + tokens),
        _rule("instructor/out/liveliness", "egress", ["liveliness_token"], tokens),
    ]


def _full_rules(role: str) -> list[dict[str, Any]]:
    everything = [ALL_COCARRY, ALL_PRESENCE, ALL_SERVER_TOKENS, ALL_BENCH]
    return [_rule(f"{role}/all/{flow}", flow, ALL_MESSAGES, everything) for flow in ("ingress", "egress")]


def _declarations_rule() -> dict[str, Any]:
    # A client learns where subscribers/queryables are from the declarations its
    # router forwards (its publishers and gets are routed by them). Letting every
    # authenticated client see cocarry declarations leaks only key names, never data.
    return _rule("clients/out/declarations", "egress", ["declare_subscriber", "declare_queryable"], [ALL_COCARRY])


def access_control(principals: Sequence[Principal], identify_by: Sequence[str] = ("usernames",)) -> dict[str, Any]:
    """The ``access_control`` config block (default deny) for ``principals``.

    ``identify_by``: how a connecting instance is matched to a principal: by
    its usrpwd ``usernames``, by its mTLS certificate's ``cert_common_names``
    (the certificate's CN must be the user name), or both (both must match).
    """
    ident = tuple(identify_by)
    if not ident or any(i not in IDENTITIES for i in ident):
        raise ValueError(f"identify_by must be a non-empty subset of {IDENTITIES}, got {ident}")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    by_role: dict[str, list[str]] = {}
    for p in principals:
        subject_id = f"subject/{p.user}"
        subjects.append({"id": subject_id, **{i: [p.user] for i in ident}})
        by_role.setdefault(p.role, []).append(subject_id)
        if p.role == ROLE_TRAINEE:
            own = _trainee_rules(p)
            rules.extend(own)
            policies.append({"id": f"policy/{p.user}", "rules": [r["id"] for r in own], "subjects": [subject_id]})
    shared: dict[str, list[dict[str, Any]]] = {
        ROLE_INSTRUCTOR: _instructor_rules(),
        ROLE_SERVER: _full_rules(ROLE_SERVER),
        ROLE_ROUTER: _full_rules(ROLE_ROUTER),
    }
    for role, role_rules in shared.items():
        if role in by_role:
            rules.extend(role_rules)
            policies.append({"id": f"policy/{role}", "rules": [r["id"] for r in role_rules], "subjects": by_role[role]})
    clients = by_role.get(ROLE_TRAINEE, []) + by_role.get(ROLE_INSTRUCTOR, [])
    if clients:
        decl = _declarations_rule()
        rules.append(decl)
        policies.append({"id": "policy/clients-declarations", "rules": [decl["id"]], "subjects": clients})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# ---- config dicts -----------------------------------------------------------------------
def merge(base: Mapping[str, Any], *overlays: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of config dicts (later wins; nested dicts merged, everything else replaced)."""
    out = copy.deepcopy(dict(base))
    for overlay in overlays:
        for key, value in overlay.items():
            if isinstance(value, Mapping) and isinstance(out.get(key), dict):
                out[key] = merge(out[key], value)
            else:
                out[key] = copy.deepcopy(value)
    return out


def usrpwd_fragment(user: str, password: str) -> dict[str, Any]:
    """Credentials a connecting instance presents (``transport/auth/usrpwd``)."""
    return {"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}


def router_config(
    listen: Sequence[str],
    connect: Sequence[str] = (),
    dictionary_file: Path | str | None = None,
    acl: Mapping[str, Any] | None = None,
    tls: Mapping[str, Any] | None = None,
    credentials: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """A router config: endpoints, optional usrpwd dictionary, ACL, TLS fragment and own credentials (router-to-router)."""
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
    }
    if dictionary_file is not None:
        conf = merge(conf, {"transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}}})
    if credentials is not None:
        conf = merge(conf, usrpwd_fragment(*credentials))
    if acl is not None:
        conf["access_control"] = dict(acl)
    if tls is not None:
        conf = merge(conf, tls)
    return conf


def client_config(
    connect: Sequence[str],
    mode: str = "client",
    credentials: tuple[str, str] | None = None,
    tls: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A client/peer config connecting to ``connect`` with optional credentials and TLS fragment."""
    if mode not in ("client", "peer"):
        raise ValueError(f"mode must be client or peer, got {mode!r}")
    conf: dict[str, Any] = {
        "mode": mode,
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    if credentials is not None:
        conf = merge(conf, usrpwd_fragment(*credentials))
    if tls is not None:
        conf = merge(conf, tls)
    return conf


def dump_json5(conf: Mapping[str, Any]) -> str:
    """A config dict as text Zenoh reads (JSON is valid JSON5)."""
    return json.dumps(conf, indent=2) + "\n"


def zenoh_config(conf: Mapping[str, Any]) -> Any:
    """A ``zenoh.Config`` from a config dict (ValueError naming Zenoh's complaint)."""
    import zenoh

    try:
        return zenoh.Config.from_json5(json.dumps(conf))
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
        raise ValueError(f"invalid Zenoh config: {exc}") from exc


# ---- TLS --------------------------------------------------------------------------------
@dataclass(frozen=True)
class CertFiles:
    """A PEM certificate and its PEM (PKCS#8) private key on disk."""

    certificate: Path
    private_key: Path


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.timezone.utc)


def _write_key_and_cert(out_dir: Path, stem: str, key: Any, cert: Any) -> CertFiles:
    from cryptography.hazmat.primitives import serialization

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    key_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    key_path = write_private(out_dir / f"{stem}.key.pem", key_pem.decode())
    cert_path = out_dir / f"{stem}.cert.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return CertFiles(certificate=cert_path, private_key=key_path)


def make_test_ca(out_dir: Path, common_name: str = "cocarry test CA", stem: str = "ca", days: int = 30) -> CertFiles:
    """A self-signed CA (ECDSA P-256) for a site or a test; not for production key management."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                key_encipherment=False, data_encipherment=False, key_agreement=False, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return _write_key_and_cert(out_dir, stem, key, cert)


def make_certificate(
    ca: CertFiles,
    out_dir: Path,
    common_name: str,
    dns_names: Sequence[str] = ("localhost",),
    ip_addresses: Sequence[str] = ("127.0.0.1",),
    stem: str | None = None,
    days: int = 30,
) -> CertFiles:
    """A leaf certificate signed by ``ca`` for server and client auth (SANs: ``dns_names`` + ``ip_addresses``).

    With mTLS and ``identify_by=("cert_common_names",)`` the ACL matches the
    connecting instance by ``common_name``: use the principal's user name.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_cert = x509.load_pem_x509_certificate(Path(ca.certificate).read_bytes())
    ca_key = serialization.load_pem_private_key(Path(ca.private_key).read_bytes(), password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = [x509.DNSName(d) for d in dns_names]
    sans += [x509.IPAddress(ipaddress.ip_address(ip)) for ip in ip_addresses]
    if not sans:
        raise ValueError("a certificate needs at least one DNS name or IP address (rustls checks SANs, not the CN)")
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_cert.public_key()),  # type: ignore[arg-type]
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]
    )
    return _write_key_and_cert(out_dir, stem or common_name, key, cert)


def tls_listen_fragment(ca: CertFiles, cert: CertFiles, mtls: bool = False) -> dict[str, Any]:
    """``transport/link/tls`` of a TLS listener (a router); with ``mtls`` it demands a client certificate from ``ca``."""
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(ca.certificate),
                    "listen_certificate": str(cert.certificate),
                    "listen_private_key": str(cert.private_key),
                    "enable_mtls": bool(mtls),
                }
            }
        }
    }


def tls_connect_fragment(ca: CertFiles, cert: CertFiles | None = None) -> dict[str, Any]:
    """``transport/link/tls`` of a connecting instance: trust ``ca``; present ``cert`` (needed for mTLS)."""
    tls: dict[str, Any] = {"root_ca_certificate": str(ca.certificate)}
    if cert is not None:
        tls["connect_certificate"] = str(cert.certificate)
        tls["connect_private_key"] = str(cert.private_key)
        tls["enable_mtls"] = True
    return {"transport": {"link": {"tls": tls}}}


# ---- a whole site -----------------------------------------------------------------------
TLS_MODES = ("none", "tls", "mtls")


@dataclass(frozen=True)
class Site:
    """What :func:`write_site` wrote."""

    directory: Path
    principals: tuple[Principal, ...]
    dictionary_file: Path
    router_config: Path
    client_configs: dict[str, Path]  # user -> client config file
    ca: CertFiles | None = None

    def principal(self, user: str) -> Principal:
        return next(p for p in self.principals if p.user == user)

    def summary(self) -> dict[str, Any]:
        return {
            "directory": str(self.directory),
            "dictionary_file": str(self.dictionary_file),
            "router_config": str(self.router_config),
            "ca_certificate": str(self.ca.certificate) if self.ca else None,
            "users": [{**p.public(), "config": str(self.client_configs[p.user])} for p in self.principals],
        }


def write_site(
    directory: Path,
    sessions: Mapping[str, Any],
    listen: Sequence[str],
    connect_to: Sequence[str] | None = None,
    instructors: Sequence[str] = ("instructor",),
    servers: Sequence[str] = ("server",),
    routers: Sequence[str] = (),
    tls: str = "none",
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    identify_by: Sequence[str] = ("usernames",),
    password: Any = new_password,
    input_rates: Mapping[str, float] | None = None,
) -> Site:
    """Write a site's security files into ``directory``.

    * ``credentials.txt`` (0600): the router's usrpwd dictionary;
    * ``router.json5``: router on ``listen`` with usrpwd, the ACL, (``tls``
      ``"tls"``/``"mtls"``) TLS, and Zenoh's ingress downsampling per trainee input key
      (:func:`input_interceptors`, ``input_rates``: key -> Hz, default :func:`input_rate_limits`) with a
      low-pass size filter at twice ``codec.MAX_MESSAGE_BYTES``;
    * ``clients/<user>.json5`` (0600, holds the password): one per principal,
      connecting to ``connect_to`` (default: ``listen``) in client mode (servers
      included; a router principal gets a router config that connects here);
    * ``tls/``: the test CA, the router's certificate and (mTLS) one client
      certificate per principal whose CN is its user name.

    ``hosts``: DNS names / IP addresses the router certificate is valid for.
    """
    if tls not in TLS_MODES:
        raise ValueError(f"tls must be one of {', '.join(TLS_MODES)}, got {tls!r}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    principals = make_principals(sessions, instructors, servers, routers, password)
    dictionary_file = write_private(directory / "credentials.txt", dictionary_text(principals))
    ca: CertFiles | None = None
    listen_tls: dict[str, Any] | None = None
    client_certs: dict[str, CertFiles] = {}
    if tls != "none":
        tls_dir = directory / "tls"
        ca = make_test_ca(tls_dir, common_name=f"cocarry site CA ({directory.name})")
        dns = [h for h in hosts if not _is_ip(h)]
        ips = [h for h in hosts if _is_ip(h)]
        router_cert = make_certificate(ca, tls_dir, "cocarry-router", dns_names=dns, ip_addresses=ips, stem="router")
        listen_tls = tls_listen_fragment(ca, router_cert, mtls=(tls == "mtls"))
        if tls == "mtls":
            for p in principals:
                client_certs[p.user] = make_certificate(ca, tls_dir / "clients", p.user, dns_names=(), ip_addresses=("127.0.0.1",))
    acl = access_control(principals, identify_by)
    router_path = directory / "router.json5"
    if input_rates is None:
        input_rates = {k: v for name, cfg in sessions.items() for k, v in input_rate_limits(name, cfg).items()}
    from ..protocol import codec

    router = merge(router_config(listen, dictionary_file=dictionary_file.resolve(), acl=acl, tls=listen_tls),
                   input_interceptors(input_rates, size_limit=2 * codec.MAX_MESSAGE_BYTES))
    router_path.write_text(dump_json5(router))
    endpoints = list(connect_to) if connect_to is not None else list(listen)
    client_configs: dict[str, Path] = {}
    for p in principals:
        frag = tls_connect_fragment(ca, client_certs.get(p.user)) if ca is not None else None
        if p.role == ROLE_ROUTER:  # a room/site router joining this one: listens on its own endpoints (edit them)
            conf = router_config([], connect=endpoints, credentials=(p.user, p.password), tls=frag)
        else:
            # Servers too run in client mode behind a router: measured with zenoh 1.10, a *peer*
            # attached to a router never gets answers to liveliness queries for tokens of other
            # peers on that router, so a duplicate server would not see the session's owner.
            conf = client_config(endpoints, "client", (p.user, p.password), frag)
        client_configs[p.user] = write_private(directory / "clients" / f"{p.user}.json5", dump_json5(conf))
    return Site(directory, principals, dictionary_file, router_path, client_configs, ca)


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return False
