"""The run key: the secret that authenticates a run's weights broadcasts (``wire.weights_mac``).

The learner generates one per run (or reads ``--run-key-file``), keeps it in ``RUN_DIR/run.key``
(mode 0600, so a resumed learner keeps the same key and standalone actors keep working), hands
it to its Ray actors in their start settings, and a standalone actor reads it from
``--run-key-file``. Whoever holds the key can publish weights every actor installs: give it only
to machines you would let run your policy.

Chunks and heartbeats are signed with the sending actor's own key: each Ray actor slot gets a
random one from the learner (through Ray, never on the bus), a standalone actor uses
:func:`external_actor_key`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from trulyppo.errors import UserError
from trulyppo.wire import MIN_KEY_BYTES, check_run_key

#: the run directory's copy of the key
KEY_FILE = "run.key"


class RunKeyError(UserError, ValueError):
    """A key file is missing, unreadable or too short; the message says which."""


def new_key() -> bytes:
    """32 random bytes from the OS."""
    return secrets.token_bytes(MIN_KEY_BYTES)


def external_actor_key(run_key: bytes, actor_id: str) -> bytes:
    """The key a standalone actor signs its chunks and heartbeats with: derived from the run key
    and its own actor id, so the learner can check it without a per-actor secret. Anyone with
    the run key can derive it, which is why external actors get their own admission limits and
    can never speak for a Ray actor slot (those have random keys of their own)."""
    msg = b"external-actor:" + actor_id.encode()
    return hmac.new(check_run_key(run_key), msg, hashlib.sha256).digest()


def to_hex(key: bytes) -> str:
    return check_run_key(key).hex()


def from_hex(text: str) -> bytes:
    try:
        return check_run_key(bytes.fromhex(text.strip()))
    except ValueError:
        raise RunKeyError(
            f"a run key is at least {MIN_KEY_BYTES} bytes written as hex "
            f"({2 * MIN_KEY_BYTES}+ hex digits)"
        ) from None


def read_key_file(path: Path) -> bytes:
    """The key in ``path`` (hex text); one-line errors."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise RunKeyError(f"cannot read the run key file {p}: {e.strerror}") from None
    try:
        return from_hex(text)
    except RunKeyError as e:
        raise RunKeyError(f"{p}: {e}") from None


def write_key_file(path: Path, key: bytes) -> None:
    """Write ``key`` as hex, readable by the owner only (created 0600, never group/other)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    try:
        os.write(fd, (to_hex(key) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, p)
