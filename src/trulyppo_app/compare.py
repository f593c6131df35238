"""``trulyppo compare``: a grid of training runs (envs x surrogate variants x seeds), resumable,
then the paper's tables and figures for it.

Layout of ``--out DIR``::

    DIR/results.md                       the tables (docs/algorithm.md "Measures")
    DIR/<env>-figures.png                the paper's figure set per env
    DIR/runs/<env>/<variant>/seed-<k>/   one `trulyppo train` run directory each, plus
        grid-run.yaml                    what the grid asked of it (label, overrides)
        train.log                        its stdout/stderr
        DONE                             written once the run finished (never rerun)

A *variant* is a surrogate name with optional ``:key=value`` overrides of any training setting
or surrogate parameter, e.g. ``ppo:epsilon=0.6`` (the paper's PPO-0.6) or
``truly-ppo:vf_coef=0.25``; ``--set key=value`` applies to every run. Each run is a subprocess
``trulyppo train`` (in-process runtime by default: one core per run, the same results as the
distributed sync mode), ``--jobs`` at a time. Rerunning the same command skips finished runs and
resumes interrupted ones from their latest checkpoint (an interrupted run without a checkpoint
starts over). The report covers every run found under ``DIR/runs`` (so an outside baseline
written in the same layout, e.g. by ``benchmarks/sb3_baseline.py``, appears in the same tables).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml

from trulyppo.config import ConfigError, TrainConfig, build_config
from trulyppo.errors import UserError
from trulyppo.surrogates import PARAM_KEYWORDS
from trulyppo.wire import MAX_ACTOR_ID_LEN
from trulyppo_learner.jsonl import read_records

RUNS_DIR = "runs"
RUN_SPEC_FILE = "grid-run.yaml"
#: the training settings of a run (``trulyppo train --config``)
TRAIN_CONFIG_FILE = "grid-train.yaml"
DONE_FILE = "DONE"
LOG_FILE = "train.log"
RESULTS_FILE = "results.md"
#: seconds between two grid status lines
STATUS_PERIOD = 60.0
#: seconds a stopped grid gives its runs to exit before they are killed
STOP_GRACE = 10.0
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


class GridError(UserError, ValueError):
    """A grid argument is invalid; the message says which and why."""


@dataclass(frozen=True)
class Variant:
    """A surrogate plus overrides, e.g. ``ppo:epsilon=0.6``."""

    surrogate: str
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        if not self.overrides:
            return self.surrogate
        inner = ", ".join(f"{k}={_fmt_value(v)}" for k, v in self.overrides)
        return f"{self.surrogate} ({inner})"

    @property
    def dirname(self) -> str:
        parts = [self.surrogate, *(f"{k}-{_fmt_value(v)}" for k, v in self.overrides)]
        return _SAFE.sub("-", "_".join(parts))


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list | tuple):
        return ",".join(str(x) for x in v)
    return str(v)


def _parse_value(key: str, raw: str) -> Any:
    if key == "hidden":
        try:
            return [int(x) for x in raw.split(",") if x.strip()]
        except ValueError:
            raise GridError(f"{key}={raw!r}: expected comma-separated integers") from None
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError:
        return raw


def parse_assignment(text: str) -> tuple[str, Any]:
    """``key=value`` -> (key, parsed value); keys are config fields or surrogate parameters."""
    key, sep, raw = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key:
        raise GridError(f"expected key=value, got {text!r}")
    known = {f for f in TrainConfig.__dataclass_fields__ if f != "surrogate_params"}
    if key not in known and key not in PARAM_KEYWORDS:
        raise GridError(
            f"unknown setting {key!r} in {text!r}; use a training setting "
            f"({', '.join(sorted(known))}) or a surrogate parameter ({', '.join(PARAM_KEYWORDS)})"
        )
    if key in ("surrogate", "env_id", "seed", "total_steps"):
        raise GridError(f"{key} is set by the grid itself (--surrogates/--env/--seeds/...)")
    return key, _parse_value(key, raw.strip())


def parse_variant(text: str) -> Variant:
    """``name[:key=value[:key=value...]]``."""
    name, *assigns = [p.strip() for p in text.split(":")]
    if not name:
        raise GridError(f"empty surrogate name in {text!r}")
    return Variant(name, tuple(parse_assignment(a) for a in assigns if a))


def parse_list(text: str) -> list[str]:
    return [p.strip() for p in text.split(",") if p.strip()]


def parse_variants(text: str) -> list[Variant]:
    """Comma-separated variants; a ``:key=value`` list may itself not contain commas except
    in ``hidden``, so variants are split on commas that start a new name."""
    out: list[Variant] = []
    for part in re.split(r",(?=[A-Za-z][A-Za-z0-9-]*(?::|,|$))", text):
        if part.strip():
            out.append(parse_variant(part))
    if not out:
        raise GridError("no surrogates given")
    return out


@dataclass(frozen=True)
class RunPlan:
    """One run of the grid."""

    env_id: str
    variant: Variant
    seed: int
    #: training settings for `trulyppo train --config`
    overrides: dict[str, Any]
    path: Path

    @property
    def total_steps(self) -> int:
        return int(self.overrides["total_steps"])

    @property
    def run_id(self) -> str:
        full = f"cmp-{self.env_id}-{self.variant.dirname}-s{self.seed}"
        rid = _SAFE.sub("-", full).strip(".-")
        if len(rid) <= MAX_ACTOR_ID_LEN:
            return rid
        # cut to the id rule's length; a digest of the whole name keeps two long variants that
        # share a prefix apart (their Zenoh keys would otherwise be the same run's)
        digest = hashlib.sha256(full.encode()).hexdigest()[:8]
        return f"{rid[: MAX_ACTOR_ID_LEN - 9].rstrip('.-')}-{digest}"


def plan_grid(
    out: Path,
    envs: Sequence[str],
    variants: Sequence[Variant],
    seeds: Sequence[int],
    total_steps: int,
    common: Mapping[str, Any],
) -> list[RunPlan]:
    """Every run of the grid, seed-major (all variants of seed 0 first), each config validated
    (a bad grid fails here, before any run starts)."""
    if not envs:
        raise GridError("no environment given")
    if not seeds:
        raise GridError("no seeds given")
    if total_steps <= 0:
        raise GridError(f"--total-steps must be > 0, got {total_steps}")
    plans: list[RunPlan] = []
    labels: dict[tuple[str, str], Variant] = {}
    for env_id in envs:
        for v in variants:
            if (env_id, v.dirname) in labels:
                raise GridError(f"variant {v.label!r} is given twice")
            labels[(env_id, v.dirname)] = v
    for seed in seeds:
        for env_id in envs:
            for v in variants:
                overrides: dict[str, Any] = {
                    "env_id": env_id,
                    "surrogate": v.surrogate,
                    "seed": int(seed),
                    "total_steps": int(total_steps),
                }
                sp: dict[str, Any] = {}
                for k, val in (*common.items(), *v.overrides):
                    if k in PARAM_KEYWORDS:
                        sp[k] = val
                    else:
                        overrides[k] = val
                if sp:
                    overrides["surrogate_params"] = sp
                try:
                    build_config(overrides)
                except ConfigError as e:
                    raise GridError(f"{env_id} / {v.label} / seed {seed}: {e}") from None
                path = out / RUNS_DIR / _SAFE.sub("-", env_id) / v.dirname / f"seed-{seed}"
                plans.append(RunPlan(env_id, v, int(seed), overrides, path))
    return plans


# ----------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------


def is_done(path: Path) -> bool:
    return (path / DONE_FILE).is_file()


def _has_checkpoint(path: Path) -> bool:
    ck = path / "checkpoints"
    return ck.is_dir() and any(p.suffix == ".pt" for p in ck.iterdir())


def last_env_steps(path: Path) -> int:
    """env_steps of a run's last complete update record (0 if none)."""
    try:
        records = read_records(path / "updates.jsonl", missing_ok=True)
    except OSError:
        return 0
    return int(records[-1]["env_steps"]) if records else 0


