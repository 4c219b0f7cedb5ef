"""A run folder's policy, its deterministic evaluation episodes, and all of evaluate_run."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from robot_app.errors import ConfigError
from robot_app.evaluation.plots import PLOT_NAME, _threshold, plot_learning_curves
from robot_app.evaluation.run_policy import episode_seeds, load_policy, read_run_config  # noqa: F401
from robot_app.evaluation.video import VIDEO_NAME, record_episode_video
from robot_app.learning.planner import check_planner
from robot_app.runs import RunError, run_task, write_json

EVAL_DIR = "eval"
REPORT_NAME = "eval.json"


def eval_file_names(planner: str | None, seed: int = 0,
                    in_run_starts: bool = False) -> tuple[str, str]:
    """(report, video) file names in RUN/eval/ for the policy alone or through a planner, on
    the reset seeds of `seed` (episode_seeds) or on those of the in-run evaluation the
    checkpoint was saved for (in_run_starts).

    Only the policy alone on seed 0, the same starts for every run, writes the plain check
    (eval.json, episode.gif), which `robot-app experiments seeds` reads and the panel replays.
    A planner's evaluation (eval_mppi.json, episode_mppi.gif), one on other starts
    (eval_seed3.json, episode_seed3.gif; the in-run starts: eval_inrun.json) or both
    (eval_mppi_seed3.json) get their own files, so that they never replace it.
    """
    if seed < 0:
        raise ConfigError(f"seed must be >= 0, got {seed}")
    if in_run_starts and seed:
        raise ConfigError("the in-run starts are the in-run evaluation's own reset seeds: "
                          "give no seed with them")
    suffix = ((f"_{planner}" if planner else "") + (f"_seed{seed}" if seed else "")
              + ("_inrun" if in_run_starts else ""))
    if not suffix:
        return REPORT_NAME, VIDEO_NAME
    return f"eval{suffix}.json", f"episode{suffix}.gif"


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
    checkpoint: str = ""  # the file evaluated (a run delivers success.pt, else best.pt, ...)
    # "mppi": the policy acted through the planner (robot_app.learning.planner) on the run's
    # last ensemble; "": the policy alone. plan_ms: the planner's time per control period
    # (p50, p95, max; ms), against the task's period.
    planner: str = ""
    plan_ms: dict = field(default_factory=dict)
    # On the in-run starts (in_run_starts_of): the in-run evaluation the checkpoint was saved
    # for, as the run recorded it (policy_version, robot_time_s, episodes, success_rate,
    # pass_rate, ...), to compare with this replay's success_rate; {} otherwise.
    in_run: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def in_run_starts_of(info: dict) -> tuple[list[int], dict]:
    """(reset seeds, evaluation) of the in-run evaluation a policy checkpoint was saved for
    (info: run_policy.load_policy's; robot_app.learning.delivery.saved_evaluation), the
    seeds in the order its episodes ran. Raises RunError for a checkpoint saved for no
    evaluation (policy.pt) or before evaluations kept their reset seeds."""
    name = Path(info["checkpoint"]).name
    evaluation = info.get("evaluation")
    if not evaluation:
        raise RunError(
            f"{name} was not saved for an in-run evaluation (only success.pt and best.pt are), "
            f"so it has no in-run starts to replay: give --checkpoint success.pt or best.pt, "
            f"or evaluate it on fresh starts (leave out --in-run-starts)")
    seeds = evaluation.get("reset_seeds")
    if not seeds:
        raise RunError(
            f"{name} was saved before in-run evaluations kept their reset seeds, so its "
            f"evaluation cannot be replayed; evaluate it on fresh starts (leave out "
            f"--in-run-starts)")
    return [int(s) for s in seeds], {k: v for k, v in evaluation.items() if k != "reset_seeds"}


def evaluate_policy_checkpoint(run_dir: str | Path, episodes: int | None = 10, seed: int = 0,
                               checkpoint: str | None = None, planner: str | None = None,
                               planner_config=None, in_run_starts: bool = False) -> EvalReport:
    """Run `episodes` deterministic episodes of run_dir's policy checkpoint (MuJoCo, fast).

    checkpoint: a file name in run_dir/checkpoints/ (success.pt, best.pt, policy.pt: the last
    policy); None: the run's delivered policy (see load_policy). planner: None (the policy
    alone) or "mppi": the policy through robot_app.learning.planner.PolicyMPPI on the run's
    last ensemble (checkpoints/model.pt), same reset seeds; planner_config: its PlannerConfig
    (None: the defaults).

    in_run_starts: the reset seeds of the in-run evaluation the checkpoint was saved for
    (in_run_starts_of), all of them, instead of those of `seed`: the deterministic replay of
    that evaluation, whose record lands in the report's in_run. episodes must then be None or
    their number.

    Success is the env's: final distance (norm of the 9-vector of point errors, m) below the
    task's success_threshold_m. Raises RunError (see load_policy, in_run_starts_of) and
    ConfigError (a ValueError) for episodes < 1.
    """
    from robot_app.env import PR2Env
    from robot_app.learning.planner import planner_for_run
    from robot_app.learning.steps import collect_episode, evaluate_deterministic

    check_planner(planner)
    eval_file_names(planner, seed, in_run_starts)  # refuses a seed with the in-run starts
    if not in_run_starts and (episodes is None or episodes < 1):
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    policy, info = load_policy(run_dir, checkpoint)
    in_run: dict = {}
    if in_run_starts:
        seeds, in_run = in_run_starts_of(info)
        if episodes is not None and episodes != len(seeds):
            raise ConfigError(
                f"the in-run evaluation {Path(info['checkpoint']).name} was saved for ran "
                f"{len(seeds)} episodes, and a replay runs all of them: leave out episodes "
                f"(got {episodes})")
    else:
        seeds = episode_seeds(seed, episodes)
    task = run_task(run_dir, info["task"])  # RUN/task.toml: the task it trained on
    report = EvalReport(run_dir=str(run_dir), task=task.name, mode=info["mode"],
                        policy_version=info["version"], policy_steps=info["steps"],
                        episodes=len(seeds), seed=seed,
                        success_threshold_m=float(task.success_threshold_m),
                        horizon_steps=int(task.control.horizon_steps),
                        seeds=seeds, checkpoint=info["checkpoint"], in_run=in_run)
    started = time.monotonic()
    mppi = planner_for_run(run_dir, policy, task, planner_config) if planner else None
    plan_ms: list[float] = []
    env = PR2Env(task, pacing="fast")
    try:
        if mppi is None:
            episodes = evaluate_deterministic(env, policy, None, report.seeds)
        else:
            episodes = []
            for episode_seed in report.seeds:
                mppi.reset()
                episodes.append(collect_episode(env, timed(mppi.act, plan_ms), episode_seed))
    finally:
        env.close()
    if mppi is not None:
        report.planner = planner
        report.plan_ms = {name: float(np.percentile(plan_ms, q)) for name, q
                          in (("p50", 50), ("p95", 95), ("max", 100))}
    report.final_distances_m = [e.final_distance_m for e in episodes]
    report.successes = [e.success for e in episodes]
    report.returns = [e.episode_return for e in episodes]
    report.steps = [e.steps for e in episodes]
    report.wall_s = time.monotonic() - started
    report.median_final_distance_m = float(np.median(report.final_distances_m))
    report.success_rate = float(np.mean(report.successes))
    report.mean_return = float(np.mean(report.returns))
    return report


def timed(act, times_ms: list[float]):
    """act, appending each call's wall time (ms) to times_ms."""
    def wrapped(obs):
        began = time.perf_counter()
        action = act(obs)
        times_ms.append((time.perf_counter() - began) * 1e3)
        return action
    return wrapped


