#!/bin/bash
# Makes here what a device run of tools/gpu_int8.sh needs and cannot fetch there (docs/QAT.md, "The INT8 recipe at
# scale"): .whl/ (this working tree as a wheel, and Brevitas and the two packages it needs that the device image
# lacks, at this venv's versions) and .device_data/ (the shipped INT8 recipe's training images), both listed in
# .git/info/exclude so they travel only when the device call carries them. Then prints that call's command.
# Usage, from the repository root: bash tools/device_bundle.sh SHARED_DATA
set -euo pipefail
S=$(realpath "${1:?the shared data folder, e.g. ../shared/data}")
PYTHON=${PYTHON:-.venv/bin/python}
folders=(tum/rgbd_dataset_freiburg2_desk_snippet/rgb tum/fr2_desk_depth_pair/rgb icl_nuim/living_room_5/rgb)
for f in "${folders[@]}"; do
  [ -d "$S/$f" ] || { echo "device_bundle.sh: $S/$f is missing; give the shared data folder" >&2; exit 2; }
done
mkdir -p .git/info
for ignored in /.whl/ /.device_data/; do
  grep -qxF "$ignored" .git/info/exclude 2>/dev/null || echo "$ignored" >> .git/info/exclude
done
rm -rf .device_data
for f in "${folders[@]}"; do
  mkdir -p ".device_data/$(dirname "$f")"
  cp -r "$S/$f" ".device_data/$f"
done
pins=()
for package in brevitas dependencies unfoldNd; do
  version=$("$PYTHON" -c "import importlib.metadata as m, sys; print(m.version(sys.argv[1]))" "$package")
  pins+=("$package==$version")
done
rm -f .whl/superpoint_dpu-*.whl
"$PYTHON" -m pip wheel --quiet --no-deps --no-build-isolation -w .whl .  # the device builds nothing: its setuptools may not
"$PYTHON" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d .whl "${pins[@]}"
echo "made .whl (superpoint_dpu, ${pins[*]}) and .device_data ($(find .device_data -type f | wc -l) images)"
echo "device run: carry [\".whl\", \".device_data\"], timeout_s 600, command:"
cat <<'EOF'
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --no-build-isolation --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 || exit; python3 -m pytest -q -p no:cacheprovider tests/test_qat.py -k cuda > $OUT/cuda_test.txt 2>&1; D=.device_data; nvidia-smi -L > $OUT/device.txt; RESULTS=$OUT SUPERPOINT_DPU="python3 -m superpoint_dpu" bash tools/gpu_int8.sh /tmp/g8 $D/tum/rgbd_dataset_freiburg2_desk_snippet/rgb $D/tum/fr2_desk_depth_pair/rgb $D/icl_nuim/living_room_5/rgb skimage
EOF
