"""The transport's defaults, importable without Zenoh (the CLI's parser and the settings
classes build their flags from them; ``trulyppo.transport`` re-exports them)."""

from __future__ import annotations

from typing import Final

#: Zenoh port the learner listens on, and the router's, by default
DEFAULT_PORT: Final = 7447
#: where the learner listens by default (loopback only)
DEFAULT_ENDPOINT: Final = f"tcp/127.0.0.1:{DEFAULT_PORT}"
#: largest Zenoh message accepted (and sent), 16 MiB
DEFAULT_MAX_MESSAGE_BYTES: Final = 16 << 20
