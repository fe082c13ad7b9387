"""ICT-FaceKit "Face Model Light": loader, part ranges, landmarks and linear instances, in mm.

The model (github.com/ICT-VGL/ICT-FaceKit, MIT licence) is 158 OBJ files on one shared topology:
the generic neutral mesh, 100 identity PCA modes and 57 expression shapes (53 ARKit-style ones named
in ``vertex_indices.json``, plus ``PupilDilate_L/_R`` and ``cheekRaiser_L/_R``). Every file is an
absolute mesh; a mode is its difference from the neutral, and an instance is

    neutral + sum_i w_id[i] * identity_i + sum_j w_ex[j] * expression_j

(plain linear, as in the reference ``Scripts/ict_face_model.py``). Identity weights are standard
normal (the modes are PCA components already scaled by their standard deviation); expression
weights are ARKit-style in [0, 1]. Facts used here were measured on the data and are listed in
``../shared/data/ict-facekit/NOTES.md``.

Frame: +y up, +z forward (the nose tip has the largest z), +x the subject's **left** (``_L`` shapes
and the left eyeball are at x > 0). The files are in centimetres; everything here is millimetres.

The first :func:`load_ict` parses the OBJs (about 5 s from the ``.tar.xz``) and writes a compact
binary cache under ``cache_dir()/ict/``; later loads memory-map it (a few tens of milliseconds).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import lzma
import os
import shutil
import tarfile
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.errors import InputFileError
from facereg.io.obj import read_obj
from facereg.mesh import FaceMesh
from facereg.paths import cache_dir, shared_dir
from facereg.schemes import FACEREG48_IBUG
from facereg.units import MM_PER_UNIT

VERTEX_COUNT = 26719
POLYGON_COUNT = 26384
TRIANGLE_COUNT = 52220
IDENTITY_COUNT = 100
#: Shapes in the folder but not in ``vertex_indices.json``; appended after the 53 config names.
EXTRA_EXPRESSIONS = ("PupilDilate_L", "PupilDilate_R", "cheekRaiser_L", "cheekRaiser_R")
_SOURCE_UNIT = "cm"   # not stated upstream; measured (outer eye corners 8.92, jaw width 14.73)
_CACHE_FORMAT = 1     # bump when the cached arrays change meaning

# (vertex range, polygon range) per part, half-open [start, stop). The README writes them inclusive
# ([0:9408] = 9409 vertices); polygon ranges were checked against the OBJ's usemtl blocks.
_PARTS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "face": ((0, 9409), (0, 9230)),
    "narrow_face": ((0, 6706), (0, 6560)),              # subset of "face"
    "head_neck": ((9409, 11248), (9230, 11144)),
    "mouth_socket": ((11248, 13294), (11144, 13226)),
    "eye_socket_left": ((13294, 13678), (13226, 13630)),
    "eye_socket_right": ((13678, 14062), (13630, 14034)),
    "gums_tongue": ((14062, 17039), (14034, 17006)),
    "teeth": ((17039, 21451), (17006, 21496)),
    "eyeball_left": ((21451, 23021), (21496, 23094)),
    "sclera_left": ((21451, 22221), (21496, 22296)),     # subset of "eyeball_left"
    "iris_left": ((22221, 23021), (22296, 23094)),
    "eyeball_right": ((23021, 24591), (23094, 24692)),
    "sclera_right": ((23021, 23791), (23094, 23894)),
    "iris_right": ((23791, 24591), (23894, 24692)),
    "lacrimal_left": ((24591, 24795), (24692, 24855)),
    "lacrimal_right": ((24795, 24999), (24855, 25018)),
    "eye_blend_left": ((24999, 25023), (25018, 25033)),
    "eye_blend_right": ((25023, 25047), (25033, 25048)),
    "eye_occlusion_left": ((25047, 25199), (25048, 25176)),
    "eye_occlusion_right": ((25199, 25351), (25176, 25304)),
    "eyelashes_left": ((25351, 26035), (25304, 25844)),
    "eyelashes_right": ((26035, 26719), (25844, 26384)),
}
#: Vertex range [start, stop) of each part (README "Face Model Topology" table, 0-based).
PART_VERTEX_RANGES: Mapping[str, tuple[int, int]] = MappingProxyType({k: v for k, (v, _) in _PARTS.items()})
#: Polygon (OBJ ``f`` line) range [start, stop) of each part.
PART_POLYGON_RANGES: Mapping[str, tuple[int, int]] = MappingProxyType({k: p for k, (_, p) in _PARTS.items()})
#: Names that stand for several parts. "skin" is what a scanner sees of a closed-mouth face.
PART_GROUPS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "skin": ("face", "head_neck"),
    "eyeballs": ("eyeball_left", "eyeball_right"),
    "eye_sockets": ("eye_socket_left", "eye_socket_right"),
    "mouth_interior": ("mouth_socket", "gums_tongue", "teeth"),
    "lacrimal": ("lacrimal_left", "lacrimal_right"),
    "eye_blend": ("eye_blend_left", "eye_blend_right"),
    "eye_occlusion": ("eye_occlusion_left", "eye_occlusion_right"),
    "eyelashes": ("eyelashes_left", "eyelashes_right"),
    "scan": ("face", "head_neck", "eyeball_left", "eyeball_right"),   # skin + eyeballs
})

#: The README's "Multi-PIE 68" landmark vertices, iBUG order 0..67 (same as vertex_indices.json).
LANDMARK_VERTICES_MULTIPIE = (
    1225, 1888, 1052, 367, 1719, 1722, 2199, 1447, 966, 3661, 4390, 3927, 3924, 2608, 3272, 4088,
    3443, 268, 493, 1914, 2044, 1401, 3615, 4240, 4114, 2734, 2509, 978, 4527, 4942, 4857, 1140,
    2075, 1147, 4269, 3360, 1507, 1542, 1537, 1528, 1518, 1511, 3742, 3751, 3756, 3721, 3725, 3732,
    5708, 5695, 2081, 0, 4275, 6200, 6213, 6346, 6461, 5518, 5957, 5841, 5702, 5711, 5533, 6216,
    6207, 6470, 5517, 5966)
# The README's 3D jawlines: Multi-PIE's jaw points follow the 2D silhouette; these follow the jaw
# bone on the surface, which is what a 3D scan's landmarks mean.
_JAW_RIGHT_3D = (1278, 1272, 12, 1834, 243, 781, 2199, 1447)    # replace iBUG 0-7
_JAW_LEFT_3D = (3661, 4390, 3022, 2484, 4036, 2253, 3490, 3496)  # replace iBUG 9-16
#: The README's 17-point "extended" jawlines (supersets of the 3D jawlines), chin side last/first.
JAWLINE_EXTENDED_RIGHT = (1280, 1278, 1275, 1272, 1248, 12, 820, 1834, 1902, 243, 844, 781, 1673,
                          2199, 801, 1447, 800)
JAWLINE_EXTENDED_LEFT = (3041, 3661, 3042, 4390, 3880, 3022, 3085, 2484, 4102, 4036, 3061, 2253,
                         3466, 3490, 3493, 3496, 3498)
#: facereg's default 48-point scheme as iBUG-68 indices: jaw 0,2,..,16; brows 17-26;
#: nose 27,30,31,33,35; eyes 36-47; outer lips 48-59.
IBUG48_FROM_IBUG68 = FACEREG48_IBUG   # the one definition lives in facereg.schemes

#: The README's FACS action unit -> expression shapes table (add the shapes at equal weight).
#: AU30 (jaw sideways) has a left and a right entry; the README's spelling of each AU is in FACS_NAMES.
FACS_TO_SHAPES: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "AU1": ("browInnerUp_L", "browInnerUp_R"),
    "AU2": ("browOuterUp_L", "browOuterUp_R"),
    "AU4": ("browDown_L", "browDown_R"),
    "AU5": ("eyeWide_L", "eyeWide_R"),
    "AU6": ("cheekSquint_L", "cheekSquint_R"),
    "AU7": ("eyeSquint_L", "eyeSquint_R"),
    "AU9": ("noseSneer_L", "noseSneer_R"),
    "AU10": ("mouthShrugUpper",),
    "AU11": ("mouthUpperUp_L", "mouthUpperUp_R"),
    "AU12": ("mouthSmile_L", "mouthSmile_R"),
    "AU14": ("mouthDimple_L", "mouthDimple_R"),
    "AU15": ("mouthFrown_L", "mouthFrown_R"),
    "AU16": ("mouthLowerDown_L", "mouthLowerDown_R"),
    "AU17": ("mouthShrugLower",),
    "AU18": ("mouthPucker",),
    "AU20": ("mouthStretch_L", "mouthStretch_R"),
    "AU22": ("mouthFunnel",),
    "AU24": ("mouthPress_L", "mouthPress_R"),
    "AU27": ("jawOpen",),
    "AU28": ("mouthRollLower", "mouthRollUpper"),
    "AU29": ("jawForward",),
    "AU30L": ("jawLeft",),
    "AU30R": ("jawRight",),
    "AU33": ("cheekPuff_L", "cheekPuff_R"),
    "AU45": ("eyeBlink_L", "eyeBlink_R"),
    "AU61": ("eyeLookOut_L", "eyeLookIn_R"),
    "AU62": ("eyeLookOut_R", "eyeLookIn_L"),
    "AU63": ("eyeLookUp_L", "eyeLookUp_R"),
    "AU64": ("eyeLookDown_L", "eyeLookDown_R"),
})
FACS_NAMES: Mapping[str, str] = MappingProxyType({
    "AU1": "Inner brow raiser", "AU2": "Outer brow raiser", "AU4": "Brow lowerer",
    "AU5": "Upper lid raiser", "AU6": "Cheek raiser", "AU7": "Lid tightener", "AU9": "Nose wrinkler",
    "AU10": "Upper lip raiser", "AU11": "Nasolabial deepener", "AU12": "Lip corner puller",
    "AU14": "Dimpler", "AU15": "Lip corner depressor", "AU16": "Lower lip depressor",
    "AU17": "Chin raiser", "AU18": "Lip pucker", "AU20": "Lip stretcher", "AU22": "Lip funneler",
    "AU24": "Lip pressor", "AU27": "Mouth stretch", "AU28": "Lip suck", "AU29": "Jaw thrust",
    "AU30L": "Jaw sideways (left)", "AU30R": "Jaw sideways (right)", "AU33": "Cheek blow",
    "AU45": "Blink", "AU61": "Eyes turn left", "AU62": "Eyes turn right", "AU63": "Eyes up",
    "AU64": "Eyes down",
})

_MODEL_DIR = "FaceXModel"
_CONFIG = "vertex_indices.json"
_NEUTRAL = "generic_neutral_mesh.obj"


def _frozen(array: ArrayLike, dtype=None) -> NDArray:
    out = np.asarray(array, dtype=dtype)
    if out.flags.writeable:
        out = np.array(out, order="C")   # copy so nobody else holds a writeable alias
        out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)   # eq=False: == on arrays is ambiguous
class IctModel:
    """The ICT-FaceKit Face Model Light in millimetres (all arrays read-only).

    Attributes
    ----------
    neutral : (26719, 3) float64
        The generic neutral mesh, mm.
    faces : (52220, 3) int64
        Triangles: the OBJ's 25,836 quads and 548 triangles, fan-triangulated in file order.
    face_polygon : (52220,) int64
        The OBJ polygon (``f`` line, 0-based) each triangle comes from.
    polygons : (26384, 4) int64
        The original polygons (quads; triangles padded with -1), for quad exports.
    uv : (28911, 2) float64
        Texture coordinates, v up, UDIM-like tiles (face u in [0, 1], back of head [1, 2], ...).
    face_uv : (52220, 3) int64
        Per-corner `uv` index of each triangle (UV seams kept).
    identity_modes : (100, 26719, 3) float32
        Identity deltas in mm for unit weight; weights are standard normal, mode 0 the largest.
    expression_names : tuple of str
        The 53 names of ``vertex_indices.json["expressions"]`` in config order, then
        :data:`EXTRA_EXPRESSIONS` (57 in all).
    expression_deltas : (57, 26719, 3) float32
        Expression deltas in mm for weight 1, in `expression_names` order.
    fitting_vertices, rigid_vertices, lap_rigid_vertices : (k,) int64
        ``idx_to_fitting_verts`` (7,801, all in the face area), ``idx_to_rigid_verts`` (1,487,
        head/neck and sockets) and ``idx_to_lap_rigid_verts`` (18,175) from the config.
    rigid_landmarks : (9,) int64
        ``idx_to_rigid_landmark_idx``: iBUG-68 indices (not vertices) of jaw ends, eye corners,
        nose bridge and base, for a rigid pre-alignment.
    source : str
        Where the model was loaded from.
    """

    neutral: NDArray[np.float64]
    faces: NDArray[np.int64]
    face_polygon: NDArray[np.int64]
    polygons: NDArray[np.int64]
    uv: NDArray[np.float64]
    face_uv: NDArray[np.int64]
    identity_modes: NDArray[np.float32]
    expression_names: tuple[str, ...]
    expression_deltas: NDArray[np.float32]
    fitting_vertices: NDArray[np.int64]
    rigid_vertices: NDArray[np.int64]
    lap_rigid_vertices: NDArray[np.int64]
    rigid_landmarks: NDArray[np.int64]
    source: str = ""

    def __post_init__(self):
        for name, dtype in (("neutral", np.float64), ("faces", np.int64), ("face_polygon", np.int64),
                            ("polygons", np.int64), ("uv", np.float64), ("face_uv", np.int64),
                            ("identity_modes", np.float32), ("expression_deltas", np.float32),
                            ("fitting_vertices", np.int64), ("rigid_vertices", np.int64),
                            ("lap_rigid_vertices", np.int64), ("rigid_landmarks", np.int64)):
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype))
        object.__setattr__(self, "expression_names", tuple(self.expression_names))
        n = len(self.neutral)
        if self.identity_modes.shape[1:] != (n, 3) or self.expression_deltas.shape != (
                len(self.expression_names), n, 3):
            raise ValueError("identity_modes / expression_deltas do not match neutral and names")
        if self.faces.shape != self.face_uv.shape or len(self.face_polygon) != len(self.faces):
            raise ValueError("faces, face_uv and face_polygon must have one row per triangle")
        object.__setattr__(self, "_expression_index",
                           {name: i for i, name in enumerate(self.expression_names)})

    def __repr__(self) -> str:
        return (f"IctModel({self.vertex_count} vertices, {len(self.faces)} triangles, "
                f"{self.identity_count} identity modes, {self.expression_count} expressions, "
                f"source={self.source!r})")

    # ----- sizes --------------------------------------------------------------------------------
    @property
    def vertex_count(self) -> int:
        return len(self.neutral)

    @property
    def identity_count(self) -> int:
        return len(self.identity_modes)

    @property
    def expression_count(self) -> int:
        return len(self.expression_names)

    @property
    def config_expression_names(self) -> tuple[str, ...]:
        """The 53 ARKit-style names of ``vertex_indices.json`` (the reference loader's set)."""
        return tuple(n for n in self.expression_names if n not in EXTRA_EXPRESSIONS)

    # ----- parts ------------------------------------------------------------------------------
    @staticmethod
    def part_names(parts: str | Iterable[str]) -> tuple[str, ...]:
        """Expand part and group names (:data:`PART_GROUPS`) into part names; unknown -> ValueError."""
        names = (parts,) if isinstance(parts, str) else tuple(parts)
        out: list[str] = []
        for name in names:
            members = PART_GROUPS.get(name, (name,))
            for member in members:
                if member not in _PARTS:
                    raise ValueError(f"unknown ICT part {member!r}; use one of "
                                     f"{sorted(_PARTS) + sorted(PART_GROUPS)}")
                if member not in out:
                    out.append(member)
        return tuple(out)

    def part_vertex_mask(self, parts: str | Iterable[str]) -> NDArray[np.bool_]:
        """(26719,) True on the vertices of the given parts (their README vertex ranges)."""
        mask = np.zeros(self.vertex_count, dtype=bool)
        for name in self.part_names(parts):
            start, stop = PART_VERTEX_RANGES[name]
            mask[start:stop] = True
        return mask

    def part_face_mask(self, parts: str | Iterable[str]) -> NDArray[np.bool_]:
        """(52220,) True on the triangles of the given parts (their README polygon ranges).

        A part's triangles may use vertices of another part: the head/neck and socket polygons
        share the face area's border vertices.
        """
        polygon_mask = np.zeros(len(self.polygons), dtype=bool)
        for name in self.part_names(parts):
            start, stop = PART_POLYGON_RANGES[name]
            polygon_mask[start:stop] = True
        return polygon_mask[self.face_polygon]

    def part_vertex_index(self, parts: str | Iterable[str]) -> NDArray[np.int64]:
        """(k,) sorted model vertex indices used by the parts' triangles.

        Row i of ``instance_mesh(parts=parts)``'s vertices is model vertex ``part_vertex_index[i]``.
        Parts that include "face" keep vertices 0..9408 (so the landmark indices) unchanged.
        """
        return np.unique(self.faces[self.part_face_mask(parts)])

    # ----- landmarks ----------------------------------------------------------------------------
    def landmark_vertices(self, *, jawline: str = "multipie", scheme: str = "ibug68") -> NDArray[np.int64]:
        """Model vertex index of each landmark, in iBUG order.

        Parameters
        ----------
        jawline : {"multipie", "3d"}
            "multipie": the README's Multi-PIE 68 list (jaw points on the 2D silhouette of a frontal
            view); "3d": iBUG 0-7 and 9-16 replaced by the README's right and left jawlines,
            which follow the jaw on the surface.
        scheme : {"ibug68", "ibug48"}
            All 68 points, or facereg's 48-point subset (:data:`IBUG48_FROM_IBUG68`).

        Returns
        -------
        (68,) or (48,) int64
        """
        if jawline not in ("multipie", "3d"):
            raise ValueError(f"jawline must be 'multipie' or '3d', got {jawline!r}")
        index = np.array(LANDMARK_VERTICES_MULTIPIE, dtype=np.int64)
        if jawline == "3d":
            index[0:8] = _JAW_RIGHT_3D
            index[9:17] = _JAW_LEFT_3D
        if scheme == "ibug48":
            return index[list(IBUG48_FROM_IBUG68)]
        if scheme != "ibug68":
            raise ValueError(f"scheme must be 'ibug68' or 'ibug48', got {scheme!r}")
        return index

    # ----- instances ----------------------------------------------------------------------------
    def expression_index(self, name: str) -> int:
        """Row of `expression_deltas` for an expression name; unknown -> ValueError listing them."""
        try:
            return self._expression_index[name]
        except KeyError:
            raise ValueError(f"unknown ICT expression {name!r}; use one of "
                             f"{list(self.expression_names)}") from None

    def expression_weight_vector(
            self, expression_weights: Mapping[str, float] | ArrayLike | None) -> NDArray[np.float64]:
        """(57,) weights from a name -> weight mapping, a (57,) vector or a (53,) config-order one."""
        out = np.zeros(self.expression_count)
        if expression_weights is None:
            return out
        if isinstance(expression_weights, Mapping):
            for name, weight in expression_weights.items():
                out[self.expression_index(name)] += float(weight)
            return out
        weights = np.asarray(expression_weights, dtype=np.float64).ravel()
        config = self.config_expression_names
        if len(weights) == self.expression_count:
            return weights.copy()
        if len(weights) == len(config):   # e.g. the sample coefficient file's 53 values
            out[[self._expression_index[n] for n in config]] = weights
            return out
        raise ValueError(f"expression_weights must have {self.expression_count} or {len(config)} "
                         f"values, got {len(weights)}")

    def instance(self, identity_weights: ArrayLike | None = None,
                 expression_weights: Mapping[str, float] | ArrayLike | None = None) -> NDArray[np.float64]:
        """Vertex positions of the model for the given weights.

        Parameters
        ----------
        identity_weights : (k,) float, k <= 100, optional
            Weights of the first k identity modes (standard normal for a random face); zeros if None.
        expression_weights : mapping name -> float, or (57,) / (53,) float, optional
            ARKit-style weights (1 = the full shape); a (53,) vector is in config order.

        Returns
        -------
        (26719, 3) float64
            neutral + identity_modes^T w_id + expression_deltas^T w_ex, in mm.
        """
        vertices = np.array(self.neutral, dtype=np.float64)
        for weights, modes in ((self._identity_vector(identity_weights), self.identity_modes),
                               (self.expression_weight_vector(expression_weights), self.expression_deltas)):
            used = np.flatnonzero(weights)   # sparse weights: touch only the modes in use
            if len(used):
                vertices += np.tensordot(weights[used], modes[used], axes=1)
        return vertices

    def _identity_vector(self, identity_weights: ArrayLike | None) -> NDArray[np.float64]:
        out = np.zeros(self.identity_count)
        if identity_weights is not None:
            weights = np.asarray(identity_weights, dtype=np.float64).ravel()
            if len(weights) > self.identity_count:
                raise ValueError(f"identity_weights must have at most {self.identity_count} values, "
                                 f"got {len(weights)}")
            if not np.isfinite(weights).all():
                raise ValueError("identity_weights contains NaN or infinite values")
            out[:len(weights)] = weights
        return out

    def instance_mesh(self, identity_weights: ArrayLike | None = None,
                      expression_weights: Mapping[str, float] | ArrayLike | None = None, *,
                      parts: str | Iterable[str] | None = None, compact: bool = True) -> FaceMesh:
        """The instance as a FaceMesh (mm, UVs kept, no texture).

        Parameters
        ----------
        parts : part or group name(s), optional
            Keep only these parts' triangles (e.g. "scan" = skin + eyeballs); all if None.
        compact : bool
            With `parts`, drop the vertices and UVs no kept triangle uses; the kept vertices are
            :meth:`part_vertex_index` in order. False keeps every vertex, so indices stay model ones.
        """
        vertices = self.instance(identity_weights, expression_weights)
        faces, face_uv, uv = self.faces, self.face_uv, self.uv
        if parts is not None:
            mask = self.part_face_mask(parts)
            faces, face_uv = faces[mask], face_uv[mask]
            if compact:
                kept, faces = np.unique(faces, return_inverse=True)
                kept_uv, face_uv = np.unique(face_uv, return_inverse=True)
                vertices, uv = vertices[kept], uv[kept_uv]
                faces, face_uv = faces.reshape(-1, 3), face_uv.reshape(-1, 3)
        return FaceMesh(vertices=vertices, faces=faces, uv=uv, face_uv=face_uv,
                        source_unit=_SOURCE_UNIT, name="ICT-FaceKit")

    def random_identity_weights(self, rng: np.random.Generator | int | None = None, *,
                                scale: float = 1.0, count: int | None = None) -> NDArray[np.float64]:
        """(count,) i.i.d. N(0, scale^2) identity weights, as the reference ``randomize_identity``."""
        rng = np.random.default_rng(rng)
        return rng.normal(0.0, scale, size=self.identity_count if count is None else count)


# ----- reading the OBJ files ---------------------------------------------------------------------
class _Source:
    """Uniform access to the model files in a folder or a .tar.xz archive."""

    def __init__(self, path: Path):
        self.path = path
        self.is_archive = path.is_file()
        if self.is_archive:
            if not tarfile.is_tarfile(path):
                raise InputFileError("not a tar archive; pass FaceXModel.tar.xz or a clone of "
                                     "github.com/ICT-VGL/ICT-FaceKit", path=path)
            self.folder = None
        else:
            folder = path / _MODEL_DIR if (path / _MODEL_DIR).is_dir() else path
            if not (folder / _NEUTRAL).is_file():
                raise InputFileError(f"no {_MODEL_DIR}/{_NEUTRAL} here; pass a clone of "
                                     f"github.com/ICT-VGL/ICT-FaceKit, its {_MODEL_DIR} folder or "
                                     f"FaceXModel.tar.xz", path=path)
            self.folder = folder

    def fingerprint(self) -> str:
        """Hash of the source's path, size and modification time (the cache key)."""
        files = [self.path] if self.is_archive else [self.folder, self.folder / _NEUTRAL,
                                                     self.folder / _CONFIG]
        parts = [str(self.path.resolve()), str(_CACHE_FORMAT)]
        for file in files:
            with contextlib.suppress(OSError):
                stat = file.stat()
                parts += [str(stat.st_size), str(stat.st_mtime_ns)]
        return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]

    def files(self) -> Iterator[tuple[str, bytes]]:
        """(file name, bytes) of every file of FaceXModel/, streamed (archives are not extracted)."""
        if not self.is_archive:
            for file in sorted(self.folder.iterdir()):
                if file.is_file():
                    yield file.name, file.read_bytes()
            return
        try:
            with tarfile.open(self.path, mode="r:*") as archive:
                for member in archive:
                    if member.isfile() and member.name.split("/")[-2:-1] == [_MODEL_DIR]:
                        yield member.name.rsplit("/", 1)[-1], archive.extractfile(member).read()
        except (tarfile.TarError, lzma.LZMAError, EOFError, OSError) as exc:
            raise InputFileError(f"cannot read the archive ({exc}); is it truncated? Re-copy "
                                 f"FaceXModel.tar.xz", path=self.path) from None


