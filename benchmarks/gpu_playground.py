"""The vectorized loop on a GPU: env-steps/s, updates/s and the return reached in a fixed wall-clock time.

On a GPU machine that reaches no package index (the one lent to this project: Python 3.12 with jax 0.11.2
for CUDA, flax and optax, no gymnasium, MuJoCo, MJX or Playground), ``benchmarks/gpu/run.sh`` runs this
script after installing the wheels that ``benchmarks/gpu/prepare.sh`` downloaded beforehand (docs/vector.md,
"On a GPU"). Where pip reaches an index, from the repository root (under 10 minutes with the default 300 s)::

    pip install -e ".[playground]" "jax[cuda13]==0.11.2"   # the jax that run.sh meets on the GPU image
    python benchmarks/gpu_playground.py                    # CheetahRun, --preset fast, 300 s

    python benchmarks/gpu_playground.py --budget 120 --set num_envs=4096 --out runs/gpu_4096

Trains ``--env`` (default playground:CheetahRun, impl=jax: MJX in JAX, compiled with the learner into
one program) with the vectorized loop (td3.training.vector), preset ``--preset`` (default fast: FastTD3's
published Playground settings) plus ``--set`` changes, for ``--budget`` wall-clock seconds on the run's
own clock (eval.csv's wall_s, from the start of the training loop, so compiles count; see
wallclock.py). Prints one line per figure and writes ``--out``/gpu_playground.json (the device,
env-steps/s and updates/s over the whole run and after the first evaluation, every evaluation with its
wall-clock time, the return at the budget); the run directory is ``--out``/run.

Without a GPU visible to JAX it stops with one line, unless ``--allow-cpu``: a smoke check of the
script on a CPU with small settings, e.g. (56 s on the shared 2-core CPU)::

    python benchmarks/gpu_playground.py --allow-cpu --env playground:PendulumSwingup --budget 40 \
        --set num_envs=16 --set batch_size=256 --set buffer_size=163840 --set actor_hidden_sizes=32,32 \
        --set critic_hidden_sizes=64,64 --set log_every=800 --set eval_every=8000 --set eval_episodes=2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import wallclock


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="playground:CheetahRun", help="playground:TASK")
    p.add_argument("--preset", default="fast")
    p.add_argument("--set", dest="sets", action="append", default=[], help="field=value (repeatable)")
    p.add_argument("--budget", type=float, default=300.0, help="wall-clock seconds of training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="[default: runs/gpu_playground__<time>]")
    p.add_argument("--allow-cpu", action="store_true", help="run without a GPU (a smoke check)")
    args = p.parse_args()

    import jax

    from td3.envs.ids import PLAYGROUND_PREFIX
    from td3.errors import TD3Error

    devices = jax.devices()
    if devices[0].platform != "gpu" and not args.allow_cpu:
        print(
            f"gpu_playground: error: JAX sees no GPU (devices: {', '.join(map(str, devices))}); install the "
            'CUDA wheels of JAX (pip install "jax[cuda13]") on a machine with an NVIDIA GPU, or pass '
            "--allow-cpu for a smoke check",
            file=sys.stderr,
        )
        return 2
    if not args.env.startswith(PLAYGROUND_PREFIX):
        print(f"gpu_playground: error: --env must be playground:TASK, got {args.env!r}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"gpu_playground__{time.strftime('%Y%m%d-%H%M%S')}"
    if out.exists() and any(out.iterdir()):
        print(f"gpu_playground: error: {out} already holds files; choose another --out", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"device: {devices[0]} ({devices[0].device_kind}); training {args.budget:g} s in {out / 'run'}",
        flush=True,
    )
    tick = time.perf_counter()
    try:
        sets = wallclock.parse_sets(args.sets)
        wallclock.train_for(args.env, args.preset, sets, args.budget, out / "run", args.seed, progress=True)
        result = wallclock.measure(out / "run", args.budget)
    except TD3Error as err:
        print(f"gpu_playground: error: {err}", file=sys.stderr)
        return 2
    result["device_kind"] = devices[0].device_kind
    result["process_s"] = round(time.perf_counter() - tick, 1)
    (out / "gpu_playground.json").write_text(json.dumps(result, indent=2) + "\n")
    r, c = result, result["config"]
    print(f"device: {r['device']} ({r['device_kind']})")
    print(f"setting: {args.env} --preset {args.preset}, num_envs {c['num_envs']}, batch {c['batch_size']}")
    steady = r["steady_env_steps_per_s"]
    after = f"{steady:,.0f}" if steady is not None else "too few evaluations to tell"
    print(f"env-steps/s: {r['env_steps_per_s']:,.0f} (after the first evaluation: {after})")
    print(f"updates/s: {r['updates_per_s']:,.1f}")
    print(f"env steps: {r['env_steps']:,} and updates: {r['updates']:,} in {r['elapsed_s']:.0f} s")
    print(
        f"eval return at {args.budget:g} s: {r['return_at_budget']:.1f} "
        f"(evaluation finished at {r['return_at_budget_wall_s']:.0f} s; best {r['best_return']:.1f})"
    )
    print(f"wrote {out / 'gpu_playground.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
