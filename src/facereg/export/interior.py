"""Append the inner-mouth surface (:mod:`facereg.registration.interior`) to exported faces.

:func:`with_interior` takes ``write_glb`` keyword arguments of a registered face (its vertices in
the shared topology of a shipped base) and returns them with the mouth bag appended: its vertices
(``weights @ vertices``), triangles, morph-target displacements (``weights @ displacement``, so the
bag follows every target and frame), and its shading: with a texture, two dark-red texels painted
into the texture's empty margin (the shared UV layout leaves 2 % free at each side) and the bag's
UVs pointing at them (lighter near the lips, darker at the back); with vertex colours, the same
colours per vertex. Arguments of a mesh that is not a registered face come back unchanged.
"""

from __future__ import annotations

import numpy as np

#: sRGB of the bag near the lips and at its back.
MOUTH_LIGHT = (118, 42, 46)
MOUTH_DARK = (46, 14, 18)
_TEXELS = ((0.004, 0.004), (0.012, 0.004))   # (u, v) in the layout's empty bottom-left margin


def _topology_for(base_name: str, vertex_count: int, faces):
    from facereg.registration import load_base
    from facereg.registration.subdivide import MAX_LEVELS, subdivide

    base = load_base(base_name)
    for levels in range(MAX_LEVELS + 1):
        topology = subdivide(base, levels)
        if topology.vertex_count > vertex_count:
            return None
        if topology.vertex_count == vertex_count and np.array_equal(topology.faces, faces):
            return base, topology
    return None


def with_interior(arguments: dict, base_name: str | None) -> dict:
    """GLB arguments (see :func:`facereg.export.gltf.write_glb`) with the mouth bag appended.

    Parameters
    ----------
    arguments : dict
        ``vertices`` (n, 3) mm, ``faces`` (m, 3), optional ``morph_targets``, ``uv``/``face_uv``/
        ``texture`` or ``vertex_colors``.
    base_name : str or None
        The registration's base ('base_ibug68', ...); None returns `arguments` unchanged.

    Returns
    -------
    dict, a new one (inputs are not modified).
    """
    if base_name is None:
        return arguments
    from facereg.registration.interior import mouth_bag

    vertices = np.asarray(arguments["vertices"], dtype=np.float64)
    faces = np.asarray(arguments["faces"], dtype=np.int64)
    try:
        found = _topology_for(base_name, len(vertices), faces)
    except Exception:   # not a shipped base: nothing to attach to
        return arguments
    if found is None:
        return arguments
    base, topology = found
    bag = mouth_bag(base, topology.faces, topology.vertex_count)
    if bag is None:
        return arguments
    n = len(vertices)
    result = dict(arguments)
    result["vertices"] = np.vstack([vertices, bag.vertices(vertices)])
    result["faces"] = np.vstack([faces, bag.faces])
    if arguments.get("morph_targets"):
        result["morph_targets"] = {name: np.vstack([np.asarray(d, dtype=np.float64),
                                                    bag.vertices(np.asarray(d, dtype=np.float64))])
                                   for name, d in arguments["morph_targets"].items()}
    deep = bag.depth >= 0.5
    texture = arguments.get("texture")
    if texture is not None and arguments.get("uv") is not None:
        texture = np.array(texture, dtype=np.uint8, copy=True)
        h, w = texture.shape[:2]
        for (u, v), colour in zip(_TEXELS, (MOUTH_LIGHT, MOUTH_DARK)):
            col, row = int(u * w), int((1.0 - v) * h)
            texture[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3] = colour
        uv = np.asarray(arguments["uv"], dtype=np.float64)
        face_uv = arguments.get("face_uv")
        face_uv = faces if face_uv is None else np.asarray(face_uv, dtype=np.int64)
        u0 = len(uv)
        uv = np.vstack([uv, np.array(_TEXELS)])
        corner_vertex = bag.faces
        is_new = corner_vertex >= n
        depth = np.where(is_new, bag.depth[np.maximum(corner_vertex - n, 0)], 0.0)
        bag_uv = np.where(depth >= 0.5, u0 + 1, u0)
        result.update(uv=uv, face_uv=np.vstack([face_uv, bag_uv]), texture=texture)
    elif arguments.get("vertex_colors") is not None:
        colours = np.where(deep[:, None], MOUTH_DARK, MOUTH_LIGHT).astype(np.uint8)
        result["vertex_colors"] = np.vstack([np.asarray(arguments["vertex_colors"], dtype=np.uint8), colours])
    else:
        colours = np.full((n, 3), (205, 190, 180), dtype=np.uint8)
        result["vertex_colors"] = np.vstack([colours, np.where(deep[:, None], MOUTH_DARK, MOUTH_LIGHT)
                                             .astype(np.uint8)])
    return result
