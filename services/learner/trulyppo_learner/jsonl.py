"""The one reader of a run's JSONL logs (updates.jsonl, episodes.jsonl, evals.jsonl).

The rule, the same for resume, plots, ``trulyppo compare``, the API and the benchmarks:

- blank lines are skipped;
- the final non-blank line, if it is not a JSON object, is the torn write of a writer that was
  killed (or is still writing): it is ignored and counted in :attr:`JsonlRecords.torn`;
- any other line that is not a JSON object is corruption, never guessed around:
  :class:`JsonlError` names ``file:line``.

Imports only the standard library and ``trulyppo.errors``, so readers of plots load nothing else.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trulyppo.errors import InputError


class JsonlError(InputError):
    """A line before the last one of a JSONL log is not a JSON object."""


@dataclass(frozen=True)
class JsonlRecords:
    """The records of one file, with their line texts (a rewrite keeps them byte for byte)."""

    records: list[dict[str, Any]] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    #: 1 when a torn final line was ignored, else 0
    torn: int = 0


def _parse(path: Path, lineno: int, line: str) -> dict[str, Any]:
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as e:
        raise JsonlError(f"{path}:{lineno}: not valid JSON: {e}") from None
    if not isinstance(obj, dict):
        raise JsonlError(f"{path}:{lineno}: expected a JSON object, got {type(obj).__name__}")
    return obj


def read_jsonl(path: Path, *, missing_ok: bool = False) -> JsonlRecords:
    """Every record of ``path`` under the module's rule; a missing file is ``FileNotFoundError``
    unless ``missing_ok`` (then no records)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        if missing_ok:
            return JsonlRecords()
        raise
    numbered = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    out = JsonlRecords()
    for k, (lineno, line) in enumerate(numbered):
        try:
            rec = _parse(path, lineno, line)
        except JsonlError:
            if k == len(numbered) - 1:
                return JsonlRecords(out.records, out.lines, torn=1)
            raise
        out.records.append(rec)
        out.lines.append(line)
    return out


def read_records(path: Path, *, missing_ok: bool = False) -> list[dict[str, Any]]:
    """The records of :func:`read_jsonl`, for readers that do not care about a torn line."""
    return read_jsonl(path, missing_ok=missing_ok).records
