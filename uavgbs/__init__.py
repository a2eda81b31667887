"""uavgbs: the top layer of the toolkit: the ``uavgbs`` command line, reports and the
reproduction of the seed paper.

The four layers, imports pointing down only (enforced by import-linter, see
``pyproject.toml``):

- :mod:`uavgbs_env` (L0): instance, parameters, loaders, generator, rules, flight model,
  route checking and its probability, the Gymnasium env, observation, reward, render;
- :mod:`baselines` (L1): plan type and solver registry, labels, MILP, adaptive, heuristics,
  brute force;
- :mod:`agents` (L2): policy, training, rollouts, evaluation;
- :mod:`uavgbs` (L3): CLI, reports, reproduction, benchmark suites.
"""

import time

__version__ = "0.1.0"
# when this package was first imported (by the command line: before any heavy import), the
# start of a --time-limit of the whole run (uavgbs.args.deadline)
STARTED = time.perf_counter()
