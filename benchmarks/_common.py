"""Shared helpers of the benchmark scripts: statistics, alternation, tables, JSON, processes.

Import this module FIRST in a benchmark (before numpy/torch): it pins BLAS/OpenMP to one thread
per process, as the trulyppo processes are pinned, so every figure is a single-thread figure.

Also here: the machine-ceiling probes (Hopper-v5 ``env.step`` alone, one batched policy
forward, one 2048-sample update alone) that ``bench_train.py`` and ``bench_scaling.py`` print
beside their throughput, and ``ProcSampler``, the /proc RSS sampler of the learner process.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import contextlib  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator, Sequence  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, TypeVar  # noqa: E402

from trulyppo.ports import free_port  # noqa: E402  (one helper for every layer; C.free_port)
from trulyppo_learner.jsonl import read_records  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BENCH_DIR = Path(__file__).resolve().parent
T = TypeVar("T")

#: the paper's MuJoCo batch: 2 actors x 1 env x 1024 steps, 10 epochs x 32 minibatches of 64
PAPER_BATCH = 2048
CORES = os.cpu_count() or 1


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------
def median(xs: Sequence[float]) -> float:
    """Median ignoring NaN (NaN if nothing is left)."""
    vals = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return statistics.median(vals) if vals else math.nan


def percentile(xs: Sequence[float], q: float) -> float:
    """Linear-interpolated percentile, q in [0, 100] (NaN for an empty list)."""
    vals = sorted(float(x) for x in xs)
    if not vals:
        return math.nan
    k = (len(vals) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return vals[lo] + (vals[hi] - vals[lo]) * (k - lo)


def summary(xs: Sequence[float]) -> dict[str, Any]:
    """median / min / max / n and the raw samples (for the JSON output)."""
    vals = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return {
        "median": median(vals),
        "min": min(vals) if vals else math.nan,
        "max": max(vals) if vals else math.nan,
        "n": len(vals),
        "samples": vals,
    }


def ratio(a: float, b: float) -> float:
    """a / b, NaN when either is missing or b is 0."""
    if not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return math.nan
    return a / b


def verdict(value: float, target: float, higher_is_better: bool = True) -> str:
    if not math.isfinite(value):
        return "n/a"
    ok = value >= target if higher_is_better else value <= target
    return "MET" if ok else "NOT MET"


def alternate(cases: Sequence[T], repeats: int) -> Iterator[tuple[int, T]]:
    """Every case once per repeat, the order rotating each repeat (no case always runs first or
    always after the same neighbour): ``(repeat, case)``."""
    n = len(cases)
    for r in range(repeats):
        k = r % n if n else 0
        for case in list(cases[k:]) + list(cases[:k]):
            yield r, case


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
def fmt(v: Any, spec: str = ".0f", suffix: str = "") -> str:
    """A number for a table cell (``suffix`` appended), "n/a" for NaN, "-" for None."""
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "n/a"
        return format(v, spec) + suffix
    return str(v) + suffix


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], markdown: bool = False) -> str:
    """A fixed-width text table (first column left-aligned, the rest right-aligned), or the
    same as a Markdown table. Cells are printed with ``str``: format numbers before."""
    cells = [[str(c) for c in row] for row in rows]
    if markdown:
        out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
        out += ["| " + " | ".join(row) + " |" for row in cells]
        return "\n".join(out)
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]

    def line(row: Sequence[str]) -> str:
        parts = [row[0].ljust(widths[0])] + [
            c.rjust(w) for c, w in zip(row[1:], widths[1:], strict=True)
        ]
        return "  ".join(parts)

    head = line(list(headers))
    return "\n".join([head, "-" * len(head), *(line(r) for r in cells)])


def load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (math.nan, math.nan, math.nan)


def load_str() -> str:
    la = load_average()
    return f"load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {CORES} cores"


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def meta() -> dict[str, Any]:
    """Where and when: date, machine, versions, commit, load."""
    import numpy as np

    info: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "nproc": CORES,
        "machine": platform.machine(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "commit": git_commit(),
        "load_average": list(load_average()),
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        pass
    return info


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _jsonable(obj.item())
    return obj


def write_json(path: str | Path | None, obj: dict[str, Any]) -> None:
    """Write ``obj`` (plus ``meta()`` under "meta" unless present) as JSON; NaN -> null."""
    if not path:
        return
    data = dict(obj)
    data.setdefault("meta", meta())
    with open(path, "w") as f:
        json.dump(_jsonable(data), f, indent=2)
        f.write("\n")


def log(msg: str) -> None:
    """Progress line on stderr (the report itself goes to stdout)."""
    sys.stderr.write(f"[{time.strftime('%H:%M:%S')}] {msg}\n")
    sys.stderr.flush()


# --------------------------------------------------------------------------------------------
# processes
# --------------------------------------------------------------------------------------------
def proc_status_kb(pid: int, keys: Sequence[str] = ("VmRSS", "VmHWM")) -> dict[str, int]:
    """Fields of /proc/<pid>/status in kB ({} once the process is gone)."""
    out: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                name, _, rest = line.partition(":")
                if name in keys:
                    out[name] = int(rest.split()[0])
    except (OSError, ValueError):
        return {}
    return out


@dataclass
class ProcSampler:
    """Samples a process's VmRSS / VmHWM from /proc every ``period`` seconds in a thread, and
    every ``tree_period`` seconds the CPU time of its whole process tree and of the machine.

    ``peak_mb`` is the last VmHWM read (the kernel's high-water mark, so a peak between two
    samples is not missed, only one in the last ``period`` before exit). ``other_cores`` is
    the machine's busy time minus the tree's over the sampled span: what OTHER users kept
    busy meanwhile, in cores (processes of the tree that exit lose < ``tree_period`` each).
    """

    pid: int
    period: float = 0.5
    tree_period: float = 1.0
    samples: list[tuple[float, float]] = field(default_factory=list)  # (time.time(), RSS MB)
    peak_mb: float = math.nan
    tree_cpu_s: float = 0.0
    other_cores: float = math.nan
    #: (time.time(), CPU seconds of the tree so far) at every tree scan
    cpu_timeline: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._first: dict[int, float] = {}
        self._last: dict[int, float] = {}
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _scan_tree(self) -> None:
        for p in descendants(self.pid):
            c = cpu_seconds(p)
            if math.isfinite(c):
                self._first.setdefault(p, c)
                self._last[p] = c

    def _run(self) -> None:
        m0 = machine_cpu_seconds()[0]
        t0 = time.monotonic()
        next_tree = t0
        while True:
            st = proc_status_kb(self.pid)
            if st:
                if "VmRSS" in st:
                    self.samples.append((time.time(), st["VmRSS"] / 1024.0))
                if "VmHWM" in st:
                    self.peak_mb = st["VmHWM"] / 1024.0
            now = time.monotonic()
            if now >= next_tree:
                self._scan_tree()
                next_tree = now + self.tree_period
                self.tree_cpu_s = sum(self._last[p] - self._first[p] for p in self._last)
                self.cpu_timeline.append((time.time(), self.tree_cpu_s))
                busy = machine_cpu_seconds()[0] - m0
                if now > t0:
                    self.other_cores = max(0.0, busy - self.tree_cpu_s) / (now - t0)
            if self._stop.wait(self.period):
                return

    def stop(self) -> None:
        self._stop.set()
        self._t.join(timeout=5)

    def cpu_between(self, t0: float, t1: float) -> float:
        """CPU seconds the tree used between two ``time.time()`` instants (interpolated)."""
        tl = self.cpu_timeline
        if len(tl) < 2 or t0 < tl[0][0] or t1 > tl[-1][0] or t1 <= t0:
            return math.nan

        def at(t: float) -> float:
            for (ta, ca), (tb, cb) in itertools.pairwise(tl):
                if ta <= t <= tb:
                    return ca + (cb - ca) * ((t - ta) / (tb - ta) if tb > ta else 0.0)
            return math.nan

        return at(t1) - at(t0)


def process_result(
    ok: bool, rc: int, wall: float, sampler: ProcSampler | None, log_path: Path
) -> dict[str, Any]:
    """What every benchmark records of a finished worker process: success, its wall time and
    what the sampler saw (peak RSS, other processes' cores, the tree's CPU); a failure also
    keeps the log's tail."""
    res: dict[str, Any] = {
        "ok": ok,
        "returncode": rc,
        "process_wall_s": wall,
        "peak_rss_mb": sampler.peak_mb if sampler else math.nan,
        "other_cores_during": sampler.other_cores if sampler else math.nan,
        "tree_cpu_s": sampler.tree_cpu_s if sampler else math.nan,
    }
    if not ok:
        res["log_tail"] = tail(log_path)
    return res


