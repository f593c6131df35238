"""One source for every setting: a frozen dataclass whose fields carry a one-line doc.

A field made with :func:`setting` gets, from this module alone, a ``--flag`` (help = its doc),
an environment variable ``TRULYPPO_<FLAG>`` and a YAML key (its name), with the precedence
defaults < YAML < environment < flags. Used by ``TrainConfig``, ``RuntimeOptions`` and the
standalone actor's options, so the three cannot drift apart.

A *secret* field (a password, a key) has a doc and a file flag (``--x-file``, read by the
command) and no value flag, no environment form here and no YAML key: a secret on a command line
is visible in ``ps``, and in a YAML file it would be copied around with the config.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, Field, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from trulyppo.errors import ConfigError

ENV_PREFIX = "TRULYPPO_"
#: the mapping of RuntimeOptions values inside the ``--config`` YAML (``runtime`` is a
#: TrainConfig field, so the section has the class's name)
RUNTIME_SECTION = "runtime_options"
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
#: annotation (as written, ``from __future__ import annotations``) -> kind of value
_KINDS = {
    "int": "int",
    "float": "float",
    "bool": "bool",
    "str": "str",
    "tuple[int, ...]": "ints",
    "tuple[str, ...]": "strs",
}


def setting(
    default: Any,
    doc: str,
    *,
    flag: str | None = None,
    dest: str | None = None,
    aliases: tuple[str, ...] = (),
    metavar: str | None = None,
    group: str = "",
    scale: float | None = None,
    unit: str = "",
    secret_file_flag: str | None = None,
    derived: bool = False,
) -> Any:
    """A documented dataclass field. ``flag`` defaults to ``--<name-with-dashes>`` and
    ``dest`` (its attribute in the parsed namespace) to the flag's name; ``scale``:
    the flag and the environment take the value in ``unit`` (field = round(value * scale));
    ``secret_file_flag``: a secret, given only as a file; ``derived``: set by the command."""
    meta = {
        "doc": doc,
        "flag": flag,
        "dest": dest,
        "aliases": aliases,
        "metavar": metavar,
        "group": group,
        "scale": scale,
        "unit": unit,
        "secret_file_flag": secret_file_flag,
        "derived": derived,
    }
    shown = secret_file_flag is None  # a secret never appears in a repr (logs, tracebacks)
    if default is MISSING:
        return field(metadata=meta, repr=shown)
    if isinstance(default, dict | list):
        return field(default_factory=lambda: type(default)(default), metadata=meta, repr=shown)
    return field(default=default, metadata=meta, repr=shown)


@dataclass(frozen=True)
class Spec:
    """How one field appears as a flag, an environment variable and a YAML key."""

    name: str
    doc: str
    kind: str  # int, float, bool, str, ints, strs; "" for anything else (no generated flag)
    optional: bool
    flag: str
    dest: str
    aliases: tuple[str, ...]
    metavar: str | None
    group: str
    scale: float | None
    unit: str
    default: Any
    secret_file_flag: str | None
    derived: bool

    @property
    def env(self) -> str:
        return ENV_PREFIX + self.flag.lstrip("-").replace("-", "_").upper()

    @property
    def required(self) -> bool:
        return self.default is MISSING

    @property
    def is_setting(self) -> bool:
        """A plain setting: flag, environment variable and YAML key."""
        return self.secret_file_flag is None and not self.derived and self.kind != ""


def _kind(annotation: Any) -> tuple[str, bool]:
    text = str(annotation).replace("Optional[", "").strip()
    optional = text.endswith(" | None")
    return _KINDS.get(text.removesuffix(" | None"), ""), optional


def _default(f: Field[Any]) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def specs(cls: type) -> list[Spec]:
    """The :class:`Spec` of every field of ``cls``, in declaration order."""
    out = []
    for f in fields(cls):
        kind, optional = _kind(f.type)
        m = f.metadata
        flag = m.get("flag") or "--" + f.name.replace("_", "-")
        out.append(
            Spec(
                name=f.name,
                doc=m.get("doc", ""),
                kind=kind,
                optional=optional,
                flag=flag,
                dest=m.get("dest") or flag.lstrip("-").replace("-", "_"),
                aliases=tuple(m.get("aliases", ())),
                metavar=m.get("metavar"),
                group=m.get("group", ""),
                scale=m.get("scale"),
                unit=m.get("unit", ""),
                default=_default(f),
                secret_file_flag=m.get("secret_file_flag"),
                derived=bool(m.get("derived", False)),
            )
        )
    return out


def spec_of(cls: type, name: str) -> Spec:
    return next(s for s in specs(cls) if s.name == name)


# --- text (a flag or an environment variable) -> value ----------------------------------------
def parse_text(spec: Spec, raw: str) -> Any:
    """A flag's or environment variable's text as the field's value (ValueError if it is not);
    a list kind is comma-separated, a scaled one is in the flag's unit."""
    text = raw.strip()
    if spec.scale is not None:
        return round(float(text) * spec.scale)
    if spec.kind == "bool":
        if text.lower() not in _TRUE + _FALSE:
            raise ValueError(raw)
        return text.lower() in _TRUE
    if spec.kind == "int":
        return int(text)
    if spec.kind == "float":
        return float(text)
    if spec.kind in ("ints", "strs"):
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if not parts:
            raise ValueError(raw)
        return tuple(int(p) for p in parts) if spec.kind == "ints" else tuple(parts)
    return raw


