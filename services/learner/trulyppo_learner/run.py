"""The training loop: collect -> update -> publish weights -> log, with run-dir outputs.

Where the chunks come from is a ``Runtime``: in-process collectors, or Ray actors over Zenoh.
Run-dir layout (``RUN_DIR``): ``config.yaml``, ``updates.jsonl`` (one JSON object per update),
``episodes.jsonl`` (``env_steps, return, length``), ``evals.jsonl`` (``update, env_steps,
return, length`` of every deterministic evaluation episode, with ``--eval-every``),
``checkpoints/ckpt-XXXXXXXX.pt``.

Evaluation (the paper's protocol) runs in the learner's process right after the new weights are
published: in sync mode the learner has nothing else to do until the actors' next chunks arrive,
so with Ray actors it fills the learner's idle time; in-process it adds its episodes' steps to
the wall time.

Resume (``train(resume=True)``, ``trulyppo train --resume RUN_DIR``): the newest checkpoint that
verifies is loaded (a corrupt or truncated newer one is renamed ``*.corrupt`` with a warning, so
it is never picked again nor counted by keep-last-K), and both logs are cut back to it: the
update records after it and the episodes they finished are dropped, so the resumed run appends
without a gap or a duplicate. The logs are fsync'ed before every checkpoint, so a checkpoint
never runs ahead of the logs even after a machine crash.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

from trulyppo import runkey
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.errors import UserError
from trulyppo.rollout import Collector
from trulyppo_learner import checkpoint
from trulyppo_learner.core import Learner, UpdateResult, policy_spec
from trulyppo_learner.evaluate import PolicyEvaluator, eval_seed
from trulyppo_learner.jsonl import read_jsonl
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.records import EpisodeRecord, EvalRecord, UpdateRecord
from trulyppo_learner.runlog import (
    EPISODES_FILE,
    EVALS_FILE,
    UPDATES_FILE,
    JsonlLogger,
    PrometheusLogger,
    RunLogger,
    RunLoggers,
    TensorBoardLogger,
)
from trulyppo_learner.stopping import CollectInterrupted, StopSignals

log = logging.getLogger("trulyppo.learner")

CONFIG_FILE = "config.yaml"
#: ``{"run_id", "run_uuid"}``: which run owns the directory (and its checkpoints)
RUN_FILE = "run.json"
#: what a run writes into its directory: any of them makes the directory "used"
RUN_OUTPUTS = (
    CONFIG_FILE,
    UPDATES_FILE,
    EPISODES_FILE,
    EVALS_FILE,
    RUN_FILE,
    runkey.KEY_FILE,
    checkpoint.CKPT_DIR,
)


class RunDirError(UserError, ValueError):
    """The run directory cannot be used as asked (it holds another run)."""


def prepare_run_dir(run_dir: Path, overwrite: bool = False) -> None:
    """A fresh run's directory: refuse one that holds a run's outputs unless ``overwrite``, in
    which case only those outputs are removed (other files are never touched)."""
    used = [n for n in RUN_OUTPUTS if (run_dir / n).exists()]
    if used and not overwrite:
        raise RunDirError(
            f"run directory {run_dir} already holds a run ({', '.join(used)}); continue it with "
            f"--resume {run_dir}, or replace it with --overwrite"
        )
    for n in used:
        p = run_dir / n
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)


def read_run_uuid(run_dir: Path) -> str | None:
    """The run uuid of ``run_dir/run.json`` (None for directories of older versions)."""
    try:
        data = json.loads((Path(run_dir) / RUN_FILE).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise RunDirError(f"{Path(run_dir) / RUN_FILE} is unreadable: {e}") from None
    uid = data.get("run_uuid") if isinstance(data, dict) else None
    if not isinstance(uid, str) or not uid:
        raise RunDirError(f"{Path(run_dir) / RUN_FILE} holds no run_uuid")
    return uid


class Runtime(Protocol):
    """A source of chunks and a sink of weights."""

    def start(self, weights: WeightsMessage) -> None: ...
    def collect(self, version: int) -> list[Chunk]: ...
    def publish(self, weights: WeightsMessage) -> None: ...
    def close(self) -> None: ...


class InProcessRuntime:
    """Collectors in the learner's process, stepped one after the other (sync only).

    Each collector plays the part of one actor (same env indices and seeds), so an in-process run
    and a distributed sync run of one config produce the same chunks.
    """

    #: sync batches left out actors / actors restarted: never, in-process
    left_out = 0
    restarts = 0

    def __init__(self, cfg: TrainConfig, run_id: str, metrics: LearnerMetrics | None = None):
        spec = policy_spec(cfg)
        self.metrics = metrics
        V = cfg.envs_per_actor
        self.collectors = [
            Collector(
                cfg.env_id,
                range(a * V, (a + 1) * V),
                cfg.seed,
                spec,
                cfg.steps_per_env,
                run_id,
                f"inproc-{a}",
                normalize=cfg.normalize_obs,
                clip_actions=cfg.clip_actions,
            )
            for a in range(cfg.actors)
        ]

    def start(self, weights: WeightsMessage) -> None:
        self.publish(weights)
        if self.metrics is not None:
            # the same liveness series as a distributed run, so its alerts hold here too
            self.metrics.set_actors_alive(len(self.collectors))

    def publish(self, weights: WeightsMessage) -> None:
        for c in self.collectors:
            c.set_weights(weights.policy_version, weights.state, weights.obs_norm)
        if self.metrics is not None:
            self.metrics.weights_published()

    def collect(self, version: int) -> list[Chunk]:
        chunks = [c.collect() for c in self.collectors]
        if self.metrics is not None:
            now = time.time()
            for _ in chunks:
                self.metrics.chunk_accepted()
            self.metrics.set_last_chunk_times(now, now)
        return chunks

    def close(self) -> None:
        for c in self.collectors:
            c.close()


class Progress:
    """A one-line progress bar on a terminal; plain log lines (every ~10 s) otherwise."""

    def __init__(self, total: int, stream: IO[str] | None = None, enabled: bool = True):
        self.total = total
        self.stream = stream or sys.stderr
        self.tty = enabled and self.stream.isatty()
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.last_log = -math.inf

    def update(self, steps: int, sps: float, ret: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        left = max(self.total - steps, 0)
        eta = left / sps if sps > 0 else math.inf
        ret_s = f"{ret:9.1f}" if math.isfinite(ret) else "      n/a"
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "--:--:--"
        if self.tty:
            frac = min(steps / self.total, 1.0)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(
                f"\r[{bar}] {steps:>9}/{self.total} steps  {sps:7.0f} sps  "
                f"return {ret_s}  eta {eta_s}"
            )
            self.stream.flush()
        elif now - self.last_log >= 10.0 or steps >= self.total:
            self.last_log = now
            log.info(
                "steps %d/%d  sps %.0f  return %s  eta %s",
                steps,
                self.total,
                sps,
                ret_s.strip(),
                eta_s,
            )

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


Hook = Callable[[Learner, dict[str, Any]], None]


class StopRequested(Exception):
    """SIGTERM/SIGINT stopped the run: the final checkpoint and the logs were written."""

    def __init__(self, signum: int, updates: int):
        super().__init__(f"stopped by signal {signum} after update {updates}")
        self.signum = signum
        self.updates = updates


def train(
    cfg: TrainConfig,
    run_dir: Path,
    run_id: str,
    runtime: Runtime,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    on_update: Hook | None = None,
    metrics: LearnerMetrics | None = None,
    tensorboard: Path | None = None,
) -> Learner:
    """Run until ``cfg.total_steps`` env steps; returns the learner (final state).

    A fresh run refuses a directory that already holds a run (``RunDirError``) unless
    ``overwrite``; ``resume`` continues the run of the directory from its own newest checkpoint.
    The records go to the run directory's JSONL logs, to ``metrics`` when given and to
    TensorBoard event files in ``tensorboard`` when given (:mod:`trulyppo_learner.runlog`).
    """
    if tensorboard is not None:
        TensorBoardLogger.require()  # before the run directory is touched
    learner = Learner(cfg, run_id)
    _open_run_dir(cfg, run_dir, run_id, learner, resume, overwrite)
    runlog = _loggers(run_dir, resume, metrics, tensorboard, learner.env_steps)
    evaluator = (
        PolicyEvaluator(cfg.env_id, learner.spec, cfg.clip_actions) if cfg.eval_every else None
    )
    bar = Progress(cfg.total_steps, enabled=progress)
    stop = StopSignals()
    loop = _Loop(cfg, run_dir, learner, runtime, runlog, evaluator, bar, stop, on_update)
    stopped = False
    try:
        stop.__enter__()
        loop.run()
        stopped = stop.signum is not None
    finally:
        stop.__exit__()
        bar.close()
        runlog.close()
        runtime.close()
        if evaluator is not None:
            evaluator.close()
    if stopped:
        assert stop.signum is not None
        raise StopRequested(stop.signum, learner.updates)
    return learner


@dataclass
class _Loop:
    """collect -> update -> publish -> evaluate -> log -> checkpoint, until the step budget is
    spent or a signal stops it between updates; the caller closes what it was given."""

    cfg: TrainConfig
    run_dir: Path
    learner: Learner
    runtime: Runtime
    runlog: RunLogger
    evaluator: PolicyEvaluator | None
    bar: Progress
    stop: StopSignals
    on_update: Hook | None
    t_start: float = 0.0
    t_prev: float = 0.0

    def run(self) -> None:
        cfg, learner = self.cfg, self.learner
        self.t_start = time.perf_counter()
        # a runtime that fails to start is still closed by the caller (its Zenoh session and
        # threads would otherwise keep the process from exiting)
        self.runtime.start(learner.weights_message())
        self.stop.reinstall()  # ray.init replaces SIGTERM's handler with one that kills us
        self.t_prev = time.perf_counter()
        log.info(
            "training %s with %s: %d env steps, batch %d (%d envs x %d steps)",
            cfg.env_id,
            cfg.surrogate,
            cfg.total_steps,
            cfg.batch_size,
            cfg.num_envs,
            cfg.steps_per_env,
        )
        while learner.env_steps < cfg.total_steps and self.stop.signum is None:
            if not self._update():
                break
        # the end, or a stop between updates: the learner holds the last complete update
        self.runlog.sync()
        checkpoint.save(self.run_dir, learner.updates, learner.state(), cfg.keep_checkpoints)

    def _update(self) -> bool:
        """One update; False when a signal interrupted the collection (nothing changed)."""
        cfg, learner, runtime = self.cfg, self.learner, self.runtime
        t0 = time.perf_counter()
        try:
            with self.stop.collecting():
                chunks = runtime.collect(learner.version)
        except CollectInterrupted:
            return False
        collect_seconds = time.perf_counter() - t0
        res = learner.train_on(chunks)
        weights = learner.weights_message()
        runtime.publish(weights)
        eval_return, eval_seconds = _evaluate(self.evaluator, cfg, learner, weights, self.runlog)
        now = time.perf_counter()
        steps = sum(c.env_steps for c in chunks)
        rec = UpdateRecord.from_update(
            res,
            eval_return=eval_return,
            eval_seconds=eval_seconds,
            wall_time=now - self.t_start,
            sps=steps / max(now - self.t_prev, 1e-9),
            collect_seconds=collect_seconds,
            # sync: actors whose chunk this batch went without; restarts so far (this process)
            actors_left_out=int(getattr(runtime, "left_out", 0)),
            actor_restarts=int(getattr(runtime, "restarts", 0)),
            batch_env_steps=steps,
        )
        self.t_prev = now
        _log_update(self.runlog, rec, res, learner, self.on_update)
        if cfg.checkpoint_every and learner.updates % cfg.checkpoint_every == 0:
            self.runlog.sync()
            checkpoint.save(self.run_dir, learner.updates, learner.state(), cfg.keep_checkpoints)
        self.bar.update(learner.env_steps, rec.sps, rec.episode_return_mean)
        return True


def _open_run_dir(
    cfg: TrainConfig, run_dir: Path, run_id: str, learner: Learner, resume: bool, overwrite: bool
) -> None:
    """A fresh run's directory, or the resumed run's state with its logs cut back to it."""
    if not resume:
        prepare_run_dir(run_dir, overwrite)
        cfg.to_yaml(run_dir / CONFIG_FILE)
        checkpoint.write_atomic(
            run_dir / RUN_FILE,
            (json.dumps({"run_id": run_id, "run_uuid": learner.run_uuid}) + "\n").encode(),
        )
        return
    path, st = checkpoint.load_latest(run_dir, read_run_uuid(run_dir))
    learner.load_state(st)
    _quarantine_newer(run_dir, path)
    _truncate_logs(run_dir, learner.updates, learner.env_steps)
    log.info(
        "resumed from %s at update %d (%d env steps, policy version %d)",
        path.name,
        learner.updates,
        learner.env_steps,
        learner.version,
    )


def _loggers(
    run_dir: Path,
    resume: bool,
    metrics: LearnerMetrics | None,
    tensorboard: Path | None,
    env_steps: int,
) -> RunLoggers:
    """The run's loggers: JSONL always, then Prometheus and TensorBoard when asked for."""
    extra: list[RunLogger] = []
    if tensorboard is not None:
        extra.append(TensorBoardLogger(tensorboard, start_step=env_steps if resume else 0))
    try:
        jsonl = JsonlLogger(run_dir, append=resume)
    except BaseException:
        for lg in extra:
            lg.close()
        raise
    prometheus = [PrometheusLogger(metrics)] if metrics is not None else []
    return RunLoggers([jsonl, *prometheus, *extra])


