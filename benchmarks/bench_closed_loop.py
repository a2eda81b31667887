"""The closed loop under failures: the shipped agent against the exact closed-loop ceiling, what
its routes share with the heuristics, and one attempt to learn the closed loop from the ceiling.

    PYTHONPATH=. python benchmarks/bench_closed_loop.py [--episodes 400] [--agreement-per-family 25]
        [--clone-instances 12] [--clone-time 20] [--clone-repeats 16] [--validation-instances 8]
        [--validation-episodes 100] [--parts agreement,clone,search,suite,families,ranks] [--suite-search]
        [--ranks-instances 4,8,9] [--ranks-episodes 40] [--exit-instances 24] [--exit-episodes 24]
        [--contest-episodes 1000] [--append] [--store FILE]

1. **Heuristic agreement** on the agent's own held-out sets (``bench_generalist.held_out``: the
   first ``--agreement-per-family`` instances of each family of the training distribution):
   the leaderboard's agreement table (the share of instances where the nominal route is each
   heuristic's route, node for node) for ``agent-net:pretrained`` beside ``to_go_length_greedy`` and
   ``robust_length_greedy``.
2. **Clone of the ceiling**: the exact closed-loop ceiling
   (:func:`baselines.adaptive.closed_loop_ceiling`, ``--clone-time`` s per instance) of the
   first ``--clone-instances`` instances of the failure-heavy ``train`` split is flown
   ``--clone-repeats`` times under fresh failures in the agent's training env, every state
   labelled with the ceiling policy's next station (the optimal move from the true state with
   its budget), and a copy of the shipped weights is fitted to those states
   (``--clone-loss ce+value``: :func:`agents.imitation._fit`, cross-entropy plus the value
   regression; ``ce``: the cross-entropy alone; ``--clone-epochs`` passes, lr ``--clone-lr``,
   one thread). The clone and the shipped agent are compared on
   ``--validation-instances`` instances of the ``validation`` split (``--validation-episodes``
   episodes each, common random numbers), then flown on the held-out suite below.
3. **Decision-time search** (``--parts search``): ``agent:pretrained``
   (:class:`agents.search.RolloutSearch`, ``--search-top`` candidates, ``--search-rollouts``
   continuations each) beside the shipped agent on the same validation instances.
4. **The failure-heavy suite** (``failure-heavy``, held out): ``robust_length_greedy``,
   ``to_go_length_greedy``, ``agent-net:pretrained`` (``--suite-search``: and ``agent:pretrained``;
   and the clone) with ``--episodes`` failure
   episodes per instance, scored by the leaderboard against the ceiling held in the references.
5. **The held-out families** (``--parts families``): the model card's closed-loop table
   (``bench_generalist.failure_held_out``) for ``agent-net:pretrained`` and ``agent:pretrained``.
6. **Where the ceiling's moves rank** (``--parts ranks``): on the suite instances
   ``--ranks-instances``, the ceiling policy (recomputed, ``--clone-time`` x 3 s) flown
   ``--ranks-episodes`` times in the agent's env; at every state, the rank of the ceiling's move
   in the network's order of its candidates: whether the search's candidate set (its top 8)
   holds it, and how often greedy decoding picks it.
7. **Expert iteration, one round** (``--parts exit``): ``agent:pretrained`` (the search) flies
   ``--exit-episodes`` failure episodes on each of the first ``--exit-instances`` instances of the
   failure-heavy ``train`` split; every distinct state it meets is labelled with the search's move,
   and a copy of the shipped weights is fitted to those labels (the cross-entropy alone,
   ``--clone-epochs`` passes, lr ``--clone-lr``; the states where the search overrode the network
   ``--exit-weight`` times each). The distilled network, alone and with the search over
   it, beside the shipped one on the validation split.
8. **The contest data** (``--parts contest``): ``agent:pretrained`` (with its search),
   ``agent-net:pretrained`` and the two heuristics flown ``--contest-episodes`` times on each
   contest dataset (common random numbers, seed 0), with the wall time of each run.

Writes ``benchmarks/results/closed_loop.md`` (one file).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402

HEURISTICS = ("robust_length_greedy", "to_go_length_greedy")


def clone_of_the_ceiling(a, log=print) -> tuple[object, dict]:
    """The shipped weights fitted to the ceiling's moves on the failure-heavy training split."""
    import torch as th

    import agents
    from agents.envs import make_env
    from agents.imitation import _episode, _fit
    from agents.policy import REQUIRED_KEYS
    from agents.rollout import Agent
    from baselines.adaptive import AdaptiveChoice, closed_loop_ceiling
    from baselines.labels import is_feasible
    from uavgbs_env.distribution import failure_heavy_instance

    base = agents.load("pretrained")
    model = agents.load("pretrained").model  # a second copy: the one fitted
    kw = base.env_kwargs
    cfg = SimpleNamespace(max_steps=200, to_go_features=kw["to_go_features"])
    out: dict = {"obs": {k: [] for k in REQUIRED_KEYS}, "slot": [], "return": [], "episode": []}
    rng = np.random.default_rng(0)
    stats = {"instances": 0, "with_policy": 0, "teacher_seconds": 0.0, "states": 0, "ceilings": []}
    t0 = time.perf_counter()
    for j in range(a.clone_instances):
        inst = failure_heavy_instance("train", j, require=is_feasible)
        c = closed_loop_ceiling(inst, 10, a.clone_time, keep_policy=True)
        stats["instances"] += 1
        stats["teacher_seconds"] += c["seconds"]
        stats["ceilings"].append((inst.name, c["status"], c["budget"], c["success_probability"]))
        if "policy" not in c:
            continue
        stats["with_policy"] += 1
        env = make_env(instance=inst, failures=True, max_steps=cfg.max_steps, **kw)
        rule = AdaptiveChoice(c["policy"])
        for r in range(a.clone_repeats):
            stats["states"] += _episode(env, rule, 1000 * j + r, rng, 0.0, cfg, out, j)
        log(f"clone: {inst.name} ceiling {c['status']} K={c['budget']} P={c['success_probability']}, "
            f"{stats['states']} states so far ({time.perf_counter() - t0:.0f} s)")
    stats["label_seconds"] = time.perf_counter() - t0
    obs = {k: th.as_tensor(np.stack(v)) for k, v in out["obs"].items()}
    slot = th.as_tensor(np.array(out["slot"], dtype=np.int64))
    ret = th.as_tensor(np.array(out["return"], dtype=np.float32))
    with th.no_grad():
        before = float((model.policy.masked_scores(obs)[0].argmax(1) == slot).float().mean())
    t1 = time.perf_counter()
    if a.clone_loss == "ce+value":
        _, acc = _fit(model.policy, obs, slot, ret, a.clone_epochs, 256, a.clone_lr, 1)
    else:  # the cross-entropy alone: the value head (and its pull on the shared trunk) left as shipped
        acc = _fit_choices(model.policy, obs, slot, a.clone_epochs, a.clone_lr)
    stats.update(fit_seconds=time.perf_counter() - t1, accuracy_before=before, accuracy_after=acc / len(slot))
    return Agent(model, "clone-of-ceiling", env=base.env_kwargs), stats


