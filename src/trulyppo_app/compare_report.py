"""``trulyppo compare``'s report: results.md (the paper's measures per env and variant, the
paper's numbers beside them, the ratio/KL diagnostics) and the figure set per env, from the grid
directory that :mod:`trulyppo_app.compare` fills. Rerunnable at any time (``--report-only``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from trulyppo import measures
from trulyppo_app.compare import _SAFE, RESULTS_FILE, RUN_SPEC_FILE, RUNS_DIR, is_done
from trulyppo_learner.jsonl import read_records

# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------


@dataclass
class RunResult:
    path: Path
    env_id: str
    label: str
    surrogate: str
    seed: int
    total_steps: int
    finished: bool
    env_steps: int
    eval_steps: list[float]
    eval_returns: list[float]
    train_steps: list[float]
    train_returns: list[float]
    updates: list[dict[str, Any]]


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a run's log, none when it does not exist (trulyppo_learner.jsonl's rule:
    a torn last line of a run still being written is skipped)."""
    return read_records(path, missing_ok=True)


def load_results(out: Path) -> list[RunResult]:
    """Every run under ``out/runs`` that has a grid-run.yaml and at least one update."""
    results = []
    for spec_path in sorted((out / RUNS_DIR).glob(f"*/*/*/{RUN_SPEC_FILE}")):
        run = spec_path.parent
        try:
            spec = yaml.safe_load(spec_path.read_text()) or {}
        except yaml.YAMLError:
            continue
        updates = _read_jsonl(run / "updates.jsonl")
        if not updates:
            continue
        evals = _read_jsonl(run / "evals.jsonl")
        eps = _read_jsonl(run / "episodes.jsonl")
        results.append(
            RunResult(
                path=run,
                env_id=str(spec.get("env_id")),
                label=str(spec.get("label", spec.get("surrogate"))),
                surrogate=str(spec.get("surrogate")),
                seed=int(spec.get("seed", 0)),
                total_steps=int(spec.get("total_steps", 0)),
                finished=is_done(run),
                env_steps=int(updates[-1].get("env_steps", 0)),
                eval_steps=[float(e["env_steps"]) for e in evals],
                eval_returns=[float(e["return"]) for e in evals],
                train_steps=[float(e["env_steps"]) for e in eps],
                train_returns=[float(e["return"]) for e in eps],
                updates=updates,
            )
        )
    return results


def _k(v: float | None) -> str:
    return "not reached" if v is None else f"{v / 1000:.0f}"


def _pm(m: float, s: float, digits: int = 1) -> str:
    if not math.isfinite(m):
        return "—"
    return f"{m:.{digits}f} ± {s:.{digits}f}" if math.isfinite(s) else f"{m:.{digits}f}"


def _digits(env_id: str) -> int:
    return 2 if measures.task_family(env_id) in ("Reacher",) else 1


def _fmt_median(s: measures.SeedSummary) -> str:
    med = s.median
    rng = s.range
    text = _k(med)
    if rng is not None:
        text += f" [{rng[0] / 1000:.0f}, {rng[1] / 1000:.0f}]"
    if s.reached < len(s.per_seed):
        text += f" ({s.reached}/{len(s.per_seed)} reached)"
    return text


