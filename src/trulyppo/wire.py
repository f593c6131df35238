"""The wire format: msgpack encoding and strict validation of every message on the bus.

Actors publish :class:`~trulyppo.chunk.Chunk` s on ``trulyppo/<run_id>/traj/<actor_id>``, the
learner broadcasts :class:`~trulyppo.chunk.WeightsMessage` s on ``trulyppo/<run_id>/weights``,
and actors announce themselves with small ``hello`` / ``heartbeat`` control messages. This module
is the single owner of that format (``docs/wire.md`` documents it for other-language actors).

Format
    Every message is one msgpack map with string keys. Two keys are frozen forever:
    ``"schema"`` (:data:`SCHEMA_VERSION`) and ``"kind"`` (``"chunk" | "weights" | "hello" |
    "heartbeat"``). A numpy array is a nested map ``{"dtype": "<f8", "shape": [..], "data":
    <bin>}`` holding raw little-endian C-order bytes. No pickle, no ext types.

Trust
    Everything arriving on ``traj/**`` is untrusted. The decoders validate *everything* before
    returning and raise exactly one exception type, :class:`WireError`, whose ``.reason`` is one
    of the bounded set :data:`REASONS` (safe to use as a Prometheus label). No msgpack or numpy
    exception escapes un-wrapped.

Zero copy
    Decoded arrays are ``np.frombuffer`` views of the unpacked ``bin`` payloads: they are
    **read-only** (``arr.flags.writeable is False``). Copy (``np.array(arr)``) before mutating or
    before handing them to ``torch.from_numpy``.

Authenticity
    Every message ends with the field ``"mac"``: HMAC-SHA256 of every byte before the mac's own
    32 bytes, under the sender's key. Weights: the run key (32+ random bytes the learner
    generates, or ``--run-key-file``, and hands to its actors). Chunks and control messages: the
    sending actor's key (a Ray actor slot's own random key, issued by the learner; a standalone
    actor's key derived from the run key and its actor id, ``runkey.external_actor_key``). The
    receiver verifies it before decoding anything else, so a forged or altered message is
    refused without the key; replays are refused by the monotonic version check (weights) and
    the sequence numbers (chunks).

Replay / ordering checks are stateful and belong to the learner; :class:`SequenceTracker` is the
small helper it uses.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import re
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final, TypeVar

import msgpack
import numpy as np

from trulyppo.chunk import Chunk, WeightsMessage

__all__ = [
    "ACTION_BOX",
    "ACTION_DISCRETE",
    "DEFAULT_MAX_ABS",
    "ENV_ERROR_REASONS",
    "KIND_CHUNK",
    "KIND_HEARTBEAT",
    "KIND_HELLO",
    "KIND_WEIGHTS",
    "NO_POLICY_VERSION",
    "REASONS",
    "SCHEMA_VERSION",
    "ChunkSpec",
    "ControlMessage",
    "SequenceTracker",
    "WireError",
    "decode_chunk",
    "decode_control",
    "decode_weights",
    "encode_chunk",
    "encode_control",
    "encode_weights",
    "is_valid_actor_id",
]

#: Bumped on any change a decoder of the previous version would not accept (see docs/wire.md).
#: 2: chunks carry a per-sample validity mask (``valid``) and env error counts (``env_errors``).
#: 3: weights end with an HMAC-SHA256 ``mac`` under the run key.
SCHEMA_VERSION: Final = 3

# ------------------------------------------------------------------------------------------------
# Field names: defined once, used by the encoders, the decoders and the tests.
# ------------------------------------------------------------------------------------------------

# envelope (every message)
F_KIND: Final = "kind"
F_SCHEMA: Final = "schema"
F_RUN_ID: Final = "run_id"
# chunk
F_ACTOR_ID: Final = "actor_id"
F_SEQ: Final = "seq"
F_POLICY_VERSION: Final = "policy_version"
F_ENV_IDS: Final = "env_ids"
F_OBS: Final = "obs"
F_ACTIONS: Final = "actions"
F_LOGP: Final = "logp"
F_DIST_PARAMS: Final = "dist_params"
F_VALUES: Final = "values"
F_REWARDS: Final = "rewards"
F_TERMINATED: Final = "terminated"
F_TRUNCATED: Final = "truncated"
F_FINAL_INDEX: Final = "final_index"
F_FINAL_OBS: Final = "final_obs"
F_FINAL_VALUES: Final = "final_values"
F_BOOTSTRAP_OBS: Final = "bootstrap_obs"
F_BOOTSTRAP_VALUES: Final = "bootstrap_values"
F_EPISODE_RETURNS: Final = "episode_returns"
F_EPISODE_LENGTHS: Final = "episode_lengths"
F_EPISODE_END_T: Final = "episode_end_t"
F_VALID: Final = "valid"
F_ENV_ERRORS: Final = "env_errors"
# weights
F_STATE: Final = "state"
F_MAC: Final = "mac"
F_OBS_NORM: Final = "obs_norm"
F_SURROGATE: Final = "surrogate"
F_SURROGATE_PARAMS: Final = "surrogate_params"
F_MODE: Final = "mode"
# control (hello / heartbeat); also F_RUN_ID, F_ACTOR_ID, F_POLICY_VERSION
F_PID: Final = "pid"
F_TIME: Final = "time"
# array map
A_DTYPE: Final = "dtype"
A_SHAPE: Final = "shape"
A_DATA: Final = "data"

KIND_CHUNK: Final = "chunk"
KIND_WEIGHTS: Final = "weights"
KIND_HELLO: Final = "hello"
KIND_HEARTBEAT: Final = "heartbeat"
CONTROL_KINDS: Final = frozenset({KIND_HELLO, KIND_HEARTBEAT})

ACTION_BOX: Final = "box"
ACTION_DISCRETE: Final = "discrete"

#: ``policy_version`` of a control message sent before the actor received any weights.
NO_POLICY_VERSION: Final = -1

# ------------------------------------------------------------------------------------------------
# Reasons: the bounded label set of WireError.reason.
# ------------------------------------------------------------------------------------------------

R_TOO_LARGE: Final = "too_large"  # message bigger than max_bytes (checked before unpacking)
R_MALFORMED: Final = "malformed"  # not one well-formed msgpack map (truncated, trailing, dup keys)
R_NESTING: Final = "nesting"  # containers nested deeper than the format allows
R_EXT_TYPE: Final = "ext_type"  # a msgpack ext type (including timestamps)
R_SCHEMA: Final = "schema"  # "schema" missing or not SCHEMA_VERSION
R_KIND: Final = "kind"  # "kind" missing or not the expected message kind
R_RUN_ID: Final = "run_id"  # message of another run
R_MISSING_FIELD: Final = "missing_field"
R_UNKNOWN_FIELD: Final = "unknown_field"
R_TYPE: Final = "type"  # a field (or array map) of the wrong msgpack type
R_DTYPE: Final = "dtype"  # array dtype not on the field's allowlist (or non-0/1 bool bytes)
R_SHAPE: Final = "shape"  # array shape inconsistent with T, V, obs_dim, act_dim, P
R_LENGTH: Final = "length"  # byte/element counts inconsistent (data vs shape, K, E, limits)
R_INDEX: Final = "index"  # an index out of range / not pointing where it must
R_NON_FINITE: Final = "non_finite"  # NaN or +-Inf
R_MAGNITUDE: Final = "magnitude"  # |x| > max_abs (or another numeric range)
R_POLICY_VERSION: Final = "policy_version"  # negative, or newer than the learner's version
R_SEQ: Final = "seq"  # negative sequence number
R_ACTOR_ID: Final = "actor_id"  # not a short printable id (or not the expected one)
R_ENV_IDS: Final = "env_ids"  # negative or duplicate env ids
R_EPISODE: Final = "episode"  # finished-episode records inconsistent with the done flags
R_REPLAY: Final = "replay"  # SequenceTracker: seq not newer than the last one seen
R_MASK: Final = "mask"  # validity mask inconsistent with the done flags / episode boundaries
R_MAC: Final = "mac"  # weights without a valid HMAC under the run key (forged or altered)
R_EXTERNAL: Final = "external"  # (learner) an external actor beyond the admission limits

REASONS: Final = frozenset(
    {
        R_TOO_LARGE,
        R_MALFORMED,
        R_NESTING,
        R_EXT_TYPE,
        R_SCHEMA,
        R_KIND,
        R_RUN_ID,
        R_MISSING_FIELD,
        R_UNKNOWN_FIELD,
        R_TYPE,
        R_DTYPE,
        R_SHAPE,
        R_LENGTH,
        R_INDEX,
        R_NON_FINITE,
        R_MAGNITUDE,
        R_POLICY_VERSION,
        R_SEQ,
        R_ACTOR_ID,
        R_ENV_IDS,
        R_EPISODE,
        R_REPLAY,
        R_MASK,
        R_MAC,
        R_EXTERNAL,
    }
)

#: Why an actor discarded samples (the keys of a chunk's ``env_errors``; a bounded label set):
#: ``step`` env.step raised, ``reset`` env.reset raised (the env was rebuilt), ``nonfinite`` a
#: NaN/Inf observation or reward, ``magnitude`` a finite one beyond ``DEFAULT_MAX_ABS``,
#: ``unstable`` a MuJoCo instability warning (bad qpos/qvel/qacc: the simulator reset itself).
ENV_ERROR_REASONS: Final = ("step", "reset", "nonfinite", "magnitude", "unstable")
_ENV_ERROR_SET: Final = frozenset(ENV_ERROR_REASONS)
#: default bound on every float of a chunk (``ChunkSpec.max_abs``); actors discard beyond it
DEFAULT_MAX_ABS: Final = 1e6

# ------------------------------------------------------------------------------------------------
# Limits
# ------------------------------------------------------------------------------------------------

#: longest msgpack str accepted anywhere (map keys, ids, dtype strings, names)
MAX_STR_LEN: Final = 256
#: longest msgpack array (arrays only carry shapes)
MAX_NDIM: Final = 8
#: chunk: top-level map has 25 keys; array maps 3; env_errors at most len(ENV_ERROR_REASONS)
MAX_CHUNK_MAP_LEN: Final = 32
#: weights: entries of ``state`` / ``obs_norm`` / ``surrogate_params``
MAX_WEIGHTS_MAP_LEN: Final = 1024
MAX_CONTROL_MAP_LEN: Final = 16
#: container depth: chunk = top map > array map > shape list
CHUNK_DEPTH: Final = 3
#: weights = top map > state map > array map > shape list
WEIGHTS_DEPTH: Final = 4
CONTROL_DEPTH: Final = 1
#: default ``max_bytes`` of control messages
MAX_CONTROL_BYTES: Final = 4096
#: longest run id or actor id (:data:`ID_RE`)
MAX_ACTOR_ID_LEN: Final = 64
MAX_NAME_LEN: Final = 128  # surrogate name, mode
MAX_INT64: Final = 2**63 - 1
MAX_PID: Final = 2**32 - 1
MAX_EPISODE_LENGTH: Final = 2**31 - 1
#: wall-clock seconds since the epoch, year ~5138: anything above is garbage
MAX_TIME: Final = 1e11

#: run ids and actor ids: each becomes one Zenoh key segment (and a run id a directory name):
#: 1-64 chars of [A-Za-z0-9_.:-], the first a letter or digit (so never "." or "..")
_ID_CHARS: Final = r"A-Za-z0-9_.:\-"
ID_RE: Final = re.compile(rf"[A-Za-z0-9][{_ID_CHARS}]{{0,{MAX_ACTOR_ID_LEN - 1}}}")
ID_RULE: Final = (
    f"1-{MAX_ACTOR_ID_LEN} characters of [A-Za-z0-9_.:-] starting with a letter or digit"
)
_ACTOR_ID_RE: Final = ID_RE
_NOT_ID_CHAR: Final = re.compile(rf"[^{_ID_CHARS}]")
_NAME_RE: Final = re.compile(r"[A-Za-z0-9_.:\-]{1,128}")


def is_valid_id(value: object) -> bool:
    """True for a valid run id or actor id (:data:`ID_RULE`)."""
    return type(value) is str and ID_RE.fullmatch(value) is not None


def id_part(text: str, max_len: int = MAX_ACTOR_ID_LEN) -> str:
    """``text`` made fit for an id (:data:`ID_RULE`): every other character becomes ``_``, the
    leading ones that may not start an id are dropped, at most ``max_len`` are kept ('' if none
    is left)."""
    return _NOT_ID_CHAR.sub("_", text).lstrip("_.:-")[:max_len]


def is_valid_actor_id(actor_id: object) -> bool:
    """True for 1..64 chars of ``[A-Za-z0-9_.:-]``, alphanumeric first (a safe Zenoh key chunk)."""
    return is_valid_id(actor_id)


# ------------------------------------------------------------------------------------------------
# dtypes: exact wire strings -> numpy dtypes (never np.dtype(<untrusted str>))
# ------------------------------------------------------------------------------------------------

_F4 = np.dtype("<f4")
_F8 = np.dtype("<f8")
_I4 = np.dtype("<i4")
_I8 = np.dtype("<i8")
_B1 = np.dtype("|b1")
_U1 = np.dtype("|u1")
#: image observations (Atari frames): raw 0-255 pixels, never anything else
UINT8_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {"|u1": _U1}
FLOAT_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {"<f4": _F4, "<f8": _F8}
INT_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {"<i4": _I4, "<i8": _I8}
BOOL_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {"|b1": _B1}
_NUM_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {**FLOAT_DTYPES, **INT_DTYPES}
_OBS_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {**FLOAT_DTYPES, **UINT8_DTYPES}
_ANY_DTYPES: Final[Mapping[str, np.dtype[Any]]] = {**FLOAT_DTYPES, **INT_DTYPES, **BOOL_DTYPES}


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------


class WireError(ValueError):
    """A message was refused. ``reason`` is one of :data:`REASONS`; ``detail`` is human text.

    ``detail`` never embeds more than a few dozen characters of attacker-controlled data.
    ``unexpected`` is True only when the safety net caught an exception the validator did not
    anticipate (a bug in this module: the fuzz tests assert it never happens).
    """

    def __init__(self, reason: str, detail: str = "", *, unexpected: bool = False) -> None:
        if reason not in REASONS:  # programming error, not attacker-reachable
            raise AssertionError(f"unknown WireError reason {reason!r}")
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
        self.unexpected = unexpected

    def __reduce__(self) -> tuple[Any, ...]:  # picklable across Ray
        return (_rebuild_wire_error, (self.reason, self.detail, self.unexpected))


def _rebuild_wire_error(reason: str, detail: str, unexpected: bool) -> WireError:
    return WireError(reason, detail, unexpected=unexpected)


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# ------------------------------------------------------------------------------------------------
# Chunk spec
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ChunkSpec:
    """What the learner expects of every chunk of a run; the decoder checks against it.

    ``max_policy_version`` is the learner's current version (``None`` = unchecked); update it
    with ``dataclasses.replace(spec, max_policy_version=v)`` or pass it to :func:`decode_chunk`.
    """

    run_id: str
    obs_dim: int
    action_kind: str  # ACTION_BOX | ACTION_DISCRETE
    act_dim: int = 0  # box: action dimension
    n_actions: int = 0  # discrete: number of actions
    dist_param_dim: int  # P: Gaussian 2*act_dim, categorical n_actions
    max_steps: int  # T upper bound (1 <= T <= max_steps)
    max_envs: int  # V upper bound (1 <= V <= max_envs)
    max_bytes: int  # configured maximum message size
    max_abs: float = DEFAULT_MAX_ABS  # |obs|, |reward|, |value|, ... bound
    max_policy_version: int | None = None
    #: image observations: each observation is a uint8 frame stack of this shape ([C, H, W],
    #: prod = obs_dim) and obs/final_obs/bootstrap_obs must be ``|u1``; () = float vectors
    obs_shape: tuple[int, ...] = ()
    #: episodes are whole games (Atari's episodic life): a terminated step may end only a life,
    #: so there may be FEWER episode records than terminated|truncated steps (never more)
    game_episodes: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.run_id, str) or not 0 < len(self.run_id) <= MAX_STR_LEN:
            raise ValueError(f"run_id must be a non-empty str of <= {MAX_STR_LEN} chars")
        if self.action_kind == ACTION_BOX:
            if self.act_dim < 1:
                raise ValueError("box action spaces need act_dim >= 1")
        elif self.action_kind == ACTION_DISCRETE:
            if self.n_actions < 1:
                raise ValueError("discrete action spaces need n_actions >= 1")
        else:
            raise ValueError(f"action_kind must be {ACTION_BOX!r} or {ACTION_DISCRETE!r}")
        for name in ("obs_dim", "dist_param_dim", "max_steps", "max_envs", "max_bytes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not (self.max_abs > 0 and math.isfinite(self.max_abs)):
            raise ValueError("max_abs must be positive and finite")
        if self.max_policy_version is not None and self.max_policy_version < 0:
            raise ValueError("max_policy_version must be >= 0 or None")
        if self.obs_shape and (
            any(int(d) < 1 for d in self.obs_shape) or math.prod(self.obs_shape) != self.obs_dim
        ):
            raise ValueError(f"obs_shape {self.obs_shape} must be positive with prod obs_dim")

    @property
    def obs_bytes(self) -> int:
        """Bytes of one observation on the wire: one per pixel for frames, float64 vectors."""
        return self.obs_dim * (1 if self.image else 8)

    @property
    def act_width(self) -> int:
        """Numbers per action: the Box dimension, or one category."""
        return self.act_dim if self.action_kind == ACTION_BOX else 1

    def typical_size(self, steps: int, envs: int) -> int:
        """The encoded size of a chunk of ``steps`` x ``envs`` without truncations (the usual
        case; :meth:`encoded_size_bound` is the worst one): the observations and ~8 bytes per
        other number."""
        per_step = self.obs_bytes + 8 * (self.act_width + self.dist_param_dim + 6)
        return steps * envs * per_step + envs * (self.obs_bytes + 16) + 4096

    @property
    def image(self) -> bool:
        """Observations are uint8 frames of ``obs_shape``."""
        return bool(self.obs_shape)

    @property
    def obs_item_shape(self) -> tuple[int, ...]:
        """The shape of one observation on the wire: the frame stack, or ``(obs_dim,)``."""
        return tuple(self.obs_shape) if self.obs_shape else (self.obs_dim,)

    def encoded_size_bound(self) -> int:
        """Worst-case encoded size of a valid chunk of this spec (all-float64/int64, T and V at
        their maxima, every step truncated and ending an episode). Use it to size ``max_bytes``."""
        t, v = self.max_steps, self.max_envs
        tv = t * v
        obs_bytes = self.obs_bytes
        per_step = self.act_width + self.dist_param_dim + 3  # actions, dist, logp, values, rewards
        per_step += 2  # final_index, final_values (K = T*V)
        per_step += 3  # episode returns, lengths, end_t (E = T*V)
        # 8 bytes per number + obs, final_obs per step, bootstrap obs + env_ids, values; bools
        data = 8 * (tv * per_step + 2 * v) + obs_bytes * (2 * tv + v) + 3 * tv
        errors = len(ENV_ERROR_REASONS) * 24
        return data + 25 * 96 + 4 * (MAX_STR_LEN + 8) + errors + 64


# ------------------------------------------------------------------------------------------------
# Encoding
# ------------------------------------------------------------------------------------------------


def _enc_array(value: Any, allowed: Mapping[str, np.dtype[Any]], field: str) -> dict[str, Any]:
    arr = np.asarray(value)
    key = arr.dtype.str
    if key not in allowed:
        little = arr.dtype.newbyteorder("<")
        if arr.dtype.byteorder == ">" and little.str in allowed:
            arr, key = arr.astype(little), little.str
        else:
            raise WireError(R_DTYPE, f"cannot encode {field} with dtype {arr.dtype}")
    if not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr)
    data: bytes | memoryview = arr.data.cast("B") if arr.size else b""
    return {A_DTYPE: key, A_SHAPE: list(arr.shape), A_DATA: data}


def _pack(obj: dict[str, Any]) -> bytes:
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


def encode_chunk(chunk: Chunk, key: bytes | None = None) -> bytes:
    """Encode ``chunk`` (no validation beyond dtypes: the receiver validates everything),
    authenticated under the sender's ``key`` (its slot key; None: an unauthenticated, zero mac).

    Arrays must be float32/float64, int32/int64 or bool (big-endian input is byte-swapped).
    """
    return _sign(_chunk_body(chunk), key)


def _chunk_body(chunk: Chunk) -> bytes:
    return _pack(
        {
            F_KIND: KIND_CHUNK,
            F_SCHEMA: SCHEMA_VERSION,
            F_RUN_ID: chunk.run_id,
            F_ACTOR_ID: chunk.actor_id,
            F_SEQ: int(chunk.seq),
            F_POLICY_VERSION: int(chunk.policy_version),
            F_ENV_IDS: _enc_array(chunk.env_ids, INT_DTYPES, F_ENV_IDS),
            F_OBS: _enc_array(chunk.obs, _OBS_DTYPES, F_OBS),
            F_ACTIONS: _enc_array(chunk.actions, _NUM_DTYPES, F_ACTIONS),
            F_LOGP: _enc_array(chunk.logp, FLOAT_DTYPES, F_LOGP),
            F_DIST_PARAMS: _enc_array(chunk.dist_params, FLOAT_DTYPES, F_DIST_PARAMS),
            F_VALUES: _enc_array(chunk.values, FLOAT_DTYPES, F_VALUES),
            F_REWARDS: _enc_array(chunk.rewards, FLOAT_DTYPES, F_REWARDS),
            F_TERMINATED: _enc_array(chunk.terminated, BOOL_DTYPES, F_TERMINATED),
            F_TRUNCATED: _enc_array(chunk.truncated, BOOL_DTYPES, F_TRUNCATED),
            F_FINAL_INDEX: _enc_array(chunk.final_index, INT_DTYPES, F_FINAL_INDEX),
            F_FINAL_OBS: _enc_array(chunk.final_obs, _OBS_DTYPES, F_FINAL_OBS),
            F_FINAL_VALUES: _enc_array(chunk.final_values, FLOAT_DTYPES, F_FINAL_VALUES),
            F_BOOTSTRAP_OBS: _enc_array(chunk.bootstrap_obs, _OBS_DTYPES, F_BOOTSTRAP_OBS),
            F_BOOTSTRAP_VALUES: _enc_array(
                chunk.bootstrap_values, FLOAT_DTYPES, F_BOOTSTRAP_VALUES
            ),
            F_EPISODE_RETURNS: _enc_array(chunk.episode_returns, FLOAT_DTYPES, F_EPISODE_RETURNS),
            F_EPISODE_LENGTHS: _enc_array(chunk.episode_lengths, INT_DTYPES, F_EPISODE_LENGTHS),
            F_EPISODE_END_T: _enc_array(chunk.episode_end_t, INT_DTYPES, F_EPISODE_END_T),
            F_VALID: _enc_array(chunk.valid, BOOL_DTYPES, F_VALID),
            F_ENV_ERRORS: {str(k): int(n) for k, n in chunk.env_errors.items()},
            F_MAC: bytes(_MAC_LEN),  # last (see encode_weights)
        }
    )


#: bytes of the run key at least (a shorter key is refused)
MIN_KEY_BYTES: Final = 32
#: the packed ``"mac"`` key and its bin8 header: the 32 mac bytes follow and end the message
_MAC_TAIL: Final = msgpack.packb(F_MAC) + b"\xc4\x20"
_MAC_LEN: Final = 32


def check_run_key(key: bytes) -> bytes:
    """``key`` if it is a usable run key (bytes, at least :data:`MIN_KEY_BYTES`)."""
    if type(key) is not bytes or len(key) < MIN_KEY_BYTES:
        raise ValueError(f"a run key must be at least {MIN_KEY_BYTES} bytes")
    return key


def weights_mac(key: bytes, signed: bytes | memoryview) -> bytes:
    """HMAC-SHA256 of the bytes a weights message signs (everything before the mac)."""
    return hmac.new(key, signed, hashlib.sha256).digest()


def mac_ok(data: bytes | bytearray | memoryview, key: bytes) -> bool:
    """True if the message ``data`` ends with a mac that verifies under ``key`` (constant-time
    compare); nothing else of the message is looked at."""
    view = memoryview(data).cast("B")
    n = len(view)
    tail = len(_MAC_TAIL)
    if n < _MAC_LEN + tail or bytes(view[n - _MAC_LEN - tail : n - _MAC_LEN]) != _MAC_TAIL:
        return False
    return hmac.compare_digest(weights_mac(key, view[: n - _MAC_LEN]), bytes(view[n - _MAC_LEN :]))


#: the weights' name for :func:`mac_ok`
weights_mac_ok = mac_ok


def _sign(body: bytes, key: bytes | None) -> bytes:
    """``body`` was packed with a zero ``mac`` last: put the mac of what precedes it there
    (``key`` None: leave it zero, an unauthenticated message)."""
    if key is None:
        return body
    check_run_key(key)
    signed = body[:-_MAC_LEN]
    return signed + weights_mac(key, signed)


def _check_mac_field(msg: dict[str, Any]) -> None:
    """The verified trailing bytes must be the ``mac`` field, the last one, not bytes hidden in
    another field."""
    mac = msg[F_MAC]
    if type(mac) is not bytes or len(mac) != _MAC_LEN or next(reversed(msg)) != F_MAC:
        raise WireError(R_MAC, "mac must be the last field, 32 bytes")


def _verify(data: bytes | bytearray | memoryview, key: bytes | None, what: str) -> None:
    if key is not None:
        check_run_key(key)
        if not mac_ok(data, key):
            raise WireError(R_MAC, f"{what} mac does not verify under the sender's key")


def encode_weights(msg: WeightsMessage, key: bytes) -> bytes:
    """Encode a weights broadcast, authenticated under the run ``key``. ``state`` arrays
    float32/float64; ``obs_norm`` arrays float32/float64/int32/int64; ``surrogate_params``
    values are sent as floats."""
    check_run_key(key)
    return _sign(
        _pack(
            {
                F_KIND: KIND_WEIGHTS,
                F_SCHEMA: SCHEMA_VERSION,
                F_RUN_ID: msg.run_id,
                F_POLICY_VERSION: int(msg.policy_version),
                F_STATE: {k: _enc_array(v, FLOAT_DTYPES, F_STATE) for k, v in msg.state.items()},
                F_OBS_NORM: {
                    k: _enc_array(v, _NUM_DTYPES, F_OBS_NORM) for k, v in msg.obs_norm.items()
                },
                F_SURROGATE: msg.surrogate,
                F_SURROGATE_PARAMS: {k: float(v) for k, v in msg.surrogate_params.items()},
                F_MODE: msg.mode,
                F_MAC: bytes(_MAC_LEN),  # last: replaced by the mac of everything before it
            }
        ),
        key,
    )


@dataclass(frozen=True)
class ControlMessage:
    """``hello`` (actor start) / ``heartbeat`` (periodic liveness) from an actor to the learner."""

    kind: str  # KIND_HELLO | KIND_HEARTBEAT
    run_id: str
    actor_id: str
    pid: int
    #: newest weights version the actor holds, NO_POLICY_VERSION (-1) before the first one
    policy_version: int
    #: sender wall clock, seconds since the Unix epoch (``time.time()``)
    time: float


def encode_control(msg: ControlMessage, key: bytes | None = None) -> bytes:
    """Encode a hello/heartbeat, authenticated under the sender's ``key`` (see encode_chunk)."""
    if msg.kind not in CONTROL_KINDS:
        raise WireError(R_KIND, f"not a control kind: {_short(msg.kind)}")
    return _sign(_control_body(msg), key)


