#!/bin/bash
# The prepared GPU run of the issue "INT8 that keeps FP32's points" (docs/QAT.md, "The INT8 recipe at scale"): the
# shipped INT8 recipe (the fidelity objective, --match-count) trained at a size and length the CPU cannot reach, one
# run per seed, sized to a device-time budget by a short probe, each export packed into OUT/int8_s<SEED>.tar.gz.
# Usage, from the repository root: bash tools/gpu_int8.sh OUT IMAGE_DIR... [skimage]
# Settings (environment): DEVICE (cuda), SEEDS ("0"), SIZE (480x640: what trains), IMAGE_SIZE (480x640: the size the
#   images load at; SIZE smaller trains on crops), BATCH (8), BUDGET_S (330: training seconds for all seeds together),
#   PROBE_STEPS (20), STEP_MULTIPLE (25), EXPORT (480x640), WEIGHTS (optical), EXTRA (more qat flags, e.g.
#   "--bias-fix-points unclipped"), EXCLUDE (folders the training must not use), SUPERPOINT_DPU (superpoint-dpu),
#   RESULTS (a folder that gets times.txt, steps.txt, the probe's log and each archive as soon as each is written, so
#   that a call stopped at its time limit still returns what finished; the device call's $OUT).
# The probe trains PROBE_STEPS steps of seed 0 and is thrown away; its seconds a step after the first (qat's own
# figure: the model build and the first step's warm-up left out) give the steps: BUDGET_S / (seeds x seconds a step),
# down to a multiple of STEP_MULTIPLE, at least one multiple. OUT/times.txt has every stage's seconds and exit
# status, OUT/steps.txt the steps chosen and why.
set -uo pipefail
OUT=$(realpath -m "${1:?an output folder}")
shift
[ $# -gt 0 ] || { echo "gpu_int8.sh: give the training image folders after OUT" >&2; exit 2; }
read -r -a B <<< "${SUPERPOINT_DPU:-superpoint-dpu}"  # may be several words, e.g. "python3 -m superpoint_dpu"
read -r -a SEED_LIST <<< "${SEEDS:-0}"
read -r -a EXCLUDE_ARGS <<< "${EXCLUDE:+--exclude $EXCLUDE}"
read -r -a EXTRA_ARGS <<< "${EXTRA:-}"
PROBE=${PROBE_STEPS:-20} MULTIPLE=${STEP_MULTIPLE:-25} BUDGET=${BUDGET_S:-330}
for value in "$PROBE" "$MULTIPLE" "$BUDGET"; do
  [[ $value =~ ^[1-9][0-9]*$ ]] || { echo "gpu_int8.sh: PROBE_STEPS, STEP_MULTIPLE and BUDGET_S must be whole" \
    "numbers above 0, got '$value'" >&2; exit 2; }
done
[ "$PROBE" -ge 2 ] || { echo "gpu_int8.sh: PROBE_STEPS must be at least 2 (the first step is left out)" >&2; exit 2; }
[ ${#SEED_LIST[@]} -gt 0 ] || { echo "gpu_int8.sh: SEEDS is empty; give at least one seed, e.g. SEEDS=0" >&2; exit 2; }
mkdir -p "$OUT"
status=0
# shellcheck source=tools/stage.sh
source "$(dirname "${BASH_SOURCE[0]}")/stage.sh"
keep() { [ -z "${RESULTS:-}" ] || cp "$@" "$OUT/times.txt" "$RESULTS/"; }  # keep FILE...: copy them out now
recipe=(--images "$@" "${EXCLUDE_ARGS[@]}" --weights "${WEIGHTS:-optical}" --bits 8 --objective fidelity
  --size "${SIZE:-480x640}" --image-size "${IMAGE_SIZE:-480x640}" --batch "${BATCH:-8}" --device "${DEVICE:-cuda}"
  "${EXTRA_ARGS[@]}")
[ -z "${RESULTS:-}" ] || mkdir -p "$RESULTS"
stage probe "${B[@]}" qat "${recipe[@]}" --steps "$PROBE" --seed 0 --no-export --out "$OUT/probe"
keep "$OUT/probe.log"
[ $status -eq 0 ] || exit $status
per_step=$(sed -n 's/^QAT checkpoint .* s this run (\([0-9.]*\) s a step after the first)$/\1/p' "$OUT/probe.log")
[ -n "$per_step" ] || { echo "gpu_int8.sh: no '(S s a step after the first)' in $OUT/probe.log" >&2; exit 3; }
steps=$(awk -v b="$BUDGET" -v n="${#SEED_LIST[@]}" -v s="$per_step" -v m="$MULTIPLE" \
  'BEGIN { k = int(b / (n * (s > 0.001 ? s : 0.001)) / m) * m; print (k < m ? m : k) }')
echo "steps $steps: $per_step s a step in the probe ($PROBE steps, the first left out), budget $BUDGET s for" \
  "${#SEED_LIST[@]} seed(s)" | tee "$OUT/steps.txt"
keep "$OUT/steps.txt"
for seed in "${SEED_LIST[@]}"; do
  run=int8_s$seed
  stage "$run" "${B[@]}" qat "${recipe[@]}" --steps "$steps" --seed "$seed" --match-count \
    --export-size "${EXPORT:-480x640}" --out "$OUT/$run" || { keep "$OUT/$run.log"; continue; }
  stage "pack_$seed" tar -czf "$OUT/$run.tar.gz" -C "$OUT" "$run/export" "$run.log" steps.txt && keep "$OUT/$run.tar.gz"
done
exit $status
