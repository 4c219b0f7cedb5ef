"""robot-app experiments: the experiment pipeline (robot_app.experiments) on the command line.

    robot-app experiments grid [--quick] [--tasks T ...] [--methods M ...] [--seeds N ...]
                               [--budget-s S] [--time-scale X] [--out DIR] [--aggregate-only] ...
    robot-app experiments report [--out DIR]       the aggregate of a grid's finished cells
    robot-app experiments contact RUN [RUN ...] [--refit W,W,W ...] [--last N]
                                  [--refit-seconds S]
    robot-app experiments seeds RUN [RUN ...] [--curves PNG] [--label NAME] [--json]
                                   each seed, the worst seed, their curves

grid exits 0; 1 when a cell failed (its folder is left to rerun); 130 on Ctrl-C (the running
cell restarts); 2 for a bad command line, an unknown task or method, or a finished cell of
--out run with other settings.
"""

from __future__ import annotations

import argparse
from pathlib import Path

GRID_DESCRIPTION = """\
Experiment grid: (task x method x seed) runs, one result.json per cell, then an aggregate.

Every cell writes its run folder OUT/<task>/<method>/seed<N>/ (config.json, status.json,
metrics/eval.csv, checkpoints/) and, once it has finished, result.json there. Re-running the
same command skips every cell that has a result.json; a cell folder without one was interrupted
and is removed and run again from scratch. Model-based methods run at realtime pacing
(--time-scale robot seconds per wall second) up to --budget-s of training robot time; model-free
ones (stable-baselines3) run at fast pacing for --model-free-steps env steps, their robot time
being env steps x control period. Success: the first evaluation that passes, i.e. with at
least 90 % of its episodes (or the task file's pass_rate, shape matching 95 %) below the task's
threshold less the pass margin; a model-based cell also needs its fresh confirmation set to pass.
After the grid (or with --aggregate-only) every result.json under OUT is summarised in
OUT/aggregate.json, OUT/aggregate.md, OUT/curves_<task>.png and OUT/time_to_success.png.
Exit status: 0; 2 for a bad command line (or a finished cell of OUT run with other settings);
1 when a cell failed (its folder is left to rerun); 130 on Ctrl-C (the running cell restarts).
"""


def add_parser(commands) -> None:
    """Add `experiments grid|report|contact|seeds` to the robot-app subcommands."""
    experiments = commands.add_parser(
        "experiments", help="the experiment grid, its aggregate, the contact diagnostics and the "
                                       "per-seed report")
    sub = experiments.add_subparsers(dest="experiments_command", required=True, metavar="COMMAND")
    _add_grid(sub)
    report = sub.add_parser("report", help="aggregate.json / .md and the plots of a grid's "
                                           "finished cells (grid --aggregate-only)")
    report.add_argument("--out", type=Path, default=Path("results/grid"),
                        help="the grid's folder (default results/grid)")
    report.set_defaults(handler=_cmd_experiments_report)
    _add_contact(sub)
    _add_seeds(sub)


def _add_grid(sub) -> None:
    from robot_app.experiments.methods import ISSUE_METHODS, METHODS

    grid = sub.add_parser(
        "grid", help="run (task x method x seed) cells, resumable, then the aggregate",
        description=GRID_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="methods:\n" + "\n".join(f"  {k:22s}{m.about}" for k, m in METHODS.items()))
    grid.add_argument("--tasks", nargs="+", help="default: all three")
    grid.add_argument("--methods", nargs="+", default=list(ISSUE_METHODS),
                      help=f"of: {', '.join(METHODS)} (default: {' '.join(ISSUE_METHODS)})")
    grid.add_argument("--seeds", type=int, nargs="+", help="default: 0 to 9")
    grid.add_argument("--budget-s", type=float, help="model-based robot-time budget (600)")
    grid.add_argument("--time-scale", type=float, help="robot s per wall s, realtime cells (1)")
    grid.add_argument("--eval-episodes", type=int, default=20,
                      help="deterministic episodes per evaluation during training (a "
                           "model-based cell takes its task file's eval_episodes where it "
                           "sets one, as it takes the file's pass_rate)")
    grid.add_argument("--out", type=Path, default=Path("results/grid"))
    grid.add_argument("--full-budget", action="store_true",
                      help="do not stop a cell at its first success: curves over the budget")
    grid.add_argument("--model-free-steps", type=int, help="env steps of sac/ppo (30000)")
    grid.add_argument("--model-free-eval-every", type=int, help="env steps (3000)")
    grid.add_argument("--aggregate-only", action="store_true",
                      help="summarise the result.json files under --out; run nothing")
    grid.add_argument("--quick", action="store_true",
                      help="smoke grid: reach, seed 0, time scale 2, 30 s, 600 model-free steps")
    grid.set_defaults(handler=_cmd_experiments_grid)


