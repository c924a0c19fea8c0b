#!/usr/bin/env bash
# Removes what ops/install/install-agent.sh installed on a robot: stops and disables
# navifleet-agent and zenohd, then deletes every file listed in
# /etc/navifleet/install-agent.manifest.
#
#   ops/install/uninstall-agent.sh [--purge] [--root DIR] [--dry-run]
#
# The state folder /var/lib/navifleet/agent — the episode spool (recorded episodes the trainer
# has not acknowledged yet) and the checkpoint cache — is kept, so a later install uploads what
# is left. `--purge` deletes it too (saying how many unacknowledged episodes go with it) and
# removes the navifleet system user. `--root DIR` works on a staged tree (no systemctl, no
# userdel); `--dry-run` prints what would be removed and removes nothing.
set -euo pipefail

ETC=/etc/navifleet
STATE=/var/lib/navifleet/agent
MANIFEST="$ETC/install-agent.manifest"
SERVICE_USER=navifleet

die() {
  echo "uninstall-agent.sh: error: $*" >&2
  exit 1
}

say() {
  echo "uninstall-agent.sh: $*"
}

ROOT="" PURGE=0 DRY_RUN=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --root)
      [[ $# -ge 2 && -n "$2" ]] || die "--root needs a value"
      ROOT="$2"
      shift 2
      ;;
    --purge) PURGE=1; shift ;;
    --dry-run) DRY_RUN=1; shift ;;
    -h | --help) sed -n '2,13p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) die "unknown argument '$1' (see --help)" ;;
  esac
done
if [[ -n "$ROOT" ]]; then
  [[ -d "$ROOT" ]] || die "--root $ROOT is not a folder"
elif [[ $DRY_RUN -eq 0 && "$(id -u)" -ne 0 ]]; then
  die "uninstalling from / needs root (use sudo, or --root DIR, or --dry-run)"
fi

# remove PATH: deletes ROOT/PATH (a file) if it exists.
remove() {
  local target="$ROOT$1"
  [[ -e "$target" || -L "$target" ]] || return 0
  if [[ $DRY_RUN -eq 1 ]]; then
    say "would remove $1"
  else
    rm -f "$target"
    say "removed $1"
  fi
}

if [[ -z "$ROOT" ]]; then
  for unit in navifleet-agent.service zenohd.service; do
    if systemctl list-unit-files "$unit" --no-legend 2>/dev/null | grep -q "$unit"; then
      if [[ $DRY_RUN -eq 1 ]]; then
        say "would run: systemctl disable --now $unit"
      else
        # SIGTERM: the agent records the running episode as interrupted into the spool.
        systemctl disable --now "$unit"
        say "stopped and disabled $unit"
      fi
    fi
  done
fi

if [[ -f "$ROOT$MANIFEST" ]]; then
  while IFS= read -r path; do
    [[ -z "$path" || "$path" == \#* ]] && continue
    # Only paths install-agent.sh writes: refuse anything else a damaged manifest might name.
    case "$path" in
      /usr/local/bin/navifleet-agent | /usr/local/bin/zenohd | /etc/systemd/system/*.service | "$ETC"/*) ;;
      *) die "$MANIFEST names $path, which install-agent.sh never installs" ;;
    esac
    [[ "$path" == "$MANIFEST" ]] && continue
    remove "$path"
  done <"$ROOT$MANIFEST"
  remove "$MANIFEST"
else
  say "no $MANIFEST: nothing installed by install-agent.sh here"
fi
# Operator overrides for the agent belong to the installation too; env files of other units stay.
remove "$ETC/navifleet-agent.env"
# Folders the removals left empty (pki/nodes/<robot>, keys, zenoh, /etc/navifleet itself).
if [[ $DRY_RUN -eq 0 && -d "$ROOT$ETC" ]]; then
  find "$ROOT$ETC" -depth -type d -empty -delete
fi

if [[ $PURGE -eq 1 ]]; then
  if [[ -d "$ROOT$STATE" ]]; then
    pending=$(find "$ROOT$STATE/spool" -maxdepth 1 -name '*.mcap*' ! -name '*.json' 2>/dev/null | wc -l)
    if [[ $DRY_RUN -eq 1 ]]; then
      say "would delete $STATE ($pending episode files in the spool were not acknowledged by the trainer)"
    else
      rm -rf "$ROOT$STATE"
      say "deleted $STATE ($pending unacknowledged episode files lost)"
    fi
  fi
  if [[ -z "$ROOT" ]] && getent passwd "$SERVICE_USER" >/dev/null; then
    if [[ $DRY_RUN -eq 1 ]]; then
      say "would remove the system user $SERVICE_USER"
    else
      userdel "$SERVICE_USER" && say "removed the system user $SERVICE_USER"
    fi
  fi
elif [[ -d "$ROOT$STATE" ]]; then
  say "kept $STATE (spool and checkpoint cache; --purge deletes it)"
fi

if [[ -z "$ROOT" && $DRY_RUN -eq 0 ]]; then
  systemctl daemon-reload
fi
say "done"
