"""Evaluate a run folder: deterministic episodes, an episode video and the learning curves.

    from robot_app.evaluation import evaluate_run
    result = evaluate_run("runs/20250101-120000-reach-async", episodes=10)
    # writes RUN/eval/eval.json, RUN/eval/episode.gif, RUN/eval/learning_curves.png

    evaluate_policy_checkpoint(run_dir, episodes=10, seed=0) -> EvalReport
    record_episode_video(source, task, path, width=320, height=240, fps=10, seed=0) -> VideoInfo
    plot_learning_curves(run_dir, path) -> dict (path, panels drawn, streams missing)
    evaluate_run(run_dir, episodes=10, video=True, plot=True, seed=0) -> dict (JSON-able)

Episodes run the checkpoint's policy deterministically (its mean action) on a fresh simulated
arm (PR2Env, MuJoCo, fast pacing), whatever backend the run trained on; episode k starts from
the reset noise of seed `episode_seeds(seed, n)[k]`, and the video replays episode 0 of the same
seed, so the video shows exactly the first evaluated episode.

Offscreen rendering and MUJOCO_GL. MuJoCo picks its OpenGL platform when `mujoco` is first
imported (mujoco.rendering.classic.gl_context reads MUJOCO_GL then), and its default, GLFW, needs
a display. So:
  1. this module sets MUJOCO_GL=egl if it is unset (Linux only: "egl" is not a valid value on
     macOS or Windows) before it imports mujoco; a caller that imports this module before
     anything that imports mujoco (the CLI's `eval` command does) gets EGL directly;
  2. if mujoco was already imported with MUJOCO_GL unset and there is no display (DISPLAY /
     WAYLAND_DISPLAY), GLFW cannot work, and `_renderer_gl_ready()` switches MuJoCo's renderer
     to its EGL context class before the first Renderer is made (a GLFW failure first would
     leave the process unable to make any context; hence the check comes before, not after);
  3. an explicit MUJOCO_GL (egl, osmesa, glfw) is always respected.
`MUJOCO_GL=osmesa` needs Debian's libosmesa6; EGL works with the Mesa packages present.
"""

from __future__ import annotations

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (see the docstring)

import copy  # noqa: E402
import csv  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robot_app.errors import ConfigError, RobotAppError  # noqa: E402
from robot_app.runs import RunError, load_checkpoint, read_run, write_json  # noqa: E402
from robot_app.tasks import Task, load_task  # noqa: E402

EVAL_DIR = "eval"
VIDEO_NAME = "episode.gif"
VIDEO_MP4_NAME = "episode.mp4"
PLOT_NAME = "learning_curves.png"
REPORT_NAME = "eval.json"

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


# --- the policy of a run folder ----------------------------------------------------------------


def read_run_config(run_dir: str | Path) -> tuple[str, dict, dict]:
    """(mode, config, status) of a run folder. config.json is {"mode", "config"}; an older
    sequential folder holds the bare SequentialConfig, which is accepted too."""
    config, status = read_run(run_dir)
    if "config" in config and isinstance(config["config"], dict):
        mode, inner = config.get("mode") or status.get("mode") or "async", config["config"]
    else:
        mode = config.get("mode") or status.get("mode") or (
            "sequential" if "iterations" in config else "async")
        inner = config
    return str(mode), inner, status


