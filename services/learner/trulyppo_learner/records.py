"""The typed records of a run: one update, one training episode, one evaluation episode.

The run loop builds them; every :class:`~trulyppo_learner.runlog.RunLogger` (JSONL, Prometheus,
TensorBoard) reads them by attribute. Their ``to_json`` views are the lines of updates.jsonl,
episodes.jsonl and evals.jsonl, whose field names and order are a public contract
(docs/metrics.md, the plots, ``trulyppo compare``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from trulyppo.update import UpdateStats

if TYPE_CHECKING:
    from trulyppo_learner.core import UpdateResult

#: the fields of the learner's record (core.Learner.train_on) besides the UpdateStats scalars,
#: ``skipped`` and ``beta``; a field outside this set fails loudly instead of being dropped
_LEARNER_FIELDS = (
    "update", "env_steps", "episode_return_mean", "episodes", "policy_version",
    "policy_lag_max", "policy_lag_mean", "chunks", "external_chunks", "external_steps",
    "update_seconds", "samples", "invalid_samples", "env_errors",
)  # fmt: skip
_STATS_FIELDS = frozenset(f.name for f in fields(UpdateStats)) - {"ratio", "kl"}


class EpisodeRecord(NamedTuple):
    """A finished training episode (raw return); a line of episodes.jsonl."""

    env_steps: int
    ret: float
    length: int

    def to_json(self) -> dict[str, Any]:
        return {"env_steps": self.env_steps, "return": self.ret, "length": self.length}


class EvalRecord(NamedTuple):
    """A deterministic evaluation episode after update ``update``; a line of evals.jsonl."""

    update: int
    env_steps: int
    ret: float
    length: int

    def to_json(self) -> dict[str, Any]:
        return {
            "update": self.update,
            "env_steps": self.env_steps,
            "return": self.ret,
            "length": self.length,
        }


@dataclass(frozen=True)
class UpdateRecord:
    """One update: the learner's :class:`UpdateStats` and the run's counters and timings.

    Values are kept as the learner produced them (ints stay ints), so ``to_json`` writes
    exactly what the loop wrote when the record was a dict.
    """

    update: int
    env_steps: int
    #: the update's diagnostics; meaningless when ``skipped``
    stats: UpdateStats
    #: too few valid samples for a minibatch: no optimiser step, no statistics written
    skipped: bool
    episode_return_mean: float
    episodes: int
    policy_version: int
    policy_lag_max: float
    policy_lag_mean: float
    chunks: int
    external_chunks: int
    external_steps: int
    update_seconds: float
    samples: int
    invalid_samples: int
    #: env errors reported in the batch, all reasons together
    env_errors: int
    #: ppo-penalty's KL coefficient after the update; None for every other surrogate
    beta: float | None
    #: mean return of the evaluation after this update; None when none ran
    eval_return: float | None
    eval_seconds: float
    wall_time: float
    sps: float
    collect_seconds: float
    actors_left_out: int
    actor_restarts: int
    # --- not in updates.jsonl: what the metrics need besides the line
    #: env steps of this update's chunks, external actors' included
    batch_env_steps: int = 0
    env_errors_by_reason: dict[str, int] = field(default_factory=dict)
    #: policy lag of each chunk of the batch, in versions
    policy_lags: np.ndarray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))

    @classmethod
    def from_update(
        cls,
        res: UpdateResult,
        *,
        eval_return: float | None,
        eval_seconds: float,
        wall_time: float,
        sps: float,
        collect_seconds: float,
        actors_left_out: int,
        actor_restarts: int,
        batch_env_steps: int,
    ) -> UpdateRecord:
        """The learner's result (its record is a dict: core.py's boundary) plus the loop's
        timings and counters."""
        rec = dict(res.record)
        skipped = bool(rec.pop("skipped", False))
        beta = rec.pop("beta", None)
        for name in _STATS_FIELDS:
            rec.pop(name, None)
        unknown = set(rec) - set(_LEARNER_FIELDS)
        if unknown:
            raise ValueError(
                f"the learner's update record has fields UpdateRecord does not know: "
                f"{sorted(unknown)}; add them to trulyppo_learner.records.UpdateRecord"
            )
        return cls(
            **{name: rec[name] for name in _LEARNER_FIELDS},
            stats=res.stats,
            skipped=skipped,
            beta=beta,
            eval_return=eval_return,
            eval_seconds=eval_seconds,
            wall_time=wall_time,
            sps=sps,
            collect_seconds=collect_seconds,
            actors_left_out=actors_left_out,
            actor_restarts=actor_restarts,
            batch_env_steps=batch_env_steps,
            env_errors_by_reason=dict(res.env_errors),
            policy_lags=res.lags,
        )

    def to_json(self) -> dict[str, Any]:
        """The updates.jsonl line, keys in the file's order (NaN still NaN: the writer nulls
        it)."""
        head: dict[str, Any] = {"update": self.update, "env_steps": self.env_steps}
        out = {**head, **({"skipped": True} if self.skipped else self.stats.record())}
        out.update(
            episode_return_mean=self.episode_return_mean,
            episodes=self.episodes,
            policy_version=self.policy_version,
            policy_lag_max=self.policy_lag_max,
            policy_lag_mean=self.policy_lag_mean,
            chunks=self.chunks,
            external_chunks=self.external_chunks,
            external_steps=self.external_steps,
            update_seconds=self.update_seconds,
            samples=self.samples,
            invalid_samples=self.invalid_samples,
            env_errors=self.env_errors,
        )
        if self.beta is not None:
            out["beta"] = self.beta
        if self.eval_return is not None:
            out["eval_return"] = self.eval_return
        out.update(
            eval_seconds=self.eval_seconds,
            wall_time=self.wall_time,
            sps=self.sps,
            collect_seconds=self.collect_seconds,
            actors_left_out=self.actors_left_out,
            actor_restarts=self.actor_restarts,
        )
        return out


def _opt_float(v: Any) -> float | None:
    return None if v is None else float(v)


@dataclass(frozen=True)
class UpdateGauges:
    """What one update sets on the per-update gauges; None leaves a gauge unchanged. The field
    names are the updates.jsonl keys."""

    ratio_max: float | None = None
    ratio_min: float | None = None
    ratio_mean: float | None = None
    clip_fraction: float | None = None
    kl_max: float | None = None
    kl_mean: float | None = None
    trust_region_fraction: float | None = None
    not_improved_fraction: float | None = None
    entropy: float | None = None
    explained_variance: float | None = None
    policy_loss: float | None = None
    value_loss: float | None = None
    beta: float | None = None
    policy_version: float | None = None
    mask_fraction: float | None = None
    sps: float | None = None
    episode_return_mean: float | None = None

    @classmethod
    def of(cls, record: UpdateRecord | Mapping[str, Any]) -> UpdateGauges:
        if not isinstance(record, UpdateRecord):
            # an updates.jsonl line as a dict (the documented Python API, external tooling)
            return cls(**{f.name: _opt_float(record.get(f.name)) for f in fields(cls)})
        run = cls(
            beta=_opt_float(record.beta),
            policy_version=float(record.policy_version),
            sps=float(record.sps),
            episode_return_mean=float(record.episode_return_mean),
        )
        if record.skipped:  # no statistics: those gauges keep the last update's values
            return run
        s = record.stats
        return replace(
            run,
            ratio_max=s.ratio_max,
            ratio_min=s.ratio_min,
            ratio_mean=s.ratio_mean,
            clip_fraction=s.clip_fraction,
            kl_max=s.kl_max,
            kl_mean=s.kl_mean,
            trust_region_fraction=s.trust_region_fraction,
            not_improved_fraction=s.not_improved_fraction,
            entropy=s.entropy,
            explained_variance=s.explained_variance,
            policy_loss=s.policy_loss,
            value_loss=s.value_loss,
            mask_fraction=s.mask_fraction,
        )
