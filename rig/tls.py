"""TLS for the rig link (standard library :mod:`ssl`): the same framed protocol inside TLS 1.2+.

The server loads a certificate and its private key (``metatwin rig serve --tls CERT KEY``); the
client trusts the certificate authority file it is given (``--rig-ca FILE``; for a self-signed
pair, the certificate itself) and checks that the certificate names the host it connects to.
TLS hides the volts and states on the wire; the key's challenge-response still decides who may
connect.
"""

from __future__ import annotations

import ssl
from pathlib import Path

from metatwin.core.errors import ConfigError

__all__ = ["client_context", "server_context"]


def _readable(path: str | Path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {p}: no such file")
    return p


def server_context(cert_file: str | Path, key_file: str | Path) -> ssl.SSLContext:
    """A server context with the certificate chain ``cert_file`` and its private key ``key_file``."""
    cert, key = _readable(cert_file, "--tls certificate"), _readable(key_file, "--tls key")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(f"--tls {cert} {key}: cannot load the certificate and key "
                          f"({getattr(exc, 'reason', None) or exc})") from None
    return ctx


def client_context(ca_file: str | Path) -> ssl.SSLContext:
    """A client context that trusts only ``ca_file`` and checks the server's host name."""
    ca = _readable(ca_file, "--rig-ca")
    try:
        ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(ca))
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(f"--rig-ca {ca}: cannot load the certificate ({getattr(exc, 'reason', None) or exc})") \
            from None
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    return ctx
