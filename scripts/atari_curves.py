"""Learning curves of Atari runs side by side: raw full-game scores against env steps.

    python scripts/atari_curves.py --run trulyppo=RUN_DIR --games sb3=GAMES.jsonl \\
        --random 1.4 --out docs/results/atari-breakout.png

``--run NAME=RUN_DIR`` reads ``RUN_DIR/episodes.jsonl`` (trulyppo); ``--games NAME=FILE`` a file
of the same lines (``benchmarks/sb3_atari.py --episodes-out``). Each curve is the mean of the
last ``--window`` games; the table printed (markdown) gives that mean at a few budgets.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from trulyppo_learner.jsonl import read_jsonl


def games(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(env_steps, raw score) of every finished game, in order."""
    recs = read_jsonl(path).records
    return (
        np.array([r["env_steps"] for r in recs], np.int64),
        np.array([r["return"] for r in recs], np.float64),
    )


def trailing_mean(scores: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` games at each game (fewer at the start)."""
    c = np.cumsum(np.insert(scores, 0, 0.0))
    i = np.arange(1, len(scores) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def at(steps: np.ndarray, curve: np.ndarray, budget: int) -> float:
    """The curve's value at the last game that ended by ``budget`` env steps."""
    k = np.searchsorted(steps, budget, side="right") - 1
    return float(curve[k]) if k >= 0 else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN_DIR")
    p.add_argument("--games", action="append", default=[], metavar="NAME=FILE")
    p.add_argument("--window", type=int, default=30, help="games per mean")
    p.add_argument("--random", type=float, default=None, help="a random policy's mean score")
    p.add_argument("--title", default="ALE/Breakout-v5")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    sources = [(n, Path(d) / "episodes.jsonl") for n, d in (x.split("=", 1) for x in a.run)]
    sources += [(n, Path(f)) for n, f in (x.split("=", 1) for x in a.games)]
    if not sources:
        p.error("give at least one --run or --games")
    fig, ax = plt.subplots(figsize=(7, 4))
    rows = []
    for name, path in sources:
        steps, scores = games(path)
        curve = trailing_mean(scores, a.window)
        ax.plot(steps, curve, label=f"{name} ({len(scores)} games)")
        budgets = [b for b in (50_000, 100_000, 150_000, 200_000) if b <= steps[-1] + 1024]
        rows.append((name, [(b, at(steps, curve, b)) for b in budgets], float(curve[-1])))
    if a.random is not None:
        ax.axhline(a.random, color="grey", ls="--", label=f"random ({a.random:.2f})")
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"raw game score, mean of last {a.window} games")
    ax.set_title(a.title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=120)
    budgets = sorted({b for _, pts, _ in rows for b, _ in pts})
    print("| system | " + " | ".join(f"{b // 1000}k" for b in budgets) + " | final |")
    print("|---" * (len(budgets) + 2) + "|")
    for name, pts, final in rows:
        d = dict(pts)
        cells = [f"{d[b]:.2f}" if b in d else "" for b in budgets]
        print(f"| {name} | " + " | ".join(cells) + f" | {final:.2f} |")
    print(f"figure: {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
