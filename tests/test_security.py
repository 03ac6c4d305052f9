"""Who may talk to the robot: zenoh's TLS, mutual TLS, user/password and access control,
configured through lensd's ``[zenoh.tls]``, ``[zenoh.auth]`` and ``[zenoh.access]``,
exercised on loopback with a certificate authority made here.

The robot is a real :class:`lensd.bus.session.Bus` with the daemon's keys (a place publisher, a
status and a map/load queryable, a liveliness token); the clients are what ``lensd
status`` / ``lensd map push`` open from a ``--config`` file (:func:`client_zenoh`). The
worked example of docs/protocol.md (robot -> router <- laptop) runs with the shipped
router configuration, config/zenoh-router.json5.
"""
from __future__ import annotations

import datetime
import ipaddress
import json
import os
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
from helpers import free_port as _free_port

from lensd.bus import protocol as P
from lensd.bus.session import READ_QUERY_KEYS, Bus, BusError, access_control
from lensd.config import (
    AccessConfig,
    AuthConfig,
    ConfigError,
    TlsConfig,
    ZenohConfig,
    client_zenoh,
    client_zenoh_from_file,
    load_config,
)

x509 = pytest.importorskip("cryptography.x509", reason="the TLS tests need the 'cryptography' package (pip install 'lensd[test]')")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


# --- a certificate authority for the test -------------------------------------------------

