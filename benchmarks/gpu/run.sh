#!/usr/bin/env bash
# The GPU benchmarks in one command, for a GPU machine that reaches no package index and whose image holds
# Python 3.12 with jax 0.11.2 (CUDA), flax and optax: run benchmarks/gpu/prepare.sh first on a machine
# that does, then carry benchmarks/gpu/wheels (ignored by git) along with the tree and run
#
#   bash benchmarks/gpu/run.sh        # ~6-7 min: install ~30 s, CheetahRun BUDGET s (240), updates ~1 min
#
# It installs the carried wheels into a folder of their own (SITE), takes td3 from src/, prints the GPU,
# trains playground:CheetahRun with --preset fast for BUDGET wall-clock seconds (gpu_playground.py; its
# run directory, buffer included, stays in RUN_DIR), then times td3's update at Ant-v5's sizes
# (update_rate.py: float32 and bfloat16, batch 256 and 32768), and writes gpu.txt, run.log,
# gpu_playground.json, eval.csv and update_rate.json into OUT (default runs/gpu). A failed step does not
# stop the next one; the exit status is the first failure's. SMOKE=1 is the same on a CPU with tiny
# settings (PendulumSwingup, 16 envs, batch 256 only; a few minutes), to check the script itself.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/gpu}
BUDGET=${BUDGET:-240}
SITE=${SITE:-${TMPDIR:-/tmp}/td3-gpu-site}
RUN_DIR=${RUN_DIR:-${TMPDIR:-/tmp}/td3-gpu-run}
PYTHON=${PYTHON:-python3}
mkdir -p "$OUT"
exec > >(tee -a "$OUT/run.log") 2>&1
status=0
pg=() ur=()
if [ "${SMOKE:-0}" = 1 ]; then
  pg=(--allow-cpu --env playground:PendulumSwingup --set num_envs=16 --set batch_size=256
    --set buffer_size=163840 --set actor_hidden_sizes=32,32 --set critic_hidden_sizes=64,64
    --set log_every=800 --set eval_every=8000 --set eval_episodes=2)
  ur=(--batches 256 --seconds 0.2)
fi
"$PYTHON" -m pip install -q --disable-pip-version-check --no-index --no-deps --no-compile --no-cache-dir \
  --upgrade --target "$SITE" benchmarks/gpu/wheels/*.whl
export PYTHONPATH=$SITE:$PWD/src${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
{ nvidia-smi -L || true; "$PYTHON" -c 'import jax; print("jax", jax.__version__, jax.devices())'; } \
  | tee "$OUT/gpu.txt"
rm -rf "$RUN_DIR"
timeout -k 20 $((BUDGET + 180)) "$PYTHON" benchmarks/gpu_playground.py --env playground:CheetahRun \
  --preset fast --budget "$BUDGET" --out "$RUN_DIR" "${pg[@]}" || status=$?
cp "$RUN_DIR/gpu_playground.json" "$RUN_DIR/run/eval.csv" "$OUT/" || { (( status )) || status=1; }
timeout -k 20 150 "$PYTHON" benchmarks/gpu/update_rate.py --json "$OUT/update_rate.json" "${ur[@]}" \
  || { rc=$?; (( status )) || status=$rc; }
echo "run.sh: done (status $status); wrote $(cd "$OUT" && echo *)"
exit "$status"
