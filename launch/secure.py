"""Identities for a secure run: a CA and one certificate per role, made with ``cryptography``.

    corral secure init DIR [--scenario S] [--days D]   a CA and every role's key pair, once (runs across machines)

``corral run`` (secure by default) makes a fresh set per run with :func:`issue_identities`: its CA's
private key never touches the disk (it signs the role certificates and is dropped), so the set is
worth nothing once the run is over, and the launcher deletes the role keys when the run ends.
``corral secure init`` keeps the CA key (``ca.key``) so more roles can be issued later; it stays on
the machine that ran the command. What goes where is protocol.trust's layout: ``ca.pem`` (public,
every machine), ``<role>.pem`` (public) and ``<role>.key`` (private: only the machine that runs
``<role>``). Private keys are written 0600 in a 0700 folder, never printed, never on a command line.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import ipaddress
import os
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol.trust import Identity, identity_roles

__all__ = ["issue_identities", "main"]

_CURVE = ec.SECP256R1()  # P-256: the cheapest handshake rustls (Zenoh's TLS) accepts for both sides
_CLOCK_SKEW = _dt.timedelta(minutes=5)  # certificates valid from a little before now, for clocks that differ


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_private(path: Path, data: bytes) -> None:
    """``data`` into a new file readable by its owner only (0600 from the start: never world-readable)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _private_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _ca(now, days: float, label: str):
    key = ec.generate_private_key(_CURVE)
    name = _name(f"corral CA {label}")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - _CLOCK_SKEW)
            .not_valid_after(now + _dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _role_cert(role: str, ca_key, ca_cert, now, days: float):
    """A role's key and certificate: common name = the role (what the ACL's cert_common_names match);
    a peer both listens and connects, so it is a TLS server and client alike."""
    key = ec.generate_private_key(_CURVE)
    cert = (x509.CertificateBuilder().subject_name(_name(role)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - _CLOCK_SKEW).not_valid_after(now + _dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def issue_identities(folder: Path, roles: list[str], *, days: float = 1.0, keep_ca_key: bool = False,
                     label: str = "run") -> Path:
    """A fresh CA in ``folder`` and a certificate, key and usrpwd password for every role; returns ``folder``.

    ``folder`` must not exist or be empty; it is made 0700. Without ``keep_ca_key`` the CA's private
    key is never written: the set can sign nothing more.
    """
    import secrets

    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    if any(folder.iterdir()):
        raise FileExistsError(f"{folder}: not empty (identities are issued into a fresh folder)")
    now = _dt.datetime.now(_dt.timezone.utc)
    ca_key, ca_cert = _ca(now, days, label)
    layout = Identity(folder, "server")
    layout.ca_path.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    if keep_ca_key:
        _write_private(folder / "ca.key", _private_pem(ca_key))
    passwords = []
    for role in roles:
        key, cert = _role_cert(role, ca_key, ca_cert, now, days)
        ident = Identity(folder, role)
        ident.cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(ident.key_path, _private_pem(key))
        password = secrets.token_urlsafe(24)
        _write_private(ident.password_path, password.encode())
        passwords.append(f"{role}:{password}\n")
    # the listeners' usrpwd dictionary: every role's password (a listener checks whoever connects)
    _write_private(layout.users_path, "".join(passwords).encode())
    return folder


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="corral secure", description="Identities for secure corral runs.")
    sub = ap.add_subparsers(dest="action", required=True)
    init = sub.add_parser("init", help="write a CA and every role's certificate and key into DIR (docs/security.md)")
    init.add_argument("dir", type=Path, metavar="DIR")
    init.add_argument("--scenario", default="paper-tuned", help="the team whose roles get identities")
    init.add_argument("--days", type=float, default=30.0, help="how long the certificates are valid [days]")
    args = ap.parse_args(argv)
    from protocol.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    if not args.days > 0:
        print("refused: --days must be positive", file=sys.stderr)
        return 2
    try:
        issue_identities(args.dir, identity_roles(sc.team.followers), days=args.days, keep_ca_key=True,
                         label=args.dir.name)
    except (FileExistsError, OSError) as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    roles = identity_roles(sc.team.followers)
    print(f"wrote a CA and {len(roles)} identities ({', '.join(roles)}) into {args.dir}; "
          f"give each machine ca.pem and only its own <role>.pem, <role>.key, <role>.password "
          f"(and the listeners users.txt); ca.key stays here (docs/security.md)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
