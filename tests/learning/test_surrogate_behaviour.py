"""Each surrogate behaves as the paper says, on one fixed real batch: Hopper-v5 rollouts of a
policy trained for 6 updates, then one update with the paper's 10 epochs x 32 minibatches per
surrogate from the same weights and optimiser state. Deterministic (fixed seeds).

The predicates are the paper's observations about one update: the rollback keeps the max ratio
below PPO's; the trust-region methods keep the max KL far below PPO-0.6's and A2C's; Truly
PPO's trust region triggers and its penalty acts; the direct variants (no min) leave far more
samples "not improved while out of range" than the clipped ones. A mutation test swaps the
registry's classes and checks that the predicates then fail, i.e. they can tell the surrogates
apart.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from trulyppo import surrogates as S
from trulyppo.config import build_config
from trulyppo.update import UpdateStats
from trulyppo_learner.core import Learner
from trulyppo_learner.run import InProcessRuntime

VARIANTS: dict[str, tuple[str, dict[str, float]]] = {
    "ppo": ("ppo", {}),
    "ppo-rb": ("ppo-rb", {}),
    "tr-ppo": ("tr-ppo", {}),
    "truly-ppo": ("truly-ppo", {}),
    # at tr-ppo's delta: the two differ only in what happens to a sample past delta
    "truly-ppo@0.035": ("truly-ppo", {"delta": 0.035}),
    "a2c": ("a2c", {}),
    "ppo-0.6": ("ppo", {"epsilon": 0.6}),
    "ppo-direct": ("ppo-direct", {}),
    "tr-ppo-direct": ("tr-ppo-direct", {}),
}


def _cfg(name: str, params: dict[str, float]) -> Any:
    return build_config(
        {"env_id": "Hopper-v5", "surrogate": name, "surrogate_params": params,
         "runtime": "inprocess", "seed": 1},
        discrete=False,
    )  # fmt: skip


@pytest.fixture(scope="module")
def batch() -> tuple[dict[str, Any], list[Any]]:
    """The learner state after 6 ppo updates and the next batch of real Hopper-v5 chunks."""
    cfg = _cfg("ppo", {})
    learner = Learner(cfg, "behaviour")
    rt = InProcessRuntime(cfg, "behaviour")
    rt.start(learner.weights_message())
    try:
        for _ in range(6):
            learner.train_on(rt.collect(learner.version))
            rt.publish(learner.weights_message())
        chunks = rt.collect(learner.version)
    finally:
        rt.close()
    return learner.state(), chunks


def one_update(
    state: dict[str, Any], chunks: list[Any], name: str, params: dict[str, float]
) -> UpdateStats:
    cfg = _cfg(name, params)
    learner = Learner(cfg, "behaviour")
    learner.load_state({**state, "surrogate": {}, "config": cfg.to_dict()})
    return learner.train_on(chunks).stats


def run_all(batch: tuple[dict[str, Any], list[Any]]) -> dict[str, UpdateStats]:
    state, chunks = batch
    return {k: one_update(state, chunks, n, p) for k, (n, p) in VARIANTS.items()}


#: (what the paper says, the predicate over the per-variant statistics)
PREDICATES: list[tuple[str, Callable[[dict[str, UpdateStats]], bool]]] = [
    ("ppo-rb's max ratio < ppo's", lambda s: s["ppo-rb"].ratio_max < s["ppo"].ratio_max),
    (
        "tr-ppo's and truly-ppo's max KL < a2c's / 10",
        lambda s: max(s["tr-ppo"].kl_max, s["truly-ppo"].kl_max) < s["a2c"].kl_max / 10,
    ),
    (
        "tr-ppo's and truly-ppo's max KL < PPO-0.6's / 2",
        lambda s: max(s["tr-ppo"].kl_max, s["truly-ppo"].kl_max) < s["ppo-0.6"].kl_max / 2,
    ),
    (
        "truly-ppo's trust region triggers and its penalty acts",
        lambda s: s["truly-ppo"].trust_region_fraction > 0.02 and s["truly-ppo"].mask_fraction > 0,
    ),
    (
        "at the same delta truly-ppo's penalty pulls the mean KL clearly below tr-ppo's (which "
        "only stops the gradient)",
        lambda s: s["truly-ppo@0.035"].kl_mean < 0.9 * s["tr-ppo"].kl_mean,
    ),
    (
        "ppo-direct leaves many more out-of-range samples not improved than ppo",
        lambda s: s["ppo-direct"].not_improved_fraction > 2 * s["ppo"].not_improved_fraction,
    ),
    (
        "tr-ppo-direct leaves many more violating samples not improved than tr-ppo",
        lambda s: s["tr-ppo-direct"].not_improved_fraction > 2 * s["tr-ppo"].not_improved_fraction,
    ),
    (
        "a2c (no clipping) drifts furthest: max ratio > 10, above PPO-0.6's",
        lambda s: s["a2c"].ratio_max > 10 and s["a2c"].ratio_max > s["ppo-0.6"].ratio_max,
    ),
]


@pytest.fixture(scope="module")
def stats(batch: tuple[dict[str, Any], list[Any]]) -> dict[str, UpdateStats]:
    return run_all(batch)


@pytest.mark.parametrize(("claim", "holds"), PREDICATES, ids=[c for c, _ in PREDICATES])
def test_the_paper_s_behaviour_holds(
    stats: dict[str, UpdateStats], claim: str, holds: Callable[[dict[str, UpdateStats]], bool]
) -> None:
    summary = {
        k: (round(v.ratio_max, 3), round(v.kl_max, 4), round(v.kl_mean, 4),
            round(v.not_improved_fraction, 3), round(v.trust_region_fraction, 3))
        for k, v in stats.items()
    }  # fmt: skip
    assert holds(stats), f"{claim}: (ratio_max, kl_max, kl_mean, not_improved, tr) {summary}"


@pytest.mark.parametrize(
    "pair",
    [("ppo", "ppo-rb"), ("tr-ppo", "a2c"), ("truly-ppo", "tr-ppo"), ("ppo", "ppo-direct"),
     ("truly-ppo", "ppo-penalty"), ("tr-ppo-direct", "tr-ppo")],
    ids=lambda p: f"{p[0]}<->{p[1]}",
)  # fmt: skip
def test_a_miswired_surrogate_breaks_a_predicate(
    batch: tuple[dict[str, Any], list[Any]], pair: tuple[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The mutation the issue names ("the other eight names could be wired to the wrong class
    with every test green"): the learner builds name A with B's class (keeping the parameters
    B's class takes) and vice versa; at least one predicate must then fail."""
    import trulyppo_learner.core as core

    a, b = pair
    swap = {a: b, b: a}

    def miswired(name: str, **params: float) -> S.Surrogate:
        cls = S.SURROGATES[swap.get(name, name)]
        return cls(**{k: v for k, v in params.items() if k in cls.param_names})

    monkeypatch.setattr(core, "make_surrogate", miswired)
    mutated = run_all(batch)
    failed = [c for c, holds in PREDICATES if not holds(mutated)]
    assert failed, "every predicate still holds with the wiring broken"


@pytest.mark.parametrize("name", list(S.SURROGATES))
def test_the_learner_holds_the_named_surrogate(name: str) -> None:
    learner = Learner(_cfg(name, {}), "which")
    assert type(learner.surrogate) is S.SURROGATES[name]
    assert learner.surrogate.name == name
    assert learner.weights_message().surrogate == name
