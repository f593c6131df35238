"""trulyppo_learner.checkpoint (atomic, checksummed, no arbitrary unpickling), Learner state."""

from __future__ import annotations

import builtins
import copy
import hashlib
import io
import logging
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from trulyppo_learner import checkpoint as ck
from trulyppo_learner.checkpoint import CheckpointError

LOGGER = "trulyppo_learner.checkpoint"


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: intra-op threads only add contention (10x slower on a busy 2-core box)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _payload() -> dict[str, Any]:
    return {
        "format": "trulyppo-checkpoint/1",
        "weights": {
            "pi.0.weight": np.arange(6, dtype=np.float32).reshape(2, 3),
            "log_std": np.array([-1.34, 0.5], np.float64),
        },
        "counts": np.array([1, 2, 3], np.int64),
        "mask": np.array([True, False]),
        "npfloat": np.float32(0.25),
        "nested": {"a": {"b": [1, 2.5, "x", np.array([4.0])]}},
        "tuple": (1, 2),
        "rng": {"state": str(2**127 + 12345), "inc": str(2**100 + 1)},
        "updates": 12,
        "ratio": 1.5,
        "none": None,
        "flag": True,
        3: "int key",
    }


def _check_payload(got: dict[str, Any]) -> None:
    w = got["weights"]
    assert isinstance(w["pi.0.weight"], np.ndarray)
    assert w["pi.0.weight"].dtype == np.float32
    np.testing.assert_array_equal(w["pi.0.weight"], np.arange(6).reshape(2, 3))
    assert w["log_std"].dtype == np.float64
    np.testing.assert_array_equal(w["log_std"], [-1.34, 0.5])
    assert got["counts"].dtype == np.int64
    np.testing.assert_array_equal(got["counts"], [1, 2, 3])
    np.testing.assert_array_equal(got["mask"], [True, False])
    assert got["npfloat"] == 0.25
    inner = got["nested"]["a"]["b"]
    assert inner[:3] == [1, 2.5, "x"]
    np.testing.assert_array_equal(inner[3], [4.0])
    assert got["tuple"] == [1, 2]
    assert int(got["rng"]["state"]) == 2**127 + 12345
    assert int(got["rng"]["inc"]) == 2**100 + 1
    assert got["updates"] == 12
    assert got["ratio"] == 1.5
    assert got["none"] is None
    assert got["flag"] is True
    assert got["3"] == "int key"  # keys become strings


def test_dumps_loads_round_trip() -> None:
    _check_payload(ck.loads(ck.dumps(_payload())))


def test_zero_d_arrays_keep_their_shape() -> None:
    got = ck.loads(ck.dumps({"step": np.array(16), "count": np.array(7.5, np.float64)}))
    assert got["step"].shape == ()
    assert got["count"].shape == ()
    assert int(got["step"]) == 16
    assert float(got["count"]) == 7.5


def test_save_load_latest_round_trip_and_newest_wins(tmp_path: Path) -> None:
    p1 = ck.save(tmp_path, 1, {"u": 1}, keep=5)
    p2 = ck.save(tmp_path, 2, _payload(), keep=5)
    assert p1.name == "ckpt-00000001.pt"
    assert p2 == tmp_path / "checkpoints" / "ckpt-00000002.pt"
    path, got = ck.load_latest(tmp_path)
    assert path == p2
    _check_payload(got)
    assert ck.list_checkpoints(tmp_path) == [p1, p2]


def test_update_numbers_sort_numerically(tmp_path: Path) -> None:
    for u in (9, 10, 100, 2):
        ck.save(tmp_path, u, {"u": u}, keep=10)
    assert ck.load_latest(tmp_path)[1]["u"] == 100


def test_keep_last_k(tmp_path: Path) -> None:
    for u in range(1, 7):
        ck.save(tmp_path, u, {"u": u}, keep=3)
    names = [p.name for p in ck.list_checkpoints(tmp_path)]
    assert names == ["ckpt-00000004.pt", "ckpt-00000005.pt", "ckpt-00000006.pt"]
    ck.save(tmp_path, 7, {"u": 7}, keep=1)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["ckpt-00000007.pt"]


def test_write_atomic_leaves_no_temp_files(tmp_path: Path) -> None:
    for u in range(3):
        ck.save(tmp_path, u, _payload(), keep=2)
    d = tmp_path / "checkpoints"
    assert sorted(p.name for p in d.iterdir()) == ["ckpt-00000001.pt", "ckpt-00000002.pt"]
    target = tmp_path / "deep" / "dir" / "file.bin"
    ck.write_atomic(target, b"hello")
    ck.write_atomic(target, b"world")  # overwrite
    assert target.read_bytes() == b"world"
    assert [p.name for p in target.parent.iterdir()] == ["file.bin"]


