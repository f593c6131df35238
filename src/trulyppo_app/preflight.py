"""``trulyppo preflight``: refuse to start a deployment whose secrets are placeholders or short.

The compose stack and the KubeRay manifests run it before anything else starts. Each named
environment variable must be set to at least :data:`MIN_SECRET_BYTES` bytes that are not a
placeholder (``change-me``, ``changeme``, ``example``, ``secret``, ``password`` anywhere, any
case) and not one character repeated.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

#: the secrets of docker-compose.yml / .env.example and of the KubeRay manifests
DEFAULT_SECRETS: tuple[str, ...] = (
    "RAY_AUTH_TOKEN",
    "TRULYPPO_ZENOH_PASSWORD",
    "TRULYPPO_ZENOH_ACTOR_PASSWORD",
    "GRAFANA_ADMIN_PASSWORD",
)
MIN_SECRET_BYTES = 32
PLACEHOLDERS = ("change-me", "changeme", "change_me", "example", "secret", "password")


def problems(names: Sequence[str], env: Mapping[str, str] | None = None) -> list[str]:
    """One line per secret that is missing, too short or a placeholder (empty: all fine)."""
    env = os.environ if env is None else env
    out = []
    for name in names:
        value = env.get(name)
        if not value:
            out.append(f"{name} is not set")
            continue
        low = value.lower()
        hit = next((p for p in PLACEHOLDERS if p in low), None)
        if hit is not None:
            out.append(f"{name} is a placeholder (contains {hit!r}); generate a real secret")
        elif len(value.encode()) < MIN_SECRET_BYTES:
            out.append(
                f"{name} is {len(value.encode())} bytes; use at least {MIN_SECRET_BYTES} "
                "(e.g. python3 -c 'import secrets; print(secrets.token_hex(32))')"
            )
        elif len(set(value)) == 1:
            out.append(f"{name} is one character repeated")
    return out
