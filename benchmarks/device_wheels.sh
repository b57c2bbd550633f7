#!/usr/bin/env bash
# The wheels a GPU machine without a package registry needs to run the device check with its own
# Python and JAX (benchmarks/device_check.sh --wheels DIR), as CPython 3.12 manylinux x86_64 wheels
# at environment.lock's pins (about 47 MB; a package published as source only is built here into a
# pure-Python wheel). NEEDED is what the check's steps import (found by importing them here and
# mapping sys.modules to distributions) that a CUDA image with Python 3.12, JAX, flax, optax, chex,
# numpy and scipy lacks, plus pandas: our records are written by the lock's pandas 2 (a pandas 3
# image changes string dtypes and breaks arch, which rliable needs). Run it here, where the
# registry is reachable:
#   bash benchmarks/device_wheels.sh [--dry-run] [DIR]     # DIR defaults to .whl
set -euo pipefail
cd "$(dirname "$0")/.."
NEEDED="arch brax cffi decorator distrax dm-tree glfw jaxopt mujoco mujoco-core mujoco-mjx mujoco-studio pandas pycparser pytz
rliable tfp-nightly trimesh"
dry=0
dir=.whl
for arg in "$@"; do
  case $arg in
    --dry-run) dry=1 ;;
    -*) echo "device_wheels.sh: unknown option $arg; allowed: --dry-run and a wheel folder" >&2; exit 2 ;;
    *) dir=$arg ;;
  esac
done
pins=()
for name in $NEEDED; do
  pin=$(grep -ioE "^${name}==[^ ]+" environment.lock || true)
  if [ -z "$pin" ]; then
    echo "device_wheels.sh: $name is not pinned in environment.lock (make lock)" >&2
    exit 1
  fi
  pins+=("$pin")
done
if [ "$dry" = 1 ]; then
  echo "would download into $dir, for CPython 3.12 on manylinux x86_64: ${pins[*]}"
  exit 0
fi
mkdir -p "$dir"
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_24_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 \
         manylinux1_x86_64 any; do
  platforms+=(--platform "$p")
done
py=${PIP_PYTHON:-python3}
for pin in "${pins[@]}"; do
  # a package published only as source (rliable) is built here; it must be pure Python to travel
  "$py" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    "${platforms[@]}" -d "$dir" "$pin" 2>/dev/null \
    || { "$py" -m pip wheel --quiet --no-deps -w "$dir" "$pin" 2>/dev/null \
         && ls "$dir"/"$(echo "${pin%%==*}" | tr - _)"-*-py3-none-any.whl > /dev/null; } \
    || { echo "device_wheels.sh: no CPython 3.12 manylinux or pure-Python wheel of $pin" >&2; exit 1; }
done
echo "$(ls "$dir"/*.whl | wc -l) wheels, $(du -sh "$dir" | cut -f1), in $dir"