def load_policy(run_dir: str | Path):
    """(policy, info) from run_dir/checkpoints/policy.pt, loaded with weights_only=True.

    info: {"task", "version", "steps", "hparams", "mode", "checkpoint"}. Raises RunError when
    the folder is not a run folder, has no policy checkpoint, or the checkpoint is unreadable
    (damaged, not a robot_app checkpoint, or holding pickled objects, which are refused).
    """
    from robot_app.learning.policy import GaussianMLPPolicy

    run_dir = Path(run_dir)
    mode, config, status = read_run_config(run_dir)
    path = run_dir / "checkpoints" / "policy.pt"
    if not path.exists():
        state = status.get("state", "unknown")
        raise RunError(
            f"{run_dir} has no policy checkpoint ({path.relative_to(run_dir)} is missing; run "
            f"state: {state}): the run stopped before its first policy step was saved. Train "
            f"it further (`robot-app resume {run_dir}` for an async run) or evaluate a run "
            f"that trained longer; its learning curves alone can still be plotted "
            f"(`robot-app eval {run_dir} --episodes 0 --no-video`).")
    state = load_checkpoint(path)
    if not isinstance(state, dict) or "theta" not in state:
        raise RunError(f"{path} is not a policy checkpoint (it lacks 'theta'); a robot_app "
                       f"policy checkpoint holds theta, hparams, version, steps and task")
    hparams = dict(state.get("hparams") or {})
    if "hidden_sizes" in hparams:
        hparams["hidden_sizes"] = tuple(int(h) for h in hparams["hidden_sizes"])
    try:
        policy = GaussianMLPPolicy(**hparams)
        # MB-MPO checkpoints hold the adapted policy they were trained to act with as
        # deployed_theta (robot_app.learning.workers.deployed_theta); older ones only theta.
        policy.set_flat_params(np.asarray(state.get("deployed_theta", state["theta"]),
                                          dtype=np.float64))
    except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
        raise RunError(f"{path} does not fit a GaussianMLPPolicy({hparams}): {exc}; the "
                       f"checkpoint is damaged or from another version of robot_app") from exc
    policy.eval()
    task = state.get("task") or config.get("task")
    if not task:
        raise RunError(f"neither {path} nor {run_dir / 'config.json'} names the task")
    info = {"task": str(task), "version": int(state.get("version", 0)),
            "steps": int(state.get("steps", 0)), "hparams": hparams, "mode": mode,
            "checkpoint": str(path)}
    return policy, info


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seed of each evaluation episode (episode 0 is also the video's)."""
    return [int(s) for s in np.random.default_rng(seed).integers(2**31, size=episodes)]


# --- 1. deterministic episodes -----------------------------------------------------------------


@dataclass
class EvalReport:
    """Deterministic episodes of a run's policy on a simulated arm (distances in m)."""

    run_dir: str
    task: str
    mode: str
    policy_version: int
    policy_steps: int
    episodes: int
    seed: int
    success_threshold_m: float
    horizon_steps: int
    seeds: list[int] = field(default_factory=list)
    final_distances_m: list[float] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    median_final_distance_m: float = float("nan")
    success_rate: float = float("nan")
    mean_return: float = float("nan")
    wall_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_policy_checkpoint(run_dir: str | Path, episodes: int = 10,
                               seed: int = 0) -> EvalReport:
    """Run `episodes` deterministic episodes of run_dir's policy checkpoint (MuJoCo, fast).

    Success is the env's: final distance (norm of the 9-vector of point errors, m) below the
    task's success_threshold_m. Raises RunError (see load_policy) and ConfigError (a ValueError)
    for episodes < 1.
    """
    from robot_app.env import PR2Env
    from robot_app.learning.sequential import collect_rollout

    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    policy, info = load_policy(run_dir)
    task = load_task(info["task"])
    report = EvalReport(run_dir=str(run_dir), task=task.name, mode=info["mode"],
                        policy_version=info["version"], policy_steps=info["steps"],
                        episodes=episodes, seed=seed,
                        success_threshold_m=float(task.success_threshold_m),
                        horizon_steps=int(task.control.horizon_steps),
                        seeds=episode_seeds(seed, episodes))
    started = time.monotonic()
    env = PR2Env(task, pacing="fast")
    try:
        for episode_seed in report.seeds:
            rollout = collect_rollout(env, lambda obs: policy.act(obs, deterministic=True),
                                      seed=episode_seed)
            report.final_distances_m.append(float(rollout["final_distance"]))
            report.successes.append(bool(rollout["success"]))
            report.returns.append(float(rollout["return"]))
            report.steps.append(int(len(rollout["obs"])))
    finally:
        env.close()
    report.wall_s = time.monotonic() - started
    report.median_final_distance_m = float(np.median(report.final_distances_m))
    report.success_rate = float(np.mean(report.successes))
    report.mean_return = float(np.mean(report.returns))
    return report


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
                         annotate: bool = True, mp4: bool = True) -> VideoInfo:
    """Render one deterministic episode offscreen and write it as an animated GIF.

    source: a run folder (its checkpoints/policy.pt; task None means the run's task) or a
        GaussianMLPPolicy (task then required). The episode's reset seed is
        episode_seeds(seed, 1)[0], the seed of evaluate_policy_checkpoint's first episode.
    path: the GIF (e.g. RUN/eval/episode.gif). One frame per control step (10 Hz for the
        shipped tasks): the start state, then the state after every step, so a full episode
        has horizon_steps + 1 frames; fps 10 plays it in robot time.
    annotate: write robot time and the point distance in the top-left corner of each frame.
        (PIL merges a GIF frame identical to the previous one into it; the changing caption
        keeps every frame, so the GIF holds exactly steps + 1 frames.)
    mp4: also write path.with_suffix(".mp4"), but only when an ffmpeg writer is installed
        (imageio-ffmpeg or PyAV); without one, GIF only, and VideoInfo.notes says so.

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
        policy, info = load_policy(source)
        task = task if task is not None else info["task"]
    task = task if isinstance(task, Task) else load_task(task)
    if width < 16 or height < 16 or not fps > 0:
        raise ConfigError(f"need width, height >= 16 and fps > 0, got {width}x{height} at {fps}")
    path = Path(path)
    episode_seed = episode_seeds(seed, 1)[0]
    env = PR2Env(task, pacing="fast")
    film = _EpisodeFilm(env, width, height, annotate)

    def act(obs: np.ndarray) -> np.ndarray:
        film.shoot()  # the state the action is chosen in
        return policy.act(obs, deterministic=True)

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


# --- 3. learning curves ------------------------------------------------------------------------


def _read_csv(file: Path) -> list[dict]:
    if not file.exists():
        return []
    with file.open(newline="") as handle:
        return [{k: _number(v) for k, v in row.items() if k is not None}
                for row in csv.DictReader(handle)]


def _number(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return text


def _series(rows: list[dict], x_keys: tuple[str, ...], y_key: str):
    """(x, y) float arrays of the rows having a finite y and x (the first x key present)."""
    x_key = next((k for k in x_keys if rows and k in rows[0]), None)
    if x_key is None or not rows or y_key not in rows[0]:
        return None
    pairs = [(r.get(x_key), r.get(y_key)) for r in rows]
    pairs = [(x, y) for x, y in pairs if isinstance(x, float) and isinstance(y, float)
             and math.isfinite(x) and math.isfinite(y)]
    if not pairs:
        return None
    x, y = np.array(pairs, dtype=float).T
    return x, y


def _threshold(config: dict) -> float | None:
    try:
        return float(load_task(config["task"]).success_threshold_m)
    except Exception:  # noqa: BLE001 - the plot does without the line
        return None


def plot_learning_curves(run_dir: str | Path, path: str | Path) -> dict:
    """A PNG of the run's learning curves (matplotlib's Agg canvas; no pyplot, no display).

    Async runs (metrics/<stream>.csv): final distance per trajectory and the evaluations'
    median vs the run's robot time, with the task's success threshold; evaluation success rate;
    return per trajectory; model validation loss vs model version; data staleness (policy
    versions behind, per trajectory) and policy staleness (model versions behind, per policy
    step). Sequential runs (metrics/sequential.csv, or metrics.csv at the run root): the same
    per iteration. Panels whose stream or columns are missing are skipped.

    Returns {"path", "panels", "missing"}. Raises RunError when the folder holds no metrics.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    run_dir, path = Path(run_dir), Path(path)
    mode, config, _ = read_run_config(run_dir)
    threshold = _threshold(config)
    metrics = run_dir / "metrics"
    streams = {name: _read_csv(metrics / f"{name}.csv")
               for name in ("data", "model", "policy", "eval", "sequential")}
    if not streams["sequential"]:
        streams["sequential"] = _read_csv(run_dir / "metrics.csv")
    data, model, policy, evals, seq = (streams[k] for k in
                                       ("data", "model", "policy", "eval", "sequential"))
    robot_time = ("total_robot_time_s", "robot_time_s")
    # (title, x label, y label, [(label, (x, y), style)], threshold line?, log y?)
    panels = []
    distance = [("per trajectory", _series(data, robot_time, "final_distance_m"), "dots"),
                ("evaluation (median)", _series(evals, ("robot_time_s",), "final_distance_m"),
                 "line"),
                ("training (median per iteration)",
                 _series(seq, ("robot_time_s",), "final_distance_m"), "line"),
                ("evaluation (median)", _series(seq, ("robot_time_s",), "eval_final_distance_m"),
                 "line")]
    panels.append(("final distance", "training robot time (s)", "final distance (m)", distance,
                   True, True))
    success = [("evaluation", _series(evals, ("robot_time_s",), "success_rate"), "line"),
               ("training", _series(seq, ("robot_time_s",), "success_rate"), "line"),
               ("evaluation", _series(seq, ("robot_time_s",), "eval_success_rate"), "line")]
    panels.append(("success rate", "training robot time (s)", "success rate", success,
                   False, False))
    returns = [("per trajectory", _series(data, robot_time, "return"), "dots"),
               ("evaluation (mean)", _series(evals, ("robot_time_s",), "return"), "line"),
               ("training (mean per iteration)", _series(seq, ("robot_time_s",), "mean_return"),
                "line")]
    panels.append(("return", "training robot time (s)", "episode return", returns, False, False))
    losses = [("ensemble (mean over members)", _series(model, ("version",), "val_loss"), "line")]
    panels.append(("model validation loss", "model version", "validation loss", losses,
                   False, True))
    if seq:
        panels.append(("model validation loss", "iteration", "validation loss",
                       [("after fitting", _series(seq, ("iteration",), "model_val_loss"),
                         "line")], False, True))
    panels.append(("data staleness", "training robot time (s)", "policy versions behind",
                   [("per trajectory", _series(data, robot_time, "staleness"), "dots")],
                   False, False))
    panels.append(("policy staleness", "policy version", "model versions behind",
                   [("per policy step", _series(policy, ("version",), "staleness"), "line")],
                   False, False))
    drawn = [p for p in panels if any(s is not None for _, s, _ in p[3])]
    expected = ("sequential",) if mode == "sequential" else ("data", "model", "policy", "eval")
    missing = [name for name in expected if not streams[name]]
    if not drawn:
        raise RunError(f"{run_dir} has no metrics to plot (looked for metrics/data.csv, "
                       f"model.csv, policy.csv, eval.csv, sequential.csv and metrics.csv): "
                       f"the run recorded nothing yet")

    cols = 2 if len(drawn) > 1 else 1
    rows = math.ceil(len(drawn) / cols)
    figure = Figure(figsize=(6.0 * cols, 3.4 * rows + 0.5), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    figure.suptitle(f"{run_dir.name}  ({config.get('task', '?')}, {mode})")
    for index, (title, xlabel, ylabel, series, with_threshold, log_y) in enumerate(drawn):
        axes = figure.add_subplot(rows, cols, index + 1)
        positive = True
        for label, xy, style in series:
            if xy is None:
                continue
            x, y = xy
            positive &= bool(np.all(y > 0))
            if style == "dots":
                axes.plot(x, y, ".", markersize=4, alpha=0.5, label=label)
            else:
                axes.plot(x, y, "-o", markersize=3, linewidth=1.5, label=label)
        if with_threshold and threshold is not None:
            axes.axhline(threshold, color="tab:red", linestyle="--", linewidth=1,
                         label=f"success threshold {threshold:g} m")
        if log_y and positive:
            axes.set_yscale("log")
        if title == "success rate":
            axes.set_ylim(-0.05, 1.05)
        axes.set_title(title)
        axes.set_xlabel(xlabel)
        axes.set_ylabel(ylabel)
        axes.grid(True, alpha=0.3)
        axes.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    figure.savefig(tmp, format="png")
    os.replace(tmp, path)
    return {"path": str(path), "panels": [p[0] for p in drawn], "missing": missing}


# --- 4. all of it ------------------------------------------------------------------------------


def evaluate_run(run_dir: str | Path, episodes: int = 10, video: bool = True, plot: bool = True,
                 seed: int = 0) -> dict:
    """Episodes, video and plot of a run folder, written to run_dir/eval/; a JSON-able dict.

    The dict holds every EvalReport field at the top level (task, policy_version,
    median_final_distance_m, success_rate, success_threshold_m, final_distances_m, ...; None
    when episodes is 0), "video" (the GIF's path or None), "video_mp4", "plot" (the PNG's path
    or None), "report" (the eval.json path), "video_info", "plot_info" and "notes". It is also
    written to run_dir/eval/eval.json.

    episodes 0 with video=False plots the curves only, which works for a run without a policy
    checkpoint. Raises RunError (no such run, no checkpoint when episodes or video need it, no
    metrics when only the plot is asked for) and RenderError (no offscreen OpenGL).
    """
    run_dir = Path(run_dir)
    mode, config, status = read_run_config(run_dir)
    out = run_dir / EVAL_DIR
    notes: list[str] = []
    result: dict = {"run_dir": str(run_dir), "mode": mode, "task": config.get("task"),
                    "state": status.get("state", "unknown")}
    if episodes > 0:
        report = evaluate_policy_checkpoint(run_dir, episodes=episodes, seed=seed)
        result.update(report.to_dict())
    else:
        if episodes < 0:
            raise ConfigError(f"episodes must be >= 0, got {episodes}")
        for key in ("policy_version", "median_final_distance_m", "success_rate",
                    "success_threshold_m"):
            result[key] = None
        threshold = _threshold(config)
        result["success_threshold_m"] = threshold
    out.mkdir(parents=True, exist_ok=True)
    result["video"] = result["video_mp4"] = result["video_info"] = None
    if video:
        info = record_episode_video(run_dir, None, out / VIDEO_NAME, seed=seed)
        result.update(video=info.path, video_mp4=info.mp4_path, video_info=info.to_dict())
        notes += info.notes
        if result.get("policy_version") is None:
            result["policy_version"] = load_policy(run_dir)[1]["version"]
    result["plot"] = result["plot_info"] = None
    if plot:
        try:
            plotted = plot_learning_curves(run_dir, out / PLOT_NAME)
            result.update(plot=plotted["path"], plot_info=plotted)
        except RunError as exc:
            if episodes == 0 and not video:
                raise  # the plot was all that was asked for
            notes.append(f"no plot: {exc}")
    result["notes"] = notes
    result["report"] = str(out / REPORT_NAME)
    write_json(out / REPORT_NAME, result)
    return json.loads(json.dumps(result, default=str))
