"""A secure directory: who is who on a secure swarm, and the TLS settings of a session.

``drhcc keys DIR`` writes it (``sim.launch.keys``); ``--secure DIR`` reads it. Layout::

    DIR/identities.json      the identities: name -> role and robots (below)
    DIR/ca.pem               the certificate authority every party trusts
    DIR/ca.key               the authority's key: keep it off the robots' hosts
    DIR/<name>/cert.pem      one identity's certificate (common name drhcc-<name>)
    DIR/<name>/key.pem       and its private key

Roles: ``sim`` (the simulator and its router: the only one that may speak for the
world), ``operator`` (may request faults), ``agent`` (may speak only for its robots).
A host needs ``ca.pem``, ``identities.json`` and its own identity's folder, nothing else.

Every link is TLS with mutual authentication: the router asks each client for a
certificate signed by the authority, and each client checks the router's certificate
against the names it dials (``verify_name_on_connect``). The router's access control
(``sim.launch.access``) then decides, by the certificate's common name, what each may say.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.errors import DrhccError

MANIFEST = "identities.json"
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
CERT, KEY = "cert.pem", "key.pem"
ROLES = ("sim", "operator", "agent")
#: the identity every simulator, router and republishing replay uses
SIM, OPERATOR = "sim", "operator"


class SecureDirError(DrhccError):
    """A secure directory that is missing, incomplete or does not fit the robots."""

    exit_code = 2


def common_name(name: str) -> str:
    """The certificate's common name of identity ``name``: what access control matches."""
    return f"drhcc-{name}"


@dataclass(frozen=True)
class Identity:
    """One certificate holder: ``role`` in ROLES; ``robots`` the ids an agent speaks for."""

    name: str
    role: str
    robots: tuple[int, ...] = ()

    @property
    def cn(self) -> str:
        return common_name(self.name)


@dataclass(frozen=True)
class SecureDir:
    """A secure directory, read and checked (``SecureDir.load``)."""

    root: Path
    identities: dict[str, Identity]
    router_names: tuple[str, ...]

    @staticmethod
    def load(root: Path | str) -> SecureDir:
        """Read DIR/identities.json; raises SecureDirError naming what is missing."""
        root = Path(root)
        manifest = root / MANIFEST
        if not manifest.is_file():
            raise SecureDirError(
                f"{manifest} not found: make the directory with drhcc keys {root} --robots 0-19"
            )
        try:
            raw = json.loads(manifest.read_text())
            identities = {
                name: Identity(name, str(v["role"]), tuple(int(r) for r in v.get("robots", ())))
                for name, v in raw["identities"].items()
            }
            router_names = tuple(str(n) for n in raw["router_names"])
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise SecureDirError(
                f"{manifest} is malformed ({err!r}): make it again with drhcc keys"
            ) from err
        bad = [i.name for i in identities.values() if i.role not in ROLES]
        if bad:
            raise SecureDirError(f"{manifest}: unknown role of {bad}; roles are {ROLES}")
        if not (root / CA_CERT).is_file():
            raise SecureDirError(f"{root / CA_CERT} not found: copy it from where keys were made")
        return SecureDir(root, identities, router_names)

    def agents(self) -> list[Identity]:
        """The agent identities, in the manifest's order."""
        return [i for i in self.identities.values() if i.role == "agent"]

    def for_robots(self, robots: Iterable[int]) -> Identity:
        """The agent identity that speaks for exactly these robots or, failing that, the
        smallest one that speaks for all of them."""
        want = set(robots)
        fits = [i for i in self.agents() if want <= set(i.robots)]
        if not fits:
            raise SecureDirError(
                f"no identity in {self.root} speaks for robots {sorted(want)}: make keys "
                f"with --robots covering them (and --hosts NAME=IDS for a process hosting "
                f"several)"
            )
        return min(fits, key=lambda i: (len(i.robots), i.name))

    def files(self, name: str) -> tuple[Path, Path]:
        """(certificate, private key) of identity ``name``; raises if not on this host."""
        if name not in self.identities:
            raise SecureDirError(f"{self.root} has no identity {name!r}")
        cert, key = self.root / name / CERT, self.root / name / KEY
        for path in (cert, key):
            if not path.is_file():
                raise SecureDirError(
                    f"{path} not found: this host needs identity {name!r}'s folder from "
                    f"where the keys were made"
                )
        return cert, key

    @property
    def ca(self) -> Path:
        return self.root / CA_CERT

    def tls_settings(self, name: str, listen: bool) -> dict[str, Any]:
        """``transport/link/tls`` of a session holding identity ``name``: a client offers
        its certificate (``enable_mtls`` on both sides, or it never sends it); a router
        also presents it to the clients that dial it."""
        cert, key = self.files(name)
        out: dict[str, Any] = {
            "root_ca_certificate": str(self.ca),
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "connect_certificate": str(cert),
            "connect_private_key": str(key),
        }
        if listen:
            out["listen_certificate"] = str(cert)
            out["listen_private_key"] = str(key)
        return out


def tls_endpoint(endpoint: str) -> str:
    """An endpoint moved to TLS: ``tcp/h:p`` -> ``tls/h:p``; ``tls/...`` unchanged."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise SecureDirError(f"endpoint {endpoint!r}: a secure swarm uses tls/HOST:PORT")
    return f"tls/{rest}"


def apply_tls(config: Any, secure: SecureDir, name: str, listen: bool) -> None:
    """Switch a zenoh.Config to mutual TLS as identity ``name`` (its endpoints must be
    ``tls/``: ``tls_endpoint``)."""
    config.insert_json5("transport/link/tls", json.dumps(secure.tls_settings(name, listen)))
