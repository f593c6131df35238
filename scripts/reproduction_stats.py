"""The numbers behind docs/results/README.md's investigation, from `trulyppo compare` grids.

    python scripts/reproduction_stats.py GRID_DIR [GRID_DIR ...] --out FILE.md

For every env and variant found (mean over seeds, with the per-seed values):

- the mean return of the stochastic training episodes and of the deterministic evaluations in
  the window [250k, 300k) (the issue's first observation);
- the max KL per 100k-step window (``kl_max``: after the update over the whole batch; and the
  authors' definition ``kl_max_last_epoch``: last epoch, before each minibatch's step) and over
  the first 60k steps;
- the share of updates whose max KL exceeds the surrogate's delta, and the mean KL;
- the gap between the evaluation and the training measure (b).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from trulyppo import measures as M
from trulyppo_app.compare import RunResult, load_results


def _col(r: RunResult, key: str) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for u in r.updates:
        x, y = u.get("env_steps"), u.get(key)
        if isinstance(x, int | float) and isinstance(y, int | float) and math.isfinite(y):
            xs.append(float(x))
            ys.append(float(y))
    return np.asarray(xs), np.asarray(ys)


def _window_max(r: RunResult, key: str, lo: float, hi: float) -> float:
    x, y = _col(r, key)
    sel = (x > lo) & (x <= hi)
    return float(y[sel].max()) if sel.any() else math.nan


def _fmt(vals: Sequence[float], digits: int = 0) -> str:
    v = [x for x in vals if math.isfinite(x)]
    if not v:
        return "—"
    m = float(np.mean(v))
    per = ", ".join(f"{x:.{digits}f}" for x in vals)
    return f"{m:.{digits}f} ({per})"


def report(dirs: Sequence[Path]) -> list[str]:
    runs = [r for d in dirs for r in load_results(d) if r.finished]
    by: dict[tuple[str, str], list[RunResult]] = {}
    for r in sorted(runs, key=lambda r: (r.env_id, r.label, r.seed)):
        by.setdefault((r.env_id, r.label), []).append(r)
    for (env, label), rs in by.items():
        if len({r.total_steps for r in rs}) > 1:
            raise SystemExit(f"{env} {label}: runs of different lengths; give one grid at a time")
    out = [
        "# Reproduction statistics",
        "",
        "Produced by `python scripts/reproduction_stats.py "
        + " ".join(str(d) for d in dirs)
        + "`. Mean over seeds (per-seed values).",
        "",
    ]
    out += [
        "## Mean return in [250k, 300k)",
        "",
        "| env | variant | seeds | training episodes | deterministic evaluations |",
        "|---|---|---|---|---|",
    ]
    for (env, label), rs in by.items():
        if rs[0].total_steps < 300_000:
            continue
        tr = [M.window_mean(r.train_steps, r.train_returns, 250_000, 300_000) for r in rs]
        ev = [M.window_mean(r.eval_steps, r.eval_returns, 250_000, 300_000) for r in rs]
        out.append(f"| {env} | {label} | {len(rs)} | {_fmt(tr)} | {_fmt(ev)} |")
    out += [
        "",
        "## Evaluation vs training episodes: the average over the last 40 %",
        "",
        "| env | variant | seeds | eval | train | eval - train |",
        "|---|---|---|---|---|---|",
    ]
    for (env, label), rs in by.items():
        ev = [M.last_fraction_mean(r.eval_steps, r.eval_returns, r.total_steps) for r in rs]
        tr = [M.last_fraction_mean(r.train_steps, r.train_returns, r.total_steps) for r in rs]
        gap = [a - b for a, b in zip(ev, tr, strict=True)]
        out.append(f"| {env} | {label} | {len(rs)} | {_fmt(ev)} | {_fmt(tr)} | {_fmt(gap)} |")
    for key, title in (
        ("kl_max", "after the update, whole batch (ours, the paper's captions)"),
        ("kl_max_last_epoch", "last epoch, before each minibatch's step (the authors' code)"),
    ):
        out += [
            "",
            f"## Max KL per 100k-step window: {title}",
            "",
            "| env | variant | first 60k | "
            + " | ".join(f"{k * 100}-{(k + 1) * 100}k" for k in range(10))
            + " |",
            "|---|---|---|" + "---|" * 10,
        ]
        for (env, label), rs in by.items():
            if not all(_col(r, key)[0].size for r in rs) or rs[0].total_steps < 1_000_000:
                continue
            first = _fmt([_window_max(r, key, 0, 60_000) for r in rs], 3)
            cells = []
            for k in range(10):
                lo, hi = k * 100_000, (k + 1) * 100_000
                cells.append(f"{np.nanmean([_window_max(r, key, lo, hi) for r in rs]):.3f}")
            out.append(f"| {env} | {label} | {first} | " + " | ".join(cells) + " |")
    out += [
        "",
        "## How often the max KL exceeds delta, and the mean KL",
        "",
        "| env | variant | delta | updates with kl_max > delta | mean kl_mean | mean kl_max "
        "| mean entropy, last 40 % |",
        "|---|---|---|---|---|---|---|",
    ]
    for (env, label), rs in by.items():
        import yaml

        cfg = yaml.safe_load((rs[0].path / "config.yaml").read_text())
        delta = cfg.get("surrogate_params", {}).get("delta")
        share, klm, klx, ent = [], [], [], []
        for r in rs:
            _, kmax = _col(r, "kl_max")
            _, kmean = _col(r, "kl_mean")
            x, e = _col(r, "entropy")
            if delta is not None:
                share.append(float((kmax > delta).mean()))
            klm.append(float(kmean.mean()))
            klx.append(float(kmax.mean()))
            late = x > 0.6 * r.total_steps
            ent.append(float(e[late].mean()) if late.any() else math.nan)
        out.append(
            f"| {env} | {label} | {delta if delta is not None else '—'} | "
            f"{_fmt(share, 2) if share else '—'} | {_fmt(klm, 4)} | {_fmt(klx, 3)} | "
            f"{_fmt(ent, 2)} |"
        )
    out += _versus_ppo(by)
    out.append("")
    return out


def _to_threshold(rs: list[RunResult], threshold: float) -> list[float]:
    """Evaluation timesteps (x1000) to the threshold per seed; a seed that never gets there
    counts as the whole budget (the slowest possible), so it still enters the test."""
    out = []
    for r in rs:
        t = M.timesteps_to_threshold(r.eval_steps, r.eval_returns, threshold)
        out.append((t if t is not None else float(r.total_steps)) / 1000)
    return out


def _versus_ppo(by: dict[tuple[str, str], list[RunResult]]) -> list[str]:
    """Each variant against its reference on the same env: a variant with overrides
    (``truly-ppo (alpha=20)``) against its own surrogate without them, on the seeds both have
    (an ablation); a plain surrogate against ppo. The difference in the two measures (from the
    deterministic evaluations) and an exact permutation test over seeds."""
    out = [
        "",
        "## Against the reference: difference over seeds and exact permutation p (evaluations)",
        "",
        "| env | variant | reference | seeds | last 40 %: diff | p "
        "| timesteps to threshold (x1000): diff of medians | p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (env, label), rs in by.items():
        ablation = " (" in label
        ref_label = label.split(" (")[0] if ablation else "ppo"
        seeds = {r.seed for r in rs}
        base = [r for r in by.get((env, ref_label), []) if not ablation or r.seed in seeds]
        if label == ref_label or not base:
            continue
        last = [M.last_fraction_mean(r.eval_steps, r.eval_returns, r.total_steps) for r in rs]
        ref = [M.last_fraction_mean(r.eval_steps, r.eval_returns, r.total_steps) for r in base]
        cells = [f"{np.mean(last) - np.mean(ref):+.0f}", f"{M.permutation_p(last, ref):.2f}"]
        thr = M.threshold_of(env)
        if thr is not None:
            ours, theirs = _to_threshold(rs, thr), _to_threshold(base, thr)
            cells += [
                f"{np.median(ours) - np.median(theirs):+.0f}",
                f"{M.permutation_p(ours, theirs):.2f}",
            ]
        else:
            cells += ["—", "—"]
        out.append(
            f"| {env} | {label} | {ref_label} | {len(rs)} vs {len(base)} | "
            + " | ".join(cells)
            + " |"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    a.out.write_text("\n".join(report(a.dirs)) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
