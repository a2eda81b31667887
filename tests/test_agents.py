"""The PPO agent: policy mechanics, train.py end to end, learning beats random, the report's
exact-plan numbers equal the solvers' own."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch as th

import agents
from agents.config import TrainConfig
from agents.envs import eval_env, make_env
from agents.evaluate import evaluate
from agents.policy import CandidatePolicy, pick_candidate
from agents.rollout import Agent, run_agent
from agents.training import train
from baselines.heuristics import RandomChoice, failure_draws, route_from
from baselines.labels import solve
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.loaders import load_instance, save_instance
from uavgbs_env.probability import exact_probability
from uavgbs_env.route import simulate, simulate_batch

ROOT = Path(__file__).resolve().parents[1]


def small(n: int, box_km: float, seed: int):
    return generate(config=GeneratorConfig(n_stations=n, box=(box_km * 1e3, box_km * 1e3, box_km * 1e2)), seed=seed)


@pytest.fixture(scope="module")
def inst_file(tmp_path_factory):
    """40 stations in a 50 km box: optimum 5 stations, the random feasible policy reaches B
    in about 14 % of rollouts, greedy dead-ends."""
    path = tmp_path_factory.mktemp("inst") / "small.json"
    save_instance(small(40, 50, 0), path)
    return path


def _train_py():
    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# -- policy mechanics ---------------------------------------------------------------------------
def test_candidate_policy_distributions_agree(inst_file):
    """The candidate-slot distribution PPO trains on equals the scattered n-dim one, and
    actions never leave the env's mask."""
    from sb3_contrib import MaskablePPO

    inst = load_instance(inst_file)
    env = make_env(instance=inst, seed=0)
    model = MaskablePPO(CandidatePolicy, env, n_steps=64, batch_size=64, seed=0, device="cpu")
    pol = model.policy
    obs, _ = env.reset(seed=1)
    for _ in range(6):
        t, _ = pol.obs_to_tensor(obs)
        with th.no_grad():
            actions, values, logp = pol(t)
            full = pol.get_distribution(t, action_masks=env.action_masks()[None])
            v2, logp2, ent = pol.evaluate_actions(t, actions)
        a = int(actions[0])
        assert env.action_masks()[a]
        assert math.isclose(float(full.log_prob(actions)[0]), float(logp[0]), abs_tol=1e-5)
        assert math.isclose(float(logp2[0]), float(logp[0]), abs_tol=1e-6)
        assert math.isclose(float(v2[0]), float(values[0]), abs_tol=1e-6)
        p = full.distribution.probs[0].numpy()
        assert abs(p.sum() - 1) < 1e-5 and p[~env.action_masks()].max() < 1e-6
        assert float(ent[0]) >= 0
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset()


def test_candidate_policy_transfers_to_other_sizes(inst_file):
    """One network, any number of stations: a policy built for 42 nodes acts on 62 and 613."""
    from sb3_contrib import MaskablePPO

    env = make_env(instance=load_instance(inst_file), seed=0)
    agent = Agent(MaskablePPO(CandidatePolicy, env, n_steps=64, batch_size=64, seed=0, device="cpu"))
    other = small(60, 60, 1)
    ep = run_agent(agent, other)
    assert ep.route[0] == 0 and len(ep.route) >= 2
    tr = simulate(other, ep.route)
    assert tr.feasible == ep.success and all(r.ok for r in tr.legs)
    obs, _ = eval_env(other).reset(seed=0)
    j = pick_candidate(agent.policy, obs)
    assert j in set(obs["candidates"][obs["candidate_mask"] == 1].tolist())


# -- train.py end to end -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(inst_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "agent"
    rc = _train_py().main(["--config", "recipes/single.yaml", "--instance", str(inst_file), "--set", "preset=null",
                           "--timesteps", "3000", "--n-envs", "4", "--set", "n_steps=128", "--set", "batch_size=256",
                           "--eval-freq", "1024", "--out", str(out), "--set", "report_episodes=20",
                           "--no-progress", "--seed", "3"])
    assert rc == 0
    return out


