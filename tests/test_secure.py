"""The secured site (issue 16, item 2): `swarm keys` makes an authority and identities, and the configs it
writes let in only holders of a certificate from that authority, each publishing only what its role
allows.  Real Zenoh sessions over mutual TLS on loopback; the receivers hold the access rules, and a
refused publication is simply never delivered, so each test waits for what must arrive and checks what
must not has not."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec

from runtime.net import NetError, NetOptions, local_endpoint, open_session
from shared.protocol import EstopMsg, FrameMsg, Keys, PoseMsg
from tools import keys

ROOT = Path(__file__).resolve().parents[1]
KEYS = Keys("site")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("keys")
    result = subprocess.run(
        [sys.executable, "-m", "tools.cli", "keys", "init", str(folder)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    for who in (["--robot", "1"], ["--robot", "2"], ["--camera"], ["--operator", "alice"]):
        result = subprocess.run(
            [sys.executable, "-m", "tools.cli", "keys", "issue", str(folder), *who],
            capture_output=True, text=True, cwd=ROOT,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
    return folder


def test_keys_are_signed_by_the_authority_and_private(site: Path) -> None:
    ca = x509.load_pem_x509_certificate((site / "ca.pem").read_bytes())
    for name in ("robot-1", "robot-2", "camera", "operator-alice"):
        cert = x509.load_pem_x509_certificate((site / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == name
        assert cert.issuer == ca.subject
        public = ca.public_key()
        assert isinstance(public, ec.EllipticCurvePublicKey)
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE((site / f"{name}.key").stat().st_mode) == 0o600
        config = json.loads((site / f"{name}.json5").read_text().split("\n", 1)[1])
        names = [s.get("cert_common_names") for s in config["access_control"]["subjects"]]
        assert ["robot-1"] in names and ["operator-alice"] in names  # every config knows every identity
    assert stat.S_IMODE((site / "ca.key").stat().st_mode) == 0o600


def test_keys_errors_are_one_line(tmp_path: Path, site: Path) -> None:
    def swarm_keys(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "tools.cli", "keys", *argv], capture_output=True, text=True, cwd=ROOT
        )

    for argv, expected in (
        (["init", str(site)], "already holds a certificate authority"),
        (["issue", str(tmp_path), "--camera"], "holds no certificate authority; run `swarm keys init"),
        (["issue", str(site), "--operator", "Bad Name"], "use 1-41 lower-case letters"),
    ):
        result = swarm_keys(*argv)
        assert result.returncode == 2 and expected in result.stderr, (argv, result.stderr)
        assert "Traceback" not in result.stderr


class Node:
    """A session of one identity, listening on its own port, collecting everything on swarm/**."""

    def __init__(self, site: Path, name: str, port: int, seed: int | None) -> None:
        connect = () if seed is None else (local_endpoint(seed, "tls"),)
        options = NetOptions(None, (local_endpoint(port, "tls"),), connect, site / f"{name}.json5")
        self.session = open_session(options)
        self.lock = threading.Lock()
        self.got: list[str] = []
        self.sub = self.session.declare_subscriber("swarm/**", self._take)

    def _take(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.got.append(str(sample.key_expr))

    def keys(self) -> list[str]:
        with self.lock:
            return list(self.got)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture
def nodes(site: Path, port_block: int) -> Iterator[dict[str, Node]]:
    made: dict[str, Node] = {}
    try:
        made["robot-1"] = Node(site, "robot-1", port_block, None)
        for i, name in enumerate(("robot-2", "camera", "operator-alice"), start=1):
            made[name] = Node(site, name, port_block + i, port_block)
        deadline = time.monotonic() + 5.0
        while len(list(made["robot-1"].session.info.peers_zid())) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        yield made
    finally:
        for node in made.values():
            node.close()


def test_each_identity_publishes_only_what_its_role_allows(nodes: dict[str, Node]) -> None:
    t = time.time()
    pose = PoseMsg(1, t, 1, 1.0, 1.0, 0.0).encode()
    sends = {
        "robot-2": [(KEYS.state(2), b"own"), (KEYS.pose(1), pose), (KEYS.mission, b"m"), (KEYS.estop, b"e")],
        "camera": [
            (KEYS.pose(1), pose),
            (KEYS.frame, FrameMsg(t, 1, "c", ()).encode()),
            (KEYS.mission, b"m"),
        ],
        "operator-alice": [(KEYS.estop, EstopMsg(t, True, "alice").encode()), (KEYS.pose(2), pose)],
    }
    for name, puts in sends.items():
        for key, payload in puts:
            nodes[name].session.put(key, payload)
    allowed = {KEYS.state(2), KEYS.pose(1), KEYS.frame, KEYS.estop}  # (the pose: the camera's)
    robot1 = nodes["robot-1"]
    deadline = time.monotonic() + 5.0
    while not allowed <= set(robot1.keys()) and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)  # (what was refused would have come by now)
    got = robot1.keys()
    assert set(got) == allowed, got
    assert got.count(KEYS.pose(1)) == 1  # robot 2's forged pose of robot 1 never arrived
    assert KEYS.mission not in got and KEYS.pose(2) not in got


def test_a_robot_token_only_for_itself(nodes: dict[str, Node]) -> None:
    alive: list[str] = []
    watcher = (
        nodes["robot-1"]
        .session.liveliness()
        .declare_subscriber(KEYS.all_alive, lambda s: alive.append(str(s.key_expr)), history=True)
    )
    robot2 = nodes["robot-2"].session.liveliness()
    tokens = [robot2.declare_token(KEYS.alive(2)), robot2.declare_token(KEYS.alive(1))]
    try:
        deadline = time.monotonic() + 5.0
        while KEYS.alive(2) not in alive and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        assert alive == [KEYS.alive(2)]
    finally:
        for token in tokens:
            token.undeclare()
        watcher.undeclare()


def _client(port: int, tls: dict[str, object] | None, scheme: str = "tls") -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([local_endpoint(port, scheme)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def test_no_certificate_from_the_authority_no_connection(site: Path, tmp_path: Path, port_block: int) -> None:
    """A client without a certificate, one with a certificate from another authority, and a plain tcp
    client: none connects (a client's open fails; a peer's would retry in silence)."""
    other = tmp_path / "other"
    keys.init(other)
    keys.issue(other, keys.identity(robot=1))
    node = Node(site, "robot-1", port_block, None)
    try:
        attempts = {
            "no certificate": ({"root_ca_certificate": str(site / "ca.pem")}, "tls"),
            "another authority": (
                {
                    "root_ca_certificate": str(site / "ca.pem"),
                    "connect_private_key": str(other / "robot-1.key"),
                    "connect_certificate": str(other / "robot-1.pem"),
                    "enable_mtls": True,
                },
                "tls",
            ),
            "plain tcp": (None, "tcp"),
        }
        for what, (tls, scheme) in attempts.items():
            with pytest.raises(zenoh.ZError):
                _client(port_block, tls, scheme).close()
                pytest.fail(f"a client with {what} connected")
        with_cert = {
            "root_ca_certificate": "ca.pem",
            "connect_private_key": "camera.key",
            "connect_certificate": "camera.pem",
        }
        good = _client(
            port_block, {k: str(site / v) for k, v in with_cert.items()} | {"enable_mtls": True}
        )  # (control)
        good.close()
    finally:
        node.close()


def test_a_config_reads_its_files_from_its_own_folder(
    site: Path, tmp_path: Path, port_block: int, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)  # (Zenoh alone would look for ca.pem here)
    session = open_session(NetOptions(None, (local_endpoint(port_block, "tls"),), (), site / "camera.json5"))
    session.close()
    with pytest.raises(NetError, match="cannot open"):
        broken = tmp_path / "broken.json5"
        broken.write_text((site / "camera.json5").read_text().replace('"camera.pem"', '"missing.pem"'))
        open_session(NetOptions(None, (local_endpoint(port_block + 1, "tls"),), (), broken)).close()
