"""The experiment pipeline: a grid of (task x method x seed) runs, its aggregate, and the
contact diagnostics of the insertion tasks (docs/results.md).

    robot-app experiments grid --quick --methods async-mbmpo seq-mbmpo sac
    robot-app experiments grid --tasks reach shape_matching lego_stacking \\
        --methods async-mbmpo seq-mbmpo async-metrpo async-meppo sac ppo --seeds 0 1 2 3
    robot-app experiments report --out results/grid       # the aggregate only
    robot-app experiments contact RUN [RUN ...] [--refit 200,200,200 500,500,500]
    robot-app experiments seeds RUN [RUN ...] [--curves PNG]   # per seed, the worst seed

Modules: cell (a cell's settings and folder, its final evaluation), model_based and model_free
(how a cell of each kind runs), methods (the registry of method names), grid (running the
cells, resumable), report (aggregate.json / .md and the plots), contact (where episodes end,
the ensemble's error in and out of contact), seeds (the per-seed table and curves of any run
folders). stable-baselines3 and matplotlib are imported
only where they are used.
"""