def test_train_py_writes_model_logs_and_report(trained, inst_file):
    out = trained
    for f in ("best_model.zip", "checkpoint.zip", "eval.csv", "state.json", "reference.json",
              "report/report.md", "report/report.json", "report/learning_curve.png"):
        assert (out / f).exists(), f
    assert not list(out.glob(".*.tmp*")), "temporary checkpoint files left behind"
    assert list((out / "logs" / "run-1").glob("events.out.tfevents.*"))
    with open(out / "logs" / "run-1" / "progress.csv") as fh:
        assert "train/value_loss" in fh.readline()
    rows = list(csv.DictReader(open(out / "eval.csv")))
    assert int(rows[-1]["timesteps"]) >= 3000 and rows[-1]["tag"] == "final"
    state = json.loads((out / "state.json").read_text())
    assert state["finished"] and state["timesteps"] >= 3000
    ref = json.loads((out / "reference.json").read_text())
    opt = solve(load_instance(inst_file))
    assert ref["instances"][0]["optimum"]["count"] == opt.count
    # the saved model loads and flies a route the rules accept
    agent = agents.load(out)
    inst = load_instance(inst_file)
    ep = run_agent(agent, inst)
    tr = simulate(inst, ep.route)
    assert all(r.ok for r in tr.legs) and tr.feasible == ep.success
    md = (out / "report" / "report.md").read_text()
    assert "## Learning curve" in md
    # the report names each model: the best one (the answer), the final checkpoint if it differs
    rep = json.loads((out / "report" / "report.json").read_text())
    assert rep["agents"][0] == "agent (best)" and "## Models" in md
    best, last = state["best_eval"]["timesteps"], state["last_eval"]["timesteps"]
    assert (best == last) == (not any(a.startswith("agent (final") for a in rep["agents"]))


def test_final_checkpoint_regression_is_flagged():
    """A final evaluation below the best is flagged; the best model stays the answer."""
    from agents.report import final_verdict

    cfg = TrainConfig(instance="generated:30:1").to_dict()
    good = {"timesteps": 100, "success_rate": 1.0, "optimal_count_rate": 1.0, "mean_count_gap": 0.0,
            "mean_length_gap": 0.5}
    bad = {**good, "timesteps": 200, "success_rate": 0.0, "optimal_count_rate": 0.0, "mean_count_gap": None}
    v = final_verdict({"config": cfg, "best_eval": good, "last_eval": bad})
    assert v == {"best_timesteps": 100, "final_timesteps": 200, "final_is_best": False, "final_regressed": True}
    v = final_verdict({"config": cfg, "best_eval": good, "last_eval": {**good, "timesteps": 200}})
    assert not v["final_is_best"] and not v["final_regressed"]  # a tie: kept the earlier, no regression
    assert final_verdict({"config": cfg, "best_eval": good, "last_eval": good})["final_is_best"]


def test_resume_continues_the_run(trained, tmp_path):
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(trained, out)
    before = json.loads((out / "state.json").read_text())["timesteps"]
    rc = _train_py().main(["--out", str(out), "--resume", "--timesteps", str(before + 1000), "--n-envs", "4",
                           "--no-progress", "--set", "report_episodes=-1"])
    assert rc == 0
    state = json.loads((out / "state.json").read_text())
    assert state["timesteps"] >= before + 1000 and state["runs"] == 2
    assert (out / "logs" / "run-2" / "progress.csv").exists()
    rows = list(csv.DictReader(open(out / "eval.csv")))
    assert [int(r["timesteps"]) for r in rows] == sorted(int(r["timesteps"]) for r in rows)
    walls = [float(r["wall_seconds"]) for r in rows]
    assert walls == sorted(walls)  # wall time accumulates across (re)starts


