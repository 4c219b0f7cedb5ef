"""Named views over the fixed memory layouts of the model and policy parameter servers.

    payload = ModelPayload(ensemble=trainer.export_params(), start_obs=..., obs_mean=...,
                           obs_std=..., transitions=n)
    servers.model.push(version, payload.to_params())        # {name: array}, the server layout
    got = servers.model.pull(newer_than=seen)
    payload = ModelPayload.from_params(got[1])               # fields, not string keys

A server holds one ParamLayout (robot_app.learning.servers) fixed at the run's start, so every
payload of a run has the same names, shapes and dtypes: `template(config)` gives it. The views
copy nothing; the arrays are the pulled copies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_app.learning.dynamics import DynamicsEnsemble
from robot_app.learning.improvers import IMPROVERS
from robot_app.learning.policy import GaussianMLPPolicy
from robot_app.learning.servers import Params
from robot_app.types import N_JOINTS, OBS_DIM


def ensemble_of(config) -> DynamicsEnsemble:
    """An (untrained) ensemble of the config's dynamics sizes (config: an AsyncConfig)."""
    d = config.dynamics
    return DynamicsEnsemble(d.ensemble_size, d.hidden_sizes, d.activation,
                            points_from_joints=d.points_from_joints)


@dataclass(frozen=True, kw_only=True)
class ModelPayload:
    """What the model worker publishes.

    ensemble: DynamicsEnsemble.export_params() (weights and normalisers, name -> array).
    start_obs (S, 23) float32: real start states for imagination, drawn from every episode's
    first observation. obs_mean, obs_std (23,) float64: the policy's observation normaliser,
    fixed from the first data. transitions: how many the model has been given.
    """

    ensemble: Params
    start_obs: np.ndarray
    obs_mean: np.ndarray
    obs_std: np.ndarray
    transitions: int

    EXTRA = ("start_obs", "obs_mean", "obs_std", "transitions")  # the keys beside the ensemble's

    def to_params(self) -> Params:
        clash = set(self.ensemble) & set(self.EXTRA)
        if clash:
            raise ValueError(f"ensemble parameter names {sorted(clash)} clash with the payload's")
        return {**self.ensemble, "start_obs": np.asarray(self.start_obs, np.float32),
                "obs_mean": np.asarray(self.obs_mean, np.float64),
                "obs_std": np.asarray(self.obs_std, np.float64),
                "transitions": np.array([self.transitions], np.int64)}

    @classmethod
    def from_params(cls, params: Params) -> ModelPayload:
        return cls(ensemble={k: v for k, v in params.items() if k not in cls.EXTRA},
                   start_obs=params["start_obs"], obs_mean=params["obs_mean"],
                   obs_std=params["obs_std"], transitions=int(params["transitions"][0]))

    @classmethod
    def template(cls, config) -> Params:
        """Zeros in the layout of config's (an AsyncConfig's) model server."""
        return cls(ensemble=ensemble_of(config).export_params(),
                   start_obs=np.zeros((config.start_states, OBS_DIM), np.float32),
                   obs_mean=np.zeros(OBS_DIM), obs_std=np.ones(OBS_DIM),
                   transitions=0).to_params()


