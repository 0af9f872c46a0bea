"""``drhcc keys DIR``: a certificate authority and one certificate per identity.

The layout and roles are ``agents.net.tls``'s. Keys are ECDSA P-256 (a signature costs
microseconds, and rustls, which zenoh uses, takes them), private keys PKCS#8 PEM with
mode 0600. The router's certificate names the hosts clients dial (``router_names``:
``localhost`` and ``127.0.0.1`` unless told), since clients verify the name.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agents.net.tls import (
    CA_CERT,
    CA_KEY,
    CERT,
    KEY,
    MANIFEST,
    OPERATOR,
    SIM,
    Identity,
    SecureDirError,
)

VALID_DAYS = 365
DEFAULT_ROUTER_NAMES = ("localhost", "127.0.0.1")


def plan_identities(robots: Sequence[int], hosts: Sequence[str] = ()) -> list[Identity]:
    """The identities of a secure swarm: sim, operator, then the agents.

    Without hosts, one agent identity per robot (``robot-<id>``). With hosts, one per
    host: ``NAME=IDS`` speaks for IDS (``0-9`` or ``0-4,7``); the robots no host names
    are split in contiguous blocks, in order, among the hosts given as a bare NAME.
    """
    from agents.node.args import parse_ids  # the one parser of id lists

    out = [Identity(SIM, "sim"), Identity(OPERATOR, "operator")]
    if not robots:
        raise SecureDirError("--robots is empty: name the robots, e.g. --robots 0-19")
    if not hosts:
        return out + [Identity(f"robot-{r}", "agent", (r,)) for r in robots]
    named: dict[str, tuple[int, ...]] = {}
    bare: list[str] = []
    for spec in hosts:
        name, sep, ids = spec.partition("=")
        if not name or not all(c.isalnum() or c in "._-" for c in name):
            raise SecureDirError(f"--hosts {spec!r}: a name is letters, digits, '.', '_', '-'")
        if name in named or name in bare or name in (SIM, OPERATOR):
            raise SecureDirError(f"--hosts {spec!r}: the name {name!r} is taken")
        if sep:
            try:
                named[name] = tuple(parse_ids(ids))
            except ValueError as err:
                raise SecureDirError(f"--hosts {spec!r}: {err}") from err
            outside = sorted(set(named[name]) - set(robots))
            if outside:
                raise SecureDirError(f"--hosts {spec!r}: robots {outside} are not in --robots")
        else:
            bare.append(name)
    left = [r for r in robots if not any(r in ids for ids in named.values())]
    if left and not bare:
        raise SecureDirError(f"robots {left} have no host: name them in --hosts NAME=IDS")
    share = {
        name: tuple(left[i * len(left) // len(bare) : (i + 1) * len(left) // len(bare)])
        for i, name in enumerate(bare)
    }
    order = [spec.partition("=")[0] for spec in hosts]
    return out + [Identity(name, "agent", named.get(name) or share[name]) for name in order]


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(names: Sequence[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def _certificate(
    subject: str,
    key: ec.EllipticCurvePrivateKey,
    issuer: tuple[x509.Name, ec.EllipticCurvePrivateKey] | None,
    names: Sequence[str] = (),
) -> x509.Certificate:
    """A certificate for ``subject`` signed by issuer (None: self-signed authority)."""
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)])
    issuer_name, signer = issuer if issuer else (name, key)
    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(issuer_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # hosts' clocks differ
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=issuer is None, path_length=None), True)
    )
    if issuer is None:
        builder = builder.add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), True
        )
    else:
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH]
        builder = builder.add_extension(x509.ExtendedKeyUsage(usages), False)
        builder = builder.add_extension(_san(names or ["localhost"]), False)
    return builder.sign(signer, hashes.SHA256())


def make_keys(
    root: Path,
    robots: Sequence[int],
    hosts: Sequence[str] = (),
    router_names: Sequence[str] = DEFAULT_ROUTER_NAMES,
) -> list[Identity]:
    """Write a secure directory at root (which must not hold one yet); returns the
    identities made."""
    identities = plan_identities(robots, hosts)
    if (root / MANIFEST).exists():
        raise SecureDirError(f"{root} already holds keys: pick a new directory")
    root.mkdir(parents=True, exist_ok=True)
    ca_key = _key()
    ca = _certificate("drhcc certificate authority", ca_key, None)
    _write_cert(root / CA_CERT, ca)
    _write_key(root / CA_KEY, ca_key)
    for ident in identities:
        folder = root / ident.name
        folder.mkdir(exist_ok=True)
        key = _key()
        names = router_names if ident.role == "sim" else [ident.cn]
        _write_cert(folder / CERT, _certificate(ident.cn, key, (ca.subject, ca_key), names))
        _write_key(folder / KEY, key)
    manifest = {
        "router_names": list(router_names),
        "identities": {
            i.name: {"role": i.role, **({"robots": list(i.robots)} if i.robots else {})}
            for i in identities
        },
    }
    (root / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return identities
