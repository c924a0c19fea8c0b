#!/usr/bin/env bash
# Table 2 (+ a slice of Table 1) on the built-in simulator, CPU only:
#   1. expert demonstrations: 50 training episodes in indoor worlds 101–102 (steering noise 0.3),
#      12 held-out episodes in worlds 103–104, short routes (4–7 m);
#   2. train `small` with the Gaussian prior (NaviBridger; also with continuous training σ) and the
#      DDPM baseline, same data, same
#      seeds, same budget (500 steps of 32 samples, lr 3e-4);
#   3. action MSE against the expert on the held-out episodes for k = 10, 7, 4, 1;
#   4. closed-loop success on 10 unseen routes (task seeds 100–104 of worlds 101–102) for k = 10
#      and 2, on two evaluation workers over Zenoh.
# Results: runs/table2-*/ (metrics, loss.png, eval/<id>/table.md) and runs/table2-data/*.md.
# Usage: ops/experiments/table2/run.sh [--release]   (from the repository root; ~1.5 h on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/../../.."
profile=debug
if [[ "${1:-}" == "--release" ]]; then profile=release; cargo build --release -p navifleet-trainer -p navifleet-worker; else cargo build -p navifleet-trainer -p navifleet-worker; fi
bin="$PWD/target/$profile"
exp="$PWD/ops/experiments/table2"
data="$PWD/runs/table2-data"
mkdir -p "$data"
[[ -f "$data/trainer.key" ]] || "$bin/navifleet-trainer" keygen --out "$data/trainer.key"
[[ -d "$data/train" ]] || "$bin/navifleet-worker" synth --out "$data/train" --scene indoor --episodes 50 \
  --episodes-per-world 25 --seed 101 --steering-noise 0.3 --sim-config "$exp/short-routes.toml" --threads 2
[[ -d "$data/heldout" ]] || "$bin/navifleet-worker" synth --out "$data/heldout" --scene indoor --episodes 12 \
  --episodes-per-world 6 --seed 103 --sim-config "$exp/short-routes.toml" --threads 2

# 2. Both trainings at once (one core each); each resumes if it was stopped.
for m in gaussian ddpm gaussian-continuous; do
  resume=(); [[ -d "runs/table2-$m/state" ]] && resume=(--resume)
  (cd "$exp" && "$bin/navifleet-trainer" train --config "$m.toml" "${resume[@]}" --listen tcp/127.0.0.1:0 --no-connect \
     --deployment "t2$m" > "$data/$m.log" 2>&1) &
done
wait

# 3. Action MSE on held-out episodes.
for m in gaussian ddpm gaussian-continuous; do
  "$bin/navifleet-trainer" action-mse --store "runs/table2-$m/checkpoints" --data "$data/heldout" --k 10,7,4,1 \
    --max-samples 512 --csv "$data/action-mse-$m.csv" | tee "$data/action-mse-$m.md"
done

# 4. Closed-loop evaluation on two workers (they fetch and verify the signed checkpoint).
port=17631
for w in 1 2; do
  "$bin/navifleet-worker" serve --id "eval$w" --data "$data/heldout" --trusted-key "$data/trainer.pub" \
    --checkpoint-cache "$data/cache-$w" --deployment table2 --connect "tcp/127.0.0.1:$port" --exit-with-parent \
    > "$data/worker-$w.log" 2>&1 &
done
for m in gaussian ddpm gaussian-continuous; do
  (cd "$exp" && "$bin/navifleet-trainer" eval --config "$m.toml" --k 10,2 --deployment table2 \
     --listen "tcp/127.0.0.1:$port" --no-connect) | tee "$data/eval-$m.md"
done
kill %1 %2 2>/dev/null || true
