"""`uavgbs fly` and `uavgbs solve --method agent`: contracts (JSON keys, exit codes), the
shipped pretrained model, and the open-loop route's success rate against its exact value."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

import agents
from agents.modelio import ModelFile
from agents.solver import solve_agent
from baselines.labels import solve
from uavgbs.cli import main
from uavgbs_env.generator import generate
from uavgbs_env.probability import exact_probability
from uavgbs_env.route import simulate

ROOT = Path(__file__).resolve().parents[1]
PLAN_KEYS = {"status", "route", "count", "length", "success_probability", "paper_probability", "seconds", "method",
             "order", "p_min", "prob_model", "instance", "bound", "gap", "stats"}
FLY_KEYS = {"policy", "instance", "episodes", "seed", "successes", "success_rate", "ci_low", "ci_high",
            "mean_length", "mean_stations", "seconds", "episodes_asked", "resim_rejected", "stopped"}


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "uavgbs.cli", *args], capture_output=True, text=True, env=env,
                          timeout=600)


def test_pretrained_model_loads_and_solves_a_small_instance():
    agent = agents.load("pretrained")
    inst = generate(60, seed=3)
    plan = solve_agent(inst, agent, samples=8)
    assert plan.status in ("feasible", "no_route") and plan.method == "agent"
    if plan.found:  # the route is re-simulated by make_plan; check it independently too
        assert plan.success_probability == pytest.approx(exact_probability(inst, plan.route))
        opt = solve(inst)
        assert (plan.count, plan.length) >= (opt.count, opt.length - 1e-6)


def test_pretrained_decodes_in_its_files_candidate_order():
    """The shipped model's file names the candidate order it is decoded with (its metadata's
    ``env``: chosen on validation seeds, not the 'b' order it trained on); agents.load applies
    it, and with_candidate_order gives a second agent without changing the first."""
    from agents import pretrained

    mf = ModelFile(pretrained.model_path())
    agent = agents.load("pretrained")
    assert agent.candidate_order == mf.meta["env"]["candidate_order"] == "relaxed"
    assert mf.config().candidate_order == "b"
    other = agent.with_candidate_order("b")
    assert other.candidate_order == "b" and agent.candidate_order == "relaxed" and other.model is agent.model


def test_pretrained_sha_is_checked(tmp_path, monkeypatch):
    from agents import pretrained

    fake = tmp_path / "pre"
    fake.mkdir()
    m = pretrained.manifest()
    (fake / m["file"]).write_bytes((pretrained.HERE / m["file"]).read_bytes() + b"x")
    (fake / "manifest.json").write_text(json.dumps(m))
    monkeypatch.setattr(pretrained, "HERE", fake)
    monkeypatch.setattr(pretrained, "MANIFEST", fake / "manifest.json")
    from uavgbs_env.errors import ModelError

    with pytest.raises(ModelError, match="SHA-256"):
        pretrained.model_path()


@pytest.mark.slow
def test_solve_method_agent_json_contract(data_dir):
    r = _cli("solve", "--instance", str(data_dir / "contest2019_dataset1.csv"), "--preset", "ds1", "--method",
             "agent", "--model", "pretrained", "--samples", "4", "--json")
    assert r.returncode in (0, 4), r.stderr  # 4: no route found (not a proof of infeasibility)
    out = json.loads(r.stdout)
    assert set(out) == PLAN_KEYS and out["method"] == "agent"
    assert out["status"] == ("feasible" if r.returncode == 0 else "no_route")
    assert out["status"] != "optimal"


def test_solve_method_agent_refuses_options(capsys):
    assert main(["solve", "--method", "agent", "--p-min", "0.8"]) == 2
    assert "--method agent" in capsys.readouterr().err
    assert main(["solve", "--method", "labels", "--samples", "4"]) == 2
    assert "--samples is for --method agent" in capsys.readouterr().err
    assert main(["solve", "--method", "agent", "--model", "/nonexistent/model.zip"]) == 2
    assert "model.zip" in capsys.readouterr().err


def test_fly_route_matches_the_exact_probability(ds1):
    """dataset 1's optimum (P = 0.64 exactly) flown open loop over 4 000 episodes."""
    from uavgbs.fly import fly, make_fly_runner

    opt = solve(ds1)
    p = exact_probability(ds1, opt.route)
    assert p == pytest.approx(0.64)
    res = fly(ds1, make_fly_runner("route:" + " ".join(map(str, opt.route)), ds1), 4000, seed=0)
    se = math.sqrt(p * (1 - p) / 4000)
    assert abs(res["success_rate"] - p) <= 4 * se
    assert res["mean_stations"] == opt.count and res["mean_length"] == pytest.approx(opt.length)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_fly_cli_contract_and_common_random_numbers(data_dir, tmp_path):
    base = ["fly", "--instance", str(data_dir / "contest2019_dataset1.csv"), "--preset", "ds1", "--episodes", "50",
            "--seed", "3", "--json"]
    outs = {}
    for pol in ("greedy", "to_go_length_greedy", "adaptive:8", "agent:pretrained"):
        r = _cli(*base, "--policy", pol)
        assert r.returncode == 0, r.stderr
        outs[pol] = json.loads(r.stdout)
        assert set(outs[pol]) == FLY_KEYS and outs[pol]["episodes"] == 50
        assert 0 <= outs[pol]["ci_low"] <= outs[pol]["success_rate"] <= outs[pol]["ci_high"] <= 1
    # the same seed gives the same draws: flying twice gives the same numbers
    again = json.loads(_cli(*base, "--policy", "greedy").stdout)
    assert {k: v for k, v in again.items() if k != "seconds"} == {k: v for k, v in outs["greedy"].items()
                                                                   if k != "seconds"}
    png = tmp_path / "fly.png"
    r = _cli(*base[:-1], "--policy", "greedy", "--plot", str(png))
    assert r.returncode == 0 and png.stat().st_size > 0
    for bad, msg in ((["--policy", "route:0 x"], "route"), (["--policy", "adaptive:-1"], "budget"),
                     (["--policy", "nosuch"], "nosuch"), (["--policy", "greedy", "--episodes", "0"], "--episodes")):
        r = _cli(*base[:-1], *bad)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_evaluate_takes_the_pretrained_model(tmp_path):
    r = _cli("evaluate", "--model", "pretrained", "--instance", "generated:150:1", "--episodes", "10",
             "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    assert "pretrained" in r.stdout and (tmp_path / "rep" / "report.md").exists()


def test_multistart_greedy_forces_each_first_candidate(ds1, capsys):
    """--multistart K: one greedy rollout through each of the first K of the agent's candidates at
    A (its env's candidate order; the vector env's start routes), every route re-simulated; the kept plan is the best of them
    and the plain greedy one, and the same on every call (deterministic)."""
    from agents.envs import eval_env
    from agents.rollout import run_agent
    from agents.solver import multistart_routes

    agent = agents.load("pretrained")
    routes = multistart_routes(agent, ds1, 6)
    obs, _ = eval_env(ds1, **agent.env_kwargs).reset(seed=0)
    first = obs["candidates"][obs["candidate_mask"] > 0][:6]
    heads = [r[1] for r in routes]  # in the order the rollouts reached B
    assert len(set(heads)) == len(heads) and set(heads) <= {int(ds1.ids[j]) for j in first}
    assert len(routes) >= 4 and routes == multistart_routes(agent, ds1, 6)
    for r in routes:
        assert simulate(ds1, r).feasible
    plan = solve_agent(ds1, agent, multistart=6)
    greedy = run_agent(agent, ds1)
    best = min([(simulate(ds1, r).count, simulate(ds1, r).length) for r in routes]
               + [(greedy.count, greedy.length)])
    assert (plan.count, plan.length) == pytest.approx(best) and plan.stats["multistart"] == 6
    assert main(["solve", "--method", "agent", "--multistart", "-1"]) == 2
    assert "--multistart -1" in capsys.readouterr().err
    assert main(["solve", "--method", "labels", "--multistart", "4"]) == 2
    assert "--multistart is for --method agent" in capsys.readouterr().err


def _policy_episodes(agent, inst, temperature: float = 1.0) -> dict[tuple, float]:
    """Every episode the policy can fly on ``inst`` (failures off) with its log-probability,
    by depth-first search over the candidates, one env step at a time: the reference for
    sampling without replacement. Keys: the route's ids if it reaches B, else
    ``("dead", *node indices)``."""
    import numpy as np
    import torch as th

    from agents.policy import candidate_logits
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    rules = inst.rules
    venv = UAVGBSVectorEnv(num_envs=1, instance=inst, failures=False, observation="compact",
                           invalid_action="raise", **agent.env_kwargs)
    out: dict[tuple, float] = {}
    stack = [([rules.start], 0.0)]
    while stack:
        route, lp = stack.pop()
        opts = {"start_routes": {0: route}} if len(route) > 1 else None
        obs, _ = venv.reset(seed=0, options=opts)
        logits, idx, mask = candidate_logits(agent.policy, obs)
        logp = th.log_softmax(logits.double() / temperature, 1).numpy()[0]
        for c in np.flatnonzero(mask.numpy()[0]):
            j = int(idx[0, c])
            venv.reset(seed=0, options=opts)
            _, _, term, trunc, info = venv.step(np.array([j]))
            if term[0] or trunc[0]:
                key = tuple(info["route"][0]) if info["is_success"][0] else ("dead", *route, j)
                out[key] = lp + logp[c]
            else:
                stack.append((route + [j], lp + logp[c]))
    venv.close()
    return out


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_distinct_samples_are_the_policys_episodes_without_replacement(capsys):
    """Stochastic beam search: with K at least the policy's number of episodes it returns each
    exactly once with its log-probability (they sum to probability 1); with fewer, K distinct
    ones; the first of K = 1 is one draw from the policy, so over seeds every route appears at
    its probability (4 standard errors)."""
    import numpy as np
    from reference_instances import small_instance

    from agents.solver import distinct_routes, stochastic_beam

    agent = agents.load("pretrained")
    inst = small_instance(2, 7)
    episodes = _policy_episodes(agent, inst)
    reach = {k: v for k, v in episodes.items() if k[0] != "dead"}
    assert 2 <= len(reach) and len(episodes) <= 200  # a small tree with a choice to sample
    assert sum(math.exp(v) for v in episodes.values()) == pytest.approx(1.0, abs=1e-9)
    full = stochastic_beam(agent, inst, len(episodes) + 3, seed=5)
    assert len(full) == len(episodes)
    got = {tuple(r): phi for _, phi, r in full if r is not None}
    assert set(got) == set(reach) and len(got) == sum(r is not None for *_, r in full)
    for r, phi in got.items():
        assert phi == pytest.approx(reach[r], abs=1e-5)
    assert sum(math.exp(phi) for _, phi, _ in full) == pytest.approx(1.0, abs=1e-5)
    two = distinct_routes(agent, inst, 2, seed=1)
    assert len({tuple(r) for r in two}) == len(two) and {tuple(r) for r in two} <= set(reach)
    seeds = 200
    tops = [stochastic_beam(agent, inst, 1, seed=s)[0][2] for s in range(seeds)]
    for r, lp in reach.items():
        p = math.exp(lp)
        freq = float(np.mean([t is not None and tuple(t) == r for t in tops]))
        assert abs(freq - p) <= 4 * math.sqrt(p * (1 - p) / seeds) + 1e-9, (r, freq, p)
    plan = solve_agent(inst, agent, samples=len(episodes))  # every episode: the best route of the policy
    assert plan.stats["sampling"] == "distinct" and plan.found
    assert (plan.count, plan.length) == pytest.approx(min((simulate(inst, list(r)).count, simulate(inst, list(r)).length)
                                                          for r in reach))
    assert solve_agent(inst, agent, samples=4, sampling="iid").stats["sampling"] == "iid"
    with pytest.raises(ValueError, match="sampling"):
        solve_agent(inst, agent, samples=4, sampling="beam")
    assert main(["solve", "--method", "agent", "--sampling", "iid"]) == 2
    assert "give --samples K" in capsys.readouterr().err
    assert main(["solve", "--method", "labels", "--sampling", "iid"]) == 2
    assert "--sampling is for --method agent" in capsys.readouterr().err


def test_sampling_temperature_is_the_policys_distribution_sharpened(capsys):
    """--temperature T: stochastic beam search draws from softmax(logits / T): with K at least
    the number of episodes every one comes back with its log-probability under that
    distribution; T < 1 puts more mass on the policy's most probable episode; bad T (or T
    without --samples, or with another method) is exit 2."""
    from reference_instances import small_instance

    from agents.solver import stochastic_beam

    agent = agents.load("pretrained")
    inst = small_instance(2, 7)
    plain, sharp = _policy_episodes(agent, inst), _policy_episodes(agent, inst, 0.5)
    assert set(plain) == set(sharp) and sum(math.exp(v) for v in sharp.values()) == pytest.approx(1.0, abs=1e-9)
    top = max(plain, key=plain.get)
    assert max(sharp, key=sharp.get) == top and sharp[top] > plain[top]
    full = stochastic_beam(agent, inst, len(sharp) + 3, seed=3, temperature=0.5)
    got = {tuple(r): phi for _, phi, r in full if r is not None}
    for r, phi in got.items():
        assert phi == pytest.approx(sharp[r], abs=1e-5)
    assert sum(math.exp(phi) for _, phi, _ in full) == pytest.approx(1.0, abs=1e-5)
    assert solve_agent(inst, agent, samples=4, temperature=0.5).stats["temperature"] == 0.5
    from agents.solver import TEMPERATURE

    assert solve_agent(inst, agent, samples=4).stats["temperature"] == TEMPERATURE["distinct"] < 1
    assert solve_agent(inst, agent, samples=4, sampling="iid").stats["temperature"] == TEMPERATURE["iid"] == 1
    with pytest.raises(ValueError, match="temperature"):
        solve_agent(inst, agent, samples=4, temperature=0.0)
    for argv, msg in ((["--temperature", "0.5"], "give --samples K"),
                      (["--samples", "4", "--temperature", "0"], "must be > 0"),
                      (["--samples", "4", "--temperature", "nan"], "must be > 0")):
        assert main(["solve", "--method", "agent", *argv]) == 2
        assert msg in capsys.readouterr().err
    assert main(["solve", "--method", "labels", "--temperature", "0.5"]) == 2
    assert "--temperature is for --method agent" in capsys.readouterr().err


def test_route_choices_rank_the_agents_own_route_first_and_name_a_bad_leg(ds1):
    """route_choices: along the agent's own greedy route every choice ranks 1 (and is the greedy
    node); along the exact optimum the probabilities are in (0, 1]; a leg outside the
    candidates is refused naming the leg."""
    from agents.rollout import route_choices, run_agent
    from uavgbs_env.errors import ArgumentError

    agent = agents.load("pretrained")
    own = run_agent(agent, ds1).route
    rows = route_choices(agent, ds1, own)
    assert len(rows) == len(own) - 1
    assert all(r["rank"] == 1 and r["greedy"] == r["node"] and 0.0 < r["prob"] <= 1.0 for r in rows)
    opt = solve(ds1).route
    rows = route_choices(agent, ds1, opt)
    assert [r["node"] for r in rows] == opt[1:] and all(0.0 < r["prob"] <= 1.0 for r in rows)
    far = int(max(range(ds1.n), key=lambda j: ds1.distance(ds1.start, j) if j != ds1.dest else -1))
    with pytest.raises(ArgumentError, match="leg 1"):
        route_choices(agent, ds1, [ds1.start, far, ds1.dest])
