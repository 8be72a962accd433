"""`swarm keys`: the certificates and Zenoh configs of a secured site (docs/PROTOCOL.md, "Security").

``swarm keys init DIR`` makes a certificate authority (``ca.pem``, and ``ca.key``, which never leaves the
operator's machine). ``swarm keys issue DIR --robot N`` (or ``--camera``, ``--world``, ``--operator
NAME``) issues an identity: ``NAME.pem`` and ``NAME.key``, its certificate's common name being NAME
(``robot-3``, ``camera``, ``world``, ``operator-alice``). Every issue also rewrites ``NAME.json5``, the
Zenoh config of each identity in DIR. It is `configs/zenoh/secure/peer.json5` with that identity's files
and the access control for all the identities issued so far:

* mutual TLS on every link, so only holders of a certificate from this authority connect;
* every node refuses, on its incoming links, a publication its sender's role does not allow:
  ``robot-N`` may publish only ``robot/N/**`` and its own liveliness token; the camera may publish poses,
  frames, obstacles and camera health; the world may also publish truth; operators may publish missions,
  estops and obstacles. Anyone may subscribe, query and answer queries.

A host needs ``ca.pem``, its own ``.pem``, ``.key`` and ``.json5``. The config names those files relative
to itself, so the four can be copied anywhere together. After a new identity is issued, every host needs
its ``.json5`` again, because the access rules list the identities by name.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from runtime.net import ZENOH_CONFIG_DIR

SECURE_TEMPLATE = ZENOH_CONFIG_DIR / "secure" / "peer.json5"
CA_NAME = "zenoh-swarm-ca"
VALID_DAYS = 825  # (the longest leaf lifetime common TLS stacks accept)
_OPERATOR = re.compile(r"^[a-z0-9][a-z0-9_-]{0,40}$")
EVERYONE = [
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
WRITES = ["put", "delete", "liveliness_token"]
ROLE_KEYS = {
    "camera": [
        "swarm/*/robot/*/pose",
        "swarm/*/frame",
        "swarm/*/obstacles",
        "swarm/*/camera",
        "swarm/*/image",
    ],
    "world": ["swarm/*/robot/*/pose", "swarm/*/robot/*/truth", "swarm/*/frame", "swarm/*/obstacles"],
    "operator": ["swarm/*/mission", "swarm/*/estop", "swarm/*/obstacles"],
}


class KeysError(RuntimeError):
    """A keys directory that cannot be used as asked; the text says why and what to do."""


@dataclass(frozen=True, slots=True)
class Identity:
    name: str  # the certificate's common name: robot-3, camera, world, operator-alice

    @property
    def role(self) -> str:
        return self.name.split("-", 1)[0]

    def keys(self) -> list[str]:
        """The key expressions this identity may publish on (and, for a robot, its token)."""
        if self.role == "robot":
            rid = self.name.split("-", 1)[1]
            return [f"swarm/*/robot/{rid}/**", f"swarm/*/alive/{rid}"]
        return ROLE_KEYS[self.role]


def identity(
    robot: int | None = None, camera: bool = False, world: bool = False, operator: str | None = None
) -> Identity:
    """The identity one of ``--robot N``, ``--camera``, ``--world`` or ``--operator NAME`` names."""
    given = [robot is not None, camera, world, operator is not None]
    if sum(given) != 1:
        raise KeysError("name exactly one identity: --robot N, --camera, --world or --operator NAME")
    if robot is not None:
        if not 1 <= robot <= 65535:
            raise KeysError(f"--robot {robot}: a robot id is 1-65535")
        return Identity(f"robot-{robot}")
    if operator is not None:
        if not _OPERATOR.match(operator):
            raise KeysError(f"--operator {operator!r}: use 1-41 lower-case letters, digits, '_' or '-'")
        return Identity(f"operator-{operator}")
    return Identity("camera" if camera else "world")


# ---------------------------------------------------------------------------------------------------
# Certificates


def init(folder: Path) -> Path:
    """A new certificate authority in `folder` (made if needed); KeysError if one is there already."""
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / "ca.pem").exists() or (folder / "ca.key").exists():
        raise KeysError(f"{folder} already holds a certificate authority; use another folder")
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    usage = x509.KeyUsage(True, False, False, False, False, True, True, False, False)
    cert = (
        _builder(name, name, key.public_key(), days=3650)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage, critical=True)
        .sign(key, hashes.SHA256())
    )
    _write(folder, "ca", key, cert)
    return folder / "ca.pem"


def issue(folder: Path, who: Identity, hosts: tuple[str, ...] = ()) -> Path:
    """Issue `who` a certificate from the authority in `folder`, valid for localhost, 127.0.0.1 and
    `hosts` (names or addresses it is reached by), then rewrite every identity's config; the path of
    `who`'s config."""
    _certify(folder, who, hosts)
    write_configs(folder)
    return folder / f"{who.name}.json5"


