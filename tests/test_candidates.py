"""The learner's candidate view: K = 16 keeps every optimal route reachable, and trimming a
batch to its largest real candidate count changes no output of the network."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from agents.config import TrainConfig
from agents.envs import make_env
from agents.policy import CandidatePolicy
from baselines.labels import solve
from uavgbs_env.env import UAVGBSEnv


@pytest.mark.parametrize("dataset", [1, 2])
def test_default_k_keeps_every_optimal_choice(dataset, request):
    """Each choice of the exact optimum (deterministic and p_min 1 / 0.8 / 0.64) is among the
    first K feasible candidates (closest to B first) at the state where it is taken."""
    inst = request.getfixturevalue(f"ds{dataset}")
    K = TrainConfig().max_candidates
    assert K <= 16
    worst = 0
    for p_min in (None, 1.0, 0.8, 0.64):
        plan = solve(inst, p_min=p_min)
        assert plan.found
        env = UAVGBSEnv(instance=inst, observation="compact", max_candidates=K, failures=False)
        obs, _ = env.reset(seed=0)
        for node in inst.indices_of(plan.route[1:]):
            feas = np.flatnonzero(env.action_masks())
            order = sorted(feas, key=lambda j: (j != inst.dest, inst.dist[j, inst.dest], j))
            rank = order.index(node)
            worst = max(worst, rank)
            assert node in obs["candidates"][obs["candidate_mask"] > 0.5], (p_min, node, rank)
            obs, _, term, trunc, _ = env.step(int(node))
        assert term and not trunc
    assert worst < K


def test_trimming_changes_no_output(ds1):
    env = make_env(instance=ds1, max_candidates=64, seed=0)
    rng = np.random.default_rng(0)
    obs_list = []
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        obs_list.append({k: np.asarray(v).copy() for k, v in obs.items()})
        m = env.action_masks()
        obs, _, term, trunc, _ = env.step(int(rng.choice(np.flatnonzero(m))))
        if term or trunc:
            obs, _ = env.reset()
    batch = {k: th.as_tensor(np.stack([o[k] for o in obs_list])) for k in
             ("candidates", "candidate_mask", "candidate_features", "global")}
    th.manual_seed(0)
    a = CandidatePolicy(env.observation_space, env.action_space, lambda _: 1e-3, trim_padding=False)
    b = CandidatePolicy(env.observation_space, env.action_space, lambda _: 1e-3, trim_padding=True)
    b.load_state_dict(a.state_dict())
    assert int(batch["candidate_mask"].sum(1).max()) < 64  # trimming really happens
    with th.no_grad():
        la, va, ia, ma = a.candidate_scores(batch)
        lb, vb, ib, mb = b.candidate_scores(batch)
        k = lb.shape[1]
        assert th.equal(ia[:, :k], ib) and not ma[:, k:].any()
        assert th.allclose(la[:, :k][mb], lb[mb], atol=1e-5)
        assert th.allclose(va, vb, atol=1e-5)
        acts = ia[:, 0]
        _, lpa, ea = a.evaluate_actions(batch, acts)
        _, lpb, eb = b.evaluate_actions(batch, acts)
        assert th.allclose(lpa, lpb, atol=1e-5) and th.allclose(ea, eb, atol=1e-5)


def test_relaxed_order_keeps_the_optimal_choices_the_b_order_drops():
    """On generated clustered instances (many stations feasible at once) the 16 candidates
    closest to B miss some of the exact optimum's choices; the relaxed order (the default)
    keeps every one of them: the reason it is the default (docs/env.md, Candidate order)."""
    from agents.selection import held_out_instances
    from uavgbs_env.distribution import InstanceDistribution

    insts = held_out_instances(10, seed=123_000, distribution=InstanceDistribution(families=("clustered",)))
    K = TrainConfig().max_candidates
    dropped = {"relaxed": 0, "b": 0}
    for inst in insts:
        plan = solve(inst)
        for order in dropped:
            env = UAVGBSEnv(instance=inst, observation="compact", max_candidates=K, failures=False,
                            candidate_order=order)
            obs, _ = env.reset(seed=0)
            for node in inst.indices_of(plan.route[1:]):
                if node not in obs["candidates"][obs["candidate_mask"] > 0]:
                    dropped[order] += 1
                obs, *_ = env.step(int(node))
    assert dropped["relaxed"] == 0 and dropped["b"] > 0, dropped
