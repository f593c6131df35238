"""The base of every error a user or their environment causes (flags, config, env ids, files,
an unreachable learner): the ``trulyppo`` command reports these in one line.

It imports nothing, so any layer can raise a user error without loading another (``trulyppo
plot`` and ``trulyppo eval`` never load Zenoh). An exception that is not a ``UserError`` is a bug
or a failure of the machine and is reported with its type (and its traceback at DEBUG).
"""

from __future__ import annotations


class UserError(Exception):
    """Something the user can fix: the message says what and how."""


class ConfigError(UserError, ValueError):
    """A setting (flag, environment variable, YAML key, Zenoh or runtime option) is invalid."""


class InputError(UserError, ValueError):
    """A file or directory handed to a command is not what it must be (a run directory, a log)."""
