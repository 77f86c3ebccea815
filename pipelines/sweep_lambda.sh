#!/usr/bin/env bash
# Sweep the SFT weight λ (teacher forcing vs 2-step rollout) for both geometries on one shared
# extract, then evaluate everything in one table. Every stage is skipped when up to date, so
# rerunning after an interruption continues where it stopped.
#
#   pipelines/sweep_lambda.sh [ROOT] [DATA]    (defaults: runs/sweep-lambda, ROOT/data)
set -euo pipefail
ROOT=${1:-runs/sweep-lambda}
DATA=${2:-$ROOT/data}
HORIZONS=(-T 3 -T 4)

geoworld synth --out "$DATA" --preset demo
geoworld extract --run "$ROOT/base" --dataset synthetic --data-root "$DATA" --encoder pixels
geoworld plan --run "$ROOT/base" "${HORIZONS[@]}" --method random --method retrieval

runs=("$ROOT/base")
for geometry in hyperbolic euclidean; do
  for lam in 0.0 0.25 0.5 0.75 1.0; do
    run="$ROOT/$geometry-lambda$lam"
    geoworld sft --run "$run" --from "$ROOT/base" --geometry "$geometry" --preset tiny \
      --lambda "$lam" --max-steps 1500
    geoworld plan --run "$run" --from "$ROOT/base" "${HORIZONS[@]}" --checkpoint sft
    runs+=("$run")
  done
done

args=()
for r in "${runs[@]}"; do args+=(--run "$r"); done
geoworld evaluate "${args[@]}"
