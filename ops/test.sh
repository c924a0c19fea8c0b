#!/usr/bin/env bash
# The whole navifleet test suite, from a fresh clone: installs what the tests need, then runs
# formatting, lints and every test. README.md documents this command; .ci/run calls it.
set -euo pipefail
cd "$(dirname "$0")/.."

# Python is only the independent reader/writer that proves our files interoperate.
# eclipse-zenoh, rosbags, xxhash and pillow make the emulated ROS 2 robot (tests-py/ros2_robot.py).
# gymnasium: the environment-protocol tests serve a Gymnasium environment with the repository's
# own Python package (clients/python/), which is installed from the repo path last, as users do.
python3 -m pip install --quiet --disable-pip-version-check \
  "mcap==1.6.0" "mcap-ros2-support==0.6.0" "numpy==2.4.6" "safetensors==0.8.0" \
  "eclipse-zenoh==1.10.2" "rosbags==0.11.9" "xxhash==4.1.0" "pillow==13.0.0" "gymnasium==1.4.0" 2>&1 | tail -n 3 || {
  echo "pip install failed: the MCAP/ROS 2, safetensors, rmw_zenoh and environment-protocol interop tests need mcap, mcap-ros2-support, numpy, safetensors, eclipse-zenoh, rosbags, xxhash, pillow and gymnasium" >&2
  exit 1
}
python3 -m pip install --quiet --disable-pip-version-check --no-deps ./clients/python 2>&1 | tail -n 3 || {
  echo "pip install ./clients/python failed: the navifleet-env package does not install" >&2
  exit 1
}
export NAVIFLEET_REQUIRE_PY=1
# The PyTorch parity fixture (made with the official code, 150 MB, kept beside the checkout in
# ../shared/reference/parity rather than in git): the parity tests use it where it is present
# and say SKIPPED where not.
if [[ -z "${NAVIFLEET_TORCH_FIXTURE:-}" && -f ../shared/reference/parity/model.pth ]]; then
  NAVIFLEET_TORCH_FIXTURE="$(cd ../shared/reference/parity && pwd)"
  export NAVIFLEET_TORCH_FIXTURE
fi
echo "PyTorch parity fixture: ${NAVIFLEET_TORCH_FIXTURE:-absent (parity tests will say SKIPPED)}"

# zenohd, the Zenoh router, at our zenoh version: the secure-network test runs the real one with
# the TLS + access-control config `navifleet-ops` generates (built once, ~5 min; then reused).
NAVIFLEET_ZENOHD="$(./ops/install-zenohd.sh)"
export NAVIFLEET_ZENOHD

cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
# The claims experiment (ops/experiments/claims/run.sh) at a seconds scale, every step of it, so
# the script cannot rot (before the tests, so that their summary is the run's last word); the full
# run's report is docs/results.md.
claims_out="$(mktemp -d)"
OUT="$claims_out/claims" ./ops/experiments/claims/run.sh --tiny
rm -rf "$claims_out"
# Decoder fuzzing, bounded (protocol/tests/fuzz_decode.rs).
export NAVIFLEET_FUZZ_SECS="${NAVIFLEET_FUZZ_SECS:-60}"
cargo test --workspace
