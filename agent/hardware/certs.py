"""A small PKI for a multi-host cell: one CA and one certificate per identity (EC P-256).

The Zenoh access-control subjects match the certificates' common names: `robot-pc` (the
router), `gpu-host` (the reasoning worker), `operator` (arm, disarm, e-stop). The router's
certificate also names the hosts and addresses clients dial (`router_hosts`), since clients
verify it on connect. Keys are written 0600; keep `ca.key` offline once the certificates exist.
"""

from __future__ import annotations

import datetime
import ipaddress
from dataclasses import dataclass
from pathlib import Path

IDENTITIES = ("robot-pc", "gpu-host", "operator")
ROUTER_IDENTITY = "robot-pc"


@dataclass(frozen=True)
class Issued:
    name: str
    cert: Path
    key: Path


def _x509():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise RuntimeError("the `cryptography` package is needed: pip install cryptography") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _san(hosts):
    x509 = _x509()[0]
    names = []
    for h in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _write(path: Path, data: bytes, private: bool) -> None:
    path.write_bytes(data)
    path.chmod(0o600 if private else 0o644)


def generate(out: Path, identities=IDENTITIES, router_hosts=("localhost", "127.0.0.1"),
             days: int = 365, force: bool = False) -> list[Issued]:
    """Writes ca.pem/ca.key and <name>.pem/<name>.key for each identity under `out`."""
    x509, hashes, serialization, ec, EKU, NameOID = _x509()
    out.mkdir(parents=True, exist_ok=True)
    targets = [out / "ca.pem"] + [out / f"{n}.pem" for n in identities]
    existing = [p for p in targets if p.exists()]
    if existing and not force:
        raise FileExistsError(f"{existing[0]} exists; a new CA would invalidate every issued "
                              "certificate (pass --force to replace them all)")
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fast-ecot-agent"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(k):
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("ecot-ca")).issuer_name(name("ecot-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
          .sign(ca_key, hashes.SHA256()))
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM), private=False)
    _write(out / "ca.key", pem_key(ca_key), private=True)
    issued = []
    for ident in identities:
        key = ec.generate_private_key(ec.SECP256R1())
        hosts = [ident] + (list(router_hosts) if ident == ROUTER_IDENTITY else [])
        cert = (x509.CertificateBuilder().subject_name(name(ident)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(_san(hosts), critical=False)
                .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                    ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(out / f"{ident}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)
        _write(out / f"{ident}.key", pem_key(key), private=True)
        issued.append(Issued(ident, out / f"{ident}.pem", out / f"{ident}.key"))
    return issued


def common_name(cert_path: Path) -> str:
    x509, *_rest, NameOID = _x509()
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