def _flag_type(spec: Spec) -> Any:
    """argparse ``type=`` of a flag: a bad value is argparse's one-line usage error."""

    def convert(raw: str) -> Any:
        try:
            if spec.scale is not None:
                return float(raw)  # stays in the flag's unit; :func:`from_namespace` scales
            if spec.kind == "strs":
                return raw
            return parse_text(spec, raw)
        except ValueError:
            what = "comma-separated integers" if spec.kind == "ints" else f"a valid {spec.kind}"
            raise argparse.ArgumentTypeError(f"expected {what}, got {raw!r}") from None

    convert.__name__ = spec.kind  # argparse names the type in its messages
    return convert


def add_flags(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    skip: Iterable[str] = (),
    groups: Mapping[str, str] | None = None,
    show_defaults: bool = True,
) -> None:
    """A flag for every setting of ``cls`` (argparse default None: unset, so the layers below
    show through) and a file flag for every secret, in argument groups by ``group``."""
    made: dict[str, argparse._ArgumentGroup] = {}

    def group_of(key: str) -> Any:
        if not key:
            return parser
        if key not in made:
            made[key] = parser.add_argument_group((groups or {}).get(key, key))
        return made[key]

    for s in specs(cls):
        if s.name in skip or s.derived:
            continue
        g = group_of(s.group)
        if s.secret_file_flag is not None:
            g.add_argument(s.secret_file_flag, default=None, metavar="FILE", help=s.doc)
            continue
        if s.kind == "":
            continue
        g.add_argument(s.flag, *s.aliases, **_argparse_kw(s, show_defaults))


def _argparse_kw(s: Spec, show_defaults: bool) -> dict[str, Any]:
    kw: dict[str, Any] = {"dest": s.dest, "default": None, "help": s.doc}
    if s.metavar:
        kw["metavar"] = s.metavar
    if s.kind == "bool":
        kw["action"] = argparse.BooleanOptionalAction
    elif s.kind == "strs":
        kw["action"] = "append"
        kw["type"] = _flag_type(s)
        kw["help"] += "; repeatable"
    else:
        kw["type"] = _flag_type(s)
        if s.kind == "ints":
            kw["help"] += " (comma-separated, e.g. 64,64)"
    if s.required:
        kw["help"] += f" (required; or ${s.env})"
    elif show_defaults:
        kw["help"] += f" (default: {_shown(s)}; ${s.env})"
    return kw


def _shown(s: Spec) -> str:
    d = s.default
    if s.scale is not None and isinstance(d, int | float):
        return f"{d / s.scale:g} {s.unit}".strip()
    if isinstance(d, tuple):
        return ",".join(map(str, d)) or "none"
    if isinstance(d, bool):
        return "on" if d else "off"
    return "none" if d is None else str(d)


