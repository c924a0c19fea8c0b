#!/usr/bin/env bash
# Installs zenohd, the Zenoh project's router, at the version navifleet is built against
# (zenoh 1.10.2), idempotently: a second run finds the binary and does nothing.
#
#   ops/install-zenohd.sh [ROOT]       # default ROOT: target/zenohd-1.10.2 (in the workspace)
#
# The binary ends up in ROOT/bin/zenohd; its path is the last line on stdout, so
#   export NAVIFLEET_ZENOHD="$(ops/install-zenohd.sh)"
# points the tests (tests/tests/secure_network.rs) at it. Progress goes to stderr.
# `cargo install --locked` builds with zenohd's own Cargo.lock (about 5 minutes, a 29 MB binary).
set -euo pipefail

VERSION="1.10.2"
cd "$(dirname "$0")/.."
ROOT="${1:-target/zenohd-$VERSION}"
BIN="$ROOT/bin/zenohd"

installed_version() {
  # `zenohd --version` prints e.g. "zenohd v1.10.2 built with rustc ..." (plus a log line on stderr).
  "$BIN" --version 2>/dev/null | sed -n 's/^zenohd v\([0-9][0-9.]*\).*/\1/p' | head -n 1
}

if [ -x "$BIN" ] && [ "$(installed_version)" = "$VERSION" ]; then
  echo "zenohd $VERSION already installed at $BIN" >&2
else
  command -v cargo >/dev/null || { echo "cargo is needed to build zenohd (https://rustup.rs)" >&2; exit 1; }
  echo "installing zenohd $VERSION into $ROOT (cargo install --locked) ..." >&2
  cargo install zenohd --locked --version "=$VERSION" --root "$ROOT" >&2
  got="$(installed_version)"
  if [ "$got" != "$VERSION" ]; then
    echo "installed zenohd reports version '${got:-?}', expected $VERSION" >&2
    exit 1
  fi
fi
# Absolute, so it works from any directory.
echo "$(cd "$(dirname "$BIN")" && pwd)/zenohd"
