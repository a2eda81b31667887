"""uavgbs_env: instance model, loaders, generator, correction rules, route checker,
the Gymnasium environment and its rendering."""

from .generator import GeneratorConfig, generate
from .instance import Instance, InstanceError
from .loaders import contest_instance, data_dir, load_instance, resolve_instance, save_instance
from .params import PRESETS, ParameterError, Params, get_preset
from .route import RouteError, RouteTrace, simulate

__version__ = "0.1.0"

__all__ = [
    "GeneratorConfig", "generate", "Instance", "InstanceError", "contest_instance", "data_dir",
    "load_instance", "resolve_instance", "save_instance", "PRESETS", "ParameterError", "Params",
    "get_preset", "RouteError", "RouteTrace", "simulate", "UAVGBSEnv", "UAVGBSVectorEnv", "ENV_ID",
]

ENV_ID = "UAVGBS-v1"
# v0: the same env with its old default observation ("full"); see UAVGBSEnv's Version History
_ENV_IDS = {ENV_ID: {}, "UAVGBS-v0": {"observation": "full"}}


def _register_env() -> None:
    """Register ``UAVGBS-v1`` (and ``UAVGBS-v0``) with Gymnasium (once, even if this module is re-imported)."""
    try:
        import gymnasium
    except ImportError:  # the solvers and the CLI work without Gymnasium
        return
    for env_id, kwargs in _ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="uavgbs_env.env:UAVGBSEnv",
                               vector_entry_point="uavgbs_env.vector_env:UAVGBSVectorEnv", kwargs=dict(kwargs))


def __getattr__(name: str):
    """The env classes, imported on first use (they need Gymnasium; the solvers do not)."""
    if name == "UAVGBSEnv":
        from .env import UAVGBSEnv

        return UAVGBSEnv
    if name == "UAVGBSVectorEnv":
        from .vector_env import UAVGBSVectorEnv

        return UAVGBSVectorEnv
    raise AttributeError(f"module 'uavgbs_env' has no attribute {name!r}")


_register_env()