def _vertex_block(data: bytes, *, name: str, path: Path) -> NDArray[np.float64]:
    """(26719, 3) positions from one OBJ's ``v`` lines, which come in one block before the ``vt``s."""
    start, stop = data.find(b"\nv "), data.find(b"\nvt ")
    if start < 0 or stop < start:
        raise InputFileError(f"{name}: no vertex block found (corrupt OBJ?)", path=path)
    try:
        # Splitting bytes then one float conversion: ~10 ms per 2.6 MB file, versus ~1 s for loadtxt.
        values = np.array(data[start:stop].replace(b"v ", b" ").split(), dtype=np.float64)
    except ValueError:
        raise InputFileError(f"{name}: unreadable vertex line (corrupt OBJ?)", path=path) from None
    if values.size != VERTEX_COUNT * 3:
        raise InputFileError(f"{name}: {values.size / 3:g} vertices, expected {VERTEX_COUNT} "
                             f"(corrupt or truncated OBJ?)", path=path)
    return values.reshape(VERTEX_COUNT, 3)


def _topology(data: bytes, *, path: Path) -> dict:
    """Triangles, UVs, triangle -> polygon map and quads from the neutral OBJ's bytes."""
    with tempfile.TemporaryDirectory(prefix="facereg-ict-") as tmp:
        obj_path = Path(tmp) / _NEUTRAL
        obj_path.write_bytes(data)
        arrays = read_obj(obj_path, load_texture=False)
    corner_counts = np.array([line.count(b" ") for line in data.splitlines() if line.startswith(b"f ")])
    if len(corner_counts) != POLYGON_COUNT or arrays["faces"].shape != (TRIANGLE_COUNT, 3):
        raise InputFileError(f"{_NEUTRAL}: {len(corner_counts)} polygons / {len(arrays['faces'])} "
                             f"triangles, expected {POLYGON_COUNT} / {TRIANGLE_COUNT}", path=path)
    triangles_per_polygon = corner_counts - 2
    face_polygon = np.repeat(np.arange(len(corner_counts)), triangles_per_polygon)
    # read_obj fans each polygon as (0,1,2), (0,2,3) in file order: the quad is tri0 + tri1's last corner.
    first = np.concatenate([[0], np.cumsum(triangles_per_polygon)[:-1]])
    faces = arrays["faces"]
    polygons = np.full((len(corner_counts), 4), -1, dtype=np.int64)
    polygons[:, :3] = faces[first]
    quad = corner_counts == 4
    polygons[quad, 3] = faces[first[quad] + 1, 2]
    return {"faces": faces, "uv": arrays["uv"], "face_uv": arrays["face_uv"],
            "face_polygon": face_polygon, "polygons": polygons}


