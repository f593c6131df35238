"""The paper's figure set from run directories (``trulyppo plot RUN_DIR... --out FILE.png``).

Each run directory holds ``config.yaml`` (``surrogate``, ``env_id``, ``seed``), ``updates.jsonl``
(one line per update, the diagnostics of docs/algorithm.md) and ``episodes.jsonl``
(``env_steps``, ``return``, ``length`` per finished episode), and ``evals.jsonl`` when the run
evaluated. Runs are grouped by surrogate (or by a given label); for each group every seed's curve
is interpolated onto a common timestep grid and drawn as the mean across seeds with a shaded band
of +- half the standard deviation, as the paper's figures do. Episode returns are smoothed per
seed (trailing mean over ``smooth_episodes`` episodes) before the interpolation; the per-update
diagnostics are not smoothed (spikes of the max ratio / max KL are the point).

The max-ratio and max-KL panels are log-scale (ticks as plain numbers) with the constraints drawn:
``1 + eps`` (eps = 0.2, the clip range every run's clip fraction is measured against) on the ratio
panel, and each surrogate's ``delta`` (from ``surrogate_params`` in its config.yaml, when it has
one) on the KL panel, dashed in the surrogate's colour.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import yaml

from trulyppo.errors import InputError
from trulyppo_learner.jsonl import read_records

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # after matplotlib.use: the backend must be chosen first
from matplotlib.ticker import FuncFormatter, LogLocator

#: fixed output geometry: FIG_SIZE_IN * DPI = 1800 x 1000 pixels
FIG_SIZE_IN: tuple[float, float] = (18.0, 10.0)
DPI = 100
GRID_POINTS = 200
CLIP_EPS = 0.2

PANEL_TITLES: tuple[str, ...] = (
    "Episode reward",
    "Clip fraction (|r - 1| >= 0.2)",
    "Max likelihood ratio",
    "Max KL divergence",
    "Policy entropy",
    "Not-improved fraction",
)


@dataclass(frozen=True)
class RunData:
    """One run directory, loaded."""

    path: Path
    surrogate: str
    env_id: str
    seed: str
    updates: dict[str, np.ndarray]
    episode_steps: np.ndarray
    episode_returns: np.ndarray
    #: deterministic evaluations (``evals.jsonl``; empty when the run had none)
    eval_steps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    eval_returns: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: the surrogate's KL threshold (``surrogate_params.delta`` of config.yaml), if it has one
    delta: float | None = None


@dataclass(frozen=True)
class PlotInfo:
    """What :func:`plot_runs` drew."""

    out: Path
    panel_titles: tuple[str, ...]
    #: (width, height) in pixels
    size_px: tuple[int, int]
    #: in legend / colour order
    surrogates: tuple[str, ...]
    env_ids: tuple[str, ...]
    #: surrogate -> number of runs (seeds) in its group
    runs_per_surrogate: dict[str, int] = field(default_factory=dict)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a JSONL log (trulyppo_learner.jsonl: a torn last line, as a run still
    being written has, is skipped; a bad line before it is an InputError naming file:line)."""
    return read_records(path)