def _control_body(msg: ControlMessage) -> bytes:
    return _pack(
        {
            F_KIND: msg.kind,
            F_SCHEMA: SCHEMA_VERSION,
            F_RUN_ID: msg.run_id,
            F_ACTOR_ID: msg.actor_id,
            F_PID: int(msg.pid),
            F_POLICY_VERSION: int(msg.policy_version),
            F_TIME: float(msg.time),
            F_MAC: bytes(_MAC_LEN),  # last (see encode_weights)
        }
    )


# ------------------------------------------------------------------------------------------------
# Unpacking with hard limits
# ------------------------------------------------------------------------------------------------


class _Reject(Exception):
    """Raised inside msgpack hooks; carries the reason out of the unpacker."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


class _Hooks:
    """msgpack hooks that reject duplicate/non-str keys, ext types and excessive nesting.

    Hooks run bottom-up, so each container's depth is 1 + the deepest child container (looked
    up by ``id``: every child container is still alive inside its parent). The C unpacker also
    has its own hard stack limit (StackError), which maps to the same reason.
    """

    __slots__ = ("depths", "max_depth")

    def __init__(self, max_depth: int) -> None:
        self.max_depth = max_depth
        self.depths: dict[int, int] = {}

    def pairs(self, pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
        out = dict(pairs)
        if len(out) != len(pairs):
            raise _Reject(R_MALFORMED, "duplicate map key")
        depth = 0
        depths = self.depths
        for key, value in pairs:
            if type(key) is not str:
                raise _Reject(R_MALFORMED, "map key is not a str")
            kind = type(value)
            if kind is dict or kind is list:
                child = depths[id(value)]
                if child > depth:
                    depth = child
        depth += 1
        if depth > self.max_depth:
            raise _Reject(R_NESTING, f"nesting deeper than {self.max_depth}")
        depths[id(out)] = depth
        return out

    def array(self, items: list[Any]) -> list[Any]:
        depth = 0
        depths = self.depths
        for value in items:
            kind = type(value)
            if kind is dict or kind is list:
                child = depths[id(value)]
                if child > depth:
                    depth = child
        depth += 1
        if depth > self.max_depth:
            raise _Reject(R_NESTING, f"nesting deeper than {self.max_depth}")
        depths[id(items)] = depth
        return items

    @staticmethod
    def ext(code: int, data: bytes) -> Any:
        raise _Reject(R_EXT_TYPE, f"ext type {code}")


_T = TypeVar("_T")


def _guarded(validate: Callable[..., _T], obj: Any, *args: Any) -> _T:
    """Run a validator; any exception but WireError is a validator bug, and a bug in the
    validator must not crash the learner: it becomes a ``malformed`` rejection (``unexpected``)."""
    try:
        return validate(obj, *args)
    except WireError:
        raise
    except Exception as exc:
        raise WireError(R_MALFORMED, f"{type(exc).__name__}", unexpected=True) from exc


def _unpack(data: Any, *, max_bytes: int, max_map_len: int, max_array_len: int, depth: int) -> Any:
    try:
        view = memoryview(data)
    except TypeError:
        raise WireError(R_TYPE, f"payload is not bytes-like: {type(data).__name__}") from None
    size = view.nbytes
    if size > max_bytes:
        raise WireError(R_TOO_LARGE, f"{size} bytes > max_bytes {max_bytes}")
    hooks = _Hooks(depth)
    try:
        if view.ndim != 1 or view.format != "B":
            view = view.cast("B")
        return msgpack.unpackb(
            view,
            raw=False,
            use_list=True,
            strict_map_key=True,
            object_pairs_hook=hooks.pairs,
            list_hook=hooks.array,
            ext_hook=hooks.ext,
            max_bin_len=max_bytes,
            max_str_len=MAX_STR_LEN,
            max_array_len=max_array_len,
            max_map_len=max_map_len,
            max_ext_len=0,
        )
    except _Reject as exc:
        raise WireError(exc.reason, exc.detail) from None
    except msgpack.StackError:
        raise WireError(R_NESTING, "msgpack stack limit") from None
    except RecursionError:
        raise WireError(R_NESTING, "recursion limit") from None
    except Exception as exc:  # every msgpack error is a ValueError/TypeError of some kind
        text = str(exc)
        if "max_ext_len" in text:
            raise WireError(R_EXT_TYPE, "ext type") from None
        if "exceeds max_" in text:
            raise WireError(R_LENGTH, text[:80]) from None
        raise WireError(R_MALFORMED, f"{type(exc).__name__}: {text[:80]}") from None


def _envelope(
    obj: Any, kinds: frozenset[str], run_id: str, fields: frozenset[str]
) -> dict[str, Any]:
    """Checks shared by every message: map, schema, kind, run_id, field set."""
    if type(obj) is not dict:
        raise WireError(R_MALFORMED, f"top level is a {type(obj).__name__}, not a map")
    schema = obj.get(F_SCHEMA)
    if type(schema) is not int or schema != SCHEMA_VERSION:
        raise WireError(R_SCHEMA, f"schema {_short(schema)} != {SCHEMA_VERSION}")
    kind = obj.get(F_KIND)
    if type(kind) is not str or kind not in kinds:
        raise WireError(R_KIND, f"kind {_short(kind)} not in {sorted(kinds)}")
    got_run = obj.get(F_RUN_ID)
    if got_run is None:
        raise WireError(R_MISSING_FIELD, F_RUN_ID)
    if type(got_run) is not str:
        raise WireError(R_TYPE, F_RUN_ID)
    if got_run != run_id:
        raise WireError(R_RUN_ID, f"run_id {_short(got_run)} != {_short(run_id)}")
    if len(obj) != len(fields) or not fields.issuperset(obj):
        unknown = [k for k in obj if k not in fields]
        if unknown:
            raise WireError(R_UNKNOWN_FIELD, _short(sorted(unknown)[0]))
        missing = sorted(fields.difference(obj))
        raise WireError(R_MISSING_FIELD, missing[0])
    return obj


def _int(obj: dict[str, Any], field: str) -> int:
    value = obj[field]
    if type(value) is not int:
        raise WireError(R_TYPE, f"{field} must be an int")
    return value


def _policy_version(value: int, max_policy_version: int | None, *, minimum: int = 0) -> int:
    if value < minimum or value > MAX_INT64:
        raise WireError(R_POLICY_VERSION, f"policy_version {value} out of range")
    if max_policy_version is not None and value > max_policy_version:
        raise WireError(R_POLICY_VERSION, f"policy_version {value} > {max_policy_version}")
    return value


def _actor_id(value: Any, expected: str | None) -> str:
    if type(value) is not str:
        raise WireError(R_TYPE, f"{F_ACTOR_ID} must be a str")
    if not is_valid_actor_id(value):
        raise WireError(R_ACTOR_ID, f"invalid actor_id {_short(value)}")
    if expected is not None and value != expected:
        raise WireError(R_ACTOR_ID, f"actor_id {_short(value)} != {_short(expected)}")
    return value


# ------------------------------------------------------------------------------------------------
# Array validation
# ------------------------------------------------------------------------------------------------


def _dec_array(
    value: Any, field: str, allowed: Mapping[str, np.dtype[Any]], max_bytes: int
) -> np.ndarray:
    """Array map -> read-only ndarray view; checks structure, dtype allowlist, byte count."""
    if type(value) is not dict or len(value) != 3:
        raise WireError(R_TYPE, f"{field} is not an array map")
    dtype_key = value.get(A_DTYPE)
    shape = value.get(A_SHAPE)
    data = value.get(A_DATA)
    if type(dtype_key) is not str or type(shape) is not list or type(data) is not bytes:
        raise WireError(R_TYPE, f"{field} is not an array map")
    dtype = allowed.get(dtype_key)
    if dtype is None:
        raise WireError(R_DTYPE, f"{field} dtype {_short(dtype_key)} not in {sorted(allowed)}")
    if len(shape) > MAX_NDIM:
        raise WireError(R_SHAPE, f"{field} has {len(shape)} dimensions (at most {MAX_NDIM})")
    count = 1
    nonzero = 1  # a zero dimension must not hide huge others (numpy: "array is too big")
    for dim in shape:
        if type(dim) is not int or not 0 <= dim <= max_bytes:
            raise WireError(R_SHAPE, f"{field} has an invalid dimension")
        count *= dim
        nonzero *= max(dim, 1)
        if nonzero > max_bytes:
            raise WireError(R_SHAPE, f"{field}: shape {shape[:MAX_NDIM]} is too large")
    if count > max_bytes or count * dtype.itemsize != len(data):
        raise WireError(R_LENGTH, f"{field}: {len(data)} bytes for shape {shape[:MAX_NDIM]}")
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    if dtype is _B1 and arr.size and arr.view(np.uint8).max() > 1:
        raise WireError(R_DTYPE, f"{field}: bool bytes must be 0 or 1")
    return arr


def _expect_shape(arr: np.ndarray, field: str, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        raise WireError(R_SHAPE, f"{field} shape {arr.shape} != {shape}")


def _check_finite(arr: np.ndarray, field: str, max_abs: float) -> None:
    """All finite and |x| <= max_abs; two reductions, no temporaries (NaN fails both compares)."""
    if arr.size == 0:
        return
    hi = arr.max()
    lo = arr.min()
    if not (hi <= max_abs and lo >= -max_abs):
        if not np.isfinite(hi) or not np.isfinite(lo):
            raise WireError(R_NON_FINITE, f"{field} has NaN or Inf")
        raise WireError(R_MAGNITUDE, f"{field} has |x| > {max_abs:g}")


def _check_range(arr: np.ndarray, lo: int, hi: int, reason: str, field: str) -> None:
    """All of integer ``arr`` in [lo, hi)."""
    if arr.size and (int(arr.min()) < lo or int(arr.max()) >= hi):
        raise WireError(reason, f"{field} outside [{lo}, {hi})")


# ------------------------------------------------------------------------------------------------
# Chunk decoding
# ------------------------------------------------------------------------------------------------

_CHUNK_FIELDS: Final = frozenset(
    {
        F_KIND,
        F_SCHEMA,
        F_RUN_ID,
        F_ACTOR_ID,
        F_SEQ,
        F_POLICY_VERSION,
        F_ENV_IDS,
        F_OBS,
        F_ACTIONS,
        F_LOGP,
        F_DIST_PARAMS,
        F_VALUES,
        F_REWARDS,
        F_TERMINATED,
        F_TRUNCATED,
        F_FINAL_INDEX,
        F_FINAL_OBS,
        F_FINAL_VALUES,
        F_BOOTSTRAP_OBS,
        F_BOOTSTRAP_VALUES,
        F_EPISODE_RETURNS,
        F_EPISODE_LENGTHS,
        F_EPISODE_END_T,
        F_VALID,
        F_ENV_ERRORS,
        F_MAC,
    }
)
_KINDS_CHUNK: Final = frozenset({KIND_CHUNK})


def decode_chunk(
    data: bytes | bytearray | memoryview,
    spec: ChunkSpec,
    *,
    actor_id: str | None = None,
    max_policy_version: int | None = None,
    key: bytes | None = None,
) -> Chunk:
    """Decode and fully validate an untrusted chunk; raise :class:`WireError` on any violation.

    ``actor_id``: if given, the chunk's ``actor_id`` must equal it (e.g. the key's last segment).
    ``max_policy_version``: overrides ``spec.max_policy_version`` when given.
    ``key``: the sender's key; its mac is verified before anything else (None: not checked).
    The returned arrays are read-only zero-copy views (see the module docstring).
    """
    if len(data) > spec.max_bytes:
        raise WireError(R_TOO_LARGE, f"{len(data)} bytes > {spec.max_bytes}")
    _verify(data, key, "chunk")
    obj = _unpack(
        data,
        max_bytes=spec.max_bytes,
        max_map_len=MAX_CHUNK_MAP_LEN,
        max_array_len=MAX_NDIM,
        depth=CHUNK_DEPTH,
    )
    return _guarded(_validate_chunk, obj, spec, actor_id, max_policy_version)


def _validate_chunk(
    obj: Any, spec: ChunkSpec, expected_actor: str | None, max_version: int | None
) -> Chunk:
    msg = _envelope(obj, _KINDS_CHUNK, spec.run_id, _CHUNK_FIELDS)
    _check_mac_field(msg)
    actor = _actor_id(msg[F_ACTOR_ID], expected_actor)
    seq = _int(msg, F_SEQ)
    if not 0 <= seq <= MAX_INT64:
        raise WireError(R_SEQ, f"seq {seq} out of range")
    version = _policy_version(
        _int(msg, F_POLICY_VERSION),
        spec.max_policy_version if max_version is None else max_version,
    )
    mb, max_abs = spec.max_bytes, spec.max_abs

    def arr(field: str, allowed: Mapping[str, np.dtype[Any]]) -> np.ndarray:
        return _dec_array(msg[field], field, allowed, mb)

    # T and V come from the rewards; every other array is checked against them.
    rewards = arr(F_REWARDS, FLOAT_DTYPES)
    if rewards.ndim != 2:
        raise WireError(R_SHAPE, f"{F_REWARDS} must be [T, V]")
    t_len, v_len = rewards.shape
    if not (1 <= t_len <= spec.max_steps and 1 <= v_len <= spec.max_envs):
        raise WireError(
            R_SHAPE, f"T={t_len}, V={v_len} outside [1, {spec.max_steps}] x [1, {spec.max_envs}]"
        )
    tv = (t_len, v_len)
    obs_item = spec.obs_item_shape
    obs_dtypes = UINT8_DTYPES if spec.image else FLOAT_DTYPES

    def observations(field: str, shape: tuple[int, ...]) -> np.ndarray:
        a = arr(field, obs_dtypes)
        _expect_shape(a, field, shape)
        if not spec.image:  # uint8 pixels are bounded by their type
            _check_finite(a, field, max_abs)
        return a

    env_ids = arr(F_ENV_IDS, INT_DTYPES)
    _expect_shape(env_ids, F_ENV_IDS, (v_len,))
    if int(env_ids.min()) < 0 or np.unique(env_ids).size != v_len:
        raise WireError(R_ENV_IDS, "env_ids must be unique and non-negative")

    floats: list[tuple[str, tuple[int, ...]]] = [
        (F_LOGP, tv),
        (F_DIST_PARAMS, (*tv, spec.dist_param_dim)),
        (F_VALUES, tv),
        (F_BOOTSTRAP_VALUES, (v_len,)),
    ]
    out: dict[str, np.ndarray] = {
        F_REWARDS: rewards,
        F_OBS: observations(F_OBS, (*tv, *obs_item)),
        F_BOOTSTRAP_OBS: observations(F_BOOTSTRAP_OBS, (v_len, *obs_item)),
    }
    _check_finite(rewards, F_REWARDS, max_abs)
    for field, shape in floats:
        a = arr(field, FLOAT_DTYPES)
        _expect_shape(a, field, shape)
        _check_finite(a, field, max_abs)
        out[field] = a

    if spec.action_kind == ACTION_BOX:
        actions = arr(F_ACTIONS, FLOAT_DTYPES)
        _expect_shape(actions, F_ACTIONS, (*tv, spec.act_dim))
        _check_finite(actions, F_ACTIONS, max_abs)
    else:
        actions = arr(F_ACTIONS, INT_DTYPES)
        _expect_shape(actions, F_ACTIONS, tv)
        _check_range(actions, 0, spec.n_actions, R_INDEX, F_ACTIONS)

    terminated = arr(F_TERMINATED, BOOL_DTYPES)
    _expect_shape(terminated, F_TERMINATED, tv)
    truncated = arr(F_TRUNCATED, BOOL_DTYPES)
    _expect_shape(truncated, F_TRUNCATED, tv)

    # truncation bootstrap records: K of them, one per truncated step
    final_index = arr(F_FINAL_INDEX, INT_DTYPES)
    final_obs = arr(F_FINAL_OBS, obs_dtypes)
    final_values = arr(F_FINAL_VALUES, FLOAT_DTYPES)
    if final_index.ndim != 1 or final_values.ndim != 1 or final_obs.ndim != 1 + len(obs_item):
        raise WireError(R_SHAPE, "final_index/final_values must be [K], final_obs [K, *obs]")
    k = final_index.shape[0]
    if final_obs.shape[0] != k or final_values.shape[0] != k:
        raise WireError(R_LENGTH, "final_index, final_obs, final_values disagree on K")
    _expect_shape(final_obs, F_FINAL_OBS, (k, *obs_item))
    if not spec.image:
        _check_finite(final_obs, F_FINAL_OBS, max_abs)
    _check_finite(final_values, F_FINAL_VALUES, max_abs)
    n_trunc = int(np.count_nonzero(truncated))
    if k:
        _check_range(final_index, 0, t_len * v_len, R_INDEX, F_FINAL_INDEX)
        if np.unique(final_index).size != k:
            raise WireError(R_INDEX, "final_index has duplicates")
        if not truncated.reshape(-1)[final_index].all():
            raise WireError(R_INDEX, "final_index points at a step that is not truncated")
    if k != n_trunc:
        raise WireError(R_INDEX, f"{n_trunc} truncated steps but {k} final observations")

    # finished episodes: one record per step with terminated | truncated
    ep_returns = arr(F_EPISODE_RETURNS, FLOAT_DTYPES)
    ep_lengths = arr(F_EPISODE_LENGTHS, INT_DTYPES)
    ep_end_t = arr(F_EPISODE_END_T, INT_DTYPES)
    if ep_returns.ndim != 1 or ep_lengths.ndim != 1 or ep_end_t.ndim != 1:
        raise WireError(R_SHAPE, "episode arrays must be 1-D")
    n_ep = ep_returns.shape[0]
    if ep_lengths.shape[0] != n_ep or ep_end_t.shape[0] != n_ep:
        raise WireError(R_LENGTH, "episode arrays disagree on E")
    _check_range(ep_end_t, 0, t_len, R_INDEX, F_EPISODE_END_T)
    _check_range(ep_lengths, 1, MAX_EPISODE_LENGTH + 1, R_EPISODE, F_EPISODE_LENGTHS)
    if n_ep:
        if not np.isfinite(ep_returns).all():
            raise WireError(R_NON_FINITE, f"{F_EPISODE_RETURNS} has NaN or Inf")
        if (np.abs(ep_returns) > max_abs * ep_lengths).any():
            raise WireError(R_MAGNITUDE, f"{F_EPISODE_RETURNS} exceeds max_abs * length")
    done = terminated | truncated
    done_per_t = np.count_nonzero(done, axis=1)
    ends_per_t = np.bincount(ep_end_t.astype(np.intp), minlength=t_len)
    if spec.game_episodes:
        # a life lost terminates a step without ending the game: at most one record per end
        if (ends_per_t > done_per_t).any():
            raise WireError(R_EPISODE, "more episode records than terminated|truncated steps")
    elif n_ep != int(done_per_t.sum()) or not np.array_equal(ends_per_t, done_per_t):
        raise WireError(R_EPISODE, "episode_end_t does not match the terminated|truncated steps")

    valid = arr(F_VALID, BOOL_DTYPES)
    _expect_shape(valid, F_VALID, tv)
    _check_mask(valid, done)
    env_errors = _env_errors(msg[F_ENV_ERRORS], t_len * v_len)

    return Chunk(
        run_id=spec.run_id,
        actor_id=actor,
        seq=seq,
        policy_version=version,
        env_ids=env_ids,
        obs=out[F_OBS],
        actions=actions,
        logp=out[F_LOGP],
        dist_params=out[F_DIST_PARAMS],
        values=out[F_VALUES],
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        final_index=final_index,
        final_obs=final_obs,
        final_values=final_values,
        bootstrap_obs=out[F_BOOTSTRAP_OBS],
        bootstrap_values=out[F_BOOTSTRAP_VALUES],
        episode_returns=ep_returns,
        episode_lengths=ep_lengths,
        episode_end_t=ep_end_t,
        valid=valid,
        env_errors=env_errors,
    )


def _check_mask(valid: np.ndarray, done: np.ndarray) -> None:
    """Invalid samples are whole broken episodes: no done flag on an invalid step, and a run of
    invalid steps starts at t = 0 or right after a done step (so no valid sample's GAE chain can
    reach into discarded data)."""
    if valid.all():
        return
    invalid = ~valid
    if (invalid & done).any():
        raise WireError(R_MASK, "a terminated/truncated step is marked invalid")
    if (invalid[1:] & valid[:-1] & ~done[:-1]).any():
        raise WireError(R_MASK, "an invalid run does not start an episode")


def _env_errors(value: Any, bound: int) -> dict[str, int]:
    if type(value) is not dict:
        raise WireError(R_TYPE, f"{F_ENV_ERRORS} must be a map")
    out: dict[str, int] = {}
    for reason, n in value.items():
        if reason not in _ENV_ERROR_SET:
            raise WireError(R_TYPE, f"{F_ENV_ERRORS} key {_short(reason)} is not a known reason")
        if type(n) is not int:
            raise WireError(R_TYPE, f"{F_ENV_ERRORS} counts must be ints")
        if not 0 <= n <= bound:
            raise WireError(R_MAGNITUDE, f"{F_ENV_ERRORS}[{reason}] = {n} outside [0, T*V]")
        out[reason] = n
    return out


# ------------------------------------------------------------------------------------------------
# Weights decoding
# ------------------------------------------------------------------------------------------------

_WEIGHTS_FIELDS: Final = frozenset(
    {
        F_KIND,
        F_SCHEMA,
        F_RUN_ID,
        F_POLICY_VERSION,
        F_STATE,
        F_OBS_NORM,
        F_SURROGATE,
        F_SURROGATE_PARAMS,
        F_MODE,
        F_MAC,
    }
)
_KINDS_WEIGHTS: Final = frozenset({KIND_WEIGHTS})


def decode_weights(
    data: bytes | bytearray | memoryview,
    *,
    run_id: str,
    max_bytes: int,
    key: bytes | None,
    max_policy_version: int | None = None,
    copy: bool = False,
) -> WeightsMessage:
    """Decode and validate a weights broadcast; raise :class:`WireError` on any violation.

    ``key``: the run key; the mac is verified (constant time) before anything else is decoded.
    ``None`` skips the check, for observers that never act on the weights (a dashboard, a
    test); an actor always passes its key. Arrays are read-only views unless ``copy=True``
    (then writable, e.g. for ``torch.from_numpy``). Every array must be finite; names are
    non-empty strs.
    """
    if len(data) > max_bytes:
        raise WireError(R_TOO_LARGE, f"{len(data)} bytes > {max_bytes}")
    _verify(data, key, "weights")
    obj = _unpack(
        data,
        max_bytes=max_bytes,
        max_map_len=MAX_WEIGHTS_MAP_LEN,
        max_array_len=MAX_NDIM,
        depth=WEIGHTS_DEPTH,
    )
    return _guarded(_validate_weights, obj, run_id, max_bytes, max_policy_version, copy)


def _array_dict(
    value: Any, field: str, allowed: Mapping[str, np.dtype[Any]], max_bytes: int, copy: bool
) -> dict[str, np.ndarray]:
    if type(value) is not dict:
        raise WireError(R_TYPE, f"{field} must be a map")
    out: dict[str, np.ndarray] = {}
    for name, item in value.items():
        if not name:
            raise WireError(R_TYPE, f"{field} has an empty name")
        a = _dec_array(item, field, allowed, max_bytes)
        if a.dtype.kind == "f" and a.size and not np.isfinite(a).all():
            raise WireError(R_NON_FINITE, f"{field}[{_short(name)}] has NaN or Inf")
        out[name] = np.array(a) if copy else a
    return out


def _validate_weights(
    obj: Any, run_id: str, max_bytes: int, max_version: int | None, copy: bool
) -> WeightsMessage:
    msg = _envelope(obj, _KINDS_WEIGHTS, run_id, _WEIGHTS_FIELDS)
    _check_mac_field(msg)
    version = _policy_version(_int(msg, F_POLICY_VERSION), max_version)
    state = _array_dict(msg[F_STATE], F_STATE, FLOAT_DTYPES, max_bytes, copy)
    obs_norm = _array_dict(msg[F_OBS_NORM], F_OBS_NORM, _NUM_DTYPES, max_bytes, copy)
    surrogate, mode = msg[F_SURROGATE], msg[F_MODE]
    for field, name in ((F_SURROGATE, surrogate), (F_MODE, mode)):
        if type(name) is not str or _NAME_RE.fullmatch(name) is None:
            raise WireError(R_TYPE, f"{field} must be a name matching [A-Za-z0-9_.:-]{{1,128}}")
    raw_params = msg[F_SURROGATE_PARAMS]
    if type(raw_params) is not dict:
        raise WireError(R_TYPE, f"{F_SURROGATE_PARAMS} must be a map")
    params: dict[str, float] = {}
    for name, value in raw_params.items():
        if not name or type(value) not in (float, int):
            raise WireError(R_TYPE, f"{F_SURROGATE_PARAMS} must map names to numbers")
        number = float(value)
        if not math.isfinite(number):
            raise WireError(R_NON_FINITE, f"{F_SURROGATE_PARAMS} has NaN or Inf")
        params[name] = number
    return WeightsMessage(
        run_id=run_id,
        policy_version=version,
        state=state,
        obs_norm=obs_norm,
        surrogate=surrogate,
        surrogate_params=params,
        mode=mode,
    )


# ------------------------------------------------------------------------------------------------
# Control decoding
# ------------------------------------------------------------------------------------------------

_CONTROL_FIELDS: Final = frozenset(
    {F_KIND, F_SCHEMA, F_RUN_ID, F_ACTOR_ID, F_PID, F_POLICY_VERSION, F_TIME, F_MAC}
)


def decode_control(
    data: bytes | bytearray | memoryview,
    *,
    run_id: str,
    max_bytes: int = MAX_CONTROL_BYTES,
    max_policy_version: int | None = None,
    actor_id: str | None = None,
    key: bytes | None = None,
) -> ControlMessage:
    """Decode and validate a hello/heartbeat; raise :class:`WireError` on any violation.
    ``key``: the sender's key; its mac is verified first (None: not checked)."""
    if len(data) > max_bytes:
        raise WireError(R_TOO_LARGE, f"{len(data)} bytes > {max_bytes}")
    _verify(data, key, "control message")
    obj = _unpack(
        data, max_bytes=max_bytes, max_map_len=MAX_CONTROL_MAP_LEN, max_array_len=0, depth=1
    )
    return _guarded(_validate_control, obj, run_id, max_policy_version, actor_id)


