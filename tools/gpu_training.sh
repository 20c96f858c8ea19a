#!/bin/bash
# The prepared GPU run of docs/QAT.md ("Training at scale"): labels, the FP32 fine-tune, INT4 from FP32, INT3 and
# 4-2-4 from INT4, each exported (QDQ for the emulation, QONNX for FINN), with every stage's seconds in OUT/times.txt.
# Usage, from the repository root: bash tools/gpu_training.sh OUT IMAGE_DIR... [skimage]
# Settings (environment): DEVICE (cuda), SIZE (240x320), BATCH (8), HOMOGRAPHIES (25), EXPORT (480x640),
#   STEPS_FT (2000), STEPS4 (2000), STEPS3 (1000), STEPS424 (1000), AMP (off; fp16 or bf16: the QAT stages' forward
#   pass in mixed precision, docs/QAT.md), SUPERPOINT_DPU (superpoint-dpu), EXCLUDE (folders the training must not use,
#   e.g. the evaluation pairs). A stage that fails is logged and the later stages that do
#   not need it still run; the exit status is that of the first failure.
set -uo pipefail
OUT=$(realpath -m "${1:?an output folder}")
shift
[ $# -gt 0 ] || { echo "gpu_training.sh: give the training image folders after OUT" >&2; exit 2; }
read -r -a B <<< "${SUPERPOINT_DPU:-superpoint-dpu}"  # may be several words, e.g. "python3 -m superpoint_dpu"
DEVICE=${DEVICE:-cuda} SIZE=${SIZE:-240x320} BATCH=${BATCH:-8} EXPORT=${EXPORT:-480x640}
read -r -a EXCLUDE_ARGS <<< "${EXCLUDE:+--exclude $EXCLUDE}"
mkdir -p "$OUT"
status=0
# shellcheck source=tools/stage.sh
source "$(dirname "${BASH_SOURCE[0]}")/stage.sh"
common=(--images "$@" "${EXCLUDE_ARGS[@]}" --size "$SIZE" --device "$DEVICE" --batch "$BATCH" --labels "$OUT/labels"
  --homographies "${HOMOGRAPHIES:-25}" --lr-schedule cosine)  # constant lr made INT4 worse after 500 CPU steps
qat=("${common[@]}" --amp "${AMP:-off}")
stage labels "${B[@]}" labels --images "$@" "${EXCLUDE_ARGS[@]}" --size "$SIZE" --device "$DEVICE" \
  --homographies "${HOMOGRAPHIES:-25}" --out "$OUT/labels"
stage finetune "${B[@]}" finetune "${common[@]}" --steps "${STEPS_FT:-2000}" --out "$OUT/fp32"
if stage int4 "${B[@]}" qat "${qat[@]}" --bits 4 --distill 4 --steps "${STEPS4:-2000}" --export-size "$EXPORT" \
  --out "$OUT/int4"; then
  for bits in 3 4-2-4; do
    steps=${STEPS3:-1000}
    [ "$bits" = 3 ] || steps=${STEPS424:-1000}
    stage "int$bits" "${B[@]}" qat "${qat[@]}" --bits "$bits" --distill 4 --steps "$steps" --export-size "$EXPORT" \
      --init "$OUT/int4/checkpoint.pt" --out "$OUT/int$bits"
  done
fi
exit $status
