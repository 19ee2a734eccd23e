"""The run's certificates for Zenoh mutual TLS (`momarl launch --tls`, `momarl compose --tls`).

One run CA signs one certificate per process; the CA's private key is never written (nobody can mint another
certificate for the run once the run's files exist). In the TLS folder:

    ca.pem                     the run CA's certificate (every process trusts it and nothing else)
    <principal>.pem            the process's certificate: CN = principal ("agent-<i>" or "env"),
                               SAN = the host of its endpoint (an IP address or a DNS name), both
                               serverAuth and clientAuth (each process listens and connects)
    <principal>.key            its private key (PKCS#8 PEM, mode 0600; never logged)

The folder is mode 0700. Keys are ECDSA P-256; certificates are valid from one hour ago (clock skew) for
`days` days. `python -m momarl.agent_node.provision RUN_CONFIG` (agent_node/provision.py) writes them for a run
config that asks for TLS and has no certificates yet (the compose file's `prepare` service runs it).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Mapping
from pathlib import Path

CA_FILE = "ca.pem"
KEY_MODE = 0o600
DIR_MODE = 0o700


def cert_file(tls_dir: Path, principal: str) -> Path:
    return Path(tls_dir) / f"{principal}.pem"


def key_file(tls_dir: Path, principal: str) -> Path:
    return Path(tls_dir) / f"{principal}.key"


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host.strip("[]")))
    except ValueError:
        return x509.DNSName(host)


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "momarl run"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_private(path: Path, data: bytes) -> None:
    """Created 0600 from the start (never readable by others, not even briefly); replaced atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, KEY_MODE)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.chmod(0o644)
    os.replace(tmp, path)


def generate_run_pki(tls_dir: Path, hosts: Mapping[str, list[str]], days: int = 365,
                     ca_name: str = "momarl run CA") -> None:
    """A new CA and one certificate per principal (principal -> the SAN hosts of its endpoints) in tls_dir.

    Every call makes a new CA: certificates of two calls do not trust each other."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    tls_dir = Path(tls_dir)
    tls_dir.mkdir(parents=True, exist_ok=True)
    tls_dir.chmod(DIR_MODE)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(hours=1), now + dt.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = _name(ca_name)
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca = (x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(ca_ski, critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write_public(tls_dir / CA_FILE, ca.public_bytes(serialization.Encoding.PEM))
    for principal, sans in hosts.items():
        key = ec.generate_private_key(ec.SECP256R1())
        names = list(dict.fromkeys(sans))  # distinct, in order
        cert = (x509.CertificateBuilder().subject_name(_name(principal)).issuer_name(ca_subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                             crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName([_san(h) for h in names]), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(key_file(tls_dir, principal),
                       key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()))
        _write_public(cert_file(tls_dir, principal), cert.public_bytes(serialization.Encoding.PEM))


def endpoint_host(endpoint: str) -> str:
    """tls/10.0.0.7:7447 -> 10.0.0.7; tls/[::1]:7447 -> ::1; tls/agent-3:7447 -> agent-3."""
    addr = endpoint.split("/", 1)[1].split("#", 1)[0]
    host = addr.rsplit(":", 1)[0]
    return host.strip("[]")


def describe(tls_dir: Path, principal: str) -> dict:
    """CN, SANs and validity of a principal's certificate (for tests and `provision`'s report; no key material)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(cert_file(tls_dir, principal).read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {"cn": cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value,
            "issuer": cert.issuer.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value,
            "san": [str(v) for v in san.get_values_for_type(x509.DNSName)]
            + [str(v) for v in san.get_values_for_type(x509.IPAddress)],
            "not_after": cert.not_valid_after_utc.isoformat()}
