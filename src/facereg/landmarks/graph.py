"""The model graph G_m of the structural matcher (paper Sec. III-A, Fig. 1).

Vertices are the model's landmarks; edges are the structural relations the matcher keeps (paper
eq. 3 compares each landmark's edge vectors with the deformation graph's). The default edge sets
for the two schemes are shipped in ``facereg/data/graph_<scheme>.json`` as pairs of landmark
names, built once by :func:`build_edges` from the iBUG contours plus cross links:

* contour chains: jaw line, each brow, nose bridge and nose base (plus bridge end -> base centre),
  each eye as a closed loop, outer and inner lips as closed loops;
* cross links: the Delaunay triangulation of a frontal projection of a mean face's landmarks,
  pruned of edges longer than 45 mm (they would tie, e.g., the chin to a brow) and of edges between
  the inner and outer lip contours other than their contour neighbours.

Every landmark then has 3-8 edges (iBUG-68: 159 edges, facereg48: 122), so eq. 3 averages over several
directions and one bad neighbour cannot dominate. A user may pass their own edges (pairs of
indices or names) to the matcher instead.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.schemes import IBUG68_NAMES, get_scheme

#: iBUG-68 contour chains (index lists); a trailing `None` closes the loop.
IBUG68_CHAINS: tuple[tuple, ...] = (
    tuple(range(0, 17)),                        # jaw
    tuple(range(17, 22)), tuple(range(22, 27)),  # brows (subject's right, left)
    tuple(range(27, 31)), (30, 33),             # nose bridge, bridge end to base centre
    tuple(range(31, 36)),                        # nose base
    tuple(range(36, 42)) + (None,), tuple(range(42, 48)) + (None,),   # eyes
    tuple(range(48, 60)) + (None,), tuple(range(60, 68)) + (None,),   # outer, inner lips
    (48, 60), (54, 64),                          # mouth corners: outer to inner
)

DEFAULT_MAX_EDGE_MM = 45.0


def chain_edges(chains, ibug_index: ArrayLike) -> NDArray[np.int64]:
    """Edges (e, 2) of the contour chains restricted to the landmarks in `ibug_index` (k,).

    A chain skips landmarks the scheme lacks (facereg48 keeps every other jaw point, so its jaw
    chain links jaw_00 - jaw_02 - ...).
    """
    position = {int(ibug): i for i, ibug in enumerate(ibug_index)}
    edges = []
    for chain in chains:
        closed = chain[-1] is None
        members = [position[c] for c in chain if c is not None and c in position]
        pairs = list(zip(members[:-1], members[1:]))
        if closed and len(members) > 2:
            pairs.append((members[-1], members[0]))
        edges += pairs
    return _unique_edges(np.array(edges, dtype=np.int64).reshape(-1, 2))


def build_edges(positions: ArrayLike, ibug_index: ArrayLike, *, max_edge_mm: float = DEFAULT_MAX_EDGE_MM
                ) -> NDArray[np.int64]:
    """Contour chains plus pruned Delaunay cross links for one scheme (see the module docstring).

    Parameters
    ----------
    positions : (k, 3) float
        A frontal face's landmarks in mm (x right, y up, z toward the viewer), one per scheme point.
    ibug_index : (k,) int
        iBUG-68 index of each point.
    max_edge_mm : float
        Cross links longer than this (in the frontal projection) are dropped.
    """
    from scipy.spatial import Delaunay

    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    ibug_index = np.asarray(ibug_index, dtype=np.int64)
    chains = chain_edges(IBUG68_CHAINS, ibug_index)
    triangles = Delaunay(positions[:, :2]).simplices
    cross = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    cross = _unique_edges(cross)
    length = np.linalg.norm(positions[cross[:, 0], :2] - positions[cross[:, 1], :2], axis=1)
    inner = ibug_index >= 60
    outer = (ibug_index >= 48) & (ibug_index < 60)
    lip_mix = (inner[cross[:, 0]] & outer[cross[:, 1]]) | (outer[cross[:, 0]] & inner[cross[:, 1]])
    cross = cross[(length <= max_edge_mm) & ~lip_mix]
    return _unique_edges(np.concatenate([chains, cross]))


def _unique_edges(edges: NDArray) -> NDArray[np.int64]:
    edges = np.sort(np.asarray(edges, dtype=np.int64).reshape(-1, 2), axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    return np.unique(edges, axis=0)


@lru_cache(maxsize=None)
def _default_edge_names(scheme: str) -> tuple[tuple[str, str], ...]:
    text = resources.files("facereg").joinpath("data", f"graph_{scheme}.json").read_text(encoding="utf-8")
    data = json.loads(text)
    return tuple((str(a), str(b)) for a, b in data["edges"])


def default_edges(scheme: str) -> NDArray[np.int64]:
    """The shipped edge set (e, 2) of `scheme` ('ibug68' or 'facereg48'), as indices into its names."""
    names = get_scheme(scheme).names
    return edges_from_names(_default_edge_names(scheme), names)


def edges_from_names(pairs, names) -> NDArray[np.int64]:
    """Index pairs (e, 2) from pairs of landmark names; pairs naming absent landmarks are dropped."""
    position = {name: i for i, name in enumerate(names)}
    edges = [(position[a], position[b]) for a, b in pairs if a in position and b in position]
    return _unique_edges(np.array(edges, dtype=np.int64).reshape(-1, 2))


def graph_edges(names, *, edges=None) -> NDArray[np.int64]:
    """Edges (e, 2) for landmarks called `names`.

    `edges` may be index pairs or name pairs; when omitted, the shipped graph of the scheme the
    names belong to is used: iBUG-68 edges restricted to the names present (any subset of the
    iBUG-68 names works, e.g. facereg48 or a partial set). Other names need explicit edges.
    """
    names = tuple(names)
    if edges is not None:
        edges = list(edges)
        if edges and isinstance(edges[0][0], str):
            return edges_from_names(edges, names)
        result = _unique_edges(np.asarray(edges, dtype=np.int64))
        if result.size and (result.min() < 0 or result.max() >= len(names)):
            raise ValueError(f"edges index out of range [0, {len(names)})")
        return result
    for scheme in ("ibug68", "facereg48"):
        if names == get_scheme(scheme).names:
            return default_edges(scheme)
    if set(names) <= set(IBUG68_NAMES):
        return edges_from_names(_default_edge_names("ibug68"), names)
    raise ValueError("landmarks of a custom scheme need explicit edges")


def neighbor_lists(edges: ArrayLike, count: int) -> list[NDArray[np.int64]]:
    """Neighbours of each of `count` graph vertices, as a list of index arrays."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    both = np.concatenate([edges, edges[:, ::-1]])
    order = np.argsort(both[:, 0], kind="stable")
    both = both[order]
    splits = np.searchsorted(both[:, 0], np.arange(count + 1))
    return [both[splits[i]:splits[i + 1], 1] for i in range(count)]


def write_default_graphs(reference, directory) -> list:
    """Build and write graph_ibug68.json and graph_facereg48.json from a frontal reference face.

    Development helper (how the shipped files were made): `reference` is a Landmarks object in
    iBUG-68 order, frontal, mm (the menpo3d template's landmarks were used).
    """
    from pathlib import Path

    written = []
    for scheme_name in ("ibug68", "facereg48"):
        scheme = get_scheme(scheme_name)
        positions = reference.positions[list(scheme.ibug_index)]
        edges = build_edges(positions, scheme.ibug_index)
        data = {"scheme": scheme_name, "edges": [[scheme.names[a], scheme.names[b]] for a, b in edges]}
        path = Path(directory) / f"graph_{scheme_name}.json"
        lines = ",\n".join(f"  {json.dumps(pair)}" for pair in data["edges"])
        path.write_text(f'{{"scheme": "{scheme_name}", "edges": [\n{lines}\n]}}\n', encoding="utf-8")
        written.append(path)
    return written
