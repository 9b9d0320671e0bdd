#!/usr/bin/env bash
# Prepare the GPU run on this (CPU) machine: the GPU machine reaches no package index, and its image lacks
# gymnasium, MuJoCo, MJX, MuJoCo Playground and tensorboardX. This downloads, for its Python 3.12 on
# manylinux x86-64, the wheels of exactly what it lacks (no dependency resolution: every one named below)
# into benchmarks/gpu/wheels/ (ignored by git: name it in the run's carry), checks that they total under
# MAX_MIB, and proves the set complete: a fresh Python 3.12 venv gets the image's packages at their
# versions from the package index, then the wheels with --no-index --no-deps into a --target folder (as
# run.sh installs them there), and then imports td3.training.vector and mujoco_playground and makes
# playground:CartpoleBalance with td3's own loader (no XLA compile), with td3 from src/ on PYTHONPATH.
#
#   benchmarks/gpu/prepare.sh                 # download, size check, complete-set check (~2 min)
#   benchmarks/gpu/prepare.sh --no-check      # download and size check only (seconds)
#   TD3_GPU_TESTS="tests/test_update.py tests/test_vector.py" benchmarks/gpu/prepare.sh
#                                             # also run these tests in that venv (installs pytest there)
#
# Environment: PYTHON312 (a Python 3.12 interpreter; default python3.12, else pyenv's newest 3.12; exit
# status 3 where there is none), WHEELS (default benchmarks/gpu/wheels), MAX_MIB (default 50), CHECK_VENV
# (the check venv's folder, kept; default a temporary one, removed at the end). Network: the package index
# alone (pip download, pip install). The GPU side: benchmarks/gpu/run.sh; both in docs/vector.md.
set -euo pipefail
cd "$(dirname "$0")/../.."

CHECK=1
for arg in "$@"; do
  case "$arg" in
    --no-check) CHECK=0 ;;
    -h | --help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "prepare: error: unknown argument $arg (see --help)" >&2; exit 2 ;;
  esac
done
if [ -z "${PYTHON312:-}" ]; then
  if python3.12 -V >/dev/null 2>&1; then
    PYTHON312=python3.12
  elif command -v pyenv >/dev/null 2>&1 && v=$(pyenv latest 3.12 2>/dev/null); then
    PYTHON312=$(pyenv prefix "$v")/bin/python  # a pyenv build that is not the active version
  else
    echo "prepare: error: no Python 3.12 found; set PYTHON312 to one" >&2
    exit 3
  fi
fi
WHEELS=${WHEELS:-benchmarks/gpu/wheels}
MAX_MIB=${MAX_MIB:-50}

# What the image lacks, at versions that resolve together with its jax 0.11.2 (pip's resolver, asked for
# playground==0.2.0 with jax==0.11.2, picks exactly these): the modules that td3's vectorized loop, its run
# directory (tensorboardX) and `import mujoco_playground` load. Left out on purpose, as nothing here
# imports them: warp-lang (150 MB; MJX runs without it, impl=jax), mujoco-studio (the viewer), mediapy
# (videos), flask and flask-cors (brax's web viewer), glfw and PyOpenGL (on-screen rendering).
WANT=(
  gymnasium==1.4.0
  farama-notifications==0.0.6
  tensorboardX==2.6.5
  mujoco==4.1.0
  mujoco-core==4.1.0
  mujoco-mjx==4.1.0
  playground==0.2.0
  brax==0.14.2
  ml-collections==1.1.0
  trimesh==5.2.5
  jaxopt==0.8.5
)
# The image's own packages, as far as they matter here: the versions it is known to hold (jax, jaxlib,
# numpy, onnxruntime) and, for the rest, the newest that resolve with jax 0.11.2 on the day this was
# written, except typer: 0.28.0 is its newest release that needs no pydantic, which the image lacks (so
# its typer is at most that). Whatever else pip brings along that the image does not hold
# (image-packages.txt) is removed again before the wheels go in, so that the venv holds only what the
# image holds.
IMAGE=(
  jax==0.11.2 jaxlib==0.11.2 numpy==2.5.2 onnxruntime==1.30.0
  flax==0.12.12 optax==0.2.9 typer==0.28.0 rich==15.0.0 matplotlib==3.11.2 imageio==2.38.2 scipy==1.18.1
  absl-py etils fsspec zipp lxml pyyaml tqdm pillow cloudpickle typing-extensions protobuf packaging
)

