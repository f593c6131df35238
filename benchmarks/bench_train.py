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
import logging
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
def sb3_worker(
    steps: int,
    seed: int,
    out: str,
    *,
    env_id: str = "Hopper-v5",
    n_envs: int = N_ENVS,
    n_steps: int = N_STEPS,
    batch_size: int = 64,
    log_std_init: float = 0.0,
    vec_env: str = "dummy",
) -> None:
    """SB3 PPO with the paper's settings, its iteration marks written to ``out`` as JSON.

    The defaults are bench_train's Hopper-v5 setting; the keywords set other layouts (e.g.
    bench_humanoid's 64 envs x 1024 steps, minibatches of 1024, log-std -1.34). ``vec_env``:
    ``dummy`` (all envs stepped in this process, SB3's usual way on one machine) or
    ``subproc`` (``SubprocVecEnv``: one process per env)."""
    t_import = time.time()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize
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

    if vec_env not in ("dummy", "subproc"):
        raise ValueError(f"vec_env: dummy or subproc, not {vec_env!r}")
    vec_cls: type[DummyVecEnv] | type[SubprocVecEnv] = (
        DummyVecEnv if vec_env == "dummy" else SubprocVecEnv
    )
    venv = make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=vec_cls)
    venv = VecNormalize(
        venv, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0, gamma=0.99
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=batch_size,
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
            "log_std_init": log_std_init,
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
        "steps_per_iteration": n_steps * n_envs,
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
    ray_tmp = tempfile.mkdtemp(prefix="rllib-bench-", dir=os.environ.get("RAY_TMPDIR"))
    ray.init(
        address="local",  # its own runtime: never a cluster another user's `ray start` runs
        _temp_dir=ray_tmp,
        num_cpus=C.CORES,
        include_dashboard=False,
        logging_level=logging.WARNING,
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}},
    )

    def mean_std_filter(env: Any, spaces: Any = None, device: Any = None) -> Any:
        return MeanStdFilter()

    config = (
        PPOConfig()
        .environment("Hopper-v5")
        .framework("torch")
        .env_runners(
            num_env_runners=N_ENVS,
            num_envs_per_env_runner=1,
            rollout_fragment_length=N_STEPS,
            env_to_module_connector=mean_std_filter,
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
    shutil.rmtree(ray_tmp, ignore_errors=True)
    res = {
        "t_import": t_import,
        "t_setup": t_setup,
        "t_learn": t_learn,
        "iteration_end": ends,
        "cum_steps": cum,
    }
    Path(out).write_text(json.dumps(res))


def run_baseline(
    kind: str, work: Path, name: str, steps: int, seed: int, warmup: int, timeout: float
) -> dict[str, Any]:
    """One SB3/RLlib worker subprocess; steady-state figures from its iteration marks."""
    out = work / f"{name}.json"
    cmd = [
        sys.executable,
        __file__,
        f"--_{kind}-worker",
        str(out),
        "--steps",
        str(steps),
        "--seed",
        str(seed),
    ]
    rc, t_launch, wall, sampler = C.run_logged(cmd, work / f"{name}.log", timeout, C.bench_env())
    res = C.process_result(rc == 0 and out.exists(), rc, wall, sampler, work / f"{name}.log")
    if not res["ok"]:
        return res
    d = json.loads(out.read_text())
    ends = d["iteration_end"]
    if "cum_steps" in d:
        cum = d["cum_steps"]
    else:
        cum = [(i + 1) * d["steps_per_iteration"] for i in range(len(ends))]
    sps, dt, n = C.steady_state(ends, cum, warmup)
    w = min(max(1, warmup), len(ends))
    cpu = sampler.cpu_between(ends[w - 1], ends[-1]) if sampler else math.nan
    res["steady_cpu_ms_per_2048"] = 1e3 * cpu / (cum[-1] - cum[w - 1]) * C.PAPER_BATCH
    res["steady_cpu_cores"] = cpu / dt if dt else math.nan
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
    if case.endswith("@base"):
        return label(case[: -len("@base")]) + " (--base-src)"
    return {
        "sync": "trulyppo sync",
        "async": "trulyppo async",
        "sb3": "SB3 PPO",
        "rllib": "RLlib PPO",
        "ceiling": "ceiling probes",
    }[case]


def run_case(case: str, r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    name = f"{case.replace('@', '-')}-r{r}"
    mode, _, base = case.partition("@")
    if mode in ("sync", "async"):
        return C.run_trulyppo(
            work,
            name,
            args.steps,
            mode,
            args.warmup,
            args.timeout,
            src=args.base_src if base else None,
            seed=r,
            surrogate=args.surrogate,
        )
    if case == "ceiling":
        c = C.measure_ceiling(update_repeats=3, env_seconds=2.0)
        return {"ok": True, "ceiling": c}
    return run_baseline(case, work, name, args.steps, r, args.warmup, args.timeout)


def benchmark(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    cases = [m for m in args.modes]
    if args.base_src:
        cases += [f"{m}@base" for m in args.modes]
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
        other = C.wait_quiet(args.quiet_threshold, args.quiet_wait)
        load = C.load_average()
        C.log(
            f"repeat {r + 1}/{args.repeats}: {label(case)} ({C.load_str()}; other load "
            f"{other:.2f} cores)"
        )
        res = run_case(case, r, args, work)
        res["load_before"] = list(load)
        res["other_load_cores_before"] = other
        res["load_after"] = list(C.load_average())
        runs[case].append(res)
        if not res["ok"]:
            C.log(f"  FAILED (rc {res.get('returncode')}):\n{res.get('log_tail', '')}")
        elif case == "ceiling":
            c = res["ceiling"]
            C.log(
                f"  env.step {1e6 * c.env_step_s:.0f} us, inference {1e6 * c.inference_s:.1f} "
                f"us, update {c.update_s:.3f} s -> ceiling {c.sps:.0f} sps (env.step with both "
                f"cores stepping: {1e6 * c.env_step_pair_s:.0f} us -> {c.pair_sps:.0f})"
            )
        else:
            C.log(
                f"  steady {res['steady_sps']:.0f} sps, start-up {res['startup_s']:.1f} s, "
                f"wall {res['process_wall_s']:.1f} s, peak RSS {res['peak_rss_mb']:.0f} MB"
            )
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
        for k in (
            "steady_sps",
            "startup_s",
            "init_s",
            "process_wall_s",
            "total_sps_incl_startup",
            "update_s",
            "collect_s",
            "peak_rss_mb",
            "steady_cpu_ms_per_2048",
            "steady_cpu_cores",
        ):
            row[k] = C.summary([r.get(k, math.nan) for r in ok])
        row["load"] = [r["load_before"][0] for r in runs[case]]
        row["other_load_cores"] = [r["other_load_cores_before"] for r in runs[case]]
        row["other_cores_during"] = [r.get("other_cores_during", math.nan) for r in runs[case]]
        rows[case] = row
    sb3 = rows.get("sb3", {}).get("steady_sps", {}).get("median", math.nan)
    sb3_cpu = rows.get("sb3", {}).get("steady_cpu_ms_per_2048", {}).get("median", math.nan)
    for row in rows.values():
        row["vs_sb3"] = C.ratio(row["steady_sps"]["median"], sb3)
        row["cpu_vs_sb3"] = C.ratio(sb3_cpu, row["steady_cpu_ms_per_2048"]["median"])
        row["share_of_ceiling"] = C.ratio(row["steady_sps"]["median"], ceil.sps)
        row["share_of_pair_ceiling"] = C.ratio(row["steady_sps"]["median"], ceil.pair_sps)
    targets = []
    if "sync" in rows:
        v = rows["sync"]["vs_sb3"]
        targets.append(
            {
                "target": f"sync >= {TARGET_SYNC:g}x SB3",
                "value": v,
                "verdict": C.verdict(v, TARGET_SYNC),
            }
        )
    if "async" in rows:
        v = rows["async"]["vs_sb3"]
        targets.append(
            {
                "target": f"async >= {TARGET_ASYNC:g}x SB3",
                "value": v,
                "verdict": C.verdict(v, TARGET_ASYNC),
            }
        )
    vs_base = {
        m: C.ratio(rows[m]["steady_sps"]["median"], rows[f"{m}@base"]["steady_sps"]["median"])
        for m in ("sync", "async")
        if m in rows and f"{m}@base" in rows
    }
    return {
        "vs_base": vs_base,
        "base_src": args.base_src,
        "config": {
            "env": "Hopper-v5",
            "steps_per_run": args.steps,
            "repeats": args.repeats,
            "warmup_updates": args.warmup,
            "surrogate": args.surrogate,
            "batch": C.PAPER_BATCH,
            "epochs": 10,
            "minibatches": 32,
        },
        "rows": rows,
        "ceiling": ceil.as_dict(),
        "ceiling_samples": [r["ceiling"].as_dict() for r in runs["ceiling"] if r["ok"]],
        "targets": targets,
        "notes": res["notes"],
        "raw": {
            c: [
                {k: v for k, v in r.items() if k not in ("ceiling", "rss_samples")} for r in runs[c]
            ]
            for c in res["cases"]
            if c != "ceiling"
        },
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
    head = [
        "system",
        "steady sps",
        "min-max",
        "vs SB3",
        "of ceiling",
        "start-up s",
        "wall s",
        "sps incl start-up",
        "update s",
        "learner waits s",
    ]
    body = []
    for row in s["rows"].values():
        st = row["steady_sps"]
        ok = "" if row["runs_ok"] == row["runs"] else f" ({row['runs_ok']}/{row['runs']} ok)"
        body.append(
            [
                row["label"] + ok,
                C.fmt(st["median"]),
                f"{C.fmt(st['min'])}-{C.fmt(st['max'])}" if st["n"] else "n/a",
                C.fmt(row["vs_sb3"], ".2f", "x"),
                C.fmt(100 * row["share_of_ceiling"], ".0f", "%"),
                C.fmt(row["startup_s"]["median"], ".1f"),
                C.fmt(row["process_wall_s"]["median"], ".1f"),
                C.fmt(row["total_sps_incl_startup"]["median"]),
                C.fmt(row["update_s"]["median"], ".3f"),
                C.fmt(row["collect_s"]["median"], ".3f"),
            ]
        )
    print(C.table(head, body))
    print(
        "\nresources (steady state; CPU = all processes of the run: learner, actors, Ray "
        "daemons; others' cores = what other users of the machine kept busy meanwhile):"
    )
    head = [
        "system",
        "CPU core-ms / 2048 samples",
        "vs SB3 (CPU)",
        "cores used",
        "learner peak RSS MB",
        "load (1 min) per run",
        "others' cores per run",
    ]
    body = [
        [
            row["label"],
            C.fmt(row["steady_cpu_ms_per_2048"]["median"]),
            C.fmt(row["cpu_vs_sb3"], ".2f", "x"),
            C.fmt(row["steady_cpu_cores"]["median"], ".2f"),
            C.fmt(row["peak_rss_mb"]["median"]),
            "/".join(f"{x:.1f}" for x in row["load"]),
            "/".join(f"{x:.1f}" for x in row["other_cores_during"]),
        ]
        for row in s["rows"].values()
    ]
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
    shares = ", ".join(
        f"{label(k)} {C.fmt(100 * row['share_of_pair_ceiling'], '.0f', '%')}"
        for k, row in s["rows"].items()
        if k in ("sync", "async")
    )
    print(
        f"  with both cores stepping at once (one pinned process per core, started together) "
        f"env.step costs {c['env_step_pair_us']:.0f} us: ceiling {c['pair_ceiling_sps']:.0f} "
        f"env steps/s ({shares} of it); the share above uses the lone-core probe"
    )
    print(
        "  update s / collect s: trulyppo from updates.jsonl (collect = learner waiting for "
        "the batch); SB3 from its callback (train() / collect_rollouts())"
    )
    for m, v in s.get("vs_base", {}).items():
        print(f"trulyppo {m}: this tree / --base-src ({s['base_src']}) = {C.fmt(v, '.2f', 'x')}")
    for t in s["targets"]:
        print(f"target {t['target']}: {t['verdict']} ({C.fmt(t['value'], '.2f', 'x')})")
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
        cmd = C.trulyppo_train_cmd(
            run_dir, f"leak-{mode}", args.leak_steps, mode, surrogate=args.surrogate
        )
        rc, _t, wall, sampler = C.run_logged(
            cmd, work / f"leak-{mode}.log", args.timeout * 10, C.bench_env(), sample_rss=0.5
        )
        assert sampler is not None
        recs = C.read_updates(run_dir)
        cfg_path = run_dir / "config.yaml"
        if rc != 0 or not recs or not cfg_path.exists():
            print(f"leak check trulyppo {mode}: run failed (rc {rc})")
            out["modes"][mode] = {"ok": False, "log_tail": C.tail(work / f"leak-{mode}.log")}
            continue
        # warm-up: until the end of the warm-up updates (imports, Ray, actors, first batches)
        clock0 = cfg_path.stat().st_mtime
        w = min(max(1, args.warmup), len(recs)) - 1
        t_steady = clock0 + float(recs[w]["wall_time"])
        t_end = clock0 + float(recs[-1]["wall_time"])
        post = [(t, mb) for t, mb in sampler.samples if t_steady <= t <= t_end]
        growth = post[-1][1] - post[0][1] if len(post) >= 2 else math.nan
        slope = math.nan
        if len(post) >= 3:
            import numpy as np

            x = np.array([p[0] for p in post])
            y = np.array([p[1] for p in post])
            slope = float(np.polyfit(x - x[0], y, 1)[0]) * 60.0  # MB per minute
        base = post[0][1] if post else math.nan
        flat = math.isfinite(growth) and growth <= max(10.0, 0.03 * base)
        t0 = sampler.samples[0][0] if sampler.samples else 0.0
        every = [
            (t - t0, mb)
            for i, (t, mb) in enumerate(sampler.samples)
            if i % max(1, round(args.leak_period / 0.5)) == 0
        ]
        steady_steps = int(recs[-1]["env_steps"]) - int(recs[w]["env_steps"])
        res = {
            "ok": True,
            "wall_s": wall,
            "updates": len(recs),
            "steady_steps": steady_steps,
            "steady_seconds": t_end - t_steady,
            "peak_rss_mb": sampler.peak_mb,
            "rss_after_warmup_mb": base,
            "rss_end_mb": post[-1][1] if post else math.nan,
            "rss_max_after_warmup_mb": max((mb for _, mb in post), default=math.nan),
            "growth_after_warmup_mb": growth,
            "slope_mb_per_min": slope,
            "flat": flat,
            "samples_every_period": every,
        }
        out["modes"][mode] = res
        print(
            f"leak check trulyppo {mode}: {len(recs)} updates, {steady_steps} steps after "
            f"warm-up in {t_end - t_steady:.0f} s; learner RSS {base:.1f} MB -> "
            f"{res['rss_end_mb']:.1f} MB (growth {growth:+.1f} MB, max "
            f"{res['rss_max_after_warmup_mb']:.1f}, slope {slope:+.2f} MB/min over {len(post)} "
            f"samples 0.5 s apart), peak (VmHWM) {sampler.peak_mb:.1f} MB: "
            f"{'flat (no leak)' if flat else 'GROWING'}"
        )
        print(
            f"  RSS every {args.leak_period:g} s (s since launch: MB): "
            + ", ".join(f"{t:.0f}: {m:.1f}" for t, m in every)
        )
    return out


# --------------------------------------------------------------------------------------------
# profile: py-spy on the learner and the actors of a running sync run
# --------------------------------------------------------------------------------------------
#: (category, substrings: the first category with a frame containing one of them wins)
ACTOR_CATEGORIES: list[tuple[str, tuple[str, ...]]] = [
    ("encode chunk", ("encode_chunk (",)),
    ("publish chunk", ("TopicPublisher.put (",)),
    ("weights decode", ("decode_weights (",)),
    ("weights swap (NumpyPolicy build)", ("set_weights (",)),
    ("waiting for weights", ("wait_for_weights (", "_take_latest (")),
    ("simulation (env.step/reset)", ("gymnasium/",)),
    ("inference (policy forward + sampling)", ("trulyppo/policy.py",)),
    ("obs normalisation", ("_norm (trulyppo/rollout.py",)),
    ("collector bookkeeping", ("Collector.collect (",)),
]
LEARNER_CATEGORIES: list[tuple[str, tuple[str, ...]]] = [
    ("decode chunks", ("decode_chunk (",)),
    ("actor health check (ray.wait)", ("_check_actors (",)),
    ("waiting for chunks", ("BoundedInbox.get (", "_collect_sync (", "_collect_async (")),
    ("update", ("Updater.update (",)),
    ("batch prep (normalise, reward scale, GAE)", ("make_batch (",)),
    ("normaliser update", ("RunningMeanStd.update (",)),
    ("weights snapshot + encode", ("weights_message (", "encode_weights (")),
    ("weights publish", ("WeightsBroadcaster.publish (",)),
    ("run log", ("RunLoggers.log_update (",)),
]


def _classify(frames: list[str], cats: list[tuple[str, tuple[str, ...]]]) -> str:
    for name, keys in cats:
        if any(k in f for f in frames for k in keys):
            return name
    return "other"


def parse_pyspy(
    path: Path, main_marker: str, cats: list[tuple[str, tuple[str, ...]]]
) -> tuple[dict[str, int], dict[str, int]]:
    """A py-spy ``--threads --idle`` raw file -> (samples by category of the thread whose stack
    holds ``main_marker``, active samples of the other threads by their leaf-most trulyppo or
    library frame)."""
    main: dict[str, int] = {}
    others: dict[str, int] = {}
    for line in path.read_text(errors="replace").splitlines():
        stack, _, cnt = line.rpartition(" ")
        if not cnt.isdigit():
            continue
        frames = stack.split(";")
        n = int(cnt)
        if any(main_marker in f for f in frames):
            c = _classify(frames, cats)
            main[c] = main.get(c, 0) + n
        elif "on_sample (" in stack:
            others["zenoh receive callback (payload copy)"] = (
                others.get("zenoh receive callback (payload copy)", 0) + n
            )
    return main, others


def profile(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    import subprocess

    pyspy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(pyspy).exists():
        print("py-spy is not installed: pip install py-spy")
        return {}
    out_dir = Path(args.profile)
    out_dir.mkdir(parents=True, exist_ok=True)
    mode = args.modes[0]
    name = f"profile-{mode}"
    run_dir = work / name
    steps = args.profile_steps
    # the parts of the ceiling, measured alone just before the run (after it, Ray's teardown
    # would share the cores with the probes)
    ceiling = C.measure_ceiling()
    cmd = C.trulyppo_train_cmd(run_dir, name, steps, mode, surrogate=args.surrogate)
    logf = open(work / f"{name}.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        cmd, stdout=logf, stderr=subprocess.STDOUT, env=C.bench_env(), start_new_session=True
    )
    try:
        deadline = time.monotonic() + args.timeout
        while len(C.read_updates(run_dir)) < args.warmup + 1:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    "the run ended before steady state:\n" + C.tail(work / f"{name}.log")
                )
            time.sleep(0.2)
        tree = C.descendants(proc.pid)
        actors = [p for p in tree if "RolloutActor" in C.cmdline(p)]
        C.log(
            f"profiling learner {proc.pid} and actors {actors} for "
            f"{args.profile_seconds:g} s ({C.load_str()})"
        )
        cmds = {p: C.cmdline(p) for p in tree}
        cpu0 = {p: C.cpu_seconds(p) for p in tree}
        mach0 = C.machine_cpu_seconds()
        t0 = time.time()
        # py-spy's own CPU (it samples 100x a second): the spies are this process's children
        spy0 = _children_cpu()
        spies = []
        for role, pid in [("learner", proc.pid)] + [
            (f"actor-{i}", p) for i, p in enumerate(actors)
        ]:
            f = out_dir / f"{mode}-{role}.pyspy.txt"
            spies.append(
                (
                    role,
                    f,
                    subprocess.Popen(
                        [
                            pyspy,
                            "record",
                            "--pid",
                            str(pid),
                            "--idle",
                            "--threads",
                            "--nonblocking",
                            "--rate",
                            str(args.profile_rate),
                            "--duration",
                            str(int(args.profile_seconds)),
                            "--format",
                            "raw",
                            "-o",
                            str(f),
                        ],
                        stdout=subprocess.DEVNULL,
                        stderr=open(f.with_suffix(".log"), "w"),  # noqa: SIM115
                    ),
                )
            )
        for _, _, sp in spies:
            sp.wait(timeout=args.profile_seconds + 60)
        spy_cpu = _children_cpu() - spy0
        t1 = time.time()
        cpu1 = {p: C.cpu_seconds(p) for p in tree}
        if proc.poll() is not None:
            raise RuntimeError("the run ended inside the profiling window: raise --profile-steps")
        mach1 = C.machine_cpu_seconds()
        load = C.load_average()
        proc.wait(timeout=args.timeout)
    finally:
        if proc.poll() is None:
            import signal

            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=30)
        logf.close()
    recs = C.read_updates(run_dir)
    clock0 = (run_dir / "config.yaml").stat().st_mtime
    ends = [clock0 + float(r["wall_time"]) for r in recs]
    inside = [i for i, e in enumerate(ends) if t0 <= e <= t1]
    if len(inside) < 2:
        raise RuntimeError(
            "fewer than 2 updates inside the profiling window: raise --profile-steps"
        )
    cycle = (ends[inside[-1]] - ends[inside[0]]) / (len(inside) - 1)
    n_upd = (t1 - t0) / cycle
    res: dict[str, Any] = {
        "mode": mode,
        "window_s": t1 - t0,
        "cycle_s": cycle,
        "sps": C.PAPER_BATCH / cycle,
        "load": list(load),
        "update_s_jsonl": C.median([recs[i]["update_seconds"] for i in inside]),
    }
    # wall time of the main loops, per update, by category
    for role_kind, marker, cats in (
        ("learner", "train (trulyppo_learner/run.py", LEARNER_CATEGORIES),
        ("actor", "ActorLoop.run (", ACTOR_CATEGORIES),
    ):
        files = [f for role, f, _ in spies if role.startswith(role_kind)]
        tot: dict[str, float] = {}
        extra: dict[str, float] = {}
        for f in files:
            main, others = parse_pyspy(f, marker, cats)
            n = sum(main.values()) or 1
            for k, v in main.items():
                tot[k] = tot.get(k, 0.0) + v / n * cycle / len(files)
            for k, v in others.items():
                extra[k] = extra.get(k, 0.0) + v / args.profile_rate / n_upd / len(files)
        res[role_kind] = dict(sorted(tot.items(), key=lambda kv: -kv[1]))
        res[role_kind + "_other_threads"] = extra
    # CPU seconds per update by process role, and the rest of the machine
    cpu: dict[str, float] = {}
    for p in tree:
        a, b = cpu0.get(p, math.nan), cpu1.get(p, math.nan)
        if math.isfinite(a) and math.isfinite(b):
            role = C.role_of(cmds.get(p, ""), proc.pid, p)
            cpu[role] = cpu.get(role, 0.0) + (b - a) / n_upd
    busy = (mach1[0] - mach0[0]) / n_upd
    cpu["py-spy (the profiler itself)"] = spy_cpu / n_upd
    cpu["rest of the machine (other users)"] = busy - sum(cpu.values())
    cpu["idle (of the machine's cores)"] = C.CORES * cycle - busy
    res["cpu_per_update"] = cpu
    res["files"] = [str(f) for _, f, _ in spies]
    res["ceiling"] = ceiling.as_dict()
    res["ledger"] = loss_ledger(res)
    print_profile(res)
    return res


def _children_cpu() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def loss_ledger(res: dict[str, Any]) -> list[tuple[str, float]]:
    """Where the share of the ceiling goes, as fractions of the machine's capacity per update
    (cores x cycle core-ms): the ceiling's own work (2048 x (env.step + inference) + update,
    measured alone before the run) is the share; every other core-ms is a loss, by process.
    The fractions sum to 1, and share = steady sps / ceiling (docs/performance.md
    "Definitions")."""
    c = res["ceiling"]
    capacity = C.CORES * res["cycle_s"]
    cpu = res["cpu_per_update"]
    collect = C.PAPER_BATCH * (c["env_step_us"] + c["inference_us"]) * 1e-6
    actors = cpu.get("actor", 0.0)
    learner = cpu.get("learner", 0.0)
    ray = sum(v for k, v in cpu.items() if k.startswith("ray") or k == "other (ray)")
    rows = [
        ("share: env.step + inference (the probes' cost)", collect),
        ("share: the update (the probe's cost)", c["update_s"]),
        ("lost: actors beyond env.step + inference", actors - collect),
        ("lost: learner beyond the update", learner - c["update_s"]),
        ("lost: Ray daemons", ray),
        ("lost: py-spy sampling (the measurement)", cpu.get("py-spy (the profiler itself)", 0.0)),
        ("lost: other users of the machine", cpu.get("rest of the machine (other users)", 0.0)),
        ("lost: idle cores", cpu.get("idle (of the machine's cores)", 0.0)),
    ]
    return [(k, v / capacity) for k, v in rows]


def print_profile(res: dict[str, Any]) -> None:
    print(
        f"\nprofile of a {res['mode']} run (py-spy --idle, {res['window_s']:.0f} s window, "
        f"{C.load_str()}): one 2048-sample update every {1e3 * res['cycle_s']:.0f} ms "
        f"({res['sps']:.0f} env steps/s); update_seconds in updates.jsonl "
        f"{1e3 * res['update_s_jsonl']:.0f} ms"
    )
    for role in ("actor", "learner"):
        print(
            f"\n{role} main loop, wall ms per update"
            f"{' (mean of the actors)' if role == 'actor' else ''}:"
        )
        rows = [
            [k, f"{1e3 * v:.1f}", f"{100 * v / res['cycle_s']:.0f}%"] for k, v in res[role].items()
        ]
        for k, v in res[role + "_other_threads"].items():
            rows.append([f"[other thread] {k}", f"{1e3 * v:.1f}", "cpu"])
        print(C.table(["part", "ms/update", "share"], rows))
    print(
        f"\nCPU ms per update by process (2 cores = {2e3 * res['cycle_s']:.0f} core-ms per update):"
    )
    rows = [
        [k, f"{1e3 * v:.1f}"]
        for k, v in sorted(res["cpu_per_update"].items(), key=lambda kv: -kv[1])
    ]
    print(C.table(["process", "cpu ms/update"], rows))
    c = res["ceiling"]
    print(
        f"\nwhere the ceiling's share went (ceiling parts measured alone before the run: env.step "
        f"{c['env_step_us']:.0f} us, inference {c['inference_us']:.1f} us, update "
        f"{1e3 * c['update_s']:.0f} ms -> ceiling {c['ceiling_sps']:.0f} env steps/s; this run "
        f"{res['sps']:.0f} = {100 * res['sps'] / c['ceiling_sps']:.0f} %; env.step with both "
        f"cores stepping at once {c['env_step_pair_us']:.0f} us -> {c['pair_ceiling_sps']:.0f}, "
        f"{100 * res['sps'] / c['pair_ceiling_sps']:.0f} % of that):"
    )
    rows = [[k, f"{100 * v:.1f} %"] for k, v in res["ledger"]]
    rows.append(["sum", f"{100 * sum(v for _, v in res['ledger']):.1f} %"])
    print(C.table(["of 2 cores x the update period", "share"], rows))
    print("raw py-spy files: " + ", ".join(res["files"]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40960, help="env steps per run (all systems)")
    p.add_argument("--repeats", type=int, default=3, help="runs per system (median)")
    p.add_argument("--warmup", type=int, default=2, help="updates excluded as start-up")
    p.add_argument("--modes", default="sync,async", help="trulyppo modes, comma-separated")
    p.add_argument("--baselines", default="sb3,rllib", help="sb3,rllib or a subset ('' = none)")
    p.add_argument("--surrogate", default="truly-ppo", help="trulyppo surrogate")
    C.add_quiet_args(p)
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    p.add_argument("--json", metavar="FILE", default=None, help="also write results as JSON")
    p.add_argument(
        "--base-src",
        default=None,
        help="also run trulyppo from this src directory (e.g. an older commit's src/) "
        "side by side, as the 'before'",
    )
    p.add_argument("--work-dir", default=None, help="keep run dirs and logs here")
    p.add_argument(
        "--leak-check",
        action="store_true",
        help="instead: --leak-steps per mode, learner RSS every --leak-period s",
    )
    p.add_argument("--leak-steps", type=int, default=200_000)
    p.add_argument("--leak-period", type=float, default=10.0)
    p.add_argument(
        "--profile",
        metavar="DIR",
        default=None,
        help="instead: py-spy the learner and the actors of a run (first of --modes)"
        " and print the breakdown per update; raw profiles go to DIR",
    )
    p.add_argument(
        "--profile-steps",
        type=int,
        default=150 * 2048,
        help="steps of the profiled run (enough to outlast the window at ~10k sps)",
    )
    p.add_argument("--profile-seconds", type=int, default=10)
    p.add_argument("--profile-rate", type=int, default=100)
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
    with C.work_dir(args.work_dir, "bench_train-") as work:
        if args.profile:
            res = profile(args, work)
            C.write_json(args.json, res)
            return 0
        if args.leak_check:
            res = leak_check(args, work)
            C.write_json(args.json, res)
            return 0 if all(m["ok"] for m in res["modes"].values()) else 1
        s = summarise(benchmark(args, work), args)
        print_report(s)
        C.write_json(args.json, s)
        return 0


if __name__ == "__main__":
    os.chdir(C.ROOT)
    sys.exit(main())
