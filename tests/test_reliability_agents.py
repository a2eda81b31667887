"""The agent side of per-station reliability: ``TrainConfig.reliability_feature`` (the env's
``fail_prob`` column, carried into the training and evaluation envs and the model file's
metadata, read back by ``agents.load``) and ``TrainConfig.reliability`` (heterogeneous p_j drawn
for every instance a distribution run draws)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from zips import rewrite_zip

import agents
from agents.config import TrainConfig, build_model, env_settings, parse_set, training_distribution
from agents.mixture import MixtureVecEnv
from agents.modelio import META_NAME, ModelFile, save_model
from agents.rollout import run_agent
from agents.selection import FAILURE_EVAL_SEED, held_out_instances
from agents.training import init_from, train
from baselines.heuristics import failure_draws
from uavgbs_env.env import FEATURE_NAMES
from uavgbs_env.errors import ArgumentError, ModelError, UsageError
from uavgbs_env.generator import generate

F = len(FEATURE_NAMES)
SPEC = "beta:8,2"


def _fail_prob(inst) -> np.ndarray:
    return np.where(inst.problem, 1.0 - inst.reliability, 0.0).astype(np.float32)


def _tiny_model(tmp_path, name="m.zip", **kw):
    """A freshly built (untrained) model on a two-slot mixture, saved through save_model."""
    cfg = TrainConfig(distribution=True, n_envs=1, n_steps=16, batch_size=16, **kw).validate()
    venv = MixtureVecEnv(1, distribution=training_distribution(cfg), seed=0, max_candidates=cfg.max_candidates,
                         reliability_feature=cfg.reliability_feature)
    save_model(build_model(cfg, venv), tmp_path / name, cfg)
    return cfg, tmp_path / name


def test_bad_spec_and_combinations_are_one_clear_error():
    for bad, match in (("beta:8", "expected beta:A,B or uniform:LO,HI"), ("beta:-1,2", "must be positive"),
                       ("uniform:0.9,0.5", "expected 0 < LO <= HI <= 1"), ("gamma:1,2", "expected one of")):
        with pytest.raises(ArgumentError, match=match):
            TrainConfig(distribution=True, reliability=bad).validate()
    with pytest.raises(ArgumentError, match="needs distribution"):
        TrainConfig(reliability=SPEC).validate()
    with pytest.raises(ArgumentError, match="reliability_feature"):
        TrainConfig(reliability_feature="yes").validate()  # type: ignore[arg-type]
    # reachable through --set (train.py grows no flag): YAML reads the spec as text
    assert parse_set(f"reliability={SPEC}") == ("reliability", SPEC)
    assert parse_set("reliability_feature=true") == ("reliability_feature", True)
    assert TrainConfig().reliability is None and TrainConfig().reliability_feature is False


def test_the_distribution_draws_per_station_p_in_every_split():
    """Training slots, held-out and failure-evaluation instances: each problem station its own p_j,
    the layouts those of the plain distribution (p drawn after the layout), the splits apart."""
    cfg = TrainConfig(distribution=True, reliability=SPEC).validate()
    held = held_out_instances(2, distribution=training_distribution(cfg))
    plain = held_out_instances(2)
    for h, p in zip(held, plain):
        assert h.heterogeneous and np.array_equal(h.xyz, p.xyz) and h.params == p.params
        assert len(np.unique(h.reliability[h.problem])) > 5
    fail = held_out_instances(1, seed=FAILURE_EVAL_SEED, distribution=training_distribution(cfg))[0]
    assert fail.heterogeneous and not np.array_equal(fail.xyz, held[0].xyz)
    mix = MixtureVecEnv(2, distribution=training_distribution(cfg), seed=0, reliability_feature=True)
    obs = mix.reset()
    assert obs["candidate_features"].shape == (2, 16, F + 1)
    for k, env in enumerate(mix.envs):
        inst = env.instance
        assert inst.heterogeneous and env.reliability_feature
        cm = obs["candidate_mask"][k] > 0
        col = obs["candidate_features"][k][cm, -1]
        want = _fail_prob(inst)[obs["candidates"][k][cm]] if env.failures else np.zeros(cm.sum(), np.float32)
        assert np.array_equal(col, want)
    # seeded: the same slots draw the same p_j again
    again = MixtureVecEnv(2, distribution=training_distribution(cfg), seed=0, reliability_feature=True)
    again.reset()
    assert all(np.array_equal(a.instance.reliability, b.instance.reliability) for a, b in zip(mix.envs, again.envs))


def test_metadata_round_trip(tmp_path):
    """The column lives in the model file's own metadata (uavgbs.json's env), and agents.load
    flies the model with it; a model without it, and a file from before the key, read False."""
    cfg, path = _tiny_model(tmp_path, reliability_feature=True, reliability=SPEC)
    mf = ModelFile(path)
    assert mf.meta["env"]["reliability_feature"] is True and mf.meta["config"]["reliability"] == SPEC
    assert mf.env_settings() == env_settings(cfg)
    assert mf.observation_space["candidate_features"].shape == (16, F + 1)
    agent = agents.load(path)
    assert agent.reliability_feature and agent.env_kwargs["reliability_feature"] is True
    _, off = _tiny_model(tmp_path, "off.zip")
    assert agents.load(off).env_kwargs["reliability_feature"] is False
    assert agents.load("pretrained").env_kwargs["reliability_feature"] is False  # the shipped file has no key
    # a file whose metadata claims the column its network was not built for: refused, not a torch error
    def claiming(value, name: str):
        def edit(entry: str, data: bytes) -> bytes:
            if entry != META_NAME:
                return data
            meta = json.loads(data)
            meta["env"]["reliability_feature"] = value
            return json.dumps(meta).encode()

        rewrite_zip(off, tmp_path / name, edit)
        return tmp_path / name

    with pytest.raises(ModelError, match="candidate features"):
        agents.load(claiming(True, "lying.zip"))
    with pytest.raises(ModelError, match="bad 'env'"):
        agents.load(claiming("yes", "bad.zip"))


def test_fine_tuning_needs_the_same_column(tmp_path):
    _, path = _tiny_model(tmp_path, reliability_feature=True)
    cfg = TrainConfig(distribution=True, n_envs=1, n_steps=16, batch_size=16)
    venv = MixtureVecEnv(1, seed=0)
    with pytest.raises(UsageError, match="fail_prob column"):
        init_from(build_model(cfg, venv), str(path), cfg.to_go_features, cfg.reliability_feature)


def test_tiny_training_run_saves_loads_and_flies_with_the_column(tmp_path):
    cfg = TrainConfig(distribution=True, reliability=SPEC, reliability_feature=True, timesteps=256, n_envs=2,
                      n_steps=64, batch_size=64, n_epochs=1, eval_freq=10**9, eval_instances=1,
                      eval_failure_instances=1, eval_failure_episodes=2, out=str(tmp_path / "run"), progress=False,
                      threads=1, bc="to_go_length", bc_episodes=2, bc_epochs=1)
    st = train(cfg, log=lambda *a: None)
    assert st["timesteps"] >= 256 and st["config"]["reliability"] == SPEC and st["bc"]["epochs"] == 1
    assert agents.load(str(tmp_path / "run" / "clone.zip")).reliability_feature  # the cloning data had the column
    agent = agents.load(str(tmp_path / "run"))
    assert agent.reliability_feature
    inst = generate(120, seed=5, reliability=SPEC)
    assert inst.heterogeneous
    from agents.envs import eval_env

    env = eval_env(inst, failures=True, **agent.env_kwargs)
    obs, _ = env.reset(seed=0)
    assert env.feature_names[-1] == "fail_prob" and obs["candidate_features"].shape == (16, F + 1)
    assert np.array_equal(obs["nodes"][:, -1] if "nodes" in obs else _fail_prob(inst), _fail_prob(inst))
    cm = obs["candidate_mask"] > 0
    assert np.array_equal(obs["candidate_features"][cm, -1], _fail_prob(inst)[obs["candidates"][cm]])
    ep = run_agent(agent, inst, failure_draws(inst, 1, 0)[0])  # a closed-loop episode on the column
    assert ep.route[0] == inst.start and ep.reason
