"""Run folders' JSON and the async config's seeds."""

from __future__ import annotations

import json

import numpy as np

from robot_app.learning.dynamics import DynamicsConfig, EnsembleTrainer
from robot_app.learning.workers import AsyncConfig
from robot_app.runs import read_json, write_json


def test_status_json_is_strict_json_with_null_for_nan_and_infinities(tmp_path):
    path = tmp_path / "status.json"
    write_json(path, {"success_robot_time_s": float("nan"), "best": np.float64("inf"),
                      "counts": [1, float("-inf"), np.int64(3)], "nested": {"x": 0.5}})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    # json.loads with a parse_constant hook raises on NaN/Infinity: a strict parser's view.
    strict = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert strict == {"success_robot_time_s": None, "best": None, "counts": [1, None, 3],
                      "nested": {"x": 0.5}}
    assert read_json(path) == strict


def test_the_ensemble_seed_follows_the_run_seed_unless_given():
    assert AsyncConfig(seed=3).dynamics.seed == 3
    assert AsyncConfig(seed=3, dynamics=DynamicsConfig(ensemble_size=3)).dynamics.seed == 3
    assert AsyncConfig(seed=2, dynamics={"ema_weight": 0.9}).dynamics.seed == 2
    assert AsyncConfig(seed=3, dynamics=DynamicsConfig(seed=9)).dynamics.seed == 9
    # config.json round trip (resume) keeps the resolved seed.
    assert AsyncConfig(**AsyncConfig(seed=4).model_dump(mode="json")).dynamics.seed == 4
    # ...and different run seeds give differently initialised ensembles.
    first = EnsembleTrainer(AsyncConfig(seed=0).dynamics).model
    second = EnsembleTrainer(AsyncConfig(seed=1).dynamics).model
    a = np.concatenate([p.detach().ravel().numpy() for p in first.parameters()])
    b = np.concatenate([p.detach().ravel().numpy() for p in second.parameters()])
    assert a.shape == b.shape and not np.allclose(a, b)
