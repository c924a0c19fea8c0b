#!/usr/bin/env bash
# Installs navifleet on one robot: the agent binary, its config, the trainer's public key, the
# robot's TLS files and router config, (optionally) the zenohd binary, the state folders and the
# systemd units; then enables and starts zenohd + navifleet-agent.
#
#   ops/install/install-agent.sh --robot r17 --groups site-a,canary --deployment fleet \
#       --trusted-key trainer.pub --pki pki/ --zenoh zenoh/ [--binary PATH] [--zenohd PATH] \
#       [--root DIR] [--dry-run]
#
# Inputs: `--pki` is a `navifleet-ops pki` output folder (pki/ca.crt, pki/nodes/<robot>/cert.pem,
# key.pem); `--zenoh` a `navifleet-ops zenoh-config` output folder (zenoh/robot-<robot>.json5).
# `--root DIR` stages everything under DIR instead of / (image builds, tests): no user is created,
# nothing is chowned, systemctl is not run. `--dry-run` prints what would change and changes
# nothing (the config is still checked, in a temporary folder).
#
# Idempotent: a re-run with the same inputs changes nothing; with a new binary it replaces it
# atomically (write a sibling, rename over) and restarts the services. The spool and checkpoint
# cache (/var/lib/navifleet/agent) are never touched. What was installed is listed in
# /etc/navifleet/install-agent.manifest, which uninstall-agent.sh reads.
#
# Layout on the robot:
#   /usr/local/bin/navifleet-agent, /usr/local/bin/zenohd (with --zenohd)
#   /etc/navifleet/agent.toml                 ops/examples/agent.toml, robot id and groups filled in
#   /etc/navifleet/navifleet.env              NAVIFLEET_DEPLOYMENT=<deployment>
#   /etc/navifleet/zenohd.env                 ZENOHD_CONFIG=/etc/navifleet/zenoh/robot.json5
#   /etc/navifleet/keys/trainer.pub           the trusted trainer key
#   /etc/navifleet/pki/ca.crt                 0644 (the layout `navifleet-ops zenoh-config
#   /etc/navifleet/pki/nodes/<robot>/cert.pem   --pki-dir-on-nodes /etc/navifleet/pki` names)
#   /etc/navifleet/pki/nodes/<robot>/key.pem  0600, owned by navifleet (zenohd presents it)
#   /etc/navifleet/zenoh/robot.json5          the robot router config, TLS paths pointed at pki/
#   /var/lib/navifleet/agent/{spool,checkpoints}  0750 navifleet
#   /etc/systemd/system/{zenohd,navifleet-agent}.service
set -euo pipefail

SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
OPS_DIR="$(dirname "$SCRIPT_DIR")"
REPO_DIR="$(dirname "$OPS_DIR")"
TEMPLATE="$OPS_DIR/examples/agent.toml"
UNITS=("$OPS_DIR/systemd/zenohd.service" "$OPS_DIR/systemd/navifleet-agent.service")
SERVICE_USER=navifleet

# Paths on the target system (prefixed with --root when staging).
BIN_DIR=/usr/local/bin
ETC=/etc/navifleet
STATE=/var/lib/navifleet/agent
UNIT_DIR=/etc/systemd/system
MANIFEST="$ETC/install-agent.manifest"

usage() {
  sed -n '2,20p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
}

die() {
  echo "install-agent.sh: error: $*" >&2
  exit 1
}

say() {
  echo "install-agent.sh: $*"
}

ROBOT="" GROUPS_CSV="" BINARY="" ZENOHD="" TRUSTED_KEY="" PKI="" ZENOH="" ROOT="" DEPLOYMENT=""
DRY_RUN=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --robot | --groups | --binary | --zenohd | --trusted-key | --pki | --zenoh | --root | --deployment)
      [[ $# -ge 2 && -n "$2" ]] || die "$1 needs a value"
      case "$1" in
        --robot) ROBOT="$2" ;;
        --groups) GROUPS_CSV="$2" ;;
        --binary) BINARY="$2" ;;
        --zenohd) ZENOHD="$2" ;;
        --trusted-key) TRUSTED_KEY="$2" ;;
        --pki) PKI="$2" ;;
        --zenoh) ZENOH="$2" ;;
        --root) ROOT="$2" ;;
        --deployment) DEPLOYMENT="$2" ;;
      esac
      shift 2
      ;;
    --dry-run) DRY_RUN=1; shift ;;
    -h | --help) usage; exit 0 ;;
    *) die "unknown argument '$1' (see --help)" ;;
  esac
