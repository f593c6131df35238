"""Throughput vs actor count: ``trulyppo train`` with 1, 2, 4 actors x 1, 4, 16 envs per actor,
and "collection alone" (actors running, the learner only receiving) from 1 to 2 actors.

Part 1, training: Hopper-v5, the paper's update (2048 samples, 10 epochs x 32 minibatches of 64)
held fixed so that every configuration does the same learner work per sample: the chunk length
is ``2048 / (actors x envs per actor)`` steps (2048, 1024, 512, ... 32). Steady-state env
steps/s from updates.jsonl (first ``--warmup`` updates excluded) and the learner's median
update time, per mode (sync, async), median of ``--repeats`` alternated runs.

Part 2, collection alone: the actor service's loop (``trulyppo_actor.actor.ActorLoop``, async
mode, 1 env x 1024 steps) in 1 or 2 plain processes playing Ray slots 0 and 1 (their Zenoh
settings and signing keys as the learner issues them), connected to the learner runtime's own
endpoint (``trulyppo_learner.endpoint.LearnerEndpoint``: its session, the weights broadcaster
holding the initial weights, the mac-checked inbox, decode + validation + the ownership and
replay checks on every chunk), no training. Env steps/s received over ``--window`` seconds
once every actor has delivered 2 chunks (target: 2 actors >= 1.8x 1 actor).

Writes the table to stdout and the figure to ``docs/images/scaling.png`` (``--png``).

Usage: ``python benchmarks/bench_scaling.py [--repeats 3] [--json FILE]``
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import hashlib
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ACTORS = (1, 2, 4)
ENVS = (1, 4, 16)
TARGET_COLLECTION_SCALING = 1.8
RUN_ID = "bench-scaling"
#: the run key both sides of the benchmark share (a real learner makes a random one)
RUN_KEY = b"trulyppo-benchmark-run-key-32byt"


def slot_key(index: int) -> bytes:
    """Slot ``index``'s signing key, known to both processes (a real learner issues a random
    one through Ray)."""
    return hashlib.sha256(RUN_KEY + f"/actor-{index}".encode()).digest()


def _options(port: int) -> Any:
    from trulyppo_learner.runtime_options import RuntimeOptions

    return RuntimeOptions(zenoh_listen=(f"tcp/127.0.0.1:{port}",))


# --------------------------------------------------------------------------------------------
# part 2: collection alone
# --------------------------------------------------------------------------------------------
def actor_main(port: int, index: int, envs: int, steps: int) -> None:
    """One actor process: ActorLoop (async) until SIGTERM."""
    from trulyppo.actor_settings import ActorSettings
    from trulyppo.config import build_config
    from trulyppo_actor.actor import ActorLoop
    from trulyppo_learner.endpoint import actor_zenoh

    cfg = build_config(
        {
            "env_id": "Hopper-v5",
            "mode": "async",
            "envs_per_actor": envs,
            "steps_per_env": steps,
            "checkpoint_every": 0,
        },
        discrete=False,
    )
    zcfg = actor_zenoh(_options(port), index)  # what the learner hands slot ``index``
    env_ids = tuple(range(index * envs, (index + 1) * envs))
    name = f"actor-{index}"
    settings = ActorSettings.for_run(cfg, RUN_ID, name, env_ids, zcfg, RUN_KEY, slot_key(index))
    loop = ActorLoop(settings, incarnation="bench")
    signal.signal(signal.SIGTERM, lambda *_: loop.stop())
    try:
        loop.run()
    finally:
        loop.close()


def collection_alone(
    n_actors: int, envs: int, window: float, timeout: float = 120.0
) -> dict[str, Any]:
    from trulyppo.config import build_config
    from trulyppo_learner.core import Learner
    from trulyppo_learner.endpoint import LearnerEndpoint
    from trulyppo_learner.supervisor import UP, Slot

    steps = 1024
    cfg = build_config(
        {
            "env_id": "Hopper-v5",
            "mode": "async",
            "actors": n_actors,
            "envs_per_actor": envs,
            "steps_per_env": steps,
            "checkpoint_every": 0,
        },
        discrete=False,
    )
    port = C.free_port()
    # the slots are up from the start: the actor processes below play them
    ep = LearnerEndpoint(
        cfg,
        RUN_ID,
        _options(port),
        run_key=RUN_KEY,
        slot_keys=[slot_key(i) for i in range(n_actors)],
        slots=[
            Slot(i, tuple(range(i * envs, (i + 1) * envs)), None, None, state=UP)
            for i in range(n_actors)
        ],
    )
    ep.open()
    ep.publish(Learner(cfg, RUN_ID).weights_message())
    procs = [_start_actor(port, i, envs, steps) for i in range(n_actors)]
    try:
        res = _receive(ep, procs, n_actors, window, timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        ep.close()
    return {**res, "actors": n_actors, "envs_per_actor": envs, "inbox_dropped": ep.inbox.dropped}


def _start_actor(port: int, index: int, envs: int, steps: int) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, __file__, "--_actor", str(port), "--_index", str(index)]
    cmd += ["--_envs", str(envs), "--_steps", str(steps)]
    return subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=C.bench_env()
    )


def _receive(
    ep: Any, procs: list[subprocess.Popen[bytes]], n_actors: int, window: float, timeout: float
) -> dict[str, Any]:
    """Receive for ``window`` seconds once every actor delivered 2 chunks: the rates."""
    arrivals: list[tuple[float, str, int]] = []
    counts: dict[str, int] = {}
    decode_s: list[float] = []
    deadline = time.monotonic() + timeout
    t_start = math.inf
    load = C.load_average()
    while time.monotonic() < deadline:
        msg = ep.inbox.get(0.5)
        if msg is None:
            if any(p.poll() is not None for p in procs):
                raise RuntimeError("an actor process died")
            continue
        t0 = time.monotonic()
        chunk = ep.decode(msg, 0)
        decode_s.append(time.monotonic() - t0)
        if chunk is None:
            raise RuntimeError(f"the learner's endpoint rejected a chunk: {ep.stats}")
        counts[chunk.actor_id] = counts.get(chunk.actor_id, 0) + 1
        arrivals.append((msg.received_at, chunk.actor_id, chunk.env_steps))
        if math.isinf(t_start) and len(counts) == n_actors and min(counts.values()) >= 2:
            t_start = msg.received_at
            load = C.load_average()
            cpu0 = [C.cpu_seconds(p.pid) for p in procs]
            mach0 = C.machine_cpu_seconds()
        if msg.received_at >= t_start + window:
            cpu1 = [C.cpu_seconds(p.pid) for p in procs]
            mach1 = C.machine_cpu_seconds()
            break
    if math.isinf(t_start):
        raise RuntimeError("the actors never reached steady state")
    t_end = arrivals[-1][0]
    steps_in = sum(s for t, _, s in arrivals if t_start < t <= t_end)
    wall = t_end - t_start
    actor_cpu = sum(b - a for a, b in zip(cpu0, cpu1, strict=True))
    busy = mach1[0] - mach0[0]
    return {
        "actor_cpu_cores": actor_cpu / wall,
        "machine_busy_cores": busy / wall,
        "other_cpu_cores": (busy - actor_cpu) / wall,
        "sps": steps_in / (t_end - t_start),
        "window_s": t_end - t_start,
        "chunks": len(arrivals),
        "decode_ms": 1e3 * C.median(decode_s),
        "load": list(load),
    }


# --------------------------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------------------------
def run_train_case(
    case: tuple[str, int, int], r: int, args: argparse.Namespace, work: Path
) -> dict[str, Any]:
    mode, a, v = case
    spe = C.PAPER_BATCH // (a * v)
    return C.run_trulyppo(
        work,
        f"{mode}-a{a}-v{v}-r{r}",
        args.steps,
        mode,
        args.warmup,
        args.timeout,
        actors=a,
        envs_per_actor=v,
        steps_per_env=spe,
        seed=r,
    )


def benchmark(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    train_cases = [(m, a, v) for m in args.modes for a in args.actors for v in args.envs]
    coll_cases = [("collect", a, 1) for a in args.collect_actors]
    ceil_case = [("ceiling", 0, 0)]
    cases = train_cases + coll_cases + ceil_case
    out: dict[Any, list[dict[str, Any]]] = {c: [] for c in cases}
    for r, case in C.alternate(cases, args.repeats):
        kind, a, v = case
        other = C.wait_quiet(args.quiet_threshold, args.quiet_wait)
        C.log(
            f"repeat {r + 1}/{args.repeats}: {kind} {a} actors x {v} envs ({C.load_str()}; "
            f"other load {other:.2f} cores)"
        )
        load = C.load_average()
        if kind == "ceiling":
            res = {
                "ok": True,
                "env_step_s": C.time_env_step(seconds=2.0),
                "update_s": C.time_update(3),
                "inference_s": {e: C.time_inference(num_envs=e, n=2000) for e in args.envs},
            }
        elif kind == "collect":
            try:
                res = {"ok": True, **collection_alone(a, v, args.window)}
            except RuntimeError as e:
                res = {"ok": False, "error": str(e)}
        else:
            res = run_train_case(case, r, args, work)
            res.pop("rss_samples", None)
        res["load_before"] = list(load)
        res["other_load_cores_before"] = other
        out[case].append(res)
        if not res.get("ok"):
            C.log(f"  FAILED: {res.get('error') or res.get('log_tail', '')[-2000:]}")
        elif kind in ("sync", "async"):
            C.log(f"  steady {res['steady_sps']:.0f} sps, update {res['update_s']:.3f} s")
        elif kind == "collect":
            C.log(f"  collection alone {res['sps']:.0f} sps")
    return {"cases": cases, "runs": out}


# (long: one row dict per configuration, field by field)
def summarise(res: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    runs = res["runs"]
    train_rows = []
    for case in res["cases"]:
        kind, a, v = case
        if kind not in ("sync", "async"):
            continue
        ok = [r for r in runs[case] if r.get("ok")]
        train_rows.append(
            {
                "mode": kind,
                "actors": a,
                "envs_per_actor": v,
                "steps_per_env": C.PAPER_BATCH // (a * v),
                "sps": C.summary([r["steady_sps"] for r in ok]),
                "update_s": C.summary([r["update_s"] for r in ok]),
                "collect_s": C.summary([r["collect_s"] for r in ok]),
                "peak_rss_mb": C.summary([r["peak_rss_mb"] for r in ok]),
                "cpu_ms_per_2048": C.summary([r["steady_cpu_ms_per_2048"] for r in ok]),
                "others_during": [r.get("other_cores_during", math.nan) for r in runs[case]],
                "runs_ok": len(ok),
                "runs": len(runs[case]),
                "load": [r["load_before"][0] for r in runs[case]],
                "other_cores": [r["other_load_cores_before"] for r in runs[case]],
            }
        )
    coll_rows = []
    for case in res["cases"]:
        kind, a, v = case
        if kind != "collect":
            continue
        ok = [r for r in runs[case] if r.get("ok")]
        coll_rows.append(
            {
                "actors": a,
                "envs_per_actor": v,
                "sps": C.summary([r["sps"] for r in ok]),
                "decode_ms": C.median([r["decode_ms"] for r in ok]),
                "actor_cpu_cores": C.median([r["actor_cpu_cores"] for r in ok]),
                "other_cpu_cores": C.median([r["other_cpu_cores"] for r in ok]),
                "per_run": [
                    {k: r[k] for k in ("sps", "actor_cpu_cores", "other_cpu_cores", "load")}
                    for r in ok
                ],
                "runs_ok": len(ok),
                "runs": len(runs[case]),
                "load": [r["load_before"][0] for r in runs[case]],
                "other_cores": [r["other_load_cores_before"] for r in runs[case]],
            }
        )
    base = next((r["sps"]["median"] for r in coll_rows if r["actors"] == 1), math.nan)
    for r in coll_rows:
        r["vs_1_actor"] = C.ratio(r["sps"]["median"], base)
        r["sps_per_actor_core"] = C.ratio(r["sps"]["median"], r["actor_cpu_cores"])
    base_eff = next((r["sps_per_actor_core"] for r in coll_rows if r["actors"] == 1), math.nan)
    for r in coll_rows:
        # what n actors would give with n free cores at the per-core rate measured here
        r["per_core_vs_1_actor"] = C.ratio(r["sps_per_actor_core"], base_eff)
        r["projected_vs_1_actor"] = r["actors"] * r["per_core_vs_1_actor"]
    two = next((r["vs_1_actor"] for r in coll_rows if r["actors"] == 2), math.nan)
    two_proj = next((r["projected_vs_1_actor"] for r in coll_rows if r["actors"] == 2), math.nan)
    ceil_runs = [r for r in runs[("ceiling", 0, 0)] if r.get("ok")]
    env_step = C.median([r["env_step_s"] for r in ceil_runs])
    update = C.median([r["update_s"] for r in ceil_runs])
    ceilings = {}
    for v in args.envs:
        inf = C.median([r["inference_s"][v] for r in ceil_runs]) / v
        ceilings[v] = C.Ceiling(env_step, inf, update).as_dict()
    return {
        "config": {
            "steps_per_run": args.steps,
            "repeats": args.repeats,
            "warmup_updates": args.warmup,
            "window_s": args.window,
        },
        "train": train_rows,
        "collection_alone": coll_rows,
        "collection_scaling_2_vs_1": two,
        "collection_scaling_2_vs_1_projected": two_proj,
        "collection_target": TARGET_COLLECTION_SCALING,
        "collection_verdict": C.verdict(two, TARGET_COLLECTION_SCALING),
        "ceiling_by_envs_per_actor": ceilings,
    }


# (long: table layouts, one statement per column)
def print_report(s: dict[str, Any]) -> None:
    cfg = s["config"]
    print(
        f"\nscaling, Hopper-v5, update fixed at 2048 samples (chunk = 2048 / (actors x envs) "
        f"steps), {cfg['steps_per_run']} env steps per run, median of {cfg['repeats']} "
        f"alternated runs, first {cfg['warmup_updates']} updates excluded; {C.CORES} cores"
    )
    head = [
        "mode",
        "actors",
        "envs/actor",
        "chunk steps",
        "steady sps",
        "min-max",
        "update s",
        "learner waits s",
        "CPU ms/2048",
        "load",
        "others' cores",
    ]
    rows = []
    for r in s["train"]:
        rows.append(
            [
                r["mode"],
                r["actors"],
                r["envs_per_actor"],
                r["steps_per_env"],
                C.fmt(r["sps"]["median"]),
                f"{C.fmt(r['sps']['min'])}-{C.fmt(r['sps']['max'])}",
                C.fmt(r["update_s"]["median"], ".3f"),
                C.fmt(r["collect_s"]["median"], ".3f"),
                C.fmt(r.get("cpu_ms_per_2048", {}).get("median", math.nan)),
                "/".join(f"{x:.1f}" for x in r["load"]),
                "/".join(f"{x:.1f}" for x in r.get("others_during", [])),
            ]
        )
    print(C.table(head, rows))
    print(
        "(CPU ms/2048: CPU time of all processes of the run per 2048 samples in the steady "
        "window; others' cores: what other users kept busy during each run)"
    )
    print(
        "\ncollection alone (ActorLoop processes, async, 1 env x 1024 steps; the receiver "
        f"decodes every chunk, no training), {cfg['window_s']:g} s window:"
    )
    head = [
        "actors",
        "envs/actor",
        "env steps/s",
        "min-max",
        "vs 1 actor",
        "decode ms",
        "actor CPU (cores)",
        "sps per actor-core",
        "per-core vs 1",
        "rest of machine (cores)",
        "load",
    ]
    rows = [
        [
            r["actors"],
            r["envs_per_actor"],
            C.fmt(r["sps"]["median"]),
            f"{C.fmt(r['sps']['min'])}-{C.fmt(r['sps']['max'])}",
            C.fmt(r["vs_1_actor"], ".2f", "x"),
            C.fmt(r["decode_ms"], ".2f"),
            C.fmt(r["actor_cpu_cores"], ".2f"),
            C.fmt(r.get("sps_per_actor_core", math.nan)),
            C.fmt(r.get("per_core_vs_1_actor", math.nan), ".2f", "x"),
            C.fmt(r["other_cpu_cores"], ".2f"),
            "/".join(f"{x:.1f}" for x in r["load"]),
        ]
        for r in s["collection_alone"]
    ]
    print(C.table(head, rows))
    print("\nceiling (parts measured alone; inference per env when batched over V envs):")
    for v, c in s["ceiling_by_envs_per_actor"].items():
        print(
            f"  V={v:>2}: env.step {c['env_step_us']:.0f} us + inference "
            f"{c['inference_us']:.1f} us/env, update {c['update_s']:.3f} s -> "
            f"{c['cores']}-core ceiling {c['ceiling_sps']:.0f} sps "
            f"(collection alone, 1 core per actor: "
            f"{1e6 / (c['env_step_us'] + c['inference_us']):.0f} sps per actor)"
        )
    print(
        f"target collection alone 2 actors >= {s['collection_target']:g}x 1 actor: "
        f"{s['collection_verdict']} ({C.fmt(s['collection_scaling_2_vs_1'], '.2f', 'x')}; "
        f"with 2 free cores at the per-core rates measured: "
        f"{C.fmt(s.get('collection_scaling_2_vs_1_projected', math.nan), '.2f', 'x')})"
    )


# (long: one matplotlib call per figure element)
def plot(s: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.6))
    styles = {"sync": "-", "async": "--"}
    colors = {1: "tab:blue", 4: "tab:orange", 16: "tab:green"}
    shift = {"sync": -0.04, "async": 0.04}
    for mode in ("sync", "async"):
        for v in sorted({r["envs_per_actor"] for r in s["train"]}):
            rows = [r for r in s["train"] if r["mode"] == mode and r["envs_per_actor"] == v]
            if not rows:
                continue
            xs = [r["actors"] * (1 + shift[mode]) for r in rows]
            med = [r["sps"]["median"] for r in rows]
            err = [
                [m - r["sps"]["min"] for m, r in zip(med, rows, strict=True)],
                [r["sps"]["max"] - m for m, r in zip(med, rows, strict=True)],
            ]
            kw = {"color": colors.get(v), "label": f"{mode}, {v} env/actor", "marker": "o"}
            ax1.errorbar(xs, med, yerr=err, linestyle=styles[mode], capsize=3, **kw)
            ax2.plot(xs, [1e3 * r["update_s"]["median"] for r in rows], styles[mode], **kw)
    coll = s["collection_alone"]
    if coll:
        ax1.plot(
            [r["actors"] for r in coll],
            [r["sps"]["median"] for r in coll],
            ":",
            marker="s",
            color="black",
            label="collection alone (no training)",
        )
    c1 = s["ceiling_by_envs_per_actor"].get(1) or s["ceiling_by_envs_per_actor"].get("1")
    if c1:
        ax1.axhline(c1["ceiling_sps"], color="grey", lw=0.8, ls="-.")
        ax1.annotate(
            f"{C.CORES}-core ceiling, 1 env/actor ({c1['ceiling_sps']:.0f})",
            (0.02, c1["ceiling_sps"]),
            xycoords=("axes fraction", "data"),
            fontsize=7,
            va="bottom",
            color="grey",
        )
    for ax in (ax1, ax2):
        ax.set_xscale("log", base=2)
        ticks = sorted({r["actors"] for r in s["train"]} | {r["actors"] for r in coll})
        ax.set_xticks(ticks)
        ax.set_xticklabels([str(t) for t in ticks])
        ax.set_xlabel("actors (processes)")
        ax.grid(alpha=0.3)
    ax1.set_ylabel("env steps/s, steady state (median, min-max)")
    ax1.set_ylim(bottom=0)
    ax2.set_ylabel("learner update time per 2048 samples (ms, median)")
    ax2.set_ylim(bottom=0)
    ax1.legend(fontsize=7, loc="lower right")
    ax2.legend(fontsize=7, loc="lower right")
    fig.suptitle(
        f"trulyppo, Hopper-v5, {C.CORES} cores (shared machine): throughput and update time vs "
        f"actors, median of {s['config']['repeats']} runs",
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20480, help="env steps per training run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=2, help="updates excluded as start-up")
    p.add_argument("--modes", default="sync,async")
    p.add_argument("--actors", type=_ints, default=ACTORS, help="e.g. 1,2,4")
    p.add_argument("--envs", type=_ints, default=ENVS, help="envs per actor, e.g. 1,4,16")
    p.add_argument(
        "--collect-actors",
        type=_ints,
        default=(1, 2),
        help="actor counts of the collection-alone part ('' to skip)",
    )
    p.add_argument("--window", type=float, default=15.0, help="collection-alone window (s)")
    C.add_quiet_args(p)
    p.add_argument("--timeout", type=float, default=900.0)
    p.add_argument("--png", default=str(C.ROOT / "docs" / "images" / "scaling.png"))
    p.add_argument("--json", metavar="FILE", default=None)
    p.add_argument("--work-dir", default=None)
    p.add_argument(
        "--replot", metavar="JSON", default=None, help="only redraw --png from a --json result"
    )
    p.add_argument("--_actor", dest="actor_port", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--_index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--_envs", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--_steps", type=int, default=1024, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.actor_port is not None:
        actor_main(args.actor_port, args._index, args._envs, args._steps)
        return 0
    if args.replot:
        import json

        s = json.loads(Path(args.replot).read_text())
        print_report(s)
        plot(s, Path(args.png))
        print(f"figure: {args.png}")
        return 0
    args.modes = [m for m in args.modes.split(",") if m]
    for a in args.actors:
        for v in args.envs:
            if C.PAPER_BATCH % (a * v):
                p.error(f"2048 is not divisible by {a} actors x {v} envs")
    with C.work_dir(args.work_dir, "bench_scal-") as work:
        s = summarise(benchmark(args, work), args)
    print_report(s)
    if args.png:
        plot(s, Path(args.png))
        print(f"figure: {args.png}")
    C.write_json(args.json, s)
    return 0


if __name__ == "__main__":
    os.chdir(C.ROOT)
    sys.exit(main())
