"""The secure profile on loopback: TLS + mTLS + user/password + default-deny ACL, certificates made here.

Real Zenoh sessions everywhere. The message-level checks use a router opened in this process from the site's
``router.json5`` (it plays the server's embedded router; its own session is the trusted side that sees what
the ACL lets in); the end-to-end checks run ``smart-server --zenoh-config router.json5`` as a child process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import stat
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from protocol_factories import make_pose_frame
from server_helpers import REPO, ServerProcess, free_port, synthetic_lines, wait_for, write_anatomical_chain
from zenoh.ext import CacheConfig, HistoryConfig, declare_advanced_publisher, declare_advanced_subscriber

from smarttrack.client.streamer import Streamer
from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import PoseFrame
from smarttrack.server.node import SHARED_NAMESPACE
from smarttrack.simulation.sequence import small_header
from smarttrack.transport.secure import SHARED_EVENTS, SitePlan, access_control, write_site
from smarttrack.transport.zenoh_config import ZenohConnectError, add_zenoh_arguments, config_from_args, open_session

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="the secure profile needs openssl")

SCANNER, NAV = "scanner-1", "navigation-1"
P = "smart"


@dataclasses.dataclass
class Site:
    plan: SitePlan
    root: Path
    files: dict[str, Path]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Site:
    root = tmp_path_factory.mktemp("site")
    plan = SitePlan(scanners=(SCANNER, "scanner-2"), navigation=(NAV,), hosts=("127.0.0.1", "localhost"))
    return Site(plan, root, write_site(plan, root))


@pytest.fixture(scope="module")
def other_site(tmp_path_factory) -> Site:
    """Same principal names, another CA: its certificates must be worthless at the first site."""
    root = tmp_path_factory.mktemp("other-site")
    plan = SitePlan(scanners=(SCANNER,), navigation=(NAV,), hosts=("127.0.0.1", "localhost"))
    return Site(plan, root, write_site(plan, root))


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    return p.parse_args(list(argv))


def _open(site: Site, principal: str, port: int, **edits) -> zenoh.Session:
    """The principal's session through the project's CLI helper, with ``edits`` applied (``--cfg``)."""
    cfg = [f"{k}:{json.dumps(v)}" for k, v in edits.items()]
    argv = [
        "--zenoh-config",
        str(site.files[principal]),
        "-e",
        f"tls/127.0.0.1:{port}",
        "--connect-timeout-s",
        "3",
        *sum((["--cfg", c] for c in cfg), []),
    ]
    return open_session(_args(*argv))


@pytest.fixture(scope="module")
def router(site):
    """The site router in this process, on a free port: what smart-server embeds with router.json5."""
    port = free_port()
    conf = zenoh.Config.from_file(str(site.files["router"]))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    with zenoh.open(conf) as session:
        yield session, port


class Inbox:
    def __init__(self):
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes, str | None]] = []
        self.n_source_info = 0  # samples whose publisher set a source info (sender-declared, like the id)

    def __call__(self, sample: zenoh.Sample) -> None:
        ts = sample.timestamp
        with self.lock:
            self.samples.append(
                (str(sample.key_expr), sample.payload.to_bytes(), None if ts is None else str(ts.get_id()))
            )
            self.n_source_info += sample.source_info is not None

    def payloads(self, key: str | None = None) -> list[bytes]:
        with self.lock:
            return [p for k, p, _ in self.samples if key is None or k == key]


def test_secure_site_keys_and_passwords_are_private_and_acl_denies_by_default(site):
    for name in ("ca.key", "router.key", f"{SCANNER}.key", "credentials.txt", f"{NAV}.json5", "router.json5"):
        assert stat.S_IMODE((site.root / name).stat().st_mode) == 0o600, name
    subject = subprocess.run(
        ["openssl", "x509", "-noout", "-subject", "-in", str(site.root / f"{SCANNER}.pem")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert f"CN = {SCANNER}" in subject or f"CN={SCANNER}" in subject
    acl = access_control(site.plan)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    # Every put a scanner may send is in its own namespace, and only header and lines.
    rules = {r["id"]: r for r in acl["rules"]}
    for pol in acl["policies"]:
        puts = [
            k
            for rid in pol["rules"]
            for k in rules[rid]["key_exprs"]
            if "put" in rules[rid]["messages"] and "ingress" in rules[rid]["flows"]
        ]
        if pol["id"] == f"policy:scanner:{SCANNER}":
            assert sorted(puts) == [f"{P}/{SCANNER}/header", f"{P}/{SCANNER}/lines"]
        elif pol["id"] == "policy:navigation":
            assert puts == []
        elif pol["id"] == "policy:server":
            assert all(not k.endswith(("/header", "/lines")) for k in puts) and f"{P}/*/poses" in puts
    # Each policy is one principal's or the navigation group's, with rules that are its own.
    assert len(rules) == len(acl["rules"]) and sum(len(p["rules"]) for p in acl["policies"]) == len(rules)
    # Both factors name the same principal.
    for subj in acl["subjects"]:
        assert subj["cert_common_names"] == subj["usernames"]


def test_shipped_access_control_example_is_what_the_generator_writes():
    shipped = json.loads(
        "\n".join(
            line
            for line in (REPO / "configs/secure/access_control.json5").read_text().splitlines()
            if not line.lstrip().startswith("//")
        )
    )
    assert shipped == access_control(SitePlan())


@pytest.mark.zenoh
def test_secure_router_refuses_clients_without_certificate_password_or_tls(site, other_site, router):
    _, port = router
    with _open(site, SCANNER, port) as ok:  # the control: the right files connect
        assert list(ok.info.routers_zid())
    tls = "transport/link/tls"
    attempts = {
        "no client certificate": {f"{tls}/connect_private_key": None, f"{tls}/connect_certificate": None},
        "no password": {"transport/auth/usrpwd/user": None, "transport/auth/usrpwd/password": None},
        "wrong password": {"transport/auth/usrpwd/password": "guess"},
        "unknown user": {"transport/auth/usrpwd/user": "intruder"},
    }
    quick = {"connect/timeout_ms": 500}  # a refused client retries until its connect timeout
    for what, edits in attempts.items():
        with pytest.raises(ZenohConnectError):
            _open(site, SCANNER, port, **edits, **quick).close()
            pytest.fail(f"{what}: connected")
    with pytest.raises(ZenohConnectError):  # a certificate and CA of another site
        _open(other_site, SCANNER, port, **quick).close()
    # Plain TCP to the TLS port: no Zenoh session comes up.
    plain = ["-e", f"tcp/127.0.0.1:{port}", "--connect-timeout-s", "0.5"]
    with pytest.raises(ZenohConnectError):
        open_session(_args(*plain)).close()
    # Nor can the secure router be told to listen on plain TCP: its link protocols are TLS only.
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "server")
    conf = config_from_args(
        p.parse_args(["--zenoh-config", str(site.files["router"]), "-l", f"tcp/127.0.0.1:{free_port()}"])
    )
    with pytest.raises(zenoh.ZError, match="(?i)protocol"):
        zenoh.open(conf).close()


@pytest.fixture(params=["embedded", "separate"])
def server_side(request, site, router):
    """The server's session: the router's own (smart-server's embedded router), or the ``server`` principal
    connected to it as a client (a separate router), which the ACL then restricts too."""
    session, port = router
    if request.param == "embedded":
        yield session
    else:
        with _open(site, "server", port) as server:
            yield server


@pytest.mark.zenoh
def test_secure_acl_navigation_read_only_scanner_own_namespace_no_forged_poses(site, router, server_side):
    observer, port = router  # the router's own session sees whatever the ACL lets in: the trusted witness
    server = server_side
    seen = Inbox()
    subs = [observer.declare_subscriber(f"{P}/*/{topic}", seen) for topic in ("lines", "header", "events", "poses")]
    status = server.declare_queryable(f"{P}/*/status", lambda q: q.reply(q.key_expr, b"real status"), complete=False)
    poses_pub = server.declare_publisher(f"{P}/{SCANNER}/poses")
    ns = ScannerKeys(P, SCANNER)
    with (
        _open(site, SCANNER, port) as scanner,
        _open(site, NAV, port) as nav,
        _open(site, NAV, port) as attacker,
        _open(
            site,
            NAV,
            port,
            **{"transport/auth/usrpwd/user": SCANNER, "transport/auth/usrpwd/password": _password(site, SCANNER)},
        ) as mixed,
    ):
        watched = Inbox()
        nav_sub = nav.declare_subscriber(f"{P}/*/poses", watched)
        time.sleep(0.3)
        # Forgeries: navigation puts inputs and poses, the scanner puts poses and another scanner's input,
        # a navigation certificate with the scanner's password (two factors of two principals) puts lines.
        attacker.put(ns.lines, b"nav line")
        attacker.put(ns.header, b"nav header")
        attacker.put(ns.poses, b"nav pose")
        attacker.put(ns.events, b"nav event")
        scanner.put(ns.poses, b"scanner pose")
        scanner.put(f"{P}/scanner-2/lines", b"scanner-1 line for scanner-2")
        scanner.put(f"{P}/scanner-2/header", b"scanner-1 header for scanner-2")
        mixed.put(ns.lines, b"mixed line")
        mixed.put(ns.poses, b"mixed pose")
        if server is not observer:  # a server behind a separate router may publish outputs only
            server.put(ns.lines, b"server line")
            server.put(ns.header, b"server header")
        fake_status = attacker.declare_queryable(
            ns.status, lambda q: q.reply(q.key_expr, b"fake status"), complete=False
        )
        fake_alive = attacker.liveliness().declare_token(f"{P}/scanner-2/alive")
        # The legitimate flow through the same router, after the forgeries.
        header_pub = declare_advanced_publisher(
            scanner, ns.header, cache=CacheConfig(max_samples=1), publisher_detection=True
        )
        lines_pub = scanner.declare_publisher(ns.lines)
        # Repeated until seen, so a slow propagation of declarations on a loaded machine cannot fail the test.
        deadline = time.monotonic() + 20
        while not (b"real line" in seen.payloads() and b"real pose" in watched.payloads()):
            assert time.monotonic() < deadline, "the legitimate flow did not get through"
            header_pub.put(b"real header")
            lines_pub.put(b"real line")
            poses_pub.put(b"real pose")
            time.sleep(0.1)
        # A server joining late still gets the header from the scanner's cache through the ACL.
        late = Inbox()
        late_sub = declare_advanced_subscriber(
            server, ns.header, late, history=HistoryConfig(detect_late_publishers=True, max_samples=1)
        )
        assert wait_for(lambda: late.payloads() == [b"real header"], 10)
        replies = [r.ok.payload.to_bytes() for r in scanner.get(ns.status, timeout=2) if r.ok is not None]
        nav_replies = [r.ok.payload.to_bytes() for r in nav.get(ns.status, timeout=2) if r.ok is not None]
        alive_2 = [r for r in nav.liveliness().get(f"{P}/scanner-2/alive", timeout=1) if r.ok is not None]
        time.sleep(0.3)
        assert set(seen.payloads()) == {b"real header", b"real line", b"real pose"}
        assert set(watched.payloads()) == {b"real pose"}
        assert replies == [b"real status"] and nav_replies == [b"real status"]
        assert alive_2 == []
        # A refused scanner's events go to the shared namespace: the scanner reads them, and no other
        # scanner's events.
        shared = Inbox()
        shared_subs = [scanner.declare_subscriber(f"{P}/{k}", shared) for k in (SHARED_EVENTS, "scanner-2/events")]
        assert SHARED_EVENTS == f"{SHARED_NAMESPACE}/events"
        deadline = time.monotonic() + 20
        while b"refused" not in shared.payloads():
            assert time.monotonic() < deadline, "the scanner cannot read the shared events"
            server.put(f"{P}/{SHARED_EVENTS}", b"refused")
            server.put(f"{P}/scanner-2/events", b"scanner-2 event")
            time.sleep(0.1)
        time.sleep(0.3)
        assert set(shared.payloads()) == {b"refused"}
        # What a subscriber can check on top of the ACL: the pose's timestamp names the server's session.
        assert {ts for _, _, ts in watched.samples} == {str(server.info.zid())}
        for entity in (late_sub, header_pub, lines_pub, fake_status, fake_alive, nav_sub, *shared_subs):
            entity.undeclare()
    for entity in (*subs, status, poses_pub):
        entity.undeclare()


def _password(site: Site, principal: str) -> str:
    for line in (site.root / "credentials.txt").read_text().splitlines():
        name, _, pw = line.partition(":")
        if name == principal:
            return pw
    raise KeyError(principal)


@pytest.mark.zenoh
@pytest.mark.parametrize("deployment", ["embedded", "separate"])
def test_secure_server_streams_scanner_to_navigation_and_refuses_forged_poses(site, router, tmp_path, deployment):
    """A real stream, poses only from the server: smart-server with its embedded router under router.json5,
    or smart-server as the ``server`` principal (server.json5) behind a separate router."""
    chain = write_anatomical_chain(tmp_path)
    if deployment == "embedded":
        srv = ServerProcess(
            chain,
            "--zenoh-config",
            str(site.files["router"]),
            "--max-queued-frames",
            "16",
            scheme="tls",
            log_path=tmp_path / "server.log",
        )
        port = srv.port
    else:
        port = router[1]
        srv = ServerProcess(
            chain,
            "--zenoh-config",
            str(site.files["server"]),
            "-e",
            f"tls/127.0.0.1:{port}",
            "--max-queued-frames",
            "16",
            listen=False,
            log_path=tmp_path / "server.log",
        )
    try:
        srv.wait_ready()
        server_zid = srv.log_text().split("zenoh id ")[1].split()[0]
        header = small_header("secure-stream")
        n_frames = 6
        with _open(site, SCANNER, port) as scanner, _open(site, NAV, port) as nav, _open(site, NAV, port) as attacker:
            poses = Inbox()
            sub = nav.declare_subscriber(f"{P}/{SCANNER}/poses", poses)
            forged = encode(dataclasses.replace(make_pose_frame(), measurement_uid="forged"))
            keys = ScannerKeys(P, SCANNER)
            with Streamer(scanner, keys) as st:
                assert st.wait_for_server(20), srv.log_text()
                st.publish_header(header)
                assert st.wait_configured(header.measurement_uid, 30), srv.log_text()
                # The navigation principal tries to end the scanner's session with a header of its own.
                attacker.put(keys.header, encode(dataclasses.replace(header, measurement_uid="hijack")))
                for i, item in enumerate(synthetic_lines(header, n_frames)):
                    st.publish_line(item[1])
                    if i % 40 == 0:
                        attacker.put(keys.poses, forged)
                        scanner.put(keys.poses, forged)
                got = lambda: [decode(p, PoseFrame) for p in poses.payloads()]  # noqa: E731
                assert wait_for(lambda: len(got()) >= n_frames - 1, 30), srv.log_text()
                sessions = st.query_status()[0].sessions
            # The documented run-time check: the status replier's Zenoh id is the id in each pose's timestamp.
            repliers = {str(r.replier_id.zid) for r in nav.get(keys.status, timeout=2) if r.ok is not None}
            sub.undeclare()
        frames = got()
        assert {f.measurement_uid for f in frames} == {header.measurement_uid}  # nothing forged got through
        assert {ts for _, _, ts in poses.samples} == {server_zid} == repliers
        assert poses.n_source_info == 0  # the server sets none: the timestamp's id is what there is
        assert [s.get("measurement_uid") for s in sessions] == [header.measurement_uid]  # no hijack
    finally:
        assert srv.terminate() == 0, srv.log_text()


def test_secure_site_command_writes_a_site_and_refuses_bad_names(tmp_path, capsys):
    from smarttrack.client.main import main

    assert (
        main(
            [
                "secure-site",
                "--out",
                str(tmp_path / "s"),
                "--scanner",
                "mr-3t",
                "--navigation",
                "nav-a",
                "--host",
                "mri-router.example",
                "--port",
                "7450",
                "--install-dir",
                "/site",
            ]
        )
        == 0
    )
    conf = zenoh.Config.from_file(str(tmp_path / "s" / "mr-3t.json5"))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/mri-router.example:7450"]
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == "/site/mr-3t.pem"
    router = json.loads(zenoh.Config.from_file(str(tmp_path / "s" / "router.json5")).get_json("access_control"))
    assert {s["id"] for s in router["subjects"]} == {"principal:mr-3t", "principal:nav-a", "principal:server"}
    # Written again with one more scanner: same CA, same passwords, so the others' files stay valid.
    before = {n: (tmp_path / "s" / n).read_bytes() for n in ("ca.pem", "ca.key")}
    creds = (tmp_path / "s" / "credentials.txt").read_text().splitlines()
    assert (
        main(
            [
                "secure-site",
                "--out",
                str(tmp_path / "s"),
                "--scanner",
                "mr-3t",
                "--scanner",
                "mr-1t",
                "--navigation",
                "nav-a",
                "--host",
                "mri-router.example",
                "--port",
                "7450",
            ]
        )
        == 0
    )
    assert before == {n: (tmp_path / "s" / n).read_bytes() for n in ("ca.pem", "ca.key")}
    assert set(creds) < set((tmp_path / "s" / "credentials.txt").read_text().splitlines())
    assert main(["secure-site", "--out", str(tmp_path / "bad"), "--scanner", "a/b"]) == 2
    assert "secure-site" in capsys.readouterr().err
