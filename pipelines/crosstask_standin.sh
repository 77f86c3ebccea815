#!/usr/bin/env bash
# The real CrossTask episode structure end to end without the original videos: render stand-in
# videos for the real annotations (real tasks, steps, order, relative timing; time compressed),
# extract, train both geometries, plan and evaluate under the PDPP convention.
#
#   pipelines/crosstask_standin.sh CROSSTASK_DIR [ROOT] [MAX_VIDEOS]
#   e.g. pipelines/crosstask_standin.sh path/to/crosstask runs/ct-standin 360
#   (CROSSTASK_DIR: the release's annotation folder, with tasks_primary.txt and annotations/)
#
# The videos carry the stand-in's calibrated nuisance and order board (synth --nuisance and
# --order-marks, defaults for --from-annotations); NUISANCE=0 ORDER_MARKS=0 renders the clean,
# order-hidden videos of releases before (pipeline checks), NUISANCE=L / ORDER_MARKS=K other
# levels. SFT_STEPS (1500) sets the training budget.
set -euo pipefail
SRC=${1:?usage: crosstask_standin.sh CROSSTASK_DIR [ROOT] [MAX_VIDEOS]}
ROOT=${2:-runs/crosstask-standin}
MAX=${3:-360}

geoworld synth --from-annotations "$SRC" --layout crosstask --out "$ROOT/data" \
  --max-videos "$MAX" --time-scale 0.1 ${NUISANCE:+--nuisance "$NUISANCE"} \
  ${ORDER_MARKS:+--order-marks "$ORDER_MARKS"}
geoworld dataset info --dataset synthetic --data-root "$ROOT/data" --horizon 3 --horizon 4
geoworld extract --run "$ROOT/base" --dataset synthetic --data-root "$ROOT/data" --encoder pixels
geoworld plan --run "$ROOT/base" -T 3 -T 4 --method random --method retrieval
for geometry in hyperbolic euclidean; do
  geoworld sft --run "$ROOT/$geometry" --from "$ROOT/base" --geometry "$geometry" \
    --preset tiny --max-steps "${SFT_STEPS:-1500}"
  geoworld plan --run "$ROOT/$geometry" --from "$ROOT/base" -T 3 -T 4 --checkpoint sft
done
geoworld evaluate --run "$ROOT/base" --run "$ROOT/hyperbolic" --run "$ROOT/euclidean"
