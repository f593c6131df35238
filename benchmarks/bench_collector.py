"""Before/after of the actor-side hot loops: ``Collector.collect`` and ``gae``.

"before" is the code at ``--base-rev`` (default: the commit before the two speedups), loaded
from git into a module of its own; "after" is the working tree. Both run in this process,
interleaved repeat by repeat (the order rotating), so machine load hits both alike. Every
repeat also checks the results are identical: every field of the two chunks, and the two GAE
outputs (max |diff| must be 0.0).

- collector: Hopper-v5, 1024 steps per env, 1 env (the paper's layout) and 16 envs, observation
  normalisation on (a fixed normaliser state), the same weights; microseconds per env step,
  wall clock and this thread's CPU time (steadier on a shared machine: waiting for a core is
  not counted).
- gae: one [1024, V] chunk with terminations and truncations; milliseconds per call.

Usage: ``python benchmarks/bench_collector.py [--repeats 9] [--envs 1,16] [--gae-envs 1,4,8,16]
[--base-rev REV] [--json FILE]``
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import dataclasses
import subprocess
import sys
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from trulyppo.chunk import Chunk
from trulyppo.gae import gae
from trulyppo.policy import ActorCritic, PolicySpec
from trulyppo.rollout import Collector

#: the commit before the collector and GAE speedups (docs/performance.md "Proposed fixes")
BASE_REV = "c90bc2e"
ENV, STEPS = "Hopper-v5", 1024


def load_module(rev: str, path: str, name: str) -> types.ModuleType:
    """``path`` as it was at ``rev``, as a fresh module (its imports resolve to this tree)."""
    src = subprocess.run(
        ["git", "-C", str(C.ROOT), "show", f"{rev}:{path}"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    mod = types.ModuleType(name)
    mod.__file__ = f"{rev}:{path}"
    sys.modules[name] = mod  # dataclasses look their module up while the class is built
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


def chunk_diff(a: Chunk, b: Chunk) -> list[str]:
    """Names of the fields that differ (arrays: shape, dtype or any value; NaN equals NaN)."""
    bad = []
    for f in dataclasses.fields(Chunk):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            same = x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y, True)
        else:
            same = x == y
        if not same:
            bad.append(f.name)
    return bad


def bench_collector(before: Any, envs: int, repeats: int) -> dict[str, Any]:
    spec = PolicySpec(11, "box", 3, (64, 64), init_log_std=0.0)
    state = ActorCritic(spec, seed=1, dtype=torch.float32).numpy_state()
    rng = np.random.default_rng(0)
    norm = {"mean": rng.normal(size=11), "var": rng.uniform(0.5, 2.0, size=11)}
    ids = list(range(envs))
    cols = {
        "before": before.Collector(ENV, ids, 3, spec, STEPS, "bench", "inproc-0"),
        "after": Collector(ENV, ids, 3, spec, STEPS, "bench", "inproc-0"),
    }
    for c in cols.values():
        c.set_weights(1, state, norm)
    us: dict[str, list[float]] = {"before": [], "after": []}
    cpu_us: dict[str, list[float]] = {"before": [], "after": []}
    chunks: dict[str, list[Chunk]] = {"before": [], "after": []}
    for _, name in C.alternate(["before", "after"], repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        chunks[name].append(cols[name].collect())
        cpu_us[name].append((time.thread_time() - c0) / (STEPS * envs) * 1e6)
        us[name].append((time.perf_counter() - t0) / (STEPS * envs) * 1e6)
    for c in cols.values():
        c.close()
    diffs = sorted({f for a, b in zip(*chunks.values(), strict=True) for f in chunk_diff(a, b)})
    return {
        "envs": envs,
        "us_per_env_step": {k: C.summary(v) for k, v in us.items()},
        "cpu_us_per_env_step": {k: C.summary(v) for k, v in cpu_us.items()},
        "diff": diffs,
    }


def gae_case(V: int, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return dict(
        rewards=rng.normal(size=(STEPS, V)),
        values=rng.normal(size=(STEPS, V)),
        terminated=rng.random((STEPS, V)) < 0.005,
        truncated=rng.random((STEPS, V)) < 0.001,
        final_values=rng.normal(size=(STEPS, V)),
        bootstrap_values=rng.normal(size=V),
        gamma=0.99,
        lam=0.95,
    )


def bench_gae(before: Any, V: int, repeats: int, calls: int = 50) -> dict[str, Any]:
    case = gae_case(V)
    fns: dict[str, Callable[..., Any]] = {"before": before.gae, "after": gae}
    ms: dict[str, list[float]] = {"before": [], "after": []}
    for _, name in C.alternate(["before", "after"], repeats):
        ms[name].append(C.median(C.timed(lambda f=fns[name]: f(**case), calls)) * 1e3)
    (a0, r0), (a1, r1) = before.gae(**case), gae(**case)
    max_diff = max(float(np.abs(a0 - a1).max()), float(np.abs(r0 - r1).max()))
    return {"V": V, "ms_per_call": {k: C.summary(v) for k, v in ms.items()}, "max_diff": max_diff}


def row(what: str, res: dict[str, Any], key: str, unit: str, same: str) -> list[str]:
    b, a = res[key]["before"], res[key]["after"]
    spread = f"{b['min']:.3g}-{b['max']:.3g} / {a['min']:.3g}-{a['max']:.3g}"
    ratio = C.ratio(b["median"], a["median"])
    return [
        what,
        f"{b['median']:.4g} {unit}",
        f"{a['median']:.4g} {unit}",
        f"{ratio:.2f}x",
        spread,
        same,
    ]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=9, help="interleaved repeats per case")
    p.add_argument("--base-rev", default=BASE_REV, help="git revision of the 'before' code")
    p.add_argument("--envs", default="1,16", help="collector cases: envs per collector")
    p.add_argument("--gae-envs", default="1,4,8,16", help="GAE cases: env columns per chunk")
    p.add_argument("--json", default=None, help="write the measurements here")
    args = p.parse_args()
    before_rollout = load_module(args.base_rev, "src/trulyppo/rollout.py", "_before_rollout")
    before_gae = load_module(args.base_rev, "src/trulyppo/gae.py", "_before_gae")
    C.log(f"before = {args.base_rev}, after = working tree ({C.git_commit()}); {C.load_str()}")
    res: dict[str, Any] = {"meta": C.meta(), "base_rev": args.base_rev, "collector": [], "gae": []}
    rows = []
    for envs in [int(x) for x in args.envs.split(",") if x]:
        r = bench_collector(before_rollout, envs, args.repeats)
        res["collector"].append(r)
        same = "identical" if not r["diff"] else "DIFFER: " + ",".join(r["diff"])
        rows.append(row(f"collect, {envs} env(s), wall", r, "us_per_env_step", "us/step", same))
        rows.append(row(f"collect, {envs} env(s), CPU", r, "cpu_us_per_env_step", "us/step", same))
    for V in [int(x) for x in args.gae_envs.split(",") if x]:
        r = bench_gae(before_gae, V, args.repeats)
        res["gae"].append(r)
        same = f"max |diff| {r['max_diff']}"
        rows.append(row(f"gae [{STEPS}, {V}]", r, "ms_per_call", "ms", same))
    headers = [
        "case",
        "before (median)",
        "after (median)",
        "ratio",
        "spread (min-max) b / a",
        "results",
    ]
    print(C.table(headers, rows))
    print(
        f"{args.repeats} interleaved repeats per case; {C.load_str()} (the machine may be shared)"
    )
    C.write_json(args.json, res)


if __name__ == "__main__":
    main()
