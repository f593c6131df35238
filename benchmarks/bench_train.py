"""End-to-end training throughput: ``trulyppo train`` (sync and async) vs Stable-Baselines3 PPO
(and RLlib PPO when ``ray.rllib`` imports), same machine, same step budget, side by side.

Every system trains Hopper-v5 with the paper's configuration: 2 envs (trulyppo: 2 actors x 1
env) x 1024 steps = 2048 samples per update, 10 epochs x 32 minibatches of 64, Adam 3e-4,
gamma 0.99, GAE 0.95, clip 0.2, value clip 0.2, entropy 0, vf 0.5, grad-norm 0.5, separate
64x64 tanh policy and value MLPs, orthogonal init, log-std 0, observation + reward
normalisation (clip 10), one torch/BLAS thread per process, CPU. Each run is a fresh
subprocess; the runs alternate (the order rotates every repeat) and every figure is the median
over ``--repeats`` runs.

Measured per run:

- steady-state env steps/s: the first ``--warmup`` updates (start-up: imports, Ray, actor
  processes, first collections) are excluded; the rate is the steps of the remaining updates
  over their wall time (trulyppo: ``wall_time``/``env_steps`` of updates.jsonl; SB3/RLlib: a
  callback's clock at every iteration end);
- start-up: launch -> end of the last warm-up update; and the total wall time;
- the learner process's peak RSS (VmHWM from /proc, sampled every 0.5 s);
- the machine ceiling, measured alone in the same run (between the runs): Hopper-v5 env.step
  per core, one batched policy forward, one 2048-sample update of bench_update's fast engine;
  ``ceiling = cores * 2048 / (2048 * (env_step + inference) + update)`` (docs/performance.md).

``--leak-check`` instead runs ``trulyppo train`` for 200k steps per mode and samples the
learner's RSS every ~10 s: no leak = flat after warm-up.

Usage: ``python benchmarks/bench_train.py [--steps 40960] [--repeats 3] [--json FILE]``
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGET_SYNC = 3.0
TARGET_ASYNC = 5.0
N_STEPS = 1024
N_ENVS = 2


# --------------------------------------------------------------------------------------------
# Stable-Baselines3 worker (runs in its own subprocess)
# --------------------------------------------------------------------------------------------
def sb3_worker(steps: int, seed: int, out: str) -> None:
    t_import = time.time()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    from torch import nn

    torch.set_num_threads(1)
    t_setup = time.time()

    class Marks(BaseCallback):
        """Wall clock at every rollout start / end and at the end of training."""

        def __init__(self) -> None:
            super().__init__()
            self.rollout_start: list[float] = []
            self.rollout_end: list[float] = []
            self.end = math.nan

        def _on_rollout_start(self) -> None:
            self.rollout_start.append(time.time())

        def _on_rollout_end(self) -> None:
            self.rollout_end.append(time.time())

        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            self.end = time.time()

    venv = make_vec_env("Hopper-v5", n_envs=N_ENVS, seed=seed, vec_env_cls=DummyVecEnv)
    venv = VecNormalize(
        venv, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0, gamma=0.99
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=N_STEPS,
        batch_size=64,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        clip_range_vf=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs={
            "net_arch": {"pi": [64, 64], "vf": [64, 64]},
            "activation_fn": nn.Tanh,
            "ortho_init": True,
            "log_std_init": 0.0,
        },
        device="cpu",
        seed=seed,
        verbose=0,
    )
    marks = Marks()
    t_learn = time.time()
    model.learn(total_timesteps=steps, callback=marks)
    # iteration i ends when rollout i+1 starts (or at the end of training)
    ends = [*marks.rollout_start[1:], marks.end]
    train_s = [s - e for s, e in zip(ends, marks.rollout_end, strict=True)]
    collect_s = [e - s for s, e in zip(marks.rollout_start, marks.rollout_end, strict=True)]
    res = {
        "t_import": t_import,
        "t_setup": t_setup,
        "t_learn": t_learn,
        "iteration_end": ends,
        "steps_per_iteration": N_STEPS * N_ENVS,
        "collect_s": collect_s,
        "update_s": train_s,
        "num_timesteps": int(model.num_timesteps),
    }
    Path(out).write_text(json.dumps(res))


# --------------------------------------------------------------------------------------------
# RLlib worker (only when ray.rllib imports)
# --------------------------------------------------------------------------------------------
def rllib_available() -> tuple[bool, str]:
    try:
        import ray.rllib  # noqa: F401
    except Exception as e:  # an incomplete install raises anything on import
        return False, f"{type(e).__name__}: {e}"
    return True, ""


def rllib_worker(steps: int, seed: int, out: str) -> None:
    """RLlib PPO (new API stack), 2 env runners x 1 env x 1024 steps, the same
    hyperparameters; MeanStdFilter for observations (RLlib has no reward normaliser)."""
    t_import = time.time()
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.connectors.env_to_module import MeanStdFilter
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    t_setup = time.time()
    ray.init(
        num_cpus=C.CORES,
        include_dashboard=False,
        logging_level="WARNING",
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}},
    )
    config = (
        PPOConfig()
        .environment("Hopper-v5")
        .framework("torch")
        .env_runners(
            num_env_runners=N_ENVS,
            num_envs_per_env_runner=1,
            rollout_fragment_length=N_STEPS,
            env_to_module_connector=lambda env, spaces=None, device=None: MeanStdFilter(),
        )
        .training(
            train_batch_size_per_learner=N_STEPS * N_ENVS,
            minibatch_size=64,
            num_epochs=10,
            lr=3e-4,
            gamma=0.99,
            lambda_=0.95,
            clip_param=0.2,
            vf_clip_param=0.2,
            entropy_coeff=0.0,
            vf_loss_coeff=0.5,
            grad_clip=0.5,
            grad_clip_by="global_norm",
            use_kl_loss=False,
        )
        .rl_module(
            model_config=DefaultModelConfig(
                fcnet_hiddens=[64, 64], fcnet_activation="tanh", vf_share_layers=False
            )
        )
        .debugging(seed=seed)
    )
    algo = config.build_algo()
    t_learn = time.time()
    ends: list[float] = []
    cum: list[int] = []
    while not cum or cum[-1] < steps:
        result = algo.train()
        ends.append(time.time())
        lifetime = result.get("num_env_steps_sampled_lifetime")
        if lifetime is None:
            lifetime = result.get("env_runners", {}).get("num_env_steps_sampled_lifetime", 0)
        cum.append(int(lifetime))
    algo.stop()
    ray.shutdown()
    res = {
        "t_import": t_import,
        "t_setup": t_setup,
        "t_learn": t_learn,
        "iteration_end": ends,
        "cum_steps": cum,
    }
    Path(out).write_text(json.dumps(res))


def run_baseline(kind: str, work: Path, name: str, steps: int, seed: int, warmup: int,
                 timeout: float) -> dict[str, Any]:
    """One SB3/RLlib worker subprocess; steady-state figures from its iteration marks."""
    out = work / f"{name}.json"
    cmd = [sys.executable, __file__, f"--_{kind}-worker", str(out), "--steps", str(steps),
           "--seed", str(seed)]
    rc, t_launch, wall, sampler = C.run_logged(cmd, work / f"{name}.log", timeout, C.bench_env())
    res: dict[str, Any] = {
        "ok": rc == 0 and out.exists(),
        "returncode": rc,
        "process_wall_s": wall,
        "peak_rss_mb": sampler.peak_mb if sampler else math.nan,
    }
    if not res["ok"]:
        res["log_tail"] = C.tail(work / f"{name}.log")
        return res
    d = json.loads(out.read_text())
    ends = d["iteration_end"]
    if "cum_steps" in d:
        cum = d["cum_steps"]
    else:
        cum = [(i + 1) * d["steps_per_iteration"] for i in range(len(ends))]
    sps, dt, n = C.steady_state(ends, cum, warmup)
    w = min(max(1, warmup), len(ends))
    res.update(
        {
            "steady_sps": sps,
            "steady_seconds": dt,
            "steady_updates": n,
            "updates": len(ends),
            "init_s": d["t_learn"] - t_launch,
            "startup_s": ends[w - 1] - t_launch,
            "total_sps_incl_startup": cum[-1] / wall,
            "env_steps": cum[-1],
        }
    )
    if "update_s" in d:
        res["update_s"] = C.median(d["update_s"][w:])
        res["collect_s"] = C.median(d["collect_s"][w:])
    return res


# --------------------------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------------------------
def label(case: str) -> str:
    return {
        "sync": "trulyppo sync",
        "async": "trulyppo async",
        "sb3": "SB3 PPO",
        "rllib": "RLlib PPO",
        "ceiling": "ceiling probes",
    }[case]


def run_case(case: str, r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    name = f"{case}-r{r}"
    if case in ("sync", "async"):
        return C.run_trulyppo(
            work, name, args.steps, case, args.warmup, args.timeout, seed=r,
            surrogate=args.surrogate,
        )
    if case == "ceiling":
        c = C.measure_ceiling(update_repeats=3, env_seconds=2.0)
        return {"ok": True, "ceiling": c}
    return run_baseline(case, work, name, args.steps, r, args.warmup, args.timeout)


def benchmark(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    cases = [m for m in args.modes]
    notes: list[str] = []
    if "sb3" in args.baselines:
        cases.append("sb3")
    if "rllib" in args.baselines:
        ok, why = rllib_available()
        if ok:
            cases.append("rllib")
        else:
            notes.append(f"RLlib PPO skipped: ray.rllib does not import ({why})")
    cases.append("ceiling")
    runs: dict[str, list[dict[str, Any]]] = {c: [] for c in cases}
    for r, case in C.alternate(cases, args.repeats):
        load = C.load_average()
        C.log(f"repeat {r + 1}/{args.repeats}: {label(case)} ({C.load_str()})")
        res = run_case(case, r, args, work)
        res["load_before"] = list(load)
        res["load_after"] = list(C.load_average())
        runs[case].append(res)
        if not res["ok"]:
            C.log(f"  FAILED (rc {res.get('returncode')}):\n{res.get('log_tail', '')}")
        elif case == "ceiling":
            c = res["ceiling"]
            C.log(f"  env.step {1e6 * c.env_step_s:.0f} us, inference {1e6 * c.inference_s:.1f} "
                  f"us, update {c.update_s:.3f} s -> ceiling {c.sps:.0f} sps")
        else:
            C.log(f"  steady {res['steady_sps']:.0f} sps, start-up {res['startup_s']:.1f} s, "
                  f"wall {res['process_wall_s']:.1f} s, peak RSS {res['peak_rss_mb']:.0f} MB")
    return {"cases": cases, "runs": runs, "notes": notes}


def summarise(res: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    runs = res["runs"]
    ceil = C.ceiling_from_samples([r["ceiling"] for r in runs["ceiling"] if r["ok"]])
    rows: dict[str, dict[str, Any]] = {}
    for case in res["cases"]:
        if case == "ceiling":
            continue
        ok = [r for r in runs[case] if r["ok"]]
        row: dict[str, Any] = {"label": label(case), "runs_ok": len(ok), "runs": len(runs[case])}
        for k in ("steady_sps", "startup_s", "init_s", "process_wall_s",
                  "total_sps_incl_startup", "update_s", "collect_s", "peak_rss_mb"):
            row[k] = C.summary([r.get(k, math.nan) for r in ok])
        row["load"] = [r["load_before"][0] for r in runs[case]]
        rows[case] = row
    sb3 = rows.get("sb3", {}).get("steady_sps", {}).get("median", math.nan)
    for case, row in rows.items():
        row["vs_sb3"] = C.ratio(row["steady_sps"]["median"], sb3)
        row["share_of_ceiling"] = C.ratio(row["steady_sps"]["median"], ceil.sps)
    targets = []
    if "sync" in rows:
        v = rows["sync"]["vs_sb3"]
        targets.append({"target": f"sync >= {TARGET_SYNC:g}x SB3", "value": v,
                        "verdict": C.verdict(v, TARGET_SYNC)})
    if "async" in rows:
        v = rows["async"]["vs_sb3"]
        targets.append({"target": f"async >= {TARGET_ASYNC:g}x SB3", "value": v,
                        "verdict": C.verdict(v, TARGET_ASYNC)})
    return {
        "config": {
            "env": "Hopper-v5", "steps_per_run": args.steps, "repeats": args.repeats,
            "warmup_updates": args.warmup, "surrogate": args.surrogate,
            "batch": C.PAPER_BATCH, "epochs": 10, "minibatches": 32,
        },
        "rows": rows,
        "ceiling": ceil.as_dict(),
        "ceiling_samples": [r["ceiling"].as_dict() for r in runs["ceiling"] if r["ok"]],
        "targets": targets,
        "notes": res["notes"],
        "raw": {c: [{k: v for k, v in r.items() if k not in ("ceiling", "rss_samples")}
                    for r in runs[c]] for c in res["cases"] if c != "ceiling"},
    }


def print_report(s: dict[str, Any]) -> None:
    cfg = s["config"]
    print(
        f"\nend-to-end training throughput, {cfg['env']}, paper config (2 x 1024 steps = "
        f"{cfg['batch']} samples/update, {cfg['epochs']} epochs x {cfg['minibatches']} "
        f"minibatches of 64), {cfg['steps_per_run']} env steps per run, median of "
        f"{cfg['repeats']} alternated runs, first {cfg['warmup_updates']} updates excluded "
        f"(start-up); trulyppo surrogate {cfg['surrogate']}"
    )
    print(f"({time.strftime('%Y-%m-%d %H:%M')}, nproc {C.CORES}, commit {C.git_commit()})\n")
    head = ["system", "steady sps", "min-max", "vs SB3", "of ceiling", "start-up s",
            "wall s", "sps incl start-up", "update s", "collect s", "peak RSS MB", "load"]
    body = []
    for row in s["rows"].values():
        st = row["steady_sps"]
        body.append([
            row["label"] + ("" if row["runs_ok"] == row["runs"] else
                            f" ({row['runs_ok']}/{row['runs']} ok)"),
            C.fmt(st["median"]),
            f"{C.fmt(st['min'])}-{C.fmt(st['max'])}",
            C.fmt(row["vs_sb3"], ".2f") + "x",
            C.fmt(100 * row["share_of_ceiling"], ".0f") + "%",
            C.fmt(row["startup_s"]["median"], ".1f"),
            C.fmt(row["process_wall_s"]["median"], ".1f"),
            C.fmt(row["total_sps_incl_startup"]["median"]),
            C.fmt(row["update_s"]["median"], ".3f"),
            C.fmt(row["collect_s"]["median"], ".3f"),
            C.fmt(row["peak_rss_mb"]["median"]),
            "/".join(f"{x:.1f}" for x in row["load"]),
        ])
    print(C.table(head, body))
    c = s["ceiling"]
    print(
        f"\nmachine ceiling (parts measured alone, medians of {len(s['ceiling_samples'])}): "
        f"Hopper-v5 env.step {c['env_step_us']:.0f} us ({c['env_steps_per_s_per_core']:.0f}/s "
        f"per core), batched policy step {c['inference_us']:.1f} us, one 2048-sample update "
        f"{c['update_s']:.3f} s\n  -> {c['work_core_s_per_batch']:.3f} core-s per 2048 samples;"
        f" {c['cores']}-core ceiling {c['ceiling_sps']:.0f} env steps/s with perfect overlap "
        f"(sync, update not overlapped: {c['sync_ceiling_sps']:.0f})"
    )
    print(
        "  update s / collect s: trulyppo from updates.jsonl (collect = learner waiting for "
        "the batch); SB3 from its callback (train() / collect_rollouts())"
    )
    for t in s["targets"]:
        print(f"target {t['target']}: {t['verdict']} ({C.fmt(t['value'], '.2f')}x)")
    for n in s["notes"]:
        print(f"note: {n}")


# --------------------------------------------------------------------------------------------
# leak check
# --------------------------------------------------------------------------------------------
def leak_check(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"steps": args.leak_steps, "period_s": args.leak_period, "modes": {}}
    for mode in args.modes:
        C.log(f"leak check: trulyppo {mode}, {args.leak_steps} steps ({C.load_str()})")
        run_dir = work / f"leak-{mode}"
        cmd = C.trulyppo_train_cmd(run_dir, f"leak-{mode}", args.leak_steps, mode,
                                   surrogate=args.surrogate)
        rc, _t, wall, sampler = C.run_logged(
            cmd, work / f"leak-{mode}.log", args.timeout * 10, C.bench_env(),
            sample_rss=args.leak_period,
        )
        assert sampler is not None
        samples = sampler.samples
        t0 = samples[0][0] if samples else 0.0
        pts = [(t - t0, mb) for t, mb in samples]
        # warm-up: the first quarter of the run (imports, Ray, allocator growth)
        post = [p for p in pts if p[0] >= 0.25 * wall]
        growth = post[-1][1] - post[0][1] if len(post) >= 2 else math.nan
        slope = math.nan
        if len(post) >= 3:
            import numpy as np

            x = np.array([p[0] for p in post])
            y = np.array([p[1] for p in post])
            slope = float(np.polyfit(x, y, 1)[0]) * 60.0  # MB per minute
        base = post[0][1] if post else math.nan
        flat = math.isfinite(growth) and growth <= max(10.0, 0.03 * base)
        recs = C.read_updates(run_dir)
        res = {
            "ok": rc == 0,
            "wall_s": wall,
            "updates": len(recs),
            "peak_rss_mb": sampler.peak_mb,
            "rss_after_warmup_mb": base,
            "rss_end_mb": post[-1][1] if post else math.nan,
            "growth_after_warmup_mb": growth,
            "slope_mb_per_min": slope,
            "flat": flat,
            "samples": pts,
        }
        out["modes"][mode] = res
        print(
            f"leak check trulyppo {mode}: {len(recs)} updates in {wall:.0f} s, RSS after warm-up "
            f"{base:.0f} MB -> end {res['rss_end_mb']:.0f} MB (growth {growth:+.1f} MB, slope "
            f"{slope:+.2f} MB/min over {len(post)} samples every {args.leak_period:g} s), peak "
            f"{sampler.peak_mb:.0f} MB: {'flat (no leak)' if flat else 'GROWING'}"
        )
        print("  RSS samples (s, MB): " + ", ".join(f"{t:.0f}:{m:.0f}" for t, m in pts))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40960, help="env steps per run (all systems)")
    p.add_argument("--repeats", type=int, default=3, help="runs per system (median)")
    p.add_argument("--warmup", type=int, default=2, help="updates excluded as start-up")
    p.add_argument("--modes", default="sync,async", help="trulyppo modes, comma-separated")
    p.add_argument("--baselines", default="sb3,rllib", help="sb3,rllib or a subset ('' = none)")
    p.add_argument("--surrogate", default="truly-ppo", help="trulyppo surrogate")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    p.add_argument("--json", metavar="FILE", default=None, help="also write results as JSON")
    p.add_argument("--work-dir", default=None, help="keep run dirs and logs here")
    p.add_argument("--leak-check", action="store_true",
                   help="instead: --leak-steps per mode, learner RSS every --leak-period s")
    p.add_argument("--leak-steps", type=int, default=200_000)
    p.add_argument("--leak-period", type=float, default=10.0)
    p.add_argument("--_sb3-worker", dest="sb3_worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--_rllib-worker", dest="rllib_worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sb3_worker:
        sb3_worker(args.steps, args.seed, args.sb3_worker)
        return 0
    if args.rllib_worker:
        rllib_worker(args.steps, args.seed, args.rllib_worker)
        return 0
    args.modes = [m for m in args.modes.split(",") if m]
    args.baselines = [b for b in args.baselines.split(",") if b]
    if any(m not in ("sync", "async") for m in args.modes):
        p.error("--modes: sync and/or async")
    if args.repeats < 1 or args.steps < (args.warmup + 2) * C.PAPER_BATCH:
        p.error("need --repeats >= 1 and --steps >= (warmup + 2) x 2048")
    work = Path(args.work_dir) if args.work_dir else Path(tempfile.mkdtemp(prefix="bench_train-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if args.leak_check:
            res = leak_check(args, work)
            C.write_json(args.json, res)
            return 0 if all(m["ok"] for m in res["modes"].values()) else 1
        s = summarise(benchmark(args, work), args)
        print_report(s)
        C.write_json(args.json, s)
        return 0
    finally:
        if not args.work_dir:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    os.chdir(C.ROOT)
    sys.exit(main())