# --- 4. all of it ------------------------------------------------------------------------------


def evaluate_run(run_dir: str | Path, episodes: int | None = 10, video: bool = True,
                 plot: bool = True, seed: int = 0, checkpoint: str | None = None,
                 planner: str | None = None, in_run_starts: bool = False) -> dict:
    """Episodes, video and plot of a run folder, written to run_dir/eval/; a JSON-able dict.

    The dict holds every EvalReport field at the top level (task, policy_version,
    median_final_distance_m, success_rate, success_threshold_m, final_distances_m, ...; None
    when episodes is 0), "video" (the GIF's path or None), "video_mp4", "plot" (the PNG's path
    or None), "report" (the eval.json path), "video_info", "plot_info" and "notes". It is also
    written to run_dir/eval/eval.json; through a planner, to eval_<planner>.json with the video
    episode_<planner>.gif (eval_file_names), leaving the plain check and video as they were.
    in_run_starts: replay the in-run evaluation the checkpoint was saved for, on its reset seeds
    (evaluate_policy_checkpoint; episodes None), to eval_inrun.json; the video is its first
    episode.

    episodes 0 with video=False plots the curves only, which works for a run without a policy
    checkpoint. Raises RunError (no such run, no checkpoint when episodes or video need it, no
    metrics when only the plot is asked for) and RenderError (no offscreen OpenGL).
    """
    run_dir = Path(run_dir)
    check_planner(planner)
    mode, config, status = read_run_config(run_dir)
    out = run_dir / EVAL_DIR
    report_name, video_name = eval_file_names(planner, seed, in_run_starts)
    notes: list[str] = []
    result: dict = {"run_dir": str(run_dir), "mode": mode, "task": config.get("task"),
                    "state": status.get("state", "unknown")}
    first_seed = None  # the video's reset seed (None: episode_seeds(seed, 1)[0])
    if episodes is None and not in_run_starts:
        raise ConfigError("episodes must be a number >= 0 (None only with in_run_starts)")
    if in_run_starts or episodes > 0:
        report = evaluate_policy_checkpoint(run_dir, episodes=episodes, seed=seed,
                                            checkpoint=checkpoint, planner=planner,
                                            in_run_starts=in_run_starts)
        result.update(report.to_dict())
        first_seed = report.seeds[0] if in_run_starts else None
    else:
        if episodes < 0:
            raise ConfigError(f"episodes must be >= 0, got {episodes}")
        for key in ("policy_version", "median_final_distance_m", "success_rate",
                    "success_threshold_m"):
            result[key] = None
        threshold = _threshold(run_dir, config)
        result["success_threshold_m"] = threshold
    out.mkdir(parents=True, exist_ok=True)
    result["video"] = result["video_mp4"] = result["video_info"] = None
    if video:
        info = record_episode_video(run_dir, None, out / video_name, seed=seed,
                                    checkpoint=checkpoint, planner=planner,
                                    episode_seed=first_seed)
        result.update(video=info.path, video_mp4=info.mp4_path, video_info=info.to_dict())
        notes += info.notes
        if result.get("policy_version") is None:
            result["policy_version"] = load_policy(run_dir, checkpoint)[1]["version"]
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
    result["report"] = str(out / report_name)
    write_json(out / report_name, result)
    return json.loads(json.dumps(result, default=str))
