"""Evaluate a run folder: deterministic episodes, an episode video and the learning curves.

    from robot_app.evaluation import evaluate_run
    result = evaluate_run("runs/20250101-120000-reach-async", episodes=10)
    # writes RUN/eval/eval.json, RUN/eval/episode.gif, RUN/eval/learning_curves.png
    # (planner="mppi": eval_mppi.json and episode_mppi.gif instead, beside the plain ones)

    evaluate_policy_checkpoint(run_dir, episodes=10, seed=0) -> EvalReport   (episodes.py)
    record_episode_video(source, task, path, width=320, height=240, fps=10, seed=0) -> VideoInfo
                                                                             (video.py)
    plot_learning_curves(run_dir, path) -> dict (path, panels drawn, streams missing) (plots.py)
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

from robot_app.evaluation.episodes import (  # noqa: E402
    EVAL_DIR,
    REPORT_NAME,
    EvalReport,
    episode_seeds,
    eval_file_names,
    evaluate_policy_checkpoint,
    evaluate_run,
    load_policy,
    read_run_config,
)
from robot_app.evaluation.plots import PLOT_NAME, plot_learning_curves  # noqa: E402
from robot_app.evaluation.video import (  # noqa: E402
    VIDEO_MP4_NAME,
    VIDEO_NAME,
    RenderError,
    VideoInfo,
    record_episode_video,
)

__all__ = ["EVAL_DIR", "PLOT_NAME", "REPORT_NAME", "VIDEO_MP4_NAME", "VIDEO_NAME", "EvalReport",
           "RenderError", "VideoInfo", "episode_seeds", "eval_file_names",
           "evaluate_policy_checkpoint",
           "evaluate_run", "load_policy", "plot_learning_curves", "read_run_config",
           "record_episode_video"]