# --- the layers ---------------------------------------------------------------------------------
def from_env(cls: type, environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Settings given as ``TRULYPPO_*`` variables (an empty one is unset); ConfigError for a
    value its flag would refuse."""
    environ = os.environ if environ is None else environ
    out: dict[str, Any] = {}
    for s in specs(cls):
        raw = environ.get(s.env)
        if not s.is_setting or raw in (None, ""):
            continue
        try:
            out[s.name] = parse_text(s, raw)
        except ValueError:
            raise ConfigError(
                f"environment variable {s.env}={raw!r} is not a valid "
                f"{'number' if s.scale else s.kind}"
            ) from None
    return out


def from_namespace(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """Settings given as flags (a flag left unset is absent)."""
    out: dict[str, Any] = {}
    for s in specs(cls):
        v = getattr(args, s.dest, None)
        if not s.is_setting or v is None:
            continue
        if s.kind == "strs":
            v = tuple(v)
        elif s.scale is not None:
            v = round(float(v) * s.scale)
        out[s.name] = v
    return out


def from_yaml(cls: type, data: Any, where: str) -> dict[str, Any]:
    """A YAML mapping of field names to values; unknown keys and secrets are refused."""
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a mapping of keys to values")
    by_name = {s.name: s for s in specs(cls)}
    known = sorted(n for n, s in by_name.items() if s.is_setting)
    for k in data:
        s = by_name.get(k)
        if s is not None and s.secret_file_flag is not None:
            raise ConfigError(f"{where}: {k} is a secret; give it with {s.secret_file_flag}")
        if k not in known:
            raise ConfigError(f"unknown {where} keys [{k!r}]; valid keys: {known}")
    out = {}
    for k, v in data.items():
        s = by_name[k]
        if s.kind == "strs" and isinstance(v, str):
            v = (v,)
        elif s.kind in ("ints", "strs") and isinstance(v, list):
            v = tuple(v)
        elif s.kind == "float" and isinstance(v, str):
            # YAML 1.1 reads "3e-4" as a string
            try:
                v = float(v)
            except ValueError:
                raise ConfigError(f"{k} must be a finite number, got {v!r}") from None
        out[k] = v
    return out


def read_yaml(path: Path) -> dict[str, Any]:
    """The mapping in a YAML file (empty: {}); a one-line ConfigError if it is not one."""
    try:
        loaded = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {e}") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, Mapping):
        raise ConfigError(f"config file {path} must hold a mapping of keys to values")
    return dict(loaded)


_ALL_KINDS = ("int", "float", "bool", "str", "ints", "strs")


def check_types(obj: Any, kinds: Iterable[str] = _ALL_KINDS) -> None:
    """ConfigError unless every field of one of ``kinds`` holds one (None where optional): the
    YAML and Python layers are not type-checked by argparse."""
    kinds = set(kinds)
    for s in specs(type(obj)):
        v = getattr(obj, s.name)
        if s.kind not in kinds or (s.optional and v is None):
            continue
        if s.kind in ("int", "float") and isinstance(v, bool):
            raise ConfigError(f"{s.name} must be a number, got {v!r}")
        if s.kind == "int" and not isinstance(v, int):
            raise ConfigError(f"{s.name} must be an integer, got {v!r}")
        if s.kind == "float" and not (isinstance(v, int | float) and math.isfinite(v)):
            raise ConfigError(f"{s.name} must be a finite number, got {v!r}")
        if s.kind == "bool" and not isinstance(v, bool):
            raise ConfigError(f"{s.name} must be true or false, got {v!r}")
        if s.kind == "str" and not isinstance(v, str):
            raise ConfigError(f"{s.name} must be a string, got {v!r}")
        if s.kind in ("ints", "strs"):
            item = int if s.kind == "ints" else str
            if not isinstance(v, tuple) or any(
                isinstance(x, bool) or not isinstance(x, item) for x in v
            ):
                raise ConfigError(f"{s.name} must be a list of {item.__name__}s, got {v!r}")


def write_back(obj: Any, args: argparse.Namespace) -> None:
    """Put the resolved settings of ``obj`` into the flags' places in ``args`` (lists for
    repeatable flags, the flag's unit for scaled ones), so code reading ``args`` sees them."""
    write_values(type(obj), {s.name: getattr(obj, s.name) for s in specs(type(obj))}, args)


def write_values(cls: type, values: Mapping[str, Any], args: argparse.Namespace) -> None:
    """:func:`write_back` of some settings of ``cls`` (field name -> value)."""
    for s in specs(cls):
        if not s.is_setting or s.name not in values:
            continue
        v = values[s.name]
        if s.kind == "strs":
            v = list(v)
        elif s.scale is not None:
            v = v / s.scale
        setattr(args, s.dest, v)


def require(cls: type, values: Mapping[str, Any]) -> None:
    """ConfigError naming the flag (and variable) of the first required setting not given."""
    for s in specs(cls):
        if s.required and s.name not in values:
            raise ConfigError(f"{s.flag} is required (or ${s.env}): {s.doc}")
