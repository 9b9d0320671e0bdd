"""The command line, the order of the runs, the table printed and the JSON written."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from importlib import util
from pathlib import Path
from typing import Any

from td3.agent.config import MATMUL_DTYPES

from . import __doc__ as ABOUT
from .limit import bench_env_alone, bench_limit, bench_update, env_spaces
from .machine import machine, versions
from .settings import BATCH, PEERS
from .td7 import best_matmul_rate, td7_matmuls
from .workers import SCRIPT, Variant, run_one, run_worker, spawned, td3_key

INSTALL_HINT = 'pip install -e ".[bench]"'
REFERENCE = "td7_ref"  # result key and worker kind of the authors' TD7 code


def fmt(x: float | None, unit: str = "", digits: int = 0) -> str:
    if x is None or x != x:
        return "-"
    return f"{x:,.{digits}f}{unit}"


def table(results: dict[str, Any], args: argparse.Namespace) -> str:
    r = results
    rows: list[tuple[str, str]] = []
    train = r["train"]
    label = f"(N={args.steps} after S={args.start_steps} random + W={args.warmup} warm-up)"
    names = {v.key: v.label for v in args.variants}
    rows.append((f"{args.env} env alone, random actions", fmt(r["env_alone"]["env_steps_per_s"], " steps/s")))
    for lib, name in (*names.items(), *PEERS.items()):
        res = train.get(lib, {})
        value = (
            fmt(res["env_steps_per_s"], " env-steps/s") if "env_steps_per_s" in res else res.get("skip", "")
        )
        if value and len(res.get("rounds", [])) > 1:
            value += " (rounds: " + ", ".join(fmt(x) for x in res["rounds"]) + ")"
        rows.append((f"{name} training, learning phase {label}", value or res.get("error", "-")))
    for key, name in names.items():
        for lib, peer in PEERS.items():
            if f"ratio_{key}_{lib}" in r:
                value = fmt(r[f"ratio_{key}_{lib}"], "x", 2)
                per_round = train[key].get(f"ratio_{lib}_rounds", [])
                if len(per_round) > 1:
                    value += f" (range {fmt(min(per_round), '', 2)}-{fmt(max(per_round), 'x', 2)})"
                rows.append((f"ratio {name} / {peer}, median of within-round ratios", value))
    for dtype in [] if args.train_only else args.dtypes:
        key, name = td3_key(dtype), Variant(dtype).label
        u, lim = r["update_" + key], r["limit_" + key]
        rate = u["updates_per_s"]
        rows.append(
            (f"{name} update only, device batch", f"{fmt(rate, ' updates/s')} ({fmt(1e3 / rate, ' ms', 3)})")
        )
        rows.append(
            (f"{name} update only, host numpy batch", fmt(u["host_batch_updates_per_s"], " updates/s"))
        )
        rows.append(
            (f"{name} lax.scan over {u['scan_len']} updates", fmt(u["scan_updates_per_s"], " updates/s"))
        )
        if dtype == args.dtypes[0]:
            rows.append(
                ("matmul FLOPs per update (analytic)", fmt(lim["flops_per_update"] / 1e9, " GFLOP", 3))
            )
        rows.append((f"{dtype} matmul rate, 256x256 @ 256x256", fmt(lim["peak_gflops_256"], " GFLOP/s", 1)))
        rows.append(
            (
                f"{dtype} matmul rate, weighted over the update's shapes",
                fmt(lim["shape_weighted_gflops"], " GFLOP/s", 1),
            )
        )
        rows.append(
            (
                f"{dtype} machine limit (update's matmuls back to back)",
                fmt(lim["limit_updates_per_s"], " updates/s"),
            )
        )
        rows.append(
            (f"{name} update only, fraction of that limit", fmt(100 * r["update_fraction_" + key], " %", 1))
        )
        if "train_fraction_" + key in r:
            rows.append(
                (
                    f"{name} training loop, fraction of that limit",
                    fmt(100 * r["train_fraction_" + key], " %", 1),
                )
            )
    if "td7" in r:
        rows += td7_rows(r["td7"], r["train"], args)
    if "buffer" in r:
        b = r["buffer"]
        rows.append(
            (
                "peak RSS, full 1M Ant-v5 replay + 10 updates",
                fmt(b.get("peak_rss_mb"), " MB") if "peak_rss_mb" in b else b.get("error", "-"),
            )
        )
        if "buffer_nbytes_mb" in b:
            rows.append(("  of which the buffer's arrays", fmt(b["buffer_nbytes_mb"], " MB")))
    for key, name in ((td3_key(d), Variant(d).label) for d in args.dtypes):
        if "parallel_" + key not in r:
            continue
        p = r["parallel_" + key]
        rows.append((f"{name}, 1 single-threaded process", fmt(p.get("one"), " seed-steps/s")))
        rows.append(
            (f"{name}, {p['k']} single-threaded processes at once", fmt(p.get("many"), " seed-steps/s"))
        )
        rows.append((f"  scaling ({p['k']} processes / 1)", fmt(p.get("scaling"), "x", 2)))
        for lib, peer in PEERS.items():
            if "ratio_" + lib in p:
                rows.append((f"  {p['k']} processes / {peer} one seed", fmt(p["ratio_" + lib], "x", 2)))
    width = max(len(a) for a, _ in rows)
    lines = [f"| {'measurement':<{width}} | value |", f"|{'-' * (width + 2)}|-------|"]
    lines += [f"| {a:<{width}} | {b} |" for a, b in rows]
    return "\n".join(lines)


def td7_rows(t: dict[str, Any], train: dict[str, Any], args: argparse.Namespace) -> list[tuple[str, str]]:
    lim = t["matmul_limit"]
    rows = [
        ("td7 matmul FLOPs per update (layer shapes)", fmt(t["matmul_flops_by_shapes"] / 1e9, " GFLOP", 3)),
        *(
            (f"float32 matmul rate {shape}, all cores", fmt(g, " GFLOP/s", 1))
            for shape, g in lim["gflops"].items()
        ),
        ("float32 matmul limit (the best of those)", fmt(lim["best_gflops"], " GFLOP/s", 1)),
    ]
    for dtype in args.dtypes:
        key = Variant(dtype, algorithm="td7").key
        fig = t.get(key, {})
        for where in ("one_core", "all_cores"):
            u = fig.get(where, {})
            value = (
                f"{fmt(u['updates_per_s'], ' updates/s', 1)} ({fmt(u['ms_best'], ' ms', 2)})"
                if "updates_per_s" in u
                else u.get("error", "-")
            )
            rows.append((f"td7 update alone ({dtype}), {where.replace('_', ' ')}", value))
        for where in ("one_core", "all_cores"):
            u = fig.get(where, {})
            if "burst_ms_best" in u:
                share = 100 * u["burst_outside_update_ms"] / u["burst_ms_best"]
                rows.append(
                    (
                        f"  as a burst runs it ({where.replace('_', ' ')}: LAP on the host)",
                        f"{fmt(u['burst_ms_best'], ' ms', 2)}, {fmt(share, ' %', 1)} outside the update",
                    )
                )
        if "xla_flops" in fig.get("all_cores", {}):
            rows.append(
                (f"  XLA's FLOP count ({dtype})", fmt(fig["all_cores"]["xla_flops"] / 1e9, " GFLOP", 3))
            )
        if "all_over_one_core" in fig:
            rows.append(("  all cores / one core", fmt(fig["all_over_one_core"], "x", 2)))
        if "fraction_of_limit" in fig:
            rows.append(
                (
                    f"  update's matmuls ({dtype}), fraction of the float32 limit",
                    fmt(100 * fig["fraction_of_limit"], " %", 1),
                )
            )
        if "loop_fraction_of_update" in fig:
            rows.append(
                (
                    f"  td7 training loop ({dtype}), fraction of its update alone",
                    fmt(100 * fig["loop_fraction_of_update"], " %", 1),
                )
            )
        ratio = train.get(key, {}).get(f"ratio_{REFERENCE}")
        if ratio is not None:
            rows.append(
                (f"ratio td7 ({dtype}) / the authors' TD7, median of within-round ratios", fmt(ratio, "x", 2))
            )
    return rows


def training_rounds(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Every library's training run once per round, in an order rotated each round; medians and ratios.

    Per library: the median round's result plus ``rounds`` (each round's env-steps/s). Per td3 variant
    and peer: ``ratio_<peer>`` = the median over rounds of the within-round ratio, with its range.
    """
    missing = [m for m in ("stable_baselines3", "sbx", "torch") if util.find_spec(m) is None]
    train: dict[str, Any] = {}
    for lib in PEERS:
        if args.no_peers:
            train[lib] = {"skip": "skipped (--no-peers)"}
        elif missing:
            train[lib] = {"skip": f"not installed: {INSTALL_HINT}"}
    if missing and not args.no_peers:
        print(f"peers not installed ({', '.join(missing)}); to compare: {INSTALL_HINT}", file=sys.stderr)
    variant_of = {v.key: v for v in args.variants}
    names = {key: f"{v.label} training run" for key, v in variant_of.items()}
    names.update({lib: f"{name} training run" for lib, name in PEERS.items() if lib not in train})
    if args.td7_reference is not None:
        names[REFERENCE] = "the authors' TD7 (sfujim/TD7, PyTorch) training run"
    order = list(names)
    rounds: list[dict[str, dict[str, Any]]] = []
    for i in range(args.rounds):
        done: dict[str, dict[str, Any]] = {}
        for lib in order[i % len(order) :] + order[: i % len(order)]:
            log(f"round {i + 1}/{args.rounds}: {names[lib]}")
            v = variant_of.get(lib)
            done[lib] = run_one("td3", args, variant=v) if v else run_one(lib, args)
        rounds.append(done)
    for lib in names:
        ok = [r[lib] for r in rounds if "env_steps_per_s" in r[lib]]
        if not ok:
            train[lib] = rounds[-1][lib]
            continue
        ok.sort(key=lambda res: res["env_steps_per_s"])
        train[lib] = {**ok[(len(ok) - 1) // 2], "rounds": [r[lib].get("env_steps_per_s") for r in rounds]}
    for key in variant_of:
        for lib in (*PEERS, REFERENCE):
            ratios = [
                r[key]["env_steps_per_s"] / r[lib]["env_steps_per_s"]
                for r in rounds
                if lib in r and "env_steps_per_s" in r[key] and "env_steps_per_s" in r[lib]
            ]
            if ratios:
                train[key][f"ratio_{lib}"] = statistics.median(ratios)
                train[key][f"ratio_{lib}_rounds"] = ratios
    return train


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, checked, with ``dtypes`` and ``variants`` added; a worker's as it comes."""
    p = argparse.ArgumentParser(description=ABOUT.splitlines()[0])
    p.add_argument("--env", default="Ant-v5", help="Gymnasium id (default Ant-v5)")
    p.add_argument("--steps", type=int, default=3000, help="measured learning-phase env steps N")
    p.add_argument("--start-steps", type=int, default=1000, help="random steps S before learning")
    p.add_argument("--warmup", type=int, default=200, help="learning steps W before the window (JIT)")
    p.add_argument("--updates", type=int, default=300, help="updates per timing of the update-only rate")
    p.add_argument("--scan", type=int, default=50, help="updates per lax.scan call")
    p.add_argument("--rounds", type=int, default=3, help="training rounds, each library once a round")
    p.add_argument("--seeds-parallel", type=int, default=0, metavar="K", help="also run K td3 seeds at once")
    p.add_argument("--buffer-rss", action="store_true", help="peak RSS of a full 1M-transition buffer")
    p.add_argument("--no-peers", action="store_true", help="skip SB3 and SBX")
    p.add_argument(
        "--matmul-dtypes",
        default="float32,bfloat16",
        help="td3's matmul_dtype settings to measure, comma-separated (default: float32,bfloat16)",
    )
    p.add_argument(
        "--update-every",
        type=int,
        default=10,
        metavar="K",
        help="also train each dtype with update_every=K (default 10; 0 = don't), see --schedules",
    )
    p.add_argument(
        "--schedules",
        default="overlap",
        help="with --update-every: overlap (overlap_updates=true), rounds (false) or both, comma-separated",
    )
    p.add_argument(
        "--td7",
        action="store_true",
        help="also train td3's td7 preset (each dtype; its updates run in bursts at episode ends, so give "
        "--steps of a few episodes, e.g. 3000)",
    )
    p.add_argument(
        "--td7-reference",
        type=Path,
        metavar="DIR",
        help="with --td7: also train the authors' TD7 (a folder holding sfujim/TD7's TD7.py and buffer.py; "
        "needs torch) in every round",
    )
    p.add_argument(
        "--train-only",
        action="store_true",
        help="only the training runs (no update-alone rates, matmul limits or td7 figures): what "
        "scripts/per_minute.py reads",
    )
    p.add_argument("--json", type=Path, help="also write the figures as JSON here")
    p.add_argument("--algorithm", default="td3", help=argparse.SUPPRESS)  # internal: a worker's learner
    for hidden in ("--worker", "--result", "--barrier", "--dtype"):  # internal: a subprocess's job
        p.add_argument(hidden, help=argparse.SUPPRESS)
    for hidden in ("--seed", "--cpu", "--parties"):
        p.add_argument(hidden, help=argparse.SUPPRESS, type=int)
    p.add_argument("--overlap", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return args
    if args.start_steps < BATCH or args.warmup < 1 or args.steps < 1 or args.rounds < 1:
        p.error(f"need --start-steps >= {BATCH} (the batch size), --warmup, --steps and --rounds >= 1")
    args.dtypes = [d.strip() for d in args.matmul_dtypes.split(",") if d.strip()]
    if not args.dtypes or any(d not in MATMUL_DTYPES for d in args.dtypes):
        p.error(f"--matmul-dtypes takes float32 and/or bfloat16, got {args.matmul_dtypes!r}")
    if args.update_every < 0 or args.update_every == 1:
        p.error(f"--update-every takes 0 (off) or K >= 2, got {args.update_every}")
    schedules = [x.strip() for x in args.schedules.split(",") if x.strip()]
    if not schedules or any(x not in ("rounds", "overlap") for x in schedules):
        p.error(f"--schedules takes rounds and/or overlap, got {args.schedules!r}")
    args.variants = [Variant(d) for d in args.dtypes]
    for schedule in schedules if args.update_every else []:
        args.variants += [Variant(d, args.update_every, schedule == "overlap") for d in args.dtypes]
    if args.td7:
        args.variants += [Variant(d, algorithm="td7") for d in args.dtypes]
    if args.td7_reference is not None:
        if not args.td7:
            p.error("--td7-reference goes with --td7")
        if not (args.td7_reference / "TD7.py").is_file() or not (args.td7_reference / "buffer.py").is_file():
            p.error(f"--td7-reference {args.td7_reference}: no TD7.py and buffer.py there (sfujim/TD7)")
        if util.find_spec("torch") is None:
            p.error(f"--td7-reference needs torch: {INSTALL_HINT}")
        args.td7_reference = args.td7_reference.resolve()
    return args


def td7_figures(
    args: argparse.Namespace, obs_dim: int, act_dim: int, train: dict[str, Any], log: Callable[[str], None]
) -> dict[str, Any]:
    """td7's update alone on one core and on all, against the matmul limit; the loop against the update."""
    flops = sum(m.flops for m in td7_matmuls(obs_dim, act_dim))
    log("float32 matmul rate, large square matrices, all cores")
    out: dict[str, Any] = {"matmul_flops_by_shapes": flops, "matmul_limit": best_matmul_rate("float32")}
    best = out["matmul_limit"]["best_gflops"] * 1e9
    for dtype in args.dtypes:
        v = Variant(dtype, algorithm="td7")
        log(f"td7 update alone ({dtype}): one core, then all")
        one = run_one("td7_update", args, cpu=0, single_thread=True, variant=v)
        every = run_one("td7_update", args, variant=v)
        fig: dict[str, Any] = {"one_core": one, "all_cores": every}
        if "updates_per_s" in every:
            rate = every["updates_per_s"]
            fig["fraction_of_limit"] = flops * rate / best
            loop = train.get(v.key, {}).get("env_steps_per_s")
            if loop:
                fig["loop_fraction_of_update"] = loop / rate
            if "updates_per_s" in one:
                fig["all_over_one_core"] = rate / one["updates_per_s"]
        out[v.key] = fig
    return out


def parallel_seeds(
    args: argparse.Namespace, dtype: str, train: dict[str, Any], log: Callable[[str], None]
) -> dict[str, Any]:
    """One single-threaded td3 process alone, then ``--seeds-parallel`` K of them started together."""
    k = args.seeds_parallel
    log(f"td3, 1 single-threaded process ({dtype})")
    v1 = Variant(dtype)
    one = run_one("td3", args, cpu=0, single_thread=True, variant=v1)
    log(f"td3, {k} single-threaded processes at once ({dtype})")
    with contextlib.ExitStack() as stack:
        folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-barrier-"))
        runs = [
            spawned("td3", args, seed=i, cpu=i, single_thread=True, barrier=(folder, k), variant=v1)
            for i in range(k)
        ]
        waits = [stack.enter_context(run) for run in runs]
        many = [w() for w in waits]
    par: dict[str, Any] = {"k": k, "one_run": one, "runs": many}
    if "env_steps_per_s" in one:
        par["one"] = one["env_steps_per_s"]
    if all("env_steps_per_s" in m for m in many):
        span = max(m["wall_end"] for m in many) - min(m["wall_start"] for m in many)
        par["many"] = k * args.steps / span
        par["sum_of_rates"] = sum(m["env_steps_per_s"] for m in many)
        if "one" in par:
            par["scaling"] = par["many"] / par["one"]
        for lib in PEERS:
            if "env_steps_per_s" in train[lib]:
                par["ratio_" + lib] = par["many"] / train[lib]["env_steps_per_s"]
    return par


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        run_worker(args)
        return 0
    t_begin = time.perf_counter()
    # The reference checkout is named by its folder's name only: results name no machine paths.
    ref = args.td7_reference
    shown = [ref.name if ref is not None and Path(a).resolve() == ref else a for a in sys.argv[1:]]
    command = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(SCRIPT), *shown])
    results: dict[str, Any] = {}
    obs_dim, act_dim = env_spaces(args.env)

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_begin:6.1f}s] {msg}", file=sys.stderr, flush=True)

    load, cores = os.getloadavg()[0], len(os.sched_getaffinity(0))
    results["load_avg_1m_at_start"] = load
    if load > 0.5:
        log(f"warning: load average {load:.2f} on {cores} cores; other work will distort every figure")

    log(f"{args.env}: obs {obs_dim}, act {act_dim}; env alone")
    results["env_alone"] = bench_env_alone(args.env, max(args.steps, 1000))
    train = training_rounds(args, log)
    results["train"] = train
    for variant in args.variants:
        for lib in PEERS:
            if f"ratio_{lib}" in train[variant.key]:
                results[f"ratio_{variant.key}_{lib}"] = train[variant.key][f"ratio_{lib}"]
    for dtype in [] if args.train_only else args.dtypes:
        key = td3_key(dtype)
        rate = train[key].get("env_steps_per_s")
        log(f"td3 update-only rate ({dtype})")
        results["update_" + key] = bench_update(obs_dim, act_dim, args.updates, args.scan, dtype)
        log(f"matmul rates, machine limit ({dtype})")
        limit = results["limit_" + key] = bench_limit(obs_dim, act_dim, dtype)
        results["update_fraction_" + key] = (
            results["update_" + key]["updates_per_s"] / limit["limit_updates_per_s"]
        )
        if rate:
            results["train_fraction_" + key] = rate / limit["limit_updates_per_s"]

    if args.td7 and not args.train_only:
        results["td7"] = td7_figures(args, obs_dim, act_dim, train, log)

    if args.buffer_rss:
        log("replay buffer RSS")
        results["buffer"] = run_one("buffer", args)
    if args.seeds_parallel > 0:
        k = args.seeds_parallel
        if k > len(os.sched_getaffinity(0)):
            print(f"warning: {k} processes on {len(os.sched_getaffinity(0))} cores", file=sys.stderr)
        for dtype in args.dtypes:
            results["parallel_" + td3_key(dtype)] = parallel_seeds(args, dtype, train, log)

    results["total_seconds"] = time.perf_counter() - t_begin
    mach, vers = machine(), versions()
    print()
    print(table(results, args))
    print()
    print(
        f"machine: {mach['cpu']}, {mach['usable_cores']} usable of {mach['logical_cores']} logical cores, "
        f"{mach['memory_gb']} GB, load average {load:.2f} at the start, {mach['load_avg_1m']:.2f} at the end"
    )
    print("versions: " + ", ".join(f"{k} {v}" for k, v in vers.items()))
    print(f"took {results['total_seconds']:.0f} s; reproduce: {command}")
    fractions = [v for k, v in results.items() if k.startswith(("update_fraction", "train_fraction"))]
    if any(f > 1 for f in fractions):
        print("note: a fraction above 100 % means the matmul timings were disturbed (busy machine?)")
    if args.json:
        internal = ("worker", "result", "seed", "cpu", "barrier", "parties", "json", "dtype", "overlap")
        settings = {k: v for k, v in vars(args).items() if k not in internal}
        settings["variants"] = [v.key for v in args.variants]
        if ref is not None:
            settings["td7_reference"] = ref.name
        payload = {"command": command, "settings": settings, "machine": mach, "versions": vers, **results}
        args.json.write_text(json.dumps(payload, indent=2, default=str) + "\n")
        print(f"wrote {args.json}")
    return 0
