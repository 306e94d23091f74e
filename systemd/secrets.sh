#!/usr/bin/env bash
# Make a secrets directory root-only and write the unit's LoadCredential= drop-in for its files.
#
#   systemd/secrets.sh [--dry-run] SECRETS_DIR DROPIN_FILE
#
# Called by install.sh (docs/security.md, "Secret files"). The directory becomes root:root 0700,
# even when it already existed with another owner; each regular file in it root:root, no group or
# other access. A symlink or a file with other hard links is skipped with a warning and gets no
# LoadCredential= line: chmod/chown would act on whatever it points to (say /etc/passwd), and
# systemd would hand the service the target's content.
set -euo pipefail
dry=0
if [[ "${1:-}" == "--dry-run" ]]; then dry=1; shift; fi
if (($# != 2)); then
    echo "secrets.sh: usage: secrets.sh [--dry-run] SECRETS_DIR DROPIN_FILE" >&2; exit 2
fi
secrets="$1"
dropin="$2"
run() { if ((dry)); then echo "+ $*"; else "$@"; fi; }

if [[ -L "$secrets" ]]; then
    echo "secrets.sh: $secrets is a symlink; give the real directory" >&2; exit 1
fi
if [[ -e "$secrets" && ! -d "$secrets" ]]; then
    echo "secrets.sh: $secrets is not a directory" >&2; exit 1
fi
run install -d -m 0700 "$secrets"
run chown root:root "$secrets"  # install -d leaves an existing directory's owner as it was
run chmod 0700 "$secrets"
creds=()
if [[ -d "$secrets" ]]; then
    for f in "$secrets"/*; do
        if [[ -L "$f" ]]; then
            echo "secrets.sh: skipping $f: a symlink (copy the secret itself into $secrets)" >&2
            continue
        fi
        [[ -f "$f" ]] || continue
        if (($(stat -c %h -- "$f") > 1)); then
            echo "secrets.sh: skipping $f: it has other hard links (copy the secret itself into $secrets)" >&2
            continue
        fi
        run chown root:root "$f"
        run chmod go-rwx "$f"
        creds+=("LoadCredential=$(basename "$f"):$f")
    done
fi
if ((${#creds[@]})); then
    if ((dry)); then
        echo "+ write $dropin:"; printf '    %s\n' "[Service]" "${creds[@]}"
    else
        install -d -m 0755 "$(dirname "$dropin")"
        printf '%s\n' "# Written by install.sh from $secrets" "[Service]" "${creds[@]}" > "$dropin"
        chmod 0644 "$dropin"
    fi
else
    run rm -f "$dropin"
fi
