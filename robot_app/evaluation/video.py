"""The episode video: one deterministic episode filmed offscreen (GIF, and MP4 with ffmpeg).

MUJOCO_GL: see robot_app.evaluation (the package sets it before mujoco is imported)."""

from __future__ import annotations

import copy
import importlib.util
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from robot_app.errors import ConfigError, RobotAppError
from robot_app.evaluation.run_policy import episode_seeds, load_policy
from robot_app.runs import run_task
from robot_app.tasks import Task, load_task

VIDEO_NAME = "episode.gif"
VIDEO_MP4_NAME = "episode.mp4"
# The free camera: from the robot's front-left (azimuth, degrees), a little above (elevation),
# looking at the midpoint of the held object's points and the target points.
CAMERA_AZIMUTH_DEG = -115.0
CAMERA_ELEVATION_DEG = -20.0
CAMERA_DISTANCE_M = 1.3
TARGET_RGBA = (1.0, 0.1, 0.1, 0.6)  # markers drawn over the scene's small target sites
OBJECT_RGBA = (0.1, 1.0, 0.1, 0.9)  # and over the held object's points
TARGET_MARKER_M = 0.015
OBJECT_MARKER_M = 0.012


class RenderError(RobotAppError):
    """Offscreen rendering is not available in this process (no usable OpenGL platform)."""



# --- 2. the episode video ----------------------------------------------------------------------


@dataclass
class VideoInfo:
    path: str  # the GIF
    mp4_path: str | None  # only when an ffmpeg writer (imageio-ffmpeg or PyAV) is installed
    frames: int  # steps + 1: the start state and the state after every control step
    steps: int
    width: int
    height: int
    fps: float
    seed: int
    final_distance_m: float
    success: bool
    render_ms_per_frame: float  # update_scene + render, mean over the episode
    camera: str
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _renderer_gl_ready() -> None:
    """Make sure the Renderer will use a platform that can work here (see module docstring)."""
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # another mujoco layout: leave the choice to mujoco
        return
    chosen = getattr(gl_context, "_MUJOCO_GL", None)
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if chosen == "" and headless and sys.platform.startswith("linux") \
            and os.environ.get("MUJOCO_GL", "egl").lower() == "egl":
        # mujoco was imported before MUJOCO_GL was set: it chose GLFW, which needs a display.
        try:
            from mujoco.egl import GLContext
        except Exception as exc:  # noqa: BLE001 - no libEGL
            raise RenderError(f"offscreen rendering needs EGL ({type(exc).__name__}: {exc}); "
                              f"install libegl1, or set MUJOCO_GL=osmesa (with libosmesa6) "
                              f"before starting Python") from exc
        gl_context.GLContext = GLContext
        gl_context._MUJOCO_GL = "egl"


def _make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    _renderer_gl_ready()
    # A copy: the compiled scene model is shared by every sim of the process and must not be
    # modified. Offscreen buffer as large as the frame, no multisampling, no shadows and
    # reflections (~10-20 ms per 320x240 frame instead of ~150 ms on the CPU).
    model = copy.copy(model)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    model.vis.quality.offsamples = 0
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # noqa: BLE001
        raise RenderError(f"cannot create a MuJoCo offscreen renderer with "
                          f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} "
                          f"({type(exc).__name__}: {exc}); use MUJOCO_GL=egl (libegl1) or "
                          f"osmesa (libosmesa6), or evaluate without the video") from exc
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


def _add_marker(scene: mujoco.MjvScene, pos, radius: float, rgba) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                        np.array([radius, 0.0, 0.0]), np.asarray(pos, dtype=np.float64),
                        np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
    scene.ngeom += 1


