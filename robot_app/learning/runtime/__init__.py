"""Where the asynchronous workers run: local processes (the default) or Ray actors.

    from robot_app.learning.runtime import LocalRuntime
    progress = LocalRuntime(config, run_dir).run()

RayRuntime lives in robot_app.learning.runtime.ray_runtime (Ray is an optional extra).
"""

from robot_app.learning.runtime.base import Progress, Runtime, WorkerCrashed
from robot_app.learning.runtime.local import LocalRuntime

__all__ = ["LocalRuntime", "Progress", "Runtime", "WorkerCrashed"]
