#!/usr/bin/env bash
# Install edge-daemon as a systemd service on the companion computer.
#
#   sudo systemd/install.sh [--model FILE.onnx] [--venv /opt/mininet-edge/venv] [--secrets DIR] [--no-start] [--dry-run]
#
# Creates the system user mininet-edge (groups video, dialout), a virtualenv with this project
# (runtime only, no torch), /etc/mininet-edge/daemon.toml (from systemd/daemon.toml, never
# overwritten), the model in /var/lib/mininet-edge/model.onnx, and the unit, then enables and
# starts it. Secret files in /etc/mininet-edge/secrets (--secrets) are made root-only and passed
# to the service with LoadCredential= (a drop-in). --dry-run prints what it would do.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
venv=/opt/mininet-edge/venv
model=""
secrets=/etc/mininet-edge/secrets
start=1
dry=0
while (($#)); do
    case "$1" in
        --model) model="$2"; shift 2 ;;
        --venv) venv="$2"; shift 2 ;;
        --secrets) secrets="$2"; shift 2 ;;
        --no-start) start=0; shift ;;
        --dry-run) dry=1; shift ;;
        -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
    esac
done
run() { if ((dry)); then echo "+ $*"; else "$@"; fi; }

if ((!dry)) && [[ $(id -u) -ne 0 ]]; then
    echo "install.sh: run as root (sudo)" >&2; exit 1
fi
if [[ -n "$model" && ! -f "$model" ]]; then
    echo "install.sh: model $model does not exist" >&2; exit 1
fi

if ! getent passwd mininet-edge >/dev/null; then
    run useradd --system --home-dir /var/lib/mininet-edge --no-create-home --shell /usr/sbin/nologin \
        --groups video,dialout mininet-edge
fi
if [[ ! -x "$venv/bin/python" ]]; then
    run python3 -m venv "$venv"
fi
run "$venv/bin/pip" install -q "$repo"
run install -d -m 0755 /etc/mininet-edge
if [[ ! -f /etc/mininet-edge/daemon.toml ]]; then
    run install -m 0644 "$here/daemon.toml" /etc/mininet-edge/daemon.toml
fi
run install -d -o mininet-edge -g mininet-edge -m 0750 /var/lib/mininet-edge
if [[ -n "$model" ]]; then
    run install -o mininet-edge -g mininet-edge -m 0640 "$model" /var/lib/mininet-edge/model.onnx
fi
unit=/etc/systemd/system/edge-daemon.service
if ((dry)); then
    echo "+ write $unit (ExecStart=$venv/bin/edge-daemon ...)"
else
    sed "s#/opt/mininet-edge/venv#$venv#g" "$here/edge-daemon.service" > "$unit"
    chmod 0644 "$unit"
fi
# Secrets: root-only on disk; the service gets its own copies via LoadCredential= (docs/security.md).
dropin=/etc/systemd/system/edge-daemon.service.d/secrets.conf
if ((dry)); then
    bash "$here/secrets.sh" --dry-run "$secrets" "$dropin"
else
    bash "$here/secrets.sh" "$secrets" "$dropin"
fi
run systemctl daemon-reload
if ! run "$venv/bin/edge-daemon" --check-config --config /etc/mininet-edge/daemon.toml; then
    echo "install.sh: fix /etc/mininet-edge/daemon.toml, then: systemctl enable --now edge-daemon" >&2
    exit 1
fi
if ((start)); then
    run systemctl enable --now edge-daemon.service
    echo "install.sh: started; see: edge-daemon status, journalctl -u edge-daemon -f"
else
    run systemctl enable edge-daemon.service
fi
