"""``free_port``: in the library so that the learner, the tests and the benchmarks share one."""

from __future__ import annotations

import socket


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port the kernel considers free on ``host`` right now (random, so parallel runs
    rarely collide; whoever binds it next may still race us, which tests accept)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