class CA:
    def __init__(self, d: Path, name: str = "lensd-test-ca") -> None:
        self.dir = d
        self.key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        self.cert = (
            x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(self.key, hashes.SHA256())
        )
        self.pem = d / f"{name}.pem"
        self.pem.write_bytes(self.cert.public_bytes(serialization.Encoding.PEM))

    def issue(self, name: str) -> tuple[Path, Path]:
        """A certificate with common name ``name``, valid for localhost and 127.0.0.1."""
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        cert = (
            x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(self.cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(self.key, hashes.SHA256())
        )
        c, k = self.dir / f"{name}.pem", self.dir / f"{name}.key"
        c.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        k.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        k.chmod(0o600)
        return c, k


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("pki")
    ca = CA(d)
    out: dict[str, Any] = {"dir": d, "ca": ca.pem}
    for name in ("robot", "router", "laptop", "viewer", "r1"):
        out[name] = ca.issue(name)
    other = CA(d, "other-ca")
    out["stranger"] = other.issue("stranger")
    (d / "users").write_text("laptop:load-pw\nviewer:view-pw\n")
    for user, pw in (("laptop", "load-pw"), ("viewer", "view-pw"), ("mallory", "guess")):
        (d / f"{user}.pw").write_text(pw + "\n")
    return out


# --- a robot with the daemon's keys ----------------------------------------------------------

class Robot:
    """A Bus with the daemon's entities: place publisher, status and map/load queryables."""

    def __init__(self, zcfg: ZenohConfig, robot_id: str = "r1") -> None:
        self.bus = Bus.open(zcfg, robot_id)
        self.loads: list[bytes] = []
        self.place = self.bus.publisher(P.KEY_PLACE, P.SCHEMA_MAP)
        self.bus.queryable(P.KEY_STATUS, self._status)
        self.bus.queryable(P.KEY_MAP_LOAD, self._load)
        self.token = self.bus.liveliness_token()

    def _status(self, params: dict[str, str], payload: bytes | None) -> tuple[bytes, str]:
        return self.bus.encode(P.SCHEMA_STATUS, P.status_body(
            state="running", device={"backend": "sim", "name": "stand-in", "detail": None}, map=None,
            rates={"bins_per_s": 1.0, "input_events_per_s": 0.0, "output_spikes_per_s": 0.0},
            counters={k: 0 for k in ("bins", "estimates", "no_estimates", "maps_loaded", "maps_rejected", "errors")},
            last_error=None, uptime_s=1.0, version="test"))

    def _load(self, params: dict[str, str], payload: bytes | None) -> tuple[bytes, str]:
        self.loads.append(payload or b"")
        return self.bus.encode(P.SCHEMA_MAP, P.map_event_body(event="loaded", origin="remote", map_id="m1", swap_ms=1.0))

    def publish(self) -> None:
        self.place.put(P.map_event_body(event="loaded", origin="genuine", map_id="m0"))

    def close(self) -> None:
        self.bus.close()


def _listen(tls_or_tcp: str, **z: Any) -> tuple[ZenohConfig, str]:
    ep = f"{tls_or_tcp}/127.0.0.1:{_free_port()}"
    return ZenohConfig(listen=(ep,), scouting=False, gossip=False, **z), ep


def _open_robot(stack: ExitStack, make) -> tuple[Robot, str]:
    last: Exception | None = None
    for _ in range(5):
        zcfg, ep = make()
        try:
            robot = Robot(zcfg)
        except BusError as exc:  # port taken between the probe and the bind
            last = exc
            continue
        stack.callback(robot.close)
        return robot, ep
    raise AssertionError(f"could not open the robot: {last}")


def _answers(bus: Bus, selector: str, payload: bytes | None = None) -> list[str]:
    """What answered: "status-stand-in" for a status, the origin of a lensd.map/1 reply."""
    out = []
    for r in bus.get(selector, payload=payload, timeout=2.0):
        if r.ok:
            msg = r.decode()
            out.append("status-stand-in" if msg["schema"] == P.SCHEMA_STATUS else str(msg.get("origin")))
    return out


def _mtls_client(pki: dict[str, Any], name: str, ep: str, ca: Path | None = None) -> ZenohConfig:
    cert, key = pki[name]
    base = ZenohConfig(tls=dict_tls(root_ca_certificate=str(ca or pki["ca"]), connect_certificate=str(cert),
                                    connect_private_key=str(key), enable_mtls=True))
    return client_zenoh(base, (ep,))


def dict_tls(**kw: Any):
    from lensd.config import TlsConfig

    return TlsConfig(**kw)


def _mtls_robot(pki: dict[str, Any], loaders: tuple[str, ...] = ("laptop",)):
    from lensd.config import AccessConfig

    cert, key = pki["robot"]
    return lambda: _listen("tls", tls=dict_tls(root_ca_certificate=str(pki["ca"]), listen_certificate=str(cert),
                                               listen_private_key=str(key), enable_mtls=True),
                           access=AccessConfig(enabled=True, map_loader_certs=loaders))


# --- the tests ------------------------------------------------------------------------------------

def test_mutual_tls_refuses_clients_without_a_certificate_of_ours(pki: dict[str, Any]) -> None:
    with ExitStack() as stack:
        robot, ep = _open_robot(stack, _mtls_robot(pki))
        # a client that trusts the robot's CA but shows no certificate of its own
        no_cert = client_zenoh(ZenohConfig(tls=dict_tls(root_ca_certificate=str(pki["ca"]))), (ep,))
        with pytest.raises(BusError):
            Bus.open(no_cert)
        # a certificate from another authority
        with pytest.raises(BusError):
            Bus.open(_mtls_client(pki, "stranger", ep))
        # plain TCP to the TLS port
        with pytest.raises(BusError):
            Bus.open(client_zenoh(None, (ep.replace("tls/", "tcp/"),)))
        # a certificate of ours gets in and can read
        viewer = stack.enter_context(Bus.open(_mtls_client(pki, "viewer", ep)))
        assert _answers(viewer, "lensd/r1/status") == ["status-stand-in"]


def test_a_client_that_may_read_cannot_load_a_map(pki: dict[str, Any]) -> None:
    with ExitStack() as stack:
        robot, ep = _open_robot(stack, _mtls_robot(pki))
        viewer = stack.enter_context(Bus.open(_mtls_client(pki, "viewer", ep)))
        laptop = stack.enter_context(Bus.open(_mtls_client(pki, "laptop", ep)))
        # reading: the exact key, and the wildcards lensd status/watch use
        for sel in ("lensd/r1/status", "lensd/*/status", "lensd/r1/*", "lensd/*/*"):
            assert "status-stand-in" in _answers(viewer, sel), sel
        got: list[str] = []
        viewer.subscribe("lensd/*/place", lambda s: got.append(str(s.decode().get("origin"))))
        deadline = time.monotonic() + 3.0
        while not got and time.monotonic() < deadline:
            robot.publish()
            time.sleep(0.05)
        assert got and set(got) == {"genuine"}
        # loading: refused to the viewer however it is asked, and the robot never sees it
        for sel in ("lensd/r1/map/load", "lensd/*/map/load", "lensd/r1/**", "lensd/**", "**"):
            assert _answers(viewer, sel, b"a map") == [], sel
        assert robot.loads == []
        # the named map loader may, on the exact key (what lensd map push asks)
        assert _answers(laptop, "lensd/r1/map/load", b"a map") == ["remote"]
        assert robot.loads == [b"a map"]


def test_nobody_else_may_publish_as_the_robot(pki: dict[str, Any]) -> None:
    with ExitStack() as stack:
        robot, ep = _open_robot(stack, _mtls_robot(pki))
        viewer = stack.enter_context(Bus.open(_mtls_client(pki, "viewer", ep)))
        mallory = stack.enter_context(Bus.open(_mtls_client(pki, "laptop", ep)))
        got: list[tuple[str, str]] = []
        viewer.subscribe("lensd/**", lambda s: got.append((s.key, str(s.decode().get("origin")))))
        spoof = mallory.session.declare_publisher("lensd/r1/place")
        deadline = time.monotonic() + 3.0
        while not any(o == "genuine" for _, o in got) and time.monotonic() < deadline:
            spoof.put(P.encode(P.stamp(P.map_event_body(event="loaded", origin="spoofed", map_id="x"), P.SCHEMA_MAP, "r1", 0)))
            robot.publish()
            time.sleep(0.05)
        spoof.undeclare()
        assert ("lensd/r1/place", "genuine") in got
        assert all(o != "spoofed" for _, o in got)
        # nor answer queries on the robot's keys in its place
        fake = mallory.session.declare_queryable("lensd/r1/power", lambda q: q.reply("lensd/r1/power", b"fake"))
        try:
            assert [r for r in viewer.get("lensd/r1/power", timeout=1.0) if r.ok] == []
        finally:
            fake.undeclare()


def test_user_password_and_named_map_loaders(pki: dict[str, Any]) -> None:
    from lensd.config import AccessConfig, AuthConfig

    d = pki["dir"]
    make = lambda: _listen("tcp", auth=AuthConfig(dictionary_file=str(d / "users")),  # noqa: E731
                           access=AccessConfig(enabled=True, map_loaders=("laptop",)))

    def client(user: str, ep: str) -> ZenohConfig:
        return client_zenoh(ZenohConfig(auth=AuthConfig(user=user, password_file=str(d / f"{user}.pw"))), (ep,))

    with ExitStack() as stack:
        robot, ep = _open_robot(stack, make)
        with pytest.raises(BusError):
            Bus.open(client("mallory", ep))  # not in the dictionary
        with pytest.raises(BusError):
            Bus.open(client_zenoh(None, (ep,)))  # no credentials at all
        viewer = stack.enter_context(Bus.open(client("viewer", ep)))
        laptop = stack.enter_context(Bus.open(client("laptop", ep)))
        assert _answers(viewer, "lensd/*/status") == ["status-stand-in"]
        assert _answers(viewer, "lensd/r1/map/load", b"m") == []
        assert _answers(laptop, "lensd/r1/map/load", b"m") == ["remote"]


def test_status_and_map_push_from_a_config_file(pki: dict[str, Any], tmp_path: Path, small_map_factory,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``lensd status --config`` and ``lensd map push --config`` use the file's TLS."""
    from lensd.cli import main as cli
    from lensd.io import mapfile

    m = tmp_path / "m.lensmap"
    mapfile.save(small_map_factory(), m)
    with ExitStack() as stack:
        robot, ep = _open_robot(stack, _mtls_robot(pki))

        def client_file(name: str) -> Path:
            cert, key = pki[name]
            f = tmp_path / f"{name}.toml"
            f.write_text(f'[zenoh]\nmode = "client"\nconnect = ["{ep}"]\n[zenoh.tls]\nroot_ca_certificate = "{pki["ca"]}"\n'
                         f'connect_certificate = "{cert}"\nconnect_private_key = "{key}"\nenable_mtls = true\n')
            return f

        assert cli.main(["map", "push", str(m), "r1", "--config", str(client_file("laptop")), "--timeout", "3"]) == 0
        assert "r1: map m1 loaded" in capsys.readouterr().out
        assert robot.loads == [m.read_bytes()]
        rc = cli.main(["map", "push", str(m), "r1", "--config", str(client_file("viewer")), "--timeout", "2"])
        assert rc == 69 and "map_loader_certs" in capsys.readouterr().err
        assert len(robot.loads) == 1
        assert cli.main(["status", "r1", "--json", "--config", str(client_file("viewer")), "--timeout", "2"]) == 0
        assert json.loads(capsys.readouterr().out)["device"]["name"] == "stand-in"
        # and without the file's certificate, the same command cannot reach the robot
        assert cli.main(["status", "r1", "--connect", ep, "--timeout", "1"]) == 69
        assert "cannot reach" in capsys.readouterr().err


def test_generated_rules_never_admit_a_wildcard_that_reaches_map_load() -> None:
    rules = access_control("lensd", "r1", ("laptop",), ())
    assert rules["default_permission"] == "deny"
    everyone = {r["id"]: r for r in rules["rules"]}
    for rid in rules["policies"][0]["rules"]:
        for ke in everyone[rid]["key_exprs"]:
            if "query" in everyone[rid]["messages"] and everyone[rid]["flows"] == ["ingress"]:
                assert "**" not in ke and "map/load" not in ke, ke
    assert [f"lensd/{k}" for k in READ_QUERY_KEYS] == everyone["read-query"]["key_exprs"]
    assert access_control("lensd", "r1")["policies"] == rules["policies"][:1]  # no loader: nobody loads


# --- the worked example: robot -> router <- laptop, with config/zenoh-router.json5 ------------------

def _router_config(pki: dict[str, Any], port: int) -> str:
    text = (ROOT / "config" / "zenoh-router.json5").read_text()
    router_cert, router_key = pki["router"]
    for placeholder, value in (("/etc/zenoh/ca.pem", pki["ca"]), ("/etc/zenoh/router.pem", router_cert),
                               ("/etc/zenoh/router.key", router_key), ("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}")):
        assert placeholder in text, placeholder
        text = text.replace(placeholder, str(value))
    return text


def test_the_worked_example_through_a_router(pki: dict[str, Any], tmp_path: Path) -> None:
    import zenoh

    from lensd.config import AccessConfig

    port = _free_port()
    router = zenoh.open(zenoh.Config.from_json5(_router_config(pki, port)))
    try:
        ep = f"tls/127.0.0.1:{port}"
        # the robot, as its lensd.toml in the example says: a client of the router, its own
        # certificate (common name r1), its own rules: only the router may load maps
        cert, key = pki["r1"]
        robot_cfg = ZenohConfig(mode="client", listen=(), connect=(ep,), scouting=False, gossip=False,
                                tls=dict_tls(root_ca_certificate=str(pki["ca"]), connect_certificate=str(cert),
                                             connect_private_key=str(key), enable_mtls=True),
                                access=AccessConfig(enabled=True, map_loader_certs=("router",)))
        robot = Robot(robot_cfg)
        try:
            viewer = Bus.open(_mtls_client(pki, "viewer", ep))
            laptop = Bus.open(_mtls_client(pki, "laptop", ep))
            try:
                deadline = time.monotonic() + 5.0
                while not _answers(viewer, "lensd/r1/status") and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert _answers(viewer, "lensd/*/status") == ["status-stand-in"]
                assert _answers(viewer, "lensd/r1/map/load", b"m") == []
                assert _answers(viewer, "lensd/**", b"m") == []
                assert robot.loads == []
                assert _answers(laptop, "lensd/r1/map/load", b"m") == ["remote"]
                # the laptop may load maps but is not the robot: its puts as r1 go nowhere
                got: list[str] = []
                viewer.subscribe("lensd/r1/place", lambda s: got.append(str(s.decode().get("origin"))))
                spoof = laptop.session.declare_publisher("lensd/r1/place")
                deadline = time.monotonic() + 3.0
                while "genuine" not in got and time.monotonic() < deadline:
                    spoof.put(P.encode(P.stamp(P.map_event_body(event="loaded", origin="spoofed", map_id="x"), P.SCHEMA_MAP, "r1", 0)))
                    robot.publish()
                    time.sleep(0.05)
                spoof.undeclare()
                assert "genuine" in got and "spoofed" not in got
            finally:
                viewer.close()
                laptop.close()
        finally:
            robot.close()
    finally:
        router.close()


# --- configuration checks ----------------------------------------------------------------------

@pytest.mark.parametrize("overrides, key, phrase", [
    ({"zenoh.listen": ["tls/127.0.0.1:7447"]}, "zenoh.tls.listen_certificate", "required to listen on a tls/ endpoint"),
    ({"zenoh.tls.enable_mtls": True}, "zenoh.tls.root_ca_certificate", "required with tls.enable_mtls"),
    ({"zenoh.auth.user": "robot"}, "zenoh.auth.password_file", "go together"),
    ({"zenoh.access.enabled": True, "zenoh.access.map_loaders": ["laptop"]}, "zenoh.access.map_loaders", "dictionary_file"),
    ({"zenoh.access.enabled": True, "zenoh.access.map_loader_certs": ["laptop"]}, "zenoh.access.map_loader_certs", "enable_mtls"),
    ({"zenoh.access.map_loader_certs": ["laptop"], "zenoh.tls.enable_mtls": True, "zenoh.tls.root_ca_certificate": "CA"},
     "zenoh.access.enabled", "must be true"),
    ({"zenoh.tls.root_ca_certificate": "relative/ca.pem"}, "zenoh.tls.root_ca_certificate", "absolute path"),
    ({"zenoh.tls.root_ca_certificate": "/nonexistent/ca.pem"}, "zenoh.tls.root_ca_certificate", "does not exist"),
    ({"zenoh.access.map_loaders": ["a:b"]}, "zenoh.access.map_loaders", "without ':'"),
])
def test_security_settings_that_cannot_work_are_config_errors(overrides: dict, key: str, phrase: str, pki: dict[str, Any]) -> None:
    overrides = {k: (str(pki["ca"]) if v == "CA" else v) for k, v in overrides.items()}
    with pytest.raises(ConfigError) as e:
        load_config(None, overrides)
    assert e.value.key == key and phrase in str(e.value), str(e.value)


def test_a_secret_file_the_daemon_cannot_read_is_named(tmp_path: Path) -> None:
    secret = tmp_path / "pw"
    secret.mkdir()  # a directory where the password file should be
    with pytest.raises(ConfigError) as e:
        load_config(None, {"zenoh.auth.user": "robot", "zenoh.auth.password_file": str(secret)})
    assert e.value.key == "zenoh.auth.password_file" and "is not a file" in str(e.value)
    empty = tmp_path / "empty.pw"
    empty.write_text("\n")
    with pytest.raises(ConfigError, match="is empty") as e:  # at load (exit 78), not at open (69)
        load_config(None, {"zenoh.auth.user": "robot", "zenoh.auth.password_file": str(empty)})
    assert e.value.key == "zenoh.auth.password_file"
    with pytest.raises(ConfigError, match="is empty"):  # a ZenohConfig made in code: the same, at open
        Bus.open(ZenohConfig(listen=(), mode="peer", scouting=False, auth=AuthConfig(user="robot", password_file=str(empty))), "r1")


def test_client_zenoh_keeps_the_connecting_side_only(pki: dict[str, Any], tmp_path: Path) -> None:
    cert, key = pki["robot"]
    f = tmp_path / "robot.toml"
    f.write_text(f'[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\nconnect = ["tls/127.0.0.1:7000"]\nkey_prefix = "fleet"\n'
                 f'[zenoh.tls]\nroot_ca_certificate = "{pki["ca"]}"\nlisten_certificate = "{cert}"\nlisten_private_key = "{key}"\n'
                 f'connect_certificate = "{cert}"\nconnect_private_key = "{key}"\nenable_mtls = true\n'
                 f'[zenoh.auth]\ndictionary_file = "{pki["dir"] / "users"}"\n[zenoh.access]\nenabled = true\n')
    c = client_zenoh_from_file(f)
    assert (c.mode, c.listen, c.connect, c.key_prefix) == ("client", (), ("tls/127.0.0.1:7000",), "fleet")
    assert c.tls.connect_certificate == str(cert) and c.tls.enable_mtls and not c.tls.listen_certificate
    assert not c.access.enabled and not c.auth.dictionary_file
    assert client_zenoh_from_file(f, ["tcp/127.0.0.1:1"], prefix="lensd").connect == ("tcp/127.0.0.1:1",)
    with pytest.raises(ConfigError):
        client_zenoh(None, ["nonsense"])


# --- security settings fail closed (issue 19) ---------------------------------------------------

def _bad_files(pki: dict[str, Any], d: Path) -> dict[str, Path]:
    (d / "empty").write_text("")
    (d / "blank").write_text("\n  \n")
    (d / "garbage.pem").write_text("garbage\n")
    (d / "nouser").write_text("laptop:load-pw\njust-a-line\n")
    (d / "bad.json5").write_text("{rules: [{idd: 'x'}]}")
    (d / "broken.json5").write_text("{rules: [")
    (d / "latin1").write_bytes(b"laptop:p\xe4ss\n")
    return {p.name: p for p in d.iterdir()}


@pytest.mark.parametrize("overrides, key, phrase", [
    ({"zenoh.auth.dictionary_file": "empty", "zenoh.access.enabled": True}, "zenoh.auth.dictionary_file", "has no user:password lines"),
    ({"zenoh.auth.dictionary_file": "blank"}, "zenoh.auth.dictionary_file", "has no user:password lines"),
    ({"zenoh.auth.dictionary_file": "nouser"}, "zenoh.auth.dictionary_file", "line 2 is not user:password"),
    ({"zenoh.auth.dictionary_file": "latin1"}, "zenoh.auth.dictionary_file", "not UTF-8"),
    ({"zenoh.auth.user": "robot", "zenoh.auth.password_file": "blank"}, "zenoh.auth.password_file", "is empty"),
    ({"zenoh.tls.root_ca_certificate": "garbage.pem"}, "zenoh.tls.root_ca_certificate", "holds no PEM certificate"),
    ({"zenoh.listen": ["tls/127.0.0.1:7447"], "zenoh.tls.listen_certificate": "garbage.pem", "zenoh.tls.listen_private_key": "KEY"},
     "zenoh.tls.listen_certificate", "holds no PEM certificate"),
    ({"zenoh.listen": ["tls/127.0.0.1:7447"], "zenoh.tls.listen_certificate": "CERT", "zenoh.tls.listen_private_key": "garbage.pem"},
     "zenoh.tls.listen_private_key", "holds no PEM private key"),
    ({"zenoh.listen": ["tls/127.0.0.1:7447"], "zenoh.tls.listen_certificate": "CERT", "zenoh.tls.listen_private_key": "OTHERKEY"},
     "zenoh.tls.listen_private_key", "does not belong to the certificate"),
    ({"zenoh.access.enabled": True, "zenoh.access.file": "bad.json5"}, "zenoh.access.file", "unknown field `idd`"),
    ({"zenoh.access.enabled": True, "zenoh.access.file": "broken.json5"}, "zenoh.access.file", "not a zenoh access_control object"),
    ({"zenoh.access.enabled": True, "zenoh.access.file": "empty"}, "zenoh.access.file", "is empty"),
    ({"zenoh.listen": ["tls/127.0.0.1:7447", "tcp/127.0.0.1:7448"], "zenoh.tls.listen_certificate": "CERT",
      "zenoh.tls.listen_private_key": "KEY", "zenoh.tls.enable_mtls": True, "zenoh.tls.root_ca_certificate": "CA"},
     "zenoh.listen", "which is not TLS"),
    ({"zenoh.tls.enable_mtls": True, "zenoh.tls.root_ca_certificate": "CA", "zenoh.mode": "client",
      "zenoh.connect": ["tcp/127.0.0.1:7447"]}, "zenoh.tls.enable_mtls", "would check nobody"),
])
def test_security_files_that_would_protect_less_than_configured_are_refused_at_load(
        overrides: dict, key: str, phrase: str, pki: dict[str, Any], tmp_path: Path) -> None:
    files = _bad_files(pki, tmp_path)
    cert, k = pki["robot"]
    subst = {"CA": pki["ca"], "CERT": cert, "KEY": k, "OTHERKEY": pki["laptop"][1]}
    overrides = {o: str(subst.get(v) or files[v]) if isinstance(v, str) and (v in subst or v in files) else v
                 for o, v in overrides.items()}
    with pytest.raises(ConfigError) as e:
        load_config(None, overrides)
    assert e.value.key == key and phrase in str(e.value), str(e.value)
    assert e.value.exit_code == 78 and "/root/.cargo" not in str(e.value) and ".rs:" not in str(e.value)


def test_zenoh_refusing_a_security_setting_at_open_is_a_config_error_without_build_paths(
        pki: dict[str, Any], tmp_path: Path) -> None:
    """What only zenoh can tell (a key that is not the certificate's, an access rule it
    cannot take) is still exit 78, naming the lensd key, in zenoh's words without its paths."""
    cert, _ = pki["robot"]
    _, other_key = pki["laptop"]
    ep = f"tls/127.0.0.1:{_free_port()}"
    zcfg = ZenohConfig(listen=(ep,), scouting=False, gossip=False,
                       tls=TlsConfig(listen_certificate=str(cert), listen_private_key=str(other_key)))
    with pytest.raises(ConfigError) as e:
        Bus.open(zcfg, "r1")
    assert e.value.key == "zenoh.tls.listen_private_key" and "zenoh refuses it" in str(e.value), str(e.value)
    assert "/root/.cargo" not in str(e.value) and ".rs:" not in str(e.value)
    bad = tmp_path / "acl.json5"
    bad.write_text("{rules: [{idd: 'x'}]}")
    zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{_free_port()}",), scouting=False, gossip=False,
                       access=AccessConfig(enabled=True, file=str(bad)))
    with pytest.raises(ConfigError) as e:
        Bus.open(zcfg, "r1")
    assert e.value.key == "zenoh.access.file" and "unknown field `idd`" in str(e.value) and "Json5Err" not in str(e.value)
    empty = tmp_path / "users"
    empty.write_text("")
    zcfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{_free_port()}",), scouting=False, gossip=False,
                       auth=AuthConfig(dictionary_file=str(empty)))
    with pytest.raises(ConfigError, match="has no user:password lines"):
        Bus.open(zcfg, "r1")


def test_lensd_run_with_an_empty_dictionary_exits_78_naming_the_key(tmp_path: Path) -> None:
    users = tmp_path / "users"
    users.write_text("")
    f = tmp_path / "lensd.toml"
    f.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{_free_port()}"]\n[zenoh.auth]\ndictionary_file = "{users}"\n'
                 '[zenoh.access]\nenabled = true\n')
    r = subprocess.run([sys.executable, "-m", "lensd.cli.main", "run", "--config", str(f)], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 78, (r.returncode, r.stderr)
    assert "zenoh.auth.dictionary_file" in r.stderr and "has no user:password lines" in r.stderr