mkdir -p "$WHEELS"
"$PYTHON312" -m pip download -q --disable-pip-version-check --only-binary=:all: --no-deps \
  --python-version 3.12 --implementation cp --abi cp312 \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$WHEELS" "${WANT[@]}"

# Exactly one wheel per named package, nothing else (an older version left there would break the install).
"$PYTHON312" - "$WHEELS" "${WANT[@]}" <<'EOF'
import re
import sys
from pathlib import Path

folder, want = Path(sys.argv[1]), sys.argv[2:]


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


wanted = {(norm(n), v) for n, v in (w.split("==") for w in want)}
found = set()
for wheel in sorted(folder.glob("*.whl")):
    name, version = wheel.name.split("-")[:2]
    key = (norm(name), version)
    if key in wanted and key not in found:
        found.add(key)
    else:
        wheel.unlink()
        print(f"prepare: removed {wheel.name} (not in the list)")
if found != wanted:
    sys.exit(f"prepare: error: no wheel for {sorted(wanted - found)}")
EOF

total=$(cat "$WHEELS"/*.whl | wc -c)
mib=$(( (total + 1048575) / 1048576 ))
if (( total > MAX_MIB * 1048576 )); then
  echo "prepare: error: the wheels total ${mib} MiB, over the ${MAX_MIB} MiB limit" >&2
  exit 1
fi
echo "prepare: ${#WANT[@]} wheels in $WHEELS, ${mib} MiB (limit ${MAX_MIB} MiB)"
(( CHECK )) || exit 0

start=$SECONDS
if [ -n "${CHECK_VENV:-}" ]; then
  venv=$CHECK_VENV
  rm -rf "$venv"
else
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  venv=$tmp/venv
fi
"$PYTHON312" -m venv "$venv"
py=$venv/bin/python
"$py" -m pip install -q --disable-pip-version-check --only-binary=:all: "${IMAGE[@]}"
mapfile -t extra < <("$py" - benchmarks/gpu/image-packages.txt <<'EOF'
import re
import sys
from importlib import metadata


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


with open(sys.argv[1]) as f:
    image = {norm(line.strip()) for line in f if line.strip() and not line.startswith("#")}
for name in sorted({norm(d.metadata["Name"]) for d in metadata.distributions()} - image):
    print(name)
EOF
)
if (( ${#extra[@]} )); then
  echo "prepare: removing what the image lacks: ${extra[*]}"
  "$py" -m pip uninstall -q -y "${extra[@]}"
fi
site=$venv/carried
"$py" -m pip install -q --disable-pip-version-check --no-index --no-deps --no-compile \
  --target "$site" "$WHEELS"/*.whl
export PYTHONPATH=$site:src JAX_PLATFORMS=cpu
"$py" - <<'EOF'
import importlib

import jax

assert jax.__version__ == "0.11.2", jax.__version__
for name in ("td3.training.vector", "td3.training.run", "td3.store.logs", "td3.envs.make", "mujoco_playground"):
    importlib.import_module(name)
from tensorboardX import SummaryWriter  # noqa: F401  (td3's run directory)

from td3.envs.native import make_jax_env

env, episode_length = make_jax_env("playground:CartpoleBalance")
print(f"prepare: complete: jax {jax.__version__}, CartpoleBalance made ({env.action_size} actions, "
      f"{episode_length} steps an episode)")
EOF
echo "prepare: the complete-set check took $((SECONDS - start)) s"
if [ -n "${TD3_GPU_TESTS:-}" ]; then
  "$py" -m pip install -q --disable-pip-version-check pytest
  # shellcheck disable=SC2086  # a list of test files
  # -o addopts=-q: the image's pytest, one process (pyproject's -n auto needs pytest-xdist)
  "$py" -m pytest -x -p no:cacheprovider -o addopts=-q $TD3_GPU_TESTS
fi
