"""CleanRL-style PPO over the native vector env, the action being a candidate *slot*.

The network scores each of the K candidate rows of the compact observation (shared MLP over
``candidate_features`` plus ``global``), masks the empty slots, samples a slot and steps the
env with ``candidates[slot]``: the node index. ``autoreset_mode="same_step"`` makes every
step a real transition (the classic CleanRL loop). One file, no wrapper:

    python examples/cleanrl_ppo.py --total-steps 200000          # learns dataset-1-sized instances
    python examples/cleanrl_ppo.py --instance ../shared/data/contest2019_dataset1.csv --preset ds1
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

import uavgbs_env  # noqa: F401  (registers UAVGBS-v1)


class SlotPolicy(nn.Module):
    def __init__(self, f: int, g: int, hidden: int = 64) -> None:
        super().__init__()
        self.score = nn.Sequential(nn.Linear(f + g, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                   nn.Linear(hidden, 1))
        self.value = nn.Sequential(nn.Linear(f + g, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def forward(self, cf: th.Tensor, glob: th.Tensor, mask: th.Tensor):
        x = th.cat([cf, glob[:, None, :].expand(-1, cf.shape[1], -1)], dim=2)
        logits = self.score(x).squeeze(2).masked_fill(~mask, -1e9)
        w = mask.float()[:, :, None]
        value = self.value((x * w).sum(1) / w.sum(1).clamp(min=1.0)).squeeze(1)
        return th.distributions.Categorical(logits=logits), value


def obs_tensors(obs):
    return (th.as_tensor(obs["candidate_features"]), th.as_tensor(obs["global"]),
            th.as_tensor(obs["candidate_mask"] > 0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instance", default="generated:611:0")
    ap.add_argument("--preset", default=None)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--num-steps", type=int, default=32, help="rollout length per env")
    ap.add_argument("--total-steps", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    th.manual_seed(a.seed)
    envs = gym.make_vec("UAVGBS-v1", num_envs=a.num_envs, vectorization_mode="vector_entry_point",
                        instance=a.instance, preset=a.preset, max_candidates=16, failures=False, full_info=False,
                        autoreset_mode="same_step")
    n_feat, n_glob = envs.single_observation_space["candidate_features"].shape[1], \
        envs.single_observation_space["global"].shape[0]
    agent = SlotPolicy(n_feat, n_glob)
    opt = th.optim.Adam(agent.parameters(), lr=3e-4)
    N, T = a.num_envs, a.num_steps
    obs, _ = envs.reset(seed=a.seed)
    ended, successes, t0 = 0, 0, time.time()
    history: list[float] = []
    for _update in range(max(1, a.total_steps // (N * T))):
        buf: dict[str, list] = {k: [] for k in ("cf", "g", "m", "slot", "logp", "v", "r", "done")}
        for _ in range(T):
            cf, g, m = obs_tensors(obs)
            with th.no_grad():
                dist, v = agent(cf, g, m)
                slot = dist.sample()
            node = obs["candidates"][np.arange(N), slot.numpy()]
            obs, r, term, trunc, info = envs.step(node)
            done = term | trunc
            ended += int(done.sum())
            successes += int(info["final_info"]["is_success"][done].sum()) if done.any() else 0
            for k, x in zip(buf, (cf, g, m, slot, dist.log_prob(slot), v, th.as_tensor(r, dtype=th.float32),
                                  th.as_tensor(done, dtype=th.float32))):
                buf[k].append(x)
        with th.no_grad():
            _, last_v = agent(*obs_tensors(obs))
        adv, gae = th.zeros(T, N), th.zeros(N)
        for t in reversed(range(T)):  # GAE(gamma = 1, lambda = 0.95): the env's returns are undiscounted
            nv = last_v if t == T - 1 else buf["v"][t + 1]
            nonterm = 1.0 - buf["done"][t]
            delta = buf["r"][t] + nv * nonterm - buf["v"][t]
            gae = delta + 0.95 * nonterm * gae
            adv[t] = gae
        flat = {k: th.cat(v) if v[0].dim() > 1 else th.stack(v).reshape(-1) for k, v in buf.items()}
        flat["cf"], flat["g"], flat["m"] = (th.cat(buf["cf"]), th.cat(buf["g"]), th.cat(buf["m"]))
        ret, adv = (adv + th.stack(buf["v"])).reshape(-1), adv.reshape(-1)
        for _ in range(4):
            for idx in th.randperm(N * T).split(max(N * T // 4, 1)):
                dist, v = agent(flat["cf"][idx], flat["g"][idx], flat["m"][idx])
                ratio = (dist.log_prob(flat["slot"][idx]) - flat["logp"][idx]).exp()
                a_n = (adv[idx] - adv[idx].mean()) / (adv[idx].std() + 1e-8)
                pg = -th.min(ratio * a_n, ratio.clamp(0.8, 1.2) * a_n).mean()
                loss = pg + 0.5 * ((v - ret[idx]) ** 2).mean() - 0.01 * dist.entropy().mean()
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
        history.append(successes / max(ended, 1))
        ended = successes = 0
    steps = len(history) * N * T
    print(f"{steps} steps in {time.time() - t0:.1f} s; success rate first update {history[0]:.3f}, "
          f"last {history[-1]:.3f}")
    envs.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
