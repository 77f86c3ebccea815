#!/usr/bin/env bash
# Calibrate the stand-in's nuisance level on TRAINING videos only: for each level, render the
# CrossTask stand-in (a round-robin subset of MAX_VIDEOS videos, the layout's train/test rule),
# compute its per-second pixels features as PDPP's S3D files, import them, and plan Random and
# Retrieval on the validation episodes (`--split val`: held-out training videos; the retrieval
# database and everything else read only the remaining training videos). Test is not touched.
# Prints the table (levels x val SR / mAcc / mIoU at T = 3, 4) at the end.
#
#   pipelines/standin_calibrate.sh CROSSTASK_DIR [ROOT] [MAX_VIDEOS] [LEVEL ...]
#   e.g. pipelines/standin_calibrate.sh path/to/crosstask runs/standin-cal 1200 0 0.25 0.5 0.75 1
#
# Env: ORDER_MARKS (unset: the stand-in default board; 0 = the order-hidden stand-in of the
# first calibration table in docs/RESULTS.md), VAL_FRACTION (0.25: the share of training
# videos held out), WORKERS (2), GEOWORLD
# (the CLI, default `geoworld`), PYTHON (default `python`), MODEL_FREE=1 also plans endpoints,
# sequence and chain on val. Rerunning resumes (synth and the stages skip finished work).
set -euo pipefail
SRC=${1:?usage: standin_calibrate.sh CROSSTASK_DIR [ROOT] [MAX_VIDEOS] [LEVEL ...]}
ROOT=${2:-runs/standin-calibrate}
MAX=${3:-1200}
shift $(( $# < 3 ? $# : 3 ))
LEVELS=${*:-0 0.25 0.5 0.75 1}
GEOWORLD=${GEOWORLD:-geoworld}
PYTHON=${PYTHON:-python}
VAL_FRACTION=${VAL_FRACTION:-0.25}
HERE=$(cd "$(dirname "$0")" && pwd)
RECIPE="$HERE/crosstask_s3d.toml"
METHODS=(--method random --method retrieval)
if [[ "${MODEL_FREE:-0}" == 1 ]]; then
  METHODS+=(--method endpoints --method sequence --method chain)
fi

for L in $LEVELS; do
  D="$ROOT/nuisance-$L"
  $GEOWORLD synth --from-annotations "$SRC" --layout crosstask --out "$D/data" \
    --time-scale 0.5 --fps 2 --size 32 --step-seconds 1 2 --workers "${WORKERS:-2}" \
    --max-videos "$MAX" --nuisance "$L" ${ORDER_MARKS:+--order-marks "$ORDER_MARKS"}
  if [[ ! -f "$D/features.json" ]]; then
    $PYTHON "$HERE/standin_features.py" "$D/data" "$D/s3d" --run "$D/base" \
      --horizon 3 --horizon 4 > "$D/features.json.tmp"
    mv "$D/features.json.tmp" "$D/features.json"
  fi
  $GEOWORLD plan --run "$D/base" --config "$RECIPE" -T 3 -T 4 "${METHODS[@]}" \
    --split val --val-fraction "$VAL_FRACTION"
done
$PYTHON "$HERE/standin_table.py" "$ROOT"/nuisance-*/base
