"""The simulated worlds. ``build_world(params)`` returns a ``World`` for ``params.kind``."""

from __future__ import annotations

from slam_pr.sim.config import WorldParams
from slam_pr.sim.worlds.base import World


def build_world(params: WorldParams) -> World:
    """Build the world for (resolved) ``params``; the same params always give the same world."""
    if params.rows is None:
        raise ValueError("build_world needs resolved WorldParams (SimConfig.resolved())")
    if params.kind == "orchard":
        from slam_pr.sim.worlds import orchard as module
    elif params.kind == "polytunnel":
        from slam_pr.sim.worlds import polytunnel as module
    elif params.kind == "greenhouse":
        from slam_pr.sim.worlds import greenhouse as module
    else:  # pragma: no cover - pydantic restricts kind
        raise ValueError(params.kind)
    return module.build(params)


__all__ = ["World", "build_world"]
