"""MP4s of evaluation episodes (``trulyppo eval --video DIR``), rendered headless.

MuJoCo renders off-screen through EGL (``MUJOCO_GL=egl``; Mesa's software driver on a machine
without a GPU: Debian's libegl1, libegl-mesa0, libgl1-mesa-dri, which scripts/setup-dev.sh
installs). :func:`use_headless_gl` must run before OpenGL is first loaded; a ``MUJOCO_GL``
already set (``osmesa``, ``glfw`` on a desktop) is respected. Frames are streamed to ffmpeg
(the ``imageio-ffmpeg`` wheel ships its own binary; the ``video`` extra), so an episode of any
length costs one frame of memory.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from trulyppo.errors import UserError

#: frame size of MuJoCo envs (multiples of 16: H.264 macroblocks, no rescaling)
DEFAULT_SIZE = (480, 480)


class VideoError(UserError, RuntimeError):
    """Video recording is not possible here (no MP4 writer, no headless OpenGL)."""


def use_headless_gl() -> str:
    """Select EGL for MuJoCo (and PyOpenGL) unless the user chose a backend; returns it."""
    backend = os.environ.setdefault("MUJOCO_GL", "egl")
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def _ffmpeg() -> Any:
    try:
        # by name: the optional ``video`` extra has no type information
        return importlib.import_module("imageio_ffmpeg")
    except ImportError as e:
        raise VideoError(
            f"--video needs an MP4 writer ({e}): pip install 'trulyppo[video]'"
        ) from None


def make_render_env(env_id: str, size: tuple[int, int] = DEFAULT_SIZE) -> Any:
    """``env_id`` rendering RGB frames; MuJoCo envs at ``size`` (width, height), other envs at
    their own size."""
    use_headless_gl()
    import gymnasium as gym

    from trulyppo.atari import is_atari_id, make_atari

    if is_atari_id(env_id):  # the preprocessed game the policy plays, filmed in colour
        return make_atari(env_id, training=False, render_mode="rgb_array")
    try:
        env = gym.make(env_id, render_mode="rgb_array", width=size[0], height=size[1])
    except TypeError:  # not a MuJoCo env: no width/height arguments
        return gym.make(env_id, render_mode="rgb_array")
    model = getattr(env.unwrapped, "model", None)
    if model is not None:
        # no shadow map, no multisampling: ~10x faster on a software renderer (measured with
        # Mesa's llvmpipe, 480 x 480 Hopper: 0.5 s -> 0.04 s a frame); set before the first
        # render creates the GL context
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
    return env


class EpisodeVideos:
    """One MP4 per evaluation episode, ``DIR/<prefix>-episode-<k>.mp4``; a frame callback for
    :meth:`~trulyppo_learner.evaluate.PolicyEvaluator.run`."""

    def __init__(self, out_dir: Path, prefix: str, fps: float) -> None:
        self.ffmpeg = _ffmpeg()
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.fps = float(fps)
        self.paths: list[Path] = []
        self._episode: int | None = None
        self._writer: Any = None

    def frame(self, episode: int, rgb: Any) -> None:
        """Frame ``rgb`` (H x W x 3 uint8) of episode ``episode``."""
        if rgb is None:
            raise VideoError("the environment rendered no frame (render_mode rgb_array?)")
        img = np.ascontiguousarray(rgb, dtype=np.uint8)
        if episode != self._episode:
            self._finish()
            self._start(episode, img)
        self._writer.send(img.tobytes())

    def _start(self, episode: int, img: np.ndarray) -> None:
        path = self.out_dir / f"{self.prefix}-episode-{episode:03d}.mp4"
        height, width = img.shape[:2]
        self._writer = self.ffmpeg.write_frames(
            str(path),
            (width, height),
            fps=self.fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=2,  # yuv420p needs even sizes (an odd one is scaled up by one)
            ffmpeg_log_level="error",
        )
        self._writer.send(None)  # the generator's start
        self._episode = episode
        self.paths.append(path)

    def _finish(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def close(self) -> list[Path]:
        """Finish the last file; the MP4s written."""
        self._finish()
        return list(self.paths)


def render_frame(env: Any) -> Callable[[], Any]:
    """The env's frame grabber, turning a missing OpenGL into one readable line."""

    def grab() -> Any:
        try:
            return env.render()
        except Exception as e:  # EGL/OSMesa failures surface as several unrelated types
            backend = os.environ.get("MUJOCO_GL", "")
            raise VideoError(
                f"headless rendering failed (MUJOCO_GL={backend}): {type(e).__name__}: {e}; "
                "install libegl1 libegl-mesa0 libgl1-mesa-dri (scripts/setup-dev.sh does)"
            ) from e

    return grab