def train_command(plan: RunPlan, python: str = sys.executable) -> list[str]:
    """The `trulyppo train` command line of a run: resume if it has a checkpoint."""
    base = [python, "-m", "trulyppo_app.cli", "--log-level", "WARNING", "train"]
    tail = ["--metrics-port", "0", "--no-progress"]
    if _has_checkpoint(plan.path):
        return [*base, "--resume", str(plan.path), *tail]
    return [
        *base,
        "--config",
        str(plan.path / TRAIN_CONFIG_FILE),
        "--run-dir",
        str(plan.path),
        "--run-id",
        plan.run_id,
        *tail,
    ]


def _prepare(plan: RunPlan) -> None:
    """Fresh start (no checkpoint): clear what an earlier attempt left, write the run spec."""
    if plan.path.exists() and not _has_checkpoint(plan.path):
        shutil.rmtree(plan.path)
    plan.path.mkdir(parents=True, exist_ok=True)
    spec = {
        "label": plan.variant.label,
        "variant": plan.variant.dirname,
        **plan.overrides,
    }
    (plan.path / RUN_SPEC_FILE).write_text(yaml.safe_dump(spec, sort_keys=False))
    (plan.path / TRAIN_CONFIG_FILE).write_text(yaml.safe_dump(plan.overrides, sort_keys=False))


def _child_env() -> dict[str, str]:
    """The runs' environment: TRULYPPO_* settings of the caller's shell would override the
    grid's own (environment variables rank above --config), so they are left out."""
    return {k: v for k, v in os.environ.items() if not k.startswith("TRULYPPO_")}


@dataclass
class _Job:
    plan: RunPlan
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    started: float
    steps_at_start: int