def _column(rows: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    vals = []
    for row in rows:
        v = row.get(key)
        try:
            vals.append(math.nan if v is None else float(v))
        except (TypeError, ValueError):
            vals.append(math.nan)
    return np.asarray(vals, dtype=np.float64)


def load_run(run_dir: Path) -> RunData:
    """Load one run directory; ``ValueError`` naming the directory when it is not a run."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a directory")
    updates_path = run_dir / "updates.jsonl"
    if not updates_path.is_file():
        raise InputError(f"{run_dir}: no updates.jsonl (not a trulyppo run directory?)")
    config: dict[str, Any] = {}
    config_path = run_dir / "config.yaml"
    if config_path.is_file():
        try:
            loaded = yaml.safe_load(config_path.read_text(encoding="utf-8"))
        except yaml.YAMLError as e:
            raise InputError(f"{run_dir}: config.yaml is not valid YAML: {e}") from e
        if isinstance(loaded, dict):
            config = loaded
    rows = _read_jsonl(updates_path)
    if not rows:
        raise InputError(f"{run_dir}: updates.jsonl has no update records yet")
    keys = ("env_steps", "clip_fraction", "ratio_max", "kl_max", "entropy", "not_improved_fraction")
    updates = {k: _column(rows, k) for k in keys}
    episodes_path = run_dir / "episodes.jsonl"
    episodes = _read_jsonl(episodes_path) if episodes_path.is_file() else []
    evals_path = run_dir / "evals.jsonl"
    evals = _read_jsonl(evals_path) if evals_path.is_file() else []
    name = run_dir.resolve().name
    params = config.get("surrogate_params")
    delta: float | None = None
    if isinstance(params, dict) and params.get("delta") is not None:
        try:
            delta = float(params["delta"])
        except (TypeError, ValueError):
            delta = None
        if delta is not None and not (math.isfinite(delta) and delta > 0):
            delta = None
    return RunData(
        path=run_dir,
        surrogate=str(config.get("surrogate", name)),
        env_id=str(config.get("env_id", name)),
        seed=str(config.get("seed", name)),
        updates=updates,
        episode_steps=_column(episodes, "env_steps"),
        episode_returns=_column(episodes, "return"),
        eval_steps=_column(evals, "env_steps"),
        eval_returns=_column(evals, "return"),
        delta=delta,
    )


def _trailing_mean(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or y.size == 0:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    n = np.minimum(np.arange(1, y.size + 1), window)
    return (c[1:] - c[np.arange(1, y.size + 1) - n]) / n


def _clean(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite points, sorted by x (stable), duplicate x collapsed to the last value."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    if x.size > 1:
        last = np.append(x[1:] != x[:-1], True)
        x, y = x[last], y[last]
    return x, y


def _aggregate(
    curves: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean and std across seeds on a common grid (the seeds' overlapping timestep range)."""
    curves = [c for c in curves if c[0].size > 0]
    if not curves:
        return None
    lo = max(float(x[0]) for x, _ in curves)
    hi = min(float(x[-1]) for x, _ in curves)
    if hi <= lo:  # the seeds do not overlap (or single points): use the union, NaN outside
        lo = min(float(x[0]) for x, _ in curves)
        hi = max(float(x[-1]) for x, _ in curves)
    grid = np.linspace(lo, hi, GRID_POINTS) if hi > lo else np.array([lo])
    ys = np.full((len(curves), grid.size), np.nan)
    for i, (x, y) in enumerate(curves):
        inside = (grid >= x[0]) & (grid <= x[-1])
        ys[i, inside] = np.interp(grid[inside], x, y)
    keep = np.any(np.isfinite(ys), axis=0)
    grid, ys = grid[keep], ys[:, keep]
    mean = np.nanmean(ys, axis=0)
    std = np.nanstd(ys, axis=0)
    return grid, mean, std


def _draw(
    ax: Any,
    grid: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    color: Any,
    label: str,
    log: bool,
) -> None:
    lower, upper = mean - 0.5 * std, mean + 0.5 * std
    if log:
        floor = np.nanmin(mean[mean > 0]) * 0.5 if np.any(mean > 0) else 1e-8
        lower = np.maximum(lower, floor)
    if grid.size == 1:
        ax.errorbar(grid, mean, yerr=0.5 * std, fmt="o", color=color, label=label)
        return
    ax.plot(grid, mean, color=color, linewidth=1.6, label=label)
    ax.fill_between(grid, lower, upper, color=color, alpha=0.2, linewidth=0)


def _plain_number(value: float, _pos: int) -> str:
    """Log-axis tick label as a plain number (``0.03``, ``2``) instead of ``3x10^-2``."""
    return f"{value:g}"


def _log_axis(ax: Any) -> None:
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_minor_locator(LogLocator(base=10.0, subs=tuple(np.arange(1.0, 10.0))))
    ax.yaxis.set_major_formatter(FuncFormatter(_plain_number))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda _v, _p: ""))


