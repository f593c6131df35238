"""A run's records through the one logger interface (trulyppo_learner.runlog): TensorBoard event
files read back against updates.jsonl, the Prometheus series from the typed record, the one
JSONL reader's rule, and ``trulyppo eval --video`` MP4s decoded frame by frame.

One short real in-process run (InvertedPendulum-v5, 2 updates of 128 steps, an evaluation after
each) is shared by the module; its greedy episodes are short, so the videos take seconds. The
TensorBoard and MP4 packages are imported at module level: without them (the ``test`` extra)
these tests fail instead of skipping, as in CI.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, ClassVar

import imageio_ffmpeg
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from trulyppo.config import build_config
from trulyppo.errors import UserError
from trulyppo_app.cli import main as cli_main
from trulyppo_learner import run as run_module
from trulyppo_learner import runlog
from trulyppo_learner.evaluate import evaluate
from trulyppo_learner.jsonl import JsonlError, read_jsonl
from trulyppo_learner.metrics import KL_MAX, POLICY_VERSION, UPDATES_TOTAL, LearnerMetrics
from trulyppo_learner.records import UpdateRecord
from trulyppo_learner.run import InProcessRuntime, train
from trulyppo_learner.video import DEFAULT_SIZE

ENV = "InvertedPendulum-v5"
LABELS = {"run_id": "records", "surrogate": "truly-ppo", "env_id": ENV}


class Run:
    def __init__(self, run_dir: Path, tb_dir: Path, metrics: LearnerMetrics) -> None:
        self.run_dir, self.tb_dir, self.metrics = run_dir, tb_dir, metrics
        self.updates = read_jsonl(run_dir / "updates.jsonl").records
        self.episodes = read_jsonl(run_dir / "episodes.jsonl").records
        self.evals = read_jsonl(run_dir / "evals.jsonl").records


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    base = tmp_path_factory.mktemp("records")
    cfg = build_config(
        {
            "env_id": ENV,
            "surrogate": "truly-ppo",
            "runtime": "inprocess",
            "actors": 1,
            "steps_per_env": 128,
            "minibatches": 4,
            "epochs": 1,
            "total_steps": 256,
            "eval_every": 1,
        }
    )
    metrics = LearnerMetrics("records", cfg.surrogate, cfg.env_id)  # not served: read directly
    rt = InProcessRuntime(cfg, "records")
    tb = base / "tb"
    train(cfg, base / "run", "records", rt, progress=False, metrics=metrics, tensorboard=tb)
    return Run(base / "run", base / "tb", metrics)


def _scalar_fields(rec: dict[str, Any]) -> dict[str, float]:
    return {
        k: float(v)
        for k, v in rec.items()
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    }


# --- TensorBoard ------------------------------------------------------------------------------
def test_tensorboard_has_every_updates_field_at_env_steps(run: Run) -> None:
    acc = EventAccumulator(str(run.tb_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert len(run.updates) == 2
    for field in _scalar_fields(run.updates[0]):
        assert field in tags, field
        got = acc.Scalars(field)
        want = [(r["env_steps"], _scalar_fields(r)[field]) for r in run.updates]
        assert [e.step for e in got] == [s for s, _ in want], field
        # simple_value is a float32
        assert [e.value for e in got] == pytest.approx([v for _, v in want], rel=1e-6), field
    for key in ("kl_max", "ratio_max", "clip_fraction", "sps", "wall_time", "eval_return"):
        assert key in tags


def test_tensorboard_episode_returns_at_their_env_steps(run: Run) -> None:
    acc = EventAccumulator(str(run.tb_dir))
    acc.Reload()
    got = acc.Scalars("episode_return")
    assert run.episodes
    assert [(e.step, e.value) for e in got] == [
        (r["env_steps"], pytest.approx(r["return"], rel=1e-6)) for r in run.episodes
    ]
    assert [e.value for e in acc.Scalars("episode_length")] == [r["length"] for r in run.episodes]
    evals = acc.Scalars("eval_episode_return")
    assert [e.step for e in evals] == [r["env_steps"] for r in run.evals]


def test_tensorboard_without_the_package_is_one_user_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    def missing(name: str) -> Any:
        raise ImportError(f"No module named {name!r}")

    monkeypatch.setattr(runlog.importlib, "import_module", missing)
    with pytest.raises(UserError, match=r"trulyppo\[tensorboard\]"):
        runlog.TensorBoardLogger(tmp_path / "tb")
    assert not (tmp_path / "tb").exists()


# --- Prometheus and the typed record ------------------------------------------------------------
def test_prometheus_series_come_from_the_typed_record(run: Run) -> None:
    reg = run.metrics.registry
    last = run.updates[-1]
    assert reg.get_sample_value(KL_MAX, LABELS) == last["kl_max"]
    assert reg.get_sample_value(POLICY_VERSION, LABELS) == last["policy_version"]
    assert reg.get_sample_value(UPDATES_TOTAL, LABELS) == len(run.updates)


def test_updates_line_keys_are_the_learners_then_the_loops(run: Run) -> None:
    keys = list(run.updates[0])
    assert keys[:3] == ["update", "env_steps", "ratio_max"]
    assert keys[-7:] == [
        "eval_return",
        "eval_seconds",
        "wall_time",
        "sps",
        "collect_seconds",
        "actors_left_out",
        "actor_restarts",
    ]


def test_a_learner_field_the_record_does_not_know_fails_loudly() -> None:
    class Res:
        record: ClassVar[dict[str, float]] = {"update": 1, "brand_new": 2.0}

    with pytest.raises(ValueError, match="brand_new"):
        UpdateRecord.from_update(
            Res(),  # type: ignore[arg-type]
            eval_return=None,
            eval_seconds=0.0,
            wall_time=0.0,
            sps=0.0,
            collect_seconds=0.0,
            actors_left_out=0,
            actor_restarts=0,
            batch_env_steps=0,
        )


# --- the JSONL reader ---------------------------------------------------------------------------
def test_reader_ignores_and_counts_a_torn_last_line(tmp_path: Path) -> None:
    p = tmp_path / "updates.jsonl"
    p.write_text('{"update": 1}\n\n{"update": 2}\n{"upd')
    got = read_jsonl(p)
    assert got.records == [{"update": 1}, {"update": 2}]
    assert got.lines == ['{"update": 1}', '{"update": 2}']
    assert got.torn == 1
    p.write_text('{"update": 1}\n{"update": 2}\n')
    assert read_jsonl(p).torn == 0


@pytest.mark.parametrize("bad", ['{"upd', "[1, 2]"])
def test_reader_refuses_a_bad_line_before_the_last(tmp_path: Path, bad: str) -> None:
    p = tmp_path / "episodes.jsonl"
    p.write_text(f'{{"a": 1}}\n{bad}\n{{"a": 3}}\n')
    with pytest.raises(JsonlError, match=re.escape(f"{p}:2: ")):
        read_jsonl(p)


def test_reader_missing_file(tmp_path: Path) -> None:
    assert read_jsonl(tmp_path / "none.jsonl", missing_ok=True).records == []
    with pytest.raises(FileNotFoundError):
        read_jsonl(tmp_path / "none.jsonl")


def test_resume_cuts_the_logs_back_and_drops_a_torn_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ups = [json.dumps({"update": u, "env_steps": 10 * u}) for u in (1, 2, 3)]
    (tmp_path / "updates.jsonl").write_text("\n".join(ups) + '\n{"update": 4, "env_')
    eps = [json.dumps({"env_steps": s, "return": 1.5, "length": 5}) for s in (5, 20, 25)]
    (tmp_path / "episodes.jsonl").write_text("\n".join(eps) + "\n")
    with caplog.at_level("WARNING", logger="trulyppo.learner"):
        run_module._truncate_logs(tmp_path, 2, 20)  # the checkpoint: update 2, 20 env steps
    assert (tmp_path / "updates.jsonl").read_text() == ups[0] + "\n" + ups[1] + "\n"
    assert (tmp_path / "episodes.jsonl").read_text() == eps[0] + "\n" + eps[1] + "\n"
    assert "torn last line" in caplog.text


def test_resume_refuses_a_corrupt_line_before_the_last(tmp_path: Path) -> None:
    (tmp_path / "updates.jsonl").write_text('{"update": 1}\n{"upd\n{"update": 3}\n')
    with pytest.raises(JsonlError, match=r"updates\.jsonl:2: "):
        run_module._truncate_logs(tmp_path, 3, 30)


# --- video --------------------------------------------------------------------------------------
@pytest.fixture(autouse=True)
def _gl_env_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    """Rendering selects MUJOCO_GL/PYOPENGL_PLATFORM in os.environ; undone after each test, so
    the CLI subprocesses of later tests do not inherit EGL (and PyOpenGL's log line)."""
    for var in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        monkeypatch.delenv(var, raising=False)


def _decode(path: Path) -> tuple[dict[str, Any], list[np.ndarray]]:
    frames = imageio_ffmpeg.read_frames(str(path))
    meta = next(frames)
    w, h = meta["size"]
    return meta, [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in frames]


def test_eval_video_records_each_episode_as_an_mp4(run: Run, tmp_path: Path) -> None:
    plain = evaluate(run.run_dir, 2, 10_000)
    res = evaluate(run.run_dir, 2, 10_000, video_dir=tmp_path / "video")
    assert res.returns == plain.returns  # rendering does not touch the simulation
    assert len(res.videos) == 2
    for path, length in zip(res.videos, res.lengths, strict=True):
        assert path.is_file()
        assert path.suffix == ".mp4"
        meta, frames = _decode(path)
        assert meta["codec"] == "h264"
        assert tuple(meta["size"]) == DEFAULT_SIZE
        assert len(frames) == length + 1  # the reset's frame, then one per step
        assert frames[0].std() > 10  # a rendered scene, not a blank buffer
        assert not np.array_equal(frames[0], frames[-1])  # the pendulum moved


def test_cli_eval_video(run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli-video"
    args = ["eval", "--run-dir", str(run.run_dir), "--episodes", "1", "--video", str(out)]
    assert cli_main(args) == 0
    printed = capsys.readouterr().out
    videos = sorted(out.glob("*.mp4"))
    assert len(videos) == 1
    assert f"video: {videos[0]}" in printed
    assert json.loads((run.run_dir / "run.json").read_text())["run_id"] == "records"


def test_cli_train_tensorboard(tmp_path: Path) -> None:
    tb = tmp_path / "tb"
    args = [
        "train", "--runtime", "inprocess", "--no-progress", "--metrics-port", "0",
        "--env", ENV, "--actors", "1", "--steps-per-env", "128", "--minibatches", "4",
        "--epochs", "1", "--total-steps", "128", "--run-dir", str(tmp_path / "run"),
        "--tensorboard", str(tb),
    ]  # fmt: skip
    assert cli_main(args) == 0
    acc = EventAccumulator(str(tb))
    acc.Reload()
    (line,) = read_jsonl(tmp_path / "run" / "updates.jsonl").records
    assert [(e.step, e.value) for e in acc.Scalars("kl_max")] == [
        (128, pytest.approx(line["kl_max"], rel=1e-6))
    ]
