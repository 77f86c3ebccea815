#!/usr/bin/env bash
# GRL ablation: no triangle term (β = 0), the paper's literal hinge (identically 0 for a metric,
# so it must equal β = 0), and the geodesic-slack form GeoWorld uses by default. One SFT model,
# three GRL refinements, one table.
#
#   pipelines/ablation_triangle.sh [ROOT]    (default: runs/ablation-triangle)
set -euo pipefail
ROOT=${1:-runs/ablation-triangle}
HORIZONS=(-T 3 -T 4 -T 5 -T 6)

geoworld synth --out "$ROOT/data" --preset demo
geoworld extract --run "$ROOT/base" --dataset synthetic --data-root "$ROOT/data" --encoder pixels
geoworld sft --run "$ROOT/sft" --from "$ROOT/base" --geometry hyperbolic --preset tiny \
  --max-steps 1500

variants=("beta0:--beta 0" "hinge:--triangle hinge" "slack:--triangle slack")
args=()
for v in "${variants[@]}"; do
  name=${v%%:*}
  opts=${v#*:}
  run="$ROOT/grl-$name"
  # shellcheck disable=SC2086  # $opts holds two words on purpose
  geoworld grl --run "$run" --from "$ROOT/sft" $opts --max-steps 500
  geoworld plan --run "$run" --from "$ROOT/sft" "${HORIZONS[@]}" --checkpoint grl
  args+=(--run "$run")
done
geoworld evaluate "${args[@]}"