def _evaluate(
    evaluator: PolicyEvaluator | None,
    cfg: TrainConfig,
    learner: Learner,
    weights: WeightsMessage,
    runlog: RunLogger,
) -> tuple[float | None, float]:
    """The paper's evaluation after this update when it is due: (mean return or None, its
    wall time)."""
    if evaluator is None or learner.updates % cfg.eval_every != 0:
        return None, 0.0
    t_eval = time.perf_counter()
    seed = eval_seed(cfg.seed, learner.updates, cfg.eval_episodes)
    episodes = evaluator.run(weights.state, weights.obs_norm, cfg.eval_episodes, seed)
    seconds = time.perf_counter() - t_eval
    u, steps = learner.updates, learner.env_steps
    runlog.log_evals([EvalRecord(u, steps, e.ret, e.length) for e in episodes])
    return sum(e.ret for e in episodes) / len(episodes), seconds


def _log_update(
    runlog: RunLogger,
    rec: UpdateRecord,
    res: UpdateResult,
    learner: Learner,
    on_update: Hook | None,
) -> None:
    runlog.log_update(rec, [EpisodeRecord(*e) for e in res.episodes])
    if on_update is not None:
        on_update(learner, {**rec.to_json(), "_stats": res.stats, "_episodes": res.episodes})


