"""Every peer side by side in one command: trulyppo vs Stable-Baselines3, Sample Factory, RLlib
(and CleanRL when it can run), steady env steps/s, CPU per sample and the machine's load per run.

Systems (``--systems``, comma-separated keys; default: all):

- ``sync``, ``async``: ``trulyppo train`` with the paper's config (Hopper-v5, 2 actors x 1 env x
  1024 steps = 2048 samples per update, 10 epochs x 32 minibatches of 64), as bench_train.py;
- ``sb3``: Stable-Baselines3 PPO with the same config (bench_train.py's worker);
- ``sf``: Sample Factory 2.1.1 with its own MuJoCo defaults (``sf_examples.mujoco``: sync, 8 envs
  per worker in 2 splits, rollout 64, 2 epochs x 4 minibatches of 1024 = 4096 samples per
  iteration, lr 0.00295, grad-norm 3.5, vf 1.3, KL loss 0.1) on 2 workers (this machine's cores;
  SF's default is 8), Hopper-v4 (its gymnasium 0.29 has no v5);
- ``sf-paper``: Sample Factory with the paper's config as far as it can express it: 2 workers x
  1 env, 2048 samples per iteration, 10 epochs x 32 minibatches of 64, lr 3e-4 constant,
  grad-norm 0.5, vf 0.5, value clip 0.2, no KL loss, shuffled minibatches, but rollout 64
  instead of 1024: SF builds a minibatch out of whole rollouts (``batch_size // rollout``
  trajectories), so rollout 1024 with minibatches of 64 makes 0 trajectories per minibatch (sync:
  an assertion in RolloutWorker; async: every training batch is "an entire batch of invalid
  data", nothing is trained and the run never ends). GAE then bootstraps every 64 steps instead
  of every 1024;
- ``trulyppo-sf``, ``trulyppo-sf-async``: ``trulyppo train`` with Sample Factory's MuJoCo config
  (Hopper-v4, 2 actors x 8 envs x 256 steps = 4096 samples per update, 2 epochs x 4 minibatches
  of 1024, lr 0.00295 annealed, grad-norm 3.5, vf 1.3), sync (as SF's defaults) and async;
- ``rllib``: RLlib PPO on the new API stack (RLModule/Learner + EnvRunner/ConnectorV2, Ray
  2.61's default), bench_train.py's worker run with the RLlib venv's python: 2 env runners x 1
  env x 1024, train batch 2048, minibatch 64, 10 epochs, MeanStdFilter; its own private local
  Ray (RAY_ADDRESS=local, RAY_TMPDIR in a fresh directory, token auth);
- ``cleanrl``: CleanRL's ``ppo_continuous_action.py`` as the cleanrl 1.2.0 wheel ships it (no
  repository), with its own defaults, which are the paper's config on 1 env: 1 env x 2048 steps,
  10 epochs x 32 minibatches of 64, lr 3e-4 (annealed), clipped value loss, obs + reward
  normalisation; Hopper-v4 (gymnasium 0.29, which its vector-env API needs), CPU.

Sample Factory, RLlib and CleanRL run in their own virtualenvs (``scripts/setup-peers.sh``,
default ``.venv-peers/<name>``; ``--sf-python``, ``--rllib-python``, ``--cleanrl-python``), since
their pins conflict with the project's (SF: numpy<2, gymnasium<1.0; RLlib: gymnasium==1.2.2;
CleanRL: gymnasium<1.0). A peer whose python is missing gets a row "not installed: run
scripts/setup-peers.sh".

Steady state: trulyppo from updates.jsonl after ``--warmup`` updates; SB3 and RLlib from their
iteration clocks after ``--warmup`` iterations (bench_train.run_baseline); CleanRL from the time
each ``SPS:`` line (printed after every update) reaches the worker; Sample Factory from its
own report, the ``Fps is ... Total num frames: N`` line its runner logs every 5 s: the frames
between the first report at or past ``--warmup`` iterations' frames (never the first report) and
the last report, over the time between them (the log's millisecond timestamps). SF counts frames
in whole batches, so its runs are longer: ``--sf-steps`` (default 4 x ``--steps``) for the SF
config's rows; ``sf-paper`` is slow and uses ``--steps``.

Usage: ``python benchmarks/bench_peers.py [--repeats 2] [--steps 40960] [--json FILE]``
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bench_train as BT

PEERS_DIR = C.ROOT / ".venv-peers"
SETUP = "scripts/setup-peers.sh"
NOT_INSTALLED = f"not installed: run {SETUP}"
#: Sample Factory's MuJoCo defaults that matter here (sf_examples/mujoco/mujoco_params.py)
SF_BATCH = 4096  # num_batches_per_epoch 4 x batch_size 1024
SF_PAPER = [
    "--num_envs_per_worker=1",
    "--worker_num_splits=1",  # double buffering needs >= 2 envs per worker
    "--rollout=64",  # not 1024: see the module docstring
    "--batch_size=64",
    "--num_batches_per_epoch=32",
    "--num_epochs=10",
    "--shuffle_minibatches=True",
    "--learning_rate=0.0003",
    "--lr_schedule=constant",
    "--max_grad_norm=0.5",
    "--value_loss_coeff=0.5",
    "--ppo_clip_value=0.2",
    "--kl_loss_coeff=0.0",
]
#: trulyppo train flags for Sample Factory's MuJoCo config (2 actors x 8 envs x 256 steps)
TRULYPPO_SF: dict[str, Any] = {
    "env_id": "Hopper-v4",
    "actors": 2,
    "envs_per_actor": 8,
    "steps_per_env": SF_BATCH // 16,
    "extra": (
        "--epochs",
        "2",
        "--minibatches",
        "4",
        "--lr",
        "0.00295",
        "--anneal-lr",
        "--max-grad-norm",
        "3.5",
        "--vf-coef",
        "1.3",
    ),
}
SF_REPORT = re.compile(
    r"\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3})\]\[\d+\] Fps is .*?"
    r"Total num frames: (\d+)\..*?Samples: (\d+)"
)
SF_RETURN = re.compile(r"Avg episode reward: \[\(0, '([-0-9.e+]+)'\)\]")
CLEANRL_RETURN = re.compile(r"episodic_return=\[?([-0-9.e+]+)")
ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass(frozen=True)
class System:
    key: str
    label: str
    env: str
    config: str
    peer: str | None = None  # the venv it needs (None: the project's)
    budget: str = "steps"  # which step budget: "steps" or "sf_steps"


SYSTEMS = [
    System("sync", "trulyppo sync", "Hopper-v5", "paper: 2x1 env x 1024, 10x32 mb of 64"),
    System("async", "trulyppo async", "Hopper-v5", "paper: 2x1 env x 1024, 10x32 mb of 64"),
    System("sb3", "SB3 PPO", "Hopper-v5", "paper: 2 envs x 1024, 10x32 mb of 64"),
    System(
        "rllib",
        "RLlib PPO (new stack)",
        "Hopper-v5",
        "paper: 2 runners x 1024, 10 ep, mb 64",
        "rllib",
    ),
    System(
        "sf",
        "Sample Factory",
        "Hopper-v4",
        "SF: 2x8 envs, rollout 64, 2x4 mb of 1024",
        "sf",
        "sf_steps",
    ),
    System(
        "sf-paper", "Sample Factory", "Hopper-v4", "paper*: 2x1 env, rollout 64, 10x32 mb", "sf"
    ),
    System(
        "trulyppo-sf",
        "trulyppo sync",
        "Hopper-v4",
        "SF: 2x8 envs x 256, 2x4 mb of 1024",
        None,
        "sf_steps",
    ),
    System(
        "trulyppo-sf-async",
        "trulyppo async",
        "Hopper-v4",
        "SF: 2x8 envs x 256, 2x4 mb of 1024",
        None,
        "sf_steps",
    ),
    System(
        "cleanrl",
        "CleanRL PPO",
        "Hopper-v4",
        "paper (its defaults): 1 env x 2048, 10x32",
        "cleanrl",
    ),
]
BY_KEY = {s.key: s for s in SYSTEMS}


# --------------------------------------------------------------------------------------------
# Sample Factory: its own training script, steady state from its periodic report
# --------------------------------------------------------------------------------------------
def sf_reports(log_text: str) -> list[tuple[float, int, int]]:
    """(unix time, total frames, learner samples) of every ``Fps is ...`` report of SF's runner
    (its log's timestamps are local time with milliseconds)."""
    out = []
    for m in SF_REPORT.finditer(ANSI.sub("", log_text)):
        t = time.mktime(time.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")) + int(m.group(2)) / 1e3
        out.append((t, int(m.group(3)), int(m.group(4))))
    return out


def sf_window_start(reports: list[tuple[float, int, int]], warmup_frames: int) -> int:
    """Index of the report that opens SF's steady window: the first one (never the very first,
    whose rate SF itself prints as nan) with at least ``warmup_frames`` frames; -1: none."""
    return next((i for i, r in enumerate(reports) if i >= 1 and r[1] >= warmup_frames), -1)


def marks_result(
    rc: int,
    t_launch: float,
    wall: float,
    sampler: C.ProcSampler | None,
    log_path: Path,
    times: list[float],
    cum: list[int],
    k: int,
) -> dict[str, Any]:
    """A peer run's figures from (unix time, cumulative env steps) marks that its own output
    gives; the steady window runs from mark ``k`` to the last mark."""
    ok = rc == 0 and 0 <= k < len(times) - 1
    res = C.process_result(ok, rc, wall, sampler, log_path)
    if not ok:
        return res
    sps, dt, n = C.steady_state(times, cum, k + 1)
    cpu = sampler.cpu_between(times[k], times[-1]) if sampler else math.nan
    res.update(
        {
            "steady_sps": sps,
            "steady_seconds": dt,
            "steady_updates": n,
            "steady_cpu_ms_per_2048": 1e3 * cpu / (cum[-1] - cum[k]) * C.PAPER_BATCH,
            "steady_cpu_cores": cpu / dt if dt else math.nan,
            "startup_s": times[k] - t_launch,
            "total_sps_incl_startup": cum[-1] / wall,
            "env_steps": cum[-1],
        }
    )
    return res


def run_sf(
    work: Path,
    name: str,
    python: str,
    steps: int,
    seed: int,
    warmup_frames: int,
    timeout: float,
    extra: list[str],
) -> dict[str, Any]:
    cmd = [
        python,
        "-m",
        "sf_examples.mujoco.train_mujoco",
        "--env=mujoco_hopper",
        f"--experiment={name}",
        f"--train_dir={work / 'sf-train'}",
        "--num_workers=2",
        f"--train_for_env_steps={steps}",
        f"--seed={seed}",
        "--device=cpu",
        "--with_wandb=False",
        *extra,
    ]
    log_path = work / f"{name}.log"
    rc, t_launch, wall, sampler = C.run_logged(cmd, log_path, timeout, C.bench_env())
    text = ANSI.sub("", C.tail(log_path, 10**8))
    reports = sf_reports(text)
    k = sf_window_start(reports, warmup_frames)
    times, frames = [r[0] for r in reports], [r[1] for r in reports]
    res = marks_result(rc, t_launch, wall, sampler, log_path, times, frames, k)
    returns = SF_RETURN.findall(text)
    res.update(
        reports=len(reports),
        invalid_batches=text.count("entire batch of invalid data"),
        learner_samples=reports[-1][2] if reports else 0,
        return_last=float(returns[-1]) if returns else math.nan,
    )
    return res


# --------------------------------------------------------------------------------------------
# CleanRL: its ppo_continuous_action.py from the cleanrl wheel, iteration ends from its output
# --------------------------------------------------------------------------------------------
def cleanrl_worker(steps: int, seed: int, out: str) -> None:
    """Runs in the CleanRL venv: CleanRL's ``ppo_continuous_action`` with its own defaults (1 env
    x 2048 steps, 10 epochs x 32 minibatches of 64, lr 3e-4 annealed, clipped value loss,
    observation and reward normalisation, clip 10) on Hopper-v4, CPU, and the time of every
    iteration end: the ``SPS:`` line the script prints after each update."""
    import subprocess

    cmd = [
        sys.executable,
        "-u",
        "-m",
        "cleanrl.ppo_continuous_action",
        "--env-id",
        "Hopper-v4",
        "--total-timesteps",
        str(steps),
        "--seed",
        str(seed),
        "--cuda",
        "False",
    ]
    ends: list[float] = []
    with subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=Path(out).parent
    ) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("SPS:"):
                ends.append(time.time())
            sys.stdout.write(line)
    Path(out).write_text(json.dumps({"returncode": proc.returncode, "iteration_end": ends}))
    if proc.returncode:
        sys.exit(proc.returncode)


def run_cleanrl(
    work: Path, name: str, python: str, steps: int, seed: int, warmup: int, timeout: float
) -> dict[str, Any]:
    out = work / f"{name}.json"
    cmd = [python, str(Path(__file__).resolve()), "--_cleanrl-worker", str(out)]
    cmd += ["--steps", str(steps), "--seed", str(seed)]
    env = C.bench_env()
    env["PYTHONPATH"] = project_path()
    log_path = work / f"{name}.log"
    rc, t_launch, wall, sampler = C.run_logged(cmd, log_path, timeout, env, cwd=work)
    ends = json.loads(out.read_text())["iteration_end"] if out.exists() else []
    cum = [(i + 1) * C.PAPER_BATCH for i in range(len(ends))]  # CleanRL's 1 env x 2048 steps
    res = marks_result(rc, t_launch, wall, sampler, log_path, ends, cum, max(1, warmup) - 1)
    returns = CLEANRL_RETURN.findall(C.tail(log_path, 10**8))
    res["return_last"] = float(returns[-1]) if returns else math.nan
    return res


def project_path() -> str:
    """PYTHONPATH for a benchmark module run by a peer venv's python: ``_common`` imports
    ``trulyppo.ports`` and ``trulyppo_learner.jsonl`` (standard library only)."""
    path = [C.ROOT / "src", C.ROOT / "services" / "learner", C.BENCH_DIR]
    return os.pathsep.join(str(p) for p in path)


# --------------------------------------------------------------------------------------------
# RLlib: bench_train's worker, started with the RLlib venv's python
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def peer_interpreter(python: str, env: dict[str, str]) -> Iterator[None]:
    """For one call of ``bench_train.run_baseline``, which starts ``sys.executable
    bench_train.py --_<kind>-worker`` with a copy of ``os.environ``: a peer venv's python and
    these extra variables instead (restored afterwards)."""
    saved_exe, saved_env = sys.executable, dict(os.environ)
    sys.executable = python
    os.environ.update(env)
    try:
        yield
    finally:
        sys.executable = saved_exe
        os.environ.clear()
        os.environ.update(saved_env)


def run_rllib(
    work: Path, name: str, python: str, steps: int, seed: int, warmup: int, timeout: float
) -> dict[str, Any]:
    """RLlib PPO via bench_train's worker in the RLlib venv. Its ``ray.init()`` gets no address,
    so RAY_ADDRESS=local makes it start a private local Ray (as address="local": never one that
    runs beside it) whose sockets, logs and session files live under a fresh RAY_TMPDIR; token
    authentication stays on. The project's sources are on PYTHONPATH for ``_common``'s imports
    (standard library only)."""
    ray_tmp = tempfile.mkdtemp(prefix="peers-ray-", dir="/tmp")  # short: unix socket paths
    env = {
        "PYTHONPATH": project_path(),
        "RAY_ADDRESS": "local",
        "RAY_TMPDIR": ray_tmp,
        "RAY_AUTH_MODE": "token",
    }
    try:
        with peer_interpreter(python, env):
            res = BT.run_baseline("rllib", work, name, steps, seed, warmup, timeout)
        # RLlib says so when PPO runs on the new API stack (RLModule/Learner, EnvRunner/
        # ConnectorV2), the default that bench_train's config relies on
        res["new_api_stack"] = "on the new API stack" in C.tail(work / f"{name}.log", 10**8)
        return res
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------------------------
def peer_python(args: argparse.Namespace, peer: str | None) -> str | None:
    """The python a system runs with (None: its venv is not installed)."""
    if peer is None:
        return sys.executable
    py = getattr(args, f"{peer}_python")
    return py if py and Path(py).exists() else None


def run_system(key: str, r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    sysm = BY_KEY[key]
    name = f"{key}-r{r}"
    py = peer_python(args, sysm.peer)
    assert py is not None
    steps = args.sf_steps if sysm.budget == "sf_steps" else args.steps
    if key in ("sync", "async"):
        return C.run_trulyppo(
            work, name, steps, key, args.warmup, args.timeout, seed=r, surrogate=args.surrogate
        )
    if key.startswith("trulyppo-sf"):
        mode = "async" if key.endswith("async") else "sync"
        return C.run_trulyppo(
            work,
            name,
            steps,
            mode,
            args.warmup,
            args.timeout,
            seed=r,
            surrogate=args.surrogate,
            **TRULYPPO_SF,
        )
    if key == "sb3":
        return BT.run_baseline("sb3", work, name, steps, r, args.warmup, args.timeout)
    if key == "rllib":
        return run_rllib(work, name, py, steps, r, args.warmup, args.timeout)
    if key == "cleanrl":
        return run_cleanrl(work, name, py, steps, r, args.warmup, args.timeout)
    if key == "sf":
        return run_sf(work, name, py, steps, r, args.warmup * SF_BATCH, args.timeout, [])
    if key == "sf-paper":
        return run_sf(work, name, py, steps, r, args.warmup * C.PAPER_BATCH, args.timeout, SF_PAPER)
    raise ValueError(key)


def benchmark(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    skipped: dict[str, str] = {}
    cases = []
    for key in args.systems:
        sysm = BY_KEY[key]
        if peer_python(args, sysm.peer) is None:
            skipped[key] = f"{NOT_INSTALLED} ({getattr(args, f'{sysm.peer}_python')} missing)"
        else:
            cases.append(key)
    runs: dict[str, list[dict[str, Any]]] = {c: [] for c in cases}
    for r, key in C.alternate(cases, args.repeats):
        other = C.wait_quiet(args.quiet_threshold, args.quiet_wait)
        load = C.load_average()
        sysm = BY_KEY[key]
        C.log(
            f"repeat {r + 1}/{args.repeats}: {sysm.label} [{sysm.config}] ({C.load_str()}; "
            f"other load {other:.2f} cores)"
        )
        res = run_system(key, r, args, work)
        res.update(load_before=list(load), other_load_cores_before=other)
        res["load_after"] = list(C.load_average())
        runs[key].append(res)
        if res["ok"]:
            C.log(
                f"  steady {res['steady_sps']:.0f} sps, start-up {res['startup_s']:.1f} s, "
                f"wall {res['process_wall_s']:.1f} s, others' cores "
                f"{res['other_cores_during']:.2f}"
            )
        else:
            C.log(f"  FAILED (rc {res.get('returncode')}):\n{res.get('log_tail', '')}")
    return {"cases": cases, "runs": runs, "skipped": skipped}


FIELDS = (
    "steady_sps",
    "startup_s",
    "process_wall_s",
    "total_sps_incl_startup",
    "steady_cpu_ms_per_2048",
    "steady_cpu_cores",
    "peak_rss_mb",
)


def summarise(res: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    rows: dict[str, dict[str, Any]] = {}
    for key in args.systems:
        sysm = BY_KEY[key]
        row: dict[str, Any] = {"label": sysm.label, "env": sysm.env, "config": sysm.config}
        if key in res["skipped"]:
            row["skipped"] = res["skipped"][key]
            rows[key] = row
            continue
        runs = res["runs"][key]
        ok = [r for r in runs if r["ok"]]
        row.update(runs_ok=len(ok), runs=len(runs))
        for k in FIELDS:
            row[k] = C.summary([r.get(k, math.nan) for r in ok])
        row["load"] = [r["load_before"][0] for r in runs]
        row["other_cores_during"] = [r.get("other_cores_during", math.nan) for r in runs]
        row["invalid_batches"] = [r.get("invalid_batches") for r in runs if "invalid_batches" in r]
        row["return_last"] = [r.get("return_last") for r in ok if r.get("return_last") is not None]
        rows[key] = row

    def med(key: str) -> float:
        return rows.get(key, {}).get("steady_sps", {}).get("median", math.nan)

    for row in rows.values():
        if "steady_sps" in row:
            row["vs_sb3"] = C.ratio(row["steady_sps"]["median"], med("sb3"))
            row["vs_async"] = C.ratio(row["steady_sps"]["median"], med("async"))
    pairs = {
        "trulyppo sync / SF, SF's config": C.ratio(med("trulyppo-sf"), med("sf")),
        "trulyppo async / SF, SF's config": C.ratio(med("trulyppo-sf-async"), med("sf")),
        "trulyppo sync / SF, paper config": C.ratio(med("sync"), med("sf-paper")),
        "trulyppo async / SF, paper config": C.ratio(med("async"), med("sf-paper")),
        "trulyppo async / RLlib": C.ratio(med("async"), med("rllib")),
    }
    return {
        "config": {
            "steps": args.steps,
            "sf_steps": args.sf_steps,
            "repeats": args.repeats,
            "warmup": args.warmup,
            "surrogate": args.surrogate,
            "systems": args.systems,
        },
        "rows": rows,
        "pairs": {k: v for k, v in pairs.items() if math.isfinite(v)},
        "raw": {
            k: [{f: v for f, v in r.items() if f != "rss_samples"} for r in runs]
            for k, runs in res["runs"].items()
        },
    }


def print_report(s: dict[str, Any]) -> None:
    cfg = s["config"]
    print(
        f"\npeers side by side: steady env steps/s after {cfg['warmup']} warm-up iterations, "
        f"median of {cfg['repeats']} alternated runs; {cfg['steps']} env steps per run "
        f"(SF's config: {cfg['sf_steps']}); trulyppo surrogate {cfg['surrogate']}"
    )
    print(f"({time.strftime('%Y-%m-%d %H:%M')}, nproc {C.CORES}, commit {C.git_commit()})\n")
    head = [
        "system",
        "env",
        "config",
        "steady sps",
        "min-max",
        "vs SB3",
        "vs trulyppo async",
        "start-up s",
        "CPU core-ms / 2048",
        "cores used",
        "load (1 min) per run",
        "others' cores per run",
    ]
    body = []
    notes = []
    for key, row in s["rows"].items():
        if "skipped" in row:
            why = row["skipped"].split(":")[0]  # "not run" / "not installed"
            body.append([row["label"], row["env"], row["config"], why, *["" for _ in head[4:]]])
            notes.append(f"{key}: {row['skipped']}")
            continue
        st = row["steady_sps"]
        ok = "" if row["runs_ok"] == row["runs"] else f" ({row['runs_ok']}/{row['runs']} ok)"
        body.append(
            [
                row["label"] + ok,
                row["env"],
                row["config"],
                C.fmt(st["median"]),
                f"{C.fmt(st['min'])}-{C.fmt(st['max'])}" if st["n"] else "n/a",
                C.fmt(row["vs_sb3"], ".2f", "x"),
                C.fmt(row["vs_async"], ".2f", "x"),
                C.fmt(row["startup_s"]["median"], ".1f"),
                C.fmt(row["steady_cpu_ms_per_2048"]["median"]),
                C.fmt(row["steady_cpu_cores"]["median"], ".2f"),
                "/".join(f"{x:.1f}" for x in row["load"]),
                "/".join(C.fmt(x, ".2f") for x in row["other_cores_during"]),
            ]
        )
        if key == "rllib" and not all(r.get("new_api_stack") for r in s["raw"][key]):
            notes.append("rllib: the log does not say PPO ran on the new API stack")
        if any(row.get("invalid_batches") or []):
            notes.append(f"{key}: 'entire batch of invalid data' {row['invalid_batches']} times")
    print(C.table(head, body))
    print(
        "\nsteady sps: trulyppo from updates.jsonl, SB3/RLlib from their iteration clocks, "
        "CleanRL from its per-update 'SPS:' lines, SF from its runner's 5-s 'Total num frames' "
        "reports; CPU = all processes of the run "
        "(learner, workers, Ray daemons) in the steady window; others' cores = what other "
        "users kept busy during the run. paper* = SF's rollout is 64, not 1024 (SF cannot "
        "build minibatches of 64 from rollouts of 1024)."
    )
    for k, v in s["pairs"].items():
        print(f"{k}: {C.fmt(v, '.2f', 'x')}")
    for n in notes:
        print(f"note: {n}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40960, help="env steps per paper-config run")
    p.add_argument(
        "--sf-steps",
        type=int,
        default=None,
        help="env steps per run of Sample Factory's config (default 4 x --steps)",
    )
    p.add_argument("--repeats", type=int, default=2, help="runs per system (median)")
    p.add_argument("--warmup", type=int, default=2, help="iterations excluded as start-up")
    p.add_argument(
        "--systems",
        default=",".join(s.key for s in SYSTEMS),
        help="comma-separated: " + ", ".join(s.key for s in SYSTEMS),
    )
    p.add_argument("--surrogate", default="truly-ppo", help="trulyppo surrogate")
    for peer in ("sf", "rllib", "cleanrl"):
        p.add_argument(
            f"--{peer}-python",
            default=str(PEERS_DIR / peer / "bin" / "python"),
            help=f"python of the {peer} venv ({SETUP})",
        )
    C.add_quiet_args(p)
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    p.add_argument("--json", metavar="FILE", default=None, help="also write results as JSON")
    p.add_argument("--work-dir", default=None, help="keep run dirs and logs here")
    p.add_argument("--_cleanrl-worker", dest="cleanrl_worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.cleanrl_worker:
        cleanrl_worker(args.steps, args.seed, args.cleanrl_worker)
        return 0
    args.systems = [k for k in args.systems.split(",") if k]
    unknown = [k for k in args.systems if k not in BY_KEY]
    if unknown:
        p.error(f"--systems: unknown {unknown}; known: {list(BY_KEY)}")
    args.sf_steps = args.sf_steps or 4 * args.steps
    if args.repeats < 1 or args.steps < (args.warmup + 2) * C.PAPER_BATCH:
        p.error("need --repeats >= 1 and --steps >= (warmup + 2) x 2048")
    with C.work_dir(args.work_dir, "bench_peers-") as work:
        s = summarise(benchmark(args, work), args)
    print_report(s)
    C.write_json(args.json, s)
    return 0


if __name__ == "__main__":
    os.chdir(C.ROOT)
    sys.exit(main())
