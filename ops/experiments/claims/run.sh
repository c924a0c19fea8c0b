#!/usr/bin/env bash
# The paper's claims on the built-in simulator, CPU only, one command:
#   1. expert demonstrations over 6 training worlds (indoor and outdoor alternate, seeds 101–106),
#      held-out episodes in 2 other worlds (111–112) for the offline tables;
#   2. four policies on the same data, budget and seeds: NaviBridger with the Gaussian, rule-based
#      and CVAE priors, and the NoMaD DDPM baseline (the `small` preset; its defaults are the
#      product's: ancestral sampler, log-normal training σ, goal-visible distance loss);
#   3. offline diagnostics per policy (`action-mse`): action MSE at k = 1, 2, 4, 7, 10 for every
#      sampler — one sample per observation and the paper's minimum over N = 8 —, the denoising
#      error at the σ the sampler queries, the distance head against the predict-the-mean baseline;
#   4. closed-loop success (95 % Wilson interval), collisions and path length on routes in worlds no
#      training episode used (111–113), basic and adaptation tasks, at k = 10 and k = 2, on two
#      evaluation workers over Zenoh;
#   5. a report with every table, the learning curves and the wall times.
#
# Usage (from anywhere): ops/experiments/claims/run.sh [--release] [--tiny]
#   --tiny   a seconds-scale run of every step (CI runs it so the script cannot rot); its report
#            goes to $OUT/results.md, never to docs/.
# Scale (environment): EPISODES (204), EPISODES_PER_WORLD (34), HELDOUT (24), STEPS (3000), BATCH
# (32), CVAE_STEPS (1500), EVAL_EPISODES per scene × world × task (9 → 54 routes per task and k),
# EVAL_MAX_STEPS (200), LR (3e-4), METHODS ("gaussian rule cvae ddpm"), CLOSED_LOOP_METHODS (the
# methods evaluated in closed loop, default METHODS; the others get offline tables only), ORACLES (the oracle rows
# that attribute failures: "true_localisation,expert_actions"; empty for none), OUT (runs/claims),
# NO_DOCS (set: leave docs/ alone).
# A full run takes hours on 2 cores; every step resumes or is skipped when its output exists.
set -euo pipefail
# The command as run, with the scale variables that were set, for the report.
command_line="$(for v in EPISODES EPISODES_PER_WORLD HELDOUT STEPS BATCH CVAE_STEPS EVAL_EPISODES EVAL_MAX_STEPS \
  MAX_SAMPLES MAX_DIAG_SAMPLES EVAL_WORLDS EVAL_SCENES LR METHODS CLOSED_LOOP_METHODS ORACLES OUT; do
  [[ -n "${!v+x}" ]] && printf '%s=%q ' "$v" "${!v}"; done)ops/experiments/claims/run.sh $*"
cd "$(dirname "$0")/../../.."
root="$PWD"
profile=debug tiny=0
for a in "$@"; do
  case "$a" in
    --release) profile=release ;;
    --tiny) tiny=1 ;;
    *) echo "unknown argument $a (expected --release, --tiny)" >&2; exit 2 ;;
  esac
done
if [[ $tiny == 1 ]]; then
  : "${EPISODES:=4}" "${EPISODES_PER_WORLD:=1}" "${HELDOUT:=2}" "${STEPS:=3}" "${BATCH:=4}" "${CVAE_STEPS:=2}"
  : "${EVAL_EPISODES:=1}" "${EVAL_MAX_STEPS:=6}" "${OUT:=runs/claims-tiny}" "${MAX_SAMPLES:=8}"
  : "${EVAL_WORLDS:=111}" "${EVAL_SCENES:=indoor}" "${MAX_DIAG_SAMPLES:=8}"
fi
EPISODES="${EPISODES:-204}" EPISODES_PER_WORLD="${EPISODES_PER_WORLD:-34}" HELDOUT="${HELDOUT:-24}"
STEPS="${STEPS:-3000}" BATCH="${BATCH:-32}" CVAE_STEPS="${CVAE_STEPS:-1500}" LR="${LR:-3e-4}"
EVAL_EPISODES="${EVAL_EPISODES:-9}" EVAL_MAX_STEPS="${EVAL_MAX_STEPS:-200}" MAX_SAMPLES="${MAX_SAMPLES:-512}"
EVAL_WORLDS="${EVAL_WORLDS:-111,112,113}" EVAL_SCENES="${EVAL_SCENES:-indoor,outdoor}"
ORACLES="${ORACLES-true_localisation,expert_actions}"
METHODS="${METHODS:-gaussian rule cvae ddpm}" MAX_DIAG_SAMPLES="${MAX_DIAG_SAMPLES:-128}"
CLOSED_LOOP_METHODS="${CLOSED_LOOP_METHODS-$METHODS}"
OUT="${OUT:-runs/claims}"
mkdir -p "$OUT"
out="$(cd "$OUT" && pwd)"
exp="$root/ops/experiments/claims"

