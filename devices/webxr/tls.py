"""HTTPS for the page: a self-signed certificate made on first use (``cryptography``), or the user's own.

A headset's browser grants WebXR only to a secure context: an ``https://`` page, or ``http://``
on localhost (the wired ``adb reverse`` path). The generated certificate is cached in the user's
config folder (``$XDG_CONFIG_HOME/xrtk/webxr``, default ``~/.config/xrtk/webxr``): ``cert.pem``
and ``key.pem`` (0600). Its subject alternative names are this host's name, ``localhost``,
``127.0.0.1`` and every IPv4 address of the host's interfaces; a cached certificate that lacks a
current address (the laptop moved to another network) or expires within a week is made again.
The browser warns once per certificate ("not private"): accept it, then the page loads.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
import os
import socket
import ssl
from pathlib import Path

log = logging.getLogger("xrtk.webxr")

CERT_NAME, KEY_NAME = "cert.pem", "key.pem"
VALID_DAYS = 825  # the longest validity Apple's browsers accept for a TLS server certificate


def config_dir() -> Path:
    """``$XDG_CONFIG_HOME/xrtk/webxr`` (default ``~/.config/xrtk/webxr``)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "xrtk" / "webxr"


def host_names() -> tuple[list[str], list[str]]:
    """(DNS names, IP addresses) the certificate must cover: this host and loopback."""
    names = ["localhost"]
    for n in (socket.gethostname(), socket.getfqdn()):
        if n and n not in names and not _is_ip(n):
            names.append(n)
    addresses = ["127.0.0.1"]
    try:
        from xrtk.devices.xrobotoolkit.discovery import local_interfaces

        for i in local_interfaces():
            if i.address not in addresses:
                addresses.append(i.address)
    except OSError:
        pass
    return names, addresses


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _covers(cert_pem: bytes, names: list[str], addresses: list[str]) -> bool:
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(cert_pem)
    soon = datetime.datetime.now(datetime.timezone.utc) + datetime.timedelta(days=7)
    if cert.not_valid_after_utc < soon:
        return False
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    have_names = set(san.get_values_for_type(x509.DNSName))
    have_ips = {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    return set(names) <= have_names and set(addresses) <= have_ips


def make_certificate(names: list[str], addresses: list[str]) -> tuple[bytes, bytes]:
    """A self-signed certificate (PEM) and its EC P-256 key (PEM) for these names and addresses."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"xrtk webxr ({names[-1]})")])
    now = datetime.datetime.now(datetime.timezone.utc)
    san = [x509.DNSName(n) for n in names] + [x509.IPAddress(ipaddress.ip_address(a)) for a in addresses]
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    key_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    return cert.public_bytes(serialization.Encoding.PEM), key_pem


def ensure_certificate(folder: Path | None = None) -> tuple[Path, Path]:
    """The cached self-signed certificate and key (made, or made again, when needed)."""
    folder = folder or config_dir()
    cert, key = folder / CERT_NAME, folder / KEY_NAME
    names, addresses = host_names()
    if cert.exists() and key.exists():
        try:
            if _covers(cert.read_bytes(), names, addresses):
                return cert, key
        except ValueError:
            pass  # unreadable: made again
    folder.mkdir(parents=True, exist_ok=True)
    cert_pem, key_pem = make_certificate(names, addresses)
    _write_private(key, key_pem)
    _write_private(cert, cert_pem)
    log.info("webxr: made a self-signed certificate for %s in %s", ", ".join(names + addresses), cert)
    return cert, key


def _write_private(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def server_context(cert: str | Path, key: str | Path) -> ssl.SSLContext:
    """A TLS server context for ``cert`` and ``key`` (PEM files)."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(str(cert), str(key))
    return ctx
