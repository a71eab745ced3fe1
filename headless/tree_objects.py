"""A built tree as a scene object that remembers its structure, so later steps (scan, traits, pruning) can read it.

The tree mesh object of :func:`headless.build_tree.build_tree` keeps, as custom properties,
its skeletal spheres (native CSV text) and a JSON record of its axes in the object's own frame:
trunk id, each axis's primary branch, each primary branch's junction, the trunk's centres and
radii. Readers turn the record back to world coordinates through the object's matrix, so a
tree the user moved stays consistent. Faces are coloured by branch.
"""

from __future__ import annotations

import json

import bpy
import numpy as np

from headless.build_tree import BRANCH_ID_ATTRIBUTE, BuiltTree, build_tree
from headless.point_cloud_objects import color_material, transformed, write_colors
from real2sim.build_plan import AxisPlan
from real2sim.config import BuildConfig
from real2sim.display_colors import branch_colors
from real2sim.qsm_native import native_csv_text, native_csv_trees
from real2sim.skeleton import SkeletalSpheres

KIND = "real2sim_kind"
TREE_RECORD = "real2sim_tree"
SPHERES_CSV = "real2sim_spheres_csv"


def build_tree_object(tree: SkeletalSpheres, config: BuildConfig, scene: bpy.types.Scene) -> bpy.types.Object:
    """Build a tree into a new collection of scene; returns its mesh object, tagged, its faces coloured by branch."""
    built = build_tree(tree, config, scene)
    obj = built.mesh_object
    origin = np.array(obj.location, dtype=np.float64)
    obj[KIND] = "tree"
    obj["real2sim_tree_id"] = tree.tree_id
    obj[TREE_RECORD] = json.dumps(structure_record(built, origin))
    obj[SPHERES_CSV] = native_csv_text([tree])
    face_branch = face_branch_ids(obj)
    write_colors(obj.data, branch_colors(face_branch, tree.trunk.axis_id), "FACE")
    obj.data.materials.append(color_material())
    return obj


def primary_of(plans: dict[int, AxisPlan]) -> dict[int, int]:
    """Each axis id -> the id of its primary branch (the trunk's child it grows from); the trunk maps to itself."""
    trunk_id = next(p.axis_id for p in plans.values() if p.parent_axis_id < 0)
    out = {trunk_id: trunk_id}
    for plan in plans.values():  # parents come before children
        if plan.axis_id != trunk_id:
            out[plan.axis_id] = plan.axis_id if plan.parent_axis_id == trunk_id else out[plan.parent_axis_id]
    return out


def structure_record(built: BuiltTree, origin_m: np.ndarray) -> dict:
    """The JSON-ready record of a built tree's axes in the frame of its object (world minus origin_m)."""
    plans = built.plans
    primaries = primary_of(plans)
    trunk_id = next(a for a, p in primaries.items() if a == p and plans[a].parent_axis_id < 0)
    trunk = plans[trunk_id]
    return {
        "tree_id": built.tree_id,
        "origin_m": np.asarray(origin_m, dtype=np.float64).tolist(),  # the spheres' frame point at the object's origin
        "trunk_id": trunk_id,
        "primary_of": {str(a): p for a, p in primaries.items()},
        "junctions_m": {str(a): (plans[a].junction_m - origin_m).tolist() for a, p in primaries.items()
                        if a == p and a != trunk_id},
        "trunk_centers_m": (trunk.points_m - origin_m).tolist(),
        "trunk_radii_m": trunk.radii_m.tolist(),
    }


def is_tree(obj: bpy.types.Object | None) -> bool:
    return obj is not None and obj.get(KIND) == "tree" and TREE_RECORD in obj


def tree_structure(obj: bpy.types.Object) -> dict:
    """A tree object's record in world metres: junctions {branch: (3,)}, trunk centres (T, 3) and radii (T,)."""
    record = json.loads(obj[TREE_RECORD])
    to_world = lambda p: transformed(np.array(obj.matrix_world), p)  # noqa: E731
    return {
        "tree_id": record["tree_id"],
        "trunk_id": int(record["trunk_id"]),
        "primary_of": {int(a): int(p) for a, p in record["primary_of"].items()},
        "junctions_m": {int(a): to_world(p) for a, p in record["junctions_m"].items()},
        "trunk_centers_m": to_world(record["trunk_centers_m"]),
        "trunk_radii_m": np.asarray(record["trunk_radii_m"], dtype=np.float64),
    }


def tree_spheres(obj: bpy.types.Object) -> SkeletalSpheres:
    """The skeletal spheres a tree object was built from, in their own frame (the QSM's: qsm_to_world maps it)."""
    return native_csv_trees(obj[SPHERES_CSV], obj.name)[0]


def qsm_to_world(obj: bpy.types.Object) -> np.ndarray:
    """The (4, 4) matrix from a tree object's spheres frame to the world: the object's matrix after its origin.

    ValueError for a tree built before the record kept its origin (build it again)."""
    record = json.loads(obj[TREE_RECORD])
    if "origin_m" not in record:
        raise ValueError(f"{obj.name} was built by an older Real2Sim, whose record lacks its origin: build it again")
    from_origin = np.eye(4)
    from_origin[:3, 3] = -np.asarray(record["origin_m"], dtype=np.float64)
    return np.array(obj.matrix_world, dtype=np.float64) @ from_origin


def face_branch_ids(obj: bpy.types.Object) -> np.ndarray:
    """The branch (axis) id of each face (F,) of a tree mesh object."""
    attribute = obj.data.attributes[BRANCH_ID_ATTRIBUTE]
    ids = np.empty(len(attribute.data), dtype=np.int32)
    attribute.data.foreach_get("value", ids)
    return ids


def mesh_world_triangles(obj: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
    """World vertices (V, 3) float64 metres and triangles (F, 3) of a triangle mesh object."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    mesh.calc_loop_triangles()
    if len(mesh.loop_triangles) != len(mesh.polygons):
        raise ValueError(f"{obj.name}: the mesh has faces that are not triangles")
    triangles = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", triangles)
    polygon = np.empty(len(mesh.loop_triangles), dtype=np.int32)
    mesh.loop_triangles.foreach_get("polygon_index", polygon)
    triangles = triangles.reshape(-1, 3)[np.argsort(polygon, kind="stable")]  # face i is triangle i
    vertices = transformed(np.array(obj.matrix_world), co.reshape(-1, 3))
    return vertices, triangles.astype(np.int64)
