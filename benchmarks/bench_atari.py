"""Atari training throughput: ``trulyppo train`` (sync and async) vs Stable-Baselines3 PPO
``CnnPolicy``, same machine, same game, same step budget, side by side; and the size of one
Atari chunk on the wire.

Every system trains ``--env`` (default ALE/Breakout-v5) with the paper's Atari setting, the
``ppo`` surrogate: 8 envs x 128 steps = 1024 samples per update, 4 epochs x 4 minibatches of
256, learning rate 2.5e-4 and clip 0.1 annealed linearly to 0, entropy 0.01, vf 0.5, gamma
0.99, GAE 0.95, grad-norm 0.5, Nature CNN on 4 stacked 84x84 gray frames, baselines' Atari
preprocessing, one torch/BLAS thread per process, CPU.

- trulyppo: ``trulyppo train --env ENV --surrogate ppo --mode sync|async --actors 2
  --envs-per-actor 4 --total-steps N --run-dir D`` (Ray actors + Zenoh on loopback); the
  preset's steps per env, epochs and minibatches are read from ``trulyppo.config`` and passed
  as they are (``_common.trulyppo_train_cmd`` sets those flags; with the preset's own values
  the run is the preset's);
- SB3: ``benchmarks/sb3_atari.py`` (its docstring: the env, the settings, how it differs), in
  a subprocess; its 8 envs are stepped in its one process (``DummyVecEnv``), so SB3 uses about
  one core where trulyppo's 2 actors + learner use both.

Each run is a fresh subprocess; the systems alternate (the order rotates every repeat), each
run first waits (up to ``--quiet-wait`` s) for other load to drop; every figure is the median
over ``--repeats`` runs (with the range). Per run:

- env steps/s in steady state: the first ``--warmup`` updates (imports, Ray, actors, torch's
  first passes) are excluded; the steps of the remaining updates over their wall time
  (trulyppo: ``wall_time``/``env_steps`` of updates.jsonl; SB3: its callback's clock at
  every iteration end). ``vs SB3`` = median / SB3's median;
- the update time per 1024 samples: trulyppo ``update_seconds / (samples / 1024)`` of
  updates.jsonl (the learner's update of a batch), SB3 the seconds of ``train()`` per
  iteration (1024 samples); medians over the steady-state updates;
- CPU: core-seconds of the run's whole process tree per 1024 samples in steady state, and the
  cores it kept busy (``steady_cpu_cores``); the learner's peak RSS;
- the machine's load: the 1-minute load average before the run and "others' cores", what
  OTHER processes kept busy during the run (machine busy time minus the run's tree, from
  /proc): a run with others' cores well above 0 shared the machine and is slower than it
  would be alone;
- the emulator bound (measured alone between the runs): one preprocessed env (SB3's
  AtariWrapper + 4-frame stack, random actions, resets included) per core: ``cores / step
  time`` env steps/s with no inference and no update, an upper bound none of the systems can
  reach (``of bound`` = median / bound).

The chunk on the wire (once, before the runs): one actor's chunk as a trulyppo Atari run ships
it, built with ``trulyppo.rollout.Collector`` (the actor's 4 envs x the preset's 128 steps =
512 samples, initial weights of the run's policy spec) and encoded with
``trulyppo.wire.encode_chunk``: bytes per chunk and per sample, the share of the observation
arrays, the encode time, against the transport's message limit. Should the collector or the
encoder not support the env yet, the error is reported in its place.

Reading it: ``vs SB3`` above 1 means trulyppo trains the game faster on this machine; update
s / 1024 tells whether a difference comes from the learner (the same CNN work in both) or from
collection and overlap (async overlaps collection with the update, sync does not). Compare
rows only when the load columns agree.

Usage: ``python benchmarks/bench_atari.py [--env ALE/Breakout-v5] [--steps 20480] [--repeats 3]
[--baselines sb3] [--json FILE]``
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import sb3_atari

ACTORS = 2
ENVS_PER_ACTOR = 4
BATCH = sb3_atari.BATCH  # 8 envs x 128 steps
SB3_SCRIPT = C.BENCH_DIR / "sb3_atari.py"
RUN_ID = "bench-atari"


# --------------------------------------------------------------------------------------------
# trulyppo's Atari preset (what the runs use) and how SB3's settings compare
# --------------------------------------------------------------------------------------------
def trulyppo_preset(env_id: str) -> Any:
    """trulyppo's ``ppo`` TrainConfig for an Atari env (its preset) with 2 actors x 4 envs."""
    from trulyppo.config import build_config

    return build_config(
        {
            "env_id": env_id,
            "surrogate": "ppo",
            "actors": ACTORS,
            "envs_per_actor": ENVS_PER_ACTOR,
        }
    )  # the env is probed: its frames pick the Atari preset, as the CLI does


