"""Zenoh session settings: endpoints, modes, credentials, TLS, and the ``zenoh.Config`` they
make (split from ``trulyppo.transport``, which re-exports every public name; see its docstring
for the deployment layouts)."""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Literal

import zenoh

from trulyppo.errors import ConfigError
from trulyppo.transport_defaults import DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_PORT

Mode = Literal["peer", "client", "router"]
_MODES: tuple[str, ...] = ("peer", "client", "router")

_ENDPOINT_RE = re.compile(
    r"(?P<proto>tcp|tls|udp|quic|ws)/"
    r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})"
    r"(?P<meta>[?#].*)?"
)
_UNIX_RE = re.compile(r"unixsock-stream/.+")


def _check_endpoint(endpoint: str, *, listening: bool) -> None:
    if not isinstance(endpoint, str):
        raise ConfigError(f"endpoint must be a string, got {endpoint!r}")
    if _UNIX_RE.fullmatch(endpoint):
        return
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ConfigError(
            f"invalid Zenoh endpoint {endpoint!r}: expected <proto>/<host>:<port> with proto "
            "one of tcp, tls, udp, quic, ws (e.g. tcp/127.0.0.1:7447)"
        )
    port = int(m.group("port"))
    if port > 65535 or (port == 0 and not listening):
        raise ConfigError(f"invalid port in Zenoh endpoint {endpoint!r}")


def _check_file(what: str, path: str | None) -> None:
    if path is not None and not Path(path).is_file():
        raise ConfigError(f"{what} {path!r} does not exist or is not a file")