@dataclass(frozen=True, kw_only=True)
class PolicyPayload:
    """What the policy worker publishes.

    theta (P,) float64: the policy's flat parameters (GaussianMLPPolicy.get_flat_params).
    model_version: the model it was improved on; model_steps: policy steps taken on that model
    (in_order waits on it). adapted (K, P) float64: every member's adaptation, for an adapting
    improver (MB-MPO; steps.member_params), else None. averaged (P,) float64: with
    deploy_average_steps, the Polyak average of the deployed parameters over the policy steps
    (polyak_average), which is then what is deployed; else None. restarts: how many of the
    evaluator's restarts (RestartPayload) the policy worker had taken when it published this,
    so the evaluator knows whether a version descends from its latest restart.
    """

    theta: np.ndarray
    model_version: int
    model_steps: int = 0
    adapted: np.ndarray | None = None
    averaged: np.ndarray | None = None
    restarts: int = 0

    @property
    def latest(self) -> np.ndarray:
        """This step's own deployable parameters (steps.deploy): the mean of the members'
        adaptations for MB-MPO, the policy itself otherwise."""
        return self.adapted.mean(0) if self.adapted is not None else self.theta

    @property
    def deployed(self) -> np.ndarray:
        """The flat parameters to act with outside training, which the evaluator measures and
        a run delivers: the Polyak average where the run keeps one, else `latest`."""
        return self.averaged if self.averaged is not None else self.latest

    def to_params(self) -> Params:
        params = {"theta": np.asarray(self.theta, np.float64),
                  "model_version": np.array([self.model_version], np.int64),
                  "model_steps": np.array([self.model_steps], np.int64),
                  "restarts": np.array([self.restarts], np.int64)}
        if self.adapted is not None:
            params["adapted"] = np.asarray(self.adapted, np.float64)
        if self.averaged is not None:
            params["averaged"] = np.asarray(self.averaged, np.float64)
        return params

    @classmethod
    def from_params(cls, params: Params) -> PolicyPayload:
        return cls(theta=params["theta"], model_version=int(params["model_version"][0]),
                   model_steps=int(params["model_steps"][0]), adapted=params.get("adapted"),
                   averaged=params.get("averaged"), restarts=int(params["restarts"][0]))

    @classmethod
    def template(cls, config) -> Params:
        """Zeros in the layout of config's policy server (adapted rows only for an adapting
        improver; the average only with deploy_average_steps)."""
        size = GaussianMLPPolicy(OBS_DIM, N_JOINTS).num_flat_params
        adapts = IMPROVERS[config.algo][1].adapts
        averages = getattr(config, "deploy_average_steps", None) is not None
        return cls(theta=np.zeros(size), model_version=0,
                   adapted=np.zeros((config.dynamics.ensemble_size, size)) if adapts else None,
                   averaged=np.zeros(size) if averages else None).to_params()


@dataclass(frozen=True, kw_only=True)
class RestartPayload:
    """What the evaluator sends the policy worker back to (AsyncConfig.restart_drop): the best
    evaluated version's parameters, as checkpoints/best.pt holds them.

    theta (P,) float64: its training parameters, which the next policy step starts from;
    deployed (P,) float64: what acted in its evaluation (a Polyak average restarts from it);
    source_version: the policy version they were (for the record). The server's version counts
    the restarts sent.
    """

    theta: np.ndarray
    deployed: np.ndarray
    source_version: int

    def to_params(self) -> Params:
        return {"theta": np.asarray(self.theta, np.float64),
                "deployed": np.asarray(self.deployed, np.float64),
                "source_version": np.array([self.source_version], np.int64)}

    @classmethod
    def from_params(cls, params: Params) -> RestartPayload:
        return cls(theta=params["theta"], deployed=params["deployed"],
                   source_version=int(params["source_version"][0]))

    @classmethod
    def template(cls) -> Params:
        size = GaussianMLPPolicy(OBS_DIM, N_JOINTS).num_flat_params
        return cls(theta=np.zeros(size), deployed=np.zeros(size), source_version=0).to_params()


def polyak_average(average: np.ndarray | None, latest: np.ndarray, steps: int) -> np.ndarray:
    """The exponential moving average of the deployed parameters, one update per policy step:
    average + (latest - average) / steps, so a step's weight decays with a time constant of
    `steps` policy steps; the first update (average None) starts it at `latest`.

    Why: on the insertion tasks consecutive versions, a few policy steps apart, move in and out
    of the seating more than their evaluations' binomial noise explains (docs/results.md 0.12);
    inside MB-MPO's trust region the versions are close, so their average is a policy too, one
    that does not carry the last step's swing. The data workers still explore with the latest
    adaptations: only what is evaluated, delivered and checkpointed as deployed is averaged.
    Measured on lego (docs/results.md 0.13, 10 steps): it takes out the step-to-step swing but
    not a slower drift over tens of seconds, and delivered no better; hence off by default.
    """
    if steps < 1:
        raise ValueError(f"the Polyak average needs steps >= 1, not {steps}")
    if average is None:
        return np.array(latest, np.float64, copy=True)
    return average + (np.asarray(latest, np.float64) - average) / steps


def model_payload_template(config) -> Params:
    return ModelPayload.template(config)


def policy_payload_template(config) -> Params:
    return PolicyPayload.template(config)


def deployed_theta(payload: Params) -> np.ndarray:
    """PolicyPayload.deployed of a pulled {name: array}."""
    return PolicyPayload.from_params(payload).deployed
