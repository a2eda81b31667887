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
    "get_preset", "RouteError", "RouteTrace", "simulate",
]

ENV_ID = "UAVGBS-v0"


def _register_env() -> None:
    """Register ``UAVGBS-v0`` with Gymnasium (once, even if this module is re-imported)."""
    try:
        import gymnasium
    except ImportError:  # the solvers and the CLI work without Gymnasium
        return
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="uavgbs_env.env:UAVGBSEnv",
                           vector_entry_point="uavgbs_env.vector_env:UAVGBSVectorEnv")


_register_env()