# Cargo's per-package variables would make ring's build script rerun (see the demo). The same
# package set as the test harness (tests/src) builds, so both resolve the same features and share
# one build of the dependencies instead of compiling Zenoh and Burn twice.
cargo_build() {
  env -u CARGO_PKG_NAME -u CARGO_MANIFEST_DIR cargo build "$@" \
    -p navifleet-worker --bin navifleet-worker -p navifleet-trainer --bin navifleet-trainer \
    -p navifleet-agent --bin navifleet-agent -p navifleet-ops --bin navifleet-ops
}
if [[ $profile == release ]]; then cargo_build --release; else cargo_build; fi
bin="$root/target/$profile"
trainer="$bin/navifleet-trainer" worker="$bin/navifleet-worker"
t0=$SECONDS
# A phase's wall time is kept in $out/wall/<phase> when the phase did its work, so a resumed run
# that skips finished phases still reports how long they took.
mkdir -p "$out/wall"
ran=0
phase() {
  local dt=$((SECONDS - t0)); t0=$SECONDS
  if [[ $ran == 1 || ! -f "$out/wall/$1" ]]; then echo "$dt" > "$out/wall/$1"; fi
  ran=0
  echo "== $1 done in $(cat "$out/wall/$1") s (this time: $dt s)" >&2
}

# 1. Data.
[[ -f "$out/trainer.key" ]] || "$trainer" keygen --out "$out/trainer.key"
[[ -d "$out/data/train" ]] || ran=1
[[ -d "$out/data/train" ]] || "$worker" synth --out "$out/data/train" --scene both --episodes "$EPISODES" \
  --episodes-per-world "$EPISODES_PER_WORLD" --seed 101 --steering-noise 0.3 --sim-config "$exp/sim.toml" --threads 2
[[ -d "$out/data/heldout" ]] || "$worker" synth --out "$out/data/heldout" --scene both --episodes "$HELDOUT" \
  --episodes-per-world "$(( (HELDOUT + 1) / 2 ))" --seed 111 --sim-config "$exp/sim.toml" --threads 2
phase data

# 2. Training, one method after the other (each uses both cores); a stopped run resumes.
toml_list() { [[ -z "$1" ]] && return 0; local IFS=,; local v=($1); printf '"%s", ' "${v[@]}" | sed 's/, $//'; }
for m in $METHODS; do
  method=bridge prior="$m"
  [[ $m == ddpm ]] && method=ddpm prior=gaussian
  cat > "$out/$m.toml" <<EOF
# Written by ops/experiments/claims/run.sh: the $m policy of the claims experiment.
[run]
name = "$m"
out_dir = "$out/runs"

[model]
preset = "small"
method = "$method"
prior = "$prior"

[optim]
lr = $LR

[schedule]
kind = "constant"

[train]
epochs = 100000
max_steps = $STEPS
seed = 0
log_every_steps = 10
state_every_steps = 200
publish_every_epochs = 0

[cvae]
max_steps = $CVAE_STEPS
lr = 3e-4

[loader]
batch_size = $BATCH
seed = 0

[data]
source = "local"
local = ["$out/data/train"]

[checkpoint]
key = "$out/trainer.key"

[diagnostics]
data = ["$out/data/heldout"]
every_steps = $(( STEPS / 6 > 0 ? STEPS / 6 : 1 ))
max_samples = $MAX_DIAG_SAMPLES
k = [10, 4, 2, 1]
num_samples = 4

[eval]
scenes = [$(toml_list "$EVAL_SCENES")]
world_seeds = [$(echo "$EVAL_WORLDS")]
tasks = ["basic", "adaptation"]
episodes = $EVAL_EPISODES
first_seed = 100
k = [10, 2]
oracle = [$(toml_list "$ORACLES")]
num_samples = 8
max_steps = $EVAL_MAX_STEPS
sim_config = "$exp/sim.toml"
EOF
  if [[ ! -f "$out/runs/$m/done" ]]; then
    resume=(); [[ -d "$out/runs/$m/state" ]] && resume=(--resume)
    "$trainer" train --config "$out/$m.toml" "${resume[@]}" --listen tcp/127.0.0.1:0 --no-connect \
      --deployment "claims-$m" > "$out/train-$m.log" 2>&1
    touch "$out/runs/$m/done"
    ran=1
  fi
  phase "train-$m"
done

