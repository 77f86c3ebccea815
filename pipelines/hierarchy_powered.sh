#!/usr/bin/env bash
# The powered geometry × hierarchy comparison of docs/RESULTS.md ("Geometry across hierarchy
# levels"): per level a world with 450 test videos, 3 seeds per geometry of SFT (stable
# objective, tiny model; optionally GRL after it) planned once on test, the model-free rows
# and the ceiling, one evaluate per level (paired intervals, "SR ±" and episodes for ±1) and
# the figure.
#
#   pipelines/hierarchy_powered.sh OUT [LEVELS] [SEEDS] [GEOMETRIES]
#   pipelines/hierarchy_powered.sh runs/hierarchy "0 1 2" "0 1 2" "hyperbolic euclidean"
#
# Sizes can be cut for a smoke run through the environment: PRESET (demo), VIDEOS (150 per
# task), SFT_STEPS (400), CEM ("128 16 4"), JOBS (2 models trained at once, one torch thread
# each), SFT_ARGS (the objective and its options, default "--objective stable"; e.g.
# "--objective paper --projection scaled" into another OUT whose L<level>/{data,base} link to
# this one's), GRL_ARGS (when set, e.g. "--objective paper", each model is also refined by
# `geoworld grl` at its defaults plus these options and its grl checkpoint planned the same
# way; unset: SFT only); GEOWORLD (the command, default `python -m geoworld_cli`) and PYTHON
# (for the plot). Every stage resumes: rerunning skips what is done. Writes OUT/L<level>/{data,base,
# <geometry>-s<seed>}, OUT/eval-L<level>/results.{md,json} and OUT/sr_vs_delta.png.
set -euo pipefail
out=${1:?usage: hierarchy_powered.sh OUT [LEVELS] [SEEDS] [GEOMETRIES]}
levels=${2:-0 1 2}
seeds=${3:-0 1 2}
geometries=${4:-hyperbolic euclidean}
PRESET=${PRESET:-demo} VIDEOS=${VIDEOS:-150} SFT_STEPS=${SFT_STEPS:-400}
read -r -a sft_args <<< "${SFT_ARGS:---objective stable}"
grl=${GRL_ARGS+yes}
read -r -a grl_args <<< "${GRL_ARGS:-}"
read -r samples elites iterations <<< "${CEM:-128 16 4}"
JOBS=${JOBS:-2}
G=(${GEOWORLD:-python -m geoworld_cli})
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

for L in $levels; do
  "${G[@]}" --quiet synth --out "$out/L$L/data" --preset "$PRESET" --hierarchy "$L" \
    --videos-per-task "$VIDEOS" --test-fraction 0.5
  "${G[@]}" --quiet extract --run "$out/L$L/base" --dataset synthetic \
    --data-root "$out/L$L/data" --encoder pixels
  "${G[@]}" --quiet plan --run "$out/L$L/base" -T 3 -T 4 --method retrieval \
    --method sequence --method oracle --oracle-ties prior --no-progress
done

plans() {  # run level seed checkpoint: the test plans of one model checkpoint
  "${G[@]}" --quiet plan --run "$1" --from "$out/L$2/base" --checkpoint "$4" -T 3 -T 4 \
    --samples "$samples" --elites "$elites" --iterations "$iterations" --seed "$3" --no-progress
}
model() {  # level geometry seed
  local run="$out/L$1/$2-s$3"
  "${G[@]}" --quiet sft --run "$run" --from "$out/L$1/base" --geometry "$2" --preset tiny \
    --max-steps "$SFT_STEPS" --batch-size 64 --seed "$3" "${sft_args[@]}" --no-progress
  plans "$run" "$1" "$3" sft
  [ -n "$grl" ] || return 0
  "${G[@]}" --quiet grl --run "$run" --from "$out/L$1/base" --seed "$3" "${grl_args[@]}" \
    --no-progress
  plans "$run" "$1" "$3" grl
}
running=0
for s in $seeds; do for L in $levels; do for g in $geometries; do
  model "$L" "$g" "$s" &
  running=$((running + 1))
  if [ "$running" -ge "$JOBS" ]; then wait -n; running=$((running - 1)); fi
done; done; done
while [ "$running" -gt 0 ]; do wait -n; running=$((running - 1)); done  # a failure stops here

points=()
for L in $levels; do
  runs=(--run "$out/L$L/base")
  for g in $geometries; do for s in $seeds; do runs+=(--run "$out/L$L/$g-s$s"); done; done
  "${G[@]}" --quiet evaluate "${runs[@]}" --out "$out/eval-L$L"
  points+=("$out/L$L/data=$out/eval-L$L/results.json")
done
"${PYTHON:-python}" "$(dirname "$0")/hierarchy_plot.py" "$out/sr_vs_delta.png" "${points[@]}"
