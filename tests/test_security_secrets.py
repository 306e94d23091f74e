"""Secret files: refused when group/others may read them (uplink, edge-ground, edge-queue, daemon),
read from $CREDENTIALS_DIRECTORY under systemd, never printed; edge-keygen; the unit's credentials."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from edge.outbox import make_transport
from edge.security import Secret, SecretFileError, read_secret, resolve_secret_path
from edge.security.mavlink_signing import load_signing_key

from helpers import make_red_text_model, secret_file

REPO = Path(__file__).resolve().parents[1]


def run(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=60,
                          env={**os.environ, **(env or {})})


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_a_secret_others_may_read_is_refused_naming_file_and_fix(tmp_path, mode):
    f = secret_file(tmp_path / "mqtt-password", "pw", mode=mode)
    with pytest.raises(SecretFileError) as e:
        make_transport("mqtt", {"username": "uav1", "password_file": str(f)})
    msg = str(e.value)
    assert str(f) in msg and f"mode {mode:04o}" in msg and f"chmod 600 {f}" in msg and "\n" not in msg
    os.chmod(f, 0o600)
    assert make_transport("mqtt", {"username": "uav1", "password_file": str(f)}) is not None
    os.chmod(f, 0o400)
    assert read_secret(f).text() == "pw"


def test_every_secret_kind_is_checked(tmp_path):
    loose = secret_file(tmp_path / "loose", "x" * 40, mode=0o644)
    crt = secret_file(tmp_path / "c.crt", "not used", mode=0o644)
    for kind, settings in (("http", {"url": "http://127.0.0.1:1/v1/keyframes", "token_file": str(loose)}),
                           ("http", {"url": "https://127.0.0.1:1/v1/keyframes", "ca_file": str(crt),
                                     "cert_file": str(crt), "key_file": str(loose)}),
                           ("mqtt", {"ca_file": str(crt), "cert_file": str(crt), "key_file": str(loose)})):
        with pytest.raises(ValueError, match=r"mode 0644.*chmod 600"):
            make_transport(kind, settings)
    with pytest.raises(ValueError, match="does not exist"):
        make_transport("mqtt", {"username": "u", "password_file": str(tmp_path / "missing")})
    with pytest.raises(ValueError, match="is empty"):
        make_transport("mqtt", {"username": "u", "password_file": str(secret_file(tmp_path / "e", "\n"))})


def test_secret_values_do_not_print():
    s = Secret(b"hunter2-hunter2", "/etc/x")
    assert "hunter2" not in repr(s) + str(s) + f"{s}" and "/etc/x" in repr(s)
    assert s == Secret(b"hunter2-hunter2") and s != Secret(b"other")


def test_systemd_credentials_directory_copy_is_preferred(tmp_path, monkeypatch):
    configured = tmp_path / "etc" / "mavlink-key"  # root-only on disk: not even there for us
    creds = tmp_path / "creds"
    creds.mkdir()
    secret_file(creds / "mavlink-key", "ab" * 32, mode=0o400)  # what LoadCredential= gives the service
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert resolve_secret_path(configured) == creds / "mavlink-key"
    assert load_signing_key(str(configured)).reveal() == bytes.fromhex("ab" * 32)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY")
    with pytest.raises(SecretFileError, match="does not exist"):
        load_signing_key(str(configured))


def test_edge_ground_refuses_to_start_with_a_readable_token_file(tmp_path):
    tokens = secret_file(tmp_path / "tokens", f"uav1 {'t' * 40}\n", mode=0o644)
    r = run("-m", "ground", "--root", str(tmp_path / "g"), "--http", "127.0.0.1:0",
            "--token-file", str(tokens))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"chmod 600 {tokens}" in lines[0] and "t" * 40 not in r.stderr
    assert not (tmp_path / "g").exists()  # refused before it opened anything


def test_edge_queue_drain_refuses_a_readable_password_file(tmp_path):
    pw = secret_file(tmp_path / "pw", "secret", mode=0o644)
    conf = tmp_path / "q.toml"
    conf.write_text(f'[outbox]\nroot = "{tmp_path / "box"}"\nvehicle = "uav1"\nmin_free_bytes = 0\n'
                    f'[mqtt]\nusername = "uav1"\npassword_file = "{pw}"\n')
    from edge.outbox import Outbox, OutboxConfig

    Outbox(OutboxConfig(root=str(tmp_path / "box"), min_free_bytes=0)).close()  # edge-queue needs an outbox
    r = run("-m", "edge.outbox.cli", "--config", str(conf), "drain", "--mqtt", "127.0.0.1:1")
    assert r.returncode == 2 and f"chmod 600 {pw}" in r.stderr, r.stderr


def _daemon_config(tmp_path, mavlink: str = "", uplink: str = "") -> Path:
    model = make_red_text_model(tmp_path / "model.onnx")  # --check-config loads it
    conf = tmp_path / "daemon.toml"
    conf.write_text(f'[model]\npath = "{model}"\n[outbox]\nroot = "{tmp_path / "box"}"\n'
                    f'[mavlink]\n{mavlink}\n[uplink]\n{uplink}\n')
    return conf


@pytest.mark.slow
def test_daemon_refuses_to_start_with_a_readable_signing_key(tmp_path):
    key = secret_file(tmp_path / "mavlink-key", "00" * 32, mode=0o644)
    conf = _daemon_config(tmp_path, f'signing_key_file = "{key}"')
    r = run("-m", "edge.daemon", "--check-config", "--config", str(conf))
    assert r.returncode == 2  # bad input (docs/cli.md)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "signing_key_file" in lines[0] and f"chmod 600 {key}" in lines[0], r.stderr
    os.chmod(key, 0o600)
    assert run("-m", "edge.daemon", "--check-config", "--config", str(conf)).returncode == 0
    # under systemd the same config reads the credential copy (and never the root-only original)
    os.chmod(key, 0o644)
    creds = tmp_path / "creds"
    creds.mkdir()
    secret_file(creds / "mavlink-key", "11" * 32, mode=0o400)
    r = run("-m", "edge.daemon", "--check-config", "--config", str(conf), env={"CREDENTIALS_DIRECTORY": str(creds)})
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_daemon_refuses_a_readable_uplink_password_but_status_does_not_need_it(tmp_path):
    pw = secret_file(tmp_path / "pw", "secret", mode=0o644)
    conf = _daemon_config(tmp_path, uplink=f'transport = "mqtt"\n[uplink.settings]\nusername = "drone"\n'
                                           f'password_file = "{pw}"\n')
    r = run("-m", "edge.daemon", "--check-config", "--config", str(conf))
    assert r.returncode == 2 and "[uplink]" in r.stderr and f"chmod 600 {pw}" in r.stderr, r.stderr
    from edge.daemon.config import load_config

    load_config(conf)  # `edge-daemon status` reads no secrets


def test_daemon_config_signing_keys_are_validated(tmp_path):
    from edge.daemon.config import ConfigError, load_config, preflight

    with pytest.raises(ConfigError, match="signing_allow_unsigned: unknown message 'NOT_A_MESSAGE'"):
        load_config(_daemon_config(tmp_path, 'signing_allow_unsigned = ["NOT_A_MESSAGE"]'))
    with pytest.raises(ConfigError, match=r"signing_link_id must be in 0..255"):
        load_config(_daemon_config(tmp_path, "signing_link_id = 300"))
    bad = secret_file(tmp_path / "k", "not a key")
    with pytest.raises(ConfigError, match="expected 64 hex characters"):
        preflight(load_config(_daemon_config(tmp_path, f'signing_key_file = "{bad}"')))


@pytest.mark.parametrize("vehicle", ["uav3\n", "uav 3", "../uav3", ".."])
def test_keygen_refuses_a_vehicle_name_that_is_not_one(tmp_path, vehicle):
    r = run("-m", "edge.security.keygen", "token", "--vehicle", vehicle, str(tmp_path / "tok"))
    assert r.returncode == 2 and "--vehicle must be 1-64 of" in r.stderr
    assert not (tmp_path / "tok").exists()


def test_keygen_writes_private_files_and_never_overwrites(tmp_path):
    key = tmp_path / "mavlink-key"
    r = run("-m", "edge.security.keygen", "mavlink", str(key))
    assert r.returncode == 0 and (key.stat().st_mode & 0o777) == 0o600
    assert len(load_signing_key(str(key)).reveal()) == 32 and key.read_text().strip() not in r.stdout
    assert run("-m", "edge.security.keygen", "mavlink", str(key)).returncode == 2
    import hashlib

    phrase_key = tmp_path / "from-phrase"
    r = subprocess.run([sys.executable, "-m", "edge.security.keygen", "mavlink", "--from-passphrase",
                        str(phrase_key)], cwd=REPO, input="correct horse battery\n", capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert load_signing_key(str(phrase_key)).reveal() == hashlib.sha256(b"correct horse battery").digest()
    tok, ground = tmp_path / "uav1.token", tmp_path / "ground-tokens"
    r = run("-m", "edge.security.keygen", "token", "--vehicle", "uav1", str(tok), "--ground-file", str(ground))
    assert r.returncode == 0 and (ground.stat().st_mode & 0o777) == 0o600
    from ground.receiver import TokenTable

    assert TokenTable.load(str(ground)).identify(tok.read_text().strip()) == "uav1"
    assert tok.read_text().strip() not in r.stdout + r.stderr


def test_install_passes_secret_files_as_credentials(tmp_path):
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    secret_file(secrets / "mavlink-key", "00" * 32)
    secret_file(secrets / "mqtt-password", "pw", mode=0o644)
    r = subprocess.run(["bash", str(REPO / "systemd" / "install.sh"), "--dry-run", "--no-start", "--venv",
                        str(tmp_path / "venv"), "--secrets", str(secrets)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"LoadCredential=mavlink-key:{secrets}/mavlink-key" in r.stdout
    assert f"LoadCredential=mqtt-password:{secrets}/mqtt-password" in r.stdout
    assert f"chmod go-rwx {secrets}/mqtt-password" in r.stdout


def test_unit_with_credentials_verifies(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (Debian package 'systemd')")
    text = (REPO / "systemd" / "edge-daemon.service").read_text()
    text = text.replace("/opt/mininet-edge/venv/bin/edge-daemon", sys.executable)
    text = text.replace("\n[Install]", "\nLoadCredential=mavlink-key:/etc/mininet-edge/secrets/mavlink-key\n\n[Install]")
    unit = tmp_path / "edge-daemon.service"
    unit.write_text(text)
    r = subprocess.run([exe, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    if "offline" in r.stderr.lower() and "fail" in r.stderr.lower() and r.returncode:
        pytest.skip(f"systemd-analyze cannot run here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0 and r.stdout == r.stderr == "", r.stdout + r.stderr


def test_install_never_follows_links_in_the_secrets_dir_and_takes_it_for_root(tmp_path):
    """install.sh's secrets step (systemd/secrets.sh): a symlink or hard link in the secrets directory
    could point at any file (chmod/chown would act on it, systemd would hand its content to the
    service); a directory someone else made beforehand must end up root's."""
    secrets = tmp_path / "secrets"
    secrets.mkdir(mode=0o777)
    key = secret_file(secrets / "mavlink-key", "00" * 32, mode=0o644)
    victim, other = tmp_path / "victim", tmp_path / "other"
    victim.write_text("not a secret of ours")
    other.write_text("nor this")
    os.chmod(victim, 0o644)
    os.chmod(other, 0o644)
    (secrets / "passwd-link").symlink_to(victim)
    os.link(other, secrets / "hard-link")
    r = subprocess.run(["bash", str(REPO / "systemd" / "install.sh"), "--dry-run", "--no-start", "--venv",
                        str(tmp_path / "venv"), "--secrets", str(secrets)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "passwd-link" not in r.stdout and "hard-link" not in r.stdout  # no chmod, no LoadCredential=
    assert f"chown root:root {secrets}" in r.stdout and f"LoadCredential=mavlink-key:{key}" in r.stdout
    assert "skipping" in r.stderr and "symlink" in r.stderr and "hard links" in r.stderr
    if os.geteuid() != 0:
        pytest.skip("the real run (chown to root) needs root")
    os.chown(secrets, 65534, 65534)  # made by someone else, world-writable
    os.chown(key, 65534, 65534)
    dropin = tmp_path / "dropin" / "secrets.conf"
    r = subprocess.run(["bash", str(REPO / "systemd" / "secrets.sh"), str(secrets), str(dropin)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    st = secrets.stat()
    assert (st.st_uid, st.st_gid, st.st_mode & 0o777) == (0, 0, 0o700)
    st = key.stat()
    assert (st.st_uid, st.st_mode & 0o777) == (0, 0o600)
    assert victim.stat().st_mode & 0o777 == 0o644 and other.stat().st_mode & 0o777 == 0o644
    assert [line for line in dropin.read_text().splitlines() if line.startswith("LoadCredential=")] == [
        f"LoadCredential=mavlink-key:{key}"]
