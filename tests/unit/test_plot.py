"""plot_runs: the paper's figure set from synthesized run directories, checked on the real PNG."""

from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import yaml

from trulyppo_learner.plot import PANEL_TITLES, load_run, plot_runs

BATCH = 2048


def write_run(
    root: Path,
    surrogate: str,
    seed: int,
    *,
    total_steps: int = 120_000,
    ratio_max_scale: float = 1.5,
    config: bool = True,
) -> Path:
    """A realistic run directory: config.yaml, updates.jsonl, episodes.jsonl."""
    rng = np.random.default_rng([zlib.crc32(surrogate.encode()), seed])
    d = root / f"{surrogate}-s{seed}"
    d.mkdir(parents=True)
    if config:
        cfg = {"surrogate": surrogate, "env_id": "Hopper-v5", "seed": seed, "total_steps": 1e6}
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    with (d / "updates.jsonl").open("w") as f:
        for u in range(1, total_steps // BATCH + 1):
            steps = u * BATCH
            prog = steps / total_steps
            rec = {
                "update": u,
                "env_steps": steps,
                "wall_time": 1.3 * u,
                "sps": 1500.0 + rng.normal(0, 50),
                "ratio_max": float(1.2 + ratio_max_scale * prog + rng.exponential(0.3)),
                "ratio_min": float(0.8 - 0.3 * prog * rng.random()),
                "ratio_mean": 1.0 + float(rng.normal(0, 0.005)),
                "clip_fraction": float(np.clip(0.1 + 0.2 * prog + rng.normal(0, 0.03), 0, 1)),
                "kl_max": float(0.02 + 0.1 * prog * rng.random() + 1e-4),
                "kl_mean": float(0.005 + 0.005 * rng.random()),
                "trust_region_fraction": float(0.05 * rng.random()),
                "not_improved_fraction": float(0.08 * prog * rng.random()),
                "entropy": float(1.42 - 0.8 * prog + rng.normal(0, 0.01)),
                "explained_variance": float(min(0.95, prog)),
                "policy_loss": float(rng.normal(-0.01, 0.005)),
                "value_loss": float(abs(rng.normal(1.0, 0.3))),
                "episode_return_mean": math.nan if u == 1 else float(3000 * prog),
                "policy_version": u,
                "mask_fraction": float(0.1 * rng.random()),
                "policy_lag_max": 1,
                "policy_lag_mean": 0.5,
            }
            f.write(json.dumps(rec) + "\n")  # NaN is written as the JSON extension NaN
    with (d / "episodes.jsonl").open("w") as f:
        steps = 0
        while True:
            length = int(rng.integers(50, 1000))
            steps += length
            if steps > total_steps:
                break
            prog = steps / total_steps
            skill = 3000 if surrogate == "truly-ppo" else 2200
            ret = skill * prog**0.7 + rng.normal(0, 150)
            f.write(json.dumps({"env_steps": steps, "return": ret, "length": length}) + "\n")
    return d


@pytest.fixture
def four_runs(tmp_path: Path) -> list[Path]:
    runs = []
    for surrogate, scale in (("ppo", 4.0), ("truly-ppo", 0.5)):
        for seed in (0, 1):
            runs.append(write_run(tmp_path / "runs", surrogate, seed, ratio_max_scale=scale))
    return runs


def panel_cells(img: np.ndarray) -> list[np.ndarray]:
    h, w = img.shape[:2]
    return [
        img[r * h // 2 : (r + 1) * h // 2, c * w // 3 : (c + 1) * w // 3]
        for r in range(2)
        for c in range(3)
    ]


def test_plot_runs_draws_six_panels_of_fixed_size(four_runs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "figs" / "hopper.png"
    info = plot_runs(four_runs, out)

    assert out.is_file()
    assert info.out == out
    assert info.size_px == (1800, 1000)
    assert info.panel_titles == PANEL_TITLES
    assert len(info.panel_titles) == 6
    assert info.surrogates == ("ppo", "truly-ppo")
    assert info.env_ids == ("Hopper-v5",)
    assert info.runs_per_surrogate == {"ppo": 2, "truly-ppo": 2}

    img = mpimg.imread(out)
    assert img.shape[:2] == (1000, 1800)  # rows x cols
    rgb = img[..., :3]
    for i, cell in enumerate(panel_cells(rgb)):
        non_white = np.any(cell < 0.95, axis=-1).mean()
        colours = np.unique((cell * 255).astype(np.uint8).reshape(-1, 3), axis=0).shape[0]
        assert non_white > 0.03, (PANEL_TITLES[i], non_white)
        assert colours > 30, (PANEL_TITLES[i], colours)  # lines + bands + text, not blank
        # both surrogates' colours (tab10 blue and orange) appear in every panel
        blue = np.all(np.abs(cell - np.array([0.122, 0.467, 0.706])) < 0.06, axis=-1).sum()
        orange = np.all(np.abs(cell - np.array([1.0, 0.498, 0.055])) < 0.06, axis=-1).sum()
        assert blue > 50, (PANEL_TITLES[i], blue)
        assert orange > 50, (PANEL_TITLES[i], orange)


def test_png_size_is_deterministic(four_runs: list[Path], tmp_path: Path) -> None:
    a = plot_runs(four_runs[:1], tmp_path / "a.png")
    b = plot_runs(four_runs, tmp_path / "b.png")
    assert a.size_px == b.size_px == (1800, 1000)
    assert mpimg.imread(tmp_path / "a.png").shape == mpimg.imread(tmp_path / "b.png").shape
    assert a.surrogates == ("ppo",)


def test_missing_config_falls_back_to_the_dir_name(tmp_path: Path) -> None:
    d = write_run(tmp_path, "mystery", 3, config=False)
    run = load_run(d)
    assert run.surrogate == run.env_id == run.seed == d.name
    info = plot_runs([d], tmp_path / "x.png")
    assert info.surrogates == (d.name,)


def test_partial_config_keeps_what_is_there(tmp_path: Path) -> None:
    d = write_run(tmp_path, "ppo", 0, config=False)
    (d / "config.yaml").write_text("surrogate: ppo-rb\n")
    run = load_run(d)
    assert (run.surrogate, run.env_id, run.seed) == ("ppo-rb", d.name, d.name)


def test_a_dir_without_updates_is_a_clear_error(four_runs: list[Path], tmp_path: Path) -> None:
    empty = tmp_path / "not-a-run"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"not-a-run.*updates\.jsonl"):
        plot_runs([*four_runs, empty], tmp_path / "x.png")
    with pytest.raises(ValueError, match="not a directory"):
        plot_runs([tmp_path / "nope"], tmp_path / "x.png")
    with pytest.raises(ValueError, match="no run directories"):
        plot_runs([], tmp_path / "x.png")
    (empty / "updates.jsonl").write_text("")
    with pytest.raises(ValueError, match=r"not-a-run.*no update records"):
        plot_runs([empty], tmp_path / "x.png")


def test_a_run_being_written_and_without_episodes_still_plots(tmp_path: Path) -> None:
    d = write_run(tmp_path, "tr-ppo", 0, total_steps=20_000)
    with (d / "updates.jsonl").open("a") as f:
        f.write('{"update": 99, "env_st')  # truncated last line: the learner is mid-write
    (d / "episodes.jsonl").unlink()
    info = plot_runs([d], tmp_path / "partial.png")
    assert info.size_px == (1800, 1000)
    # a corrupt line in the middle is an error naming the file and the line
    lines = (d / "updates.jsonl").read_text().splitlines()
    lines.insert(2, "{garbage")
    (d / "updates.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"updates\.jsonl:3"):
        load_run(d)


def test_seed_band_is_mean_plus_minus_half_std(tmp_path: Path) -> None:
    """The aggregation the paper uses, checked numerically on two seeds with constant offsets."""
    from trulyppo_learner.plot import _aggregate

    x = np.linspace(0, 1000, 11)
    agg = _aggregate([(x, np.full(11, 100.0)), (x[2:], np.full(9, 300.0))])
    assert agg is not None
    grid, mean, std = agg
    assert grid[0] == pytest.approx(200.0)
    assert grid[-1] == pytest.approx(1000.0)
    np.testing.assert_allclose(mean, 200.0)
    np.testing.assert_allclose(std, 100.0)


def test_delta_comes_from_the_config_and_is_drawn(tmp_path: Path) -> None:
    d = write_run(tmp_path, "truly-ppo", 0, total_steps=20_000)
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    cfg["surrogate_params"] = {"delta": 0.03, "alpha": 5.0}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert load_run(d).delta == pytest.approx(0.03)
    p = write_run(tmp_path, "ppo", 0, total_steps=20_000)
    assert load_run(p).delta is None  # ppo has no delta: nothing drawn for it
    (p / "config.yaml").write_text("surrogate: ppo\nsurrogate_params: {delta: -1}\n")
    assert load_run(p).delta is None  # nonsense is ignored, not drawn
    info = plot_runs([d, p], tmp_path / "delta.png")
    assert info.surrogates == ("truly-ppo", "ppo")
