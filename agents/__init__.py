"""The PPO agent: candidate-scoring MaskablePPO policy (:mod:`agents.policy`), its training
configuration (:mod:`agents.config`, ``recipes/``), training (:mod:`agents.training`,
``train.py``), behaviour cloning (:mod:`agents.imitation`), rollouts (:mod:`agents.rollout`)
and the optimal-gap report (:mod:`agents.evaluate`, ``uavgbs evaluate``).

``import agents`` is cheap: :func:`load` imports torch / stable-baselines3 when first called.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

PRETRAINED = "pretrained"


def load(spec: str | Path = PRETRAINED, name: str | None = None) -> Any:
    """The agent (:class:`agents.rollout.Agent`) of a model file, a run folder (its
    ``best_model.zip``) or the shipped ``"pretrained"`` generalist, acting on the observation
    its file's metadata names; nothing in the file is unpickled (:func:`agents.modelio.load_agent`)."""
    from .modelio import load_agent  # deferred for the cost of torch, not for a cycle

    return load_agent(spec, name)