def _quarantine_newer(run_dir: Path, used: Path) -> None:
    """Rename checkpoints newer than the one resumed from (they failed to load) to ``.corrupt``."""
    for p in checkpoint.list_checkpoints(run_dir):
        if p.name > used.name:
            bad = p.with_name(p.name + ".corrupt")
            p.replace(bad)
            log.warning("moved the unusable checkpoint %s aside as %s", p.name, bad.name)


def _truncate_logs(run_dir: Path, updates: int, env_steps: int) -> None:
    """Drop log lines written after the checkpoint we resume from (no duplicate on resume).

    ``updates`` / ``env_steps``: the checkpoint's counters. Update records and evaluations up to
    ``updates`` and episodes that ended at or before ``env_steps`` are kept (a torn last line is
    dropped).
    """
    kept = _cut_jsonl(run_dir / UPDATES_FILE, lambda rec: int(rec.get("update", 0)) <= updates)
    last_update = int(kept[-1].get("update", 0)) if kept else 0
    if last_update != updates:
        log.warning(
            "%s ends at update %d but the checkpoint is at update %d: %d records are missing "
            "(lost in a machine crash?)",
            UPDATES_FILE,
            last_update,
            updates,
            updates - last_update,
        )
    _cut_jsonl(run_dir / EPISODES_FILE, lambda rec: int(rec.get("env_steps", 0)) <= env_steps)
    _cut_jsonl(run_dir / EVALS_FILE, lambda rec: int(rec.get("update", 0)) <= updates)


def _cut_jsonl(path: Path, keep: Callable[[dict[str, Any]], bool]) -> list[dict[str, Any]]:
    """Keep the leading records of a JSONL log for which ``keep`` holds (stopping at the first
    that does not); rewrite the file with their lines; return them. A torn last line (the
    killed writer's) is dropped; a bad line before it is an error (trulyppo_learner.jsonl)."""
    read = read_jsonl(path, missing_ok=True)
    if read.torn:
        log.warning("%s: dropped a torn last line (written when the run was killed)", path.name)
    if not path.exists():
        return []
    n = 0
    while n < len(read.records) and keep(read.records[n]):
        n += 1
    _rewrite(path, read.lines[:n])
    return read.records[:n]


def _rewrite(path: Path, lines: list[str]) -> None:
    """Replace ``path`` with ``lines`` atomically (a crash mid-resume keeps the old file)."""
    checkpoint.write_atomic(path, "".join(k + "\n" for k in lines).encode())