def plot_runs(
    run_dirs: Sequence[Path],
    out: Path,
    *,
    smooth_episodes: int = 10,
    labels: Mapping[Path, str] | None = None,
) -> PlotInfo:
    """Draw the paper's figure set for ``run_dirs`` into the PNG ``out``; see the module doc.

    ``labels`` (run dir -> legend label) groups runs by label instead of by surrogate (e.g. a
    surrogate with changed parameters). The reward panel shows the deterministic evaluations
    (the paper's protocol) when every run has them, else the training episodes.
    """
    if not run_dirs:
        raise InputError("no run directories given")
    runs = [load_run(Path(d)) for d in run_dirs]
    label_of = {Path(k): v for k, v in (labels or {}).items()}

    groups: dict[str, list[RunData]] = {}
    for run in runs:
        groups.setdefault(label_of.get(run.path, run.surrogate), []).append(run)
    use_evals = all(r.eval_steps.size > 0 for r in runs)
    surrogates = tuple(groups)
    env_ids = tuple(dict.fromkeys(r.env_id for r in runs))
    cmap = plt.get_cmap("tab10")
    colors = {s: cmap(i % 10) for i, s in enumerate(surrogates)}

    def updates_curve(key: str) -> Callable[[RunData], tuple[np.ndarray, np.ndarray]]:
        return lambda r: _clean(r.updates["env_steps"], r.updates[key])

    def reward_curve(r: RunData) -> tuple[np.ndarray, np.ndarray]:
        x, y = (r.eval_steps, r.eval_returns) if use_evals else (r.episode_steps, r.episode_returns)
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        order = np.argsort(x, kind="stable")
        x, y = x[order], _trailing_mean(y[order], smooth_episodes)
        return _clean(x, y)

    panels: list[tuple[str, Callable[[RunData], tuple[np.ndarray, np.ndarray]], str, bool]] = [
        (
            PANEL_TITLES[0] + (" (deterministic evaluation)" if use_evals else ""),
            reward_curve,
            "average episode reward",
            False,
        ),
        (PANEL_TITLES[1], updates_curve("clip_fraction"), "fraction of samples", False),
        (PANEL_TITLES[2], updates_curve("ratio_max"), "max ratio (log)", True),
        (PANEL_TITLES[3], updates_curve("kl_max"), "max KL (log)", True),
        (PANEL_TITLES[4], updates_curve("entropy"), "entropy (nats)", False),
        (PANEL_TITLES[5], updates_curve("not_improved_fraction"), "fraction of samples", False),
    ]

    fig, axes = plt.subplots(2, 3, figsize=FIG_SIZE_IN, dpi=DPI)
    try:
        for ax, (title, curve, ylabel, log) in zip(axes.flat, panels, strict=True):
            drawn = False
            for surrogate, members in groups.items():
                agg = _aggregate([curve(r) for r in members])
                if agg is None:
                    continue
                grid, mean, std = agg
                if log:
                    pos = mean > 0
                    grid, mean, std = grid[pos], mean[pos], std[pos]
                    if grid.size == 0:
                        continue
                label = f"{surrogate} (n={len(members)})"
                _draw(ax, grid, mean, std, colors[surrogate], label, log)
                drawn = True
            if title == PANEL_TITLES[2]:
                ax.axhline(
                    1 + CLIP_EPS,
                    color="black",
                    linestyle="--",
                    linewidth=1,
                    label=f"1 + eps = {1 + CLIP_EPS:g}",
                )
                drawn = True
            if title == PANEL_TITLES[3] and drawn:
                for surrogate, members in groups.items():
                    deltas = sorted({r.delta for r in members if r.delta is not None})
                    for d in deltas:
                        ax.axhline(
                            d,
                            color=colors[surrogate],
                            linestyle="--",
                            linewidth=1,
                            label=f"delta of {surrogate} = {d:g}",
                        )
            if log and drawn:
                _log_axis(ax)
            if not drawn:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(title)
            ax.set_xlabel("timesteps")
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            if drawn:
                ax.legend(loc="best", fontsize=8)
        env_text = ", ".join(env_ids)
        fig.suptitle(f"{env_text}: mean ± 0.5 std across seeds (shaded)")
        fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.96))
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=DPI, format="png")
        width, height = fig.canvas.get_width_height()
    finally:
        plt.close(fig)
    return PlotInfo(
        out=out,
        panel_titles=PANEL_TITLES,
        size_px=(width, height),
        surrogates=surrogates,
        env_ids=env_ids,
        runs_per_surrogate={s: len(m) for s, m in groups.items()},
    )