def _parse(source: _Source) -> dict:
    """All arrays of the model from the source files (the slow path, run once per source)."""
    meshes: dict[str, NDArray[np.float64]] = {}
    config = neutral_bytes = None
    for name, data in source.files():
        if name == _CONFIG:
            config = json.loads(data)
        elif name == _NEUTRAL:
            neutral_bytes = data
            meshes[name[:-4]] = _vertex_block(data, name=name, path=source.path)
        elif name.endswith(".obj"):
            meshes[name[:-4]] = _vertex_block(data, name=name, path=source.path)
    if config is None or neutral_bytes is None:
        missing = _CONFIG if config is None else _NEUTRAL
        raise InputFileError(f"{_MODEL_DIR}/{missing} is missing; is this the ICT-FaceKit model?",
                             path=source.path)
    identity_names = [f"identity{i:03d}" for i in range(IDENTITY_COUNT)]
    expression_names = list(config["expressions"]) + [n for n in EXTRA_EXPRESSIONS if n in meshes]
    missing = [n for n in identity_names + expression_names if n not in meshes]
    if missing:
        raise InputFileError(f"{len(missing)} model files missing, e.g. {missing[0]}.obj; "
                             f"re-copy the complete {_MODEL_DIR} folder", path=source.path)
    scale = MM_PER_UNIT[_SOURCE_UNIT]
    neutral_cm = meshes["generic_neutral_mesh"]
    # Deltas are taken in cm float64 before scaling, so a weight-0 instance is the neutral exactly.
    identity = np.stack([(meshes[n] - neutral_cm) * scale for n in identity_names]).astype(np.float32)
    expressions = np.stack([(meshes[n] - neutral_cm) * scale for n in expression_names]).astype(np.float32)
    arrays = _topology(neutral_bytes, path=source.path)
    arrays.update(
        neutral=neutral_cm * scale, identity_modes=identity, expression_deltas=expressions,
        fitting_vertices=np.asarray(config["idx_to_fitting_verts"], dtype=np.int64),
        rigid_vertices=np.asarray(config["idx_to_rigid_verts"], dtype=np.int64),
        lap_rigid_vertices=np.asarray(config["idx_to_lap_rigid_verts"], dtype=np.int64),
        rigid_landmarks=np.asarray(config["idx_to_rigid_landmark_idx"], dtype=np.int64))
    landmarks = [int(i) for i in config.get("idx_to_landmark_verts", LANDMARK_VERTICES_MULTIPIE)]
    if tuple(landmarks) != LANDMARK_VERTICES_MULTIPIE:
        raise InputFileError(f"{_CONFIG}: the 68 landmark vertices differ from the README's "
                             f"Multi-PIE list; unsupported model version", path=source.path)
    return {"arrays": arrays, "expression_names": expression_names}