def _fit_choices(policy, obs, slot, epochs: int, lr: float, batch: int = 256) -> float:
    """``epochs`` passes of Adam on the candidate cross-entropy only; the last pass's correct count."""
    import torch as th

    opt = th.optim.Adam(policy.parameters(), lr=lr)
    g = th.Generator().manual_seed(0)
    n, acc = len(slot), 0.0
    policy.set_training_mode(True)
    for _ep in range(epochs):
        perm, acc = th.randperm(n, generator=g), 0.0
        for b in range(0, n, batch):
            ix = perm[b:b + batch]
            logits = policy.masked_scores({k: v[ix] for k, v in obs.items()})[0]
            loss = th.nn.functional.cross_entropy(logits, slot[ix])
            opt.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            opt.step()
            acc += float((logits.argmax(1) == slot[ix]).float().sum())
    policy.set_training_mode(False)
    return acc


def ceiling_ranks(k: int, time_limit: float, episodes: int) -> dict:
    """Suite instance ``k``'s ceiling policy flown ``episodes`` times (common random numbers, seed
    0) in the shipped agent's env: per state, the rank of the ceiling's move in the network's
    order of its feasible candidates (``None``: not among them)."""
    import agents
    from agents.envs import make_env
    from agents.policy import ranked_candidates
    from baselines.adaptive import AdaptiveChoice, closed_loop_ceiling
    from baselines.heuristics import failure_draws
    from uavgbs.suites import get_suite

    agent = agents.load("pretrained")
    inst = get_suite("failure-heavy").instance(k)
    c = closed_loop_ceiling(inst, 10, time_limit, keep_policy=True)
    out: dict = {"name": inst.name, "status": c["status"], "budget": c["budget"], "P": c["success_probability"],
                 "ranks": [], "success": 0}
    if "policy" not in c:
        return out
    rule = AdaptiveChoice(c["policy"])
    env = make_env(instance=inst, failures=True, max_steps=inst.n + 1, **agent.env_kwargs)
    for u in failure_draws(inst, episodes, 0):
        obs, _ = env.reset(seed=0, options={"failure_draws": u})
        for _ in range(inst.n + 1):
            move = rule(inst, env.unwrapped.flight_state())
            if move is None:
                break
            order = ranked_candidates(agent.policy, obs)
            out["ranks"].append(order.index(move) if move in order else None)
            obs, _, term, trunc, info = env.step(move)
            if term or trunc:
                out["success"] += bool(info["is_success"])
                break
    return out


