"""TLS contexts for the uplink (client) and edge-ground (server), built in one place with one-line
errors. Clients always verify the server's certificate and host name against the configured CA
(no "insecure" switch: a link that can be pointed at any server is not authenticated)."""

from __future__ import annotations

import ipaddress
import ssl
from pathlib import Path

from .secrets import SecretFileError, check_secret_file

__all__ = ["TLSConfigError", "client_context", "server_context", "check_public_file", "is_loopback"]


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address literal: the only peers credentials may reach without TLS.
    Names are not resolved (a DNS answer is not a reason to send a password in clear)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class TLSConfigError(ValueError):
    """A certificate, key or CA that cannot be used; one line naming the file."""


def check_public_file(path: str, what: str) -> Path:
    """Certificates and CA bundles are public, but they must exist."""
    p = Path(path)
    if not p.is_file():
        raise TLSConfigError(f"{what} {p} does not exist")
    return p


def _load_chain(ctx: ssl.SSLContext, cert_file: str, key_file: str, who: str) -> None:
    cert = check_public_file(cert_file, f"{who} certificate")
    key = check_secret_file(key_file, f"{who} private key")  # refuses a key others may read
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except ssl.SSLError as e:
        raise TLSConfigError(f"{who} certificate {cert} / key {key}: cannot load ({e.reason or e}); "
                             "is the key the one for this certificate, unencrypted PEM?") from None


def _load_ca(ctx: ssl.SSLContext, ca_file: str, what: str) -> None:
    ca = check_public_file(ca_file, what)
    try:
        ctx.load_verify_locations(cafile=str(ca))
    except ssl.SSLError as e:
        raise TLSConfigError(f"{what} {ca}: not a PEM certificate bundle ({e.reason or e})") from None


def client_context(ca_file: str, cert_file: str | None = None, key_file: str | None = None,
                   who: str = "tls") -> ssl.SSLContext:
    """Verify the server against ``ca_file``; present ``cert_file``/``key_file`` for mutual TLS."""
    if (cert_file is None) != (key_file is None):
        raise TLSConfigError(f"{who}: cert_file and key_file go together (mutual TLS needs both)")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)  # check_hostname + CERT_REQUIRED by default
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    if cert_file is not None:  # the key's mode is checked first: a leaked key matters more than a typo
        _load_chain(ctx, cert_file, key_file, f"{who} client")  # type: ignore[arg-type]
    _load_ca(ctx, ca_file, f"{who} CA file")
    return ctx


def server_context(cert_file: str, key_file: str, client_ca: str | None = None,
                   who: str = "tls") -> ssl.SSLContext:
    """Serve ``cert_file``; with ``client_ca``, only clients with a certificate it signed get in."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    _load_chain(ctx, cert_file, key_file, f"{who} server")
    if client_ca is not None:
        _load_ca(ctx, client_ca, f"{who} client CA file")
        ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx


__all__ += ["SecretFileError"]