def env_report(env_id: str, runs: Sequence[RunResult]) -> list[str]:
    """The markdown tables of one env."""
    fam = measures.task_family(env_id)
    thr = measures.threshold_of(env_id)
    paper = measures.PAPER_RESULTS.get(fam, {})
    groups: dict[str, list[RunResult]] = {}
    for r in sorted(runs, key=lambda r: (r.label, r.seed)):
        groups.setdefault(r.label, []).append(r)
    total = max(r.total_steps for r in runs)
    d = _digits(env_id)
    lines = [f"## {env_id}", ""]
    lines.append(
        f"{total:,} timesteps per run. Evaluation: one deterministic episode after every "
        "update (the paper's protocol, `evals.jsonl`); training: the stochastic episodes "
        "(`episodes.jsonl`)."
    )
    unfinished = [r for r in runs if not r.finished]
    if unfinished:
        lines.append(
            f"**{len(unfinished)} run(s) not finished yet**: "
            + ", ".join(f"{r.label} seed {r.seed} ({r.env_steps:,} steps)" for r in unfinished)
        )
    lines.append("")
    if thr is not None:
        lines += [
            f"### Timesteps to reach {thr:g} (x1000; mean of {measures.WINDOW} consecutive "
            "episodes)",
            "",
            "| variant | seeds | eval: reached | eval: median [range] | eval: per seed "
            "| train: median [range] | paper |",
            "|---|---|---|---|---|---|---|",
        ]
        for label, members in groups.items():
            ev = measures.SeedSummary(
                tuple(
                    measures.timesteps_to_threshold(r.eval_steps, r.eval_returns, thr)
                    for r in members
                )
            )
            tr = measures.SeedSummary(
                tuple(
                    measures.timesteps_to_threshold(r.train_steps, r.train_returns, thr)
                    for r in members
                )
            )
            p = paper.get(label)
            lines.append(
                f"| {label} | {len(members)} | {ev.reached}/{len(members)} | {_fmt_median(ev)} | "
                + ", ".join(_k(v) for v in ev.per_seed)
                + f" | {_fmt_median(tr)} | "
                + ("" if p is None else ("not reached" if p[0] is None else f"{p[0]:g}"))
                + " |"
            )
        lines.append("")
    lines += [
        f"### Average return over the last {measures.LAST_FRACTION:.0%} of training "
        "(mean ± std over seeds)",
        "",
        "| variant | seeds | eval | train | eval: per seed | paper |",
        "|---|---|---|---|---|---|",
    ]
    for label, members in groups.items():
        ev_vals = [
            measures.last_fraction_mean(r.eval_steps, r.eval_returns, r.total_steps)
            for r in members
        ]
        tr_vals = [
            measures.last_fraction_mean(r.train_steps, r.train_returns, r.total_steps)
            for r in members
        ]
        p = paper.get(label)
        lines.append(
            f"| {label} | {len(members)} | {_pm(*measures.mean_std(ev_vals), d)} | "
            f"{_pm(*measures.mean_std(tr_vals), d)} | "
            + ", ".join(f"{v:.{d}f}" if math.isfinite(v) else "—" for v in ev_vals)
            + f" | {'' if p is None else f'{p[1]:g}'} |"
        )
    lines += [
        "",
        "### Diagnostics (mean over updates: whole run / last 40 %; mean over seeds)",
        "",
        "| variant | clip fraction | max ratio | max KL | max KL, last epoch pre-step "
        "(authors' definition) |",
        "|---|---|---|---|---|",
    ]
    keys = ("clip_fraction", "ratio_max", "kl_max", "kl_max_last_epoch")
    for label, members in groups.items():
        per = [measures.diagnostics_summary(r.updates, r.total_steps, keys) for r in members]
        cells = []
        for k in keys:
            a = [x[k][0] for x in per if math.isfinite(x[k][0])]
            b = [x[k][1] for x in per if math.isfinite(x[k][1])]
            if not a:
                cells.append("—")
                continue
            am = sum(a) / len(a)
            bm = sum(b) / len(b) if b else math.nan
            cells.append(f"{am:.3f} / {bm:.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def write_report(out: Path, command: str | None = None) -> tuple[Path, list[Path]]:
    """DIR/results.md and DIR/<env>-figures.png from every run under DIR/runs."""
    from trulyppo_learner.plot import plot_runs

    results = load_results(out)
    by_env: dict[str, list[RunResult]] = {}
    for r in results:
        by_env.setdefault(r.env_id, []).append(r)
    lines = ["# Results", ""]
    if command:
        lines += ["Produced by:", "", "```", command, "```", ""]
    lines += [
        "Measures as docs/algorithm.md defines them; the paper's column is its MuJoCo table "
        "(gym -v2 tasks). Thresholds: "
        + ", ".join(f"{k} {v:g}" for k, v in measures.THRESHOLDS.items())
        + ".",
        "",
    ]
    pngs: list[Path] = []
    if not results:
        lines.append("No runs yet.")
    for env_id, runs in by_env.items():
        lines += env_report(env_id, runs)
        png = out / f"{_SAFE.sub('-', env_id)}-figures.png"
        labels = {r.path: r.label for r in runs}
        try:
            plot_runs([r.path for r in runs], png, labels=labels)
            pngs.append(png)
            lines += [f"![{env_id}]({png.name})", ""]
        except ValueError as e:
            lines += [f"(no figure: {e})", ""]
    md = out / RESULTS_FILE
    md.write_text("\n".join(lines) + "\n")
    return md, pngs