def distil_the_search(a, log=print) -> tuple[object, dict]:
    """One round of expert iteration: the search's moves on the failure-heavy training split,
    fitted into a copy of the shipped weights (see the module docstring, part 7)."""
    import torch as th

    import agents
    from agents.envs import eval_env
    from agents.policy import REQUIRED_KEYS
    from agents.rollout import Agent
    from agents.search import RolloutSearch, fly_with_search
    from baselines.heuristics import failure_draws
    from baselines.labels import is_feasible
    from uavgbs_env.distribution import failure_heavy_instance

    base = agents.load("pretrained")
    model = agents.load("pretrained").model  # a second copy: the one fitted
    search = RolloutSearch(base, top=a.search_top, rollouts=a.search_rollouts)
    obs_l: dict = {k: [] for k in REQUIRED_KEYS}
    slots: list[int] = []
    stats = {"episodes": 0, "states": 0, "success": 0}
    t0 = time.perf_counter()
    for j in range(a.exit_instances):
        inst = failure_heavy_instance("train", j, require=is_feasible)
        env = eval_env(inst, failures=True, **base.env_kwargs)
        seen: set = set()

        def label(route, failed, obs, move, seen=seen):  # each distinct state once, with the search's move
            key = (tuple(route), tuple(sorted(failed)))
            hit = np.flatnonzero((obs["candidates"] == move) & obs["candidate_mask"].astype(bool))
            if key not in seen and hit.size:
                seen.add(key)
                for k in REQUIRED_KEYS:
                    obs_l[k].append(np.array(obs[k]))
                slots.append(int(hit[0]))

        for u in failure_draws(inst, a.exit_episodes, 0):
            ep = fly_with_search(search, inst, u, env=env, on_move=label)
            stats["episodes"] += 1
            stats["success"] += ep.success
        log(f"exit: {inst.name}: {len(slots)} states so far ({time.perf_counter() - t0:.0f} s)")
    stats["states"] = len(slots)
    stats["label_seconds"] = time.perf_counter() - t0
    obs = {k: th.as_tensor(np.stack(v)) for k, v in obs_l.items()}
    slot = th.as_tensor(np.array(slots, dtype=np.int64))
    with th.no_grad():
        agree = model.policy.masked_scores(obs)[0].argmax(1) == slot
    stats["agree_before"] = float(agree.float().mean())
    # the states where the search overrode the network, --exit-weight times each (the rest once)
    rows = th.cat([th.arange(len(slots))] + [th.nonzero(~agree).squeeze(1)] * max(a.exit_weight - 1, 0))
    t1 = time.perf_counter()
    _fit_choices(model.policy, {k: v[rows] for k, v in obs.items()}, slot[rows], a.clone_epochs, a.clone_lr)
    with th.no_grad():
        after = model.policy.masked_scores(obs)[0].argmax(1) == slot
    stats.update(fit_seconds=time.perf_counter() - t1, agree_after=float(after.float().mean()),
                 overridden=int((~agree).sum()), overridden_after=float(after[~agree].float().mean()))
    return Agent(model, "distilled", env=base.env_kwargs), stats


