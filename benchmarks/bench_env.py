"""Steps per second of UAVGBS-v1 on a dataset-1-sized instance, with CartPole-v1 as yardstick.

Every UAVGBS measurement calls ``action_masks()`` before each step (as MaskablePPO does) and
picks a uniformly random valid node; episodes are reset inside the timed loop. Vectorised
runs count the steps of all sub-environments; the native batched ``UAVGBSVectorEnv`` is
measured for N = 1, 16, 64, 256, 1024. Each figure is the best of ``--repeat`` runs; the
"x CartPole" column divides by the single CartPole env measured in the same run. Rows marked
"numpy" run the core's numpy path (``compiled=False``), the others its numba kernel when
numba is installed (``uavgbs_env.kernels``).

    python benchmarks/bench_env.py                 # contest dataset 1 if found, else generated:611
    python benchmarks/bench_env.py --steps 5000 --no-vec --profile
"""

from __future__ import annotations

import argparse
import cProfile
import datetime as _dt
import io
import os
import platform
import pstats
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from uavgbs_env.env import UAVGBSEnv  # noqa: E402
from uavgbs_env.loaders import contest_instance, resolve_instance  # noqa: E402


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def numba_version() -> str:
    from uavgbs_env import kernels

    return f"{kernels.numba.__version__}, kernel {'on' if kernels.ENABLED else 'off'}" if kernels.AVAILABLE else "absent"


def pick_instance(spec: str | None):
    if spec:
        return resolve_instance(spec, preset="ds1")
    try:
        return contest_instance(1)
    except Exception:  # no contest data here: a generated instance of the same size
        return resolve_instance("generated:611", preset="ds1")


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _rates(steps: int, start: tuple[float, float]) -> tuple[float, float]:
    """(steps per wall second, steps per CPU second of this process)."""
    wall, cpu = time.perf_counter() - start[0], time.process_time() - start[1]
    return steps / wall, steps / max(cpu, 1e-9)


YARDSTICK_STEPS = 20_000  # CartPole steps per yardstick run (at ~95k steps/s: 0.2 s)


# -- single env loops --------------------------------------------------------------------
def run_cartpole(steps: int) -> tuple[float, int]:
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    acts = np.random.default_rng(0).integers(0, 2, size=steps).tolist()
    episodes = 0
    t = _clock()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
            episodes += 1
    return _rates(steps, t), episodes


def run_masked(env, steps: int) -> tuple[float, int]:
    """``env``: anything with reset/step and a reachable ``action_masks``."""
    masks = env.unwrapped.action_masks if hasattr(env, "unwrapped") else env.action_masks
    u = np.random.default_rng(0).random(steps).tolist()
    env.reset(seed=0)
    episodes = 0
    t = _clock()
    for k in range(steps):
        idx = np.flatnonzero(masks())
        _, _, term, trunc, _ = env.step(idx[int(u[k] * len(idx))])
        if term or trunc:
            env.reset()
            episodes += 1
    return _rates(steps, t), episodes


# -- vectorised loops -------------------------------------------------------------------------
def _factory(instance, observation):
    def make():
        return UAVGBSEnv(instance, observation=observation)
    return make


