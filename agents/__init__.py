"""The PPO agent: candidate-scoring MaskablePPO policy (:mod:`agents.policy`), its training
configuration (:mod:`agents.config`, ``recipes/``), training (:mod:`agents.training`,
``train.py``), behaviour cloning (:mod:`agents.imitation`), rollouts (:mod:`agents.rollout`)
and the optimal-gap report (:mod:`agents.evaluate`, ``uavgbs evaluate``).

``import agents`` is cheap: :func:`load` imports torch / stable-baselines3 when first called.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

PRETRAINED = "pretrained"
INFERENCE_THREADS_ENV = "UAVGBS_TORCH_THREADS"


def use_inference_threads() -> int:
    """Set torch's intra-op threads for inference (``$UAVGBS_TORCH_THREADS``, default 1) and
    return the number. The command line's agent runs call it: the policy's batches are small,
    and on 2 shared cores torch's default of 2 threads flew 1 024 episodes of the pretrained
    agent in 3.8 s against 0.53 s with one (load 3-4, generated:200; one episode: 0.4-0.8 s
    against 16 ms). Training keeps its own setting (``TrainConfig``)."""
    import torch

    raw = os.environ.get(INFERENCE_THREADS_ENV, "1")
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        from uavgbs_env.errors import UsageError

        raise UsageError(f"${INFERENCE_THREADS_ENV}={raw!r}: must be an integer >= 1")
    torch.set_num_threads(n)
    return n


def load(spec: str | Path = PRETRAINED, name: str | None = None) -> Any:
    """The agent (:class:`agents.rollout.Agent`) of a model file, a run folder (its
    ``best_model.zip``) or the shipped ``"pretrained"`` generalist, acting on the observation
    its file's metadata names; nothing in the file is unpickled (:func:`agents.modelio.load_agent`)."""
    from .modelio import load_agent  # deferred for the cost of torch, not for a cycle

    return load_agent(spec, name)
