"""Point clouds as Blender objects: vertex-only meshes with per-point attributes, drawn as points.

Each cloud is a mesh without edges or faces whose vertices are the points (filled through
``attributes["position"]``, DESIGN 7), shown as spheres by a Geometry Nodes Mesh-to-Points
modifier and coloured from the ``real2sim_color`` attribute by one shared material, in the
viewport's Material Preview and in Cycles alike. Points are stored about the object's
origin, the cloud's rounded centre, so georeferenced coordinates keep their precision in
Blender's float32. Skeletons are POLY curves whose point radii are the branch radii.
"""

from __future__ import annotations

import bpy
import numpy as np

COLOR_ATTRIBUTE = "real2sim_color"
POINTS_NODE_GROUP = "Real2Sim Points"
POINTS_MODIFIER = "Real2Sim points"
COLOR_MATERIAL = "Real2Sim Attribute Color"
RADIUS_SOCKET = "Point radius"
DEFAULT_POINT_RADIUS_M = 0.002
# Beside a kept skeleton (and, on its own, a skeleton curve's points): the model's reach of each radius
# (onnx_export.runtime.RADIUS_REACH_OUTPUT), which says which radii read a diameter.
RADIUS_REACH_SUFFIX = "_radius_reach"
CURVE_RADIUS_REACH = "real2sim_curve" + RADIUS_REACH_SUFFIX

_ATTRIBUTE_TYPES = {"b": ("BOOLEAN", "value"), "i": ("INT", "value"), "u": ("INT", "value"), "f": ("FLOAT", "value")}


