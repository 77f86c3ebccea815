#!/usr/bin/env bash
# The calibrated stand-in tables (docs/RESULTS.md, "Calibrated stand-in: full-size tables"):
# render the stand-in at the calibrated default nuisance, compute and import its per-second
# features as PDPP's S3D files, plan every test episode with the baselines, the model-free
# planners and the true-world bounds, train both geometries for several seeds (SFT + GRL, the
# recipe's settings), plan them with pure energy and with the step prior, and evaluate.
#
#   pipelines/standin_tables.sh LAYOUT ANNOTATIONS [ROOT]
#   e.g. pipelines/standin_tables.sh crosstask path/to/crosstask runs/standin-ct
#        pipelines/standin_tables.sh coin path/to/COIN.json runs/standin-coin
#
# LAYOUT is crosstask (recipe pipelines/crosstask_s3d.toml) or coin (pipelines/coin_s3d.toml).
# Env: STEP (all | val | prep | models | evaluate; default all: prep, then models, then
# evaluate; `val` renders, imports and plans the validation episodes only, for choices; run
# `STEP=prep` once, then several `STEP=models` with disjoint SEEDS / GEOMETRIES side by side,
# then `STEP=evaluate`), SYNTH_ARGS (extra `geoworld synth` options, e.g. "--order-marks 6"
# or "--nuisance 0" for the clean rendering; default none: the calibrated stand-in), SEEDS ("0 1"), GEOMETRIES ("hyperbolic euclidean"), SFT_STEPS /
# GRL_STEPS (unset: the recipe's), HORIZONS ("3 4"), PURE_HORIZONS (the horizons planned with
# pure energy; default HORIZONS), PRIOR (the prior rows' options, default "--prior-weight 0.1
# --prior-proposals 0.9": the benchmark world's choice, not re-tuned), VAL_FRACTION (0.25: the
# calibration check on validation episodes of training videos), WORKERS (2), GEOWORLD
# (default `geoworld`), PYTHON (default `python`). Rerunning resumes: every stage skips what is
# up to date.
set -euo pipefail
LAYOUT=${1:?usage: standin_tables.sh LAYOUT ANNOTATIONS [ROOT]}
SRC=${2:?usage: standin_tables.sh LAYOUT ANNOTATIONS [ROOT]}
ROOT=${3:-runs/standin-$LAYOUT}
HERE=$(cd "$(dirname "$0")" && pwd)
case "$LAYOUT" in
  crosstask) RECIPE="$HERE/crosstask_s3d.toml" ;;
  coin) RECIPE="$HERE/coin_s3d.toml" ;;
  *) echo "error: LAYOUT must be crosstask or coin, got '$LAYOUT'" >&2; exit 2 ;;
esac
GEOWORLD=${GEOWORLD:-geoworld}
PYTHON=${PYTHON:-python}
STEP=${STEP:-all}
SEEDS=${SEEDS:-0 1}
GEOMETRIES=${GEOMETRIES:-hyperbolic euclidean}
# shellcheck disable=SC2206
SYNTH_EXTRA=(${SYNTH_ARGS:-})
# shellcheck disable=SC2206
PRIOR_ARGS=(${PRIOR:---prior-weight 0.1 --prior-proposals 0.9})
T=() PURE_T=()
for h in ${HORIZONS:-3 4}; do T+=(-T "$h"); done
for h in ${PURE_HORIZONS:-${HORIZONS:-3 4}}; do PURE_T+=(-T "$h"); done
SFT_EXTRA=() GRL_EXTRA=()
[[ -n "${SFT_STEPS:-}" ]] && SFT_EXTRA=(--max-steps "$SFT_STEPS")
[[ -n "${GRL_STEPS:-}" ]] && GRL_EXTRA=(--max-steps "$GRL_STEPS")
BASE="$ROOT/base"

stage() { echo "== $* ($(date +%T))" >&2; }

data() {
  stage "synth (the calibrated stand-in unless SYNTH_ARGS says otherwise)"
  $GEOWORLD synth --from-annotations "$SRC" --layout "$LAYOUT" --out "$ROOT/data" \
    --time-scale 0.5 --fps 2 --size 32 --step-seconds 1 2 --workers "${WORKERS:-2}" \
    "${SYNTH_EXTRA[@]}"
  if [[ ! -f "$ROOT/features.json" ]]; then
    stage "per-second features, S3D files, import, check against PDPP's rule"
    $PYTHON "$HERE/standin_features.py" "$ROOT/data" "$ROOT/s3d" --run "$BASE" \
      "${T[@]/-T/--horizon}" > "$ROOT/features.json.tmp"
    mv "$ROOT/features.json.tmp" "$ROOT/features.json"
  fi
}

val() {
  local split=(--split val --val-fraction "${VAL_FRACTION:-0.25}")
  stage "validation episodes (held-out training videos): baselines, model-free planners, bounds"
  $GEOWORLD plan --run "$BASE" --config "$RECIPE" "${T[@]}" --method random \
    --method retrieval --method chain --method endpoints --method sequence "${split[@]}"
  $GEOWORLD plan --run "$BASE" --config "$RECIPE" "${T[@]}" --method oracle \
    --restrict-to-task --oracle-ties prior "${split[@]}"
}

prep() {
  data
  val
  stage "baselines and model-free planners, every test episode"
  $GEOWORLD plan --run "$BASE" --config "$RECIPE" "${T[@]}" --method random \
    --method retrieval --method chain --method endpoints --method sequence
  stage "true-world bounds (ceiling, id ties, E[1/n] over the task's actions)"
  $GEOWORLD plan --run "$BASE" --config "$RECIPE" "${T[@]}" --method oracle \
    --restrict-to-task --oracle-ties prior
  $GEOWORLD plan --run "$BASE" --config "$RECIPE" "${T[@]}" --method oracle --restrict-to-task
}

models() {
  for seed in $SEEDS; do
    for geometry in $GEOMETRIES; do
      run="$ROOT/$geometry-s$seed"
      stage "sft $geometry seed $seed"
      $GEOWORLD sft --run "$run" --from "$BASE" --config "$RECIPE" --geometry "$geometry" \
        --seed "$seed" --no-progress "${SFT_EXTRA[@]}"
      stage "grl $geometry seed $seed"
      $GEOWORLD grl --run "$run" --from "$BASE" --config "$RECIPE" --seed "$seed" \
        --no-progress "${GRL_EXTRA[@]}"
      stage "plan $geometry seed $seed: with the step prior, then pure energy"
      $GEOWORLD plan --run "$run" --from "$BASE" --config "$RECIPE" "${T[@]}" \
        "${PRIOR_ARGS[@]}" --no-progress
      $GEOWORLD plan --run "$run" --from "$BASE" --config "$RECIPE" "${PURE_T[@]}" --no-progress
    done
  done
}

evaluate() {
  stage evaluate
  runs=(--run "$BASE")
  for d in "$ROOT"/hyperbolic-s* "$ROOT"/euclidean-s*; do
    [[ -d "$d" ]] && runs+=(--run "$d")
  done
  $GEOWORLD evaluate "${runs[@]}" --out "$ROOT/report"
}

case "$STEP" in
  all) prep; models; evaluate ;;
  val) data; val ;;
  prep) prep ;;
  models) models ;;
  evaluate) evaluate ;;
  *) echo "error: STEP must be all, prep, models or evaluate, got '$STEP'" >&2; exit 2 ;;
esac