def config_notes(cfg: Any) -> list[str]:
    """Where trulyppo's preset and sb3_atari.SETTINGS differ (besides the documented ones)."""
    s = sb3_atari.SETTINGS
    eps = float(cfg.resolved_surrogate_params.get("epsilon", math.nan))
    pairs = [
        ("samples per update", cfg.batch_size, s["n_envs"] * s["n_steps"]),
        ("steps per env", cfg.steps_per_env, s["n_steps"]),
        ("minibatch size", cfg.batch_size // cfg.minibatches, s["batch_size"]),
        ("epochs", cfg.epochs, s["n_epochs"]),
        ("lr", cfg.lr, s["learning_rate"][0]),
        ("lr annealed to 0", cfg.anneal_lr, True),
        ("clip epsilon", eps, s["clip_range"][0]),
        ("clip annealed to 0", cfg.anneal_clip, True),
        ("ent_coef", cfg.ent_coef, s["ent_coef"]),
        ("vf_coef", cfg.vf_coef, s["vf_coef"]),
        ("gamma", cfg.gamma, s["gamma"]),
        ("gae_lambda", cfg.gae_lambda, s["gae_lambda"]),
        ("max_grad_norm", cfg.max_grad_norm, s["max_grad_norm"]),
        ("adam eps", cfg.adam_eps, 1e-5),
    ]
    notes = [
        f"settings differ: {name}: trulyppo {a} vs SB3 {b}"
        for name, a, b in pairs
        if not (a == b or (isinstance(a, float) and math.isclose(a, float(b))))
    ]
    if cfg.value_clip:
        notes.append(
            f"as documented: trulyppo clips the value at {cfg.value_clip:g}"
            f"{' (annealed)' if cfg.anneal_clip else ''}, SB3 does not (sb3_atari.py)"
        )
    if cfg.normalize_reward:
        notes.append("as documented: trulyppo scales the clipped rewards, SB3 does not")
    return notes


# --------------------------------------------------------------------------------------------
# runs
# --------------------------------------------------------------------------------------------
def run_trulyppo(
    mode: str, r: int, args: argparse.Namespace, work: Path, cfg: Any
) -> dict[str, Any]:
    name = f"{mode}-r{r}"
    res = C.run_trulyppo(
        work,
        name,
        args.steps,
        mode,
        args.warmup,
        args.timeout,
        seed=r,
        surrogate="ppo",
        env_id=args.env,
        actors=ACTORS,
        envs_per_actor=ENVS_PER_ACTOR,
        steps_per_env=cfg.steps_per_env,
        extra=("--epochs", str(cfg.epochs), "--minibatches", str(cfg.minibatches)),
    )
    if res["ok"]:
        recs = C.read_updates(work / name)[max(1, args.warmup) :]
        res["update_s_per_1024"] = C.median(
            [
                float(u["update_seconds"]) / (int(u["samples"]) / BATCH)
                for u in recs
                if int(u.get("samples", 0)) > 0
            ]
        )
        res["cpu_s_per_1024"] = res["steady_cpu_ms_per_2048"] / 1e3 * BATCH / C.PAPER_BATCH
    return res


def run_sb3(r: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    name = f"sb3-r{r}"
    out = work / f"{name}.json"
    cmd = [
        sys.executable,
        str(SB3_SCRIPT),
        "--env",
        args.env,
        "--steps",
        str(args.steps),
        "--seed",
        str(r),
        "--warmup",
        str(args.warmup),
        "--json",
        str(out),
        "--episodes-out",
        str(work / f"{name}.episodes.jsonl"),
    ]
    rc, t_launch, wall, sampler = C.run_logged(
        cmd, work / f"{name}.log", args.timeout, C.bench_env()
    )
    res = C.process_result(rc == 0 and out.exists(), rc, wall, sampler, work / f"{name}.log")
    if not res["ok"]:
        return res
    d = json.loads(out.read_text())
    ends, w = d["iteration_end"], int(d["warmup"])
    cpu = sampler.cpu_between(ends[w - 1], ends[-1]) if sampler else math.nan
    measured = (len(ends) - w) * BATCH
    res.update(
        {
            "steady_sps": d["steady_sps"],
            "steady_seconds": d["steady_seconds"],
            "steady_updates": d["steady_updates"],
            "updates": len(ends),
            "startup_s": ends[w - 1] - t_launch,
            "total_sps_incl_startup": d["num_timesteps"] / wall,
            "update_s_per_1024": d["update_s_median"],
            "collect_s": d["collect_s_median"],
            "cpu_s_per_1024": cpu / measured * BATCH if measured else math.nan,
            "steady_cpu_cores": cpu / d["steady_seconds"] if d["steady_seconds"] else math.nan,
            "env_steps": d["num_timesteps"],
            "games": d["games"],
            "return_last10_mean": d["return_last10_mean"],
        }
    )
    return res


def time_emulator_step(env_id: str, seconds: float = 2.0, seed: int = 0) -> float:
    """Seconds per agent step of one preprocessed env (SB3's AtariWrapper + frame stack in a
    1-env DummyVecEnv), uniform random actions, resets included."""
    import numpy as np

    venv = sb3_atari.make_env(env_id, n_envs=1, seed=seed)
    venv.reset()
    rng = np.random.default_rng(seed)
    acts = rng.integers(0, venv.action_space.n, size=(4096, 1))
    for i in range(100):  # warm-up
        venv.step(acts[i])
    n = 0
    t0 = time.perf_counter()
    while True:
        for i in range(256):
            venv.step(acts[(n + i) & 4095])
        n += 256
        dt = time.perf_counter() - t0
        if dt >= seconds:
            break
    venv.close()
    return dt / n


def run_case(case: str, r: int, args: argparse.Namespace, work: Path, cfg: Any) -> dict[str, Any]:
    if case in ("sync", "async"):
        return run_trulyppo(case, r, args, work, cfg)
    if case == "sb3":
        return run_sb3(r, args, work)
    return {"ok": True, "env_step_s": time_emulator_step(args.env, seed=r)}


# --------------------------------------------------------------------------------------------
# the chunk on the wire
# --------------------------------------------------------------------------------------------
def chunk_on_wire(env_id: str, cfg: Any, seed: int = 0, chunks: int = 2) -> dict[str, Any]:
    """One actor's Atari chunk, encoded as the actor ships it (see the module docstring).

    ``chunks`` are collected one after the other (the envs run on); the last one is measured
    (the first includes first-call costs). Observation normalisation is off: the chunk carries
    the raw observations either way, so its size does not depend on it."""
    import numpy as np

    from trulyppo import wire
    from trulyppo.policy import ActorCritic
    from trulyppo.rollout import Collector
    from trulyppo.transport_defaults import DEFAULT_MAX_MESSAGE_BYTES
    from trulyppo_learner.core import policy_spec

    spec = policy_spec(cfg)
    state = ActorCritic(spec, seed=seed).numpy_state()
    col = Collector(
        env_id,
        list(range(cfg.envs_per_actor)),
        seed,
        spec,
        cfg.steps_per_env,
        RUN_ID,
        "actor-0.bench",
        normalize=False,
    )
    try:
        col.set_weights(0, state, {})
        sizes = []
        for _ in range(chunks):
            t0 = time.perf_counter()
            chunk = col.collect()
            collect_s = time.perf_counter() - t0
            times = dataclasses.replace(col.times)
            t0 = time.perf_counter()
            data = wire.encode_chunk(chunk)
            encode_s = time.perf_counter() - t0
            sizes.append(len(data))
    finally:
        col.close()
    samples = int(chunk.values.size)
    fields = {
        f.name: int(v.nbytes)
        for f in dataclasses.fields(chunk)
        if isinstance(v := getattr(chunk, f.name), np.ndarray)
    }
    obs_bytes = sum(fields.get(k, 0) for k in ("obs", "bootstrap_obs", "final_obs"))
    return {
        "ok": True,
        "envs": cfg.envs_per_actor,
        "steps_per_env": cfg.steps_per_env,
        "samples": samples,
        "bytes": len(data),
        "bytes_all_chunks": sizes,
        "bytes_per_sample": len(data) / samples,
        "obs_dtype": str(chunk.obs.dtype),
        "obs_shape": list(chunk.obs.shape),
        "field_bytes": dict(sorted(fields.items(), key=lambda kv: -kv[1])),
        "obs_share": obs_bytes / len(data),
        "encode_s": encode_s,
        "collect_s": collect_s,
        "collect_env_s": times.env_step,
        "collect_inference_s": times.inference,
        "max_message_bytes": DEFAULT_MAX_MESSAGE_BYTES,
        "episodes_in_chunk": int(chunk.episode_returns.size),
    }


def measure_chunk(env_id: str, cfg: Any) -> dict[str, Any]:
    try:
        return chunk_on_wire(env_id, cfg)
    except Exception as e:  # the Atari support may not be there yet: say so, go on
        import traceback

        return {
            "ok": False,
            "error": f"{type(e).__name__}: {e}",
            "traceback": traceback.format_exc(limit=6),
        }


# --------------------------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------------------------
LABELS = {
    "sync": "trulyppo sync (2 actors x 4 envs)",
    "async": "trulyppo async (2 actors x 4 envs)",
    "sb3": "SB3 PPO CnnPolicy (8 envs)",
    "emulator": "emulator bound",
}


def benchmark(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    cfg = trulyppo_preset(args.env)
    notes = config_notes(cfg)
    if args.warmup_note:
        notes.append(args.warmup_note)
    C.log(f"chunk on the wire: {args.env}, 1 actor x {cfg.envs_per_actor} envs ({C.load_str()})")
    chunk = measure_chunk(args.env, cfg)
    if chunk["ok"]:
        C.log(f"  {chunk['bytes']} bytes, {chunk['bytes_per_sample']:.0f} bytes/sample")
    else:
        C.log(f"  FAILED: {chunk['error']}\n{chunk['traceback']}")
    cases = [*args.modes, *args.baselines, "emulator"]
    runs: dict[str, list[dict[str, Any]]] = {c: [] for c in cases}
    for r, case in C.alternate(cases, args.repeats):
        other = C.wait_quiet(args.quiet_threshold, args.quiet_wait)
        load = C.load_average()
        C.log(
            f"repeat {r + 1}/{args.repeats}: {LABELS[case]} ({C.load_str()}; other load "
            f"{other:.2f} cores)"
        )
        res = run_case(case, r, args, work, cfg)
        res["load_before"] = list(load)
        res["other_load_cores_before"] = other
        res["load_after"] = list(C.load_average())
        runs[case].append(res)
        if not res["ok"]:
            C.log(f"  FAILED (rc {res.get('returncode')}):\n{res.get('log_tail', '')}")
        elif case == "emulator":
            C.log(f"  env step {1e3 * res['env_step_s']:.2f} ms")
        else:
            C.log(
                f"  steady {C.fmt(res['steady_sps'], '.1f')} sps, update "
                f"{C.fmt(res.get('update_s_per_1024'), '.2f')} s / 1024 samples, start-up "
                f"{C.fmt(res.get('startup_s'), '.1f')} s, wall {res['process_wall_s']:.1f} s"
            )
    return {
        "cases": cases,
        "runs": runs,
        "chunk": chunk,
        "notes": notes,
        "preset": dataclasses.asdict(cfg),
    }


def summarise(res: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    runs = res["runs"]
    step_s = C.median([r["env_step_s"] for r in runs["emulator"] if r["ok"]])
    bound = C.CORES / step_s if math.isfinite(step_s) and step_s > 0 else math.nan
    rows: dict[str, dict[str, Any]] = {}
    for case in res["cases"]:
        if case == "emulator":
            continue
        ok = [r for r in runs[case] if r["ok"]]
        row: dict[str, Any] = {"label": LABELS[case], "runs_ok": len(ok), "runs": len(runs[case])}
        for k in (
            "steady_sps",
            "update_s_per_1024",
            "cpu_s_per_1024",
            "steady_cpu_cores",
            "startup_s",
            "process_wall_s",
            "peak_rss_mb",
        ):
            row[k] = C.summary([r.get(k, math.nan) for r in ok])
        row["load"] = [r["load_before"][0] for r in runs[case]]
        row["other_cores_during"] = [r.get("other_cores_during", math.nan) for r in runs[case]]
        rows[case] = row
    sb3 = rows.get("sb3", {}).get("steady_sps", {}).get("median", math.nan)
    for row in rows.values():
        row["vs_sb3"] = C.ratio(row["steady_sps"]["median"], sb3)
        row["of_bound"] = C.ratio(row["steady_sps"]["median"], bound)
    failures = {
        c: [r.get("log_tail", "")[-1500:] for r in runs[c] if not r["ok"]]
        for c in res["cases"]
        if any(not r["ok"] for r in runs[c])
    }
    return {
        "config": {
            "env": args.env,
            "steps_per_run": args.steps,
            "repeats": args.repeats,
            "warmup_updates": args.warmup,
            "batch": BATCH,
            "actors": ACTORS,
            "envs_per_actor": ENVS_PER_ACTOR,
            "sb3": sb3_atari.SETTINGS,
            "trulyppo_preset": res["preset"],
        },
        "rows": rows,
        "emulator": {"env_step_s": step_s, "bound_sps": bound, "cores": C.CORES},
        "chunk": res["chunk"],
        "notes": res["notes"],
        "failures": failures,
        "raw": {
            c: [{k: v for k, v in r.items() if k != "rss_samples"} for r in runs[c]]
            for c in res["cases"]
        },
    }


def _range(st: dict[str, Any], spec: str) -> str:
    return f"{C.fmt(st['min'], spec)}-{C.fmt(st['max'], spec)}" if st["n"] else "n/a"


def print_report(s: dict[str, Any]) -> None:
    cfg = s["config"]
    print(
        f"\n## Atari training throughput, {cfg['env']}\n\n"
        f"paper's Atari setting (ppo): {cfg['batch']} samples/update (8 envs x 128 steps), "
        f"4 epochs x 4 minibatches, Nature CNN; {cfg['steps_per_run']} env steps per run, "
        f"median of {cfg['repeats']} alternated runs, first {cfg['warmup_updates']} updates "
        f"excluded (start-up); {time.strftime('%Y-%m-%d %H:%M')}, nproc {C.CORES}, commit "
        f"{C.git_commit()}\n"
    )
    head = [
        "system",
        "env steps/s",
        "range",
        "vs SB3",
        "of bound",
        "update s / 1024 samples",
        "CPU core-s / 1024",
        "cores used",
        "start-up s",
        "peak RSS MB",
        "load (1 min) per run",
        "others' cores per run",
    ]
    body = []
    for row in s["rows"].values():
        st = row["steady_sps"]
        ok = "" if row["runs_ok"] == row["runs"] else f" ({row['runs_ok']}/{row['runs']} ok)"
        body.append(
            [
                row["label"] + ok,
                C.fmt(st["median"], ".1f"),
                _range(st, ".1f"),
                C.fmt(row["vs_sb3"], ".2f", "x"),
                C.fmt(100 * row["of_bound"], ".0f", "%"),
                C.fmt(row["update_s_per_1024"]["median"], ".2f"),
                C.fmt(row["cpu_s_per_1024"]["median"], ".2f"),
                C.fmt(row["steady_cpu_cores"]["median"], ".2f"),
                C.fmt(row["startup_s"]["median"], ".1f"),
                C.fmt(row["peak_rss_mb"]["median"]),
                "/".join(f"{x:.1f}" for x in row["load"]),
                "/".join(C.fmt(x, ".1f") for x in row["other_cores_during"]),
            ]
        )
    print(C.table(head, body, markdown=True))
    e = s["emulator"]
    print(
        f"\nemulator bound: one preprocessed env step {C.fmt(1e3 * e['env_step_s'], '.2f')} ms "
        f"alone (SB3's AtariWrapper + 4-frame stack, random actions) -> {e['cores']} cores x "
        f"{C.fmt(1 / e['env_step_s'] if e['env_step_s'] else math.nan)} = "
        f"{C.fmt(e['bound_sps'])} env steps/s with no inference and no update"
    )
    print(
        "update s / 1024 samples: trulyppo update_seconds / (samples / 1024) of updates.jsonl; "
        "SB3 the seconds of train() per iteration. CPU and cores: the run's whole process tree "
        "(trulyppo: learner, actors, Ray daemons). others' cores: other users of the machine "
        "during the run."
    )
    c = s["chunk"]
    print(f"\n## chunk on the wire ({cfg['env']}, one actor)\n")
    if c["ok"]:
        rows = [
            ["chunk", f"{c['envs']} envs x {c['steps_per_env']} steps = {c['samples']} samples"],
            ["observations", f"{c['obs_dtype']} {tuple(c['obs_shape'])}"],
            ["encoded bytes", f"{c['bytes']:,} ({c['bytes'] / 2**20:.2f} MiB)"],
            ["bytes per sample", f"{c['bytes_per_sample']:,.0f}"],
            ["observation arrays' share", f"{100 * c['obs_share']:.1f}%"],
            ["of the message limit", f"{100 * c['bytes'] / c['max_message_bytes']:.0f}% "
             f"of {c['max_message_bytes'] / 2**20:.0f} MiB"],
            ["encode", f"{1e3 * c['encode_s']:.1f} ms"],
            ["collect (this chunk)", f"{c['collect_s']:.2f} s (env {c['collect_env_s']:.2f} s, "
             f"inference {c['collect_inference_s']:.2f} s)"],
        ]  # fmt: skip
        print(C.table(["", "value"], rows, markdown=True))
        top = ", ".join(f"{k} {v:,}" for k, v in list(c["field_bytes"].items())[:4])
        print(f"\nlargest arrays (bytes): {top}")
    else:
        print(f"not measured: {c['error']}")
    for n in s["notes"]:
        print(f"note: {n}")
    for case, tails in s["failures"].items():
        for t in tails:
            last = [ln for ln in t.strip().splitlines() if ln.strip()][-1:] or ["(no output)"]
            print(f"FAILED {LABELS[case]}: {last[0]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ALE/Breakout-v5", help="ALE/<Game>-v5 or <Game>NoFrameskip-v4")
    p.add_argument("--steps", type=int, default=20480, help="env steps per run (all systems)")
    p.add_argument("--repeats", type=int, default=3, help="runs per system (median)")
    p.add_argument("--warmup", type=int, default=2, help="updates excluded as start-up")
    p.add_argument("--modes", default="sync,async", help="trulyppo modes, comma-separated")
    p.add_argument("--baselines", default="sb3", help="sb3 or '' (none)")
    C.add_quiet_args(p)
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    p.add_argument("--json", metavar="FILE", default=None, help="also write results as JSON")
    p.add_argument("--work-dir", default=None, help="keep run dirs, logs and SB3's games here")
    args = p.parse_args(argv)
    args.modes = [m for m in args.modes.split(",") if m]
    args.baselines = [b for b in args.baselines.split(",") if b]
    if any(m not in ("sync", "async") for m in args.modes):
        p.error("--modes: sync and/or async")
    if any(b != "sb3" for b in args.baselines):
        p.error("--baselines: sb3 or ''")
    if args.repeats < 1 or args.steps < 2 * BATCH or args.warmup < 1:
        p.error(f"need --repeats >= 1, --warmup >= 1 and --steps >= {2 * BATCH}")
    args.warmup_note = ""
    if args.steps < (args.warmup + 1) * BATCH:
        w = args.steps // BATCH - 1
        args.warmup_note = f"--warmup {args.warmup} lowered to {w}: {args.steps} steps"
        args.warmup = w
    with C.work_dir(args.work_dir, "bench_atari-") as work:
        s = summarise(benchmark(args, work), args)
    print_report(s)
    C.write_json(args.json, s)
    return 0


if __name__ == "__main__":
    os.chdir(C.ROOT)
    sys.exit(main())