def point_cloud_object(name: str, points_m: np.ndarray, collection: bpy.types.Collection,
                       attributes: dict[str, np.ndarray] | None = None, colors: np.ndarray | None = None,
                       point_radius_m: float = DEFAULT_POINT_RADIUS_M) -> bpy.types.Object:
    """A new object in collection showing points (N, 3) world metres, with per-point attributes (N,) and RGBA (N, 4)."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    origin = np.round(points.mean(axis=0), 2) if len(points) else np.zeros(3)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(points))
    mesh.attributes["position"].data.foreach_set("vector", (points - origin).astype(np.float32).ravel())
    for attribute_name, values in (attributes or {}).items():
        _write_attribute(mesh, attribute_name, np.asarray(values).reshape(-1), len(points))
    if colors is not None:
        write_colors(mesh, colors, "POINT")
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.location = origin
    collection.objects.link(obj)
    show_as_points(obj, point_radius_m)
    return obj


def _write_attribute(mesh, name: str, values: np.ndarray, count: int) -> None:
    if len(values) != count:
        raise ValueError(f"attribute {name!r} has {len(values)} values for {count} points")
    kind, field = _ATTRIBUTE_TYPES[values.dtype.kind]
    attribute = mesh.attributes.new(name, kind, "POINT")
    cast = {"BOOLEAN": bool, "INT": np.int32, "FLOAT": np.float32}[kind]
    attribute.data.foreach_set(field, values.astype(cast))


def write_colors(mesh: bpy.types.Mesh, rgba: np.ndarray, domain: str) -> None:
    """Set the real2sim_color attribute of a mesh to RGBA (N, 4) on domain 'POINT' or 'FACE'."""
    if COLOR_ATTRIBUTE in mesh.attributes and mesh.attributes[COLOR_ATTRIBUTE].domain != domain:
        mesh.attributes.remove(mesh.attributes[COLOR_ATTRIBUTE])
    attribute = mesh.attributes.get(COLOR_ATTRIBUTE) or mesh.attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", domain)
    rgba = np.asarray(rgba, dtype=np.float32).reshape(-1, 4)
    if len(rgba) != len(attribute.data):
        raise ValueError(f"{len(rgba)} colours for {len(attribute.data)} {domain.lower()} elements of {mesh.name}")
    attribute.data.foreach_set("color", rgba.ravel())
    mesh.update()


def color_material() -> bpy.types.Material:
    """The shared material whose base colour is the real2sim_color attribute (made on first use)."""
    material = bpy.data.materials.get(COLOR_MATERIAL)
    if material is not None:
        return material
    material = bpy.data.materials.new(COLOR_MATERIAL)
    if material.node_tree is None:  # Blender 4.x; from 5.0 every material has its node tree
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    attribute = nodes.new("ShaderNodeAttribute")
    attribute.attribute_type = "GEOMETRY"
    attribute.attribute_name = COLOR_ATTRIBUTE
    links.new(attribute.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.8
    return material


def points_node_group() -> bpy.types.NodeTree:
    """The shared Geometry Nodes group: mesh vertices to points of the modifier's radius, with the colour material."""
    group = bpy.data.node_groups.get(POINTS_NODE_GROUP)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(POINTS_NODE_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    radius = group.interface.new_socket(RADIUS_SOCKET, in_out="INPUT", socket_type="NodeSocketFloat")
    radius.default_value = DEFAULT_POINT_RADIUS_M
    radius.min_value = 0.0
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    group_in, group_out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    to_points = nodes.new("GeometryNodeMeshToPoints")
    set_material = nodes.new("GeometryNodeSetMaterial")
    set_material.inputs["Material"].default_value = color_material()
    links.new(group_in.outputs[0], to_points.inputs["Mesh"])
    links.new(group_in.outputs[1], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_material.inputs["Geometry"])
    links.new(set_material.outputs["Geometry"], group_out.inputs[0])
    return group


def show_as_points(obj: bpy.types.Object, point_radius_m: float = DEFAULT_POINT_RADIUS_M) -> None:
    """Give a vertex-only mesh object the Mesh-to-Points modifier (radius in metres)."""
    group = points_node_group()
    modifier = obj.modifiers.get(POINTS_MODIFIER) or obj.modifiers.new(POINTS_MODIFIER, "NODES")
    modifier.node_group = group
    modifier[group.interface.items_tree[RADIUS_SOCKET].identifier] = float(point_radius_m)


def transformed(matrix: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """Points (N, 3), or one (3,), moved by a (4, 4) affine matrix (an object's matrix_world, or its inverse); float64,
    the input's shape."""
    matrix, points = np.asarray(matrix, dtype=np.float64), np.asarray(points_m, dtype=np.float64)
    return (points.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]).reshape(points.shape)


def points_world(obj: bpy.types.Object) -> np.ndarray:
    """The world positions (N, 3) float64 metres of a mesh object's vertices."""
    return point_vectors_world(obj, "position")


def write_point_vectors(obj: bpy.types.Object, name: str, points_m: np.ndarray) -> None:
    """Keep a second set of points (N, 3) world metres on a cloud of N points: a per-point vector attribute.

    Stored in the object's frame like its vertices, so the set moves with the object.
    """
    mesh = obj.data
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) != len(mesh.vertices):
        raise ValueError(f"{len(points)} points for the {len(mesh.vertices)} of {obj.name}")
    # matrix_basis, not matrix_world: a just-made object's world matrix is updated only later
    local = transformed(np.linalg.inv(np.array(obj.matrix_basis, dtype=np.float64)), points)
    attribute = mesh.attributes.get(name) or mesh.attributes.new(name, "FLOAT_VECTOR", "POINT")
    attribute.data.foreach_set("vector", local.astype(np.float32).ravel())


def point_vectors_world(obj: bpy.types.Object, name: str) -> np.ndarray | None:
    """A per-point vector attribute of a mesh object ("position": its vertices) as world (N, 3) float64 metres.

    None when the mesh has no point vector attribute of that name.
    """
    attribute = obj.data.attributes.get(name)
    if attribute is None or attribute.data_type != "FLOAT_VECTOR" or attribute.domain != "POINT":
        return None
    local = np.empty(len(attribute.data) * 3, dtype=np.float32)
    attribute.data.foreach_get("vector", local)
    return transformed(np.array(obj.matrix_world), local.reshape(-1, 3))


def point_attribute(obj: bpy.types.Object, name: str) -> np.ndarray | None:
    """A per-point attribute (N,) of a mesh object, or None when it has none of that name."""
    attribute = obj.data.attributes.get(name)
    if attribute is None:
        return None
    dtype = {"BOOLEAN": bool, "INT": np.int32, "FLOAT": np.float32}[attribute.data_type]
    values = np.empty(len(attribute.data), dtype=dtype)
    attribute.data.foreach_get("value", values)
    return values


def is_point_cloud(obj: bpy.types.Object | None) -> bool:
    """True for a mesh object with vertices and neither edges nor faces."""
    return (obj is not None and obj.type == "MESH" and len(obj.data.vertices) > 0
            and len(obj.data.edges) == 0 and len(obj.data.polygons) == 0)