class _EpisodeFilm:
    """Renders the env's MuJoCo state on demand: one frame per call of `shoot()`."""

    def __init__(self, env, width: int, height: int, annotate: bool) -> None:
        self.env, self.width, self.height, self.annotate = env, width, height, annotate
        self.frames: list[np.ndarray] = []
        self.render_s = 0.0
        self.renderer: mujoco.Renderer | None = None
        self.camera: mujoco.MjvCamera | int | None = None
        self.camera_name = ""

    def _setup(self, sim) -> None:
        self.renderer = _make_renderer(sim.model, self.width, self.height)
        model = sim.model
        if model.ncam > 0:  # a camera of the scene, if it has one
            self.camera = 0
            self.camera_name = model.camera(0).name or "camera 0"
            return
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        mid = (sim.object_points().reshape(-1, 3).mean(0)
               + sim.target_points().reshape(-1, 3).mean(0)) / 2
        camera.lookat[:] = mid
        camera.distance = CAMERA_DISTANCE_M
        camera.azimuth = CAMERA_AZIMUTH_DEG
        camera.elevation = CAMERA_ELEVATION_DEG
        self.camera = camera
        self.camera_name = (f"free: lookat {np.round(mid, 3).tolist()} m, azimuth "
                            f"{CAMERA_AZIMUTH_DEG:g}, elevation {CAMERA_ELEVATION_DEG:g}, "
                            f"distance {CAMERA_DISTANCE_M:g} m")

    def shoot(self) -> None:
        sim = self.env.backend.sim
        if self.renderer is None:
            self._setup(sim)
        began = time.perf_counter()
        renderer = self.renderer
        renderer.update_scene(sim.data, camera=self.camera)
        for point in sim.target_points().reshape(-1, 3):
            _add_marker(renderer.scene, point, TARGET_MARKER_M, TARGET_RGBA)
        for point in sim.object_points().reshape(-1, 3):
            _add_marker(renderer.scene, point, OBJECT_MARKER_M, OBJECT_RGBA)
        frame = renderer.render().copy()
        self.render_s += time.perf_counter() - began
        if self.annotate:
            distance = float(np.linalg.norm(sim.object_points() - sim.target_points()))
            frame = _caption(frame, f"t {len(self.frames) * self.env.task.control_period_s:4.1f} s"
                                    f"  d {distance:.3f} m")
        self.frames.append(frame)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def _caption(frame: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    draw.rectangle((0, 0, min(frame.shape[1], 8 + 7 * len(text)), 13), fill=(0, 0, 0))
    draw.text((3, 1), text, fill=(255, 255, 255))
    return np.asarray(image)


def _write_gif(frames: list[np.ndarray], path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(1, int(round(1000 / fps))), loop=0)
    os.replace(tmp, path)


def _ffmpeg_plugin() -> str | None:
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        return "FFMPEG"
    if importlib.util.find_spec("av") is not None:
        return "pyav"
    return None


def _write_mp4(frames: list[np.ndarray], path: Path, fps: float, plugin: str) -> None:
    import imageio.v3 as iio

    if plugin == "pyav":
        iio.imwrite(path, np.stack(frames), plugin="pyav", codec="libx264", fps=fps)
    else:
        iio.imwrite(path, np.stack(frames), plugin="FFMPEG", fps=fps)


def record_episode_video(source, task: str | Task | None, path: str | Path, width: int = 320,
                         height: int = 240, fps: float = 10, seed: int = 0,
                         annotate: bool = True, mp4: bool = True,
                         checkpoint: str | None = None, planner: str | None = None,
                         episode_seed: int | None = None) -> VideoInfo:
    """Render one deterministic episode offscreen and write it as an animated GIF.

    source: a run folder (its delivered policy, or the named checkpoint in its checkpoints/;
        task None means the run's task) or a GaussianMLPPolicy (task then required). The
        episode's reset seed is episode_seed, else episode_seeds(seed, 1)[0], the seed of
        evaluate_policy_checkpoint's first episode.
    path: the GIF (e.g. RUN/eval/episode.gif). One frame per control step (10 Hz for the
        shipped tasks): the start state, then the state after every step, so a full episode
        has horizon_steps + 1 frames; fps 10 plays it in robot time.
    annotate: write robot time and the point distance in the top-left corner of each frame.
        (PIL merges a GIF frame identical to the previous one into it; the changing caption
        keeps every frame, so the GIF holds exactly steps + 1 frames.)
    mp4: also write path.with_suffix(".mp4"), but only when an ffmpeg writer is installed
        (imageio-ffmpeg or PyAV); without one, GIF only, and VideoInfo.notes says so.
    planner: None (the policy alone) or "mppi": the policy through the planner on the run's
        last ensemble (robot_app.learning.planner; source must then be a run folder).

    The camera is the scene's first camera if it has one, else a free camera looking at the
    midpoint of the held object's points (green markers) and the target points (red markers).
    Raises RenderError when offscreen OpenGL is unavailable, RunError for a bad run folder.
    """
    from robot_app.env import PR2Env
    from robot_app.learning.policy import GaussianMLPPolicy
    from robot_app.learning.sequential import collect_rollout

    if isinstance(source, GaussianMLPPolicy):
        policy = source
        if task is None:
            raise ConfigError("record_episode_video needs a task when given a policy")
    else:
        policy, info = load_policy(source, checkpoint)
        task = task if task is not None else run_task(source, info["task"])
    task = task if isinstance(task, Task) else load_task(task)
    if width < 16 or height < 16 or not fps > 0:
        raise ConfigError(f"need width, height >= 16 and fps > 0, got {width}x{height} at {fps}")
    path = Path(path)
    episode_seed = episode_seeds(seed, 1)[0] if episode_seed is None else int(episode_seed)
    choose = lambda obs: policy.act(obs, deterministic=True)  # noqa: E731
    if planner is not None:
        from robot_app.learning.planner import check_planner, planner_for_run

        check_planner(planner)
        if isinstance(source, GaussianMLPPolicy):
            raise ConfigError("the planner plans on a run's ensemble: give a run folder as the "
                              "source, not a policy")
        choose = planner_for_run(source, policy, task).act
    env = PR2Env(task, pacing="fast")
    film = _EpisodeFilm(env, width, height, annotate)

    def act(obs: np.ndarray) -> np.ndarray:
        film.shoot()  # the state the action is chosen in
        return choose(obs)

    try:
        rollout = collect_rollout(env, act, seed=episode_seed)
        film.shoot()  # the state after the last step
    finally:
        film.close()
        env.close()
    _write_gif(film.frames, path, fps)
    notes = []
    mp4_path = None
    if mp4:
        plugin = _ffmpeg_plugin()
        if plugin is None:
            notes.append("no MP4: no ffmpeg writer installed (pip install imageio-ffmpeg)")
        else:
            try:
                _write_mp4(film.frames, path.with_suffix(".mp4"), fps, plugin)
                mp4_path = str(path.with_suffix(".mp4"))
            except Exception as exc:  # noqa: BLE001 - the GIF is the deliverable
                notes.append(f"no MP4: {plugin} failed ({type(exc).__name__}: {exc})")
    return VideoInfo(path=str(path), mp4_path=mp4_path, frames=len(film.frames),
                     steps=len(rollout["obs"]), width=width, height=height, fps=float(fps),
                     seed=episode_seed, final_distance_m=float(rollout["final_distance"]),
                     success=bool(rollout["success"]),
                     render_ms_per_frame=1000 * film.render_s / max(1, len(film.frames)),
                     camera=film.camera_name, notes=notes)


