"""Helpers for the deploy tests: read docker-compose.yml, .env.example, the Dockerfile and
.dockerignore the way Docker does (the parts the project uses), without a Docker engine."""

from __future__ import annotations

import re
import shlex
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / ".env.example"
DOCKERFILE = ROOT / "deploy" / "compose" / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
PYPROJECT = ROOT / "pyproject.toml"
KUBERAY = ROOT / "deploy" / "kuberay"
ZENOH_DIR = ROOT / "deploy" / "zenoh"

#: the image every Ray node, the submitter and the init job run
TRULYPPO_IMAGE_PREFIX = "trulyppo:"


# ------------------------------------------------------------------------------ env files
def read_env_file(path: Path = ENV_EXAMPLE) -> dict[str, str]:
    """``KEY=VALUE`` lines (comments, blank lines skipped; optional surrounding quotes)."""
    out: dict[str, str] = {}
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}:{n}: not KEY=VALUE: {raw!r}"
        key = key.strip()
        assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key), f"{path.name}:{n}: bad key {key!r}"
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        out[key] = value
    return out


# --------------------------------------------------------------------- compose interpolation
#: ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?err}, ${VAR?err}, $VAR, and $$ (a literal $)
VAR_RE = re.compile(
    r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
    r"|\$(?P<bare>[A-Za-z_][A-Za-z0-9_]*)"
)


class MissingVariable(KeyError):
    """A ``${VAR:?message}`` whose variable is unset or empty."""


@dataclass(frozen=True)
class VarUse:
    name: str
    op: str | None  # None, ":-", "-", ":?", "?"
    arg: str


def variables_in(text: str) -> list[VarUse]:
    out = []
    for m in VAR_RE.finditer(text):
        if m.group(0) == "$$":
            continue
        name = m.group("name") or m.group("bare")
        out.append(VarUse(name, m.group("op"), m.group("arg") or ""))
    return out