# 3. Offline diagnostics on the held-out worlds.
for m in $METHODS; do
  [[ -f "$out/offline-$m.md" ]] && continue
  samplers=(--samplers heun,ancestral,dbim); [[ $m == ddpm ]] && samplers=()
  "$trainer" action-mse --store "$out/runs/$m/checkpoints" --data "$out/data/heldout" --k 10,7,4,2,1 \
    "${samplers[@]}" --num-samples 8 --max-samples "$MAX_SAMPLES" --out "$out/offline-$m" > "$out/offline-$m.md.partial"
  mv "$out/offline-$m.md.partial" "$out/offline-$m.md"
  ran=1
done
phase offline

# 4. Closed-loop evaluation on two workers (they fetch and verify the signed checkpoints).
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
pids=()
for w in 1 2; do
  "$worker" serve --id "eval$w" --data "$out/data/heldout" --trusted-key "$out/trainer.pub" \
    --checkpoint-cache "$out/cache-$w" --deployment "claims-eval" --connect "tcp/127.0.0.1:$port" --exit-with-parent \
    > "$out/worker-$w.log" 2>&1 &
  pids+=($!)
done
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
for m in $CLOSED_LOOP_METHODS; do
  [[ -f "$out/eval-$m.md" ]] && continue
  "$trainer" eval --config "$out/$m.toml" --store "$out/runs/$m/checkpoints" --deployment "claims-eval" \
    --listen "tcp/127.0.0.1:$port" --no-connect --out "$out/eval-$m" > "$out/eval-$m.md.partial"
  mv "$out/eval-$m.md.partial" "$out/eval-$m.md"
  ran=1
done
phase closed-loop

# 5. The report, with its plots under results/ beside it; a full run also lands in docs/.
report="$out/results.md"
mkdir -p "$out/results"
for m in $METHODS; do
  cp "$out/runs/$m/loss.png" "$out/results/loss-$m.png"
  for p in "$out/runs/$m/plots/"diagnostics-*.png "$out/offline-$m/denoise.png"; do
    [[ -f "$p" ]] && cp "$p" "$out/results/$m-$(basename "$p")"
  done
done
{
  echo "# Claims experiment: results"
  echo
  echo "Written by \`$command_line\` on $(date -u +%Y-%m-%d), $(nproc) cores"
  echo "($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), load average at the end $(cut -d' ' -f1-3 /proc/loadavg)), $profile build."
  echo
  echo "Scale: $EPISODES training episodes ($EPISODES_PER_WORLD per world, worlds from seed 101, indoor and outdoor"
  echo "alternating), $HELDOUT held-out episodes (worlds from 111), $STEPS steps of $BATCH samples per method"
  echo "(CVAE pre-training $CVAE_STEPS steps), closed loop on $EVAL_EPISODES routes per scene × world × task in worlds"
  echo "$EVAL_WORLDS ($EVAL_SCENES), at most $EVAL_MAX_STEPS control steps each."
  echo
  echo "How to read it: action MSE is in normalised waypoint units (waypoint spacing), one generated"
  echo "sample per held-out observation, and as the paper's Table 2 the minimum over N = 8 samples, which"
  echo "hides noisy samples. Closed-loop success carries its 95 % Wilson interval; with few routes per"
  echo "cell, compare intervals. Failures are classified lost (localisation), collision or timeout; the"
  echo "oracle rows drive the same routes with the true localisation or the expert's actions, so a"
  echo "failure is pinned on the distance head or on the action generator. A phase's wall time is"
  echo "measured on this machine as it was loaded at the time."
  echo
  echo "| phase | wall time (s) |"
  echo "|---|---:|"
  for p in data $(for m in $METHODS; do echo "train-$m"; done) offline closed-loop; do echo "| $p | $(cat "$out/wall/$p" 2>/dev/null || echo n/a) |"; done
  for m in $METHODS; do
    echo
    echo "## $m"
    echo
    echo "Learning curve: ![loss $m](results/loss-$m.png); held-out diagnostics during training:"
    echo "![action $m](results/$m-diagnostics-action.png) ![distance $m](results/$m-diagnostics-distance.png)"
    echo
    cat "$out/offline-$m.md"
    echo
    echo "Closed loop:"
    echo
    if [[ -f "$out/eval-$m.md" ]]; then cat "$out/eval-$m.md"; else echo "not run (CLOSED_LOOP_METHODS=\"$CLOSED_LOOP_METHODS\")."; fi
  done
} > "$report"
if [[ $tiny == 0 && -z "${NO_DOCS:-}" ]]; then
  mkdir -p "$root/docs/results"
  cp "$out/results/"*.png "$root/docs/results/"
  cp "$report" "$root/docs/results.md"
  report="$root/docs/results.md"
fi
echo "report: $report" >&2