def _share(ranks: list, top: int | None) -> str:
    """The share of ``ranks`` below ``top`` (``None``: ranked at all)."""
    hit = sum(1 for x in ranks if x is not None and (top is None or x < top))
    return f"{100 * hit / max(len(ranks), 1):.1f} %"


def validation(runners, count: int, episodes: int) -> dict:
    """Pooled success rate and mean length of the successes (metres) per runner on the first
    ``count`` instances of the failure-heavy validation split (common random numbers)."""
    from baselines.heuristics import failure_draws
    from baselines.labels import is_feasible
    from uavgbs_env.distribution import failure_heavy_instance
    from uavgbs_env.route import simulate

    res: dict = {r.name: {"ok": 0, "n": 0, "lengths": []} for r in runners}
    for j in range(count):
        inst = failure_heavy_instance("validation", j, require=is_feasible)
        u = failure_draws(inst, episodes, 0)
        for r in runners:
            for e in range(episodes):
                o = r.fly(inst, u[e])
                res[r.name]["n"] += 1
                tr = simulate(inst, o.route, failed=o.failed) if o.success else None
                if tr is not None and tr.feasible:
                    res[r.name]["ok"] += 1
                    res[r.name]["lengths"].append(tr.length)
    return {k: {"success": v["ok"] / max(v["n"], 1), "episodes": v["n"],
                "mean_length": float(np.mean(v["lengths"])) if v["lengths"] else math.nan} for k, v in res.items()}


