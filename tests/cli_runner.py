"""Two ways to run the ``trulyppo`` command in a test: a real process (the console entry point
in a fresh interpreter, ~4 s of imports) or ``cli.main`` in this process (the same parser,
config layering and error handler, captured)."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

from trulyppo_app import cli


def run_process(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """``python -m trulyppo_app.cli ARGS`` (what the ``trulyppo`` console script runs)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "trulyppo_app.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def run_in_process(
    *args: str, cwd: Path, env: Mapping[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``cli.main(ARGS)`` here, stdout/stderr captured, the exit status as the process's;
    ``env``: the whole environment during the call (restored after)."""
    out, err = io.StringIO(), io.StringIO()
    saved_env = dict(os.environ)
    if env is not None:
        os.environ.clear()
        os.environ.update(env)
    old = Path.cwd()
    linger = cli._exit_if_threads_linger
    cli._exit_if_threads_linger = lambda code: None  # pytest's own threads are not the command's
    # what main()'s logging.basicConfig gives a fresh process (a no-op under pytest, whose
    # handlers are already on the root logger): log lines on stderr, INFO and up
    handler = logging.StreamHandler(err)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = cli.main(list(args))
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        os.chdir(old)
        cli._exit_if_threads_linger = linger
        os.environ.clear()
        os.environ.update(saved_env)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())