def test_write_atomic_failure_keeps_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "f.bin"
    ck.write_atomic(target, b"old")

    def boom(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ck.os, "fsync", boom)
    with pytest.raises(OSError, match="No space"):
        ck.write_atomic(target, b"new")
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def _flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    for i in range(mid, mid + 16):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "garbage"])
def test_corrupt_latest_falls_back_with_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: str
) -> None:
    ck.save(tmp_path, 1, {"u": 1, "w": np.ones(1000)}, keep=5)
    p2 = ck.save(tmp_path, 2, {"u": 2, "w": np.ones(1000)}, keep=5)
    if damage == "flip":
        _flip_bytes(p2)
    elif damage == "truncate":
        p2.write_bytes(p2.read_bytes()[: p2.stat().st_size // 2])
    elif damage == "empty":
        p2.write_bytes(b"")
    else:
        p2.write_bytes(os.urandom(5000))
    with pytest.raises(CheckpointError):
        ck.loads(p2.read_bytes())
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        path, got = ck.load_latest(tmp_path)
    assert path.name == "ckpt-00000001.pt"
    assert got["u"] == 1
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "ckpt-00000002.pt" in warnings[0].getMessage()


def test_checksum_mismatch_detected_inside_a_valid_zip() -> None:
    # a flipped payload byte with the outer container intact: only the sha256 can tell
    inner = io.BytesIO()
    torch.save({"u": torch.ones(3)}, inner)
    data = bytearray(inner.getvalue())
    outer = io.BytesIO()
    digest = hashlib.sha256(bytes(data)).hexdigest()
    data[-30] ^= 0x01
    torch.save({"sha256": digest, "payload": torch.frombuffer(data, dtype=torch.uint8)}, outer)
    with pytest.raises(CheckpointError, match="checksum"):
        ck.loads(outer.getvalue())


def test_all_corrupt_and_missing_raise(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(CheckpointError, match="no checkpoint"):
        ck.load_latest(tmp_path)
    for u in (1, 2, 3):
        _flip_bytes(ck.save(tmp_path, u, {"u": u, "w": np.ones(500)}, keep=5))
    with (
        caplog.at_level(logging.WARNING, logger=LOGGER),
        pytest.raises(CheckpointError, match="corrupt"),
    ):
        ck.load_latest(tmp_path)
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 3


def test_foreign_files_are_ignored(tmp_path: Path) -> None:
    ck.save(tmp_path, 1, {"u": 1}, keep=5)
    d = tmp_path / "checkpoints"
    (d / "ckpt-99999999.pt.tmp-1").write_bytes(b"junk")
    (d / "notes.txt").write_text("x")
    (d / "ckpt-2.pt").write_bytes(b"junk")
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["ckpt-00000001.pt"]
    assert ck.load_latest(tmp_path)[1]["u"] == 1


def test_payload_must_be_a_mapping() -> None:
    inner = io.BytesIO()
    torch.save([1, 2, 3], inner)
    data = inner.getvalue()
    outer = io.BytesIO()
    torch.save(
        {
            "sha256": hashlib.sha256(data).hexdigest(),
            "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8),
        },
        outer,
    )
    with pytest.raises(CheckpointError, match="not a mapping"):
        ck.loads(outer.getvalue())
    with pytest.raises(CheckpointError, match="unreadable"):
        ck.loads(b"")


class _Evil:
    """Unpickling this creates the marker file (a stand-in for os.system)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (builtins.open, (self.marker, "w"))


def _evil_inner_with_valid_checksum(marker: Path) -> bytes:
    inner = io.BytesIO()
    torch.save({"weights": _Evil(marker)}, inner)
    data = inner.getvalue()
    outer = io.BytesIO()
    torch.save(
        {
            "sha256": hashlib.sha256(data).hexdigest(),
            "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8),
        },
        outer,
    )
    return outer.getvalue()


@pytest.mark.parametrize("layer", ["raw-pickle", "torch-outer", "torch-inner"])
def test_malicious_pickle_is_refused(tmp_path: Path, layer: str) -> None:
    marker = tmp_path / "pwned"
    if layer == "raw-pickle":
        blob = pickle.dumps(_Evil(marker), protocol=2)
    elif layer == "torch-outer":
        buf = io.BytesIO()
        torch.save({"sha256": "0", "payload": _Evil(marker)}, buf)
        blob = buf.getvalue()
    else:
        blob = _evil_inner_with_valid_checksum(marker)
    # the sanity check of the test itself: plain pickle WOULD run it
    if layer == "raw-pickle":
        probe = tmp_path / "probe"
        pickle.loads(pickle.dumps(_Evil(probe))).close()
        assert probe.exists()
    with pytest.raises(CheckpointError):
        ck.loads(blob)
    assert not marker.exists()
    # and load_latest skips such a file for the previous good one
    ck.save(tmp_path, 1, {"u": 1}, keep=5)
    (tmp_path / "checkpoints" / "ckpt-00000002.pt").write_bytes(blob)
    assert ck.load_latest(tmp_path)[1]["u"] == 1
    assert not marker.exists()


# --- the learner's state through a checkpoint ---------------------------------------------------
def _learner_cfg(**kw: Any):  # type: ignore[no-untyped-def]
    from trulyppo.config import TrainConfig

    base: dict[str, Any] = dict(
        env_id="Pendulum-v1",
        runtime="inprocess",
        actors=2,
        envs_per_actor=1,
        steps_per_env=64,
        minibatches=4,
        epochs=2,
        total_steps=64 * 2 * 10,
        seed=3,
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize(
    "kw",
    [
        {"surrogate": "truly-ppo", "engine": "fast"},
        {"surrogate": "ppo-penalty", "engine": "autograd", "dtype": "float64"},
        {"surrogate": "ppo", "engine": "fast", "anneal_clip": True, "anneal_lr": True},
    ],
    ids=["truly-fast", "penalty-autograd", "ppo-annealed"],
)
def test_learner_state_round_trip_next_update_identical(kw: dict[str, Any]) -> None:
    _learner_round_trip(kw, through_checkpoint=False)


def test_learner_state_round_trip_through_checkpoint_encoding() -> None:
    _learner_round_trip({"surrogate": "truly-ppo", "engine": "fast"}, through_checkpoint=True)


def _learner_round_trip(kw: dict[str, Any], through_checkpoint: bool) -> None:
    from trulyppo_learner.core import Learner
    from trulyppo_learner.run import InProcessRuntime

    cfg = _learner_cfg(**kw)
    a = Learner(cfg, "run-a")
    rt = InProcessRuntime(cfg, "run-a")
    try:
        rt.start(a.weights_message())
        a.train_on(rt.collect(a.version))
        rt.publish(a.weights_message())
        a.train_on(rt.collect(a.version))
        rt.publish(a.weights_message())
        st = ck.loads(ck.dumps(a.state())) if through_checkpoint else copy.deepcopy(a.state())
        b = Learner(cfg, "run-b")
        assert not np.array_equal(b.model.flat_numpy(), a.model.flat_numpy())
        b.load_state(st)
        np.testing.assert_array_equal(b.model.flat_numpy(), a.model.flat_numpy())
        chunks = rt.collect(a.version)
    finally:
        rt.close()
    res_a, res_b = a.train_on(chunks), b.train_on(chunks)
    sa, ra, sb, rb = res_a.stats, res_a.record, res_b.stats, res_b.record
    assert res_a.episodes == res_b.episodes
    np.testing.assert_array_equal(b.model.flat_numpy(), a.model.flat_numpy())
    oa, ob = a.updater.optimizer_state(), b.updater.optimizer_state()
    np.testing.assert_array_equal(oa["m"], ob["m"])
    np.testing.assert_array_equal(oa["v"], ob["v"])
    assert int(oa["step"]) == int(ob["step"]) == 3 * cfg.epochs * cfg.minibatches
    assert sa.record() == sb.record()
    for k in ("update", "env_steps", "policy_version", "episodes"):
        assert ra[k] == rb[k]
    assert a.surrogate.state() == b.surrogate.state()
    np.testing.assert_array_equal(a.obs_rms.mean, b.obs_rms.mean)
    np.testing.assert_array_equal(a.obs_rms.var, b.obs_rms.var)
    assert a.reward_scaler.returns == b.reward_scaler.returns
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert sorted(a.norm_history) == sorted(b.norm_history)
    if cfg.surrogate == "ppo-penalty":
        assert rb["beta"] == ra["beta"]
    # the test can fail: restoring everything but the optimiser state diverges on the same chunks
    c = Learner(cfg, "run-c")
    c.load_state({**st, "optimizer": Learner(cfg, "fresh").updater.optimizer_state()})
    c.train_on(chunks)
    assert not np.allclose(c.model.flat_numpy(), a.model.flat_numpy(), rtol=0, atol=1e-7)
