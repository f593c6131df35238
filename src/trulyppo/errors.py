"""Errors a user or the environment causes (flags, config, env ids, files, an unreachable
learner): the CLI reports them in one line."""

from __future__ import annotations

from trulyppo.checkpoint import CheckpointError
from trulyppo.config import ConfigError
from trulyppo.envs import EnvError
from trulyppo.transport import TransportError

#: exceptions the CLI turns into ``trulyppo: error: <message>`` and a non-zero exit
USER_ERRORS: tuple[type[BaseException], ...] = (
    ConfigError,
    EnvError,
    CheckpointError,
    TransportError,
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    ValueError,
)