# ----- cache -------------------------------------------------------------------------------------
_BIG = ("identity_modes", "expression_deltas")   # memory-mapped on load


def _write_cache(folder: Path, parsed: dict, *, source: Path) -> None:
    """Write the arrays as .npy files into a temp folder, then rename it into place atomically."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    try:
        for name, array in parsed["arrays"].items():
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(array))
        (tmp / "meta.json").write_text(json.dumps({
            "format": _CACHE_FORMAT, "source": str(source),
            "expression_names": parsed["expression_names"]}, indent=1))
        try:
            os.replace(tmp, folder)
        except OSError:   # another process finished first: its copy is as good as ours
            if not (folder / "meta.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read_cache(folder: Path) -> dict | None:
    try:
        meta = json.loads((folder / "meta.json").read_text())
        if meta.get("format") != _CACHE_FORMAT:
            return None
        arrays = {}
        for file in folder.glob("*.npy"):
            name = file.stem
            arrays[name] = np.asarray(np.load(file, mmap_mode="r" if name in _BIG else None))
        return {"arrays": arrays, "expression_names": meta["expression_names"]}
    except (OSError, ValueError, KeyError):   # absent or damaged: rebuild
        return None


def _model(parsed: dict, source: Path) -> IctModel:
    return IctModel(expression_names=tuple(parsed["expression_names"]), source=str(source),
                    **parsed["arrays"])


def default_ict_source() -> Path:
    """:func:`facereg.paths.find_data` of 'ict': ``shared_dir()/data/ict-facekit/FaceXModel.tar.xz``,
    else the ``FaceXModel/`` files ``facereg data ict`` fetched into ``cache_dir()/ict-facekit``; the
    shared path when neither is there (named by the error)."""
    from facereg.paths import find_data

    return find_data("ict") or shared_dir() / "data" / "ict-facekit" / "FaceXModel.tar.xz"


def load_ict(source: Path | str | None = None, *, cache: bool = True,
             cache_root: Path | str | None = None) -> IctModel:
    """Load the ICT-FaceKit Face Model Light, in mm.

    Parameters
    ----------
    source : path, optional
        ``FaceXModel.tar.xz`` (read by streaming its members, not extracted), a clone of
        github.com/ICT-VGL/ICT-FaceKit, or its ``FaceXModel`` folder. Default:
        :func:`default_ict_source`.
    cache : bool
        Read and write the compact binary cache (float32 deltas; later loads memory-map it).
    cache_root : path, optional
        Cache folder; default ``cache_dir()``. The model goes to ``<cache_root>/ict/<key>/``, the key
        hashing the source's path, size and modification time.

    Raises
    ------
    InputFileError
        The source is missing, not the ICT model, incomplete, or corrupt.
    """
    path = Path(source).expanduser() if source is not None else default_ict_source()
    if not path.exists():
        raise InputFileError("ICT-FaceKit model not found; pass FaceXModel.tar.xz or a clone of "
                             "github.com/ICT-VGL/ICT-FaceKit (default: "
                             "$FACEREG_SHARED/data/ict-facekit/FaceXModel.tar.xz, else what `facereg data ict` "
                             "fetches)", path=path)
    reader = _Source(path)
    folder = Path(cache_root if cache_root is not None else cache_dir()) / "ict" / reader.fingerprint()
    if cache:
        parsed = _read_cache(folder)
        if parsed is not None:
            return _model(parsed, path)
    parsed = _parse(reader)
    if cache:
        with contextlib.suppress(OSError):   # a read-only cache only costs speed next time
            _write_cache(folder, parsed, source=path)
    return _model(parsed, path)