def test_train_py_bad_input(tmp_path, capsys):
    rc = _train_py().main(["--config", "recipes/single.yaml", "--instance", str(tmp_path / "missing.csv"), "--out",
                           str(tmp_path / "o"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.csv" in err[0]
    rc = _train_py().main(["--out", str(tmp_path / "none"), "--resume", "--no-progress"])
    assert rc == 2
    capsys.readouterr()
    for bad, says in ((["--generator"], "give no instance"), (["--set", "bc_workers=0"], "bc_workers"),
                      (["--explore-starts", "0.3"], "--explore-starts"), (["--set", "logit_clip=2"], "logit_clip")):
        with pytest.raises(SystemExit) as exc:
            _train_py().main([*bad, "--out", str(tmp_path / "o"), "--no-progress"])
        assert exc.value.code == 2 and says in capsys.readouterr().err


# -- learning -----------------------------------------------------------------------------------
@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_short_training_beats_random(inst_file, tmp_path):
    """8k steps on an instance with a known optimum (5 stations): the trained policy, sampled,
    reaches B far more often than the uniformly random feasible policy, and its greedy
    (deterministic) route reaches B with fewer stations than random's successes average.
    Measured while writing the test: random 0.095 (15.9 stations on average), sampled agent
    0.585, deterministic route 7 stations; the assertion asks for a margin of 0.3."""
    inst = load_instance(inst_file)
    opt = solve(inst)
    assert opt.count == 5
    cfg = TrainConfig(instance=str(inst_file), timesteps=8000, n_envs=4, n_steps=128, batch_size=256,
                      learning_rate=1e-3, n_epochs=10, eval_freq=100_000, out=str(tmp_path / "learn"),
                      progress=False, seed=0)
    train(cfg, log=lambda *a: None)
    agent = agents.load(tmp_path / "learn" / "checkpoint.zip")
    K = 200
    rand = [route_from(inst, RandomChoice(1000 + e)) for e in range(K)]
    rand_ok = [r for r, reason in rand if not reason]
    rand_rate = len(rand_ok) / K
    rand_count = np.mean([len(r) - 2 for r in rand_ok])
    env = eval_env(inst)
    samp = [run_agent(agent, inst, env=env, deterministic=False, seed=e) for e in range(K)]
    agent_rate = np.mean([e.success for e in samp])
    det = run_agent(agent, inst, env=env)
    print(f"random {rand_rate:.3f} ({rand_count:.1f} stations), sampled agent {agent_rate:.3f}, "
          f"deterministic agent {det.count if det.success else 'fails'} stations, optimum {opt.count}")
    assert rand_rate < 0.25
    assert agent_rate >= rand_rate + 0.3, (agent_rate, rand_rate)
    assert det.success and opt.count <= det.count < rand_count


# -- the evaluation report ------------------------------------------------------------------------
def test_report_exact_plans_equal_the_solvers(trained, inst_file, tmp_path):
    inst = load_instance(inst_file)
    agent = agents.load(trained)
    K = 60
    evaluate([agent], [inst], tmp_path / "rep", episodes=K, seed=5, train_dir=trained, adaptive_budgets=1,
                   log=lambda *a: None)
    safe = inst.name.replace(":", "_")
    for f in ("report.md", "report.json", "learning_curve.png", f"failures_{safe}.png", f"route_{safe}_agent.png"):
        assert (tmp_path / "rep" / f).exists(), f
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    rows = {r["name"]: r for r in data["instances"][0]["rows"]}
    u = failure_draws(inst, K, 5)
    checked = 0
    for name, kw in [("optimum", {}), ("p_min=1 (exact)", dict(p_min=1.0)), ("p_min=0.8 (paper)",
                     dict(p_min=0.8, prob_model="paper")), ("p_min=0.64 (exact)", dict(p_min=0.64))]:
        plan = solve(inst, **kw)
        row = rows[name]
        assert row["feasible"] == plan.found
        if not plan.found:
            continue
        checked += 1
        assert row["count"] == plan.count and row["route"] == plan.route
        assert row["length"] == pytest.approx(plan.length, abs=1e-6)
        assert row["success_probability"] == pytest.approx(plan.success_probability, abs=1e-12)
        assert row["success_probability"] == pytest.approx(exact_probability(inst, plan.route), abs=1e-12)
        # failure episodes: the same draws through the vectorised route checker, independently
        idx = inst.indices_of(plan.route)
        failed = np.column_stack([inst.rules.draw_failure(j, u[:, j]) for j in idx])
        assert row["failures"]["successes"] == int(simulate_batch(inst, idx, failed, ids=False).sum())
    assert checked >= 2
    # the agent's failure episodes are real flights: same draws as the heuristics' runner
    assert rows["agent"]["failures"]["episodes"] == K
    assert rows["optimum"]["count_gap"] == 0 and rows["optimum"]["length_gap"] == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "count gap" in md and "Wilson" in md and "adaptive" in md


def test_evaluate_cli(trained, inst_file, tmp_path, capsys):
    from uavgbs.cli import main

    out = tmp_path / "cli"
    rc = main(["evaluate", "--model", str(trained / "best_model.zip"), "--instance", str(inst_file),
               "--episodes", "10", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "optimum" in text and (out / "report.md").exists()
    rc = main(["evaluate", "--model", str(tmp_path / "nope.zip"), "--instance", str(inst_file), "--out", str(out)])
    assert rc == 2
    assert "nope.zip" in capsys.readouterr().err


def test_agent_closed_loop_uses_the_draws(trained, inst_file):
    """The agent under failures meets exactly the failures the draws dictate."""
    inst = load_instance(inst_file)
    agent = agents.load(trained)
    u = failure_draws(inst, 30, 9)
    env = eval_env(inst, failures=True)
    for e in range(30):
        ep = run_agent(agent, inst, u[e], env=env)
        expect = [i for i in ep.route[1:] if inst.rules.draw_failure(inst.index_of(i), u[e][inst.index_of(i)])]
        assert ep.failed == expect
        tr = simulate(inst, ep.route, failed=ep.failed)
        assert all(r.ok for r in tr.legs) and tr.feasible == ep.success
        again = run_agent(agent, inst, u[e], env=env)
        assert again.route == ep.route


def test_subprocess_vector_env(inst_file, tmp_path):
    """--vec subproc (SubprocVecEnv) trains like the in-process vector env."""
    cfg = TrainConfig(instance=str(inst_file), vec="subproc", timesteps=256, n_envs=2, n_steps=128, batch_size=128,
                      n_epochs=1, eval_freq=100_000, out=str(tmp_path / "sub"), progress=False)
    state = train(cfg, log=lambda *a: None)
    assert state["timesteps"] >= 256 and (tmp_path / "sub" / "best_model.zip").exists()


def test_report_over_instances_with_different_adaptive_budgets(trained, tmp_path):
    """The adaptive rows are named by their budget (each instance's optimal count): the
    aggregate keeps the rows every instance has instead of failing (train.py --distribution)."""
    from uavgbs_env.generator import generate
    from uavgbs_env.params import PRESETS

    agent = agents.load(trained)
    insts = [generate(80, seed, PRESETS["ds1"], density="generator") for seed in (0, 1)]
    assert solve(insts[0]).count != solve(insts[1]).count  # so the adaptive rows' names differ
    rep = evaluate([agent], insts, tmp_path / "rep", episodes=0, seed=0, failures=False, adaptive_budgets=1,
                   figures=0, log=lambda *a: None)
    names = [{x["name"] for x in r["rows"]} for r in rep["instances"]]
    agg = {x["name"] for x in rep["aggregate"]}
    assert names[0] != names[1]
    assert agg == names[0] & names[1] and "optimum" in agg and "agent" in agg