done

# ---- inputs -----------------------------------------------------------------------------------

errors=()
need() { errors+=("$1"); }

[[ -n "$ROBOT" ]] || need "missing --robot ID (the robot's inventory id and certificate name)"
[[ -n "$GROUPS_CSV" ]] || need "missing --groups G1[,G2...] (at least one group, e.g. the site)"
[[ -n "$TRUSTED_KEY" ]] || need "missing --trusted-key FILE (the trainer's trainer.pub)"
[[ -n "$PKI" ]] || need "missing --pki DIR (the output folder of \`navifleet-ops pki\`)"
[[ -n "$ZENOH" ]] || need "missing --zenoh DIR (the output folder of \`navifleet-ops zenoh-config\`)"
if [[ -n "$ROBOT" && ! "$ROBOT" =~ ^[A-Za-z0-9_-]{1,40}$ ]]; then
  need "--robot '$ROBOT' is not 1-40 characters of [A-Za-z0-9_-]"
fi
GROUPS_LIST=()
if [[ -n "$GROUPS_CSV" ]]; then
  IFS=',' read -r -a GROUPS_LIST <<<"$GROUPS_CSV"
  [[ ${#GROUPS_LIST[@]} -le 32 ]] || need "--groups lists ${#GROUPS_LIST[@]} groups, at most 32"
  for g in "${GROUPS_LIST[@]}"; do
    [[ "$g" =~ ^[A-Za-z0-9_.-]{1,64}$ ]] || need "--groups: '$g' is not 1-64 characters of [A-Za-z0-9_.-]"
  done
fi
if [[ -n "$DEPLOYMENT" && ! "$DEPLOYMENT" =~ ^[A-Za-z0-9_-]{1,64}$ ]]; then
  need "--deployment '$DEPLOYMENT' is not 1-64 characters of [A-Za-z0-9_-]"
fi

if [[ -z "$BINARY" ]]; then
  BINARY="$REPO_DIR/target/release/navifleet-agent"
  [[ -x "$BINARY" ]] || need "no --binary given and $BINARY does not exist (cargo build --release -p navifleet-agent)"
else
  [[ -f "$BINARY" && -x "$BINARY" ]] || need "--binary $BINARY is not an executable file"
fi
if [[ -n "$ZENOHD" ]]; then
  [[ -f "$ZENOHD" && -x "$ZENOHD" ]] || need "--zenohd $ZENOHD is not an executable file"
fi

readable() { # readable FILE WHAT
  [[ -f "$1" && -r "$1" ]] || need "missing $2: $1"
}
if [[ -n "$TRUSTED_KEY" ]]; then
  readable "$TRUSTED_KEY" "trusted trainer key (--trusted-key)"
  # A public key file is `navifleet-trainer-public-key v1` (optional) and 64 hex digits; the
  # secret key (which must never leave the trainer) has another header line.
  if [[ -f "$TRUSTED_KEY" ]]; then
    key_lines="$(grep -v '^[[:space:]]*$' "$TRUSTED_KEY" | tr -d '[:space:]' | head -c 200 || true)"
    if ! [[ "$key_lines" =~ ^(navifleet-trainer-public-keyv1)?[0-9a-fA-F]{64}$ ]]; then
      need "--trusted-key $TRUSTED_KEY is not a trainer public key (trainer.pub from navifleet-trainer keygen, not trainer.key)"
    fi
  fi
fi
CA="" CERT="" KEY=""
if [[ -n "$PKI" && -n "$ROBOT" ]]; then
  [[ -d "$PKI" ]] || need "--pki $PKI is not a folder"
  CA="$PKI/ca.crt" CERT="$PKI/nodes/$ROBOT/cert.pem" KEY="$PKI/nodes/$ROBOT/key.pem"
  readable "$CA" "CA certificate"
  readable "$CERT" "robot certificate (is '$ROBOT' a robot of the inventory? run navifleet-ops pki)"
  readable "$KEY" "robot private key"
  if [[ -f "$CERT" ]] && ! grep -q 'BEGIN CERTIFICATE' "$CERT"; then need "$CERT is not a PEM certificate"; fi
  if [[ -f "$CA" ]] && ! grep -q 'BEGIN CERTIFICATE' "$CA"; then need "$CA is not a PEM certificate"; fi
  if [[ -f "$KEY" ]] && ! grep -q 'PRIVATE KEY' "$KEY"; then need "$KEY is not a PEM private key"; fi
fi
ROUTER_CONFIG=""
if [[ -n "$ZENOH" && -n "$ROBOT" ]]; then
  [[ -d "$ZENOH" ]] || need "--zenoh $ZENOH is not a folder"
  ROUTER_CONFIG="$ZENOH/robot-$ROBOT.json5"
  readable "$ROUTER_CONFIG" "robot router config (run navifleet-ops zenoh-config)"
fi
[[ -f "$TEMPLATE" ]] || need "missing the config template $TEMPLATE"
for u in "${UNITS[@]}"; do [[ -f "$u" ]] || need "missing the unit file $u"; done

if [[ -n "$ROOT" ]]; then
  [[ -d "$ROOT" ]] || need "--root $ROOT is not a folder"
  ROOT="$(cd "$ROOT" 2>/dev/null && pwd || echo "$ROOT")"
elif [[ $DRY_RUN -eq 0 && "$(id -u)" -ne 0 ]]; then
  need "installing into / needs root (use sudo, or --root DIR to stage, or --dry-run)"
fi

# The deployment: from --deployment, else kept from an earlier install.
if [[ -z "$DEPLOYMENT" && -f "$ROOT$ETC/navifleet.env" ]]; then
  DEPLOYMENT="$(sed -n 's/^NAVIFLEET_DEPLOYMENT=\(.*\)$/\1/p' "$ROOT$ETC/navifleet.env" | tail -n 1)"
fi
[[ -n "$DEPLOYMENT" ]] || need "missing --deployment NAME (the inventory's deployment; the nf/<deployment>/ of every key)"

if [[ ${#errors[@]} -gt 0 ]]; then
  for e in "${errors[@]}"; do echo "install-agent.sh: error: $e" >&2; done
  exit 1
fi

# ---- helpers ----------------------------------------------------------------------------------

CHANGED=0
INSTALLED=()
STAGE_TMP="$(mktemp -d)"
trap 'rm -rf "$STAGE_TMP"' EXIT

# install_file SRC DEST MODE [OWNER]: copies SRC to ROOT/DEST atomically (a hidden sibling,
# renamed over DEST) unless DEST already has the same bytes and mode.
install_file() {
  local src="$1" dest="$2" mode="$3" owner="${4:-}" target="$ROOT$2"
  INSTALLED+=("$dest")
  if [[ -f "$target" ]] && cmp -s "$src" "$target" && [[ "$(stat -c %a "$target")" == "${mode#0}" ]]; then
    say "unchanged  $dest"
    return 0
  fi
  if [[ $DRY_RUN -eq 1 ]]; then
    say "would install $dest (mode $mode${owner:+, owner $owner})"
    CHANGED=1
    return 0
  fi
  local dir tmp
  dir="$(dirname "$target")"
  mkdir -p "$dir"
  tmp="$dir/.$(basename "$target").tmp.$$"
  (umask 077 && cp "$src" "$tmp")
  chmod "$mode" "$tmp"
  if [[ -n "$owner" && -z "$ROOT" ]]; then chown "$owner" "$tmp"; fi
  sync "$tmp" 2>/dev/null || true
  mv -f "$tmp" "$target"
  sync "$dir" 2>/dev/null || true
  say "installed  $dest"
  CHANGED=1
}

# make_dir DIR MODE [OWNER]: creates ROOT/DIR if missing; never empties it.
make_dir() {
  local dir="$1" mode="$2" owner="${3:-}"
  if [[ $DRY_RUN -eq 1 ]]; then
    [[ -d "$ROOT$dir" ]] || say "would create $dir (mode $mode${owner:+, owner $owner})"
    return 0
  fi
  mkdir -p "$ROOT$dir"
  chmod "$mode" "$ROOT$dir"
  if [[ -n "$owner" && -z "$ROOT" ]]; then chown "$owner" "$ROOT$dir"; fi
}

# ---- the service user -------------------------------------------------------------------------

if [[ -z "$ROOT" ]]; then
  if ! getent passwd "$SERVICE_USER" >/dev/null; then
    if [[ $DRY_RUN -eq 1 ]]; then
      say "would create the system user $SERVICE_USER"
    else
      useradd --system --user-group --home-dir /var/lib/navifleet --no-create-home \
        --shell /usr/sbin/nologin "$SERVICE_USER"
      say "created the system user $SERVICE_USER"
    fi
  fi
fi
OWNER="$SERVICE_USER:$SERVICE_USER"

# ---- the files --------------------------------------------------------------------------------

make_dir "$ETC" 0755
make_dir "$ETC/keys" 0755
make_dir "$ETC/pki" 0755
make_dir "$ETC/pki/nodes" 0755
make_dir "$ETC/pki/nodes/$ROBOT" 0755
make_dir "$ETC/zenoh" 0755
make_dir /var/lib/navifleet 0755
make_dir "$STATE" 0750 "$OWNER"
make_dir "$STATE/spool" 0750 "$OWNER"
make_dir "$STATE/checkpoints" 0750 "$OWNER"

install_file "$BINARY" "$BIN_DIR/navifleet-agent" 0755
if [[ -n "$ZENOHD" ]]; then
  install_file "$ZENOHD" "$BIN_DIR/zenohd" 0755
elif [[ ! -x "$ROOT$BIN_DIR/zenohd" ]]; then
  if [[ -n "$ROOT" || $DRY_RUN -eq 1 ]]; then
    say "warning: no --zenohd and no $BIN_DIR/zenohd: the robot router cannot start until it is installed (ops/install-zenohd.sh)"
  else
    die "no --zenohd given and $BIN_DIR/zenohd does not exist: the robot reaches the site only through its router (build it with ops/install-zenohd.sh)"
  fi
fi

install_file "$TRUSTED_KEY" "$ETC/keys/trainer.pub" 0644
TLS_CA="$ETC/pki/ca.crt" TLS_CERT="$ETC/pki/nodes/$ROBOT/cert.pem" TLS_KEY="$ETC/pki/nodes/$ROBOT/key.pem"
install_file "$CA" "$TLS_CA" 0644
install_file "$CERT" "$TLS_CERT" 0644
install_file "$KEY" "$TLS_KEY" 0600 "$OWNER"

# The router config names the TLS files where `navifleet-ops zenoh-config` was told they would be
# (--pki-dir-on-nodes; by default the PKI folder it read): point every TLS file key at the
# installed copies, so either way the file matches this robot.
ROUTER_STAGED="$STAGE_TMP/robot.json5"
sed -E \
  -e "s#(\"?root_ca_certificate\"?[[:space:]]*:[[:space:]]*)\"[^\"]*\"#\1\"$TLS_CA\"#" \
  -e "s#(\"?(connect|listen)_certificate\"?[[:space:]]*:[[:space:]]*)\"[^\"]*\"#\1\"$TLS_CERT\"#" \
  -e "s#(\"?(connect|listen)_private_key\"?[[:space:]]*:[[:space:]]*)\"[^\"]*\"#\1\"$TLS_KEY\"#" \
  "$ROUTER_CONFIG" >"$ROUTER_STAGED"
grep -q "\"$TLS_CERT\"" "$ROUTER_STAGED" \
  || die "$ROUTER_CONFIG names no connect_certificate: is it a robot config of navifleet-ops zenoh-config?"
stray="$(grep -Eo '"[^"]*\.(pem|crt|key)"' "$ROUTER_STAGED" | grep -v "^\"$ETC/pki/" || true)"
[[ -z "$stray" ]] || die "$ROUTER_CONFIG names files install-agent.sh does not install: $stray"
install_file "$ROUTER_STAGED" "$ETC/zenoh/robot.json5" 0644

ZENOHD_ENV="$STAGE_TMP/zenohd.env"
printf '# Written by install-agent.sh: this host runs zenohd as the robot router.\nZENOHD_CONFIG=%s\n' \
  "$ETC/zenoh/robot.json5" >"$ZENOHD_ENV"
install_file "$ZENOHD_ENV" "$ETC/zenohd.env" 0644

# navifleet.env: NAVIFLEET_DEPLOYMENT replaced, every other line an operator added kept.
NAVIFLEET_ENV="$STAGE_TMP/navifleet.env"
if [[ -f "$ROOT$ETC/navifleet.env" ]]; then
  grep -v '^NAVIFLEET_DEPLOYMENT=' "$ROOT$ETC/navifleet.env" >"$NAVIFLEET_ENV" || true
else
  echo "# Shared by every navifleet unit of this host (systemd EnvironmentFile)." >"$NAVIFLEET_ENV"
fi
echo "NAVIFLEET_DEPLOYMENT=$DEPLOYMENT" >>"$NAVIFLEET_ENV"
install_file "$NAVIFLEET_ENV" "$ETC/navifleet.env" 0644

# agent.toml: the template with this robot's id and groups.
groups_toml=""
for g in "${GROUPS_LIST[@]}"; do groups_toml+="${groups_toml:+, }\"$g\""; done
CONFIG_STAGED="$STAGE_TMP/agent.toml"
sed -E -e "s/^robot = .*/robot = \"$ROBOT\"/" -e "s/^groups = .*/groups = [$groups_toml]/" "$TEMPLATE" >"$CONFIG_STAGED"
grep -q "^robot = \"$ROBOT\"$" "$CONFIG_STAGED" || die "$TEMPLATE has no 'robot = ' line in [agent]"

# check_config BINARY CONFIG: the agent's effective-config command must accept the file and name
# this robot. Run with only the variables the service gets, so a NAVIFLEET_AGENT_* in this shell
# cannot hide an error.
check_config() {
  local bin="$1" cfg="$2" out envs=()
  local f line
  for f in "$ROOT$ETC/navifleet.env" "$ROOT$ETC/navifleet-agent.env"; do
    [[ -f "$f" ]] || continue
    while IFS= read -r line; do
      [[ "$line" =~ ^[A-Za-z_][A-Za-z0-9_]*= ]] && envs+=("$line")
    done <"$f"
  done
  if ! out="$(env -i PATH="/usr/bin:/bin" "${envs[@]}" NAVIFLEET_LOG_LEVEL=error "$bin" config --config "$cfg" 2>&1)"; then
    die "navifleet-agent rejects $cfg: $out"
  fi
  grep -q "^robot = \"$ROBOT\"$" <<<"$out" || die "navifleet-agent config does not name robot $ROBOT: $out"
}

if [[ $DRY_RUN -eq 1 ]]; then
  check_config "$BINARY" "$CONFIG_STAGED"
  say "checked    agent.toml (navifleet-agent config)"
  install_file "$CONFIG_STAGED" "$ETC/agent.toml" 0644
else
  # Checked with the binary just installed before it replaces anything (every path in the
  # template is absolute, so the staging folder does not change what the file means), then once
  # more where the service reads it.
  check_config "$ROOT$BIN_DIR/navifleet-agent" "$CONFIG_STAGED"
  install_file "$CONFIG_STAGED" "$ETC/agent.toml" 0644
  check_config "$ROOT$BIN_DIR/navifleet-agent" "$ROOT$ETC/agent.toml"
  say "checked    $ETC/agent.toml (navifleet-agent config --config $ETC/agent.toml)"
fi

for u in "${UNITS[@]}"; do
  install_file "$u" "$UNIT_DIR/$(basename "$u")" 0644
done

MANIFEST_STAGED="$STAGE_TMP/manifest"
printf '%s\n' "# Files installed by install-agent.sh (read by uninstall-agent.sh)." "${INSTALLED[@]}" "$MANIFEST" \
  >"$MANIFEST_STAGED"
install_file "$MANIFEST_STAGED" "$MANIFEST" 0644

# ---- services ---------------------------------------------------------------------------------

if [[ $DRY_RUN -eq 1 ]]; then
  if [[ -z "$ROOT" ]]; then
    say "would run: systemctl daemon-reload; systemctl enable --now zenohd.service navifleet-agent.service"
    [[ $CHANGED -eq 0 ]] || say "would run: systemctl try-restart zenohd.service navifleet-agent.service"
  fi
  say "dry run: nothing was changed"
  exit 0
fi
if [[ -n "$ROOT" ]]; then
  say "staged into $ROOT (no user, no chown, no systemctl); on the robot: systemctl enable --now zenohd navifleet-agent"
  exit 0
fi
systemctl daemon-reload
systemctl enable --now zenohd.service navifleet-agent.service
if [[ $CHANGED -eq 1 ]]; then
  # enable --now leaves running services alone: restart them onto the new files. The agent
  # records the running episode as interrupted and keeps its spool.
  systemctl try-restart zenohd.service navifleet-agent.service
fi
say "robot $ROBOT installed (deployment $DEPLOYMENT, groups $GROUPS_CSV); status: systemctl status navifleet-agent"