def skeleton_curve_object(name: str, centers_m: np.ndarray, radii_m: np.ndarray, collection: bpy.types.Collection,
                          radius_reach: np.ndarray | None = None) -> bpy.types.Object:
    """A POLY curve through centres (S, 3) world metres whose point radii are radii_m (S,); bevel depth 1 = metres.

    radius_reach (S,) int, the model's reach of each radius in the same order, is kept on the object where given.
    """
    centers = np.asarray(centers_m, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    if len(radii) != len(centers) or len(centers) < 2:
        raise ValueError(f"a skeleton needs at least 2 centres and a radius each, got {len(centers)} and {len(radii)}")
    origin = np.round(centers.mean(axis=0), 2)
    curve = bpy.data.curves.new(name, "CURVE")
    curve.dimensions = "3D"
    curve.bevel_mode = "ROUND"
    curve.bevel_depth = 1.0  # with it, each point's radius is the tube radius in metres
    curve.bevel_resolution = 4
    curve.use_fill_caps = True
    spline = curve.splines.new("POLY")
    spline.points.add(len(centers) - 1)
    homogeneous = np.column_stack([centers - origin, np.ones(len(centers))])
    spline.points.foreach_set("co", homogeneous.astype(np.float32).ravel())
    spline.points.foreach_set("radius", np.maximum(radii, 0.0).astype(np.float32))
    obj = bpy.data.objects.new(name, curve)
    obj.location = origin
    collection.objects.link(obj)
    if radius_reach is not None:
        obj[CURVE_RADIUS_REACH] = _reach_property(radius_reach, len(centers), obj.name)
    return obj


def write_skeleton_set(obj: bpy.types.Object, name: str, centres_m: np.ndarray, radii_m: np.ndarray,
                       radius_reach: np.ndarray | None = None) -> None:
    """Keep a further skeleton, centres (S, 3) world metres and radii (S,), on an object: a custom property.

    Stored in the object's frame, so it moves with the object; it is not drawn. radius_reach (S,) int, the
    model's reach of each radius (onnx_export.runtime.RADIUS_REACH_OUTPUT), is kept beside it where given.
    """
    centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    if len(radii) != len(centres):
        raise ValueError(f"{len(centres)} centres but {len(radii)} radii for {obj.name}")
    # matrix_basis, not matrix_world: a just-made object's world matrix is updated only later
    local = transformed(np.linalg.inv(np.array(obj.matrix_basis, dtype=np.float64)), centres)
    obj[name] = np.column_stack([local, radii]).ravel().tolist()
    if radius_reach is not None:
        obj[name + RADIUS_REACH_SUFFIX] = _reach_property(radius_reach, len(centres), obj.name)


def _reach_property(radius_reach, centres: int, owner: str) -> list[int]:
    """Radius reaches (S,) as a custom property's list, refused unless there is one per centre."""
    reach = np.asarray(radius_reach).reshape(-1)
    if len(reach) != centres:
        raise ValueError(f"{centres} centres but {len(reach)} radius reaches for {owner}")
    return [int(r) for r in reach]


def _reach_of(obj: bpy.types.Object, key: str) -> np.ndarray | None:
    reach = obj.get(key)
    return None if reach is None else np.asarray(reach, dtype=np.int64)


def skeleton_set_world(obj: bpy.types.Object, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """A skeleton kept by write_skeleton_set: world centres (S, 3) and radii (S,) float64 and its radius reaches (S,)
    int64 (None where none were kept), or None if there is none."""
    if name not in obj:
        return None
    values = np.asarray(obj[name], dtype=np.float64).reshape(-1, 4)
    return (transformed(np.array(obj.matrix_world), values[:, :3]), values[:, 3].copy(),
            _reach_of(obj, name + RADIUS_REACH_SUFFIX))


def curve_radius_reach(obj: bpy.types.Object) -> np.ndarray | None:
    """The radius reaches (S,) int64 kept by skeleton_curve_object, in the curve's point order; None if none were."""
    return _reach_of(obj, CURVE_RADIUS_REACH)


def curve_points_world(obj: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
    """World centres (S, 3) float64 and radii (S,) of a curve object's first spline."""
    points = obj.data.splines[0].points
    co = np.empty(len(points) * 4, dtype=np.float32)
    points.foreach_get("co", co)
    radii = np.empty(len(points), dtype=np.float32)
    points.foreach_get("radius", radii)
    return transformed(np.array(obj.matrix_world), co.reshape(-1, 4)[:, :3]), radii.astype(np.float64)
