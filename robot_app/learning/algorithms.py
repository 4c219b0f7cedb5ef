"""The names of the policy-improvement algorithms, importable without torch.

    from robot_app.learning.algorithms import ALGORITHMS, Algorithm
    algo: Algorithm = "mbmpo"            # a pydantic field validated against the registry

The registry itself (name -> (config class, improver class)) is
robot_app.learning.improvers.IMPROVERS, which refuses to import unless its names are exactly
these. They live here, apart from it, because the CLI's parser and the panel's form need the
names without paying torch's import (seconds) for every command.
"""

from __future__ import annotations

from typing import Literal

ALGORITHMS = ("mbmpo", "metrpo", "meppo")  # MB-MPO (the default), ME-TRPO, ME-PPO
Algorithm = Literal[ALGORITHMS]  # type: ignore[valid-type]  (the names above, for pydantic)