def issue_all(folder: Path, identities: list[Identity]) -> None:
    """`issue` for each of `identities` (reached on this machine only), the configs written once."""
    for who in identities:
        _certify(folder, who, ())
    write_configs(folder)


def _certify(folder: Path, who: Identity, hosts: tuple[str, ...]) -> None:
    ca_key, ca_cert = _authority(folder)
    key = ec.generate_private_key(ec.SECP256R1())
    names: list[x509.GeneralName] = [
        x509.DNSName("localhost"),
        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
    ]
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    usage = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, who.name)])
    cert = (
        _builder(subject, ca_cert.subject, key.public_key(), days=VALID_DAYS)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(usage, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write(folder, who.name, key, cert)


def issued(folder: Path) -> list[Identity]:
    """The identities with a certificate in `folder`, by name."""
    found = []
    for path in sorted(folder.glob("*.pem")):
        if path.stem != "ca":
            found.append(Identity(path.stem))
    return found


def _builder(
    subject: x509.Name, issuer: x509.Name, public_key: ec.EllipticCurvePublicKey, days: int
) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # (hosts whose clocks lag a little)
        .not_valid_after(now + datetime.timedelta(days=days))
    )


def _write(folder: Path, name: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    key_path = folder / f"{name}.key"
    key_path.unlink(missing_ok=True)
    descriptor = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # (never readable by others)
    with os.fdopen(descriptor, "wb") as handle:
        handle.write(pem)
    (folder / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _authority(folder: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    try:
        key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    except FileNotFoundError:
        raise KeysError(
            f"{folder} holds no certificate authority; run `swarm keys init {folder}` first"
        ) from None
    except ValueError as exc:
        raise KeysError(f"{folder}: ca.key or ca.pem cannot be read ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise KeysError(f"{folder}/ca.key is not a key `swarm keys init` made")
    return key, cert


# ---------------------------------------------------------------------------------------------------
# Zenoh configs


def access_control(identities: list[Identity]) -> dict[str, object]:
    """Zenoh access control for a site of `identities`: by default nothing passes; everyone may
    subscribe, query and answer, and send what it likes (its receivers judge it); each identity may
    publish on its incoming links only what its role allows (`Identity.keys`)."""
    rules: list[dict[str, object]] = [
        {"id": "everyone", "permission": "allow", "messages": EVERYONE, "key_exprs": ["swarm/**"]},
        {
            "id": "send",
            "permission": "allow",
            "flows": ["egress"],
            "messages": WRITES,
            "key_exprs": ["swarm/**"],
        },
    ]
    subjects: list[dict[str, object]] = [{"id": "anyone"}]
    policies: list[dict[str, object]] = [{"rules": ["everyone", "send"], "subjects": ["anyone"]}]
    for who in identities:
        rules.append(
            {
                "id": who.name,
                "permission": "allow",
                "flows": ["ingress"],
                "messages": WRITES,
                "key_exprs": who.keys(),
            }
        )
        subjects.append({"id": who.name, "cert_common_names": [who.name]})
        policies.append({"rules": [who.name], "subjects": [who.name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def write_configs(folder: Path) -> list[Path]:
    """Rewrite the Zenoh config of every identity in `folder` (see the module docstring)."""
    template = zenoh.Config.from_json5(SECURE_TEMPLATE.read_text(encoding="utf-8"))
    base = {key: _set(template, key) for key in ("mode", "listen", "connect", "scouting")}
    tx = {key: _set(template, f"transport/link/tx/{key}") for key in ("lease", "keep_alive")}
    base["transport"] = {"link": {"tx": tx}}
    tls = _set(template, "transport/link/tls")
    identities = issued(folder)
    acl = access_control(identities)
    written = []
    for who in identities:
        files = {"root_ca_certificate": "ca.pem"}
        for side in ("listen", "connect"):
            files[f"{side}_private_key"], files[f"{side}_certificate"] = f"{who.name}.key", f"{who.name}.pem"
        config = {**base, "access_control": acl}
        config["transport"] = {"link": {**base["transport"]["link"], "tls": {**tls, **files}}}  # type: ignore[dict-item]
        path = folder / f"{who.name}.json5"
        header = f"// {who.name} of the site whose authority is {folder.resolve()}/ca.pem (`swarm keys`)\n"
        path.write_text(header + json.dumps(config, indent=2) + "\n", encoding="utf-8")
        written.append(path)
    return written


def _set(config: zenoh.Config, key: str) -> object:
    """The part of `config` at `key` with the settings left at Zenoh's defaults (null) taken out."""

    def compact(value: object) -> object:
        if isinstance(value, dict):
            return {k: compact(v) for k, v in value.items() if v is not None}
        return value

    return compact(json.loads(config.get_json(key)))
