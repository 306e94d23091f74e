"""edge-keygen: make the secret files the link needs, chmod 600 from the first byte.

    edge-keygen mavlink /etc/mininet-edge/secrets/mavlink-key
    edge-keygen token --vehicle uav1 /etc/mininet-edge/secrets/ground-token --ground-file tokens.txt

``mavlink`` writes a random 32-byte MAVLink 2 signing key as 64 hex characters (give the same
key to the autopilot); ``--from-passphrase`` instead derives it as SHA-256 of a passphrase read
from stdin, which is what MAVProxy's ``signing setup PASSPHRASE`` puts on the autopilot. ``token`` writes a random bearer token for the drone's [uplink.settings]
token_file and, with --ground-file, appends ``VEHICLE TOKEN`` to edge-ground's --token-file.
Nothing secret is printed. An existing file is never overwritten.
"""

from __future__ import annotations

import json
import os
import secrets
import sys

from .. import cli
from ..outbox.envelope import valid_name


def _write_new(path: str, data: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _append_private(path: str, line: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    st = os.fstat(fd)
    if st.st_mode & 0o077:
        os.close(fd)
        raise PermissionError(f"{path} has mode {st.st_mode & 0o777:04o}; run `chmod 600 {path}` first")
    with os.fdopen(fd, "a") as f:
        f.write(line)


def build_parser() -> cli.Parser:
    p = cli.make_parser("edge-keygen", "Make MAVLink signing keys and uplink tokens (chmod 600 from the first "
                                       "byte; an existing file is never overwritten; nothing secret is printed).")
    sub = p.add_subparsers(dest="what", required=True, metavar="KIND", parser_class=cli.Parser)
    m = sub.add_parser("mavlink", help="a MAVLink 2 signing key (64 hex characters)",
                       description="Write a random 32-byte MAVLink 2 signing key as 64 hex characters.")
    m.add_argument("file", help="where to write the key (must not exist)")
    m.add_argument("--from-passphrase", action="store_true",
                   help="key = SHA-256(passphrase read from stdin), as MAVProxy `signing setup` does")
    cli.add_json(m, "what was written")
    t = sub.add_parser("token", help="a bearer token for the HTTP uplink",
                       description="Write a random bearer token for the drone's [uplink.settings] token_file.")
    t.add_argument("file", help="the drone's token_file (must not exist)")
    t.add_argument("--vehicle", required=True, help="the vehicle id (outbox.vehicle) the token is for")
    t.add_argument("--ground-file", help="append 'VEHICLE TOKEN' to this edge-ground --token-file")
    cli.add_json(t, "what was written")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)

    def body() -> int:
        try:
            return _run(p, a)
        except FileExistsError:
            raise cli.UsageError(f"{a.file} exists; not overwriting a secret") from None
        except OSError as e:
            raise cli.UsageError(str(e)) from None

    return cli.run_command("edge-keygen", body)


def _run(p, a) -> int:
    if a.what == "mavlink":
        if a.from_passphrase:
            import hashlib

            phrase = sys.stdin.readline().rstrip("\r\n")  # stdin, not argv: argv shows in `ps`
            if len(phrase) < 8:
                p.error("the passphrase (on stdin) must be at least 8 characters")
            key = hashlib.sha256(phrase.encode("utf-8")).digest()
        else:
            key = secrets.token_bytes(32)
        _write_new(a.file, key.hex() + "\n")
        done = {"kind": "mavlink", "file": a.file, "mode": "0600"}
        text = (f"edge-keygen: wrote a MAVLink signing key to {a.file} (mode 0600); set the same key on the "
                "autopilot, and [mavlink] signing_key_file to this file")
    else:
        if not valid_name(a.vehicle):
            p.error(f"--vehicle must be 1-64 of [A-Za-z0-9_.-], got {a.vehicle!r}")
        token = secrets.token_urlsafe(32)
        _write_new(a.file, token + "\n")
        if a.ground_file:
            _append_private(a.ground_file, f"{a.vehicle} {token}\n")
        done = {"kind": "token", "file": a.file, "mode": "0600", "vehicle": a.vehicle, "ground_file": a.ground_file}
        text = (f"edge-keygen: wrote the token for {a.vehicle} to {a.file} (mode 0600)"
                + (f" and added it to {a.ground_file}" if a.ground_file else
                   "; add 'VEHICLE TOKEN' to edge-ground's --token-file (or use --ground-file)"))
    if a.json:
        print(json.dumps(done))
    elif a.verbosity >= 0:
        print(text)
    return cli.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