@dataclass
class GridOutcome:
    done: list[RunPlan] = field(default_factory=list)
    failed: list[tuple[RunPlan, int]] = field(default_factory=list)
    skipped: list[RunPlan] = field(default_factory=list)
    interrupted: bool = False


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--:--"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def stop_processes(
    jobs: Sequence[tuple[subprocess.Popen[bytes], IO[bytes]]], grace: float = STOP_GRACE
) -> None:
    """SIGTERM every process, give them ``grace`` seconds together, SIGKILL what is left;
    close their logs."""
    for proc, _ in jobs:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
    deadline = time.monotonic() + grace
    for proc, log in jobs:
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def run_grid(
    plans: Sequence[RunPlan],
    jobs: int,
    *,
    echo: Callable[[str], None] = print,
    status_period: float = STATUS_PERIOD,
    python: str = sys.executable,
) -> GridOutcome:
    """Run every unfinished plan, ``jobs`` at a time; returns what happened. SIGINT/SIGTERM
    stop the grid: the running runs are terminated (they resume on the next invocation)."""
    if jobs < 1:
        raise GridError(f"--jobs must be >= 1, got {jobs}")
    outcome = GridOutcome()
    queue: list[RunPlan] = []
    for p in plans:
        if is_done(p.path):
            outcome.skipped.append(p)
        else:
            queue.append(p)
    total = sum(p.total_steps for p in plans)
    echo(
        f"[grid] {len(plans)} runs: {len(outcome.skipped)} finished before, "
        f"{len(queue)} to run, {jobs} at a time"
    )
    running: list[_Job] = []
    stop: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        stop.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.monotonic()
    last_status = t0
    progressed = 0  # env steps the runs advanced during this invocation (finished runs)
    try:
        while (queue or running) and not stop:
            while queue and len(running) < jobs and not stop:
                plan = queue.pop(0)
                resume = _has_checkpoint(plan.path)
                if not resume:
                    _prepare(plan)
                cmd = train_command(plan, python)
                log = open(plan.path / LOG_FILE, "ab")  # noqa: SIM115
                log.write(f"$ {' '.join(cmd)}\n".encode())
                log.flush()
                proc = subprocess.Popen(
                    cmd,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=_child_env(),
                )
                start_steps = last_env_steps(plan.path) if resume else 0
                running.append(_Job(plan, proc, log, time.monotonic(), start_steps))
                echo(
                    f"[grid] start {plan.env_id} {plan.variant.label} seed {plan.seed}"
                    + (f" (resuming at {start_steps} steps)" if resume else "")
                )
            time.sleep(0.5)
            for job in list(running):
                rc = job.proc.poll()
                if rc is None:
                    continue
                running.remove(job)
                job.log.close()
                steps = last_env_steps(job.plan.path)
                progressed += steps - job.steps_at_start
                if rc == 0 and steps >= job.plan.total_steps:
                    (job.plan.path / DONE_FILE).write_text(
                        json.dumps({"env_steps": steps, "seconds": time.monotonic() - job.started})
                        + "\n"
                    )
                    outcome.done.append(job.plan)
                    echo(
                        f"[grid] done  {job.plan.env_id} {job.plan.variant.label} seed "
                        f"{job.plan.seed} in {_hms(time.monotonic() - job.started)}"
                    )
                else:
                    outcome.failed.append((job.plan, rc))
                    echo(
                        f"[grid] FAILED {job.plan.env_id} {job.plan.variant.label} seed "
                        f"{job.plan.seed} (exit {rc}); see {job.plan.path / LOG_FILE}"
                    )
            now = time.monotonic()
            if now - last_status >= status_period and (queue or running):
                last_status = now
                live = sum(last_env_steps(j.plan.path) - j.steps_at_start for j in running)
                rate = (progressed + live) / max(now - t0, 1e-9)
                done_steps = sum(p.total_steps for p in (*outcome.skipped, *outcome.done)) + sum(
                    last_env_steps(j.plan.path) for j in running
                )
                done_steps += sum(last_env_steps(p.path) for p in queue)
                left = max(total - done_steps, 0)
                echo(
                    f"[grid] {len(outcome.skipped) + len(outcome.done)}/{len(plans)} runs done, "
                    f"{len(running)} running, {len(queue)} queued, {len(outcome.failed)} failed; "
                    f"{done_steps / 1e6:.2f}M/{total / 1e6:.2f}M steps at {rate:,.0f} steps/s; "
                    f"ETA {_hms(left / rate if rate > 0 else math.inf)}"
                )
    finally:
        stop_processes([(job.proc, job.log) for job in running])
        for s, h in old.items():
            signal.signal(s, h)
    if stop:
        outcome.interrupted = True
        echo(
            f"[grid] stopped by signal {stop[0]}: {len(running)} runs interrupted; rerun the same "
            "command to resume them"
        )
    return outcome


def write_report(out: Path, command: str | None = None) -> tuple[Path, list[Path]]:
    """results.md and the figures of the grid in ``out`` (:mod:`trulyppo_app.compare_report`)."""
    from trulyppo_app import compare_report

    return compare_report.write_report(out, command)
