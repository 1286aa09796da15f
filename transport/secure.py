"""The secure deployment profile: a site's certificates, passwords, access-control list and Zenoh files.

One call (``smart-client secure-site``, ``make certs``) writes a *site directory*::

    ca.pem ca.key                     the site's certificate authority (keep ca.key offline after this)
    router.pem router.key             the router's TLS identity; its names are the --host values
    <principal>.pem <principal>.key   one mTLS client certificate per principal, common name = principal
    credentials.txt                   user:password per principal, read by the router only
    router.json5                      smart-server with its embedded router: TLS + mTLS + usrpwd + ACL
    server.json5                      smart-server as a client of a separate router (same ACL there)
    <principal>.json5                 each scanner and navigation client's Zenoh file

and every command takes its file with ``--zenoh-config`` (``-l``/``-e`` still override the endpoints). Every
principal is authenticated twice: by its certificate's common name (mTLS) and by its user name and password;
the ACL names both, so a stolen key without the password (or the reverse) gets nothing. Plain TCP is refused
(``transport/link/protocols`` is ``["tls"]``).

What each principal may do is :func:`access_control`; what it takes is in the project README ("Security").
Certificates are made with the ``openssl`` command (OpenSSL 1.1.1 or later), so nothing beyond the standard
library is imported here.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROUTER_CERT = "router"
SERVER = "server"
# Topics the server publishes (images are images/<kind>); everything a navigation client may read.
OUTPUT_TOPICS = ("poses", "images/*", "metrics", "events")
# Where the server publishes the events of scanner ids it keeps no namespace for (those it refused): the
# server's ``SHARED_NAMESPACE``. A refused scanner must be able to read why.
SHARED_EVENTS = "_server/events"
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


class SecureSiteError(RuntimeError):
    """A site cannot be written: a bad principal name, openssl missing or failing."""


@dataclass(frozen=True)
class SitePlan:
    """Who is on a site and where the router is.

    Parameters
    ----------
    scanners : tuple of str
        Scanner principals. Each is also the scanner id of its key namespace (``<prefix>/<scanner>/...``),
        so a scanner can publish only into its own namespace.
    navigation : tuple of str
        Read-only principals (navigation systems, displays, recorders).
    hosts : tuple of str
        DNS names and IP addresses of the router, written into its certificate; clients connect to the
        first one and check the certificate against it.
    port : int
        TLS port of the router.
    prefix : str
        Key prefix (``smart``).
    server : str
        The tracking server's principal (used when it connects to a separate router).
    days : int
        Validity of the principals' and router's certificates; the CA gets ten times as long.
    """

    scanners: tuple[str, ...] = ("scanner-1",)
    navigation: tuple[str, ...] = ("navigation-1",)
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1")
    port: int = 7447
    prefix: str = "smart"
    server: str = SERVER
    days: int = 365
    passwords: dict[str, str] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        names = [*self.scanners, *self.navigation, self.server]
        for name in names:
            if not isinstance(name, str) or not _NAME.match(name):
                raise SecureSiteError(f"principal {name!r} must use only letters, digits, '_', '.', '-'")
        if len(set(names)) != len(names) or ROUTER_CERT in names:
            raise SecureSiteError(f"principal names must be distinct and not {ROUTER_CERT!r}: {names}")
        if not self.hosts:
            raise SecureSiteError("at least one router host name or address is needed")
        for chunk in self.prefix.split("/"):
            if not _NAME.match(chunk):
                raise SecureSiteError(f"prefix chunk {chunk!r} must use only letters, digits, '_', '.', '-'")

    @property
    def principals(self) -> tuple[str, ...]:
        return (*self.scanners, *self.navigation, self.server)

    @property
    def listen_endpoint(self) -> str:
        return f"tls/{_endpoint_host(self.hosts[0])}:{self.port}"


def _endpoint_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "messages": messages, "flows": flows, "key_exprs": key_exprs}


def access_control(plan: SitePlan) -> dict:
    """The router's ``access_control`` section: default deny, one allow-list per principal.

    *Ingress* is what a principal sends to the router, *egress* what the router forwards to it. Each role
    gets exactly what the project's own commands need (found by running them with the ACL's trace log):

    - a scanner sends ``put`` on its own ``header`` and ``lines``, plus what the header's AdvancedPublisher
      declares under ``header/@adv/**`` (a cache queryable and its replies, a liveliness token); it queries
      its own ``status`` and ``alive`` and may read its own outputs (a console) and ``<prefix>/_server/events``,
      where the server says why it refused a header. It receives the server's
      subscriptions to its input, history queries for its header, status replies and the ``alive`` token.
    - the server (only when it is a client of a separate router: the embedded router *is* the server, and
      the ACL applies to remote principals only) puts outputs, answers ``status``, holds ``alive``,
      subscribes to every scanner's input and queries the header caches.
    - a navigation client subscribes to outputs and queries ``status`` and ``alive``; it may send nothing
      else: no ``put`` anywhere, no queryable, no liveliness token.
    """
    p = plan.prefix
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def subject(principal: str) -> str:
        sid = f"principal:{principal}"
        subjects.append({"id": sid, "cert_common_names": [principal], "usernames": [principal]})
        return sid

    for sc in plan.scanners:
        ns = f"{p}/{sc}"
        adv = f"{ns}/header/@adv/**"
        # ':' cannot occur in a principal name, so rule ids of different principals never collide.
        rid = f"scanner:{sc}"
        first = len(rules)
        # What the router forwards to the scanner carries the server's key expressions, which may cover
        # every scanner (``smart/*/lines``): harmless to see, and without them the scanner's publishers
        # would think nobody listens and send nothing.
        server_side = [f"{p}/*/header", f"{p}/*/lines", f"{ns}/header", f"{ns}/lines"]
        server_adv = [f"{p}/*/header/@adv/**", adv]
        # Its own outputs, and the shared events: those of a refused header (session_refused) go there.
        own_outputs = [f"{ns}/{t}" for t in OUTPUT_TOPICS] + [f"{p}/{SHARED_EVENTS}"]
        rules += [
            _rule(f"{rid}:publish", ["put"], ["ingress"], [f"{ns}/header", f"{ns}/lines"]),
            # The header's AdvancedPublisher: a cache queryable and a liveliness token under header/@adv,
            # replying to history queries with the header sample itself.
            _rule(
                f"{rid}:header-cache",
                ["declare_queryable", "liveliness_token", "reply"],
                ["ingress"],
                [adv, f"{ns}/header"],
            ),
            _rule(
                f"{rid}:header-cache-in",
                ["query", "declare_subscriber", "declare_liveliness_subscriber"],
                ["egress"],
                server_adv,
            ),
            _rule(f"{rid}:input-interest", ["declare_subscriber"], ["egress"], server_side),
            _rule(
                f"{rid}:ask",
                ["query", "liveliness_query", "declare_liveliness_subscriber"],
                ["ingress"],
                [f"{ns}/status", f"{ns}/alive"],
            ),
            _rule(
                f"{rid}:answers",
                ["reply", "liveliness_token", "declare_queryable"],
                ["egress"],
                [f"{ns}/status", f"{ns}/alive", f"{p}/*/status", f"{p}/*/alive"],
            ),
            _rule(f"{rid}:read-own", ["declare_subscriber"], ["ingress"], own_outputs),
            _rule(f"{rid}:read-own-in", ["put"], ["egress"], own_outputs),
        ]
        policies.append({"id": f"policy:{rid}", "subjects": [subject(sc)], "rules": [r["id"] for r in rules[first:]]})

    outputs = [f"{p}/*/{t}" for t in OUTPUT_TOPICS]
    asks = [f"{p}/*/status", f"{p}/*/alive"]
    inputs = [f"{p}/*/header", f"{p}/*/lines"]
    advs = [f"{p}/*/header/@adv/**"]
    first = len(rules)
    rules += [
        _rule("server:publish", ["put"], ["ingress"], outputs),
        _rule("server:answer", ["declare_queryable", "reply", "liveliness_token"], ["ingress"], asks),
        _rule(
            "server:asked",
            ["query", "liveliness_query", "declare_liveliness_subscriber", "declare_subscriber"],
            ["egress"],
            asks + outputs,
        ),
        _rule("server:subscribe", ["declare_subscriber"], ["ingress"], inputs),
        _rule("server:receive", ["put"], ["egress"], inputs),
        _rule(
            "server:history",
            ["query", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            ["ingress"],
            advs,
        ),
        _rule("server:history-in", ["reply", "liveliness_token", "declare_queryable"], ["egress"], advs + inputs),
    ]
    policies.append(
        {"id": "policy:server", "subjects": [subject(plan.server)], "rules": [r["id"] for r in rules[first:]]}
    )
    first = len(rules)
    rules += [
        _rule("navigation:read", ["declare_subscriber"], ["ingress"], outputs),
        _rule("navigation:read-in", ["put"], ["egress"], outputs),
        _rule("navigation:ask", ["query", "liveliness_query", "declare_liveliness_subscriber"], ["ingress"], asks),
        _rule("navigation:answers", ["reply", "liveliness_token", "declare_queryable"], ["egress"], asks),
    ]
    if plan.navigation:
        policies.append(
            {
                "id": "policy:navigation",
                "subjects": [subject(n) for n in plan.navigation],
                "rules": [r["id"] for r in rules[first:]],
            }
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _tls_common(site: Path) -> dict:
    return {
        "root_ca_certificate": str(site / "ca.pem"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def _base(mode: str) -> dict:
    # timestamping: the header's AdvancedPublisher needs it; a --zenoh-config file is taken as it is.
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "timestamping": {"enabled": True},
    }


def router_config(plan: SitePlan, site: Path, listen: str | None = None) -> dict:
    """Zenoh config of the router (smart-server's embedded one, or a separate router) enforcing the ACL.

    ``site`` is the site directory as the router will see it (its file paths are written as given).
    """
    site = Path(site)
    conf = _base("router")
    conf["listen"] = {"endpoints": [listen or plan.listen_endpoint]}
    tls = _tls_common(site)
    tls.update(listen_private_key=str(site / f"{ROUTER_CERT}.key"), listen_certificate=str(site / f"{ROUTER_CERT}.pem"))
    conf["transport"] = {
        "link": {"protocols": ["tls"], "tls": tls},
        "auth": {"usrpwd": {"dictionary_file": str(site / "credentials.txt")}},
    }
    conf["access_control"] = access_control(plan)
    return conf


def client_config(plan: SitePlan, site: Path, principal: str, password: str, connect: str | None = None) -> dict:
    """Zenoh config of one principal: a client of the router, with its certificate and password."""
    site = Path(site)
    conf = _base("client")
    host = _endpoint_host(plan.hosts[0])
    conf["connect"] = {"endpoints": [connect or f"tls/{host}:{plan.port}"], "timeout_ms": 10000}
    tls = _tls_common(site)
    tls.update(connect_private_key=str(site / f"{principal}.key"), connect_certificate=str(site / f"{principal}.pem"))
    conf["transport"] = {
        "link": {"protocols": ["tls"], "tls": tls},
        "auth": {"usrpwd": {"user": principal, "password": password}},
    }
    return conf


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise SecureSiteError("the openssl command is needed to make certificates; install OpenSSL")
    done = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SecureSiteError(f"openssl {args[0]} failed ({done.returncode}): {done.stderr.strip()}")


def _new_key_and_csr(name: str, cwd: Path) -> None:
    # ECDSA P-256: small, fast, and accepted by rustls (Zenoh's TLS).
    _openssl(
        "req",
        "-new",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.csr",
        "-subj",
        f"/CN={name}",
        cwd=cwd,
    )


def _sign(name: str, days: int, extensions: str, cwd: Path) -> None:
    (cwd / f"{name}.ext").write_text(extensions)
    _openssl(
        "x509",
        "-req",
        "-in",
        f"{name}.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-set_serial",
        str(secrets.randbits(63)),
        "-days",
        str(days),
        "-sha256",
        "-extfile",
        f"{name}.ext",
        "-out",
        f"{name}.pem",
        cwd=cwd,
    )
    (cwd / f"{name}.csr").unlink()
    (cwd / f"{name}.ext").unlink()


def make_certificates(plan: SitePlan, site: Path) -> None:
    """A CA (reused if ``site/ca.pem`` and ``ca.key`` exist), the router's certificate and one per principal."""
    site = Path(site)
    if not ((site / "ca.pem").exists() and (site / "ca.key").exists()):
        _openssl(
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-nodes",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
            "-days",
            str(plan.days * 10),
            "-sha256",
            "-subj",
            "/CN=smarttrack site CA",
            "-addext",
            "basicConstraints=critical,CA:TRUE,pathlen:0",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
            cwd=site,
        )
    sans = ",".join(("IP:" if _is_ip(h) else "DNS:") + h for h in plan.hosts)
    _new_key_and_csr(ROUTER_CERT, site)
    _sign(
        ROUTER_CERT,
        plan.days,
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={sans}\n",
        site,
    )
    for name in plan.principals:
        _new_key_and_csr(name, site)
        # clientAuth only: a principal's key cannot pose as the router. The server's may also act as a
        # router of its own (a separate router is then given router.pem, not this one).
        _sign(
            name,
            plan.days,
            "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
            f"extendedKeyUsage=clientAuth\nsubjectAltName=DNS:{name}\n",
            site,
        )
    for key in site.glob("*.key"):
        key.chmod(0o600)


def _is_ip(host: str) -> bool:
    return bool(re.match(r"^[0-9.]+$", host)) or ":" in host


def _write_json5(path: Path, conf: dict, what: str) -> None:
    text = f"// {what}\n// Written by `smart-client secure-site`.\n" + json.dumps(conf, indent=2)
    _write_private(path, text + "\n")


def _write_private(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_credentials(path: Path) -> dict[str, str]:
    if not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        name, sep, pw = line.partition(":")
        if sep and name:
            out[name] = pw
    return out


def write_site(plan: SitePlan, site: Path, install_dir: Path | None = None) -> dict[str, Path]:
    """Write the whole site directory (see the module docstring); returns ``{principal or file role: path}``.

    Parameters
    ----------
    install_dir : Path, optional
        Where the directory will be on the machines that use it (``/site`` in a container); the Zenoh files
        name their certificates there. Default: ``site`` itself, made absolute.

    Passwords come from ``plan.passwords`` where given, else from the site's ``credentials.txt`` when it
    already names the principal, else 24 random bytes each (URL-safe base64).
    Key, password and Zenoh files are made readable by their owner only.
    """
    site = Path(site)
    there = Path(install_dir) if install_dir is not None else site.resolve()
    site.mkdir(parents=True, exist_ok=True)
    make_certificates(plan, site)
    # A site written again (a principal added) keeps the passwords it had: the others' files stay valid.
    kept = _read_credentials(site / "credentials.txt")
    passwords = {
        name: plan.passwords.get(name) or kept.get(name) or secrets.token_urlsafe(24) for name in plan.principals
    }
    for name, pw in passwords.items():
        if ":" in pw or "\n" in pw:
            raise SecureSiteError(f"the password of {name!r} must not contain ':' or a line break")
    _write_private(site / "credentials.txt", "".join(f"{n}:{pw}\n" for n, pw in passwords.items()))
    out = {"router": site / "router.json5"}
    _write_json5(
        out["router"],
        router_config(plan, there),
        "smart-server with its embedded router (or a separate router): TLS, mTLS, user/password, ACL",
    )
    for name in plan.principals:
        out[name] = site / f"{name}.json5"
        role = "scanner" if name in plan.scanners else "navigation" if name in plan.navigation else "server"
        _write_json5(
            out[name],
            client_config(plan, there, name, passwords[name]),
            f"principal {name} ({role}): a client of the site router",
        )
    return out
