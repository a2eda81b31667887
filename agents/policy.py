"""The candidate-scoring policy for MaskablePPO: a pointer-style network over the feasible nodes.

Why this architecture
---------------------
The action is a node index (``Discrete(n)``). A flat MLP has to learn one output per node
id: it cannot share what it learns about one station with another, and it does not
transfer to another instance. Here every *candidate* (a currently feasible node, at most
``max_candidates`` of them, given by the env's ``candidates`` / ``candidate_mask`` /
``candidate_features``) is embedded by the same MLP from its own features, mixed with a
global context (errors, progress, ...), optionally passed through self-attention across
candidates, and scored by a shared head. The scores are scattered into the ``n``
action logits (a large negative number everywhere else), so the env's ``Discrete(n)``
action and MaskablePPO's masks work unchanged, and one set of weights serves any
number of stations. The value head pools the same embeddings (masked mean and max) with
the context. Scoring a few dozen candidates instead of every node keeps training fast.

Observation keys read: ``candidates`` (K,) node indices, ``candidate_mask`` (K,),
``candidate_features`` (K, F), ``global`` (G,). Other keys are ignored.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.maskable.distributions import MaskableDistribution
from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

NEG = -1e9  # logit of a non-candidate action: below MaskableCategorical's -1e8 for masked actions
REQUIRED_KEYS = ("candidates", "candidate_mask", "candidate_features", "global")


class _DictPassThrough(BaseFeaturesExtractor):
    """Placeholder extractor: the candidate network reads the raw observation dict itself
    (SB3's preprocessing would one-hot a MultiDiscrete ``candidates`` entry)."""

    def __init__(self, observation_space: spaces.Dict):
        super().__init__(observation_space, features_dim=1)

    def forward(self, observations):  # pragma: no cover - never called
        return observations


def _mlp(sizes: list[int], act: type[nn.Module] = nn.ReLU, last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2 or last_act:
            layers.append(act())
    return nn.Sequential(*layers)


def _linear_pair(layer: nn.Linear, per_slot: th.Tensor, per_row: th.Tensor) -> th.Tensor:
    """``layer(cat([per_slot, per_row broadcast over the slots], -1))`` without building the
    concatenation: the weight's second half multiplies the (B, d) row input once per row,
    not once per slot (half the multiply-adds; the same parameters, so saved models load)."""
    d = per_slot.shape[-1]
    w = layer.weight
    return F.linear(per_slot, w[:, :d]) + F.linear(per_row, w[:, d:], layer.bias)[:, None, :]


class CandidateNet(nn.Module):
    """Candidate embeddings -> (candidate logits (B, K), value (B,)); see the module docstring."""

    def __init__(self, n_features: int, n_global: int, embed_dim: int = 64, attention_layers: int = 0,
                 heads: int = 4, set_context: bool = True):
        super().__init__()
        d = embed_dim
        self.embed = _mlp([n_features, d, d])
        self.context = _mlp([n_global, d, d])
        # cheap alternative to attention (DeepSets): each candidate also sees the pooled set
        self.mix = nn.Linear(2 * d, d) if set_context else None
        self.attention = nn.ModuleList(
            nn.TransformerEncoderLayer(d, heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True)
            for _ in range(attention_layers))
        self.score = _mlp([2 * d, d, 1], last_act=False)
        self.value = _mlp([3 * d, d, d, 1], last_act=False)

    def forward(self, feats: th.Tensor, glob: th.Tensor, mask: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        ctx = self.context(glob)  # (B, d)
        h = self.embed(feats) + ctx[:, None, :]  # (B, K, d)
        m = mask.unsqueeze(-1).to(h.dtype)
        count = m.sum(dim=1).clamp(min=1.0)
        if self.mix is not None:
            pooled = (h * m).sum(dim=1) / count
            h = th.relu(_linear_pair(self.mix, h, pooled))
        if len(self.attention):
            # a row with no valid candidate (a terminal observation) would make attention NaN
            safe = mask.clone()
            safe[:, 0] |= ~mask.any(dim=1)
            for layer in self.attention:
                h = layer(h, src_key_padding_mask=~safe)
        first = cast(nn.Linear, self.score[0])
        logits = self.score[1:](_linear_pair(first, h, ctx)).squeeze(-1)  # (B, K): Linear, ReLU, Linear
        mean = (h * m).sum(dim=1) / count
        if self.mix is not None and not len(self.attention):
            # h = relu(...) >= 0 here: zeroing the padding keeps every row's max (0 on an empty row)
            mx = (h * m).max(dim=1).values
        else:
            mx = th.where(mask.unsqueeze(-1), h, th.full_like(h, -1e4)).max(dim=1).values
            mx = th.where(mask.any(dim=1, keepdim=True), mx, th.zeros_like(mx))
        value = self.value(th.cat([mean, mx, ctx], dim=-1)).squeeze(-1)
        return logits, value


class CandidatePolicy(MaskableActorCriticPolicy):
    """MaskableActorCriticPolicy whose actor and critic are one :class:`CandidateNet`.

    ``net_kwargs``: ``embed_dim`` (64), ``attention_layers`` (0: self-attention costs about
    3x the training time on 2 cores), ``heads`` (4), ``set_context`` (True: a DeepSets
    layer lets each candidate see the pooled candidate set). PPO's ``ent_coef`` weighs the
    Shannon entropy of the candidate distribution.

    ``trim_padding`` (True): each batch is cut to its largest real candidate count before
    the network runs, so a batch whose rows have at most 7 real candidates costs 7 slots,
    not ``max_candidates`` (the outputs are identical: see :meth:`candidate_scores`).
    """

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Discrete, lr_schedule,
                 net_kwargs: dict[str, Any] | None = None, trim_padding: bool = True, **kwargs: Any):
        if not isinstance(observation_space, spaces.Dict) or any(k not in observation_space.spaces
                                                                 for k in REQUIRED_KEYS):
            raise ValueError(f"CandidatePolicy needs a Dict observation with keys {REQUIRED_KEYS}")
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError("CandidatePolicy needs a Discrete action space (node index)")
        self.net_kwargs = dict(net_kwargs or {})
        self.trim_padding = bool(trim_padding)
        kwargs.setdefault("features_extractor_class", _DictPassThrough)
        kwargs["ortho_init"] = False  # the candidate net keeps PyTorch's default init
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule) -> None:
        assert isinstance(self.observation_space, spaces.Dict)  # checked in __init__
        feat = self.observation_space.spaces["candidate_features"].shape
        glob = self.observation_space.spaces["global"].shape
        assert feat is not None and glob is not None  # Box spaces have a shape
        self.max_candidates, n_features = int(feat[0]), int(feat[1])
        self.net = CandidateNet(n_features, int(glob[0]), **self.net_kwargs)
        # SB3 types optimizer_class as type[Optimizer], whose base __init__ takes no lr; every real optimizer does
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1),  # type: ignore[call-arg]
                                              **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(net_kwargs=self.net_kwargs, trim_padding=self.trim_padding)
        return data

    # -- the network on an observation batch ------------------------------------------------
    def candidate_scores(self, obs: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """(candidate logits (B, K), value (B,), candidate indices (B, K) long, candidate mask (B, K))."""
        feats = obs["candidate_features"].float()
        glob = obs["global"].float()
        if feats.dim() == 2:  # unbatched
            feats, glob = feats.unsqueeze(0), glob.unsqueeze(0)
        mask = obs["candidate_mask"].reshape(feats.shape[:2]) > 0.5
        idx = obs["candidates"].reshape(feats.shape[:2]).long()
        if self.trim_padding:
            # The env lists the real candidates first: no row of the batch has a real candidate
            # beyond its largest count, so the columns past it are padding for every row and
            # dropping them changes no output (the network is per-candidate, pooled with masks).
            k = max(1, int(mask.sum(dim=1).max()))
            if k < feats.shape[1]:
                feats, mask, idx = feats[:, :k], mask[:, :k], idx[:, :k]
        logits, value = self.net(feats, glob, mask)
        return logits, value, idx, mask

    def _full_logits(self, obs: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        logits, value, idx, mask = self.candidate_scores(obs)
        assert isinstance(self.action_space, spaces.Discrete)  # checked in __init__
        n = int(self.action_space.n)
        full = th.full((logits.shape[0], n + 1), NEG, dtype=logits.dtype, device=logits.device)
        # padded slots go to a spare column n that is dropped
        full.scatter_(1, th.where(mask, idx, th.full_like(idx, n)), th.where(mask, logits, th.full_like(logits, NEG)))
        return full[:, :n], value

    def _dist(self, logits: th.Tensor, action_masks) -> MaskableDistribution:
        dist = self.action_dist.proba_distribution(action_logits=logits)
        if action_masks is not None:
            dist.apply_masking(action_masks)
        return dist

    def extract_features(self, obs, features_extractor=None):  # type: ignore[override]
        return obs

    def masked_scores(self, obs: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """:meth:`candidate_scores` with the padding slots' logits set to ``NEG`` (probability 0)."""
        logits, value, idx, mask = self.candidate_scores(obs)
        return th.where(mask, logits, th.full_like(logits, NEG)), value, idx, mask

    def _candidate_dist(self, obs) -> tuple[th.distributions.Categorical, th.Tensor, th.Tensor, th.Tensor]:
        """The policy restricted to the K candidate slots: the same distribution as the
        scattered n-dim one (every other action has probability 0), at a fraction of the cost."""
        logits, value, idx, mask = self.masked_scores(obs)
        return th.distributions.Categorical(logits=logits), value, idx, mask

    def forward(self, obs, deterministic: bool = False, action_masks: np.ndarray | None = None):
        # action_masks is implied: candidates are the env's feasible nodes (the K closest to B)
        dist, value, idx, _ = self._candidate_dist(obs)
        k = th.argmax(dist.logits, dim=1) if deterministic else dist.sample()
        actions = idx.gather(1, k[:, None]).squeeze(1)
        return actions.reshape((-1, *cast(tuple[int, ...], self.action_space.shape))), value.unsqueeze(-1), dist.log_prob(k)

    def evaluate_actions(self, obs, actions: th.Tensor, action_masks: th.Tensor | None = None):
        dist, value, idx, mask = self._candidate_dist(obs)
        k = slot_of(actions, idx, mask)
        return value.unsqueeze(-1), dist.log_prob(k), masked_entropy(dist, mask)

    def get_distribution(self, obs, action_masks: np.ndarray | None = None) -> MaskableDistribution:
        logits, _ = self._full_logits(obs)
        return self._dist(logits, action_masks)

    def predict_values(self, obs) -> th.Tensor:
        _, value, _, _ = self.candidate_scores(obs)
        return value.unsqueeze(-1)


def slot_of(actions: th.Tensor, idx: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Candidate slot of each action (node index); an action outside the candidates maps to
    slot 0 (never the case for the policy's own actions)."""
    hit = (idx == actions.long().reshape(-1, 1)) & mask
    return th.argmax(hit.to(th.int8), dim=1)


def masked_entropy(dist: th.distributions.Categorical, mask: th.Tensor) -> th.Tensor:
    p = dist.probs
    return -th.where(mask, p * dist.logits, th.zeros_like(p)).sum(dim=1)


def candidate_logits(policy: CandidatePolicy, obs: dict[str, np.ndarray]) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """For numpy observations (a batch, or one observation: then a batch of one), without
    gradients: the candidate logits (B, K) with the padding at ``NEG``, the candidates' node
    indices (B, K) and the real-candidate mask (B, K)."""
    with th.no_grad():
        logits, _, idx, mask = policy.masked_scores({k: th.as_tensor(np.asarray(obs[k])) for k in REQUIRED_KEYS})
    return logits, idx, mask


def ranked_candidates(policy: CandidatePolicy, obs: dict[str, np.ndarray]) -> list[int]:
    """The node indices of the real candidates of one (unbatched) observation, the policy's most
    likely first."""
    logits, idx, mask = candidate_logits(policy, {k: np.asarray(obs[k])[None] for k in REQUIRED_KEYS})
    return [int(idx[0, k]) for k in th.argsort(logits[0], descending=True).tolist() if bool(mask[0, k])]


def pick_candidate(policy: CandidatePolicy, obs: dict[str, np.ndarray], deterministic: bool = True,
                   rng: np.random.Generator | None = None) -> int:
    """The node index the policy chooses for one (unbatched) observation, reading only the
    candidate slots: works on an instance of any size, whatever ``n`` the policy was trained on."""
    logits, idx, mask = candidate_logits(policy, {k: np.asarray(obs[k])[None] for k in REQUIRED_KEYS})
    if not bool(mask.any()):
        raise ValueError("no feasible candidate in this observation")
    if deterministic:
        k = int(th.argmax(logits[0]))
    else:
        p = th.softmax(logits[0].double(), dim=0).numpy()
        k = int((rng or np.random.default_rng()).choice(len(p), p=p / p.sum()))
    return int(idx[0, k])
