"""The training paths: the SB3 adapter over the batched env (lockstep with DummyVecEnv over
scalar envs), the distribution and its mixture env, fine-tuning from the shipped weights,
and the main job's defaults."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv
from zips import rewrite_zip

from agents.config import MAIN_JOB_INSTANCE, TrainConfig, build_model
from agents.envs import env_factory, native_vec_env
from agents.mixture import MixtureVecEnv
from agents.selection import score
from agents.training import init_from, train
from agents.vec import SB3VecEnv
from baselines.labels import solve
from uavgbs_env.distribution import InstanceDistribution
from uavgbs_env.loaders import resolve_instance
from uavgbs_env.params import PRESETS

ROOT = Path(__file__).resolve().parents[1]


def test_sb3_adapter_equals_dummy_vec_env(ds1):
    """Same actions, failures off: the batched adapter and SB3's DummyVecEnv of scalar envs give
    the same observations, rewards, dones and terminal observations (same-step reset)."""
    N, K = 8, 16
    kw = dict(instance=ds1, failures=False, max_steps=64, max_candidates=K)
    a = SB3VecEnv(native_vec_env(N, **kw), seed=0)
    b = DummyVecEnv([env_factory(k, **kw) for k in range(N)])
    oa, ob = a.reset(), b.reset()
    rng = np.random.default_rng(0)
    dones = 0
    for _ in range(600):
        for k in oa:
            assert np.array_equal(oa[k], ob[k]), k
        ma = np.stack(a.env_method("action_masks"))
        mb = np.stack(b.env_method("action_masks"))
        assert np.array_equal(ma, mb)
        acts = np.array([rng.choice(np.flatnonzero(m)) for m in ma])
        oa, ra, da, ia = a.step(acts)
        ob, rb, db, ib = b.step(acts)
        assert np.allclose(ra, rb, rtol=0, atol=1e-6) and np.array_equal(da, db)
        for e in np.flatnonzero(da):
            dones += 1
            for k in oa:
                assert np.array_equal(ia[e]["terminal_observation"][k], ib[e]["terminal_observation"][k])
            assert ia[e]["is_success"] == ib[e]["is_success"] and ia[e]["episode"]["l"] == ib[e]["episode"]["l"]
    assert dones > 20


def test_distribution_is_seeded_and_in_range():
    d = InstanceDistribution()
    a = [d.sample(np.random.default_rng(7)) for _ in range(2)]
    assert np.array_equal(a[0].xyz, a[1].xyz) and a[0].params == a[1].params
    rng = np.random.default_rng(0)
    lo = {k: min(PRESETS["ds1"].to_dict()[k], PRESETS["ds2"].to_dict()[k]) for k in ("alpha1", "theta")}
    for _ in range(30):
        inst = d.sample(rng)
        assert d.n_range[0] <= inst.n_stations <= d.n_range[1]
        assert d.p_range[0] <= inst.params.p <= d.p_range[1]
        assert inst.params.alpha1 >= lo["alpha1"] * 0.5 and inst.params.theta >= lo["theta"] * 0.5


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_mixture_env_trains_and_pads(tmp_path):
    env = MixtureVecEnv(4, seed=0, max_candidates=16, episodes_per_instance=1)
    obs = env.reset()
    assert env.observation_space.contains({k: v[0] for k, v in obs.items()})
    m = env.action_masks()
    assert m.shape == (4, env.n_max) and m.any(axis=1).all()
    for _ in range(200):
        acts = np.array([np.flatnonzero(row)[0] if row.any() else 0 for row in env.action_masks()])
        env.step(acts)
    assert env.instances_drawn > 4  # slots redrew their instances
    cfg = TrainConfig(distribution=True, timesteps=512, n_envs=4, n_steps=64, batch_size=128, n_epochs=1,
                      eval_freq=10**9, eval_instances=1, eval_failure_instances=1, eval_failure_episodes=3,
                      bc="to_go_length", bc_episodes=2, bc_epochs=2, out=str(tmp_path / "mix"), progress=False)
    st = train(cfg, log=lambda *a: None)
    assert st["timesteps"] >= 512 and (tmp_path / "mix" / "best_model.zip").exists()
    import agents

    clone = agents.load(str(tmp_path / "mix" / "clone.zip"))  # the clone before PPO, kept apart
    assert clone.model.num_timesteps == 0 and st["bc"]["epochs"] == 2
    # model selection saw the failure evaluation: count + failure success, then success, then length
    ev = st["last_eval"]
    assert 0 <= ev["failure_success_rate"] <= 1 and len(st["best_score"]) == 3
    with open(tmp_path / "mix" / "eval.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert all(r["failure_success_rate"] != "" for r in rows)


def test_bc_replay_pulls_the_policy_back_to_the_teacher(tmp_path):
    """--bc-replay: cloning minibatches between PPO updates lower the cloning loss of a
    policy that PPO moved (and are logged); the anchor needs --bc."""
    import torch

    from agents.imitation import replay_step
    from uavgbs_env.generator import generate

    cfg = TrainConfig(instance="generated:150:4", bc="to_go_length", bc_episodes=6, bc_epochs=1, bc_replay=4,
                      max_candidates=16, n_envs=2, n_steps=8, batch_size=16)
    inst = generate(150, 4)
    from agents.imitation import behaviour_clone

    venv = SB3VecEnv(native_vec_env(2, instance=inst, max_candidates=16), seed=0)
    model = build_model(cfg, venv)
    keep: dict = {}
    behaviour_clone(model, cfg, inst, None, log=lambda *_: None, keep=keep)
    assert len(keep["slot"]) > 10
    g = torch.Generator().manual_seed(0)
    first = replay_step(model.policy, keep, g, 1)
    for _ in range(10):
        last = replay_step(model.policy, keep, g, 20)
    assert last < first
    spec = importlib.util.spec_from_file_location("train_main", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(SystemExit):
        mod.parse_args(["--config", "recipes/generalist.yaml", "--bc", "none"])  # bc_replay 16 needs bc
    cfg2 = TrainConfig(instance="generated:150:4", bc="to_go_length", bc_episodes=4, bc_epochs=1, bc_replay=2,
                       timesteps=64, n_envs=2, n_steps=16, batch_size=16, n_epochs=1, eval_freq=10**9,
                       out=str(tmp_path / "replay"), progress=False)
    train(cfg2, log=lambda *a: None)
    with open(next((tmp_path / "replay" / "logs").glob("run-*/progress.csv"))) as fh:
        assert "train/bc_replay_ce" in fh.readline()


def test_generalist_selection_weighs_count_and_failures():
    """Run 19's case: a later model with more successes but fewer optimal counts and failure
    successes must not replace its clone (success first did)."""
    clone = {"success_rate": 0.9375, "optimal_count_rate": 0.906, "mean_count_gap": 0.07, "mean_length_gap": 1.06,
             "failure_success_rate": 0.97}
    final = {"success_rate": 0.969, "optimal_count_rate": 0.875, "mean_count_gap": 0.10, "mean_length_gap": 1.25,
             "failure_success_rate": 0.95}
    assert score(clone, False, distribution=True) > score(final, False, distribution=True)
    assert score(final, False) > score(clone, False)  # without a failure evaluation: success first
    # a tie on the sum goes to deterministic success, then the shorter length gap
    tie = {**clone, "optimal_count_rate": 0.876, "failure_success_rate": 1.0}
    assert score(tie, False, distribution=True)[0] == score(clone, False, distribution=True)[0]
    # one instance with failures: at equal failure success a failures-off route with 30 extra stations loses
    start = {"success_rate": 1.0, "mean_count_gap": 0.0, "optimal_count_rate": 1.0, "mean_length_gap": 0.0,
             "failure_success_rate": 1.0, "failure_mean_count": 9.5, "failure_mean_length": 1.2e5}
    drift = {**start, "mean_count_gap": 30.0, "failure_mean_count": 9.2}
    assert score(start, True) > score(drift, True)


def test_failure_evaluation_flies_the_draws_fly_does(ds1):
    """The training-time failure evaluation and ``uavgbs fly`` meet the same failures for a seed."""
    import agents
    from agents.selection import evaluate_failures
    from uavgbs.fly import fly
    from uavgbs.policies import make_runner

    agent = agents.load("pretrained")
    ev = evaluate_failures(agent, [ds1], 40, seed=3)
    r = fly(ds1, make_runner("agent-net:pretrained"), 40, seed=3)
    assert ev["failure_success_rate"] == r["successes"] / 40
    assert ev["failure_mean_length"] == pytest.approx(r["mean_length"], rel=1e-12)


def test_fine_tuning_starts_from_the_shipped_weights(ds1):
    import agents
    from agents.modelio import ModelFile
    from agents.pretrained import model_path

    shipped = ModelFile(model_path()).meta["config"]
    cfg = TrainConfig(n_envs=2, n_steps=64, batch_size=64, embed_dim=shipped["embed_dim"],
                      attention_layers=shipped["attention_layers"])
    venv = SB3VecEnv(native_vec_env(2, instance=ds1, max_candidates=16), seed=0)
    model = build_model(cfg, venv)
    info = init_from(model, "pretrained")
    src = agents.load("pretrained")
    for (k, v), (k2, v2) in zip(model.policy.net.state_dict().items(), src.policy.net.state_dict().items()):
        assert k == k2 and th.equal(v, v2)
    assert info["init"] == "pretrained"


def test_main_job_defaults(tmp_path):
    """python train.py runs recipes/main.yaml: failures on, on an instance where they matter
    (named by a spec), from the shipped weights in the shipped network's shape; the other
    recipes parse, and the generalist's is budgeted in steps with its seed."""
    spec = importlib.util.spec_from_file_location("train_main", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg, given, recipe = mod.parse_args([])
    assert recipe == "recipes/main.yaml" and not given
    assert cfg.failures and cfg.init == "pretrained" and cfg.instance == MAIN_JOB_INSTANCE
    assert TrainConfig() != cfg and not TrainConfig().failures  # the recipe says so, not a hidden default
    from agents.modelio import ModelFile
    from agents.pretrained import model_path

    shipped = ModelFile(model_path()).meta["config"]
    assert (cfg.embed_dim, cfg.attention_layers) == (shipped["embed_dim"], shipped["attention_layers"])
    assert mod.parse_args(["--set", "attention_layers=2"])[0].attention_layers == 2
    gen, _, _ = mod.parse_args(["--config", "recipes/generalist.yaml"])
    # the recipe is the shipped run's configuration: every field TrainConfig still has, but the
    # output folder, the budget (then a wall-time limit, now its update count in steps) and the two
    # settings that make a re-run fit 30 minutes (docs/pretrained.md: half the cloning passes, two
    # learner threads), which must be exactly these
    import dataclasses

    speed = {"bc_epochs": (50, 100), "threads": (2, 1)}  # recipe, shipped
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    for key in sorted(fields & set(shipped) - {"out", "timesteps", "time_limit"}):
        want = speed[key] if key in speed else (shipped[key], shipped[key])
        assert (getattr(gen, key), shipped[key]) == want, key
    assert gen.candidate_order == (shipped.get("candidate_order") or "b")  # run 27 predates the key: b then
    assert gen.time_limit is None and gen.timesteps == 209 * gen.n_envs * gen.n_steps
    single, _, _ = mod.parse_args(["--config", "recipes/single.yaml", "--instance", "generated:50:1"])
    assert not single.failures and single.init == "none" and not single.to_go_features
    opt = solve(resolve_instance(MAIN_JOB_INSTANCE))
    assert opt.success_probability < 0.5  # failures matter: the optimum fails more often than not


def test_train_py_help_and_overrides(capsys):
    """--help lists at most 25 options; --set reads YAML values and refuses unknown keys and
    bad values in one line naming the key."""
    spec = importlib.util.spec_from_file_location("train_main", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    n = sum(1 for a in mod.build_parser()._actions)
    assert n <= 25, n
    cfg = mod.parse_args(["--set", "learning_rate=1e-4", "--set", "to_go_features=false", "--set",
                          "candidate_order=b", "--timesteps", "5000"])[0]
    assert cfg.learning_rate == 1e-4 and not cfg.to_go_features and cfg.timesteps == 5000
    for argv, msg in ((["--set", "nope=1"], "unknown key 'nope'"), (["--set", "n_epochs=two"], "n_epochs"),
                      (["--set", "gamma=2"], "gamma"), (["--timesteps", "0"], "timesteps"),
                      (["--config", "missing.yaml"], "missing.yaml"),
                      (["--set", "to_go_features=false", "--set", "candidate_order=relaxed"],
                       "relaxed needs to_go_features"),
                      (["--config", str(ROOT / "recipes" / "generalist.yaml"), "--set", "reliability=beta:8"],
                       "expected beta:A,B or uniform:LO,HI"),
                      (["--set", "reliability=beta:8,2"], "needs distribution")):
        with pytest.raises(SystemExit) as exc:
            mod.parse_args(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and msg in err and "Traceback" not in err, (argv, err)


def test_threads_auto_and_explicit(monkeypatch, capsys):
    import pytest

    from agents.training import resolve_threads
    from uavgbs_env.errors import ArgumentError

    assert resolve_threads(3) == 3
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr("os.getloadavg", lambda: (0.2, 0.0, 0.0))
    assert resolve_threads(0) == 2  # both cores idle
    monkeypatch.setattr("os.getloadavg", lambda: (1.3, 0.0, 0.0))
    assert resolve_threads(0) == 1  # one core busy: one thread
    monkeypatch.setattr("os.getloadavg", lambda: (7.0, 0.0, 0.0))
    assert resolve_threads(0) == 1  # never below 1
    with pytest.raises(ArgumentError, match="--threads"):
        resolve_threads(-1)
    spec = importlib.util.spec_from_file_location("train_main", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.parse_args([])[0].threads == 0 and mod.parse_args(["--threads", "auto"])[0].threads == 0
    assert mod.parse_args(["--threads", "2"])[0].threads == 2
    for bad in ("-1", "two"):
        with pytest.raises(SystemExit) as exc:
            mod.parse_args(["--threads", bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err  # one line (uavgbs.cli.Parser): the key and a pointer to --help
        assert "threads" in err and "--help" in err and len(err.strip().splitlines()) == 1


def test_length_weight_scales_the_length_and_shaping_terms(ds1):
    from agents.envs import training_reward

    base, w3 = training_reward(ds1), training_reward(ds1, length_weight=3.0)
    assert w3["length"] == 3.0 * base["length"] and w3["shaping"] == 3.0 * base["shaping"]
    assert w3["station"] == base["station"] == 1.0 and w3["failure_per_step_left"] == 1.0
    mix = MixtureVecEnv(2, seed=0, length_weight=3.0)
    env = mix._make(0)
    ab = env.instance.distance(env.instance.start, env.instance.dest)
    assert abs(env.weights.length * ab - 3.0) < 1e-9


def test_to_go_features_default_and_round_trip(ds1, tmp_path):
    """A saved model remembers whether it reads the stations-to-go columns (its file's
    metadata), and the agent builds its evaluation envs with the same observation."""
    import agents
    from agents.modelio import save_model

    cfg = TrainConfig(n_envs=2, n_steps=8, batch_size=16, to_go_features=False)
    venv = SB3VecEnv(native_vec_env(2, instance=ds1, max_candidates=16, to_go_features=False), seed=0)
    save_model(build_model(cfg, venv), tmp_path / "m.zip", cfg)
    agent = agents.load(tmp_path / "m.zip")
    assert agent.env_kwargs == {"max_candidates": 16, "to_go_features": False, "candidate_order": "b",
                                "reliability_feature": False}

    assert agents.load("pretrained").env_kwargs["to_go_features"]


def test_candidate_order_round_trip_and_legacy_files(ds1, tmp_path):
    """--candidate-order: relaxed with the stations-to-go features by default, b without; a saved
    model remembers it (its agent builds envs with it), and a model file saved before the option
    existed (no key in its config) reads as "b", the order it was trained on."""
    import json

    import agents
    from agents.modelio import META_NAME, save_model

    assert TrainConfig().candidate_order == "relaxed" and TrainConfig(to_go_features=False).candidate_order == "b"
    cfg = TrainConfig(n_envs=2, n_steps=8, batch_size=16, candidate_order="b")
    venv = SB3VecEnv(native_vec_env(2, instance=ds1, max_candidates=16, candidate_order="b"), seed=0)
    save_model(build_model(cfg, venv), tmp_path / "m.zip", cfg)
    assert agents.load(tmp_path / "m.zip").env_kwargs["candidate_order"] == "b"
    cfg = TrainConfig(n_envs=2, n_steps=8, batch_size=16)
    venv = SB3VecEnv(native_vec_env(2, instance=ds1, max_candidates=16), seed=0)
    save_model(build_model(cfg, venv), tmp_path / "r.zip", cfg)
    assert agents.load(tmp_path / "r.zip").env_kwargs["candidate_order"] == "relaxed"
    def legacy_meta(entry: str, data: bytes) -> bytes:
        if entry != META_NAME:
            return data
        meta = json.loads(data)
        del meta["config"]["candidate_order"], meta["env"]
        return json.dumps(meta).encode()

    rewrite_zip(tmp_path / "r.zip", tmp_path / "legacy.zip", legacy_meta)
    legacy = agents.load(tmp_path / "legacy.zip")
    assert legacy.env_kwargs["candidate_order"] == "b"
    assert legacy.env_kwargs == {**agents.load(tmp_path / "r.zip").env_kwargs, "candidate_order": "b"}
    # decoding with the other order: the agent's envs follow; relaxed needs the to-go features
    assert legacy.with_candidate_order("relaxed").env_kwargs["candidate_order"] == "relaxed"
    assert legacy.env_kwargs["candidate_order"] == "b"  # a second agent: this one is unchanged
    from uavgbs_env.errors import ArgumentError

    with pytest.raises(ArgumentError, match="expected one of"):
        legacy.with_candidate_order("nearest")
    cfg = TrainConfig(n_envs=2, n_steps=8, batch_size=16, to_go_features=False)
    venv = SB3VecEnv(native_vec_env(2, instance=ds1, max_candidates=16, to_go_features=False), seed=0)
    save_model(build_model(cfg, venv), tmp_path / "n.zip", cfg)
    with pytest.raises(ArgumentError, match="stations-to-go features"):
        agents.load(tmp_path / "n.zip").with_candidate_order("relaxed")


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_behaviour_cloning_data_and_fit(capsys):
    """--bc: the labelled states split over workers are the same episodes as in one process
    (contiguous ranges), every label is a real candidate slot, the fit learns the teacher
    (training accuracy well above chance), and states whose candidates are all dead ends
    are not labelled."""
    from agents.imitation import behaviour_clone, collect, collect_parallel

    # a feasible instance: where every candidate is a dead end no state is labelled (tested below)
    cfg = TrainConfig(instance="generated:150:4", bc="greedy", bc_episodes=12, bc_workers=2, max_candidates=16,
                      n_envs=2, n_steps=8, batch_size=16)
    from uavgbs_env.generator import generate

    inst = generate(150, 4)
    both = collect_parallel(cfg, inst, None, 12, 2, progress=True)
    err = capsys.readouterr().err  # the bar counts the episodes of both workers
    assert "labelling: 100%" in err and "12/12" in err, err
    parts = [collect(cfg, inst, None, 6, 12345, 0), collect(cfg, inst, None, 6, 12345, 6)]
    assert np.array_equal(both["slot"], np.concatenate([p["slot"] for p in parts]))
    for k in both["obs"]:
        assert np.array_equal(both["obs"][k], np.concatenate([p["obs"][k] for p in parts]))
    n = len(both["slot"])
    assert n > 10
    assert np.all(both["obs"]["candidate_mask"][np.arange(n), both["slot"]] > 0)
    venv = SB3VecEnv(native_vec_env(2, instance=inst, max_candidates=16), seed=0)
    stats = behaviour_clone(build_model(cfg, venv), cfg, inst, None, epochs=200, log=lambda *_: None)
    chance = float(np.mean(1.0 / both["obs"]["candidate_mask"].sum(axis=1)))
    # greedy's label is the candidate nearest B, a comparison across the set: measured 0.75 here
    held = stats.get("validation_samples", 0)
    assert stats["samples"] == n - held and stats["train_accuracy"] > max(2 * chance, 0.6)
    # the validation split holds out whole episodes, and is reported
    from agents.imitation import validation_split

    mask = validation_split(both["episode"], 0.5)
    for ep in np.unique(both["episode"]):
        assert len(set(mask[both["episode"] == ep])) == 1
    assert 0 < mask.sum() < n and np.array_equal(both["episode"], np.concatenate([p["episode"] for p in parts]))
    cfg.bc_validation = 0.5
    stats = behaviour_clone(build_model(cfg, venv), cfg, inst, None, epochs=20, log=lambda *_: None)
    assert stats["validation_samples"] == mask.sum() and stats["samples"] == n - mask.sum()
    assert 0 <= stats["validation_accuracy"] <= 1 and stats["validation_ce"] > 0
    lost = generate(60, 3)  # B unreachable even in the relaxation: every state's candidates are dead ends
    assert lost.rules.graph.stations_lower_bound() == np.inf
    assert len(collect(cfg, lost, None, 3)["slot"]) == 0


def test_to_go_length_teacher_is_the_feature_argmin():
    """--bc to_go_length: the teacher's choice is the candidate whose to_go_excess and
    to_go_length_excess are 0 (B where B is a candidate), the float32 columns against the
    float64 heuristic; then a short fit learns it."""
    from agents.imitation import behaviour_clone, collect
    from uavgbs_env.env import FEATURE_NAMES
    from uavgbs_env.generator import generate

    cfg = TrainConfig(instance="generated:150:4", bc="to_go_length", bc_episodes=8, max_candidates=16,
                      n_envs=2, n_steps=8, batch_size=16, to_go_features=True)
    inst = generate(150, 4)
    data = collect(cfg, inst, None, 8)
    n = len(data["slot"])
    feats = data["obs"]["candidate_features"][np.arange(n), data["slot"]]
    f = {k: FEATURE_NAMES.index(k) for k in ("is_b", "to_go_excess", "to_go_length_excess")}
    at_b = feats[:, f["is_b"]] == 1
    argmin = (feats[:, f["to_go_excess"]] == 0) & (np.abs(feats[:, f["to_go_length_excess"]]) < 1e-4)
    assert n > 20 and np.all(at_b | argmin), (n, np.flatnonzero(~(at_b | argmin)))
    venv = SB3VecEnv(native_vec_env(2, instance=inst, max_candidates=16), seed=0)
    stats = behaviour_clone(build_model(cfg, venv), cfg, inst, None, epochs=30, log=lambda *_: None)
    assert stats["train_accuracy"] > 0.9


def test_optimum_teacher_labels_the_exact_continuation():
    """--bc optimum: every labelled move is the first move of the exact optimum from the
    labelled state (re-solved here from the observation's node and errors, with the route
    so far rebuilt from the env), so on the teacher's own route it is the optimum's."""
    from agents.envs import make_env
    from agents.imitation import EXPLORE, collect
    from baselines.labels import optimal_continuation
    from uavgbs_env.generator import generate

    cfg = TrainConfig(instance="generated:150:4", bc="optimum", bc_episodes=4, max_candidates=16,
                      n_envs=2, n_steps=8, batch_size=16)
    inst = generate(150, 4)
    data = collect(cfg, inst, None, 4)
    assert len(data["slot"]) > 10
    # replay the collection's first episode through the same env and exploration stream
    env = make_env(instance=inst, failures=False, seed=12345, max_candidates=16)
    rng = np.random.default_rng(12345)
    obs, _ = env.reset(seed=12345)
    checked = 0
    for t in range(len(data["slot"])):
        if data["episode"][t] != 0:
            break
        u = env.unwrapped
        s = u.flight_state()
        rest = optimal_continuation(inst, s.node, s.v, s.h, s.visited)
        assert rest is not None
        assert int(obs["candidates"][data["slot"][t]]) == rest[1], t
        checked += 1
        a = rest[1] if rng.random() >= EXPLORE else int(obs["candidates"][rng.choice(np.flatnonzero(obs["candidate_mask"]))])
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    assert checked >= 3


def test_adaptive_failure_teacher_labels_its_own_branches(capsys):
    """--bc-failures adaptive: the failure episodes are labelled by the exact adaptive
    optimum (P = 1 here) and flown by it under the env's own failure draws: re-flying the
    same resets with the rule gives exactly the labelled moves; failures were on (the
    observation's p) and some episode met one (else the branches were never tested)."""
    from agents.envs import make_env
    from agents.imitation import ADAPTIVE_REPEATS, DEAD_END, adaptive_teacher, collect, env_state
    from uavgbs_env.env import GLOBAL_NAMES
    from uavgbs_env.generator import generate

    inst = generate(150, 4)
    rule, info = adaptive_teacher(inst, 60.0)
    assert rule is not None and info["success_probability"] == 1.0 and info["budget"] >= 1
    cfg = TrainConfig(instance="generated:150:4", bc="to_go_length", bc_failures="adaptive", failures=True,
                      bc_episodes=2, max_candidates=16, bc_adaptive_time=60.0)
    data = collect(cfg, inst, None, 2)
    ad = data["failures"]
    assert (ad["instances"], ad["solved"], ad["episodes"]) == (1, 1, 2 * ADAPTIVE_REPEATS)
    n = len(data["slot"])
    assert n == ad["states"] > 2 * ADAPTIVE_REPEATS
    labelled = data["obs"]["candidates"][np.arange(n), data["slot"]].tolist()
    env = make_env(instance=inst, failures=True, max_candidates=16)
    flown, failed_seen = [], 0
    for k in range(2 * ADAPTIVE_REPEATS):
        obs, _ = env.reset(seed=12345 + k)
        while True:
            j = rule(inst, env_state(env))
            cmask = obs["candidate_mask"].astype(bool)
            if j is None or not np.any((obs["candidates"] == j) & cmask):
                break
            if not np.all(obs["candidate_features"][cmask, DEAD_END] > 0):
                flown.append(j)
            obs, _, term, trunc, info_ = env.step(j)
            if term or trunc:
                failed_seen += len(info_.get("failed", ()))
                break
    assert labelled == flown
    assert failed_seen > 0
    p_col = data["obs"]["global"][:, GLOBAL_NAMES.index("p")]
    assert np.allclose(p_col, inst.rules.p) and inst.rules.p < 1
    # the CLI refuses the teacher without the deterministic one, and without failure episodes
    spec = importlib.util.spec_from_file_location("train_main", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    gen = ["--config", "recipes/generalist.yaml"]
    for argv, msg in (([*gen, "--bc", "none", "--set", "bc_replay=0"], "bc_failures needs bc"),
                      (["--config", "recipes/single.yaml", "--bc", "greedy", "--set", "bc_failures=adaptive"],
                       "needs failure episodes"),
                      ([*gen, "--set", "bc_adaptive_time=0"], "bc_adaptive_time")):
        with pytest.raises(SystemExit) as exc:
            mod.parse_args(argv)
        assert exc.value.code == 2 and msg in capsys.readouterr().err
    assert mod.parse_args([*gen, "--set", "bc_failures=adaptive"])[0].bc_failures == "adaptive"


def test_robust_length_failure_teacher_is_the_feature_argmin():
    """--bc-failures robust_length: with failures on, every label is the candidate whose
    robust_length_excess is 0 (B where B is a candidate; to_go_length's pick where every
    candidate's robust completion is capped), and the observation was a failure one."""
    from agents.imitation import collect
    from uavgbs_env.env import FEATURE_NAMES, GLOBAL_NAMES
    from uavgbs_env.generator import generate

    cfg = TrainConfig(instance="generated:150:4", bc="to_go_length", bc_failures="robust_length", failures=True,
                      bc_episodes=6, max_candidates=16)
    inst = generate(150, 4)
    data = collect(cfg, inst, None, 6)
    n = len(data["slot"])
    assert data["failures"]["episodes"] == 6 and data["failures"]["states"] == n > 20
    f = data["obs"]["candidate_features"]
    m = data["obs"]["candidate_mask"].astype(bool)
    pick = f[np.arange(n), data["slot"]]
    k = {x: FEATURE_NAMES.index(x) for x in ("is_b", "robust_length", "robust_length_excess")}
    capped = np.array([np.all(f[i, m[i], k["robust_length"]] >= 4.0) for i in range(n)])
    ok = (pick[:, k["is_b"]] == 1) | (np.abs(pick[:, k["robust_length_excess"]]) < 1e-4) | capped
    assert np.all(ok), np.flatnonzero(~ok)
    assert (~capped).sum() > 20 and np.all(data["obs"]["global"][:, GLOBAL_NAMES.index("p")] < 1)


