"""A procedural face for showing the correction tool without any scan data (README GIF, browser tests).

Nothing here comes from a real scan: a front half-ellipsoid with a nose, brows, eye sockets, lips and
a chin added as Gaussian bumps, a painted texture, and the 68 iBUG points of the schematic face
(:func:`facereg.schemes.schematic_ibug68_mm`) dropped onto it along -z. The same generator with
other proportions and a pose makes a "model" and a "scan" that differ like two people, and a smile
displacement makes a registered mesh with a morph target.
"""

from __future__ import annotations

import numpy as np

from facereg.io.landmarks import Landmarks
from facereg.mesh import FaceMesh

#: (x, y) centre mm, (sx, sy) spread mm, height mm of each bump on the ellipsoid (+ out, - in).
_FEATURES = (
    ((0.0, 0.0), (8.0, 20.0), 22.0),       # nose
    ((0.0, -4.0), (10.0, 7.0), 6.0),       # nose tip and wings
    ((-31.0, 23.0), (13.0, 8.0), -7.0),    # eye sockets
    ((31.0, 23.0), (13.0, 8.0), -7.0),
    ((-30.0, 40.0), (20.0, 5.0), 5.0),     # brows
    ((30.0, 40.0), (20.0, 5.0), 5.0),
    ((0.0, -36.0), (20.0, 4.0), 5.0),      # upper lip
    ((0.0, -45.0), (18.0, 4.0), 5.0),      # lower lip
    ((0.0, -70.0), (18.0, 9.0), 6.0),      # chin
)


