"""The adaptive policy: a decision tree over revealed correction outcomes, and its JSON."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from uavgbs_env.errors import UAVGBSError


class PolicyError(UAVGBSError, ValueError):
    """A policy does not fit the instance, or the route flown has left the policy."""


class PolicyNode:
    """One revealed history: fly ``segment`` (node ids; it ends at B or at a problem station),
    then, at a problem station, continue with ``success`` or ``failure``. An empty segment
    means *abort*: B cannot be reached any more (within the budget), the mission has failed.
    ``probability`` and ``expected_length`` are this subtree's values from here on
    (computed by re-simulating it, see :func:`evaluate_policy`)."""

    __slots__ = ("segment", "success", "failure", "probability", "expected_length")

    def __init__(self, segment: list[int], success: PolicyNode | None = None,
                 failure: PolicyNode | None = None, probability: float = 0.0,
                 expected_length: float = 0.0) -> None:
        self.segment = list(segment)
        self.success, self.failure = success, failure
        self.probability, self.expected_length = probability, expected_length

    @property
    def is_abort(self) -> bool:
        return not self.segment

    @property
    def reveals(self) -> bool:
        return self.success is not None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"segment": self.segment, "probability": self.probability,
                             "expected_length": self.expected_length}
        if self.reveals:
            assert self.success is not None and self.failure is not None  # reveals: both are set
            d["success"] = self.success.to_dict()
            d["failure"] = self.failure.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Any, where: str = "tree") -> PolicyNode:
        if not isinstance(d, dict) or not isinstance(d.get("segment"), list):
            raise PolicyError(f"{where}: expected an object with a 'segment' list")
        try:
            seg = [int(x) for x in d["segment"]]
        except (TypeError, ValueError):
            raise PolicyError(f"{where}.segment: node ids must be integers") from None
        has_s, has_f = "success" in d, "failure" in d
        if has_s != has_f:
            raise PolicyError(f"{where}: a reveal needs both 'success' and 'failure'")
        node = cls(seg, probability=float(d.get("probability", 0.0)),
                   expected_length=float(d.get("expected_length", 0.0)))
        if has_s:
            node.success = cls.from_dict(d["success"], where + ".success")
            node.failure = cls.from_dict(d["failure"], where + ".failure")
        return node


class AdaptivePolicy:
    """An optimal closed-loop policy: a decision tree over correction outcomes.

    ``act(info)`` gives the next node *index* (the env's action) from the env's ``info``
    (``route``: node ids flown, A first; ``failed``: ids of the failed corrections), or
    ``None`` when the policy aborts (B is out of reach: the mission has failed).
    ``str(policy)`` / :meth:`render` print the tree; :meth:`save` / :meth:`load` use JSON.
    """

    FORMAT = "uavgbs-adaptive-policy"

    def __init__(self, root: PolicyNode, node_ids: list[int], start_id: int, dest_id: int, budget: int,
                 instance: str = "", p: float = 0.8, p_station: dict[int, float] | None = None) -> None:
        self.root = root
        self.node_ids = [int(x) for x in node_ids]
        self._index = {x: k for k, x in enumerate(self.node_ids)}
        self.start_id, self.dest_id = int(start_id), int(dest_id)
        self.budget, self.instance, self.p = int(budget), instance, float(p)
        # node id -> its own success probability where it differs from ``p`` (per-station p_j)
        self.p_station = {int(k): float(v) for k, v in (p_station or {}).items()}

    def p_of(self, node_id: int) -> float:
        """The success probability of the correction at ``node_id`` (its own, else ``p``)."""
        return self.p_station.get(int(node_id), self.p)

    # -- values ------------------------------------------------------------------------------
    @property
    def success_probability(self) -> float:
        return self.root.probability

    @property
    def expected_length(self) -> float:
        return self.root.expected_length

    def leaves(self) -> list[tuple[list[int], list[int], PolicyNode, float]]:
        """Every branch: (route ids flown, failed ids, leaf node, probability of the branch)."""
        out = []

        def walk(node: PolicyNode, route: list[int], failed: list[int], prob: float) -> None:
            route = route + node.segment
            if node.reveals:
                q = node.segment[-1]
                assert node.success is not None and node.failure is not None  # reveals: both are set
                pq = self.p_of(q)
                walk(node.success, route, failed, prob * pq)
                walk(node.failure, route, failed + [q], prob * (1 - pq))
            else:
                out.append((route, failed, node, prob))

        walk(self.root, [self.start_id], [], 1.0)
        return out

    @property
    def branches(self) -> int:
        return len(self.leaves())

    # -- acting --------------------------------------------------------------------------------
    def next_id(self, route: list[int], failed: Iterable[int] = ()) -> int | None:
        """The next node id after flying ``route`` (ids, A first) with ``failed`` corrections."""
        route = [int(x) for x in route]
        failed_ids = {int(x) for x in failed}
        if not route or route[0] != self.start_id:
            raise PolicyError(f"route must start at A (id {self.start_id}), got {route[:1]}")
        node, pos = self.root, 1
        while True:
            if node.is_abort:
                return None
            for t, m in enumerate(node.segment):
                if pos + t >= len(route):
                    return m
                if route[pos + t] != m:
                    raise PolicyError(f"the route {route} left the policy at position {pos + t} "
                                      f"(policy: {m}, flown: {route[pos + t]})")
            pos += len(node.segment)
            q = node.segment[-1]
            if not node.reveals:
                raise PolicyError(f"the route {route} has already reached B (id {q})")
            nxt = node.failure if q in failed_ids else node.success
            assert nxt is not None  # reveals: both are set
            node = nxt

    def act(self, info: dict[str, Any]) -> int | None:
        """The env action (node index) for the env's ``info``; ``None``: abort (mission lost)."""
        try:
            route, failed = info["route"], info.get("failed", ())
        except (KeyError, TypeError):
            raise PolicyError("act(info) needs the env's info dict with 'route' and 'failed'") from None
        nxt = self.next_id(list(route), failed)
        return None if nxt is None else self._index[nxt]

    # -- text ------------------------------------------------------------------------------------
    def render(self, max_depth: int | None = None) -> str:
        """The tree as text: each line is one revealed history (route so far, outcome) and the
        stations flown next, with the probability and expected length from there on."""
        lines = [f"adaptive policy on {self.instance or 'instance'} (at most {self.budget} stations per branch): "
                 f"P(success) = {self.success_probability:.6g}, E[length] = {self.expected_length:.2f} m, "
                 f"{self.branches} branches"]

        def fly(node: PolicyNode) -> str:
            if node.is_abort:
                return "abort (B out of reach)"
            names = [("B" if m == self.dest_id else str(m)) + ("?" if (node.reveals and k == len(node.segment) - 1)
                                                                 else "") for k, m in enumerate(node.segment)]
            tail = "" if node.reveals else "  success"
            return "fly " + " -> ".join(names) + tail

        def walk(node: PolicyNode, route: list[int], prefix: str, depth: int) -> None:
            route = route + node.segment
            if not node.reveals or (max_depth is not None and depth >= max_depth):
                if node.reveals:
                    lines.append(prefix + "   ...")
                return
            q = node.segment[-1]
            assert node.success is not None and node.failure is not None  # reveals: both are set
            for k, (label, child) in enumerate((("ok", node.success), ("FAILED", node.failure))):
                last = k == 1
                branch = "`-- " if last else "|-- "
                so_far = " ".join(map(str, route))
                lines.append(f"{prefix}{branch}{q} {label} [P={child.probability:.4g}, "
                             f"E[L]={child.expected_length:.0f} m] {fly(child)}   (so far: {so_far})")
                walk(child, route, prefix + ("    " if last else "|   "), depth + 1)

        lines.append(f"start at {self.start_id}: {fly(self.root)}")
        walk(self.root, [self.start_id], "", 0)
        lines.append("(? = problem station: the outcome of its correction is revealed there)")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.render()

    # -- JSON --------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"format": self.FORMAT, "version": 1, "instance": self.instance, "budget": self.budget,
                "p": self.p, "start": self.start_id, "dest": self.dest_id, "node_ids": self.node_ids,
                **({"p_station": {str(k): v for k, v in self.p_station.items()}} if self.p_station else {}),
                "success_probability": self.success_probability, "expected_length": self.expected_length,
                "tree": self.root.to_dict()}

    @classmethod
    def from_dict(cls, d: Any) -> AdaptivePolicy:
        if not isinstance(d, dict) or d.get("format") != cls.FORMAT:
            raise PolicyError(f"not an adaptive policy (expected \"format\": \"{cls.FORMAT}\")")
        own = d.get("p_station")
        if own is not None and not (isinstance(own, dict) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= 1 and str(k).lstrip("-").isdigit()
                for k, v in own.items())):
            raise PolicyError("adaptive policy: 'p_station' must map node ids to probabilities in (0, 1]")
        try:
            return cls(PolicyNode.from_dict(d["tree"]), d["node_ids"], d["start"], d["dest"], d["budget"],
                       d.get("instance", ""), d.get("p", 0.8), own)
        except KeyError as exc:
            raise PolicyError(f"adaptive policy: missing key {exc.args[0]!r}") from None

    def save(self, path) -> None:
        import json
        from pathlib import Path

        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path) -> AdaptivePolicy:
        import json
        from pathlib import Path

        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise PolicyError(f"{path}: not JSON ({exc})") from None
        return cls.from_dict(d)


class AdaptiveChoice:
    """An exact adaptive policy as a choice rule of :mod:`baselines.heuristics`
    (``rule(instance, state) -> next node index or None``), so it flies the same failure
    draws as every other policy."""

    def __init__(self, policy: AdaptivePolicy) -> None:
        self.policy = policy
        self.name = f"adaptive K={policy.budget}"

    def __call__(self, instance, s) -> int | None:
        nid = self.policy.next_id(instance.ids_of(s.route), instance.ids_of(s.failed))
        return None if nid is None else instance.index_of(nid)
