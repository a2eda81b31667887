"""Train the MaskablePPO candidate-scoring agent and report its gap to the exact optimum.

    python train.py                                   # the main job (about a minute): failures on, see README
    python train.py --distribution --time-limit 1500  # the generalist (agents/pretrained/)
    python train.py --instance ../shared/data/contest2019_dataset1.csv --preset ds1 --timesteps 600000
    python train.py --generator --timesteps 1000000   # a fresh generated instance every episode
    python train.py --out runs/ds1 --resume --timesteps 900000

Writes to ``--out``: ``best_model.zip``, ``checkpoint.zip`` (atomic), ``eval.csv`` (the
periodic gap evaluation), TensorBoard + CSV logs under ``logs/``, ``state.json``, and at the
end ``report/report.md`` (``uavgbs evaluate`` on the training instance). See docs/agents.md.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

from agents.imitation import FAILURE_TEACHERS, TEACHERS
from agents.policy import REGULARIZERS
from agents.training import TrainConfig
from uavgbs.cli import Parser
from uavgbs_env.params import PRESETS


def parse_args(argv=None) -> tuple[TrainConfig, argparse.Namespace]:
    d = TrainConfig()
    p = Parser(description=__doc__.split("\n\n")[0],  # one-line errors with a pointer to --help
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--instance", default=None, metavar="FILE|generated[:N[:SEED]]",
                   help="training instance (default: the env's generated default, 200 stations, seed 0)")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="parameters (required for .csv/.xlsx)")
    p.add_argument("--generator", action="store_true", help="train on a fresh generated instance every episode")
    p.add_argument("--stations", type=int, default=d.generator_stations, help="--generator: stations per instance")
    p.add_argument("--distribution", action="store_true",
                   help="the generalist: train on instances drawn from uavgbs_env.distribution (layouts, 100-800 "
                        "stations, mission parameters around and between ds1 and ds2, failures on and off)")
    p.add_argument("--eval-instances", type=int, default=d.eval_instances,
                   help="--generator / --distribution: held-out instances of the periodic evaluation")
    p.add_argument("--eval-failure-instances", type=int, default=d.eval_failure_instances,
                   help="--distribution: held-out instances also flown with failures at each evaluation; the best "
                        "model then maximises optimal-count rate + failure success rate (0: success first)")
    p.add_argument("--eval-failure-episodes", type=int, default=d.eval_failure_episodes,
                   help="--distribution: failure episodes per such instance")
    p.add_argument("--failure-share", type=float, default=d.failure_share,
                   help="--distribution: share of training instances flown with failures")
    p.add_argument("--failures", action=argparse.BooleanOptionalAction, default=None,
                   help="sample correction failures during training (default: on for the no-argument main job, "
                        "off when --instance / --generator / --distribution is given)")
    p.add_argument("--init", default=None, metavar="none|pretrained|PATH",
                   help="start from a model's network weights (default: pretrained for the no-argument main job "
                        "when the package ships one, else none)")
    p.add_argument("--timesteps", type=int, default=d.timesteps, help="total environment steps")
    p.add_argument("--n-envs", type=int, default=d.n_envs, help="parallel environments")
    p.add_argument("--vec", choices=("native", "dummy", "subproc"), default=d.vec,
                   help="vector env: native (UAVGBSVectorEnv, all envs stepped at once in numpy), dummy "
                        "(SB3 DummyVecEnv over scalar envs) or subproc (SubprocVecEnv, one process per env)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=d.device,
                   help="torch device of the policy (auto: CUDA when torch sees one)")
    p.add_argument("--max-candidates", type=int, default=d.max_candidates,
                   help="candidate slots K the policy scores (the K feasible nodes closest to B)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--out", default=d.out, help="output folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoint.zip")
    p.add_argument("--policy", choices=("candidate", "mlp"), default=d.policy,
                   help="candidate: pointer-style candidate scoring; mlp: SB3's MultiInputPolicy (comparison)")
    p.add_argument("--bc", choices=("none", *TEACHERS), default=d.bc,
                   help="behaviour-clone a teacher before PPO (optimum: the exact optimum from each state)")
    p.add_argument("--bc-episodes", type=int, default=d.bc_episodes)
    p.add_argument("--bc-lr", type=float, default=d.bc_learning_rate, metavar="LR",
                   help="PPO's learning rate after --bc (gentler than --lr, so it refines the clone)")
    p.add_argument("--bc-epochs", type=int, default=d.bc_epochs, help="--bc: passes over the cloning data")
    p.add_argument("--bc-validation", type=float, default=d.bc_validation, metavar="SHARE",
                   help="--bc: share of cloning episodes held out to report the clone's accuracy on unseen states")
    p.add_argument("--bc-replay", type=int, default=d.bc_replay, metavar="M",
                   help="--bc: M minibatches of the cloning loss after every PPO update, keeping PPO near the "
                        "teacher (DAPG-style; 0: off)")
    p.add_argument("--bc-workers", type=int, default=d.bc_workers, metavar="N",
                   help="processes labelling the cloning data, and torch threads of the fit (default 1)")
    p.add_argument("--bc-failures", choices=FAILURE_TEACHERS, default=d.bc_failures,
                   help="teacher of the episodes flown with failures: none (the --bc teacher, failures off "
                        "with --distribution), robust_length (the failure-aware heuristic) or adaptive (the exact "
                        "closed-loop optimum of each training instance)")
    p.add_argument("--bc-adaptive-time", type=float, default=d.bc_adaptive_time, metavar="S",
                   help="--bc-failures adaptive: seconds per training instance for the adaptive optimum")
    p.add_argument("--dagger-rounds", type=int, default=d.dagger_rounds, metavar="R",
                   help="--bc: R DAgger rounds after cloning: the clone flies --dagger-episodes fresh episodes, the "
                        "teacher labels every state it visits, the policy is refitted on all states (0: off)")
    p.add_argument("--dagger-episodes", type=int, default=d.dagger_episodes, metavar="N",
                   help="--dagger-rounds: episodes the learner flies per round")
    p.add_argument("--dagger-epochs", type=int, default=d.dagger_epochs, metavar="E",
                   help="--dagger-rounds: passes over the aggregated states per round")
    p.add_argument("--eval-freq", type=int, default=d.eval_freq, help="steps between gap evaluations")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes,
                   help="failure episodes per periodic evaluation (with --failures)")
    p.add_argument("--lr", type=float, default=d.learning_rate, help="learning rate")
    p.add_argument("--lr-schedule", choices=("constant", "linear"), default=d.lr_schedule,
                   help="linear: decay to 0 over --timesteps (set --timesteps to the budget)")
    p.add_argument("--n-steps", type=int, default=d.n_steps, help="rollout steps per env")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--n-epochs", type=int, default=d.n_epochs)
    p.add_argument("--gamma", type=float, default=d.gamma)
    p.add_argument("--gae-lambda", type=float, default=d.gae_lambda)
    p.add_argument("--ent-coef", type=float, default=d.ent_coef, help="entropy coefficient (at the start)")
    p.add_argument("--ent-coef-end", type=float, default=d.ent_coef_end, metavar="C",
                   help="entropy schedule: linear from --ent-coef to C over the run (--timesteps or --time-limit)")
    p.add_argument("--length-weight", type=float, default=d.length_weight, metavar="W",
                   help="training reward: W / |AB| per metre flown (a station costs 1; default 1)")
    p.add_argument("--explore-starts", type=float, default=d.explore_starts, metavar="Q",
                   help="exploring starts: start this share of episodes one random leg off a recent successful "
                        "route (0: off; one instance, native vector env)")
    p.add_argument("--to-go-features", action=argparse.BooleanOptionalAction, default=None,
                   help="the observation's stations-to-go columns (default: on, except for a single --instance "
                        "trained from scratch, where they cost length: see docs/agents.md)")
    p.add_argument("--candidate-order", choices=("relaxed", "b"), default=None,
                   help="which K feasible nodes the observation keeps, in which order: relaxed (the "
                        "stations-to-go bound, then the relaxed length: the default with --to-go-features) or b "
                        "(closest to B: the default without them); see docs/env.md")
    p.add_argument("--embed-dim", type=int, default=d.embed_dim)
    p.add_argument("--attention-layers", type=int, default=d.attention_layers)
    p.add_argument("--logit-clip", type=float, default=d.logit_clip, metavar="C",
                   help="bound the candidate logits by C tanh(x / C) (0: off): sampling keeps every candidate "
                        "at probability >= exp(-2C) / K")
    p.add_argument("--regularizer", choices=REGULARIZERS, default=d.regularizer,
                   help="what --ent-coef weighs: the entropy, or log-barrier = -KL(uniform || policy) over the "
                        "candidates, whose pull on an unlikely candidate does not vanish (candidate policy only)")
    p.add_argument("--max-steps", type=int, default=d.max_steps, help="episode cap while training")
    p.add_argument("--threads", type=_threads, default=d.threads, metavar="N|auto",
                   help="torch threads (default auto: the idle cores, by the load average)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop training after S seconds of wall time, cloning included; PPO stops early enough for "
                        "the final evaluation (as long as the last one took) to fit")
    p.add_argument("--report-episodes", type=int, default=200,
                   help="failure episodes of the final report (0: skip failures; -1: no report)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    # which options were typed (on --resume they are applied or refused, never dropped silently)
    for action in p._actions:
        action.default = argparse.SUPPRESS
    dest_to_field = {"stations": "generator_stations", "lr": "learning_rate", "bc_lr": "bc_learning_rate",
                     "no_progress": "progress"}
    a.given = {dest_to_field.get(k, k) for k in vars(p.parse_args(argv))}
    for name in ("timesteps", "n_envs", "eval_freq", "n_steps", "batch_size", "n_epochs", "bc_episodes", "stations",
                 "max_candidates", "eval_instances", "bc_workers", "bc_epochs", "dagger_episodes", "dagger_epochs"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    for name in ("lr", "bc_lr"):
        if not getattr(a, name) > 0:  # also refuses nan
            p.error(f"--{name.replace('_', '-')} must be > 0")
    if a.bc_replay < 0:
        p.error("--bc-replay must be >= 0")
    if a.bc_replay and a.bc == "none":
        p.error("--bc-replay needs --bc (the cloning states it replays)")
    if not 0 <= a.bc_validation < 1:  # also refuses nan
        p.error("--bc-validation must be in [0, 1)")
    for name in ("eval_failure_instances", "eval_failure_episodes"):
        if getattr(a, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0")
    if not a.bc_adaptive_time > 0:  # also refuses nan
        p.error("--bc-adaptive-time must be > 0")
    if a.dagger_rounds < 0:
        p.error("--dagger-rounds must be >= 0")
    if a.dagger_rounds and a.bc == "none":
        p.error("--dagger-rounds needs --bc (the teacher that labels the learner's states)")
    if a.dagger_rounds and a.bc_failures == "adaptive":
        p.error("--dagger-rounds needs a failure teacher defined on every state: --bc-failures robust_length or none")
    if a.bc_failures != "none" and a.bc == "none":
        p.error("--bc-failures needs --bc (the teacher of the episodes without failures)")
    if not 0.0 <= a.explore_starts < 1.0:
        p.error("--explore-starts must be in [0, 1)")
    if a.explore_starts and (a.distribution or a.generator or a.vec != "native"):
        p.error("--explore-starts needs --vec native on one instance (its starts are routes of that instance): "
                "drop --distribution / --generator")
    if a.logit_clip < 0 or not math.isfinite(a.logit_clip):
        p.error("--logit-clip must be a finite number >= 0 (0: off)")
    if a.regularizer != "entropy" and a.policy != "candidate":
        p.error("--regularizer log-barrier needs --policy candidate")
    if a.generator and a.instance:
        p.error("--generator trains on fresh generated instances: drop --instance")
    main_job = a.instance is None and not a.generator and not a.distribution and not a.resume
    if a.failures is None:
        a.failures = main_job or d.failures
    if a.init is None:
        a.init = "pretrained" if main_job and _pretrained_available() else "none"
    if a.to_go_features is None:
        a.to_go_features = not (a.instance is not None and a.init == "none" and not a.resume)
    if a.init != "none" and not a.resume:
        _inherit_architecture(a, p)
    if a.bc_failures != "none" and not (a.distribution or a.failures):
        p.error(f"--bc-failures {a.bc_failures} needs failure episodes: --distribution or --failures")
    cfg = TrainConfig(instance=a.instance, init=a.init, preset=a.preset, generator=a.generator, generator_stations=a.stations,
                      failures=a.failures, timesteps=a.timesteps, n_envs=a.n_envs, vec=a.vec, seed=a.seed, out=a.out,
                      resume=a.resume, policy=a.policy, bc=a.bc, bc_episodes=a.bc_episodes, bc_workers=a.bc_workers,
                      bc_epochs=a.bc_epochs, bc_validation=a.bc_validation, bc_replay=a.bc_replay,
                      bc_failures=a.bc_failures, bc_adaptive_time=a.bc_adaptive_time,
                      dagger_rounds=a.dagger_rounds, dagger_episodes=a.dagger_episodes, dagger_epochs=a.dagger_epochs,
                      bc_learning_rate=a.bc_lr, eval_freq=a.eval_freq,
                      eval_episodes=a.eval_episodes, learning_rate=a.lr, lr_schedule=a.lr_schedule, n_steps=a.n_steps,
                      batch_size=a.batch_size, n_epochs=a.n_epochs, gamma=a.gamma, gae_lambda=a.gae_lambda,
                      ent_coef=a.ent_coef, ent_coef_end=a.ent_coef_end, length_weight=a.length_weight, explore_starts=a.explore_starts, to_go_features=a.to_go_features, candidate_order=a.candidate_order, embed_dim=a.embed_dim, attention_layers=a.attention_layers, logit_clip=a.logit_clip,
                      regularizer=a.regularizer,
                      max_steps=a.max_steps, threads=a.threads, progress=not a.no_progress,
                      device=a.device, max_candidates=a.max_candidates, distribution=a.distribution,
                      failure_share=a.failure_share, eval_instances=a.eval_instances,
                      eval_failure_instances=a.eval_failure_instances, eval_failure_episodes=a.eval_failure_episodes,
                      time_limit=a.time_limit)
    return cfg, a


def _failure_text(cfg) -> str:
    if cfg.distribution:
        return f"on in {100 * cfg.failure_share:g} % of the instances"
    return "on" if cfg.failures else "off"


def _threads(text: str) -> int:
    """``--threads``: ``auto`` (0) or a count >= 1."""
    from uavgbs.benchmark_cli import _positive

    return 0 if text == "auto" else _positive(text)


ARCHITECTURE = ("embed_dim", "attention_layers", "logit_clip")  # what --init's weights fix (unless typed)


def _inherit_architecture(a, p) -> None:
    """--init: the network's shape and logit clipping come from the model it starts from,
    except where the option was typed (then ``init_from`` checks that the weights fit)."""
    from agents import model_file
    from agents.modelio import ModelFile

    try:
        src = ModelFile(model_file(a.init))  # the resolver agents.load uses: pretrained, a .zip or a run folder
    except Exception as exc:  # one line naming the file, no traceback
        p.error(f"--init {a.init}: {exc}")
    conf = src.meta.get("config") or {}
    for name in ARCHITECTURE:
        if name not in a.given and name in conf:
            setattr(a, name, type(getattr(a, name))(conf[name]))


def _pretrained_available() -> bool:
    from agents.pretrained import MANIFEST

    return MANIFEST.exists()


def main(argv=None) -> int:
    from uavgbs_env.errors import UAVGBSError

    cfg, a = parse_args(argv)
    try:
        return run(cfg, a)
    except (UAVGBSError, FileNotFoundError) as exc:
        print(f"train.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"train.py: interrupted; the last checkpoint is in {cfg.out} (resume with --resume)", file=sys.stderr)
        return 130


def run(cfg: TrainConfig, a: argparse.Namespace) -> int:
    from agents.training import train, training_instances

    out = Path(cfg.out)
    from uavgbs_env.paths import check_output_dir

    check_output_dir(out, "--out")
    if cfg.resume:
        print(f"resuming the run in {out} up to {cfg.timesteps} steps")
    else:
        what = ("the training distribution (uavgbs_env.distribution)" if cfg.distribution else
                f"generated instances ({cfg.generator_stations} stations, fresh each episode)" if cfg.generator
                else (cfg.instance or "the main job's generated instance (200 stations, half of them problem "
                                       "stations: failures matter)"))
        init = f", starting from {cfg.init}'s weights" if cfg.init != "none" else ""
        print(f"training {cfg.policy} policy on {what}{init}"
              f", failures {_failure_text(cfg)}, {cfg.timesteps} steps, {cfg.n_envs} envs -> {out}")
    summary = train(cfg, given=a.given)
    best = summary.get("best_eval") or {}
    print(f"done: {summary['timesteps']} steps in {summary['wall_seconds']:.0f} s")
    if a.report_episodes < 0:
        return 0
    from agents.evaluate import evaluate
    from agents.rollout import Agent

    _, _, evals = training_instances(TrainConfig.from_dict(summary["config"]))
    agent = Agent.load(out / "best_model.zip", name="agent")
    compared = [agent]
    if _pretrained_available():  # the shipped generalist beside the run's own agent
        import agents

        compared.append(agents.load("pretrained", name="pretrained"))
    k = a.report_episodes if cfg.failures or a.report_episodes == 0 else min(a.report_episodes, 200)
    rep = evaluate(compared, evals[:4] if cfg.generator or cfg.distribution else evals, out / "report", episodes=k, seed=0,
                   train_dir=out, figures=2, failures=k > 0,
                   command="python train.py " + " ".join(shlex.quote(x) for x in sys.argv[1:]), log=lambda *_: None)
    print(f"best model (at {best.get('timesteps')} steps):")
    for r in rep["instances"]:
        o = r["optimum"]
        if o.get("count") is None:
            print(f"  {r['instance']}: no route exists ({o.get('status', 'infeasible')}); gaps are undefined")
            continue
        print(f"  {r['instance']}: optimum {o['count']} stations {o['length']:,.1f} m")
        for x in r["rows"]:
            if x["kind"] == "exact plan" or x["name"] == "random":
                continue
            fs = x.get("failures")
            fl = (f"; under failures {100 * fs['success_rate']:.0f}% of {fs['episodes']} episodes reach B"
                  if fs and fs.get("episodes") else "")
            if x["feasible"]:
                lg = f", length gap {x['length_gap']:.2f}%" if x["length_gap"] == x["length_gap"] else ""
                print(f"    {x['name']:<13} {x['count']} stations {x['length']:,.1f} m, count gap "
                      f"{x['count_gap']:+.0f}{lg}{fl}")
            else:
                print(f"    {x['name']:<13} does not reach B (failures off){fl}")
    print(f"report: {out / 'report' / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