def interpolate(text: str, env: Mapping[str, str]) -> str:
    """Compose's interpolation of one string."""

    def sub(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group("name") or m.group("bare")
        op, arg = m.group("op"), m.group("arg") or ""
        value = env.get(name)
        if op == ":-":
            return value if value else arg
        if op == "-":
            return arg if value is None else value
        if op in (":?", "?") and (value is None or (op == ":?" and not value)):
            raise MissingVariable(f"{name}: {arg}")
        return value or ""

    return VAR_RE.sub(sub, text)


def walk_strings(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
    elif isinstance(node, Mapping):
        for v in node.values():
            yield from walk_strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from walk_strings(v)


def interpolate_tree(node: Any, env: Mapping[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, Mapping):
        return {k: interpolate_tree(v, env) for k, v in node.items()}
    if isinstance(node, list):
        return [interpolate_tree(v, env) for v in node]
    return node


def load_compose_raw() -> dict[str, Any]:
    with COMPOSE_FILE.open() as f:
        data: dict[str, Any] = yaml.safe_load(f)
    return data


def load_compose(overrides: Mapping[str, str] | None = None) -> dict[str, Any]:
    """docker-compose.yml, interpolated with .env.example plus ``overrides``."""
    env = {**read_env_file(), **(overrides or {})}
    data: dict[str, Any] = interpolate_tree(load_compose_raw(), env)
    return data


# ------------------------------------------------------------------------------ services
def command_of(service: Mapping[str, Any]) -> list[str]:
    cmd = service.get("command")
    assert isinstance(cmd, list), f"command must be a list (exec form), got {cmd!r}"
    return [str(c) for c in cmd]


def is_trulyppo_image(service: Mapping[str, Any]) -> bool:
    return str(service.get("image", "")).startswith(TRULYPPO_IMAGE_PREFIX)


def flag_value(cmd: list[str], flag: str) -> str | None:
    """The value of ``--flag=value`` or ``--flag value`` in ``cmd`` (before any ``--``)."""
    for i, tok in enumerate(cmd):
        if tok == "--":
            break
        if tok.startswith(flag + "="):
            return tok.split("=", 1)[1]
        if tok == flag and i + 1 < len(cmd):
            return cmd[i + 1]
    return None


@dataclass(frozen=True)
class Mount:
    source: str
    target: str
    kind: str  # "bind" or "volume"
    read_only: bool


def mounts_of(service: Mapping[str, Any]) -> list[Mount]:
    out = []
    for v in service.get("volumes", []):
        if isinstance(v, str):
            parts = v.split(":")
            src, dst = parts[0], parts[1]
            ro = len(parts) > 2 and "ro" in parts[2].split(",")
            kind = "bind" if src.startswith((".", "/", "~")) else "volume"
        else:
            src, dst = v["source"], v["target"]
            ro = bool(v.get("read_only", False))
            kind = v.get("type", "volume")
        out.append(Mount(src, dst, kind, ro))
    return out


def host_path_of(service: Mapping[str, Any], container_path: str) -> Path | None:
    """The repo file or directory a bind mount puts at ``container_path`` (None if none)."""
    best: tuple[int, Path] | None = None
    for m in mounts_of(service):
        if m.kind != "bind":
            continue
        tgt = m.target.rstrip("/")
        if container_path == tgt or container_path.startswith(tgt + "/"):
            rel = container_path[len(tgt) :].lstrip("/")
            path = (COMPOSE_FILE.parent / m.source / rel).resolve()
            if best is None or len(tgt) > best[0]:
                best = (len(tgt), path)
    return None if best is None else best[1]


@dataclass(frozen=True)
class Published:
    host_ip: str | None
    host_port: str
    container_port: int


def published_ports(service: Mapping[str, Any]) -> list[Published]:
    out = []
    for p in service.get("ports", []):
        if isinstance(p, Mapping):
            out.append(Published(p.get("host_ip"), str(p.get("published", "")), int(p["target"])))
            continue
        spec = str(p).split("/")[0]
        parts = spec.rsplit(":", 2)
        if len(parts) == 3:
            out.append(Published(parts[0].strip("[]"), parts[1], int(parts[2])))
        elif len(parts) == 2:
            out.append(Published(None, parts[0], int(parts[1])))
        else:
            out.append(Published(None, "", int(parts[0])))
    return out


# ------------------------------------------------------------------------------ Dockerfile
@dataclass(frozen=True)
class Instruction:
    op: str
    args: str
    stage: int


def dockerfile_instructions(path: Path = DOCKERFILE) -> list[Instruction]:
    """Instructions (continuation lines joined, comments dropped), each with its stage index."""
    out: list[Instruction] = []
    stage = -1
    buf = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        op, _, args = buf.strip().partition(" ")
        op = op.upper()
        if op == "FROM":
            stage += 1
        out.append(Instruction(op, " ".join(args.split()), stage))
        buf = ""
    return out


def build_args(instrs: list[Instruction]) -> dict[str, str]:
    """Global ARG defaults (before the first FROM)."""
    out = {}
    for ins in instrs:
        if ins.op == "ARG" and ins.stage == -1 and "=" in ins.args:
            k, v = ins.args.split("=", 1)
            out[k] = v
    return out


def run_commands(instrs: list[Instruction], stage: int | None = None) -> list[list[str]]:
    """Each RUN split into its ``&&``-joined commands, tokenised."""
    out = []
    for ins in instrs:
        if ins.op != "RUN" or (stage is not None and ins.stage != stage):
            continue
        for part in ins.args.split("&&"):
            out.append(shlex.split(part))
    return out


# ----------------------------------------------------------------------------- .dockerignore
def _pattern_regex(pattern: str) -> re.Pattern[str]:
    """Docker's .dockerignore glob (Go filepath.Match plus ``**``) as a regex."""
    i, out = 0, ""
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out += "(?:.*/)?"
            i += 3
        elif pattern.startswith("**", i):
            out += ".*"
            i += 2
        elif c == "*":
            out += "[^/]*"
            i += 1
        elif c == "?":
            out += "[^/]"
            i += 1
        else:
            j = pattern.find("]", i + 1) if c == "[" else -1
            if j > i + 1:  # a character class, [abc] or [^abc] / [!abc]
                body = pattern[i + 1 : j]
                if body[0] in "!^":
                    body = "^" + body[1:]
                out += "[" + body.replace("\\", "\\\\") + "]"
                i = j + 1
            else:
                out += re.escape(c)
                i += 1
    return re.compile(out)


def dockerignore_rules(path: Path = DOCKERIGNORE) -> list[tuple[bool, re.Pattern[str]]]:
    rules = []
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pat = line[1:].strip() if negate else line
        pat = pat.strip("/") if pat not in ("/",) else pat
        pat = re.sub(r"^\./", "", pat)
        rules.append((negate, _pattern_regex(pat)))
    return rules


def included_in_context(rel: str, rules: list[tuple[bool, re.Pattern[str]]]) -> bool:
    """Whether ``rel`` (a path relative to the context) reaches the build (last match wins; a
    pattern matching a parent directory matches everything below it)."""
    parts = rel.strip("/").split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    keep = True
    for negate, rx in rules:
        if any(rx.fullmatch(p) for p in prefixes):
            keep = negate
    return keep


def context_files(context: Path, rel_source: str) -> list[Path]:
    """The files under ``rel_source`` in ``context`` that .dockerignore lets through."""
    rules = dockerignore_rules()
    base = context / rel_source
    cands = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
    return [p for p in cands if included_in_context(p.relative_to(context).as_posix(), rules)]


# ------------------------------------------------------------------------------ pyproject
def pyproject_pins() -> dict[str, str]:
    """``name -> version`` for every ``name==version`` dependency in pyproject.toml."""
    import tomllib

    data = tomllib.loads(PYPROJECT.read_text())
    pins = {}
    for dep in data["project"]["dependencies"]:
        m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)(?:\[[^\]]*\])?\s*==\s*([^;\s]+)\s*", dep)
        if m:
            pins[m.group(1).lower()] = m.group(2)
    return pins


def project_version() -> str:
    import tomllib

    return str(tomllib.loads(PYPROJECT.read_text())["project"]["version"])


def image_tag(ref: str) -> tuple[str, str | None, str | None]:
    """(repository, tag, digest) of an image reference."""
    digest = None
    if "@" in ref:
        ref, digest = ref.split("@", 1)
    repo, tag = ref, None
    last = ref.rsplit("/", 1)[-1]
    if ":" in last:
        repo, tag = ref.rsplit(":", 1)
    return repo, tag, digest


# ------------------------------------------------------------------------- zenohd -> local
#: zenohd flags the router service may use (zenohd/src/main.rs, eclipse-zenoh 1.x)
ZENOHD_FLAGS = {
    "-c": "config",
    "--config": "config",
    "-l": "listen",
    "--listen": "listen",
    "-e": "connect",
    "--connect": "connect",
    "--cfg": "cfg",
    "--adminspace-permissions": "adminspace",
    "--no-multicast-scouting": None,
    "--no-timestamp": None,
}
ADMINSPACE = {"r": (True, False), "w": (False, True), "rw": (True, True), "none": (False, False)}


def zenohd_args(cmd: list[str]) -> list[tuple[str, str | None]]:
    """``(flag, value)`` pairs of a zenohd command line (AssertionError on an unknown flag)."""
    out: list[tuple[str, str | None]] = []
    i = 0
    while i < len(cmd):
        tok = cmd[i]
        flag, eq, val = tok.partition("=")
        assert flag in ZENOHD_FLAGS, f"zenohd flag {flag!r} not known to the tests"
        if ZENOHD_FLAGS[flag] is None:
            out.append((flag, None))
        elif eq:
            out.append((flag, val))
        else:
            i += 1
            out.append((flag, cmd[i]))
        i += 1
    return out


def zenohd_config(service: Mapping[str, Any], path_map: Mapping[str, str] | None = None) -> Any:
    """The ``zenoh.Config`` zenohd would build from this service's command, the way
    zenohd's ``config_from_args`` does; container paths in values are replaced by
    ``path_map`` (container path -> local path)."""
    import json

    import zenoh

    path_map = dict(path_map or {})
    args = zenohd_args(command_of(service))

    def local(text: str) -> str:
        for cpath in sorted(path_map, key=len, reverse=True):
            text = text.replace(cpath, path_map[cpath])
        return text

    cfg_file = next((v for f, v in args if ZENOHD_FLAGS[f] == "config"), None)
    if cfg_file is not None:
        host = host_path_of(service, cfg_file)
        assert host is not None, f"{cfg_file} is not mounted into the router"
        config = zenoh.Config.from_json5(local(host.read_text()))
    else:
        config = zenoh.Config()
    if json.loads(config.get_json("mode")) is None:
        config.insert_json5("mode", '"router"')
    listen = [v for f, v in args if ZENOHD_FLAGS[f] == "listen"]
    connect = [v for f, v in args if ZENOHD_FLAGS[f] == "connect"]
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if any(f == "--no-multicast-scouting" for f, _ in args):
        config.insert_json5("scouting/multicast/enabled", "false")
    if any(f == "--no-timestamp" for f, _ in args):
        config.insert_json5("timestamping/enabled", "false")
    config.insert_json5("adminspace/enabled", "true")
    for f, v in args:
        if ZENOHD_FLAGS[f] == "adminspace":
            assert v in ADMINSPACE, f"--adminspace-permissions={v}"
            r, w = ADMINSPACE[v]
            config.insert_json5("adminspace/permissions", json.dumps({"read": r, "write": w}))
    for f, v in args:
        if ZENOHD_FLAGS[f] == "cfg":
            assert v is not None
            key, sep, value = v.partition(":")
            assert sep, f"--cfg needs KEY:VALUE, got {v!r}"
            assert key, f"--cfg needs KEY:VALUE, got {v!r}"
            config.insert_json5(key.strip("/"), local(value))
    return config
