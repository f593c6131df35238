"""Humanoid-v5 with the paper's Humanoid preset: trulyppo (sync, async) vs Stable-Baselines3 PPO,
the learner's time per 65,536-sample update, peak memory, and the wall time of the paper's
20M-step run projected for this machine (measured) and for a 16-core one (modelled).

The preset (``trulyppo.config`` TASK_OVERRIDES["Humanoid"], what ``trulyppo train --env
Humanoid-v5`` picks up): 2 actors x 32 envs x 1024 steps = 65,536 samples per update, 10 epochs
x 64 minibatches of 1024, Adam 3e-4, gamma 0.99, GAE 0.95, value clip 0.2, separate 64x64 tanh
MLPs, initial log-std -1.34, observation + reward normalisation, 20M steps; truly-ppo with the
Humanoid delta 0.05. SB3 PPO runs the same numbers (``bench_train.sb3_worker``: 64 envs x 1024
steps, batch 1024, 10 epochs, clip 0.2, ``clip_range_vf`` 0.2, ``VecNormalize`` clip 10, log-std
-1.34, one torch thread) with its 64 envs in one ``DummyVecEnv`` (SB3's usual way on one
machine); ``--systems sb3-subproc`` adds ``SubprocVecEnv`` (SB3 has no envs-per-worker
setting: one process per env, 64 processes on the 2 cores).

The message limit: one actor's chunk of 32 envs x 1024 steps of 376 float64 observations is
~101 MiB. Under a 16 MiB limit (the default before commit 5a18cfc, or set explicitly) the
learner refuses to start; since 5a18cfc its default grows to fit the run (127 MiB). The report
prints the refusal and the limit the runs use (``--max-message-mb N`` passes one, 0 = default).

Per system, each a fresh subprocess, alternated (the order rotates every repeat), medians
over ``--repeats``; the first ``--warmup`` updates are start-up:

- steady env steps/s (updates.jsonl's ``wall_time``/``env_steps``; SB3: callback clock), the
  period per update, the learner's update (``update_seconds``; SB3: ``train()``), collection
  (``collect_seconds``, the learner waiting for the batch; SB3: ``collect_rollouts()``) and the
  learner's other serial work (period - collection - update: batch prep, GAE, weights);
- CPU core-s per update of every process of the run, and by role (learner, actors, Ray);
- peak memory: VmHWM of the learner process (SB3: its process), the largest actor's VmHWM,
  and the peak over time of the summed PSS (and RSS) of ALL processes of the run;
- the 1-minute load before each run and the cores other users kept busy during it;
- the ceiling probes (``_common``): Humanoid-v5 ``env.step`` per core, the actors' batched
  policy step at 32 (and 4) envs per env, and one 65,536-sample update of the fast engine
  alone (1 BLAS thread, and all cores' threads).

Projection of the paper's 20M-step run, ``n = ceil(20e6 / 65536) = 306`` updates (the run
stops at the first update that reaches the total, so 305 updates leave it 11,520 steps short):

- this machine, MEASURED: start-up (launch -> end of the warm-up updates) + (n - warmup) x
  the measured period per update;
- 16 cores, MODELLED from what is measured here (sync runs): the actors' CPU per env step
  ``c`` (core-s of the actor processes / env steps; it includes inference, normalisation and
  the chunk's encode/publish), corrected to 4 envs per actor with the probes' inference per
  env; 64 envs as 16 actors x 4 envs (13.5 MiB chunks: within the default message limit);
  the learner's update ``U`` and other serial work ``P`` do not shrink (one core: trulyppo pins
  BLAS and torch to one thread; more BLAS threads are not modelled, the probe prints what all
  of THIS machine's cores give), the collection tail ``K`` (collection beyond the actors'
  compute: the last chunk's transfer and decode) scales with the chunk (x 4/32):

  ``sync  = c4 x 4096 + K x 4/32 + U + P``   (16 actors on 16 cores, learner idle meanwhile)
  ``async = max(c4 x 65536 / 15, U + P)``     (actors on 15 cores, the learner on one)

  and the 20M-step wall time is this machine's fixed start-up ``S`` (start-up - warmup x the
  measured period: imports, Ray, actor processes, first-call costs) + n x the modelled period.
  SB3 with ``DummyVecEnv`` is one process on one core: on 16 cores it is modelled as here.

Usage::

    flock /work/results/bench.lock python benchmarks/bench_humanoid.py [--updates 5]
        [--repeats 2] [--systems sync,async,sb3,ceiling] [--json FILE]
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import bench_train

ENV_ID = "Humanoid-v5"
PAPER_STEPS = 20_000_000
CORES_16 = 16
ENVS_PER_ACTOR_16 = 4  # 16 actors x 4 envs = the preset's 64 envs
DEFAULT_MESSAGE_MB = 16
MIB = 2**20
SYSTEMS = ("sync", "async", "sb3", "sb3-subproc", "ceiling", "chunk")
LABELS = {
    "sync": "trulyppo sync",
    "async": "trulyppo async",
    "sb3": "SB3 PPO (DummyVecEnv)",
    "sb3-subproc": "SB3 PPO (SubprocVecEnv)",
}


# --------------------------------------------------------------------------------------------
# the preset and the message-size finding
# --------------------------------------------------------------------------------------------
def preset(surrogate: str) -> Any:
    """The TrainConfig ``trulyppo train --env Humanoid-v5 --surrogate S`` runs."""
    from trulyppo.config import build_config

    return build_config({"env_id": ENV_ID, "surrogate": surrogate})


def message_check(cfg: Any, mb: int) -> dict[str, Any]:
    """One actor's chunk against the learner's message limit: its size, the learner's start-up
    check at an explicit 16 MiB (the refusal, verbatim), the limit the learner takes by default
    (trees since 5a18cfc raise their default to fit the run's chunk: ``fit_message_limit``) and
    the limit of these runs (``mb`` MiB, 0: the default)."""
    from trulyppo.config import ConfigError
    from trulyppo_learner import endpoint
    from trulyppo_learner.runtime_options import RuntimeOptions

    def verdict(limit_mib: float) -> str:
        try:
            endpoint.check_chunk_fits(cfg, endpoint.chunk_spec(cfg, "bench", int(limit_mib * MIB)))
        except ConfigError as e:
            return str(e)
        return "fits"

    spec = endpoint.chunk_spec(cfg, "bench", DEFAULT_MESSAGE_MB * MIB)
    fit = getattr(endpoint, "fit_message_limit", None)
    default_mib = (
        fit(cfg, RuntimeOptions()).max_message_bytes / MIB if fit else float(DEFAULT_MESSAGE_MB)
    )
    used = float(mb) if mb else default_mib
    return {
        "chunk_mib": spec.typical_size(cfg.steps_per_env, cfg.envs_per_actor) / MIB,
        "chunk_mib_16_cores": spec.typical_size(cfg.steps_per_env, ENVS_PER_ACTOR_16) / MIB,
        "explicit_16_mib": verdict(DEFAULT_MESSAGE_MB),
        "default_mib": default_mib,
        "default_adapts": fit is not None,
        "used_mib": used,
        "used_flag": bool(mb),
        "used": verdict(used),
    }


# --------------------------------------------------------------------------------------------
# every process of a run: CPU by role, memory
# --------------------------------------------------------------------------------------------
def pss_mb(pid: int) -> float:
    """Proportional set size of a process (shared pages split among their users), MB."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return math.nan


@dataclass
class RunTree(C.ProcSampler):
    """``ProcSampler`` of THIS process's tree (the run is its child): at every tree scan also
    the CPU by role, each process's VmHWM and the summed PSS / RSS of the run's processes (this
    process excluded). ``sb3``: the child is SB3's process, the rest its env workers."""

    sb3: bool = False
    role_timeline: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    hwm_mb: dict[int, float] = field(default_factory=dict)
    roles: dict[int, str] = field(default_factory=dict)
    peak_pss_mb: float = 0.0
    peak_rss_sum_mb: float = 0.0

    def _role(self, pid: int, root: int) -> str:
        if self.sb3:
            return "learner" if pid == root else "env workers"
        return C.role_of(C.cmdline(pid), root, pid)

    def _scan_tree(self) -> None:
        super()._scan_tree()
        pids = [p for p in C.descendants(self.pid) if p != self.pid]
        if not pids:
            return
        pss = rss = 0.0
        for p in pids:
            self.roles[p] = self._role(p, pids[0])  # Ray workers change title: re-read
            st = C.proc_status_kb(p)
            if "VmHWM" in st:
                self.hwm_mb[p] = max(self.hwm_mb.get(p, 0.0), st["VmHWM"] / 1024.0)
            rss += st.get("VmRSS", 0) / 1024.0
            v = pss_mb(p)
            pss += v if math.isfinite(v) else 0.0
        self.peak_pss_mb = max(self.peak_pss_mb, pss)
        self.peak_rss_sum_mb = max(self.peak_rss_sum_mb, rss)
        by_role: dict[str, float] = {}
        for p, c in self._last.items():
            if p in self.roles:
                by_role[self.roles[p]] = by_role.get(self.roles[p], 0.0) + c - self._first[p]
        self.role_timeline.append((time.time(), by_role))

    def role_cpu(self, t0: float, t1: float) -> dict[str, float]:
        """CPU seconds of each role between two ``time.time()`` instants (interpolated)."""
        import numpy as np

        tl = self.role_timeline
        if len(tl) < 2 or not tl[0][0] <= t0 < t1 <= tl[-1][0]:
            return {}
        ts = np.array([t for t, _ in tl])
        names = {r for _, d in tl for r in d}
        return {
            r: float(np.diff(np.interp([t0, t1], ts, [d.get(r, 0.0) for _, d in tl]))[0])
            for r in names
        }

    def memory(self) -> dict[str, float]:
        actors = [mb for p, mb in self.hwm_mb.items() if self.roles.get(p) == "actor"]
        return {
            "all_peak_pss_mb": self.peak_pss_mb,
            "all_peak_rss_sum_mb": self.peak_rss_sum_mb,
            "actor_peak_rss_mb": max(actors, default=math.nan),
            "processes": len(self.hwm_mb),
        }


# --------------------------------------------------------------------------------------------
# runs
# --------------------------------------------------------------------------------------------
def steady(
    ends: list[float],
    cum: list[int],
    update_s: list[float],
    collect_s: list[float],
    warmup: int,
    tree: RunTree,
    sampler: C.ProcSampler | None,
) -> dict[str, Any]:
    """Per-update figures of the steady window (after ``warmup`` updates) from the absolute
    end time and cumulative env steps of every update."""
    w = min(max(1, warmup), len(ends))
    sps, dt, n = C.steady_state(ends, cum, warmup)
    t0, t1 = ends[w - 1], ends[-1]
    steps = cum[-1] - cum[w - 1]
    cpu = sampler.cpu_between(t0, t1) if sampler else math.nan
    roles = tree.role_cpu(t0, t1)
    period = dt / n if n else math.nan
    upd, col = C.median(update_s[w:]), C.median(collect_s[w:])
    return {
        "steady_sps": sps,
        "steady_seconds": dt,
        "steady_updates": n,
        "updates": len(ends),
        "env_steps": cum[-1],
        "period_s": period,
        "update_s": upd,
        "collect_s": col,
        "other_s": period - upd - col,
        "core_s_per_update": cpu / n if n else math.nan,
        "cores_used": cpu / dt if dt else math.nan,
        "role_core_s_per_update": {r: v / n for r, v in _by_kind(roles).items()} if n else {},
        "actor_core_s_per_step": roles.get("actor", math.nan) / steps if steps else math.nan,
        **tree.memory(),
    }


def _by_kind(roles: dict[str, float]) -> dict[str, float]:
    """CPU by role with Ray's daemons and idle workers summed as one."""
    out: dict[str, float] = {}
    for r, v in roles.items():
        k = r if r in ("learner", "actor", "env workers") else "ray daemons"
        out[k] = out.get(k, 0.0) + v
    return out


def run_trulyppo(mode: str, r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    cfg, name = args.cfg, f"{mode}-r{r}"
    tree = RunTree(os.getpid(), period=1.0, tree_period=1.0)
    try:
        res = C.run_trulyppo(
            work,
            name,
            args.updates * cfg.batch_size,
            mode,
            args.warmup,
            args.timeout,
            seed=r,
            surrogate=args.surrogate,
            env_id=ENV_ID,
            actors=cfg.actors,
            envs_per_actor=cfg.envs_per_actor,
            steps_per_env=args.steps_per_env or cfg.steps_per_env,
            extra=(
                "--epochs",
                str(cfg.epochs),
                "--minibatches",
                str(cfg.minibatches),
                *(("--max-message-mb", str(args.max_message_mb)) if args.max_message_mb else ()),
            ),
        )
    finally:
        tree.stop()
    res.pop("rss_samples", None)
    if not res["ok"]:
        return res
    recs = C.read_updates(work / name)
    clock0 = (work / name / "config.yaml").stat().st_mtime
    res.update(
        steady(
            [clock0 + float(u["wall_time"]) for u in recs],
            [int(u["env_steps"]) for u in recs],
            [float(u["update_seconds"]) for u in recs],
            [float(u["collect_seconds"]) for u in recs],
            args.warmup,
            tree,
            None,
        )
    )
    # the tree CPU of run_trulyppo's own sampler (the learner's tree, without this process)
    res["core_s_per_update"] = res["steady_cpu_ms_per_2048"] / 1e3 * cfg.batch_size / 2048
    res["cores_used"] = res["steady_cpu_cores"]
    return res


def run_sb3(kind: str, r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    name = f"{kind}-r{r}"
    out = work / f"{name}.json"
    steps = (args.sb3_updates or args.updates) * args.cfg.batch_size
    cmd = [sys.executable, __file__, "--_sb3-worker", str(out), "--sb3-steps", str(steps)]
    cmd += ["--seed", str(r), "--vec-env", "subproc" if kind == "sb3-subproc" else "dummy"]
    cmd += ["--steps-per-env", str(args.steps_per_env)] if args.steps_per_env else []
    tree = RunTree(os.getpid(), period=1.0, tree_period=1.0, sb3=True)
    try:
        rc, t_launch, wall, sampler = C.run_logged(
            cmd, work / f"{name}.log", args.timeout, C.bench_env()
        )
    finally:
        tree.stop()
    res = C.process_result(rc == 0 and out.exists(), rc, wall, sampler, work / f"{name}.log")
    if not res["ok"]:
        return res
    d = json.loads(out.read_text())
    ends = d["iteration_end"]
    cum = [(i + 1) * d["steps_per_iteration"] for i in range(len(ends))]
    res.update(steady(ends, cum, d["update_s"], d["collect_s"], args.warmup, tree, sampler))
    w = min(max(1, args.warmup), len(ends))
    res["init_s"] = d["t_learn"] - t_launch
    res["startup_s"] = ends[w - 1] - t_launch
    return res


def sb3_worker(args: argparse.Namespace) -> None:
    """bench_train's SB3 worker with the Humanoid preset's numbers (sb3_baseline's mapping of
    the preset to SB3's settings)."""
    import sb3_baseline

    s = sb3_baseline.sb3_settings(ENV_ID, args.sb3_steps)
    bench_train.sb3_worker(
        args.sb3_steps,
        args.seed,
        args.sb3_worker,
        env_id=ENV_ID,
        n_envs=s["n_envs"],
        n_steps=args.steps_per_env or s["n_steps"],
        batch_size=s["batch_size"],
        log_std_init=s["log_std_init"],
        vec_env=args.vec_env,
    )


# --------------------------------------------------------------------------------------------
# the ceiling probes
# --------------------------------------------------------------------------------------------
def time_update_alone(cfg: Any, threads: int = 1, seed: int = 0) -> float:
    """Seconds of one update of the learner's engine on a batch of the preset's size (random
    observations, actions sampled from the initial policy), BLAS limited to ``threads``."""
    import numpy as np
    import threadpoolctl

    from trulyppo.policy import NumpyPolicy
    from trulyppo.update import Batch
    from trulyppo_learner.core import Learner

    learner = Learner(cfg, "bench-humanoid")
    rng = np.random.default_rng(seed)
    n = cfg.batch_size
    obs = np.clip(rng.standard_normal((n, learner.spec.obs_dim)), -10.0, 10.0)
    policy = NumpyPolicy(learner.spec, learner.model.numpy_state())
    act, logp, dist, val = policy.sample(obs, [np.random.default_rng([seed, i]) for i in range(n)])
    z = rng.standard_normal(n)
    batch = Batch(obs, act, logp, dist, val, val + rng.standard_normal(n), (z - z.mean()) / z.std())
    with threadpoolctl.threadpool_limits(threads):
        t0 = time.perf_counter()
        learner.updater.update(batch, learner.surrogate, learner.rng)
        return time.perf_counter() - t0


PROBES = (
    "env_step_s",
    "inference_per_env_s",
    "inference_per_env_16_s",
    "update_s",
    "update_all_cores_s",
)


def run_ceiling(args: argparse.Namespace) -> dict[str, Any]:
    from trulyppo_learner.core import policy_spec

    cfg = args.cfg
    spec = policy_spec(cfg)
    obs_dim, act_dim, v = spec.obs_dim, spec.act_dim, cfg.envs_per_actor
    return {
        "ok": True,
        "env_step_s": C.time_env_step(ENV_ID, seconds=2.0),
        "inference_per_env_s": C.time_inference(v, 500, obs_dim, act_dim) / v,
        "inference_per_env_16_s": C.time_inference(ENVS_PER_ACTOR_16, 2000, obs_dim, act_dim)
        / ENVS_PER_ACTOR_16,
        "update_s": time_update_alone(cfg),
        "update_all_cores_s": time_update_alone(cfg, threads=C.CORES),
    }


# --------------------------------------------------------------------------------------------
# the benchmark, the projections
# --------------------------------------------------------------------------------------------
def run_chunk(args: argparse.Namespace) -> dict[str, Any]:
    """One actor's chunk collected in this process and encoded (bench_atari's probe): where an
    actor's time goes (env.step, inference, the rest) and the bytes it ships."""
    import bench_atari

    return bench_atari.chunk_on_wire(ENV_ID, args.cfg, chunks=1)


def run_case(case: str, r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    if case == "chunk":
        return run_chunk(args)
    if case in ("sync", "async"):
        return run_trulyppo(case, r, args, work)
    if case == "ceiling":
        return run_ceiling(args)
    return run_sb3(case, r, args, work)


def benchmark(args: argparse.Namespace, work: Path) -> dict[str, list[dict[str, Any]]]:
    runs: dict[str, list[dict[str, Any]]] = {c: [] for c in args.systems}
    for r, case in C.alternate(args.systems, args.repeats):
        if case == "chunk" and r > 0:
            continue  # once: a minute of collection, the same every time
        other = C.wait_quiet(args.quiet_threshold, args.quiet_wait)
        C.log(f"repeat {r + 1}/{args.repeats}: {case} ({C.load_str()}; others {other:.2f} cores)")
        load = C.load_average()
        res = run_case(case, r, args, work)
        res.update(load_before=list(load), other_load_cores_before=other)
        runs[case].append(res)
        if not res["ok"]:
            C.log(f"  FAILED (rc {res.get('returncode')}):\n{res.get('log_tail', '')}")
        elif case == "chunk":
            C.log(f"  chunk {res['bytes'] / 2**20:.1f} MiB, collected in {res['collect_s']:.1f} s")
        elif case == "ceiling":
            C.log(
                f"  env.step {1e6 * res['env_step_s']:.0f} us, update alone {res['update_s']:.2f} s"
            )
        else:
            C.log(
                f"  steady {res['steady_sps']:.0f} sps, {res['period_s']:.1f} s/update "
                f"(update {res['update_s']:.1f} s), learner peak {res['peak_rss_mb']:.0f} MB"
            )
    return runs


ROW_KEYS = (
    "steady_sps",
    "period_s",
    "update_s",
    "collect_s",
    "other_s",
    "startup_s",
    "init_s",
    "core_s_per_update",
    "cores_used",
    "actor_core_s_per_step",
    "peak_rss_mb",
    "actor_peak_rss_mb",
    "all_peak_pss_mb",
    "all_peak_rss_sum_mb",
)


def summarise(runs: dict[str, list[dict[str, Any]]], args: argparse.Namespace) -> dict[str, Any]:
    cfg = args.cfg
    rows: dict[str, dict[str, Any]] = {}
    for case, rs in runs.items():
        if case in ("ceiling", "chunk"):
            continue
        ok = [r for r in rs if r["ok"]]
        row: dict[str, Any] = {"label": LABELS[case], "runs_ok": len(ok), "runs": len(rs)}
        row.update({k: C.summary([r.get(k, math.nan) for r in ok]) for k in ROW_KEYS})
        roles = {k for r in ok for k in r.get("role_core_s_per_update", {})}
        row["role_core_s_per_update"] = {
            k: C.median([r["role_core_s_per_update"].get(k, math.nan) for r in ok]) for k in roles
        }
        row["load"] = [r["load_before"][0] for r in rs]
        row["other_cores_during"] = [r.get("other_cores_during", math.nan) for r in rs]
        rows[case] = row
    sb3 = rows.get("sb3", {}).get("steady_sps", {}).get("median", math.nan)
    for row in rows.values():
        row["vs_sb3"] = C.ratio(row["steady_sps"]["median"], sb3)
    ceil_runs = [r for r in runs.get("ceiling", []) if r["ok"]]
    ceiling = {k: C.median([r[k] for r in ceil_runs]) for k in PROBES} if ceil_runs else {}
    if ceiling:
        cl = C.Ceiling(
            ceiling["env_step_s"],
            ceiling["inference_per_env_s"],
            ceiling["update_s"],
            batch=cfg.batch_size,
        )
        ceiling.update(ceiling_sps=cl.sps, sync_ceiling_sps=cl.sync_sps)
    n_updates = math.ceil(PAPER_STEPS / cfg.batch_size)
    return {
        "config": {
            "env": ENV_ID,
            "surrogate": cfg.surrogate,
            "surrogate_params": cfg.resolved_surrogate_params,
            "actors": cfg.actors,
            "envs_per_actor": cfg.envs_per_actor,
            "steps_per_env": args.steps_per_env or cfg.steps_per_env,
            "batch": cfg.batch_size,
            "epochs": cfg.epochs,
            "minibatches": cfg.minibatches,
            "init_log_std": cfg.init_log_std,
            "total_steps_preset": cfg.total_steps,
            "updates_per_run": args.updates,
            "sb3_updates_per_run": args.sb3_updates or args.updates,
            "warmup_updates": args.warmup,
            "repeats": args.repeats,
            "max_message_mb": args.max_message_mb,
        },
        "message_limit": args.message_check,
        "chunk": (runs.get("chunk") or [{}])[0],
        "rows": rows,
        "ceiling": ceiling,
        "projection": projection(rows, ceiling, n_updates, args),
        "raw": runs,
    }


def projection(
    rows: dict[str, dict[str, Any]], ceil: dict[str, float], n: int, args: argparse.Namespace
) -> dict[str, Any]:
    """The paper's run: measured here per system, modelled for 16 cores (module docstring)."""
    med = {
        c: {k: v["median"] for k, v in row.items() if isinstance(v, dict) and "median" in v}
        for c, row in rows.items()
    }
    out: dict[str, Any] = {"updates": n, "steps": n * args.cfg.batch_size, "measured": {}}
    for c, m in med.items():
        out["measured"][c] = m["startup_s"] + (n - max(1, args.warmup)) * m["period_s"]
    if "sync" not in med or not ceil:
        out["model_16"] = None
        return out
    s = med["sync"]
    v = args.cfg.envs_per_actor
    per_actor = args.cfg.steps_per_env * v
    c4 = s["actor_core_s_per_step"] - ceil["inference_per_env_s"] + ceil["inference_per_env_16_s"]
    tail = s["collect_s"] - s["actor_core_s_per_step"] * per_actor
    serial = s["update_s"] + s["other_s"]
    fixed = s["startup_s"] - max(1, args.warmup) * s["period_s"]
    batch = args.cfg.batch_size
    sync16 = c4 * batch / CORES_16 + max(tail, 0.0) * ENVS_PER_ACTOR_16 / v + serial
    async16 = max(c4 * batch / (CORES_16 - 1), serial)
    model = {
        "inputs": {
            "actor_core_s_per_step_32_envs": s["actor_core_s_per_step"],
            "actor_core_s_per_step_4_envs": c4,
            "collection_tail_s": tail,
            "update_s": s["update_s"],
            "learner_other_serial_s": s["other_s"],
            "startup_fixed_s": fixed,
        },
        "sync_period_s": sync16,
        "async_period_s": async16,
        "sync_20m_s": fixed + n * sync16,
        "async_20m_s": fixed + n * async16,
    }
    if "sb3" in out["measured"]:
        model["sb3_20m_s"] = out["measured"]["sb3"]  # one process on one core, as here
    out["model_16"] = model
    return out


def _hours(s: float) -> str:
    return "n/a" if not math.isfinite(s) else f"{s / 3600:.1f} h ({s / 86400:.2f} d)"


def _cell(st: dict[str, Any], spec: str) -> str:
    rng = f" ({C.fmt(st['min'], spec)}-{C.fmt(st['max'], spec)})" if st["n"] > 1 else ""
    return C.fmt(st["median"], spec) + rng


def print_report(s: dict[str, Any]) -> None:
    cfg, lim = s["config"], s["message_limit"]
    print(
        f"\n{cfg['env']}, the paper's Humanoid preset: {cfg['actors']} actors x "
        f"{cfg['envs_per_actor']} envs x {cfg['steps_per_env']} steps = {cfg['batch']} samples "
        f"per update, {cfg['epochs']} epochs x {cfg['minibatches']} minibatches of "
        f"{cfg['batch'] // cfg['minibatches']}, init log-std {cfg['init_log_std']}, "
        f"{cfg['surrogate']} {cfg['surrogate_params']}, preset total {cfg['total_steps_preset']:,}"
        f" steps; {cfg['updates_per_run']} updates per trulyppo run, "
        f"{cfg['sb3_updates_per_run']} per SB3 run, first {cfg['warmup_updates']} excluded; "
        f"median (min-max) of {cfg['repeats']} alternated runs"
    )
    print(f"({time.strftime('%Y-%m-%d %H:%M')}, nproc {C.CORES}, commit {C.git_commit()})")
    print(
        f"\nmessage limit: one actor's chunk is ~{lim['chunk_mib']:.1f} MiB; at "
        f"{DEFAULT_MESSAGE_MB} MiB (the default before 5a18cfc, or set explicitly) the learner "
        f"refuses to start:\n  {lim['explicit_16_mib']}\n  this tree's default: "
        + (
            f"raised to {lim['default_mib']:.0f} MiB for this run (fit_message_limit)"
            if lim["default_adapts"]
            else f"{lim['default_mib']:.0f} MiB"
        )
        + f"; these runs: {lim['used_mib']:.0f} MiB "
        + ("(--max-message-mb)" if lim["used_flag"] else "(the default)")
        + f": {lim['used']}\n"
    )
    rows = s["rows"].values()
    print(
        C.table(
            [
                "system",
                "steady sps",
                "vs SB3",
                "s/update",
                "update s",
                "collect s",
                "other s",
                "start-up s",
            ],
            [
                [
                    r["label"] + ("" if r["runs_ok"] == r["runs"] else f" ({r['runs_ok']} ok)"),
                    _cell(r["steady_sps"], ".0f"),
                    C.fmt(r["vs_sb3"], ".2f", "x"),
                    _cell(r["period_s"], ".1f"),
                    _cell(r["update_s"], ".2f"),
                    _cell(r["collect_s"], ".2f"),
                    C.fmt(r["other_s"]["median"], ".2f"),
                    C.fmt(r["startup_s"]["median"], ".1f"),
                ]
                for r in rows
            ],
        )
    )
    print(
        "  update s: the learner's update of 65,536 samples (updates.jsonl update_seconds; SB3 "
        "train()); collect s: the learner waiting for the batch (SB3 collect_rollouts()); "
        "other s: the rest of the period (batch prep, GAE, weights; SB3 callbacks)"
    )
    print("\nresources per run (steady window; all processes = learner, actors, Ray daemons):")
    print(
        C.table(
            [
                "system",
                "core-s/update",
                "cores used",
                "learner peak RSS MB",
                "actor peak RSS MB",
                "all procs peak PSS MB",
                "(sum RSS MB)",
                "load 1 min",
                "others' cores",
            ],
            [
                [
                    r["label"],
                    _cell(r["core_s_per_update"], ".1f"),
                    C.fmt(r["cores_used"]["median"], ".2f"),
                    _cell(r["peak_rss_mb"], ".0f"),
                    C.fmt(r["actor_peak_rss_mb"]["median"], ".0f"),
                    _cell(r["all_peak_pss_mb"], ".0f"),
                    C.fmt(r["all_peak_rss_sum_mb"]["median"], ".0f"),
                    "/".join(f"{x:.1f}" for x in r["load"]),
                    "/".join(C.fmt(x, ".2f") for x in r["other_cores_during"]),
                ]
                for r in rows
            ],
        )
    )
    print("  core-s per update by process role (medians):")
    for r in rows:
        parts = sorted(r["role_core_s_per_update"].items(), key=lambda kv: -kv[1])
        print(f"    {r['label']}: " + ", ".join(f"{k} {v:.1f}" for k, v in parts))
    c = s["ceiling"]
    if c:
        print(
            f"\nceiling probes (alone, median of the repeats): {ENV_ID} env.step "
            f"{1e6 * c['env_step_s']:.0f} us ({1 / c['env_step_s']:.0f}/s per core); batched "
            f"policy step {1e6 * c['inference_per_env_s']:.1f} us per env at "
            f"{cfg['envs_per_actor']} envs ({1e6 * c['inference_per_env_16_s']:.1f} at "
            f"{ENVS_PER_ACTOR_16}); one {cfg['batch']}-sample update {c['update_s']:.2f} s "
            f"(BLAS on {C.CORES} threads: {c['update_all_cores_s']:.2f} s)\n  -> {C.CORES}-core "
            f"ceiling {c['ceiling_sps']:.0f} env steps/s with perfect overlap, "
            f"{c['sync_ceiling_sps']:.0f} sync"
        )
    ch = s.get("chunk") or {}
    if ch.get("ok"):
        n = ch["samples"]
        print(
            f"one actor's chunk collected alone in this process ({ch['envs']} envs x "
            f"{ch['steps_per_env']} steps, first chunk, obs normalisation off): "
            f"{1e6 * ch['collect_s'] / n:.0f} us per env step = env.step "
            f"{1e6 * ch['collect_env_s'] / n:.0f} + inference "
            f"{1e6 * ch['collect_inference_s'] / n:.1f} + the rest; encode "
            f"{ch['encode_s']:.2f} s, {ch['bytes'] / 2**20:.1f} MiB "
            f"({ch['bytes_per_sample']:.0f} B/sample, observations {100 * ch['obs_share']:.0f} %)"
        )
    elif ch:
        print(f"chunk probe failed: {ch.get('error')}")
    p = s["projection"]
    print(
        f"\nthe paper's {PAPER_STEPS:,}-step run = {p['updates']} updates of {cfg['batch']} "
        f"({p['steps']:,} steps):"
    )
    m16 = p.get("model_16") or {}
    body = []
    for case, r in s["rows"].items():
        if case in ("sync", "async"):
            model = _hours(m16.get(f"{case}_20m_s", math.nan))
        elif case == "sb3":
            model = _hours(m16.get("sb3_20m_s", math.nan)) + " (as here: 1 process, 1 core)"
        else:
            model = "not modelled"
        body.append([r["label"], _hours(p["measured"][case]), model])
    print(
        C.table(
            ["system", f"this machine ({C.CORES} cores), MEASURED", f"{CORES_16} cores, MODELLED"],
            body,
        )
    )
    if m16:
        i = m16["inputs"]
        per16 = cfg["batch"] // CORES_16
        print(
            f"  model inputs (measured here, sync runs): actors' CPU "
            f"{1e6 * i['actor_core_s_per_step_32_envs']:.0f} us per env step at "
            f"{cfg['envs_per_actor']} envs/actor -> {1e6 * i['actor_core_s_per_step_4_envs']:.0f}"
            f" us at {ENVS_PER_ACTOR_16} (the probes' inference difference); collection tail "
            f"K {i['collection_tail_s']:.2f} s; update U {i['update_s']:.2f} s; other serial P "
            f"{i['learner_other_serial_s']:.2f} s; fixed start-up S {i['startup_fixed_s']:.1f} s\n"
            f"  sync  = c4 x {per16} + K x {ENVS_PER_ACTOR_16}/{cfg['envs_per_actor']} + U + P = "
            f"{m16['sync_period_s']:.2f} s/update "
            f"({cfg['batch'] / m16['sync_period_s']:.0f} sps; 16 actors x 4 envs, chunks "
            f"{lim['chunk_mib_16_cores']:.1f} MiB)\n"
            f"  async = max(c4 x {cfg['batch']} / {CORES_16 - 1}, U + P) = "
            f"{m16['async_period_s']:.2f} s/update "
            f"({cfg['batch'] / m16['async_period_s']:.0f} sps)\n"
            "  assumptions: 16 cores each as fast as one here, no memory-bandwidth limit; the "
            "update stays on one core (trulyppo pins BLAS to 1 thread; the probe above shows "
            "what more BLAS threads give); 20M wall = S + n x period"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=5, help="updates per trulyppo run")
    p.add_argument("--sb3-updates", type=int, default=None, help="per SB3 run (--updates)")
    p.add_argument("--repeats", type=int, default=2, help="runs per system (median)")
    p.add_argument("--warmup", type=int, default=1, help="updates excluded as start-up")
    p.add_argument(
        "--systems",
        default="sync,async,sb3,ceiling,chunk",
        help=f"comma-separated, of {','.join(SYSTEMS)}",
    )
    p.add_argument("--surrogate", default="truly-ppo", help="trulyppo surrogate")
    p.add_argument(
        "--max-message-mb",
        type=int,
        default=0,
        help="passed to trulyppo train (0: not passed, the learner's default)",
    )
    p.add_argument(
        "--steps-per-env",
        type=int,
        default=0,
        help="smoke tests only: override the preset's 1024 steps per env (all systems)",
    )
    C.add_quiet_args(p)
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    p.add_argument("--json", metavar="FILE", default=None, help="also write results as JSON")
    p.add_argument("--work-dir", default=None, help="keep run dirs and logs here")
    p.add_argument("--_sb3-worker", dest="sb3_worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--sb3-steps", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--vec-env", default="dummy", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sb3_worker:
        sb3_worker(args)
        return 0
    args.systems = [x for x in args.systems.split(",") if x]
    if any(x not in SYSTEMS for x in args.systems) or not args.systems:
        p.error(f"--systems: a subset of {','.join(SYSTEMS)}")
    if args.repeats < 1 or args.updates < args.warmup + 1:
        p.error("need --repeats >= 1 and --updates >= warmup + 1")
    args.cfg = preset(args.surrogate)
    if args.steps_per_env:
        import dataclasses

        args.cfg = dataclasses.replace(args.cfg, steps_per_env=args.steps_per_env)
    args.message_check = message_check(args.cfg, args.max_message_mb)
    with C.work_dir(args.work_dir, "bench_humanoid-") as work:
        s = summarise(benchmark(args, work), args)
    print_report(s)
    C.write_json(args.json, s)
    return 0


if __name__ == "__main__":
    os.chdir(C.ROOT)
    sys.exit(main())
