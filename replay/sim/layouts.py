"""The named scenes of the simulator: ``build_scene(name, seed) -> Scene``.

A layout module builds on :mod:`replay.sim.scene` (meshes, :class:`~replay.sim.scene.SceneBuilder`);
this table is the one place that knows them all, so the scene module imports none of them.
"""
from __future__ import annotations

from collections.abc import Callable

from replay.sim.park import build_park
from replay.sim.safety import build_safety
from replay.sim.scene import Scene

#: scene name -> function(seed) building it
LAYOUTS: dict[str, Callable[..., Scene]] = {
    "park": build_park,
    "safety": build_safety,
}


def build_scene(name: str, seed: int, **options) -> Scene:
    """The scene ``name`` (a key of :data:`LAYOUTS`) for ``seed``; same seed, same scene; ``options`` go to
    the layout's builder (park: ``track_vegetation``)."""
    build = LAYOUTS.get(name)
    if build is None:
        raise ValueError(f"unknown scene {name!r}; known: {sorted(LAYOUTS)}")
    return build(int(seed), **options)
