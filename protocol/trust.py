"""Who may say what in a run: each process's identity, and the access rules generated from the scenario.

Every process of a secure run holds one identity named after its role (``server``, ``f1`` ..
``fN``, ``router``): a certificate whose common name is the role (mTLS), or the role as a
usrpwd user name. Zenoh's access control then lets each role do only what the protocol needs
(protocol/README.md's key table), on every process that can hear it:

- ``server``: put ``f<i>/sensors`` for every i; subscribe to the setpoint keys; its liveliness token;
- ``f<i>``: put ``f<i>/estimate`` and ``f<i>/setpoint``; subscribe to ``f<i>/sensors`` and the
  estimate keys of its G^f neighbours N_i^f; its liveliness token; watch the server's;
- ``router``: forwards what the others may say (their puts and tokens), and is trusted to.

Anything else is denied (``default_permission: deny``). The identity folder's layout:
``ca.pem``, ``<role>.pem``, ``<role>.key`` (0600), ``<role>.password`` (0600) and the listeners'
``users.txt`` (0600); launch/secure.py writes it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from protocol.keys import SERVER_ROLE, RunKeys, follower_name

__all__ = ["Identity", "Permissions", "Trust", "identity_roles", "ROUTER_ROLE", "role_permissions", "access_control",
           "MECHANISMS"]

ROUTER_ROLE = "router"
MECHANISMS = ("tls", "usrpwd")
"""How a secure run authenticates its links: ``tls`` (mTLS, certificates whose common names are the
roles) or ``usrpwd`` (Zenoh's user/password, one user per role); both with the same access rules."""


def identity_roles(followers: int) -> list[str]:
    """Every role of a team of ``followers``: the server, f1 .. fN, and a router."""
    return [SERVER_ROLE, *(follower_name(i) for i in range(followers)), ROUTER_ROLE]


@dataclass(frozen=True)
class Identity:
    """Role ``role``'s files in an identity folder (launch/secure.py writes them)."""

    folder: Path
    role: str

    @property
    def ca_path(self) -> Path:
        return Path(self.folder) / "ca.pem"

    @property
    def cert_path(self) -> Path:
        return Path(self.folder) / f"{self.role}.pem"

    @property
    def key_path(self) -> Path:
        return Path(self.folder) / f"{self.role}.key"

    @property
    def password_path(self) -> Path:
        return Path(self.folder) / f"{self.role}.password"

    @property
    def users_path(self) -> Path:
        return Path(self.folder) / "users.txt"


@dataclass(frozen=True)
class Permissions:
    """What one role may do on the wire (key expressions, each inside the run's namespace)."""

    put: tuple[str, ...]
    subscribe: tuple[str, ...]
    token: tuple[str, ...]
    """Liveliness tokens it may hold."""
    watch: tuple[str, ...]
    """Liveliness it may watch (subscribe to, query)."""


def role_permissions(keys: RunKeys, neighbors: list[list[int]], role: str) -> Permissions:
    """``role``'s permissions in run ``keys`` of a team with G^f ``neighbors`` (0-based): the key table
    of protocol/README.md, nothing more."""
    n = len(neighbors)
    if role == SERVER_ROLE:
        return Permissions(put=tuple(keys.sensors(i) for i in range(n)), subscribe=(keys.all_setpoints(),),
                           token=(keys.alive(SERVER_ROLE),), watch=(keys.all_alive(),))
    if role == ROUTER_ROLE:  # trusted to forward everything of the run (the others' tokens included)
        every = (f"{keys.root}/**",)
        return Permissions(put=every, subscribe=every, token=every, watch=every)
    i = keys.follower_of(f"{keys.root}/{role}")
    return Permissions(put=(keys.estimate(i), keys.setpoint(i)),
                       subscribe=(keys.sensors(i), *(keys.estimate(j) for j in neighbors[i])),
                       token=(keys.alive(role),), watch=(keys.alive(SERVER_ROLE), keys.alive(role)))


def _rules(role: str, p: Permissions, root: str) -> list[dict]:
    """Zenoh ACL rules for links authenticated as ``role``, as seen by any process it is linked to.

    Ingress: what ``role`` may say. Egress: what may be sent to it, i.e. what it subscribes to and
    watches. Declarations of other processes' subscriptions go to anyone of the run (they carry no
    data; a put still needs its own ingress rule).
    """
    def rule(tag, messages, flow, keys):
        return {"id": f"{role}.{tag}", "messages": messages, "flows": [flow], "permission": "allow",
                "key_exprs": list(keys)}

    everything, alive = [f"{root}/**"], [f"{root}/alive/**"]
    rules = [rule("put-in", ["put"], "ingress", p.put), rule("put-out", ["put"], "egress", p.subscribe),
             rule("sub-in", ["declare_subscriber"], "ingress", p.subscribe),
             rule("sub-out", ["declare_subscriber"], "egress", everything),
             rule("watch-in", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", p.watch),
             rule("watch-out", ["declare_liveliness_subscriber", "liveliness_query"], "egress", alive),
             rule("token-out", ["liveliness_token"], "egress", p.watch)]
    if p.token:
        rules.append(rule("token-in", ["liveliness_token"], "ingress", p.token))
    return [r for r in rules if r["key_exprs"]]


def access_control(keys: RunKeys, neighbors: list[list[int]], mechanism: str) -> dict:
    """The ``access_control`` block every process of the run enforces: deny by default, and each
    role's :func:`role_permissions` for links authenticated as that role (certificate common name
    under mTLS, user name under usrpwd)."""
    if mechanism not in MECHANISMS:
        raise ValueError(f"mechanism {mechanism!r}: one of {', '.join(MECHANISMS)}")
    by = "cert_common_names" if mechanism == "tls" else "usernames"
    rules, subjects, policies = [], [], []
    for role in identity_roles(len(neighbors)):
        mine = _rules(role, role_permissions(keys, neighbors, role), keys.root)
        rules += mine
        subjects.append({"id": role, by: [role]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True)
class Trust:
    """How one process of a secure run authenticates and what it enforces: applied by
    protocol.transport.zenoh_config to the session's configuration."""

    identity: Identity
    mechanism: str
    acl: dict

    @classmethod
    def for_role(cls, folder, role: str, *, keys: RunKeys, neighbors: list[list[int]],
                 mechanism: str = "tls") -> "Trust":
        """Role ``role``'s trust from identity folder ``folder``; ValueError naming a missing file."""
        ident = Identity(Path(folder), role)
        need = [ident.ca_path, ident.cert_path, ident.key_path] if mechanism == "tls" else [ident.password_path]
        for path in need:
            if not path.is_file():
                raise ValueError(f"--secure {folder}: {path.name} missing (role {role}; docs/security.md)")
        return cls(ident, mechanism, access_control(keys, neighbors, mechanism))

    def apply(self, cfg: dict, *, listens: bool) -> dict:
        """``cfg`` (a Zenoh configuration as plain data) with this process's authentication and ACL.

        mTLS: every endpoint becomes ``tls/`` (a ``tcp/`` one is moved over; any other protocol is
        refused), names are not checked against addresses (the identity is the common name, checked
        by the ACL, so certificates need not list each machine's address). usrpwd: ``listens``
        processes check whoever connects against users.txt.
        """
        out = json.loads(json.dumps(cfg))
        ident = self.identity
        transport = out.setdefault("transport", {})
        if self.mechanism == "tls":
            for side in ("listen", "connect"):
                eps = out.get(side, {}).get("endpoints", [])
                out.setdefault(side, {})["endpoints"] = [_tls_endpoint(ep) for ep in eps]
            transport.setdefault("link", {})["tls"] = {
                "root_ca_certificate": str(ident.ca_path),
                "listen_certificate": str(ident.cert_path), "listen_private_key": str(ident.key_path),
                "connect_certificate": str(ident.cert_path), "connect_private_key": str(ident.key_path),
                "enable_mtls": True, "verify_name_on_connect": False}
        else:
            auth = {"user": ident.role, "password": ident.password_path.read_text().strip()}
            if listens:
                if not ident.users_path.is_file():
                    raise ValueError(f"--secure {ident.folder}: users.txt missing (a listener needs it)")
                auth["dictionary_file"] = str(ident.users_path)
            transport.setdefault("auth", {})["usrpwd"] = auth
        if self.mechanism == "tls" or listens:
            # usrpwd names only whoever connects to a listener: a connecting side could not tell who
            # its listener is, so the listener (the router) enforces the rules and the client trusts it
            out["access_control"] = self.acl
        return out


def _tls_endpoint(ep: str) -> str:
    proto, sep, rest = ep.partition("/")
    if proto in ("tcp", "tls") and sep:
        return f"tls/{rest}"
    raise ValueError(f"endpoint {ep!r}: a secure run links over tcp or tls only")
