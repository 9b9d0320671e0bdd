"""td3 sweep on real Ray: a local 2x2 sweep and its summary, a killed worker, a killed driver, a cluster.

Every trial is Pendulum-v1 with tiny networks for 1500 steps (evaluations every 250, checkpoints every
500). Each test keeps Ray's files under a private RAY_TMPDIR and ends by killing exactly the Ray
processes that it started (found by that folder), never every Ray process of the machine.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from td3.sweeps.driver import unfinished
from td3.sweeps.trial import cores_held

pytestmark = [
    pytest.mark.needs_module("ray", 'the extra: pip install -e ".[sweep]"'),
    pytest.mark.xdist_group("ray"),  # one Ray instance at a time: these tests run on one worker
]

TESTS = Path(__file__).parent
SETS = {
    "hidden_sizes": (32, 32),
    "start_steps": 200,
    "batch_size": 32,
    "buffer_size": 5000,
    "eval_every": 250,
    "eval_episodes": 2,
    "checkpoint_every": 500,
}
STEPS = 1500
SET_ARGS = [
    x
    for k, v in SETS.items()
    for x in ("--set", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}")
]
SETTING = "fujimoto,critic_lr=0.0003"


# -- Ray processes started by one test, and only those ----------------------------------------------


def _procs() -> dict[int, tuple[int, bytes]]:
    """pid -> (parent pid, command line) of every process."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            out[int(d.name)] = (int(stat.rsplit(")", 1)[1].split()[1]), cmd)
    return out


def ray_pids(tag: str) -> list[int]:
    """Processes whose command line names ``tag`` (Ray's daemons name their session folder), and children."""
    procs = _procs()
    found = {pid for pid, (_, cmd) in procs.items() if tag.encode() in cmd and pid != os.getpid()}
    grew = True
    while grew:
        children = {pid for pid, (ppid, _) in procs.items() if ppid in found} - found
        grew = bool(children)
        found |= children
    return sorted(found)


def listening(pids: set[int]) -> set[str]:
    """The local addresses on which any of ``pids`` listens for TCP (``ss -ltnp``)."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    return {line.split()[3] for line in out.splitlines() if any(f"pid={pid}," in line for pid in pids)}


def descendants(pid: int) -> set[int]:
    procs = _procs()
    found = {pid}
    grew = True
    while grew:
        children = {p for p, (ppid, _) in procs.items() if ppid in found} - found
        grew = bool(children)
        found |= children
    return found


def kill_ray(tag: str) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in ray_pids(tag):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.time() + 10
        while ray_pids(tag) and time.time() < deadline:
            time.sleep(0.2)


@pytest.fixture
def ray_tmp() -> Iterator[str]:
    """A private, short RAY_TMPDIR (Ray's socket paths must stay under 108 characters)."""
    tag = tempfile.mkdtemp(prefix="td3ray", dir="/tmp")
    try:
        yield tag
    finally:
        kill_ray(tag)
        shutil.rmtree(tag, ignore_errors=True)


def env_for(ray_tmpdir: str) -> dict[str, str]:
    env = dict(os.environ)
    env["RAY_TMPDIR"] = ray_tmpdir
    env["RAY_USAGE_STATS_ENABLED"] = "0"  # tests send nothing anywhere
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), *filter(None, [env.get("PYTHONPATH")])])
    env.pop("RAY_ADDRESS", None)
    return env


def td3_sweep(args: list[str], env: dict[str, str], **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "td3.cli", "sweep", *args, "--quiet"], env=env, **kw)


# -- reading what a sweep wrote --------------------------------------------------------------------


