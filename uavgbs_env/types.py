"""Type aliases of the public API.

``NodeIndex``: a node's position in the instance's arrays (0 .. n-1; the env's action), as
opposed to its id in the data file (``instance.ids[index]``). ``Route``: a sequence of node
indices or ids, A first and B last (each function says which).
"""

from __future__ import annotations

from collections.abc import Sequence

NodeIndex = int
Route = Sequence[int]

__all__ = ["NodeIndex", "Route"]