def _add_contact(sub) -> None:
    from robot_app.experiments.contact import hidden_sizes

    contact = sub.add_parser(
        "contact", help="what limits the insertion tasks: end poses, model error in contact",
        description="Where a run's episodes end against the goal, and how well its dynamics "
                    "ensemble predicts the arm in contact and out of it (see "
                    "robot_app/experiments/contact.py).")
    contact.add_argument("runs", nargs="+", type=Path,
                         help="run folders (with data/, checkpoints/)")
    contact.add_argument("--refit", nargs="+", type=hidden_sizes, metavar="W,W,W",
                         help="instead of the saved model: fit fresh ensembles of these widths "
                              "on the first 80 %% of each run's trajectories and report their "
                              "errors on the last 20 %% (held out)")
    contact.add_argument("--last", type=int, default=10,
                         help="trajectories (the run's latest) whose end poses are reported")
    contact.add_argument("--refit-seconds", type=float, default=120.0,
                         help="wall-time cap of each refit (s; default 120)")
    contact.set_defaults(handler=_cmd_experiments_contact)


def _add_seeds(sub) -> None:
    seeds = sub.add_parser(
        "seeds", help="per-seed table of run folders of one task: time to the pass, the "
                      "delivered policy's check, the worst seed; their curves",
        description="One row per run folder (a seed): the training robot time to the first "
                    "passing evaluation (resets included), the resets and trajectories up to "
                    "it, the delivered checkpoint and its check (`robot-app eval RUN "
                    "--episodes 50` of that checkpoint), then the median and the worst seed "
                    "(a seed that did not pass counts as the slowest). See "
                    "robot_app/experiments/seeds.py.")
    seeds.add_argument("runs", nargs="+", type=Path, help="run folders, one per seed, one task")
    seeds.add_argument("--curves", type=Path, metavar="PNG",
                       help="also plot the evaluations' final distance against robot time: "
                            "the median over the seeds and their min-max band")
    seeds.add_argument("--label", help="the curve's legend (default: the runs' mode)")
    seeds.add_argument("--json", action="store_true", help="print rows and summary as JSON")
    seeds.set_defaults(handler=_cmd_experiments_seeds)


def _cmd_experiments_grid(args: argparse.Namespace) -> int:
    from robot_app.experiments.cell import Settings
    from robot_app.experiments.grid import DEFAULTS, QUICK, run_experiment_grid

    for key, default in DEFAULTS.items():  # --quick fills only what was not given
        if getattr(args, key) is None:
            setattr(args, key, QUICK[key] if args.quick else default)
    settings = Settings(args.budget_s, args.time_scale, args.eval_episodes, args.full_budget,
                        args.model_free_steps, args.model_free_eval_every)
    return run_experiment_grid(args.out, args.tasks, args.methods, args.seeds, settings,
                               aggregate_only=args.aggregate_only)


def _cmd_experiments_report(args: argparse.Namespace) -> int:
    from robot_app.errors import ConfigError
    from robot_app.experiments.grid import write_report

    if not args.out.is_dir():
        raise ConfigError(f"{args.out} is not a folder: give the --out of a grid")
    print(f"{write_report(args.out)}\naggregate in {args.out}", flush=True)
    return 0


def _cmd_experiments_contact(args: argparse.Namespace) -> int:
    from robot_app.experiments.contact import diagnose

    diagnose(args.runs, refit=args.refit, last=args.last, refit_seconds=args.refit_seconds)
    return 0


def _cmd_experiments_seeds(args: argparse.Namespace) -> int:
    import json

    from robot_app.experiments.seeds import (plot_seed_curves, report_seeds, rows_as_dicts,
                                             seeds_markdown)
    from robot_app.runs import finite_or_null

    rows, summary = report_seeds(args.runs)
    plotted = plot_seed_curves(rows, args.curves, args.label) if args.curves else None
    if args.json:
        print(json.dumps(finite_or_null({"rows": rows_as_dicts(rows), "summary": summary,
                                         "curves": str(plotted) if plotted else None}),
                         indent=2))
    else:
        print(seeds_markdown(rows, summary))
        if plotted:
            print(f"curves in {plotted}")
    return 0