def run_logged(
    cmd: Sequence[str],
    log_path: Path,
    timeout: float,
    env: dict[str, str] | None = None,
    sample_rss: float | None = 0.5,
    cwd: Path | None = None,
) -> tuple[int, float, float, ProcSampler | None]:
    """Run ``cmd`` with stdout+stderr to ``log_path``; returns (returncode, launch unix time,
    wall seconds, RSS sampler of the process). Kills only this child on timeout."""
    with open(log_path, "w") as logf:
        t_unix = time.time()
        t0 = time.monotonic()
        proc = subprocess.Popen(
            list(cmd),
            stdout=logf,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=str(cwd) if cwd else None,
            start_new_session=True,
        )
        sampler = ProcSampler(proc.pid, sample_rss, tree_period=0.5) if sample_rss else None
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            import signal

            os.killpg(proc.pid, signal.SIGTERM)
            try:
                rc = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                rc = proc.wait()
            rc = rc if rc else -9
        wall = time.monotonic() - t0
        if sampler is not None:
            sampler.stop()
    return rc, t_unix, wall, sampler


def bench_env() -> dict[str, str]:
    """Environment of a benchmark child: one BLAS thread, unbuffered, repo on the path."""
    env = dict(os.environ)
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[v] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RAY_DEDUP_LOGS", "0")
    return env


