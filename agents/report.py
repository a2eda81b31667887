"""``train.py``'s closing report: the run's best model, its final checkpoint and the shipped
generalist side by side (:func:`agents.evaluate.evaluate` on the training instances).

A run never ends on a model nobody looked at: the best periodic evaluation is the answer
(``best_model.zip``); the final checkpoint is evaluated beside it and, when its selection
key (:func:`agents.selection.score`) is below the best's, flagged ``regressed`` in its row
name, in ``report.md``'s *Models* table and in what ``train.py`` prints.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .config import TrainConfig
from .evaluate import evaluate
from .modelio import load_agent
from .pretrained import MANIFEST
from .selection import score
from .training import training_instances

BEST, FINAL, PRETRAINED = "agent (best)", "agent (final)", "pretrained"


def final_verdict(summary: dict[str, Any]) -> dict[str, Any]:
    """Whether the final checkpoint is the best model, and if not whether it regressed."""
    cfg = TrainConfig.from_dict(summary["config"])
    best, last = summary.get("best_eval") or {}, summary.get("last_eval") or {}
    distribution = cfg.distribution and cfg.eval_failure_instances > 0 and cfg.eval_failure_episodes > 0
    same = not last or last.get("timesteps") == best.get("timesteps")
    regressed = (not same) and score(last, cfg.failures, distribution) < score(best, cfg.failures, distribution)
    return {"best_timesteps": best.get("timesteps"), "final_timesteps": last.get("timesteps"),
            "final_is_best": same, "final_regressed": bool(regressed)}


def final_report(out: Path, summary: dict[str, Any], command: str) -> dict[str, Any]:
    """Evaluate the run in ``out`` (see the module docstring) into ``out/report``."""
    cfg = TrainConfig.from_dict(summary["config"])
    _, _, evals = training_instances(cfg)
    verdict = final_verdict(summary)
    compared = [load_agent(out / "best_model.zip", name=BEST)]
    models = {BEST: f"best_model.zip: the best periodic evaluation, at {verdict['best_timesteps']} steps "
                    f"(the run's answer)"}
    if not verdict["final_is_best"] and (out / "checkpoint.zip").exists():
        name = FINAL + (" regressed" if verdict["final_regressed"] else "")
        compared.append(load_agent(out / "checkpoint.zip", name=name))
        models[name] = (f"checkpoint.zip: the final checkpoint, at {verdict['final_timesteps']} steps"
                        + ("; it scores below the best model at its last evaluation" if verdict["final_regressed"]
                           else ""))
    if MANIFEST.exists():  # the shipped generalist beside the run's own agent
        compared.append(load_agent("pretrained", name=PRETRAINED))
        models[PRETRAINED] = "agents/pretrained/generalist.zip: the shipped generalist (docs/pretrained.md)"
    k = cfg.report_episodes if cfg.failures or cfg.report_episodes == 0 else min(cfg.report_episodes, 200)
    rep = evaluate(compared, evals[:4] if cfg.generator or cfg.distribution else evals, out / "report", episodes=k,
                   seed=0, train_dir=out, figures=2, failures=k > 0, command=command, log=lambda *_: None,
                   models=models)
    rep["verdict"] = verdict
    return rep


def print_report(rep: dict[str, Any], out: Path, log=print) -> None:
    v = rep["verdict"]
    log(f"best model: best_model.zip, at {v['best_timesteps']} steps"
        + ("" if v["final_is_best"] else
           f"; final checkpoint at {v['final_timesteps']} steps"
           + (" REGRESSED (it scores below the best model; the best model is the answer)"
              if v["final_regressed"] else "")))
    for r in rep["instances"]:
        o = r["optimum"]
        if o.get("count") is None:
            log(f"  {r['instance']}: no route exists ({o.get('status', 'infeasible')}); gaps are undefined")
            continue
        log(f"  {r['instance']}: optimum {o['count']} stations {o['length']:,.1f} m")
        for x in r["rows"]:
            if x["kind"] == "exact plan" or x["name"] == "random":
                continue
            fs = x.get("failures")
            exact = x.get("success_probability")
            fl = (f"; under failures {fs['success_rate']:.3f} [{fs['ci_low']:.3f}, {fs['ci_high']:.3f}] of "
                  f"{fs['episodes']} episodes reach B" + (f" (exact {exact:.4f})" if exact is not None else "")
                  if fs and fs.get("episodes") else "")
            if x["feasible"]:
                lg = f", length gap {x['length_gap']:.2f}%" if x["length_gap"] == x["length_gap"] else ""
                log(f"    {x['name']:<20} {x['count']} stations {x['length']:,.1f} m, count gap "
                    f"{x['count_gap']:+.0f}{lg}{fl}")
            else:
                log(f"    {x['name']:<20} does not reach B (failures off){fl}")
    log(f"report: {out / 'report' / 'report.md'}")
