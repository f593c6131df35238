"""trulyppo's composition root: the ``trulyppo`` command (``trulyppo_app.cli``) and the Python
API (``trulyppo_app.api``: ``train``, ``resume``, ``load``, ``config``, ``Run``, ``Policy``), the
only package that knows both services.

The API's names are loaded on first use: ``trulyppo actor`` and ``trulyppo preflight`` start
without importing the learner (torch, matplotlib).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from trulyppo_app.api import (
        Policy,
        Run,
        RunSummary,
        RuntimeOptions,
        TrainConfig,
        config,
        load,
        resume,
        train,
    )

__all__ = [
    "Policy",
    "Run",
    "RunSummary",
    "RuntimeOptions",
    "TrainConfig",
    "config",
    "load",
    "resume",
    "train",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from trulyppo_app import api

        return getattr(api, name)
    raise AttributeError(f"module 'trulyppo_app' has no attribute {name!r}")
