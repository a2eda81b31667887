"""Saving and loading trained models without running code from the file.

An SB3 model zip carries cloudpickled entries in its ``data`` member (the learning-rate
schedule, the spaces, the policy class): ``MaskablePPO.load`` unpickles them, so a crafted
zip runs arbitrary code. This module never reads ``data``. Every zip we write also holds
``uavgbs.json``: the training configuration, the observation and action spaces (as plain
JSON) and the step count; loading rebuilds the policy from it and takes the weights
(``policy.pth``) and, for a resume, the optimizer state (``policy.optimizer.pth``) through
``torch.load(weights_only=True)``, which reads tensors only. ``uavgbs.json``'s ``env`` holds
the observation the model reads (K, the stations-to-go columns, the candidate order, the
``fail_prob`` column):
:func:`load_agent` builds the :class:`~agents.rollout.Agent` with it. A zip without
``uavgbs.json`` (not written by this project, or by a version before this format) is
refused with a :class:`~uavgbs_env.errors.ModelError` rather than unpickled.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from uavgbs_env.env import CANDIDATE_ORDERS
from uavgbs_env.errors import ModelError

from .config import TrainConfig, build_model, env_settings, removed_options_used
from .pretrained import model_path
from .rollout import Agent

META_NAME = "uavgbs.json"
META_FORMAT = "uavgbs-model"
META_VERSION = 1


# -- spaces as plain JSON -----------------------------------------------------------------
def _bound(a: np.ndarray) -> Any:
    flat = np.asarray(a).ravel()
    if flat.size and (flat == flat[0]).all():
        return flat[0].item()
    return np.asarray(a).tolist()


def space_to_json(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_json(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "low": _bound(space.low), "high": _bound(space.high), "shape": list(space.shape),
                "dtype": str(space.dtype)}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    raise ModelError(f"cannot describe the space {space!r} in {META_NAME}")


_DTYPES = {"float32", "float64", "int64", "int32", "int8", "uint8"}


def space_from_json(d: Any, where: str) -> spaces.Space:
    if not isinstance(d, dict) or not isinstance(d.get("type"), str):
        raise ModelError(f"{where}: expected a space object")
    t = d["type"]
    try:
        if t == "Dict":
            if not isinstance(d.get("spaces"), dict):
                raise ModelError(f"{where}: a Dict space needs 'spaces'")
            return spaces.Dict({str(k): space_from_json(v, f"{where}.{k}") for k, v in d["spaces"].items()})
        if t == "Box":
            if d.get("dtype") not in _DTYPES:
                raise ModelError(f"{where}: unsupported dtype {d.get('dtype')!r}")
            shape = tuple(int(x) for x in d["shape"])
            if any(x < 0 for x in shape) or int(np.prod(shape)) > 10**8:
                raise ModelError(f"{where}: bad shape {shape}")
            def bound(x):
                if isinstance(x, list):
                    return np.asarray(x, dtype=d["dtype"])
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise ValueError(f"bad bound {x!r}")
                return x
            return spaces.Box(bound(d["low"]), bound(d["high"]), shape, np.dtype(d["dtype"]))
        if t == "MultiBinary":
            n = d["n"]
            if isinstance(n, bool) or not isinstance(n, (int, list)):
                raise ModelError(f"{where}: bad n {n!r}")
            return spaces.MultiBinary(n)
        if t == "Discrete":
            n = d["n"]
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ModelError(f"{where}: bad n {n!r}")
            return spaces.Discrete(n, start=int(d.get("start", 0)))
    except ModelError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{where}: malformed {t} space ({type(exc).__name__}: {exc})") from None
    raise ModelError(f"{where}: unknown space type {t!r}")


# -- saving -----------------------------------------------------------------------------------
def model_meta(model, cfg) -> dict[str, Any]:
    return {"format": META_FORMAT, "version": META_VERSION, "config": asdict(cfg), "env": env_settings(cfg),
            "observation_space": space_to_json(model.observation_space),
            "action_space": space_to_json(model.action_space), "num_timesteps": int(model.num_timesteps)}


def save_model(model, path: str | os.PathLike, cfg) -> None:
    """``model.save`` in memory, add ``uavgbs.json``, then write it with the atomic writer
    (:func:`uavgbs_env.paths.atomic_write_bytes`: a reader never sees a half-written zip, and
    a link planted at ``path`` is refused, never written through)."""
    import io

    from uavgbs_env.paths import atomic_write_bytes

    buf = io.BytesIO()
    model.save(buf)
    with zipfile.ZipFile(buf, "a") as zf:
        zf.writestr(META_NAME, json.dumps(model_meta(model, cfg), indent=1, allow_nan=False))
    atomic_write_bytes(path, buf.getvalue(), "--out")


# -- loading ----------------------------------------------------------------------------------
class ModelFile:
    """The parts of a model zip we read: ``uavgbs.json`` and the ``.pth`` tensors."""

    def __init__(self, path: str | os.PathLike):
        p = Path(path)
        self.path = p
        if not p.exists():
            raise ModelError(f"{p}: no such model file")
        if p.is_dir():
            raise ModelError(f"{p}: is a folder, expected a model .zip")
        try:
            with zipfile.ZipFile(p) as zf:
                names = set(zf.namelist())
                if META_NAME not in names:
                    raise ModelError(f"{p}: not a uavgbs model ({META_NAME} missing): a model written by another "
                                     f"program or an older version is not loaded, since loading it would unpickle "
                                     f"code from the file; retrain it with train.py")
                raw = zf.read(META_NAME)
                self.tensors: dict[str, bytes] = {n: zf.read(n) for n in ("policy.pth", "policy.optimizer.pth") if n in names}
        except ModelError:
            raise
        except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, KeyError, ValueError) as exc:
            raise ModelError(f"{p}: not a readable model zip, truncated or corrupt ({type(exc).__name__}: {exc})") \
                from None
        try:
            meta = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise ModelError(f"{p}: {META_NAME} is not valid JSON ({type(exc).__name__})") from None
        if not isinstance(meta, dict) or meta.get("format") != META_FORMAT:
            raise ModelError(f"{p}: {META_NAME} is not a uavgbs model description")
        if meta.get("version") != META_VERSION:
            raise ModelError(f"{p}: {META_NAME} version {meta.get('version')!r}; this version reads {META_VERSION}")
        for key in ("config", "observation_space", "action_space"):
            if key not in meta:
                raise ModelError(f"{p}: {META_NAME} has no {key!r}")
        if not isinstance(meta["config"], dict):
            raise ModelError(f"{p}: {META_NAME}: 'config' must be an object")
        if "policy.pth" not in self.tensors:
            raise ModelError(f"{p}: no policy.pth in the model zip")
        self.meta = meta
        self.observation_space = space_from_json(meta["observation_space"], f"{p}: {META_NAME}: observation_space")
        self.action_space = space_from_json(meta["action_space"], f"{p}: {META_NAME}: action_space")
        if not isinstance(self.action_space, spaces.Discrete):
            raise ModelError(f"{p}: {META_NAME}: the action space must be Discrete")
        nt = meta.get("num_timesteps", 0)
        if isinstance(nt, bool) or not isinstance(nt, int) or nt < 0:
            raise ModelError(f"{p}: {META_NAME}: num_timesteps {nt!r} must be a non-negative integer")
        self.num_timesteps = nt

    def config(self) -> TrainConfig:
        removed = removed_options_used(self.meta["config"])
        if removed:
            raise ModelError(f"{self.path}: trained with option(s) this version removed ({', '.join(removed)}); "
                             f"load it with the version that trained it")
        try:
            # a model saved before candidate_order existed was trained on the "b" order
            return TrainConfig.from_dict({"candidate_order": "b", **self.meta["config"]})
        except (TypeError, ValueError) as exc:
            raise ModelError(f"{self.path}: {META_NAME}: bad config ({exc})") from None

    def state_dict(self, name: str = "policy.pth") -> dict:
        import torch as th

        data = self.tensors.get(name)
        if data is None:
            raise ModelError(f"{self.path}: no {name} in the model zip")
        try:
            sd = th.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ... on bad bytes
            raise ModelError(f"{self.path}: {name} is corrupt or not plain tensors "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
        if not isinstance(sd, dict):
            raise ModelError(f"{self.path}: {name} is not a state dict")
        return sd

    def load_into(self, model, optimizer: bool = False) -> None:
        """The weights (and with ``optimizer`` the optimizer state) into ``model``'s policy."""
        try:
            model.policy.load_state_dict(self.state_dict("policy.pth"))
        except ModelError:
            raise
        except Exception as exc:  # missing / unexpected keys, shape mismatch
            raise ModelError(f"{self.path}: policy.pth does not fit the policy described in {META_NAME} "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
        if optimizer:
            try:
                model.policy.optimizer.load_state_dict(self.state_dict("policy.optimizer.pth"))
            except ModelError:
                raise
            except Exception as exc:
                raise ModelError(f"{self.path}: policy.optimizer.pth does not fit the policy "
                                 f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
        model.num_timesteps = self.num_timesteps

    def check_features(self) -> None:
        """A model reads the feature columns of the env version it was trained with: a
        different count (a model from before a feature was added) is a clear error, not a
        shape mismatch deep in torch. With ``reliability_feature`` (its ``env``) one more: the
        ``fail_prob`` column."""
        from uavgbs_env.env import FEATURE_NAMES, GLOBAL_NAMES

        obs = self.observation_space
        if not isinstance(obs, spaces.Dict) or "candidate_features" not in obs.spaces:
            return  # an MLP policy: its own spaces, checked against the env's when it trains
        shape = obs.spaces["candidate_features"].shape
        glob = obs.spaces["global"].shape if "global" in obs.spaces else None
        n_feat = len(FEATURE_NAMES) + bool(self.env_settings()["reliability_feature"])
        if shape is None or shape[-1] != n_feat or (glob is not None and glob[0] != len(GLOBAL_NAMES)):
            raise ModelError(f"{self.path}: the model reads {shape[-1] if shape else '?'} candidate features and "
                             f"{glob[0] if glob else '?'} global ones; this version's env gives {n_feat} "
                             f"and {len(GLOBAL_NAMES)} (see docs/env.md): retrain it with train.py")

    def env_settings(self) -> dict[str, Any]:
        """The observation the model reads: ``uavgbs.json``'s ``env``, or for a file written
        before it existed, its config's (K from the observation space)."""
        env = self.meta.get("env")
        if env is None:
            env = env_settings(self.config())
        if not isinstance(env, dict) or env.get("candidate_order") not in CANDIDATE_ORDERS or \
                not isinstance(env.get("to_go_features"), bool) or \
                not isinstance(env.get("reliability_feature", False), bool):
            raise ModelError(f"{self.path}: {META_NAME}: bad 'env' {env!r}")
        if env["candidate_order"] == "relaxed" and not env["to_go_features"]:
            raise ModelError(f"{self.path}: {META_NAME}: the relaxed candidate order needs the to-go features")
        feats = self.observation_space.spaces.get("candidate_features") if isinstance(
            self.observation_space, spaces.Dict) else None
        k = int(feats.shape[0]) if feats is not None and feats.shape else int(env.get("max_candidates", 0))
        # a file written before the fail_prob column existed reads without it
        return {"max_candidates": k, "to_go_features": env["to_go_features"],
                "candidate_order": env["candidate_order"], "reliability_feature": env.get("reliability_feature", False)}

    def build(self, venv=None):
        """A MaskablePPO with this file's policy and weights. With ``venv`` (a resume) the
        model trains on it and gets the optimizer state too; without, it only acts."""
        cfg = self.config()
        self.check_features()
        if venv is not None:
            if venv.observation_space != self.observation_space or venv.action_space != self.action_space:
                raise ModelError(f"{self.path}: the model's spaces differ from the training environment's")
            model = build_model(cfg, venv)
            self.load_into(model, optimizer=True)
            return model
        try:
            model = build_model(cfg, None, spaces=(self.observation_space, self.action_space))
        except ModelError:
            raise
        except Exception as exc:
            raise ModelError(f"{self.path}: cannot rebuild the policy from {META_NAME} "
                             f"({type(exc).__name__}: {exc})") from None
        self.load_into(model)
        return model


def load_model(path: str | os.PathLike, venv=None):
    """The MaskablePPO saved at ``path`` (see the module docstring: nothing is unpickled)."""
    return ModelFile(path).build(venv)


PRETRAINED = "pretrained"


def model_file(spec: str | os.PathLike) -> Path:
    """``"pretrained"``: the shipped model (SHA-256 checked); else the path (a .zip, or a
    ``train.py`` folder: its ``best_model.zip``)."""
    if str(spec) == PRETRAINED and not Path(spec).exists():
        return model_path()
    p = Path(spec)
    return p / "best_model.zip" if p.is_dir() else p


def load_agent(spec: str | os.PathLike = PRETRAINED, name: str | None = None) -> Agent:
    """The :class:`~agents.rollout.Agent` of a model file, a run folder (its ``best_model.zip``)
    or the shipped ``"pretrained"`` generalist, acting on the observation its file's metadata
    names; nothing in the file is unpickled (a bad file is a :class:`ModelError`)."""
    mf = ModelFile(model_file(spec))
    label = name or (PRETRAINED if str(spec) == PRETRAINED else "agent")
    return Agent(mf.build(), label, env=mf.env_settings())
