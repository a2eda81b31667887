"""Train the MaskablePPO candidate-scoring agent from a recipe and report its gap to the exact optimum.

    python train.py                                        # the main job: recipes/main.yaml (about 3 minutes)
    python train.py --config recipes/generalist.yaml       # the shipped generalist (agents/pretrained/)
    python train.py --config recipes/single.yaml --instance ../shared/data/contest2019_dataset2.csv --preset ds2
    python train.py --config recipes/single.yaml --set n_epochs=8 --set ent_coef=0.02
    python train.py --out runs/agent --resume --timesteps 400000

A recipe (YAML) sets :class:`agents.config.TrainConfig` fields; ``--set key=value`` and the
flags below override it (every key is documented in docs/training.md). Writes to ``--out``:
``best_model.zip`` (the best periodic evaluation), ``checkpoint.zip`` (the latest), ``eval.csv``,
logs under ``logs/``, ``state.json``, and at the end ``report/report.md`` (``uavgbs evaluate``
on the training instance), whose rows name each model: the best one, the final checkpoint
(flagged when it scores below the best) and the shipped generalist.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import typing
from dataclasses import fields
from pathlib import Path

from agents.config import TrainConfig, coerce, field_default, load_recipe, parse_set
from uavgbs.cli import Parser
from uavgbs_env.errors import UAVGBSError

RECIPES = Path(__file__).resolve().parent / "recipes"
DEFAULT_RECIPE = "recipes/main.yaml"


def _value(name: str):
    """argparse type of config field ``name``: the text read as YAML, then coerced."""
    def parse(text: str):
        import yaml

        if name == "threads" and text == "auto":
            return 0
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            value = text
        try:
            return coerce(name, text if isinstance(value, (dict, list)) else value, f"--{name.replace('_', '-')}")
        except UAVGBSError as exc:
            raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None
    parse.__name__ = name
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description=__doc__.split("\n\n")[0], argument_default=argparse.SUPPRESS)  # one-line errors
    p.add_argument("--config", metavar="RECIPE.yaml",
                   help=f"the recipe: TrainConfig fields in YAML (default {DEFAULT_RECIPE}, the main job)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="override any TrainConfig field (repeatable): --set n_epochs=8 --set to_go_features=false")
    hints = typing.get_type_hints(TrainConfig)
    for f in fields(TrainConfig):
        flag, helptext = f.metadata.get("flag"), f.metadata.get("help", "")
        if not flag:
            continue
        if hints[f.name] is bool:
            p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, help=helptext)
        else:
            choices = f.metadata.get("choices")
            p.add_argument(flag, dest=f.name, type=_value(f.name), metavar=f.name.upper(),
                           help=helptext + (f" ({', '.join(map(str, choices))})" if choices else "")
                           + f" [TrainConfig default: {field_default(f.name)}]")
    return p


def parse_args(argv=None) -> tuple[TrainConfig, set[str], str]:
    """(the config, the fields the user set now: flags and --set, the recipe's path)."""
    p = build_parser()
    a = vars(p.parse_args(argv))
    recipe = a.pop("config", DEFAULT_RECIPE)
    overrides = a.pop("overrides", [])
    path = Path(recipe)
    if not path.exists() and not path.is_absolute() and (RECIPES.parent / path).exists():
        path = RECIPES.parent / path  # recipes/NAME.yaml from any working directory
    try:
        values = load_recipe(path)
        given: dict = {}
        for text in overrides:
            key, value = parse_set(text)
            given[key] = value
        given.update(a)  # the flags
        cfg = TrainConfig.from_dict({**values, **given}).validate()
    except UAVGBSError as exc:
        p.error(str(exc))
    return cfg, set(given), str(recipe)


def main(argv=None) -> int:
    cfg, given, recipe = parse_args(argv)
    try:
        return run(cfg, given, recipe)
    except (UAVGBSError, FileNotFoundError) as exc:
        print(f"train.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"train.py: interrupted; the last checkpoint is in {cfg.out} (resume with --resume)", file=sys.stderr)
        return 130


def run(cfg: TrainConfig, given: set[str], recipe: str) -> int:
    from agents.report import final_report, print_report
    from agents.training import train
    from uavgbs_env.paths import check_output_dir

    out = Path(cfg.out)
    check_output_dir(out, "--out")
    if cfg.resume:
        print(f"resuming the run in {out} up to {cfg.timesteps} steps")
    else:
        what = (f"the training distribution (uavgbs_env.distribution{', p_j ' + cfg.reliability if cfg.reliability else ''})"
                if cfg.distribution else
                f"generated instances ({cfg.generator_stations} stations, fresh each episode)" if cfg.generator
                else (cfg.instance or "the env's generated default"))
        fails = (f"on in {100 * cfg.failure_share:g} % of the instances" if cfg.distribution
                 else "on" if cfg.failures else "off")
        init = f", starting from {cfg.init}'s weights" if cfg.init != "none" else ""
        print(f"{recipe}: training on {what}{init}, failures {fails}, {cfg.timesteps} steps, {cfg.n_envs} envs "
              f"-> {out}")
    summary = train(cfg, given=given if cfg.resume else None)
    print(f"done: {summary['timesteps']} steps in {summary['wall_seconds']:.0f} s")
    if cfg.report_episodes < 0:
        return 0
    command = "python train.py " + " ".join(shlex.quote(x) for x in sys.argv[1:])
    rep = final_report(out, summary, command)
    print_report(rep, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