PARTS = ("agreement", "clone", "search", "suite", "families", "ranks", "exit", "contest")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default="agreement,clone,suite", help=f"comma-separated, of {', '.join(PARTS)}")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--agreement-per-family", type=int, default=25)
    ap.add_argument("--clone-instances", type=int, default=12)
    ap.add_argument("--clone-time", type=float, default=20.0)
    ap.add_argument("--clone-repeats", type=int, default=16)
    ap.add_argument("--clone-epochs", type=int, default=20)
    ap.add_argument("--clone-lr", type=float, default=1e-4)
    ap.add_argument("--clone-loss", choices=("ce+value", "ce"), default="ce+value",
                    help="the fit: cross-entropy plus the value regression (agents.imitation's), or the cross-entropy alone")
    ap.add_argument("--search-top", type=int, default=8)
    ap.add_argument("--search-rollouts", type=int, default=64)
    ap.add_argument("--suite-search", action="store_true", help="fly agent:pretrained on the suite too")
    ap.add_argument("--validation-instances", type=int, default=8)
    ap.add_argument("--validation-episodes", type=int, default=100)
    ap.add_argument("--family-instances", type=int, default=25)
    ap.add_argument("--family-episodes", type=int, default=20)
    ap.add_argument("--ranks-instances", default="4,8,9", help="suite instances of --parts ranks (comma-separated)")
    ap.add_argument("--ranks-episodes", type=int, default=40)
    ap.add_argument("--exit-instances", type=int, default=24)
    ap.add_argument("--exit-episodes", type=int, default=24)
    ap.add_argument("--exit-weight", type=int, default=1, help="copies of each state where the search overrode the network")
    ap.add_argument("--contest-episodes", type=int, default=1000)
    ap.add_argument("--store", default=None, help="reference store (default: uavgbs's)")
    ap.add_argument("--name", default="closed_loop")
    ap.add_argument("--append", action="store_true", help="add this run's sections (with its command) to the file")
    a = ap.parse_args(argv)
    parts = [x.strip() for x in a.parts.split(",") if x.strip()]
    if not parts or set(parts) - set(PARTS):
        ap.error(f"--parts {a.parts!r}: expected some of {', '.join(PARTS)}")
    import torch as th

    th.set_num_threads(1)
    from bench_generalist import held_out

    import agents
    from uavgbs.leaderboard import agreement_table, benchmark, table
    from uavgbs.policies import AgentRunner, make_runner
    from uavgbs.store import ReferenceStore
    from uavgbs_env.distribution import FAMILIES

    args = list(argv if argv is not None else sys.argv[1:])
    shown = [("FILE" if k > 0 and args[k - 1] == "--store" else x) for k, x in enumerate(args)]  # a cache: no path
    command = "`PYTHONPATH=. python benchmarks/bench_closed_loop.py " + " ".join(shown) + "`"
    lines = ([f"# Appended by {command}", "", machine(), ""] if a.append else
             ["# The closed loop: the shipped agent, the heuristics and the exact closed-loop ceiling", "",
              machine(), "", f"Command: {command}", ""])
    t0 = time.perf_counter()
    extra: list = []
    with ReferenceStore(a.store) as st:
        if "agreement" in parts:
            lines += ["## Same route as a heuristic, on the agent's held-out sets", "",
                      f"The first {a.agreement_per_family} held-out instances per family (`bench_generalist.held_out`, "
                      "failures off): the share of instances where the nominal route is each heuristic's, node for "
                      "node.", ""]
            for fam in FAMILIES:
                b = benchmark(held_out(fam, a.agreement_per_family), ["agent-net:pretrained", *HEURISTICS], store=st,
                              adaptive_time_limit=0)  # the agreement needs the optimum's route, not the adaptive P
                lines += [f"**{fam}**", "", agreement_table(b), ""]
                print(f"agreement {fam} done ({time.perf_counter() - t0:.0f} s)", flush=True)
        shipped = make_runner("agent-net:pretrained")
        if "clone" in parts:
            clone, cs = clone_of_the_ceiling(a)
            cr = AgentRunner(clone, "clone-of-ceiling")
            val = validation([shipped, cr, make_runner("robust_length_greedy")], a.validation_instances,
                             a.validation_episodes)
            lines += ["## Experiment: behaviour cloning of the ceiling (from the shipped weights)", "",
                      f"Teacher: the exact closed-loop ceiling of the first {cs['instances']} instances of the "
                      f"failure-heavy `train` split ({cs['with_policy']} with a policy; {a.clone_time:g} s each, "
                      f"{cs['teacher_seconds']:.0f} s in all), flown {a.clone_repeats} times each: {cs['states']} "
                      f"labelled states ({cs['label_seconds']:.0f} s). The shipped network chose the ceiling's "
                      f"move on {100 * cs['accuracy_before']:.1f} % of them before the fit and "
                      f"{100 * cs['accuracy_after']:.1f} % after ({a.clone_epochs} epochs, lr {a.clone_lr:g}, loss {a.clone_loss}, "
                      f"{cs['fit_seconds']:.0f} s, one thread).", "", *_validation_lines(a, val)]
            extra.append(cr)
            print(f"clone done ({time.perf_counter() - t0:.0f} s)", flush=True)
        if "search" in parts:
            srch = AgentRunner(agents.load("pretrained"), "agent:pretrained", search=True)
            assert srch.search is not None
            srch.search.top, srch.search.rollouts = a.search_top, a.search_rollouts
            t1 = time.perf_counter()
            val = validation([shipped, srch, make_runner("robust_length_greedy")], a.validation_instances,
                             a.validation_episodes)
            lines += ["## Decision-time search at every move (the shipped agent as prior and as the continuation)", "",
                      f"`agent:pretrained` (`agents.search.RolloutSearch`): at every move the network's "
                      f"{a.search_top} most likely candidates are each flown {a.search_rollouts} times to the end "
                      "from the true state in the batched env (the network flies the continuations; fresh failure "
                      "draws, the same under every candidate); the network's own choice is kept unless another "
                      f"beats it significantly, on success, then on length. {srch.search.searches} searches, "
                      f"{time.perf_counter() - t1:.0f} s for the whole validation run below.", "",
                      *_validation_lines(a, val)]
        if "exit" in parts:
            dist, es = distil_the_search(a)
            srch = AgentRunner(agents.load("pretrained"), "agent:pretrained", search=True)
            dsrch = AgentRunner(dist, "distilled with search", search=True)
            for r in (srch, dsrch):
                assert r.search is not None
                r.search.top, r.search.rollouts = a.search_top, a.search_rollouts
            t1 = time.perf_counter()
            val = validation([shipped, AgentRunner(dist, "distilled"), srch, dsrch], a.validation_instances,
                             a.validation_episodes)
            lines += ["## Experiment: expert iteration, one round (the search distilled into the network)", "",
                      f"`agent:pretrained` flew {es['episodes']} failure episodes on the first {a.exit_instances} "
                      f"instances of the failure-heavy `train` split (success {es['success'] / max(es['episodes'], 1):.3f}); "
                      f"its move at each of the {es['states']} distinct states it met is the label "
                      f"({es['label_seconds']:.0f} s). The shipped network chose that move on "
                      f"{100 * es['agree_before']:.1f} % of them before the fit and {100 * es['agree_after']:.1f} % "
                      f"after; on the {es['overridden']} states where the search overrode it, "
                      f"{100 * es['overridden_after']:.1f} % after ({a.clone_epochs} epochs, lr {a.clone_lr:g}, "
                      f"cross-entropy, those states {a.exit_weight} times each, {es['fit_seconds']:.0f} s, one thread). "
                      f"Validation {time.perf_counter() - t1:.0f} s.", "", *_validation_lines(a, val)]
        if "suite" in parts:
            pols = [*HEURISTICS, "agent-net:pretrained", *(["agent:pretrained"] if a.suite_search else []), *extra]
            b = benchmark("failure-heavy", pols, episodes=a.episodes, store=st)
            lines += _suite_lines(a, b, agreement_table, table)
    if "families" in parts:  # the model card's closed-loop table, with and without the search
        from bench_generalist import failure_held_out

        lines += [f"## The agent's held-out families, failures on ({a.family_instances} instances per family x "
                  f"{a.family_episodes} episodes, `bench_generalist.failure_held_out`)", "",
                  "| family | policy | success | instances with every episode at B | mean length / AB |",
                  "|---|---|---|---|---|"]
        rows = {spec: failure_held_out(spec, a.family_instances, a.family_episodes)
                for spec in ("agent-net:pretrained", "agent:pretrained")}
        for fam in rows["agent-net:pretrained"]:
            seen = set()
            for spec in rows:
                for r in rows[spec][fam]:
                    if r["policy"] not in seen:
                        seen.add(r["policy"])
                        lines.append(f"| {fam} | {r['policy']} | {r['success_rate']:.3f} | {r['all_success']} / "
                                     f"{r['instances']} | {r['mean_length_ratio']:.4f} |")
        lines.append("")
    if "contest" in parts:
        from uavgbs.fly import fly
        from uavgbs_env.loaders import contest_instance

        lines += [f"## The contest data, failures on ({a.contest_episodes} episodes, common random numbers, seed 0)", "",
                  "| dataset | policy | success [Wilson 95 %] | mean length of the successes | wall s |",
                  "|---|---|---|---|---|"]
        runners = [make_runner(spec) for spec in ("agent:pretrained", "agent-net:pretrained", *HEURISTICS)]
        for ds in (1, 2):
            inst = contest_instance(ds)
            for r in runners:
                t1 = time.perf_counter()
                f = fly(inst, r, a.contest_episodes, seed=0)
                ml = "-" if f["mean_length"] is None else f"{f['mean_length']:,.0f} m"
                lines.append(f"| {ds} | {r.name} | {f['success_rate']:.3f} [{f['ci_low']:.3f}, {f['ci_high']:.3f}] "
                             f"| {ml} | {time.perf_counter() - t1:.1f} |")
                print(lines[-1], flush=True)
        lines.append("")
    if "ranks" in parts:
        lines += ["## Where the ceiling's moves rank in the network's order", "",
                  f"The ceiling policy ({3 * a.clone_time:g} s per instance) flown {a.ranks_episodes} times (common "
                  "random numbers, seed 0) in the shipped agent's env; at each of its states, the rank of its move "
                  "among the network's candidates (most likely first; the search tries the first 8).", "",
                  "| instance | ceiling (budget) | episodes at B | states | rank 1 | rank <= 2 | rank <= 4 | rank <= 8 | "
                  "among the candidates |", "|---|---|---|---|---|---|---|---|---|"]
        for k in (int(x) for x in a.ranks_instances.split(",") if x.strip()):
            r = ceiling_ranks(k, 3 * a.clone_time, a.ranks_episodes)
            rk = r["ranks"]
            lines.append(f"| {r['name']} ({r['status']}) | {r['P']:.4f} ({r['budget']}) | {r['success']} / "
                         f"{a.ranks_episodes} | {len(rk)} | " + " | ".join(_share(rk, t) for t in (1, 2, 4, 8, None))
                         + " |")
            print(lines[-1], flush=True)
        lines.append("")
    lines += [f"Total {time.perf_counter() - t0:.0f} s.", ""]
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"{a.name}.md"
    text = "\n".join(lines) + "\n"
    if a.append and out.exists():
        text = out.read_text() + "\n" + text
    out.write_text(text)
    print("\n".join(lines))
    print(f"written to {out}")
    return 0


