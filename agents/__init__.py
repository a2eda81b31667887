"""The PPO agent: candidate-scoring MaskablePPO policy (:mod:`agents.policy`), training
(:mod:`agents.training`, ``train.py``), behaviour cloning (:mod:`agents.imitation`), rollouts
(:mod:`agents.rollout`) and the optimal-gap report (:mod:`agents.evaluate`, ``uavgbs evaluate``).

Submodules import torch / stable-baselines3 lazily from here, so ``import agents`` is cheap.
"""
