"""Gym ids come from the task files: `import robot_app` alone registers one env per tasks/*.toml
(reach -> robot_app/PR2Reach-v0), without importing MuJoCo, Pinocchio or torch; gym.make of
each id builds the task's env, which resets and steps. Each check runs in a fresh interpreter,
so that the registration on import is what is tested, not an import done by another test."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
EXPECTED = {"robot_app/PR2Reach-v0": "reach",
            "robot_app/PR2ShapeMatching-v0": "shape_matching",
            "robot_app/PR2LegoStacking-v0": "lego_stacking"}
# In the fresh interpreter: what `import gymnasium, robot_app` registered and imported, then
# every registered robot_app id made, reset and stepped once with zero torque.
PROBE = """
import json, sys
import gymnasium, robot_app
ids = {k: s.kwargs["task"] for k, s in gymnasium.registry.items() if k.startswith("robot_app/")}
heavy = sorted(m for m in ("mujoco", "pinocchio", "torch", "robot_app.env") if m in sys.modules)
steps = {}
for env_id in sorted(ids):
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0)
    steps[env_id] = [list(obs.shape), float(reward), env.unwrapped.task.name, info["robot_time"]]
    env.close()
print(json.dumps({"ids": ids, "heavy_after_import": heavy, "steps": steps}))
"""


def probe(env: dict | None = None) -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                          timeout=240, cwd=ROOT, env={**os.environ, **(env or {})})
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_import_robot_app_registers_an_env_per_task_file_and_each_steps():
    tasks = sorted(p.stem for p in (ROOT / "tasks").glob("*.toml"))
    report = probe()
    assert report["heavy_after_import"] == []  # registration reads file names only
    assert sorted(report["ids"].values()) == tasks
    assert {k: v for k, v in report["ids"].items() if k in EXPECTED} == EXPECTED
    for env_id, task in report["ids"].items():
        shape, reward, name, robot_time = report["steps"][env_id]
        assert shape == [23] and math.isfinite(reward) and name == task, (env_id, report["steps"])
        assert robot_time > 0  # one control tick of robot time passed


def test_a_new_task_file_gets_its_id_without_a_code_change(tmp_path):
    root = tmp_path / "root"
    (root / "tasks").mkdir(parents=True)
    for folder in ("models", "calibration"):
        (root / folder).symlink_to(ROOT / folder)
    text = (ROOT / "tasks" / "reach.toml").read_text()
    (root / "tasks" / "reach.toml").write_text(text)
    (root / "tasks" / "far_reach_2.toml").write_text(text.replace('name = "reach"',
                                                                  'name = "far_reach_2"'))
    shutil.copy(ROOT / "tasks" / "reach.toml", root / "tasks" / "not-an-id.toml")
    report = probe({"ROBOT_APP_ROOT": str(root)})
    # a name that cannot form an id (the hyphen) is left out; it still loads by name or path
    assert report["ids"] == {"robot_app/PR2Reach-v0": "reach",
                             "robot_app/PR2FarReach2-v0": "far_reach_2"}
    assert report["steps"]["robot_app/PR2FarReach2-v0"][2] == "far_reach_2"


def test_the_module_prefix_imports_robot_app_for_gym_make():
    code = ("import gymnasium as gym; e = gym.make('robot_app:robot_app/PR2Reach-v0'); "
            "o, _ = e.reset(seed=0); print(e.unwrapped.task.name, o.shape); e.close()")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "reach (23,)"
