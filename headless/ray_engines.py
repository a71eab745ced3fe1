"""Choosing a ray caster: embree (embreex) where installed, else Blender's BVHTree, or the brute-force reference."""

from __future__ import annotations

from functools import partial

from real2sim import raycast

ENGINES = ("embree", "bvhtree", "brute-force")


def available_engines() -> list[str]:
    """Engines usable here, fastest first; bpy is always there for headless code, so bvhtree always is."""
    engines = raycast.available_engines()
    return engines[:-1] + ["bvhtree", engines[-1]]


def resolve_engine(engine: str = "auto") -> str:
    """The engine a name stands for here: "auto" is embree where embreex imports, else bvhtree; one of ENGINES."""
    if engine == "auto":
        return "embree" if "embree" in raycast.available_engines() else "bvhtree"
    if engine not in ENGINES:
        raise ValueError(f"unknown ray-casting engine {engine!r}; choose auto or one of {', '.join(ENGINES)}")
    return engine


def make_caster(vertices, triangles, engine: str = "auto", chunk_rays: int = raycast.DEFAULT_CHUNK_RAYS):
    """A caster for vertices (V, 3) metres and triangles (F, 3): "auto" (embree, else bvhtree) or one of ENGINES."""
    engine = resolve_engine(engine)
    if engine == "bvhtree":
        from headless.raycast_bvh import BVHTreeCaster

        return BVHTreeCaster(vertices, triangles, chunk_rays)
    return raycast.make_caster(vertices, triangles, engine, chunk_rays)


def caster_factory(engine: str = "auto"):
    """A function (vertices (V, 3), triangles (F, 3)) -> caster for the named engine."""
    return partial(make_caster, engine=engine)
