"""robot_app: teach a PR2 arm contact-rich skills with asynchronous model-based RL.

Importing robot_app registers one gymnasium env per task file in tasks/, as gymnasium's plugin
packages (ale_py, gymnasium_robotics) do since gymnasium 1.0 dropped its entry-point plugins:

    import gymnasium as gym
    import robot_app
    env = gym.make("robot_app/PR2Reach-v0")          # tasks/reach.toml
    env = gym.make("robot_app:robot_app/PR2Reach-v0")  # the same, gymnasium importing robot_app

The registration reads only the file names: MuJoCo, Pinocchio and torch are imported by the
first gym.make, through the entry point "robot_app.env:PR2Env".
"""

from __future__ import annotations

import re

__version__ = "0.1.0"

ENV_NAMESPACE = "robot_app"
_TASK_NAME = re.compile(r"[A-Za-z0-9]+(?:_[A-Za-z0-9]+)*")  # the stems that make a valid id


def env_id(task_name: str) -> str:
    """The gymnasium id of a task: reach -> robot_app/PR2Reach-v0, shape_matching ->
    robot_app/PR2ShapeMatching-v0 (the file name in CamelCase after PR2)."""
    return f"{ENV_NAMESPACE}/PR2{''.join(p[:1].upper() + p[1:] for p in task_name.split('_'))}-v0"


def env_ids() -> dict[str, str]:
    """{env id: task name} for every tasks/*.toml, in name order. A file whose name is not
    letters and digits joined by single underscores (e.g. "my-task.toml") gets no id; it can
    still be loaded by name or path (PR2Env(task=...), robot-app run)."""
    from robot_app.paths import tasks_dir

    ids: dict[str, str] = {}
    for path in sorted(tasks_dir().glob("*.toml")):
        if _TASK_NAME.fullmatch(path.stem):
            ids.setdefault(env_id(path.stem), path.stem)
    return ids


def register_envs() -> dict[str, str]:
    """Register env_ids() with gymnasium (ids already registered are left as they are);
    returns them. Runs on `import robot_app`."""
    import gymnasium as gym

    ids = env_ids()
    for name, task in ids.items():
        if name not in gym.registry:
            gym.register(id=name, entry_point="robot_app.env:PR2Env", kwargs={"task": task})
    return ids


register_envs()