def _validation_lines(a, val: dict) -> list[str]:
    out = [f"Failure-heavy `validation` split ({a.validation_instances} instances x {a.validation_episodes} "
           "episodes, common random numbers), pooled:", "",
           "| policy | success | SE | mean length of the successes (m) |", "|---|---|---|---|"]
    for k, v in val.items():
        se = math.sqrt(v["success"] * (1 - v["success"]) / v["episodes"])
        out.append(f"| {k} | {v['success']:.4f} | {se:.4f} | {v['mean_length']:,.0f} |")
    return out + [""]


def _suite_lines(a, b: dict, agreement_table, table) -> list[str]:
    lines = ["## The failure-heavy suite (held out) against the closed-loop ceiling", "",
             f"`failure-heavy@v1`, {b['meta']['instances']} instances, {a.episodes} failure episodes each "
             "(common random numbers, seed 0); references from the store (the ceiling: best over budgets from "
             "the optimal count to +10, 60 s per instance).", "", table(b), ""]
    pols = b["policies"]
    names = list(pols)
    lines += ["Per instance: success rate (* = within 2.5 SE of P*) and mean length gap to E*[L given success]:",
              "", "| instance | P* (budget) | E*[L given success] | " + " | ".join(names) + " |",
              "|" + "---|" * (len(names) + 3)]
    for k, ref in enumerate(pols[names[0]]["per_instance"]):
        cells = []
        for n in names:
            r = pols[n]["per_instance"][k]
            lg = r.get("ceiling_length_gap_pct")
            cells.append(f"{r['success_rate']:.3f}{'*' if r.get('ceiling_within_noise') else ''}, "
                         + (f"{lg:+.2f} %" if lg is not None else "-"))
        pc = ref.get("ceiling_p")
        lines.append(f"| {ref['instance']} ({ref['ceiling_status']}) | "
                     + (f"{pc:.4f} ({ref['ceiling_budget']})" if pc is not None else "-") + " | "
                     + (f"{ref['ceiling_length']:,.0f}" if ref.get("ceiling_length") else "-") + " | "
                     + " | ".join(cells) + " |")
    return lines + ["", "Same route as a heuristic on the suite (failures off):", "", agreement_table(b), ""]


if __name__ == "__main__":
    raise SystemExit(main())
