"""LearnerMetrics: real HTTP scrapes of a served registry, parsed by prometheus_client."""

from __future__ import annotations

import math
import socket
import time
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from prometheus_client.samples import Sample

from trulyppo import __version__
from trulyppo_learner import metrics as M
from trulyppo_learner.metrics import LearnerMetrics, free_port

BASE = {"run_id": "run-test", "surrogate": "truly-ppo", "env_id": "Hopper-v5"}


def scrape(port: int) -> dict[str, tuple[str, list[Sample]]]:
    """GET /metrics; family name -> (type, samples)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as resp:
        assert resp.status == 200
        text = resp.read().decode("utf-8")
    return {f.name: (f.type, list(f.samples)) for f in text_string_to_metric_families(text)}


def family_name(sample_name: str) -> str:
    """The family of a sample: counters lose ``_total``, histograms ``_bucket/_count/_sum``."""
    if M.METRIC_TYPES.get(sample_name) == "counter":
        return sample_name.removesuffix("_total")
    for suffix in ("_bucket", "_count", "_sum"):
        base = sample_name.removesuffix(suffix)
        if M.METRIC_TYPES.get(base) == "histogram":
            return base
    return sample_name


def value(fams: dict[str, tuple[str, list[Sample]]], name: str, **labels: str) -> float:
    want = {**BASE, **labels}
    sample_name = name
    matches = [
        s.value
        for s in fams[family_name(name)][1]
        if s.name == sample_name and all(s.labels.get(k) == v for k, v in want.items())
    ]
    assert len(matches) == 1, (name, labels, matches)
    return float(matches[0])


def buckets(fams: dict[str, tuple[str, list[Sample]]], name: str) -> dict[float, float]:
    return {
        float(s.labels["le"]): float(s.value)
        for s in fams[name][1]
        if s.name == name + "_bucket" and s.labels["run_id"] == BASE["run_id"]
    }


def make_update(
    rng: np.random.Generator, n: int = 2048, scale: float = 0.15, update: int = 1
) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
    """A realistic update: log-ratios ~ N(0, scale), KL ~ 0.5*logratio^2-ish, one outlier."""
    log_r = rng.normal(0.0, scale, n)
    log_r[rng.integers(n)] = math.log(4.5)  # the paper's ppo symptom: one ratio far outside
    ratio = np.exp(log_r)
    kl = 0.5 * log_r**2 + rng.exponential(0.002, n)
    adv = rng.normal(size=n)
    clipped = np.abs(ratio - 1) >= 0.2
    triggered = kl >= 0.03
    record = {
        "update": float(update),
        "env_steps": float(n * update),
        "wall_time": 12.5 * update,
        "sps": 1800.0,
        "ratio_max": float(ratio.max()),
        "ratio_min": float(ratio.min()),
        "ratio_mean": float(ratio.mean()),
        "clip_fraction": float(clipped.mean()),
        "kl_max": float(kl.max()),
        "kl_mean": float(kl.mean()),
        "trust_region_fraction": float(triggered.mean()),
        "not_improved_fraction": float(((ratio * adv < adv) & triggered).mean()),
        "entropy": 1.42,
        "explained_variance": 0.31,
        "policy_loss": -0.012,
        "value_loss": 0.9,
        "episode_return_mean": 812.5,
        "policy_version": float(update),
        "mask_fraction": float(triggered.mean()),
        "policy_lag_max": 1.0,
        "policy_lag_mean": 0.5,
    }
    return record, ratio, kl


@pytest.fixture
def served() -> Iterator[tuple[LearnerMetrics, int]]:
    m = LearnerMetrics(**BASE)
    port = m.serve("127.0.0.1", free_port())
    try:
        yield m, port
    finally:
        m.close()


def test_every_contract_name_is_exported_with_its_type_from_the_first_scrape(
    served: tuple[LearnerMetrics, int],
) -> None:
    _, port = served
    fams = scrape(port)
    for name, typ in M.METRIC_TYPES.items():
        fam = family_name(name)
        assert fam in fams, f"{name} missing from the first scrape"
        assert fams[fam][0] == typ, (name, fams[fam][0], typ)
        assert fams[fam][1], f"{name} has no samples"
    # counters are exposed under their _total name and start at 0
    for name in M.COUNTERS:
        assert all(s.value == 0 for s in fams[family_name(name)][1] if s.name == name)
    # the reasons are pre-initialised
    for reason in M.REJECTION_REASONS:
        assert value(fams, M.CHUNKS_REJECTED_TOTAL, reason=reason) == 0
    for reason in M.ENV_ERROR_REASONS:
        assert value(fams, M.ENV_ERRORS_TOTAL, reason=reason) == 0


def test_every_series_carries_the_bounded_base_labels(served: tuple[LearnerMetrics, int]) -> None:
    _, port = served
    allowed = {"run_id", "surrogate", "env_id", "reason", "le", "version"}
    for fam, (_, samples) in scrape(port).items():
        if not fam.startswith("trulyppo_"):
            continue
        for s in samples:
            assert {k: s.labels[k] for k in BASE} == BASE, (fam, s)
            assert set(s.labels) <= allowed, (fam, s.labels)


def test_values_are_sane_after_an_update(served: tuple[LearnerMetrics, int]) -> None:
    m, port = served
    rng = np.random.default_rng(7)
    record, ratio, kl = make_update(rng)
    m.observe_update(record, ratio, kl, 0.8, 1.1, np.array([0, 0, 1, 1, 1, 2]))
    m.observe_episodes([812.5, -3.0, 1500.0])
    m.add_env_steps(2048)
    m.set_actors_alive(4)
    fams = scrape(port)

    assert value(fams, M.RATIO_MAX) >= 1.0 >= value(fams, M.RATIO_MIN) > 0
    assert value(fams, M.RATIO_MAX) == pytest.approx(ratio.max())
    assert value(fams, M.RATIO_MAX) > 4  # the outlier
    assert value(fams, M.KL_MAX) >= value(fams, M.KL_MEAN) >= 0
    for frac in (
        M.CLIP_FRACTION,
        M.TRUST_REGION_FRACTION,
        M.NOT_IMPROVED_FRACTION,
        M.SURROGATE_MASK_FRACTION,
    ):
        assert 0.0 <= value(fams, frac) <= 1.0, frac
    assert value(fams, M.CLIP_FRACTION) == pytest.approx(float((np.abs(ratio - 1) >= 0.2).mean()))
    assert value(fams, M.POLICY_ENTROPY) == pytest.approx(1.42)
    assert value(fams, M.EPISODE_RETURN_MEAN) == pytest.approx(812.5)
    assert value(fams, M.POLICY_VERSION) == 1
    assert value(fams, M.ENV_STEPS_PER_SECOND) == 1800
    assert math.isnan(value(fams, M.PENALTY_BETA))  # not ppo-penalty: no beta in the record
    assert value(fams, M.UPDATES_TOTAL) == 1
    assert value(fams, M.ENV_STEPS_TOTAL) == 2048
    assert value(fams, M.EPISODES_TOTAL) == 3
    assert value(fams, M.ACTORS_ALIVE) == 4
    assert value(fams, "trulyppo_info", version=__version__) == 1

    # the episode-return histogram reaches negative returns
    ret = buckets(fams, M.EPISODE_RETURN_HIST)
    assert ret[-2.0] == 1
    assert ret[1000.0] == 2
    assert ret[math.inf] == 3
    # the per-sample policy lags were counted (cumulative le buckets)
    lag = buckets(fams, M.POLICY_LAG)
    assert (lag[0.0], lag[1.0], lag[2.0], lag[math.inf]) == (2, 5, 6, 6)
    assert value(fams, M.POLICY_LAG + "_sum") == 5
    upd = buckets(fams, M.UPDATE_DURATION)
    assert upd[0.5] == 0
    assert upd[1.0] == 1
    # the last-update timestamp moved to "now"
    assert value(fams, M.LAST_UPDATE_TIMESTAMP) == pytest.approx(time.time(), abs=60)


def test_episode_return_nan_leaves_the_gauge_unchanged(served: tuple[LearnerMetrics, int]) -> None:
    m, port = served
    rng = np.random.default_rng(1)
    record, ratio, kl = make_update(rng)
    m.observe_update(record, ratio, kl, 0.5, 0.5, np.zeros(4))
    record2, ratio2, kl2 = make_update(rng, update=2)
    record2["episode_return_mean"] = math.nan
    record2["beta"] = 2.0
    m.observe_update(record2, ratio2, kl2, 0.5, 0.5, np.zeros(4))
    fams = scrape(port)
    assert value(fams, M.EPISODE_RETURN_MEAN) == pytest.approx(812.5)
    assert value(fams, M.PENALTY_BETA) == 2.0
    assert value(fams, M.POLICY_VERSION) == 2


def expected_cumulative(x: np.ndarray, bounds: tuple[float, ...]) -> dict[float, float]:
    out = {b: float(np.count_nonzero(x <= b)) for b in bounds}
    out[math.inf] = float(x.size)
    return out


def test_ratio_and_kl_histograms_are_the_last_updates_distribution(
    served: tuple[LearnerMetrics, int],
) -> None:
    m, port = served
    rng = np.random.default_rng(3)
    # empty (all-zero) distributions before the first update, but present
    fams = scrape(port)
    assert buckets(fams, M.RATIO_HIST)[math.inf] == 0
    assert set(buckets(fams, M.RATIO_HIST)) == {*M.RATIO_BUCKETS, math.inf}
    assert set(buckets(fams, M.KL_HIST)) == {*M.KL_BUCKETS, math.inf}

    record, ratio1, kl1 = make_update(rng, n=2048, scale=0.05)
    m.observe_update(record, ratio1, kl1, 0.5, 0.5, np.zeros(1))
    fams = scrape(port)
    assert buckets(fams, M.RATIO_HIST) == expected_cumulative(ratio1, M.RATIO_BUCKETS)
    assert buckets(fams, M.KL_HIST) == expected_cumulative(kl1, M.KL_BUCKETS)

    # a second, wider and smaller, update REPLACES the distribution (no accumulation)
    record, ratio2, kl2 = make_update(rng, n=1000, scale=0.4, update=2)
    m.observe_update(record, ratio2, kl2, 0.5, 0.5, np.zeros(1))
    fams = scrape(port)
    got = buckets(fams, M.RATIO_HIST)
    assert got == expected_cumulative(ratio2, M.RATIO_BUCKETS)
    assert got[math.inf] == 1000
    assert value(fams, M.RATIO_HIST + "_count") == 1000
    assert value(fams, M.RATIO_HIST + "_sum") == pytest.approx(ratio2.sum())
    assert buckets(fams, M.KL_HIST) == expected_cumulative(kl2, M.KL_BUCKETS)
    # the clip range is visible: the share inside [0.8, 1.2] can be read off the buckets
    inside = got[1.2] - got[0.8]
    assert inside == np.count_nonzero((ratio2 > 0.8) & (ratio2 <= 1.2))


def test_histogram_ignores_nan_and_counts_inf_only_in_the_inf_bucket(
    served: tuple[LearnerMetrics, int],
) -> None:
    m, port = served
    rng = np.random.default_rng(0)
    record, _, _ = make_update(rng)
    ratio = np.array([0.9, 1.0, np.inf, np.nan])
    kl = np.array([0.0, 0.01, 0.2, np.nan])
    m.observe_update(record, ratio, kl, 0.1, 0.1, np.array([np.nan, 1.0]))
    fams = scrape(port)
    r = buckets(fams, M.RATIO_HIST)
    assert r[16.0] == 2
    assert r[math.inf] == 3
    assert buckets(fams, M.POLICY_LAG)[math.inf] == 1


def test_counters_are_monotone_across_scrapes_and_reasons_increment(
    served: tuple[LearnerMetrics, int],
) -> None:
    m, port = served
    m.chunk_accepted()
    m.chunk_rejected("run_id")
    m.add_env_steps(100)
    first = scrape(port)
    m.chunk_accepted()
    m.chunk_accepted()
    m.chunk_rejected("run_id")
    m.chunk_rejected("schema")
    m.chunk_rejected("brand-new-reason")
    m.chunk_stale()
    m.chunk_dropped(3)
    m.weights_published()
    m.actor_restarted()
    m.env_errors("step", 2)
    m.actors_left_out(2)
    m.actor_timeout()
    m.add_env_steps(50)
    m.add_env_steps(0)  # no-op
    second = scrape(port)

    for name in M.COUNTERS:
        fam = family_name(name)
        before = {tuple(sorted(s.labels.items())): s.value for s in first[fam][1] if s.name == name}
        after = {tuple(sorted(s.labels.items())): s.value for s in second[fam][1] if s.name == name}
        for key, v in before.items():
            assert after[key] >= v, (name, key)

    assert value(second, M.CHUNKS_REJECTED_TOTAL, reason="run_id") == 2
    assert value(second, M.CHUNKS_REJECTED_TOTAL, reason="schema") == 1
    assert value(second, M.CHUNKS_REJECTED_TOTAL, reason="brand-new-reason") == 1
    assert value(second, M.CHUNKS_REJECTED_TOTAL, reason="malformed") == 0
    assert value(second, M.CHUNKS_TOTAL) == 3
    assert value(second, M.CHUNKS_STALE_TOTAL) == 1
    assert value(second, M.CHUNKS_DROPPED_TOTAL) == 3
    assert value(second, M.WEIGHTS_PUBLISHED_TOTAL) == 1
    assert value(second, M.ACTOR_RESTARTS_TOTAL) == 1
    assert value(second, M.ENV_ERRORS_TOTAL, reason="step") == 2
    assert value(second, M.ACTORS_LEFT_OUT_TOTAL) == 2
    assert value(second, M.ACTOR_TIMEOUTS_TOTAL) == 1
    assert value(second, M.ENV_STEPS_TOTAL) == 150


def test_reason_cardinality_is_bounded() -> None:
    m = LearnerMetrics(**BASE)
    for i in range(3 * M.MAX_REASONS):
        m.chunk_rejected(f"r{i}")
    reasons = {
        s.labels["reason"]
        for f in m.registry.collect()
        if f.name == M.CHUNKS_REJECTED_TOTAL.removesuffix("_total")
        for s in f.samples
        if s.name == M.CHUNKS_REJECTED_TOTAL
    }
    assert len(reasons) == M.MAX_REASONS
    total = sum(
        s.value
        for f in m.registry.collect()
        if f.name == M.CHUNKS_REJECTED_TOTAL.removesuffix("_total")
        for s in f.samples
        if s.name == M.CHUNKS_REJECTED_TOTAL
    )
    assert total == 3 * M.MAX_REASONS  # nothing lost: the overflow is counted as "other"


def test_liveness_gauges(served: tuple[LearnerMetrics, int]) -> None:
    m, port = served
    fams = scrape(port)
    assert value(fams, M.TRANSPORT_DEGRADED) == 0
    assert math.isnan(value(fams, M.SECONDS_SINCE_LAST_CHUNK))
    # before any update the timestamp is the start time (so the stuck alert covers startup)
    assert value(fams, M.LAST_UPDATE_TIMESTAMP) > 1e9
    m.set_last_chunk_times(1_000.0, 1_012.5)
    m.set_transport_degraded(True)
    fams = scrape(port)
    assert value(fams, M.ACTOR_LAST_CHUNK_TIMESTAMP) == 1000.0
    assert value(fams, M.SECONDS_SINCE_LAST_CHUNK) == 12.5
    assert value(fams, M.TRANSPORT_DEGRADED) == 1
    m.set_transport_degraded(False)
    m.set_last_chunk_times(math.nan, 1_013.0)  # no live actor
    fams = scrape(port)
    assert value(fams, M.TRANSPORT_DEGRADED) == 0
    assert math.isnan(value(fams, M.SECONDS_SINCE_LAST_CHUNK))


def test_instances_have_separate_registries() -> None:
    a = LearnerMetrics("a", "ppo", "Hopper-v5")
    b = LearnerMetrics("b", "ppo", "Hopper-v5")
    a.chunk_accepted()
    assert a.registry is not b.registry
    assert a.registry.get_sample_value(M.CHUNKS_TOTAL, {**BASE, "run_id": "a", "surrogate": "ppo"})
    assert (
        b.registry.get_sample_value(M.CHUNKS_TOTAL, {**BASE, "run_id": "b", "surrogate": "ppo"})
        == 0
    )


def test_port_in_use_is_a_clear_error_and_close_frees_the_port() -> None:
    port = free_port()
    first = LearnerMetrics(**BASE)
    assert first.serve("127.0.0.1", port) == port
    second = LearnerMetrics(**BASE)
    try:
        with pytest.raises(OSError, match=rf"127\.0\.0\.1:{port}.*already in use"):
            second.serve("127.0.0.1", port)
        assert second.port is None
    finally:
        first.close()
    # closed: the port is free again, and can be served by another instance
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0
    try:
        assert second.serve("127.0.0.1", port) == port
        assert M.RATIO_MAX in scrape(port)
    finally:
        second.close()
    second.close()  # idempotent


def test_port_in_use_by_a_foreign_listener() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        m = LearnerMetrics(**BASE)
        with pytest.raises(OSError, match="cannot serve Prometheus metrics"):
            m.serve("127.0.0.1", port)


@pytest.mark.parametrize("port", [0, -1, 70000])
def test_invalid_port_is_rejected(port: int) -> None:
    with pytest.raises(ValueError, match="metrics port"):
        LearnerMetrics(**BASE).serve("127.0.0.1", port)


def test_serving_twice_is_an_error(served: tuple[LearnerMetrics, int]) -> None:
    m, _ = served
    with pytest.raises(RuntimeError, match="already served"):
        m.serve("127.0.0.1", free_port())
