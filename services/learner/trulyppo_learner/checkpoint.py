"""Checkpoints: atomic, checksummed, loadable without unpickling arbitrary objects.

A checkpoint file is ``torch.save({"sha256": hex, "payload": uint8 tensor})`` where the payload
is itself a ``torch.save`` of plain tensors, numbers, strings, lists and dicts. Loading uses
``torch.load(weights_only=True)`` on both layers, so a hostile file cannot run code, and the
checksum catches truncation or corruption, in which case the previous checkpoint is used.
Writes go to a temp file, are fsync'ed, then renamed into place; the last K are kept.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trulyppo.errors import UserError

log = logging.getLogger(__name__)

CKPT_DIR = "checkpoints"
_NAME = re.compile(r"^ckpt-(\d{8})\.pt$")


class CheckpointError(UserError, RuntimeError):
    """No usable checkpoint (missing, corrupt, or of another format)."""


def _to_torch(obj: Any) -> Any:
    """numpy arrays -> tensors, recursively, so the payload holds only weights_only-safe types."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.array(obj, order="C", copy=True))  # keeps 0-d arrays 0-d
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {str(k): _to_torch(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_torch(v) for v in obj]
    return obj


def _to_numpy(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.numpy()
    if isinstance(obj, dict):
        return {k: _to_numpy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_numpy(v) for v in obj]
    return obj


def dumps(payload: Mapping[str, Any]) -> bytes:
    inner = io.BytesIO()
    torch.save(_to_torch(payload), inner)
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


def loads(blob: bytes) -> dict[str, Any]:
    """Verify and decode a checkpoint; raises CheckpointError on any defect."""
    try:
        outer = torch.load(io.BytesIO(blob), weights_only=True)
        data = outer["payload"].numpy().tobytes()
        digest = outer["sha256"]
    except Exception as e:  # a truncated zip, foreign file, missing key...
        raise CheckpointError(f"unreadable checkpoint ({type(e).__name__}: {e})") from None
    if hashlib.sha256(data).hexdigest() != digest:
        raise CheckpointError("checkpoint checksum mismatch (corrupt file)")
    try:
        payload = torch.load(io.BytesIO(data), weights_only=True)
    except Exception as e:
        raise CheckpointError(f"unreadable checkpoint payload ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict):
        raise CheckpointError("checkpoint payload is not a mapping")
    return dict(_to_numpy(payload))


def write_atomic(path: Path, data: bytes) -> None:
    """temp file in the same directory, fsync, rename, fsync the directory."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def list_checkpoints(run_dir: Path) -> list[Path]:
    """Checkpoint files of a run, oldest first."""
    d = Path(run_dir) / CKPT_DIR
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _NAME.match(p.name))


def save(run_dir: Path, update: int, payload: Mapping[str, Any], keep: int) -> Path:
    path = Path(run_dir) / CKPT_DIR / f"ckpt-{update:08d}.pt"
    write_atomic(path, dumps(payload))
    for old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_latest(run_dir: Path, run_uuid: str | None = None) -> tuple[Path, dict[str, Any]]:
    """The newest checkpoint that verifies; older ones are tried, with a warning, on corruption.

    With ``run_uuid`` (the run directory's own, from its ``run.json``) a checkpoint of another
    run (a different ``run_uuid`` inside) is skipped with a warning, never resumed from.
    """
    cands = list_checkpoints(run_dir)
    if not cands:
        raise CheckpointError(f"no checkpoint in {Path(run_dir) / CKPT_DIR}")
    foreign = 0
    for path in reversed(cands):
        try:
            st = loads(path.read_bytes())
        except CheckpointError as e:
            log.warning("checkpoint %s is unusable (%s); trying the previous one", path.name, e)
            continue
        other = st.get("run_uuid")
        if run_uuid is not None and other is not None and str(other) != run_uuid:
            foreign += 1
            log.warning(
                "checkpoint %s belongs to another run (run uuid %s, this run %s); skipped",
                path.name,
                other,
                run_uuid,
            )
            continue
        return path, st
    if foreign:
        raise CheckpointError(
            f"no checkpoint of this run in {Path(run_dir) / CKPT_DIR} ({foreign} of another run)"
        )
    raise CheckpointError(f"every checkpoint in {Path(run_dir) / CKPT_DIR} is corrupt")