def _bumps(x: np.ndarray, y: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Sum of the feature bumps at (x, y) (mm) for a face `scale` (2,) times the schematic one."""
    z = np.zeros_like(x)
    for (cx, cy), (sx, sy), height in _FEATURES:
        u, v = (x - cx * scale[0]) / (sx * scale[0]), (y - cy * scale[1]) / (sy * scale[1])
        z += height * np.exp(-(u ** 2 + v ** 2) / 2)
    return z


def _texture(size: int, scale: np.ndarray) -> np.ndarray:
    """(size, size, 3) uint8 painted albedo over the (x, y) mm square the UVs span."""
    s = np.linspace(-110, 110, size)
    x, y = np.meshgrid(s, -s)       # row 0 at the top: +y
    image = np.empty((size, size, 3))
    image[:] = (224, 178, 150)
    image *= (0.94 + 0.06 * np.sin(x / 7.0) * np.cos(y / 9.0))[..., None]    # a little skin texture
    def blend(mask, colour):
        image[:] = image * (1 - mask[..., None]) + np.asarray(colour) * mask[..., None]
    ellipse = lambda cx, cy, rx, ry: np.clip(1.5 - np.hypot((x - cx * scale[0]) / (rx * scale[0]),
                                                            (y - cy * scale[1]) / (ry * scale[1])) * 1.5, 0, 1)
    for side in (-1, 1):
        blend(ellipse(31 * side, 37, 17, 3), (90, 60, 45))             # brows
        blend(ellipse(31 * side, 22, 13, 5), (245, 245, 240))          # eye whites
        blend(ellipse(31 * side, 22, 5, 5), (70, 100, 130))            # irises
        blend(ellipse(31 * side, 22, 2, 2), (20, 20, 25))              # pupils
    blend(ellipse(0, -40, 24, 8), (180, 80, 80))                       # lips
    blend(ellipse(0, -40, 22, 0.8), (110, 40, 40))                     # mouth line
    return np.clip(image, 0, 255).astype(np.uint8)


def procedural_face(*, proportions=(1.0, 1.0), depth: float = 1.0, pose_deg=(0.0, 0.0, 0.0),
                    offset_mm=(0.0, 0.0, 0.0), n: int = 120, texture_px: int = 512,
                    name: str = "procedural_face.obj") -> tuple[FaceMesh, Landmarks]:
    """(mesh, iBUG-68 landmarks) of a procedural textured face, in mm.

    Parameters
    ----------
    proportions : (2,) float
        Width and height factors against the schematic face (1, 1: eyes 62 mm apart).
    depth : float
        Factor on the ellipsoid's depth (90 mm) and the features' heights.
    pose_deg : (3,) float
        Rotation about x, y, z (degrees, applied in that order) of the whole face, with its landmarks.
    offset_mm : (3,) float
        Translation after the rotation.
    n : int
        Grid vertices a side (n * n vertices, 2 (n - 1)^2 triangles).
    texture_px : int
        Texture side (px).
    """
    from facereg.schemes import schematic_ibug68_mm

    scale = np.asarray(proportions, dtype=float)
    a, b, c = 82.0 * scale[0], 110.0 * scale[1], 90.0 * depth
    s = np.linspace(-1, 1, n)
    u, v = np.meshgrid(s, s)
    x, y = u * a * 0.98, v * b * 0.98 - 5.0
    inside = np.clip(1 - (x / a) ** 2 - (y / b) ** 2, 0, None)
    z = c * np.sqrt(inside) - c * 0.3 + depth * _bumps(x, y, scale)
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    ids = np.arange(n * n).reshape(n, n)
    a0, b0, c0, d0 = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a0, b0, c0], 1), np.stack([a0, c0, d0], 1)])
    faces = faces[(inside.reshape(-1)[faces] > 0.02).all(axis=1)]          # the front, not the rim
    uv = np.column_stack([(x.ravel() + 110) / 220, (y.ravel() + 110) / 220])
    rotation = _rotation(np.radians(pose_deg))
    mesh = FaceMesh(vertices @ rotation.T + offset_mm, faces, uv=uv, face_uv=faces,
                    texture=_texture(texture_px, scale), name=name)
    xy = schematic_ibug68_mm() * scale
    ground = np.column_stack([xy, c * np.sqrt(np.clip(1 - (xy[:, 0] / a) ** 2 - (xy[:, 1] / b) ** 2, 0, None))
                              - c * 0.3 + depth * _bumps(xy[:, 0], xy[:, 1], scale)])
    positions = ground @ rotation.T + offset_mm
    vertex_index = mesh.kdtree.query(positions)[1]
    return mesh, Landmarks.from_scheme("ibug68", mesh.closest_points(positions).points, vertex_index=vertex_index)


def smile_displacement(mesh: FaceMesh, landmarks: Landmarks, *, amount_mm: float = 12.0) -> np.ndarray:
    """(n, 3) mm: mouth corners up and out, cheeks forward: a morph target for the preview."""
    centre = landmarks.positions[[48, 54]].mean(axis=0)      # iBUG 48, 54: the mouth corners
    offset = mesh.vertices - centre
    weight = np.exp(-(offset[:, 0] ** 2 / 30.0 ** 2 + offset[:, 1] ** 2 / 20.0 ** 2) / 2)
    direction = np.column_stack([np.sign(offset[:, 0]) * np.minimum(np.abs(offset[:, 0]) / 25.0, 1.0) * 0.5,
                                 np.full(len(offset), 0.8), np.full(len(offset), 0.3)])
    return amount_mm * weight[:, None] * direction


def _rotation(angles: np.ndarray) -> np.ndarray:
    rx, ry, rz = angles
    x = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    y = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    z = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    return z @ y @ x


#: The scan's face in :func:`demo_scene`: another person than the model, turned and shifted.
SCAN_FACE = {"proportions": (1.06, 0.96), "depth": 1.08, "pose_deg": (4.0, -15.0, 2.0), "offset_mm": (25.0, -10.0, 40.0)}


def demo_scene(*, n: int = 120, seed: int = 0):
    """(scan, its matched landmarks, model, model landmarks, preview GlbMorphs) of procedural faces.

    The scan is another face (wider, deeper) turned 15 degrees and shifted; its landmarks are its
    true points moved 1 mm at random and five of them (a brow, an eye, the nose, a mouth corner,
    the chin) 6-9 mm off, with a low confidence: what a matcher's output to correct looks like. The
    preview is the scan with one morph target, a smile.
    """
    from dataclasses import replace

    from facereg.export.gltf import GlbMorphs, unit_normals

    rng = np.random.default_rng(seed)
    model, model_landmarks = procedural_face(n=n, name="model.obj")
    scan, truth = procedural_face(**SCAN_FACE, n=n, name="scan.obj")
    offsets = rng.normal(0.0, 0.6, (68, 3))
    wrong = np.array([19, 37, 30, 54, 8])
    offsets[wrong] = rng.normal(0.0, 1.0, (5, 3)) * [6, 6, 1] + [[5, 4, 0], [-4, 5, 0], [0, -7, 0], [6, -4, 0], [0, 7, 0]]
    found = scan.closest_points(truth.positions + offsets)
    error = np.linalg.norm(found.points - truth.positions, axis=1)
    confidence = np.clip(1.0 - error / 8.0 + rng.normal(0.0, 0.05, 68), 0.02, 0.99).round(3)
    landmarks = replace(truth, positions=found.points, vertex_index=scan.kdtree.query(found.points)[1],
                        extras={"confidence": confidence})
    smile = smile_displacement(scan, truth)
    faces = scan.faces
    uv = scan.uv        # one UV per vertex (face_uv == faces): no seams to split
    preview = GlbMorphs(vertices=scan.vertices.copy(), faces=faces.copy(), target_names=["smile"],
                        displacements=smile[None], times_s=None, weights=None, uv=uv.copy(),
                        texture=np.asarray(scan.texture), normals=unit_normals(scan.vertices, faces))
    return scan, landmarks, model, model_landmarks, preview


def write_demo_files(folder) -> dict:
    """Write the :func:`demo_scene` into `folder` (scan.obj, scan.landmarks.json, model.obj,
    model.landmarks.json, preview.glb); their paths by those names without suffixes."""
    from pathlib import Path

    from facereg.export.gltf import write_glb
    from facereg.io import save_mesh
    from facereg.io.landmarks import write_landmarks

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scan, landmarks, model, model_landmarks, preview = demo_scene()
    paths = {"scan": folder / "scan.obj", "landmarks": folder / "scan.landmarks.json",
             "model": folder / "model.obj", "model_landmarks": folder / "model.landmarks.json",
             "preview": folder / "preview.glb"}
    save_mesh(paths["scan"], scan)
    write_landmarks(paths["landmarks"], landmarks, unit="mm", mesh_name="scan.obj")
    save_mesh(paths["model"], model)
    write_landmarks(paths["model_landmarks"], model_landmarks, unit="mm", mesh_name="model.obj")
    write_glb(paths["preview"], vertices=preview.vertices, faces=preview.faces, uv=preview.uv,
              texture=preview.texture, morph_targets={"smile": preview.displacements[0]})
    return paths
