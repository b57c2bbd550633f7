#!/usr/bin/env bash
# The device check: what a machine with one NVIDIA GPU runs in under 9 minutes, every table and
# record into one folder (the argument, else $OUT, else device_check_out):
#   1. install: .venv-cuda from environment-cuda.lock (make venv DEVICE=cuda: the registry, or a
#      wheel folder given to uv as UV_FIND_LINKS); or, with --wheels DIR, on a machine with no
#      registry whose image has Python 3.12 and a CUDA JAX: that image's python3 (or $PYTHON) with
#      the wheels of DIR installed beside it (benchmarks/device_wheels.sh makes DIR);
#   2. print the device JAX uses (stop unless it is a GPU);
#   3. cost probes at the paper budget (dimreturn.campaign.costs.measure): H = 0, CE-oracle and Retrace at
#      H = 1, 3, 5 on Hopper and InvertedPendulum, into costs.json, at most PROBE_S seconds;
#   4. ratios.md: their seconds per env step over H = 0's, beside the paper's (CE H=5 16.5x and
#      Retrace H=5 1.15x on Hopper);
#   5. as many missing paper-budget InvertedPendulum runs (sac_main) as fit the time left, planned
#      with those probes (dimreturn sweep --hours), into results/.
# --dry-run resolves the plan and prints it with its estimate: no install, no GPU, nothing written.
#   bash benchmarks/device_check.sh [--dry-run] [--wheels DIR] [OUT]
# SECONDS_ALL (default 540) and PROBE_S (default 300) set the time limits.
set -euo pipefail
cd "$(dirname "$0")/.."
dry=0
out=${OUT:-}
wheels=
while [ $# -gt 0 ]; do
  case $1 in
    --dry-run) dry=1 ;;
    --wheels)
      [ $# -ge 2 ] || { echo "device_check.sh: --wheels needs a folder of wheels" >&2; exit 2; }
      wheels=$2; shift ;;
    -*) echo "device_check.sh: unknown option $1; allowed: --dry-run, --wheels DIR and an output folder" >&2; exit 2 ;;
    *) out=$1 ;;
  esac
  shift
done
if [ -n "$wheels" ] && ! ls "$wheels"/*.whl > /dev/null 2>&1; then
  echo "device_check.sh: --wheels $wheels holds no .whl file (make it with benchmarks/device_wheels.sh)" >&2
  exit 2
fi
out=${out:-device_check_out}
all=${SECONDS_ALL:-540}
probe_s=${PROBE_S:-300}
start=$(date +%s)

if [ "$dry" = 1 ]; then
  exec "${PYTHON:-.venv/bin/python}" benchmarks/device_check.py plan --out "$out" --seconds "$all" \
    ${wheels:+--wheels "$wheels"}
fi

mkdir -p "$out"
out=$(cd "$out" && pwd)
if [ -n "$wheels" ]; then
  py=${PYTHON:-python3}
  site=${TMPDIR:-/tmp}/dimreturn-site
  "$py" -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" \
    "$wheels"/*.whl 2>&1 | tee "$out/install.log"
  export PYTHONPATH="$site:$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
  { "$py" -m pip list --format=freeze; echo "# carried ($wheels), first on the path:";
    "$py" -m pip list --format=freeze --path "$site"; } > "$out/packages.txt"
else
  make venv DEVICE=cuda 2>&1 | tee "$out/install.log"
  py=.venv-cuda/bin/python
  "$py" -m pip freeze > "$out/packages.txt"
fi
unset JAX_PLATFORMS
export XLA_PYTHON_CLIENT_PREALLOCATE=false DIMRETURN_COSTS="$out/costs.json"
{ nvidia-smi || true; } > "$out/nvidia-smi.txt" 2>&1
git rev-parse HEAD > "$out/commit.txt" 2>/dev/null || true
"$py" benchmarks/device_check.py device --out "$out"

left() { echo $(( all - ($(date +%s) - start) )); }
budget=$(( $(left) - 90 < probe_s ? $(left) - 90 : probe_s ))
if [ "$budget" -gt 30 ]; then
  timeout --signal=TERM --kill-after=20 "$budget" "$py" benchmarks/device_check.py probes --out "$out" \
    2>&1 | tee "$out/probes.log" || echo "probes stopped at the time limit ($budget s); what was probed is kept"
fi
"$py" benchmarks/device_check.py ratios --out "$out"

sweep_s=$(( $(left) - 20 ))
if [ "$sweep_s" -gt 30 ]; then
  hours=$(awk "BEGIN { print $sweep_s / 3600 }")
  timeout --signal=TERM --kill-after=20 "$((sweep_s + 10))" "$py" -m dimreturn.cli sweep sac_main --budget paper \
    --envs inverted_pendulum --results "$out/results" --jobs 1 --hours "$hours" 2>&1 | tee "$out/sweep.log" || true
fi
echo "device check done in $(( $(date +%s) - start )) s; everything is in $out"