def _validate_control(
    obj: Any, run_id: str, max_policy_version: int | None, actor_id: str | None
) -> ControlMessage:
    msg = _envelope(obj, CONTROL_KINDS, run_id, _CONTROL_FIELDS)
    _check_mac_field(msg)
    actor = _actor_id(msg[F_ACTOR_ID], actor_id)
    pid = _int(msg, F_PID)
    if not 0 <= pid <= MAX_PID:
        raise WireError(R_MAGNITUDE, f"pid {pid} out of range")
    version = _policy_version(
        _int(msg, F_POLICY_VERSION), max_policy_version, minimum=NO_POLICY_VERSION
    )
    raw_time = msg[F_TIME]
    if type(raw_time) not in (float, int):
        raise WireError(R_TYPE, f"{F_TIME} must be a number")
    when = float(raw_time)
    if not math.isfinite(when):
        raise WireError(R_NON_FINITE, f"{F_TIME} is not finite")
    if not 0.0 <= when <= MAX_TIME:
        raise WireError(R_MAGNITUDE, f"{F_TIME} out of range")
    return ControlMessage(msg[F_KIND], run_id, actor, pid, version, when)


# ------------------------------------------------------------------------------------------------
# Sequence tracking
# ------------------------------------------------------------------------------------------------


class SequenceTracker:
    """Per-actor replay detection for the learner (not thread-safe; use one per consumer).

    ``check(actor_id, seq)`` accepts a seq strictly greater than the last one accepted for that
    actor (the first seq of an actor is always accepted), counts skipped numbers in ``gaps``
    (dropped chunks are tolerated), and raises ``WireError(reason="replay")`` otherwise, without
    changing any state. At most ``max_actors`` actors are remembered (least recently seen are
    evicted; an evicted actor's next chunk is accepted as a first one).
    """

    def __init__(self, max_actors: int = 4096) -> None:
        if max_actors < 1:
            raise ValueError("max_actors must be >= 1")
        self.max_actors = max_actors
        self._last: OrderedDict[str, int] = OrderedDict()
        #: total sequence numbers skipped (dropped or never delivered chunks), all actors
        self.gaps = 0
        #: chunks refused as replays
        self.replays = 0
        #: actors evicted by the LRU bound
        self.evictions = 0

    def check(self, actor_id: str, seq: int) -> None:
        """Accept ``seq`` from ``actor_id`` or raise ``WireError`` with reason ``"replay"``."""
        last = self._last.get(actor_id)
        if last is not None:
            if seq <= last:
                self.replays += 1
                raise WireError(R_REPLAY, f"seq {seq} <= last seen {last}")
            self.gaps += seq - last - 1
            self._last.move_to_end(actor_id)
        elif len(self._last) >= self.max_actors:
            self._last.popitem(last=False)
            self.evictions += 1
        self._last[actor_id] = seq

    def last(self, actor_id: str) -> int | None:
        """The last accepted seq of ``actor_id`` (None if unknown or evicted)."""
        return self._last.get(actor_id)

    def forget(self, actor_id: str) -> None:
        """Drop an actor (e.g. after the learner declared it dead)."""
        self._last.pop(actor_id, None)

    def __len__(self) -> int:
        return len(self._last)