@dataclass(frozen=True)
class ZenohSettings:
    """How to open a Zenoh session; :meth:`to_config` turns it into a ``zenoh.Config``.

    ``mode`` None means "peer", or whatever ``config_file`` says when one is given. With a
    ``config_file``, only the fields set here explicitly are applied on top of it.
    """

    mode: Mode | None = None
    #: endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)``
    listen: tuple[str, ...] = ()
    #: endpoints (router or learner) to connect to
    connect: tuple[str, ...] = ()
    #: a full Zenoh JSON5 configuration file to start from
    config_file: str | None = None
    #: Zenoh ``transport/auth/usrpwd`` credentials this node presents
    username: str | None = None
    password: str | None = None
    #: listening side of usrpwd auth: file of ``user:password`` lines it accepts
    auth_dictionary_file: str | None = None
    #: TLS (``tls/`` endpoints): CA that signed the other side's certificate
    tls_root_ca: str | None = None
    #: this node's certificate / private key (used when listening, and when connecting if mTLS)
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_enable_mtls: bool = False
    #: refuse a server certificate whose name does not match the endpoint's host
    tls_verify_name: bool = True
    #: largest message accepted (``transport/link/rx/max_message_size``) and sent by publishers
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    #: client mode: how long open may try to reach the router before failing
    connect_timeout_s: float = 10.0
    #: reconnect backoff: first retry after this, doubling up to ``retry_max_s``
    retry_initial_s: float = 0.25
    retry_max_s: float = 2.0
    #: Zenoh shared-memory transport (off: see the module docstring)
    shared_memory: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "listen", _as_tuple("listen", self.listen))
        object.__setattr__(self, "connect", _as_tuple("connect", self.connect))
        if self.mode is not None and self.mode not in _MODES:
            raise ConfigError(f"mode must be one of {', '.join(_MODES)}, got {self.mode!r}")
        for ep in self.listen:
            _check_endpoint(ep, listening=True)
        for ep in self.connect:
            _check_endpoint(ep, listening=False)
        if self.config_file is None:
            if self.mode == "client" and not self.connect:
                raise ConfigError("client mode needs at least one connect endpoint")
            if self.mode == "client" and self.listen:
                raise ConfigError("client mode cannot listen; use peer mode to listen")
        _check_file("config_file", self.config_file)
        if (self.username is None) != (self.password is None):
            raise ConfigError("username and password must be given together")
        if self.username is not None and (not self.username or ":" in self.username):
            raise ConfigError("username must be non-empty and must not contain ':'")
        _check_file("auth_dictionary_file", self.auth_dictionary_file)
        _check_file("tls_root_ca", self.tls_root_ca)
        _check_file("tls_cert", self.tls_cert)
        _check_file("tls_key", self.tls_key)
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("tls_cert and tls_key must be given together")
        if self.config_file is None:
            if any(ep.startswith("tls/") for ep in self.listen) and self.tls_cert is None:
                raise ConfigError("listening on a tls/ endpoint needs tls_cert and tls_key")
            if self.tls_enable_mtls and (self.tls_cert is None or self.tls_root_ca is None):
                raise ConfigError("mTLS needs tls_cert, tls_key and tls_root_ca")
        if not isinstance(self.max_message_bytes, int) or self.max_message_bytes < 1024:
            raise ConfigError(f"max_message_bytes must be an int >= 1024: {self.max_message_bytes}")
        if not self.connect_timeout_s > 0:
            raise ConfigError("connect_timeout_s must be > 0")
        if not 0 < self.retry_initial_s <= self.retry_max_s:
            raise ConfigError("need 0 < retry_initial_s <= retry_max_s")

    # --- convenience constructors ------------------------------------------------------------
    @classmethod
    def loopback_learner(cls, port: int = DEFAULT_PORT, **kw: Any) -> ZenohSettings:
        """The default learner: a peer listening on ``tcp/127.0.0.1:<port>``."""
        return cls(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), **kw)

    @classmethod
    def loopback_actor(cls, port: int = DEFAULT_PORT, **kw: Any) -> ZenohSettings:
        """The default actor: a peer connecting to the loopback learner."""
        return cls(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), **kw)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists, not tuples) to hand to another process; see :meth:`from_dict`."""
        d = asdict(self)
        d["listen"] = list(self.listen)
        d["connect"] = list(self.connect)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> ZenohSettings:
        """Inverse of :meth:`to_dict`; unknown keys are a ValueError."""
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown Zenoh settings {unknown}; known: {sorted(known)}")
        return cls(**d)

    # --- config ------------------------------------------------------------------------------
    @property
    def effective_mode(self) -> str:
        if self.mode is not None:
            return self.mode
        if self.config_file is not None:
            mode = json.loads(zenoh.Config.from_file(self.config_file).get_json("mode"))
            if mode in _MODES:
                return str(mode)
        return "peer"

    def _overrides(self) -> list[tuple[str, Any]]:
        """(config path, JSON value) pairs applied on top of the base config."""
        explicit_only = self.config_file is not None
        out: list[tuple[str, Any]] = []
        mode = self.effective_mode
        if self.mode is not None or not explicit_only:
            out.append(("mode", mode))
        retry = {
            "period_init_ms": int(self.retry_initial_s * 1000),
            "period_max_ms": int(self.retry_max_s * 1000),
            "period_increase_factor": 2,
        }
        if not explicit_only:
            out += [
                # loopback by default: no multicast; gossip lets peers learn each other
                ("scouting/multicast/enabled", False),
                ("scouting/gossip/enabled", True),
                # no listen endpoint means none (Zenoh's peer default is tcp/[::]:0)
                ("listen/endpoints", list(self.listen)),
                # a listen failure (port in use) is an immediate error, not a retry loop
                ("listen/timeout_ms", 0),
                ("listen/exit_on_failure", True),
                ("connect/endpoints", list(self.connect)),
                ("connect/retry", retry),
                ("transport/link/rx/max_message_size", self.max_message_bytes),
                ("transport/shared_memory/enabled", self.shared_memory),
            ]
            if mode == "client":
                # must reach the router within the bound, retrying meanwhile; once open it
                # reconnects forever on its own
                out += [
                    ("connect/timeout_ms", int(self.connect_timeout_s * 1000)),
                    ("connect/exit_on_failure", True),
                ]
            else:
                # peers/routers open at once and keep (re)connecting in the background
                out += [("connect/timeout_ms", -1), ("connect/exit_on_failure", False)]
        else:
            if self.listen:
                out.append(("listen/endpoints", list(self.listen)))
            if self.connect:
                out += [("connect/endpoints", list(self.connect)), ("connect/retry", retry)]
            if self.max_message_bytes != DEFAULT_MAX_MESSAGE_BYTES:
                out.append(("transport/link/rx/max_message_size", self.max_message_bytes))
        if self.username is not None:
            out += [
                ("transport/auth/usrpwd/user", self.username),
                ("transport/auth/usrpwd/password", self.password),
            ]
        if self.auth_dictionary_file is not None:
            out.append(("transport/auth/usrpwd/dictionary_file", self.auth_dictionary_file))
        tls = "transport/link/tls/"
        if self.tls_root_ca is not None:
            out.append((tls + "root_ca_certificate", self.tls_root_ca))
        if self.tls_cert is not None:
            out += [
                (tls + "listen_certificate", self.tls_cert),
                (tls + "listen_private_key", self.tls_key),
            ]
            if self.tls_enable_mtls:
                out += [
                    (tls + "connect_certificate", self.tls_cert),
                    (tls + "connect_private_key", self.tls_key),
                ]
        if self.tls_enable_mtls:
            out.append((tls + "enable_mtls", True))
        if not self.tls_verify_name:
            out.append((tls + "verify_name_on_connect", False))
        return out

    def to_config(self) -> zenoh.Config:
        """Build the ``zenoh.Config`` (ValueError if Zenoh refuses a file or a key)."""
        try:
            if self.config_file is not None:
                config = zenoh.Config.from_file(self.config_file)
            else:
                config = zenoh.Config()
            for path, value in self._overrides():
                config.insert_json5(path, json.dumps(value))
        except zenoh.ZError as err:
            raise ConfigError(f"invalid Zenoh configuration: {err}") from err
        return config

    def describe(self) -> str:
        """One line for logs and error messages (no secrets)."""
        parts = [f"mode={self.effective_mode}"]
        if self.listen:
            parts.append(f"listen={list(self.listen)}")
        if self.connect:
            parts.append(f"connect={list(self.connect)}")
        if self.config_file:
            parts.append(f"config_file={self.config_file}")
        if self.username:
            parts.append(f"user={self.username}")
        return " ".join(parts)


#: environment variables the CLI reads credentials from when no flag gives them (a password on
#: a command line is visible to every user of the machine in ``ps``)
USER_ENV = "TRULYPPO_ZENOH_USER"
PASSWORD_ENV = "TRULYPPO_ZENOH_PASSWORD"
#: the credentials a learner hands to the Ray actors it starts (default: its own)
ACTOR_USER_ENV = "TRULYPPO_ZENOH_ACTOR_USER"
ACTOR_PASSWORD_ENV = "TRULYPPO_ZENOH_ACTOR_PASSWORD"


def read_password_file(path: str) -> str:
    """The password in ``path`` (first line, surrounding whitespace stripped); ValueError if the
    file is empty. A file readable by group or others is accepted with a warning on stderr."""
    p = Path(path)
    try:
        text = p.read_text()
        mode = p.stat().st_mode
    except OSError as err:
        raise ConfigError(f"cannot read the Zenoh password file {path!r}: {err.strerror}") from None
    password = text.splitlines()[0].strip() if text.strip() else ""
    if not password:
        raise ConfigError(f"the Zenoh password file {path!r} is empty")
    if mode & 0o077:
        print(
            f"warning: the Zenoh password file {path} is readable by other users "
            f"(mode {mode & 0o777:o}); chmod 600 it",
            file=sys.stderr,
        )
    return password


def credentials(
    user: str | None,
    password_file: str | None,
    env: Mapping[str, str] | None = None,
    *,
    user_env: str = USER_ENV,
    password_env: str = PASSWORD_ENV,
    flags: str = "--zenoh-user / --zenoh-password-file",
) -> tuple[str | None, str | None]:
    """(username, password) from flags, falling back to the environment variables
    (``TRULYPPO_ZENOH_USER`` / ``TRULYPPO_ZENOH_PASSWORD``); both or neither (ValueError)."""
    env = os.environ if env is None else env
    user = user or env.get(user_env) or None
    password = read_password_file(password_file) if password_file else env.get(password_env) or None
    if (user is None) != (password is None):
        raise ConfigError(
            f"Zenoh user/password authentication needs both a user and a password ({flags}, "
            f"or {user_env} / {password_env})"
        )
    return user, password


def _as_tuple(what: str, value: Any) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        return (value,)
    if isinstance(value, Sequence):
        return tuple(value)
    raise ConfigError(f"{what} must be a sequence of endpoint strings, got {value!r}")