def run_gym_vector(cls, instance, observation: str, steps: int, n_envs: int = 2) -> tuple[float, int]:
    venv = cls([_factory(instance, observation) for _ in range(n_envs)])
    try:
        venv.reset(seed=0)
        u = np.random.default_rng(0).random((steps // n_envs, n_envs))
        episodes = 0
        t = _clock()
        for row in u:
            masks = venv.call("action_masks")
            acts = np.zeros(n_envs, dtype=np.int64)
            for e, m in enumerate(masks):
                idx = np.flatnonzero(m)
                # after an episode ends, Gymnasium's next-step autoreset ignores the action
                acts[e] = idx[int(row[e] * len(idx))] if len(idx) else 0
            _, _, term, trunc, _ = venv.step(acts)
            episodes += int(np.sum(term | trunc))
        return _rates(len(u) * n_envs, t), episodes
    finally:
        venv.close()


def run_sb3_vector(kind: str, instance, observation: str, steps: int, n_envs: int = 2) -> tuple[float, int]:
    from sb3_contrib.common.maskable.utils import get_action_masks
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    cls = DummyVecEnv if kind == "dummy" else SubprocVecEnv
    venv = cls([_factory(instance, observation) for _ in range(n_envs)])
    try:
        venv.seed(0)
        venv.reset()
        u = np.random.default_rng(0).random((steps // n_envs, n_envs))
        episodes = 0
        t = _clock()
        for row in u:
            masks = get_action_masks(venv)
            acts = np.array([np.flatnonzero(m)[int(r * m.sum())] for m, r in zip(masks, row)])
            _, _, done, _ = venv.step(acts)
            episodes += int(done.sum())
        return _rates(len(u) * n_envs, t), episodes
    finally:
        venv.close()


def pick_valid(masks: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Per row of the (N, n) bool ``masks``, the ``floor(u * count)``-th valid node in index
    order (what ``run_masked`` picks with ``np.flatnonzero``); 0 for rows with none (finished
    episodes: the autoreset ignores their action). One ``flatnonzero`` of the whole mask."""
    N, n = masks.shape
    fl = np.flatnonzero(masks)
    cnt = np.count_nonzero(masks, axis=1)
    start = np.cumsum(cnt) - cnt
    acts = np.zeros(N, dtype=np.int64)
    has = np.flatnonzero(cnt)
    k = start[has] + (u[has] * cnt[has]).astype(np.int64)
    acts[has] = fl[k] - has * n
    return acts


def run_native_vector(instance, observation: str, n_envs: int, steps: int, full_info: bool = True,
                      **kwargs) -> tuple[tuple[float, float], int]:
    """The native batched ``UAVGBSVectorEnv`` (``gym.make_vec(..., vectorization_mode=
    "vector_entry_point")``): ``action_masks()`` each step and one uniform random valid
    node per episode drawn from the (N, n) mask in numpy (:func:`pick_valid`), so the
    action sampling is batched too and counted in the timing. ``kwargs``: more env kwargs
    (the training ones)."""
    venv = gym.make_vec("UAVGBS-v1", num_envs=n_envs, vectorization_mode="vector_entry_point",
                        instance=instance, observation=observation, full_info=full_info, **kwargs)
    try:
        venv.reset(seed=0)
        rounds = max(1, steps // n_envs)
        u = np.random.default_rng(0).random((rounds, n_envs))
        masks = venv.unwrapped.action_masks
        episodes = 0
        t = _clock()
        for row in u:
            _, _, term, trunc, _ = venv.step(pick_valid(masks(), row))
            episodes += int(np.sum(term | trunc))
        return _rates(rounds * n_envs, t), episodes
    finally:
        venv.close()


def training_kwargs(instance) -> dict:
    """The env kwargs the native training env uses (``agents.envs.native_vec_env`` with
    ``agents.training``'s ``max_candidates=16``): compact, failures off, the episode cap and
    the training reward."""
    from agents.envs import TRAIN_MAX_STEPS, training_reward

    max_steps = min(TRAIN_MAX_STEPS, instance.n_stations + 1)
    return dict(failures=False, max_steps=max_steps, reward=training_reward(instance, max_steps),
                max_candidates=16)


def run_cartpole_vector(kind: str, steps: int, n_envs: int = 2) -> float:
    if kind == "sync":
        venv = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(n_envs)])
        venv.reset(seed=0)
        acts = np.random.default_rng(0).integers(0, 2, size=(steps // n_envs, n_envs))
        t = _clock()
        for a in acts:
            venv.step(a)
    else:
        from stable_baselines3.common.vec_env import DummyVecEnv

        venv = DummyVecEnv([lambda: gym.make("CartPole-v1") for _ in range(n_envs)])
        venv.reset()
        acts = np.random.default_rng(0).integers(0, 2, size=(steps // n_envs, n_envs))
        t = _clock()
        for a in acts:
            venv.step(a)
    rate = _rates(len(acts) * n_envs, t)
    venv.close()
    return rate, 0


def best(fn, repeat: int):
    """The run with the highest wall-clock rate: ((wall, cpu), episodes)."""
    return max((fn() for _ in range(repeat)), key=lambda r: r[0][0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instance", default=None, help="instance (default: contest dataset 1, else generated:611)")
    ap.add_argument("--steps", type=int, default=30_000, help="steps per single-env measurement")
    ap.add_argument("--vec-steps", type=int, default=10_000, help="total steps per vectorised measurement")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    ap.add_argument("--no-vec", action="store_true", help="skip the gymnasium/SB3 vectorised measurements")
    ap.add_argument("--no-native", action="store_true", help="skip the native UAVGBSVectorEnv measurements")
    ap.add_argument("--native-n", type=int, nargs="+", default=[1, 16, 64, 256, 1024],
                    help="num_envs of the native vector env runs")
    ap.add_argument("--train-n", type=int, nargs="+", default=[64, 256, 1024],
                    help="num_envs of the native runs with the training kwargs (full_info=False)")
    ap.add_argument("--orders", action="store_true",
                    help="also compare the two candidate orders (b, relaxed) with the training kwargs")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of the single full-observation env")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "env.md"),
                    help="markdown results file ('' to skip writing)")
    args = ap.parse_args(argv)

    inst = pick_instance(args.instance)
    load_before = load_average()
    rows: list[tuple[str, float, float | None, str]] = []

    def add(name, rates, note="", cpu_ok=True):
        wall, cpu = rates
        rows.append((name, wall, cpu if cpu_ok else None, note))
        cpu_txt = f"{cpu:>10,.0f}" if cpu_ok else f"{'n/a':>10}"
        ratio = cpu / rows[0][2] if cpu_ok else wall / rows[0][1]
        print(f"{name:<62} {wall:>10,.0f} wall {cpu_txt} cpu steps/s  {ratio:.3f}x CartPole  {note}", flush=True)

    print(f"instance: {inst.summary()}  ({inst.n} nodes); load average before: {load_before}")
    r, ep = best(lambda: run_cartpole(max(args.steps, YARDSTICK_STEPS)), args.repeat)
    add("CartPole-v1, gym.make, single env (yardstick)", r, f"{ep} episodes")
    cart, cart_cpu = rows[0][1], rows[0][2]
    for obs in ("full", "compact"):
        r, ep = best(lambda obs=obs: run_masked(UAVGBSEnv(inst, observation=obs), args.steps), args.repeat)
        add(f"UAVGBSEnv observation={obs}, single env + action_masks()", r,
            f"{args.steps / max(ep, 1):.1f} steps/episode")
    r, ep = best(lambda: run_masked(UAVGBSEnv(inst, compiled=False), args.steps), args.repeat)
    add("UAVGBSEnv compact, numpy path (compiled=False) + action_masks()", r, "")
    r, ep = best(lambda: run_masked(gym.make("UAVGBS-v1", instance=inst, preset="ds1"), args.steps), args.repeat)
    add("gym.make('UAVGBS-v1', instance=ds1, preset='ds1') defaults (+ wrappers) + masks", r,
        "compact, failures on, K = 64 (target >= 0.25x CartPole)")
    r, ep = best(lambda: run_masked(gym.make("UAVGBS-v1", instance=inst, observation="full"), args.steps),
                 args.repeat)
    add("gym.make('UAVGBS-v1', observation=full) (+ wrappers) + masks", r, "")
    r, ep = best(lambda: run_masked(UAVGBSEnv(inst, observation="compact", failures=False), args.steps),
                 args.repeat)
    add("UAVGBSEnv compact, failures=False, + action_masks()", r, f"{args.steps / max(ep, 1):.1f} steps/episode")
    if not args.no_vec:
        vs = args.vec_steps
        add("CartPole-v1 SyncVectorEnv x2 (yardstick)", best(lambda: run_cartpole_vector("sync", vs), args.repeat)[0])
        add("CartPole-v1 SB3 DummyVecEnv x2 (yardstick)",
            best(lambda: run_cartpole_vector("dummy", vs), args.repeat)[0])
        for obs in ("compact", "full"):
            r, _ = best(lambda obs=obs: run_gym_vector(gym.vector.SyncVectorEnv, inst, obs, vs), args.repeat)
            add(f"UAVGBS {obs} gymnasium SyncVectorEnv x2 + masks", r)
            r, _ = best(lambda obs=obs: run_sb3_vector("dummy", inst, obs, vs), args.repeat)
            add(f"UAVGBS {obs} SB3 DummyVecEnv x2 + get_action_masks", r)
            r, _ = best(lambda obs=obs: run_sb3_vector("subproc", inst, obs, vs), args.repeat)
            add(f"UAVGBS {obs} SB3 SubprocVecEnv x2 + get_action_masks", r, cpu_ok=False)
    if not args.no_native:
        single = next(w for name, w, _, _ in rows if name.startswith("UAVGBSEnv compact, failures=False"))
        single_c = next(w for name, w, _, _ in rows if name.startswith("UAVGBSEnv observation=compact"))
        for N in args.native_n:
            steps = max(args.vec_steps, 50 * N)
            for full_info in ((True, False) if N >= 256 else (True,)):
                r, ep = best(lambda N=N, steps=steps, full_info=full_info: run_native_vector(inst, "compact", N, steps, full_info),
                             args.repeat)
                tag = "" if full_info else ", full_info=False"
                add(f"UAVGBSVectorEnv compact x{N}{tag} + action_masks() (native, batched)", r,
                    f"{r[0] / single_c:.1f}x the single compact env; {steps // N} steps of {N}, {ep} episodes")
        for N in (256,):
            r, _ = best(lambda N=N: run_native_vector(inst, "full", N, max(args.vec_steps, 20 * N)), args.repeat)
            single_f = next(w for name, w, _, _ in rows if name.startswith("UAVGBSEnv observation=full"))
            add(f"UAVGBSVectorEnv full x{N} + action_masks() (native, batched)", r,
                f"{r[0] / single_f:.1f}x the single full env")
            r, _ = best(lambda N=N: run_native_vector(inst, "compact", N, max(args.vec_steps, 50 * N), False,
                                                      compiled=False), args.repeat)
            add(f"UAVGBSVectorEnv compact x{N}, full_info=False, numpy path (compiled=False)", r, "")
        del single
        # the training configuration (issue 13's target: >= 10x the single env per CPU second at N = 256)
        tkw = training_kwargs(inst)
        r, ep = best(lambda: run_masked(UAVGBSEnv(inst, observation="compact", **tkw), args.steps), args.repeat)
        add("training kwargs: UAVGBSEnv compact, K=16, failures off, capped, training reward + masks", r,
            f"{args.steps / max(ep, 1):.1f} steps/episode")
        single_t = rows[-1][1:3]
        for N in args.train_n:
            steps = max(args.vec_steps, 50 * N)
            r, ep = best(lambda N=N, steps=steps: run_native_vector(inst, "compact", N, steps, False, **tkw),
                         args.repeat)
            add(f"training kwargs: UAVGBSVectorEnv x{N}, full_info=False + action_masks()", r,
                f"{r[1] / single_t[1]:.1f}x (cpu), {r[0] / single_t[0]:.1f}x (wall) the single env with the "
                f"training kwargs; {steps // N} steps of {N}, {ep} episodes")
            if N == max(args.train_n):
                r, ep = best(lambda N=N, steps=steps: run_native_vector(inst, "compact", N, steps, False,
                                                                        compiled=False, **tkw), args.repeat)
                add(f"training kwargs: UAVGBSVectorEnv x{N}, full_info=False, numpy path (compiled=False)", r,
                    f"{steps // N} steps of {N}, {ep} episodes")
    if args.orders:
        # the relaxed order computes every feasible node's features before cutting to K: its price
        tkw = training_kwargs(inst)
        steps = max(args.vec_steps, 50 * 256)
        for order in ("b", "relaxed"):
            r, ep = best(lambda order=order: run_masked(UAVGBSEnv(inst, observation="compact", candidate_order=order,
                                                                  **tkw), args.steps), args.repeat)
            add(f"candidate_order={order}: training kwargs, single UAVGBSEnv + masks", r,
                f"{args.steps / max(ep, 1):.1f} steps/episode")
            r, ep = best(lambda order=order: run_native_vector(inst, "compact", 256, steps, False,
                                                               candidate_order=order, **tkw), args.repeat)
            add(f"candidate_order={order}: training kwargs, UAVGBSVectorEnv x256, full_info=False", r,
                f"{steps // 256} steps of 256, {ep} episodes")
    # the yardstick again at the end (a short CartPole run at the start can meet a slow spell of the
    # shared host: 55-98k steps/s seen in runs minutes apart); the faster of the two divides, which
    # makes every ratio the smaller (conservative) one
    r_end, _ = best(lambda: run_cartpole(max(args.steps, YARDSTICK_STEPS)), args.repeat)
    print(f"CartPole-v1 again at the end: {r_end[0]:,.0f} wall {r_end[1]:,.0f} cpu steps/s", flush=True)
    cart_start = rows[0][2]
    if r_end[1] > cart_cpu:
        cart, cart_cpu = r_end
    load_after = load_average()
    print(f"load average after: {load_after}")

    prof_text = ""
    if args.profile:
        env = UAVGBSEnv(inst, observation="full")
        pr = cProfile.Profile()
        pr.enable()
        run_masked(env, min(args.steps, 20_000))
        pr.disable()
        buf = io.StringIO()
        pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(15)
        prof_text = buf.getvalue()
        print(prof_text)

    if args.out:
        cmd = "python benchmarks/bench_env.py " + " ".join(argv if argv is not None else sys.argv[1:])
        lines = [
            "# UAVGBS-v1 environment speed",
            "",
            f"- command: `{cmd.strip()}`",
            f"- date: {_dt.datetime.now().isoformat(timespec='seconds')}",
            f"- machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; Python {platform.python_version()}, "
            f"numpy {np.__version__}, gymnasium {gym.__version__}",
            f"- instance: {inst.summary()} ({inst.n} nodes, so Discrete({inst.n}))",
            f"- load average (1, 5, 15 min) before: {load_before}; after: {load_after} "
            "(the machine is shared: a load above ~1 means other jobs competed for the 2 cores)",
            f"- {args.steps} steps per single-env run, {args.vec_steps} per vectorised run, best of {args.repeat}; "
            "each step calls action_masks() and picks a uniform random valid node; resets are inside the timing",
            "- native UAVGBSVectorEnv runs: max(vec-steps, 50 N) total steps (full observation: 20 N); the random "
            "valid actions are drawn for all N episodes at once from the (N, n) mask (one flatnonzero, "
            "bench_env.pick_valid: the same actions as the single env's flatnonzero pick); 'Nx' compares (wall) "
            "with the single env of the same observation mode and failures on (the native runs use the default "
            "failures=True, max_candidates=64); numpy runs single-threaded, so wall and cpu rates are per core",
            "- 'training kwargs' rows: the kwargs of agents.envs.native_vec_env as agents/training.py uses them "
            "(compact, max_candidates=16, failures=False, max_steps=min(64, stations + 1), training_reward); "
            "their 'x' compares steps per CPU second with the single env with the same kwargs, measured in the "
            "same run (issue 13's target: >= 10x at N = 256)",
            "",
            "- wall = steps per wall-clock second; cpu = steps per CPU second of the benchmark process "
            "(leaves out the time spent waiting for a core, not the slowdown from caches shared with other "
            "jobs; n/a for subprocess envs, whose work is in other processes)",
            "",
            f"- numba: {numba_version()} (the rows without 'numpy path' use the compiled kernel when it is there)",
            "",
            "- 'x CartPole' = steps per CPU second / CartPole's steps per CPU second in the same run (per wall "
            "second where the work is in other processes): the load of the shared machine moves the wall rates",
            f"- the yardstick ({max(args.steps, YARDSTICK_STEPS)} CartPole steps, best of {args.repeat}) runs at the "
            f"start ({cart_start:,.0f} steps per CPU s) and again at the end ({r_end[1]:,.0f}); the faster, "
            f"{cart_cpu:,.0f}, divides every row (the first row shows the start's)",
            "",
            "| setting | steps/s (wall) | steps/s (cpu) | x CartPole | note |",
            "|---|---:|---:|---:|---|",
        ]
        lines += [f"| {name} | {wall:,.0f} | {'n/a' if cpu is None else f'{cpu:,.0f}'} | "
                  f"{(cpu if cpu is not None else wall) / (cart_cpu if cpu is not None else cart):.3f} | {note} |"
                  for name, wall, cpu, note in rows]
        if prof_text:
            lines += ["", "cProfile of the single full-observation env (tottime):", "", "```", prof_text.strip(), "```"]
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text("\n".join(lines) + "\n")
        print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
