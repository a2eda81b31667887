"""What the leaderboard can score: the :class:`Policy` protocol, SB3 agents and built-ins.

The protocol
------------
A policy is any object with ``act(obs, info) -> action``: ``obs`` and ``info`` are what the
``UAVGBS-v0`` env (:class:`uavgbs_env.env.UAVGBSEnv`) returns, the action is the index of
the next node (``info["action_mask"]`` marks the valid ones). Optional:

- ``reset(instance)``: called before every episode with the :class:`Instance` flown;
- ``observation = "compact"``: the env's compact observation (default ``"full"``).

An invalid action (an integer that is not a valid move) ends the episode as a failure (the
env's ``invalid_action="terminate"``).

A user's policy is untrusted code: an action that is not an integer node index (a float such
as ``3.9`` or ``inf``, a string, a bool), an exception from ``act``, ``reset`` or the
constructor (a class that needs arguments), or a decision that takes longer than
:data:`DECISION_TIME_LIMIT` seconds (``--decision-time-limit``) makes the policy *rejected* on
that instance: its row says why, and the rest of the board is kept.
Under failures the env draws each correction's outcome from the common random numbers
of :func:`baselines.heuristics.failure_draws`, so every policy meets the same failures.

Specs (``--policies`` on the command line, or strings given to ``evaluate_policy``):

- ``greedy``, ``slack_greedy``, ``to_go_greedy``, ``to_go_length_greedy``, ``robust_length_greedy``, ``random``, ``beamN`` (e.g. ``beam16``): the heuristics of
  :mod:`baselines.heuristics`, flown closed loop by their own choice rules; ``replan_optimum``: the exact
  deterministic optimum, re-solved from the true state after every failed correction
  (:class:`baselines.heuristics.OptimumChoice`);
- ``agent:PATH``: a MaskablePPO model file or training folder (:class:`agents.rollout.Agent`)
  as the shipped agent flies: with decision-time search at every move
  (:class:`agents.search.RolloutSearch`: the network's top candidates tried in simulated
  continuations from the true state); ``agent:pretrained``: the project's pretrained model
  through ``agents.load("pretrained")``; ``agent-net:PATH``: the network alone (its greedy
  move, no search: what ``uavgbs solve --method agent`` and ``evaluate`` decode);
- ``module.path:Name`` or ``file.py:Name``: a class (instantiated without arguments), a
  factory function, or an object with ``act``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from uavgbs_env.errors import ArgumentError, ModelError, UsageError, one_line
from uavgbs_env.features import node_index
from uavgbs_env.instance import Instance

if TYPE_CHECKING:
    from uavgbs_env.env import UAVGBSEnv


@runtime_checkable
class Policy(Protocol):
    """``act(obs, info) -> node index``; optional ``reset(instance)`` before each episode."""

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> int: ...


@dataclass(frozen=True)
class Outcome:
    """One episode as flown (route ids, A first); re-simulated by the leaderboard."""

    success: bool
    route: list[int]
    failed: list[int]
    reason: str
    seconds: float
    rejected: str = ""  # why the policy broke the protocol (it raised, hung, or answered garbage)


DECISION_TIME_LIMIT = 10.0  # seconds one act() / reset() of a user's policy may take


class PolicyTimeout(BaseException):
    """A user policy's decision ran past its time limit (a BaseException: a policy's own
    ``except Exception`` cannot swallow it)."""


def call_limited(fn, limit: float | None, *args: Any) -> Any:
    """``fn(*args)`` under a wall-clock limit: SIGALRM interrupts it in the main thread (a
    ``time.sleep`` or a Python loop); elsewhere the call is timed and refused afterwards."""
    import signal
    import threading

    if not limit:
        return fn(*args)
    main = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")
    t0 = time.perf_counter()
    if not main:
        out = fn(*args)
        if time.perf_counter() - t0 > limit:
            raise PolicyTimeout
        return out

    def alarm(signum, frame):
        raise PolicyTimeout

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, limit)
    try:
        return fn(*args)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def describe_exception(exc: BaseException) -> str:
    return one_line(f"{type(exc).__name__}: {exc}")[:200]

class Runner:
    """Flies one policy: ``fly(instance, u)`` with ``u`` the failure draws of one episode
    (``None``: failures off)."""

    name: str = "policy"

    def fly(self, instance: Instance, u: np.ndarray | None) -> Outcome:
        raise NotImplementedError

    def fly_many(self, instance: Instance, u: np.ndarray) -> list[Outcome]:
        """One episode per row of the failure draws ``u`` (E, n), in order (a batched runner
        flies them together: :meth:`AgentRunner.fly_many`)."""
        return [self.fly(instance, u[e]) for e in range(len(u))]


def _seed_of(instance: Instance, salt: int) -> int:
    from .suites import content_hash

    return (int(content_hash(instance)[:12], 16) + 1_000_003 * salt) % 2**63


class HeuristicRunner(Runner):
    """A choice rule of :mod:`baselines.heuristics` flown by ``fly_closed_loop``."""

    def __init__(self, name: str):
        from baselines.heuristics import CHOICE_RULES

        self.name = name
        m = re.fullmatch(r"beam(\d+)", name)
        if m is None and name not in (*CHOICE_RULES, "random"):
            raise UsageError(f"unknown built-in policy {name!r}; built-ins: {', '.join(CHOICE_RULES)}, random, beamN "
                             f"(e.g. beam16)")
        self.width = int(m.group(1)) if m else None
        if self.width is not None and self.width < 1:
            raise UsageError(f"{name}: the beam width must be >= 1")
        self._episode = 0

    def rule(self, instance: Instance, episode: int):
        from baselines.heuristics import CHOICE_RULES, BeamChoice, RandomChoice

        if self.width is not None:
            return BeamChoice(self.width)
        if self.name in CHOICE_RULES:
            return CHOICE_RULES[self.name]()
        # random: the seed depends on the instance's content and the episode only (any backend, any order)
        return RandomChoice(_seed_of(instance, episode))

    def fly(self, instance: Instance, u: np.ndarray | None, episode: int = -1) -> Outcome:
        from baselines.heuristics import fly_closed_loop

        t0 = time.perf_counter()
        ep = fly_closed_loop(instance, self.rule(instance, episode), u)
        return Outcome(ep.success, list(ep.route), list(ep.failed), ep.reason, time.perf_counter() - t0)


class AgentRunner(Runner):
    """A trained MaskablePPO model (deterministic actions); ``search=True``: with decision-time
    search at every move (:class:`agents.search.RolloutSearch`, its defaults)."""

    def __init__(self, agent, name: str, search: bool = False):
        import agents

        agents.use_inference_threads()
        self.agent, self.name = agent, name
        self.search = None
        if search:
            from agents.search import RolloutSearch

            self.search = RolloutSearch(agent)
        self._envs: dict[tuple[int, bool], Any] = {}
        self._venvs: dict[tuple[int, int, bool], Any] = {}  # fly_many's batched envs, per size

    def fly(self, instance: Instance, u: np.ndarray | None, episode: int = -1) -> Outcome:
        from agents.envs import eval_env
        from agents.rollout import run_agent

        key = (id(instance), u is not None)
        env = self._envs.get(key)
        if env is None or env.unwrapped.instance is not instance:
            self._envs = {k: v for k, v in self._envs.items() if v.unwrapped.instance is instance}
            env = self._envs[key] = eval_env(instance, failures=u is not None, **self.agent.env_kwargs)
        t0 = time.perf_counter()
        if self.search is not None:
            from agents.search import fly_with_search

            ep = fly_with_search(self.search, instance, u, env=env)
        else:
            ep = run_agent(self.agent, instance, u, env=env)
        return Outcome(ep.success, list(ep.route), list(ep.failed), ep.reason, time.perf_counter() - t0)


    def fly_many(self, instance: Instance, u: np.ndarray) -> list[Outcome]:
        """Every episode of the draws ``u`` (E, n) at once in the batched env
        (:func:`agents.solver.fly_episodes`): the same outcomes as :meth:`fly` one by one."""
        from agents.solver import fly_episodes

        if self.search is not None:  # one episode at a time: the searches are cached per true state
            return [self.fly(instance, x) for x in u]
        t0 = time.perf_counter()
        eps = fly_episodes(self.agent, instance, u, envs=self._venvs)
        per = (time.perf_counter() - t0) / max(len(eps), 1)
        return [Outcome(ep.success, list(ep.route), list(ep.failed), ep.reason, per) for ep in eps]


class ProtocolRunner(Runner):
    """Any object with ``act(obs, info)`` driven through the ``UAVGBS-v0`` env."""

    def __init__(self, policy: Any, name: str, decision_time_limit: float | None = DECISION_TIME_LIMIT):
        if not callable(getattr(policy, "act", None)):
            raise UsageError(f"{name}: {type(policy).__name__} has no act(obs, info) method")
        self.policy, self.name = policy, name
        self.decision_time_limit = decision_time_limit
        obs = getattr(policy, "observation", "full")
        self.observation = obs if obs in ("full", "compact") else "full"
        self._env: UAVGBSEnv | None = None

    def fly(self, instance: Instance, u: np.ndarray | None, episode: int = -1) -> Outcome:
        from uavgbs_env.env import UAVGBSEnv

        env = self._env
        if env is None or env.instance is not instance or env.failures != (u is not None):
            env = self._env = UAVGBSEnv(instance=instance, failures=u is not None, invalid_action="terminate",
                                        observation=self.observation)
        t0 = time.perf_counter()
        obs, info = env.reset(seed=0, options={"failure_draws": u} if u is not None else None)

        def rejected(why: str) -> Outcome:
            return Outcome(False, list(info["route"]), list(info["failed"]), why, time.perf_counter() - t0, why)

        limit = self.decision_time_limit
        try:
            if callable(getattr(self.policy, "reset", None)):
                call_limited(self.policy.reset, limit, instance)
            for _ in range(instance.n + 1):
                a = call_limited(self.policy.act, limit, obs, info)
                try:  # the envs' one rule of an action: an integer node index
                    j = node_index(a)
                except ArgumentError:
                    return rejected(f"action {_short_repr(a)} is not an integer node index")
                if not 0 <= j < instance.n:  # an integer outside 0..n-1: a miss, as any invalid move
                    return Outcome(False, list(info["route"]), list(info["failed"]),
                                   f"action {j} out of range", time.perf_counter() - t0)
                obs, _, term, trunc, info = env.step(j)  # an invalid move ends the episode (a miss)
                if term or trunc:
                    break
        except PolicyTimeout:
            return rejected(f"a decision took longer than the {limit:g} s limit (--decision-time-limit)")
        except Exception as exc:  # the policy's own code failed: its row says so, the board goes on
            return rejected(f"the policy raised {describe_exception(exc)}")
        return Outcome(bool(info["is_success"]), list(info["route"]), list(info["failed"]), info["reason"],
                       time.perf_counter() - t0)



def _short_repr(a: Any) -> str:
    try:
        r = repr(a)
    except Exception:  # a garbage object whose repr raises
        r = f"<{type(a).__name__}>"
    return r if len(r) <= 60 else r[:57] + "..."


def _import_object(spec: str) -> Any:
    mod_name, _, attr = spec.rpartition(":")
    if not mod_name or not attr:
        raise UsageError(f"policy {spec!r}: expected module.path:Name or file.py:Name")
    if mod_name.endswith(".py"):
        path = Path(mod_name)
        try:
            found = path.is_file()
        except OSError as exc:  # e.g. a name over 255 bytes
            raise UsageError(f"policy {one_line(repr(spec[:80]))}...: {exc.strerror}") from None
        if not found:
            raise UsageError(f"policy {one_line(repr(spec))}: no such file {one_line(path)}")
        key = "uavgbs_user_policy_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:10]
        module = sys.modules.get(key)
        if module is None:
            s = importlib.util.spec_from_file_location(key, path)
            assert s is not None and s.loader is not None  # a .py file always gets a source loader
            module = importlib.util.module_from_spec(s)
            sys.modules[key] = module
            s.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(mod_name)
        except ImportError as exc:
            raise UsageError(f"policy {spec!r}: cannot import {mod_name} ({exc}); is it on PYTHONPATH?") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise UsageError(f"policy {spec!r}: {mod_name} has no attribute {attr!r}") from None


def load_pretrained():
    """``agents.load("pretrained")``: the shipped model, its SHA-256 checked (a
    :class:`~uavgbs_env.errors.ModelError`, one line, when it is missing or changed)."""
    import agents

    try:
        return agents.load(agents.PRETRAINED, name="agent:pretrained")
    except ModelError as exc:
        raise ModelError(f"agent:pretrained: {exc}") from None


class RejectedRunner(Runner):
    """A user policy that could not even be built (its import or constructor raised, or it
    needs arguments): every episode is a rejected one, with the reason."""

    def __init__(self, name: str, reason: str):
        self.name, self.reason = name, reason

    def fly(self, instance: Instance, u: np.ndarray | None, episode: int = -1) -> Outcome:
        return Outcome(False, [int(instance.ids[instance.start])], [], self.reason, 0.0, self.reason)


def make_runner(policy: Any, name: str | None = None,
                decision_time_limit: float | None = DECISION_TIME_LIMIT) -> Runner:
    """A runner for a spec string (see the module docstring), a runner, or a policy object."""
    if isinstance(policy, Runner):
        return policy
    if not isinstance(policy, str):
        return ProtocolRunner(policy, name or getattr(policy, "name", None) or type(policy).__name__,
                              decision_time_limit)
    spec = policy.strip()
    if not spec:
        raise UsageError("empty policy name")
    kind = spec.split(":", 1)[0]
    if kind == "agent+search":  # the name of the search before it became how agent: flies
        raise UsageError(f"policy {one_line(repr(spec))}: agent:PATH flies with the search now; "
                         f"agent-net:PATH flies the network alone")
    if kind in ("agent", "agent-net"):
        import agents

        target = spec.split(":", 1)[1]
        search = kind == "agent"
        if not target.strip():
            raise UsageError(f"policy {spec!r}: give a model, e.g. {kind}:pretrained or {kind}:runs/x/best_model.zip")
        if target == "pretrained" and not Path(target).exists():
            return AgentRunner(load_pretrained(), name or spec, search)
        p = Path(target)
        if not p.exists():
            raise UsageError(f"policy {one_line(repr(spec))}: no such model file or folder {one_line(p)}")
        return AgentRunner(agents.load(p, name=spec), name or spec, search)  # a bad file: ModelError (agents.modelio)
    if ":" in spec:
        try:
            obj = _import_object(spec)
            if isinstance(obj, type) or (callable(obj) and not callable(getattr(obj, "act", None))):
                obj = call_limited(obj, decision_time_limit)
            return ProtocolRunner(obj, name or spec, decision_time_limit)
        except UsageError:
            raise
        except PolicyTimeout:
            return RejectedRunner(name or spec, f"building it took longer than {decision_time_limit:g} s")
        except Exception as exc:  # the user's module or constructor failed (e.g. it needs arguments)
            return RejectedRunner(name or spec, f"cannot be built: {describe_exception(exc)}")
    return HeuristicRunner(spec)


def parse_policies(text: str) -> list[str]:
    specs = [s.strip() for s in text.split(",") if s.strip()]
    if not specs:
        raise UsageError("--policies: give at least one policy, e.g. greedy,beam16")
    if len(set(specs)) != len(specs):
        raise UsageError(f"--policies {text!r}: a policy is listed twice")
    return specs
