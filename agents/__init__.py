"""The PPO agent: candidate-scoring MaskablePPO policy (:mod:`agents.policy`), training
(:mod:`agents.training`, ``train.py``), behaviour cloning (:mod:`agents.imitation`), rollouts
(:mod:`agents.rollout`) and the optimal-gap report (:mod:`agents.evaluate`, ``uavgbs evaluate``).

Submodules import torch / stable-baselines3 lazily from here, so ``import agents`` is cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

PRETRAINED = "pretrained"


def model_file(spec: str | Path) -> Path:
    """``"pretrained"``: the shipped model (SHA-256 checked); else the path (a .zip, or a
    ``train.py`` folder: its ``best_model.zip``)."""
    if str(spec) == PRETRAINED and not Path(spec).exists():
        from .pretrained import model_path

        return model_path()
    p = Path(spec)
    return p / "best_model.zip" if p.is_dir() else p


def load(spec: str | Path = PRETRAINED, name: str | None = None) -> Any:
    """The agent (:class:`agents.rollout.Agent`) of a model file, a run folder, or the shipped
    ``"pretrained"`` generalist (decoded in the candidate order its manifest names, where it
    names one); nothing in the file is unpickled."""
    from .rollout import Agent

    pretrained = str(spec) == PRETRAINED and not Path(spec).exists()
    agent = Agent.load(model_file(spec), name=name or ("pretrained" if str(spec) == PRETRAINED else "agent"))
    if pretrained:
        from .pretrained import manifest

        order = manifest().get("candidate_order")
        if order:
            agent.use_candidate_order(order)
    return agent
