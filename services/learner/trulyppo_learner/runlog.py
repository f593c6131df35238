"""Where a run's records go: one :class:`RunLogger` interface, three implementations.

- :class:`JsonlLogger` (always on): updates.jsonl, episodes.jsonl, evals.jsonl in the run
  directory, flushed per update (a crash loses nothing), fsync'ed by :meth:`RunLogger.sync`
  before every checkpoint (a checkpoint never runs ahead of the logs);
- :class:`PrometheusLogger` (``--metrics-port``): the per-update series of
  :class:`~trulyppo_learner.metrics.LearnerMetrics`;
- :class:`TensorBoardLogger` (``--tensorboard DIR``, the ``tensorboard`` extra): one scalar per
  numeric updates.jsonl field under the field's name, ``episode_return`` / ``episode_length`` per
  training episode and ``eval_episode_return`` per evaluation episode; the step is always the
  run's env steps.

The run loop hands each logger the same typed records (:mod:`trulyppo_learner.records`) and
:class:`RunLoggers` fans them out.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

from trulyppo.errors import UserError
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.records import EpisodeRecord, EvalRecord, UpdateRecord

UPDATES_FILE = "updates.jsonl"
EPISODES_FILE = "episodes.jsonl"
EVALS_FILE = "evals.jsonl"


class RunLogger(ABC):
    """A sink of a run's records. ``log_update`` gets the update and the training episodes it
    finished; ``log_evals`` the evaluation that follows an update (before its ``log_update``)."""

    @abstractmethod
    def log_update(self, rec: UpdateRecord, episodes: Sequence[EpisodeRecord]) -> None: ...

    def log_evals(self, evals: Sequence[EvalRecord]) -> None:  # noqa: B027  (optional: a no-op by default)
        """Default: evaluations are not this logger's business."""

    def sync(self) -> None:  # noqa: B027  (optional: a no-op by default)
        """Make everything logged so far durable (before a checkpoint)."""

    def close(self) -> None:  # noqa: B027  (optional: a no-op by default)
        """Release files and threads; the logger is not used afterwards."""


def _clean(v: Any) -> Any:
    """JSON has no NaN/Inf: write null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class JsonlLogger(RunLogger):
    """The run directory's three JSONL logs (read back by :mod:`trulyppo_learner.jsonl`)."""

    def __init__(self, run_dir: Path, append: bool = False) -> None:
        mode = "a" if append else "w"
        self.updates: IO[str] = open(run_dir / UPDATES_FILE, mode)  # noqa: SIM115
        self.episodes: IO[str] = open(run_dir / EPISODES_FILE, mode)  # noqa: SIM115
        self.evals: IO[str] = open(run_dir / EVALS_FILE, mode)  # noqa: SIM115

    def log_evals(self, evals: Sequence[EvalRecord]) -> None:
        for e in evals:
            self.evals.write(json.dumps(e.to_json()) + "\n")
        self.evals.flush()

    def log_update(self, rec: UpdateRecord, episodes: Sequence[EpisodeRecord]) -> None:
        for ep in episodes:
            self.episodes.write(json.dumps(ep.to_json()) + "\n")
        self.episodes.flush()
        self.updates.write(json.dumps({k: _clean(v) for k, v in rec.to_json().items()}) + "\n")
        self.updates.flush()

    def sync(self) -> None:
        for f in (self.evals, self.episodes, self.updates):
            f.flush()
            os.fsync(f.fileno())

    def close(self) -> None:
        self.updates.close()
        self.episodes.close()
        self.evals.close()


class PrometheusLogger(RunLogger):
    """The per-update series of ``metrics``; the metrics (and their HTTP server) stay the
    caller's, so :meth:`close` leaves them open."""

    def __init__(self, metrics: LearnerMetrics) -> None:
        self.metrics = metrics

    def log_evals(self, evals: Sequence[EvalRecord]) -> None:
        self.metrics.observe_eval([e.ret for e in evals])

    def log_update(self, rec: UpdateRecord, episodes: Sequence[EpisodeRecord]) -> None:
        m = self.metrics
        for reason, n in rec.env_errors_by_reason.items():
            m.env_errors(reason, n)
        m.add_env_steps(rec.batch_env_steps)
        m.observe_episodes([e.ret for e in episodes])
        m.observe_record(rec)


def _number(v: Any) -> float | None:
    """A finite int/float as a float, else None (bools, NaN, absent values are not scalars)."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


class TensorBoardLogger(RunLogger):
    """TensorBoard event files in ``logdir``, written with tensorboard's own writer (no torch,
    no TensorFlow). On resume (``start_step`` > 0) a session-start event tells TensorBoard to
    drop the points a killed run logged after its last checkpoint."""

    @staticmethod
    def require() -> tuple[Any, Any, Any]:
        """tensorboard's event, summary and writer modules; a one-line UserError naming the
        extra when the package is missing."""
        try:
            # by name: an optional extra without type information
            return (
                importlib.import_module("tensorboard.compat.proto.event_pb2"),
                importlib.import_module("tensorboard.compat.proto.summary_pb2"),
                importlib.import_module("tensorboard.summary.writer.event_file_writer"),
            )
        except ImportError as e:
            raise UserError(
                f"--tensorboard needs the tensorboard package ({e}): "
                "pip install 'trulyppo[tensorboard]'"
            ) from None

    def __init__(self, logdir: Path, start_step: int = 0) -> None:
        event_pb2, summary_pb2, writer = self.require()
        self._event_pb2, self._summary_pb2 = event_pb2, summary_pb2
        Path(logdir).mkdir(parents=True, exist_ok=True)
        self._writer = writer.EventFileWriter(str(logdir))
        if start_step > 0:
            log_start = event_pb2.SessionLog(status=event_pb2.SessionLog.START)
            self._writer.add_event(
                event_pb2.Event(wall_time=time.time(), step=start_step, session_log=log_start)
            )

    def _scalars(self, step: int, values: Iterable[tuple[str, float]]) -> None:
        summary = self._summary_pb2.Summary(
            value=[self._summary_pb2.Summary.Value(tag=t, simple_value=v) for t, v in values]
        )
        if summary.value:
            event = self._event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary)
            self._writer.add_event(event)

    def log_evals(self, evals: Sequence[EvalRecord]) -> None:
        for e in evals:
            self._scalars(e.env_steps, [("eval_episode_return", float(e.ret))])

    def log_update(self, rec: UpdateRecord, episodes: Sequence[EpisodeRecord]) -> None:
        for ep in episodes:
            self._scalars(
                ep.env_steps,
                [("episode_return", float(ep.ret)), ("episode_length", float(ep.length))],
            )
        numbers = ((k, _number(v)) for k, v in rec.to_json().items())
        self._scalars(rec.env_steps, [(k, v) for k, v in numbers if v is not None])

    def sync(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class RunLoggers(RunLogger):
    """Fans every record out to ``loggers`` in order; :meth:`close` closes them all even when
    one fails (the first error is raised after)."""

    def __init__(self, loggers: Sequence[RunLogger]) -> None:
        self.loggers = list(loggers)

    def log_update(self, rec: UpdateRecord, episodes: Sequence[EpisodeRecord]) -> None:
        for lg in self.loggers:
            lg.log_update(rec, episodes)

    def log_evals(self, evals: Sequence[EvalRecord]) -> None:
        for lg in self.loggers:
            lg.log_evals(evals)

    def sync(self) -> None:
        for lg in self.loggers:
            lg.sync()

    def close(self) -> None:
        first: BaseException | None = None
        for lg in self.loggers:
            try:
                lg.close()
            except Exception as e:
                first = first or e
        if first is not None:
            raise first
