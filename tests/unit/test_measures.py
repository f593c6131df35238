"""The paper's measures on synthetic episode logs whose answers are known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trulyppo import measures as M


def _log(returns: list[float], every: int = 2048) -> tuple[list[float], list[float]]:
    return [every * (i + 1) for i in range(len(returns))], returns


# --- (a) timesteps to reach the threshold -------------------------------------------------------
def test_threshold_never_reached() -> None:
    steps, rets = _log([2999.0] * 50)
    assert M.timesteps_to_threshold(steps, rets, 3000.0) is None


def test_single_high_episode_is_not_enough() -> None:
    # one spike of 30000 lifts a 10-episode mean to 3000 + ... only if the others allow it
    rets = [0.0] * 30
    rets[15] = 29_999.0  # mean of any window containing it: 2999.9 < 3000
    steps, rets = _log(rets)
    assert M.timesteps_to_threshold(steps, rets, 3000.0) is None


def test_reached_on_the_last_window() -> None:
    rets = [1000.0] * 20 + [3000.0] * 10  # only the final 10 episodes average 3000
    steps, rets = _log(rets)
    assert M.timesteps_to_threshold(steps, rets, 3000.0) == steps[-1] == 30 * 2048


def test_tie_at_the_threshold_counts_as_reached() -> None:
    # 0.1 + 0.2 style rounding must not turn an exact tie into "not reached"
    rets = [2999.9, 3000.1] * 5
    steps, rets = _log(rets)
    assert M.timesteps_to_threshold(steps, rets, 3000.0) == steps[9]


def test_first_window_wins_and_the_answer_is_its_last_episode() -> None:
    rets = [0.0] * 5 + [4000.0] * 8 + [0.0] * 20 + [5000.0] * 10
    steps, rets = _log(rets)
    # windows ending at episode index 12: 2 zeros + 8 x 4000 -> mean 3200 >= 3000; index 11:
    # 3 zeros + 7 x 4000 = 2800 < 3000
    assert M.timesteps_to_threshold(steps, rets, 3000.0) == steps[12]


def test_negative_threshold_reacher() -> None:
    rets = [-10.0] * 10 + [-5.0] * 10
    steps, rets = _log(rets)
    assert M.timesteps_to_threshold(steps, rets, -5.0) == steps[19]
    assert M.timesteps_to_threshold(steps, rets, -4.9) is None


def test_unsorted_input_is_ordered_by_timestep() -> None:
    steps, rets = _log([0.0] * 10 + [3000.0] * 10)
    order = np.random.default_rng(0).permutation(len(steps))
    got = M.timesteps_to_threshold([steps[i] for i in order], [rets[i] for i in order], 3000.0)
    assert got == steps[19]


def test_fewer_episodes_than_the_window() -> None:
    assert M.timesteps_to_threshold([1, 2, 3], [1e9, 1e9, 1e9], 0.0) is None
    assert M.timesteps_to_threshold([1, 2, 3], [5.0, 5.0, 5.0], 5.0, window=3) == 3


def test_threshold_bad_input() -> None:
    with pytest.raises(ValueError, match="window"):
        M.timesteps_to_threshold([1], [1.0], 0.0, window=0)
    with pytest.raises(ValueError, match="returns"):
        M.timesteps_to_threshold([1, 2], [1.0], 0.0)


# --- (b) the average over the last 40 % ---------------------------------------------------------
def test_last_fraction_mean_uses_episodes_after_60_percent() -> None:
    steps = [100, 500, 600, 601, 1000]
    rets = [1.0, 2.0, 3.0, 10.0, 20.0]
    # total 1000: episodes strictly after 600 steps: 601 and 1000
    assert M.last_fraction_mean(steps, rets, 1000) == pytest.approx(15.0)
    assert M.last_fraction_mean(steps, rets, 1000, fraction=1.0) == pytest.approx(7.2)


def test_last_fraction_mean_without_episodes_is_nan() -> None:
    assert math.isnan(M.last_fraction_mean([10, 20], [1.0, 2.0], 1000))
    with pytest.raises(ValueError, match="fraction"):
        M.last_fraction_mean([1], [1.0], 10, fraction=0.0)


# --- over seeds ---------------------------------------------------------------------------------
def test_seed_summary_median_and_range() -> None:
    s = M.SeedSummary((300_000.0, 100_000.0, 200_000.0))
    assert s.median == 200_000.0
    assert s.range == (100_000.0, 300_000.0)
    assert s.reached == 3


def test_seed_summary_not_reached_ranks_last() -> None:
    # 2 of 3 reached: the median is the slower of the two
    s = M.SeedSummary((100_000.0, None, 300_000.0))
    assert s.median == 300_000.0
    assert s.reached == 2
    assert s.range == (100_000.0, 300_000.0)
    # 1 of 3 reached: the median falls among the "not reached"
    assert M.SeedSummary((100_000.0, None, None)).median is None
    # an even count averages the middle two; one of them not reached: not reached
    assert M.SeedSummary((1.0, 3.0, 5.0, 7.0)).median == 4.0
    assert M.SeedSummary((1.0, 3.0, None, None)).median is None
    assert M.SeedSummary((None, None)).range is None


def test_mean_std_ddof1() -> None:
    m, s = M.mean_std([1.0, 3.0])
    assert (m, s) == (2.0, pytest.approx(math.sqrt(2.0)))
    assert M.mean_std([5.0]) == (5.0, 0.0)
    m, s = M.mean_std([math.nan])
    assert math.isnan(m)
    assert math.isnan(s)


def test_diagnostics_summary_whole_run_and_last_40_percent() -> None:
    ups = [{"env_steps": 100 * (i + 1), "kl_max": float(i)} for i in range(10)]
    ups.append({"env_steps": 1100, "kl_max": None})  # a skipped update writes null
    out = M.diagnostics_summary(ups, 1000, keys=("kl_max",))
    # whole run: mean 0..9 = 4.5; last 40 %: env_steps > 600: i = 6..9 -> 7.5
    assert out["kl_max"] == (pytest.approx(4.5), pytest.approx(7.5))


def test_thresholds_and_paper_table_cover_the_same_tasks() -> None:
    assert set(M.THRESHOLDS) == set(M.PAPER_RESULTS)
    assert M.threshold_of("Hopper-v5") == 3000.0
    assert M.threshold_of("Reacher-v5") == -5.0
    assert M.threshold_of("CartPole-v1") is None
    assert M.PAPER_RESULTS["Hopper"]["truly-ppo"] == (166, 3263.7)


def test_permutation_p_hand_counted() -> None:
    # [1, 2] vs [3, 4]: of the C(4,2) = 6 splits, |diff| >= 2 for {1,2}|{3,4} and {3,4}|{1,2}
    assert M.permutation_p([1.0, 2.0], [3.0, 4.0]) == pytest.approx(2 / 6)
    # fully separated 5 vs 5: only the two extreme splits, 2/252
    assert M.permutation_p([1, 2, 3, 4, 5], [6, 7, 8, 9, 10]) == pytest.approx(2 / 252)
    # identical groups: every split is at least as extreme as a zero difference
    assert M.permutation_p([1.0, 1.0], [1.0, 1.0]) == 1.0


def test_permutation_p_is_symmetric_and_rejects_empty_groups() -> None:
    a, b = [3220.4, 3025.8, 1941.9], [2346.9, 3351.6, 1452.9]
    assert M.permutation_p(a, b) == M.permutation_p(b, a)
    with pytest.raises(ValueError, match="at least one"):
        M.permutation_p([], [1.0])
