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
