#!/usr/bin/env bash
# The PDPP protocol end to end on precomputed features, on a CPU: import the features, the
# Random and Retrieval baselines, then GeoWorld with both geometries (SFT, GRL, CEM planning),
# and one evaluation table. Horizons T = 3..6 (CrossTask) or 3..4 (COIN), PDPP's split and
# episode convention, per-sequence mIoU and micro mAcc.
#
#   pipelines/pdpp_protocol.sh RECIPE DATA_ROOT FEATURES_DIR [ROOT]
#
#   RECIPE        crosstask_s3d | crosstask_base | coin_s3d (pipelines/RECIPE.toml)
#   DATA_ROOT     CrossTask: the release folder (tasks_primary.txt, videos.csv, annotations/,
#                 splits/pdpp_{train,test}_list.json); COIN: COIN.json (pdpp_*_70/30.json beside)
#   FEATURES_DIR  the unpacked archive: processed_data/ (CrossTask_s3d.zip), full_npy/
#                 (COIN_s3d.zip) or crosstask_features/ (crosstask_features.zip)
#   ROOT          run folders (default runs/pdpp-RECIPE)
#
# Budget: the recipes' schedules (SFT 3,000 + GRL 1,000 steps of the tiny preset, CEM 64/8/3)
# are sized for about an hour on a 2-core CPU for CrossTask; extra arguments in $SFT_ARGS,
# $GRL_ARGS and $PLAN_ARGS are passed on (e.g. PLAN_ARGS="--samples 800 --elites 80
# --iterations 10" for the paper's CEM budget, or "--device cuda" on a GPU).
set -euo pipefail
RECIPE=${1:?usage: pdpp_protocol.sh RECIPE DATA_ROOT FEATURES_DIR [ROOT]}
DATA=${2:?usage: pdpp_protocol.sh RECIPE DATA_ROOT FEATURES_DIR [ROOT]}
FEATURES=${3:?usage: pdpp_protocol.sh RECIPE DATA_ROOT FEATURES_DIR [ROOT]}
ROOT=${4:-runs/pdpp-$RECIPE}
CONFIG="$(dirname "$0")/$RECIPE.toml"
[ -f "$CONFIG" ] || { echo "error: no recipe $CONFIG" >&2; exit 2; }
case "$RECIPE" in
  coin*) HORIZONS=(-T 3 -T 4) ;;
  *) HORIZONS=(-T 3 -T 4 -T 5 -T 6) ;;
esac
# shellcheck disable=SC2206
SFT_EXTRA=(${SFT_ARGS:-}) GRL_EXTRA=(${GRL_ARGS:-}) PLAN_EXTRA=(${PLAN_ARGS:-})

stage() { echo "== $* ($(date +%T))" >&2; }

stage extract
geoworld extract --run "$ROOT/base" --config "$CONFIG" --data-root "$DATA" \
  --features-dir "$FEATURES"
stage baselines
geoworld plan --run "$ROOT/base" --config "$CONFIG" "${HORIZONS[@]}" \
  --method random --method retrieval "${PLAN_EXTRA[@]}"
for geometry in hyperbolic euclidean; do
  stage "sft $geometry"
  geoworld sft --run "$ROOT/$geometry" --from "$ROOT/base" --config "$CONFIG" \
    --geometry "$geometry" "${SFT_EXTRA[@]}"
  stage "grl $geometry"
  geoworld grl --run "$ROOT/$geometry" --from "$ROOT/base" --config "$CONFIG" "${GRL_EXTRA[@]}"
  stage "plan $geometry"
  geoworld plan --run "$ROOT/$geometry" --from "$ROOT/base" --config "$CONFIG" \
    "${HORIZONS[@]}" "${PLAN_EXTRA[@]}"
done
stage evaluate
geoworld evaluate --run "$ROOT/base" --run "$ROOT/hyperbolic" --run "$ROOT/euclidean"
