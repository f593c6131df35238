"""Errors a user can cause (bad flags, config, env ids, files): reported in one line by the CLI."""

from __future__ import annotations

from trulyppo.checkpoint import CheckpointError
from trulyppo.config import ConfigError
from trulyppo.envs import EnvError

#: exceptions the CLI turns into ``trulyppo: error: <message>`` and a non-zero exit
USER_ERRORS: tuple[type[BaseException], ...] = (
    ConfigError,
    EnvError,
    CheckpointError,
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    ValueError,
)