@contextlib.contextmanager
def work_dir(path: str | None, prefix: str) -> Iterator[Path]:
    """Where a benchmark's runs write: ``path`` (created, kept) or, without it, a fresh temporary
    directory named ``prefix...`` that is removed afterwards."""
    work = Path(path) if path else Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    try:
        yield work
    finally:
        if not path:
            shutil.rmtree(work, ignore_errors=True)


def tail(path: Path, n: int = 3000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


# --------------------------------------------------------------------------------------------
# trulyppo train runs: steady state from updates.jsonl
# --------------------------------------------------------------------------------------------
def read_updates(run_dir: Path) -> list[dict[str, Any]]:
    """updates.jsonl of a run (none yet: []), by trulyppo_learner.jsonl's rule."""
    return read_records(run_dir / "updates.jsonl", missing_ok=True)


def steady_state(
    times: Sequence[float], steps: Sequence[int], warmup: int
) -> tuple[float, float, int]:
    """Steady-state rate from cumulative (time, steps) marks at the end of each update.

    The first ``warmup`` updates are start-up: the rate is (steps[-1] - steps[w-1]) /
    (times[-1] - times[w-1]) with w = warmup. Returns (steps/s, seconds measured, updates
    measured); NaN if fewer than ``warmup + 1`` updates exist.
    """
    w = max(1, warmup)
    if len(times) <= w:
        return math.nan, math.nan, 0
    dt = times[-1] - times[w - 1]
    ds = steps[-1] - steps[w - 1]
    return (ds / dt if dt > 0 else math.nan), dt, len(times) - w


def trulyppo_train_cmd(
    run_dir: Path,
    run_id: str,
    steps: int,
    mode: str,
    *,
    actors: int = 2,
    envs_per_actor: int = 1,
    steps_per_env: int = 1024,
    seed: int = 0,
    surrogate: str = "truly-ppo",
    env_id: str = "Hopper-v5",
    extra: Sequence[str] = (),
) -> list[str]:
    """``trulyppo train`` with the paper's config, loopback Zenoh on a free port, no metrics
    server, no periodic checkpoints (only the final one, after the measured window)."""
    return [
        sys.executable,
        "-m",
        "trulyppo_app.cli",
        "--log-level",
        "WARNING",
        "train",
        "--env",
        env_id,
        "--surrogate",
        surrogate,
        "--total-steps",
        str(steps),
        "--mode",
        mode,
        "--actors",
        str(actors),
        "--envs-per-actor",
        str(envs_per_actor),
        "--steps-per-env",
        str(steps_per_env),
        "--epochs",
        "10",
        "--minibatches",
        "32",
        "--seed",
        str(seed),
        "--run-dir",
        str(run_dir),
        "--overwrite",  # a --work-dir reused across invocations holds the last ones' runs
        "--run-id",
        run_id,
        "--zenoh-listen",
        f"tcp/127.0.0.1:{free_port()}",
        "--metrics-port",
        "0",
        "--checkpoint-every",
        "0",
        "--no-progress",
        *extra,
    ]


def run_trulyppo(
    work: Path,
    name: str,
    steps: int,
    mode: str,
    warmup: int,
    timeout: float,
    src: str | None = None,
    **kw: Any,
) -> dict[str, Any]:
    """One ``trulyppo train`` subprocess; its steady-state figures and start-up.

    ``src``: run the ``trulyppo`` package found in this directory instead (put first on
    PYTHONPATH, so the learner and its Ray actors import it), e.g. a checkout of an older
    commit's ``src`` for a before/after comparison.

    Start-up: launch -> end of the ``warmup``-th update (Python imports, Ray start, actor
    processes, Zenoh connection, the first collections and updates). ``init_s``: launch ->
    the trainer's clock start (config.yaml written), i.e. imports and learner construction.
    """
    run_dir = work / name
    cmd = trulyppo_train_cmd(run_dir, name.replace("/", "_"), steps, mode, **kw)
    env = bench_env()
    if src:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
    rc, t_launch, wall, sampler = run_logged(cmd, work / f"{name}.log", timeout, env)
    recs = read_updates(run_dir)
    res = process_result(rc == 0 and bool(recs), rc, wall, sampler, work / f"{name}.log")
    res["updates"] = len(recs)
    res["rss_samples"] = sampler.samples if sampler else []
    if not res["ok"]:
        return res
    cfg_path = run_dir / "config.yaml"
    t_clock0 = cfg_path.stat().st_mtime if cfg_path.exists() else math.nan
    times = [float(r["wall_time"]) for r in recs]
    cum = [int(r["env_steps"]) for r in recs]
    sps, dt, n = steady_state(times, cum, warmup)
    w = min(max(1, warmup), len(recs))
    t_w, t_end = t_clock0 + times[w - 1], t_clock0 + times[-1]
    cpu = sampler.cpu_between(t_w, t_end) if sampler else math.nan
    res["steady_cpu_ms_per_2048"] = 1e3 * cpu / (cum[-1] - cum[w - 1]) * PAPER_BATCH
    res["steady_cpu_cores"] = cpu / dt if dt else math.nan
    res.update(
        {
            "steady_sps": sps,
            "steady_seconds": dt,
            "steady_updates": n,
            "init_s": t_clock0 - t_launch,
            "startup_s": (t_clock0 - t_launch) + times[w - 1],
            "total_sps_incl_startup": cum[-1] / wall,
            "update_s": median([float(r["update_seconds"]) for r in recs[w:]]),
            "collect_s": median([float(r["collect_seconds"]) for r in recs[w:]]),
            "policy_lag_mean": median([float(r.get("policy_lag_mean", 0.0)) for r in recs[w:]]),
            "env_steps": cum[-1],
            "return_last": recs[-1].get("episode_return_mean"),
        }
    )
    return res


# --------------------------------------------------------------------------------------------
# the machine ceiling: env.step alone, one batched forward, one update alone
# --------------------------------------------------------------------------------------------
def time_env_step(env_id: str = "Hopper-v5", seconds: float = 2.0, seed: int = 0) -> float:
    """Seconds per ``env.step`` of one gymnasium env (what the actors create, wrappers included),
    uniform random actions, resets included."""
    import numpy as np

    from trulyppo.envs import make_env

    env = make_env(env_id)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    space = env.action_space
    acts = rng.uniform(space.low, space.high, (4096, *space.shape)).astype(space.dtype)
    for i in range(200):  # warm-up
        _, _, te, tr, _ = env.step(acts[i])
        if te or tr:
            env.reset()
    n = 0
    t0 = time.perf_counter()
    while True:
        for i in range(512):
            _, _, te, tr, _ = env.step(acts[(n + i) & 4095])
            if te or tr:
                env.reset()
        n += 512
        dt = time.perf_counter() - t0
        if dt >= seconds:
            break
    env.close()
    return dt / n


def _pair_worker(core: int, env_id: str, seconds: float, barrier: Any, out: Any) -> None:
    os.sched_setaffinity(0, {core})
    barrier.wait()
    out.put(time_env_step(env_id, seconds))


def time_env_step_pair(env_id: str = "Hopper-v5", seconds: float = 2.0) -> float:
    """Seconds per ``env.step`` with EVERY core stepping its own env at the same time (one
    process pinned per core, started together), median over the cores: what each of two actors
    gets when both run. ``time_env_step`` measures one core while the others idle; on a machine
    whose cores share a physical core, caches or memory, the two differ."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    cores = sorted(os.sched_getaffinity(0))
    barrier, out = ctx.Barrier(len(cores)), ctx.Queue()
    procs = [
        ctx.Process(target=_pair_worker, args=(core, env_id, seconds, barrier, out))
        for core in cores
    ]
    for p in procs:
        p.start()
    try:
        got = [out.get(timeout=120 + 4 * seconds) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    return median(got)


def time_inference(num_envs: int = 1, n: int = 4000, obs_dim: int = 11, act_dim: int = 3) -> float:
    """Seconds per batched policy step (``NumpyPolicy.act_box`` over ``num_envs`` envs, float32,
    the actors' hot path), per call."""
    import numpy as np

    from trulyppo.policy import ActorCritic, NumpyPolicy, PolicySpec

    spec = PolicySpec(obs_dim, "box", act_dim)
    pol = NumpyPolicy(spec, ActorCritic(spec).numpy_state())
    rngs = [np.random.default_rng([0, i]) for i in range(num_envs)]
    obs = np.random.default_rng(1).standard_normal((num_envs, obs_dim))
    for _ in range(200):
        pol.act_box(obs, rngs)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            pol.act_box(obs, rngs)
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def time_update(repeats: int = 3, surrogate: str = "truly-ppo") -> float:
    """Median seconds of one 2048-sample update of bench_update's fast engine (fresh engine each
    time, same batch as ``bench_update.py``)."""
    sys.path.insert(0, str(BENCH_DIR))
    import bench_update as bu

    batch = bu.make_batch()
    bu.time_once("fast", surrogate, batch)  # warm-up
    return median([bu.time_once("fast", surrogate, batch) for _ in range(repeats)])


@dataclass
class Ceiling:
    """The 2-core machine limit from parts measured alone (see docs/performance.md):

    per ``batch`` samples the work is ``batch * (env_step + inference) + update`` core-seconds;
    with perfect overlap on ``cores`` cores it takes that / cores seconds, so
    ``ceiling = cores * batch / (batch * (env_step + inference) + update)`` env steps/s.
    """

    env_step_s: float
    inference_s: float
    update_s: float
    cores: int = CORES
    batch: int = PAPER_BATCH
    #: env.step with every core stepping at once (``time_env_step_pair``; NaN: not measured)
    env_step_pair_s: float = math.nan

    @property
    def work_core_s(self) -> float:
        return self.batch * (self.env_step_s + self.inference_s) + self.update_s

    @property
    def sps(self) -> float:
        return self.cores * self.batch / self.work_core_s

    @property
    def sync_sps(self) -> float:
        """Sync ceiling: the update cannot overlap collection (collect on ``cores`` actors in
        parallel, then update): batch / (batch/cores * (env+inf) + update)."""
        per_actor = self.batch / self.cores
        return self.batch / (per_actor * (self.env_step_s + self.inference_s) + self.update_s)

    @property
    def pair_sps(self) -> float:
        """The ceiling with ``env_step`` as measured with every core busy at once."""
        work = self.batch * (self.env_step_pair_s + self.inference_s) + self.update_s
        return self.cores * self.batch / work

    def as_dict(self) -> dict[str, float]:
        return {
            "env_step_pair_us": 1e6 * self.env_step_pair_s,
            "pair_ceiling_sps": self.pair_sps,
            "env_step_us": 1e6 * self.env_step_s,
            "env_steps_per_s_per_core": 1.0 / self.env_step_s,
            "inference_us": 1e6 * self.inference_s,
            "update_s": self.update_s,
            "cores": self.cores,
            "work_core_s_per_batch": self.work_core_s,
            "ceiling_sps": self.sps,
            "sync_ceiling_sps": self.sync_sps,
        }


def measure_ceiling(update_repeats: int = 3, env_seconds: float = 2.0) -> Ceiling:
    return Ceiling(
        time_env_step(seconds=env_seconds),
        time_inference(),
        time_update(update_repeats),
        env_step_pair_s=time_env_step_pair(seconds=env_seconds),
    )


def ceiling_from_samples(samples: Sequence[Ceiling]) -> Ceiling:
    """Median of each part over repeated measurements."""
    return Ceiling(
        median([c.env_step_s for c in samples]),
        median([c.inference_s for c in samples]),
        median([c.update_s for c in samples]),
        env_step_pair_s=median([c.env_step_pair_s for c in samples]),
    )


def timed(fn: Callable[[], Any], n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


# --------------------------------------------------------------------------------------------
# process trees and CPU accounting (/proc)
# --------------------------------------------------------------------------------------------
CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def descendants(root: int) -> list[int]:
    """``root`` and every process below it (scan of /proc)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, i = [root], 0
    while i < len(out):
        out += [p for p, q in parent.items() if q == out[i]]
        i += 1
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process in seconds (NaN once gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, ValueError, IndexError):
        return math.nan


def machine_cpu_seconds() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat."""
    with open("/proc/stat") as f:
        vals = [int(x) for x in f.readline().split()[1:]]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    total = sum(vals[:8])
    return (total - idle) / CLK_TCK, total / CLK_TCK


def role_of(cmd: str, learner_pid: int, pid: int) -> str:
    """A short role name of a process of a trulyppo run."""
    if pid == learner_pid:
        return "learner"
    if "RolloutActor" in cmd:
        return "actor"
    for key, name in (
        ("gcs_server", "ray gcs_server"),
        ("raylet", "ray raylet"),
        ("dashboard.py", "ray dashboard"),
        ("DashboardAgent", "ray agents"),
        ("RuntimeEnvAgent", "ray agents"),
        ("log_monitor", "ray log monitor"),
        ("monitor.py", "ray monitor"),
        ("ray::IDLE", "ray idle workers"),
    ):
        if key in cmd:
            return name
    return "other (ray)"


def busy_cores(seconds: float = 1.0) -> float:
    """Cores the whole machine kept busy over the next ``seconds`` (from /proc/stat)."""
    b0, t0 = machine_cpu_seconds()
    time.sleep(seconds)
    b1, t1 = machine_cpu_seconds()
    return (b1 - b0) / max(t1 - t0, 1e-9) * CORES


def add_quiet_args(p: Any) -> None:
    """--quiet-wait / --quiet-threshold, the arguments of :func:`wait_quiet`, for an argparser."""
    p.add_argument(
        "--quiet-wait",
        type=float,
        default=60.0,
        help="before each run wait up to this many s for other load to drop",
    )
    p.add_argument(
        "--quiet-threshold",
        type=float,
        default=0.3,
        help="... below this many busy cores (shared machines)",
    )


def wait_quiet(threshold: float, max_wait: float, sample: float = 1.0) -> float:
    """On a shared machine: wait (at most ``max_wait`` s) until the other load keeps fewer
    than ``threshold`` cores busy, measured over ``sample`` s. Returns the last measured
    background load in cores (the benchmark is idle meanwhile, so that is all other users)."""
    deadline = time.monotonic() + max_wait
    while True:
        busy = busy_cores(sample)
        if busy <= threshold or time.monotonic() >= deadline:
            return busy
