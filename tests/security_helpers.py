"""Helpers for the security tests: a throwaway CA with server and client certificates (openssl),
secret files with the right mode, and a Mosquitto broker with TLS, a password file and an ACL."""

from __future__ import annotations

import getpass
import os
import shutil
import subprocess
from pathlib import Path

from outbox_helpers import MOSQUITTO, Mosquitto, free_port

OPENSSL = shutil.which("openssl")
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or (
    "/usr/bin/mosquitto_passwd" if os.path.exists("/usr/bin/mosquitto_passwd") else None)


def _run(*args: str, cwd: Path) -> None:
    r = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {r.stderr.strip()}")


class TestPKI:
    """A CA (ca.crt) and leaf certificates it signs; keys are written chmod 600."""

    __test__ = False  # not a test class

    def __init__(self, d: Path, name: str = "ca"):
        if OPENSSL is None:
            raise RuntimeError("openssl not installed")
        self.dir = d
        d.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.ca = d / f"{name}.crt"
        self._ca_key = d / f"{name}.key"
        _run(OPENSSL, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(self._ca_key), "-out", str(self.ca), "-days", "2", "-subj", f"/CN=test {name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=d)
        os.chmod(self._ca_key, 0o600)

    def leaf(self, cn: str, server: bool = False) -> tuple[Path, Path]:
        """-> (cert, key) for CN=cn; a server certificate is valid for 127.0.0.1 and localhost."""
        key, csr, crt = self.dir / f"{cn}.key", self.dir / f"{cn}.csr", self.dir / f"{cn}.crt"
        ext = self.dir / f"{cn}.ext"
        lines = ["basicConstraints=critical,CA:FALSE", "subjectKeyIdentifier=hash", "authorityKeyIdentifier=keyid",
                 "keyUsage=critical,digitalSignature,keyEncipherment"]
        lines.append("extendedKeyUsage=serverAuth" if server else "extendedKeyUsage=clientAuth")
        if server:
            lines.append("subjectAltName=IP:127.0.0.1,DNS:localhost")
        ext.write_text("\n".join(lines) + "\n")
        _run(OPENSSL, "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={cn}", cwd=self.dir)
        _run(OPENSSL, "x509", "-req", "-in", str(csr), "-CA", str(self.ca), "-CAkey", str(self._ca_key),
             "-CAcreateserial", "-out", str(crt), "-days", "2", "-extfile", str(ext), cwd=self.dir)
        os.chmod(key, 0o600)
        return crt, key


def secret_file(path: Path, text: str, mode: int = 0o600) -> Path:
    path.write_text(text)
    os.chmod(path, mode)
    return path


class SecureMosquitto(Mosquitto):
    """Mosquitto on loopback with TLS only, no anonymous clients, a password file and an ACL that
    lets vehicle <u> write edge/<u>/keyframes/+ and read edge/<u>/keyframes/+/ack; user 'ground'
    reads every vehicle's keyframes and writes the acks."""

    def __init__(self, workdir: Path, pki: TestPKI, users: dict[str, str], require_certificate: bool = False):
        if MOSQUITTO is None or MOSQUITTO_PASSWD is None:
            raise RuntimeError("mosquitto / mosquitto_passwd not installed")
        super().__init__(workdir)
        crt, key = pki.leaf("localhost", server=True)
        passwd = workdir / f"passwd-{self.port}"
        passwd.write_text("")
        for user, pw in users.items():
            _run(MOSQUITTO_PASSWD, "-b", str(passwd), user, pw, cwd=workdir)
        os.chmod(passwd, 0o600)
        acl = workdir / f"acl-{self.port}"
        acl.write_text(
            "user ground\n"
            "topic read edge/+/keyframes/+\n"
            "topic write edge/+/keyframes/+/ack\n"
            "\n"
            "pattern write edge/%u/keyframes/+\n"
            "pattern read edge/%u/keyframes/+/ack\n"
        )
        os.chmod(acl, 0o600)
        self.conf.write_text(
            f"user {getpass.getuser()}\n"  # run as us: as root, mosquitto would drop to 'mosquitto'
            "per_listener_settings false\n"
            "persistence false\n"
            "allow_anonymous false\n"
            f"password_file {passwd}\n"
            f"acl_file {acl}\n"
            f"listener {self.port} 127.0.0.1\n"
            f"cafile {pki.ca}\n"
            f"certfile {crt}\n"
            f"keyfile {key}\n"
            f"require_certificate {'true' if require_certificate else 'false'}\n"
        )


__all__ = ["TestPKI", "SecureMosquitto", "secret_file", "free_port", "OPENSSL", "MOSQUITTO", "MOSQUITTO_PASSWD"]


# Uplink settings that drain a test queue in seconds (the real defaults pace for a radio link).
FAST = dict(rate_bytes_s=2_000_000, burst_bytes=200_000, ack_timeout_s=2.0, retry_base_s=0.2, retry_max_s=1.0,
            link_retry_max_s=0.3)


def drain_all(box, transport, timeout: float = 20) -> None:
    """Deliver everything queued in ``box`` over ``transport``; fails with the uplink's last error."""
    from edge.outbox import Uplink, UplinkConfig

    up = Uplink(box, transport, UplinkConfig(**FAST))
    try:
        assert up.drain(timeout), up.stats.last_error
    finally:
        up.stop()