def eval_rows(run_dir: Path, wall: bool = False) -> list[dict[str, str]]:
    with open(run_dir / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return rows if wall else [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def file_hashes(run_dir: Path) -> dict[str, str]:
    return {
        str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def tune_results(out: Path) -> dict[str, list[dict]]:
    """Tune's results (result.json) per run directory of the sweep."""
    found: dict[str, list[dict]] = {}
    for params in (out / "tune").glob("trial_*/params.json"):
        d = json.loads(params.read_text())["trial"]["dir"]
        lines = (params.parent / "result.json").read_text().splitlines()
        found.setdefault(d, []).extend(json.loads(line) for line in lines if line.strip())
    return found


def by_hand(out: Path, setting: str, seeds: list[int]) -> dict[str, float]:
    """The summary's numbers for one setting, straight from the eval.csv files."""
    from scipy import stats

    curves = []
    for s in seeds:
        rows = eval_rows(out / "Pendulum-v1" / setting / f"s{s}")
        curves.append({int(r["step"]): float(r["return_mean"]) for r in rows})
    steps = sorted(curves[0])
    table = np.array([[c[t] for t in steps] for c in curves])
    final = table[:, -1]
    half = stats.t.ppf(0.975, len(seeds) - 1) * final.std(ddof=1) / np.sqrt(len(seeds))
    mean_curve = table.mean(axis=0)
    return {
        "final_mean": final.mean(),
        "final_ci95_low": final.mean() - half,
        "final_ci95_high": final.mean() + half,
        "final_iqm": stats.trim_mean(final, 0.25),
        "best_mean": mean_curve.max(),
        "best_step": steps[int(mean_curve.argmax())],
    }


def summary_rows(out: Path) -> dict[tuple[str, str], dict[str, str]]:
    with open(out / "summary.csv", newline="") as f:
        return {(r["env"], r["setting"]): r for r in csv.DictReader(f)}


# -- the tests ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grid_sweep(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, object, float]]:
    """A 2-setting x 2-seed sweep on local Ray, through the Python API; (DIR, summary, seconds)."""
    from td3.sweeps.driver import sweep

    out = tmp_path_factory.mktemp("grid") / "sweep"
    tag = tempfile.mkdtemp(prefix="td3ray", dir="/tmp")
    saved = {
        k: os.environ.get(k) for k in ("RAY_TMPDIR", "PYTHONPATH", "RAY_ADDRESS", "RAY_USAGE_STATS_ENABLED")
    }
    os.environ.update(env_for(tag))
    os.environ.pop("RAY_ADDRESS", None)
    try:
        t0 = time.perf_counter()
        summary = sweep(
            "Pendulum-v1",
            seeds=[0, 1],
            sets=SETS,
            grid={"critic_lr": [3e-4, 1e-3]},
            steps=STEPS,
            out=out,
            cpus=2,
            quiet=True,
        )
        yield out, summary, time.perf_counter() - t0
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        kill_ray(tag)
        shutil.rmtree(tag, ignore_errors=True)


def test_grid_sweep_summary_equals_the_eval_files(grid_sweep) -> None:
    out, summary, seconds = grid_sweep
    settings = ["fujimoto,critic_lr=0.0003", "fujimoto,critic_lr=0.001"]
    runs = sorted(p.parent.relative_to(out).as_posix() for p in out.glob("Pendulum-v1/*/s*/config.json"))
    assert runs == [f"Pendulum-v1/{s}/s{seed}" for s in settings for seed in (0, 1)]
    for run in runs:
        status = json.loads((out / run / "status.json").read_text())
        assert status["status"] == "complete" and status["step"] == STEPS
        rows = eval_rows(out / run)
        assert [int(r["step"]) for r in rows] == list(range(0, STEPS + 1, 250))
    rows = summary_rows(out)
    assert list(rows) == [("Pendulum-v1", s) for s in settings]
    for setting, row in zip(settings, summary.rows, strict=True):
        expect = by_hand(out, setting, [0, 1])
        written = rows[("Pendulum-v1", setting)]
        assert (written["seeds"], written["seeds_done"], written["failed"], written["stopped_early"]) == (
            "2",
            "2",
            "0",
            "0",
        )
        for key, value in expect.items():
            assert float(written[key]) == pytest.approx(value, rel=1e-12), key
            assert row[key] == pytest.approx(value, rel=1e-12), key
        walls = [
            float(eval_rows(out / "Pendulum-v1" / setting / f"s{s}", wall=True)[-1]["wall_s"]) for s in (0, 1)
        ]
        assert float(written["wall_s_mean"]) == pytest.approx(np.mean(walls))
    print(f"2x2 sweep: {seconds:.1f} s")


def test_grid_sweep_trials_run_in_fresh_pinned_processes(grid_sweep) -> None:
    out, _, _ = grid_sweep
    results = tune_results(out)
    assert len(results) == 4
    pids = {d: {r["pid"] for r in rs} for d, rs in results.items()}
    assert all(len(p) == 1 for p in pids.values())
    assert len(set().union(*pids.values())) == 4  # never a reused worker: JAX starts after the pinning
    steps = {d: [r["step"] for r in rs] for d, rs in results.items()}
    assert all(s == list(range(0, STEPS + 1, 250)) for s in steps.values())  # every evaluation reported
    cores = {r["cores"] for rs in results.values() for r in rs}
    # Another sweep's trial holding a core (a long run beside the tests) leaves these trials one slot;
    # in CI nothing else runs, so there the check always holds.
    if len(os.sched_getaffinity(0)) >= 2 and not cores_held():
        assert all(c.isdigit() for c in cores) and len(cores) >= 2, cores  # one core each, two in use


def test_plot_draws_one_line_per_setting(grid_sweep, monkeypatch: pytest.MonkeyPatch) -> None:
    from td3.use import plot

    out, _, _ = grid_sweep
    drawn = []
    real = plot.curve
    monkeypatch.setattr(plot, "curve", lambda runs: drawn.append(real(runs)) or drawn[-1])
    plot.plot_runs([out], out / "curves.png")
    assert len(drawn) == 2 and all(c.seeds == [0, 1] and "95%" not in c.band for c in drawn)
    assert sorted("critic_lr=0.001" in c.setting for c in drawn) == [False, True]
    assert (out / "curves.png").stat().st_size > 10_000


def wait_for(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the sweep ended (exit {proc.returncode}) before {what}")
        if time.time() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def reported_pid(out: Path) -> int | None:
    try:
        results = tune_results(out)
    except (OSError, ValueError):
        return None
    pids = [r["pid"] for rs in results.values() for r in rs]
    return pids[-1] if pids else None


def status_of(run_dir: Path) -> str:
    try:
        return json.loads((run_dir / "status.json").read_text())["status"]
    except (OSError, ValueError, KeyError):
        return ""


def test_killed_worker_restarts_from_its_checkpoint(grid_sweep, ray_tmp: str, tmp_path: Path) -> None:
    ref, _, _ = grid_sweep
    out = tmp_path / "sweep"
    run_dir = out / "Pendulum-v1" / SETTING / "s0"
    args = ["Pendulum-v1", "--seeds", "0", "--grid", "critic_lr=3e-4", *SET_ARGS, "--steps", str(STEPS)]
    driver = td3_sweep([*args, "--out", str(out), "--cpus", "1"], env_for(ray_tmp))
    try:
        wait_for(lambda: (run_dir / "checkpoints" / "latest").exists(), 240, "the first checkpoint", driver)
        wait_for(lambda: reported_pid(out) is not None, 60, "Tune's first result", driver)
        worker = reported_pid(out)  # the trial reports its process id with every result
        assert worker is not None and status_of(run_dir) == "running"
        os.kill(worker, signal.SIGKILL)
        assert driver.wait(timeout=240) == 0
    finally:
        if driver.poll() is None:
            driver.kill()
    assert status_of(run_dir) == "complete"
    assert eval_rows(run_dir) == eval_rows(ref / "Pendulum-v1" / SETTING / "s0")  # wall_s aside
    pids = {r["pid"] for r in tune_results(out)[f"Pendulum-v1/{SETTING}/s0"]}
    assert worker in pids and len(pids) == 2  # reported before the kill, and by its restart
    assert summary_rows(out)[("Pendulum-v1", SETTING)]["seeds_done"] == "1"


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["kill-9", "ctrl-c"])
def test_killed_driver_then_resume(sig: int, grid_sweep, ray_tmp: str, tmp_path: Path) -> None:
    # Ctrl-C: Tune stops the running trial as its scheduler would; it must stay resumable (seen once:
    # it read as stopped early, and --resume skipped it for good).
    ref, _, _ = grid_sweep
    out = tmp_path / "sweep"
    runs = [out / "Pendulum-v1" / SETTING / f"s{s}" for s in (0, 1)]
    args = ["Pendulum-v1", "--seeds", "0,1", "--grid", "critic_lr=3e-4", *SET_ARGS, "--steps", str(STEPS)]
    env = env_for(ray_tmp)
    driver = td3_sweep([*args, "--out", str(out), "--cpus", "1"], env)  # one trial at a time
    try:
        # Wait until one trial is complete and the other has a checkpoint but is not complete.
        def one_done_one_midway() -> bool:
            done = [status_of(r) == "complete" for r in runs]
            midway = [
                (r / "checkpoints" / "latest").exists() and not d for r, d in zip(runs, done, strict=True)
            ]
            return any(done) and any(midway)

        wait_for(one_done_one_midway, 300, "one trial done and one midway", driver)
        os.kill(driver.pid, sig)
        driver.wait(timeout=120)
    finally:
        if driver.poll() is None:
            driver.kill()
    finished = [r for r in runs if status_of(r) == "complete"]
    assert len(finished) == 1
    assert [t["dir"] for t in unfinished(out)] == [str(r.relative_to(out)) for r in runs if r not in finished]
    kill_ray(ray_tmp)  # whatever of the killed driver's local Ray outlived it
    # The worst a kill mid-upload does to Tune's own state (seen once: an empty search-state file):
    # every file of it torn. td3's files are the record, so the resume must not care.
    torn = [f for f in (out / "tune").rglob("*") if f.is_file()]
    assert any(f.name.startswith("experiment_state") for f in torn)
    for f in torn:
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    before = {r: file_hashes(r) for r in finished}
    resumed = td3_sweep(["--resume", str(out)], env)
    assert resumed.wait(timeout=300) == 0
    for r in finished:
        assert file_hashes(r) == before[r]  # the finished trial: same bytes
    for s, r in enumerate(runs):
        assert status_of(r) == "complete"
        assert eval_rows(r) == eval_rows(ref / "Pendulum-v1" / SETTING / f"s{s}")
    row = summary_rows(out)[("Pendulum-v1", SETTING)]
    assert row["seeds_done"] == "2" and row["failed"] == "0"
    assert float(row["final_mean"]) == pytest.approx(by_hand(ref, SETTING, [0, 1])["final_mean"], rel=1e-12)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cluster_by_address_and_a_trial_that_fails_on_its_own(
    grid_sweep, ray_tmp: str, tmp_path: Path
) -> None:
    ref, _, _ = grid_sweep
    # The cluster runs with Ray's token authentication (on by default since Ray 2.61), its token in a file of
    # the test's own, never the user's ~/.ray/auth_token.
    env = env_for(ray_tmp)
    token = tmp_path / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env["RAY_AUTH_TOKEN_PATH"] = str(token)
    port = free_port()
    ray = Path(sys.executable).with_name("ray")
    start = [str(ray), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port)]
    start += ["--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"]
    subprocess.run(start, env=env, check=True, capture_output=True, timeout=120)
    # Without the token, or with another one, the driver is refused in one line that says what to do.
    wrong = tmp_path / "wrong_token"
    wrong.write_text(secrets.token_hex(32))
    for path in (wrong, tmp_path / "no_token"):
        refused = tmp_path / f"refused_{path.name}"
        args = ["Pendulum-v1", "--seeds", "0", *SET_ARGS, "--steps", str(STEPS), "--out", str(refused)]
        args += ["--address", f"127.0.0.1:{port}"]
        result = subprocess.run(
            [sys.executable, "-m", "td3.cli", "sweep", *args, "--quiet"],
            env={**env, "RAY_AUTH_TOKEN_PATH": str(path)},
            capture_output=True,
            text=True,
            timeout=120,
        )
        errors = [line for line in result.stderr.splitlines() if line.startswith("td3: error: ")]
        assert result.returncode == 2 and len(errors) == 1, result.stderr
        assert "wants its token" in errors[0] and f"td3 sweep --resume {refused}" in errors[0]
        assert "Traceback" not in result.stderr and not (refused / "Pendulum-v1").exists()
    out = tmp_path / "sweep"
    args = ["Pendulum-v1", "sweep_envs:NanPoint-v0", "--seeds", "0", "--grid", "critic_lr=3e-4", *SET_ARGS]
    args += ["--steps", str(STEPS), "--out", str(out), "--address", f"127.0.0.1:{port}"]
    driver = td3_sweep(args, env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output, _ = driver.communicate(timeout=300)
    assert driver.returncode == 1, output  # one trial failed
    assert ray_pids(ray_tmp), "the cluster keeps running after the sweep: only its driver ended"
    run = out / "Pendulum-v1" / SETTING / "s0"
    assert eval_rows(run) == eval_rows(ref / "Pendulum-v1" / SETTING / "s0")
    rows = summary_rows(out)
    nan = rows[("sweep_envs:NanPoint-v0", SETTING)]
    assert (nan["seeds_done"], nan["failed"]) == ("0", "1")
    assert nan["failures"].startswith("s0: ") and "NaN" in nan["failures"] and "step 300" in nan["failures"]
    assert rows[("Pendulum-v1", SETTING)]["seeds_done"] == "1"
    kill_ray(ray_tmp)
    assert not ray_pids(ray_tmp)


def test_asha_stops_the_trailing_trial_and_the_summary_says_so(ray_tmp: str, tmp_path: Path) -> None:
    # Two toy envs whose every return is fixed (0 and -20). Asynchronous ASHA stops a trial at a rung only
    # against results already recorded there, so the -20 trial must reach its first rung after the 0 one:
    # both run at once (--cpus 2) and the -20 env is made only once the 0 trial is complete, whichever
    # order Tune starts them in (with one CPU and Tune's order the test once failed under load).
    out = tmp_path / "sweep"
    args = ["sweep_envs:Flat-v0", "sweep_envs:SunkAfter-v0", "--seeds", "0", *SET_ARGS, "--steps", str(STEPS)]
    args += ["--scheduler", "asha", "--out", str(out), "--cpus", "2"]
    env = env_for(ray_tmp)
    env["TD3_TEST_RUN_AFTER"] = str(out / "sweep_envs_Flat-v0" / "fujimoto" / "s0" / "status.json")
    driver = td3_sweep(args, env)
    # While it runs: a local sweep's Ray (driver, GCS, raylet, workers, agents) listens on loopback only.
    addresses: set[str] = set()
    deadline = time.time() + 900  # a guard against a hang: about 60 s on a quiet 2-core machine
    while driver.poll() is None and time.time() < deadline and shutil.which("ss"):
        with contextlib.suppress(subprocess.CalledProcessError):
            addresses |= listening(set(ray_pids(ray_tmp)) | descendants(driver.pid))
        time.sleep(1.0)
    assert driver.wait(timeout=max(1, deadline - time.time())) == 0
    if shutil.which("ss"):
        assert addresses, "no listening socket of the sweep's Ray was seen"
        exposed = {a for a in addresses if not a.startswith(("127.", "[::ffff:127.", "[::1]"))}
        assert not exposed, f"a local sweep's Ray listens beyond loopback: {sorted(exposed)}"
    rows = summary_rows(out)
    flat, sunk = rows[("sweep_envs:Flat-v0", "fujimoto")], rows[("sweep_envs:SunkAfter-v0", "fujimoto")]
    assert (flat["seeds_done"], flat["stopped_early"], float(flat["final_mean"])) == ("1", "0", 0.0)
    assert (sunk["seeds_done"], sunk["stopped_early"], sunk["failed"], sunk["final_mean"]) == (
        "0",
        "1",
        "0",
        "",
    )
    sunk_dir = out / "sweep_envs_SunkAfter-v0" / "fujimoto" / "s0"
    status = json.loads((sunk_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and "stopped early" in status["message"]
    assert status["step"] < STEPS and [float(r["return_mean"]) for r in eval_rows(sunk_dir)][-1] == -20.0
