"""CPU renderer: silhouettes, texture orientation, z-buffer, files."""

from __future__ import annotations

import subprocess

import imageio_ffmpeg
import numpy as np
import pytest
import trimesh
from PIL import Image

from facereg.errors import FaceRegError
from facereg.render import (contact_sheet, fit_camera, rasterize, render_mesh, render_sequence, save_png, turntable,
                            write_video)


@pytest.fixture(scope="module")
def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=1.0)   # 20,480 faces
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def quad(z=0.0, half=1.0):
    vertices = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return vertices, faces, uv


@pytest.mark.parametrize("distance", [4.0, 10.0])
def test_sphere_silhouette_is_round_with_the_projected_radius(sphere, distance):
    vertices, faces = sphere
    size, fov_deg = 256, 30.0
    camera = fit_camera(vertices, fov_deg=fov_deg, distance_mm=distance, yaw_deg=20, pitch_deg=-10)
    mask = rasterize(vertices, faces, camera, size=size).face_index >= 0
    # Tangent cone of a unit sphere seen from distance d: half-angle asin(1/d).
    focal = (size / 2) / np.tan(np.radians(fov_deg) / 2)
    radius_px = focal * np.tan(np.arcsin(1.0 / distance))
    area_radius = np.sqrt(mask.sum() / np.pi)
    assert area_radius == pytest.approx(radius_px, rel=0.01)
    rows, cols = np.nonzero(mask)
    assert rows.mean() + 0.5 == pytest.approx(size / 2, abs=0.5)     # centred
    assert cols.mean() + 0.5 == pytest.approx(size / 2, abs=0.5)
    boundary = mask & ~(np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) & np.roll(mask, -1, 1))
    by, bx = np.nonzero(boundary)
    edge_radius = np.hypot(by + 0.5 - size / 2, bx + 0.5 - size / 2)
    assert np.abs(edge_radius - radius_px).max() < 1.5                # round: every edge pixel on the circle


def test_auto_fit_keeps_the_sphere_inside_the_image(sphere):
    image = render_mesh(*sphere, size=128, background=(0, 0, 0), yaw_deg=70)
    lit = image.sum(axis=2) > 0
    assert lit.any() and not lit[0].any() and not lit[-1].any() and not lit[:, 0].any() and not lit[:, -1].any()


def test_texture_appears_with_u_right_and_v_up():
    # Texture quadrants (image rows top first): red top-left, green top-right, blue bottom-left, white bottom-right.
    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:32, :32] = [255, 0, 0]
    texture[:32, 32:] = [0, 255, 0]
    texture[32:, :32] = [0, 0, 255]
    texture[32:, 32:] = [255, 255, 255]
    vertices, faces, uv = quad()
    image = render_mesh(vertices, faces, uv=uv, texture=texture, size=200, lit=False, background=(0, 0, 0))
    half = 100
    quarter = 50
    assert (image[half - quarter, half - quarter] == [255, 0, 0]).all()        # top-left: v = 1, u = 0
    assert (image[half - quarter, half + quarter] == [0, 255, 0]).all()
    assert (image[half + quarter, half - quarter] == [0, 0, 255]).all()
    assert (image[half + quarter, half + quarter] == [255, 255, 255]).all()
    # Per-corner UVs (face_uv) give the same picture.
    same = render_mesh(vertices, faces, uv=uv[faces].reshape(-1, 2), face_uv=np.arange(6).reshape(2, 3),
                       texture=texture, size=200, lit=False, background=(0, 0, 0))
    assert np.array_equal(same, image)


def test_texture_is_perspective_correct():
    # A quad tilted away from the camera: the texture's midline u = 0.5 must project where the
    # quad's geometric midline x = 0 projects (screen-space interpolation would shift it).
    texture = np.zeros((8, 64, 3), np.uint8)
    texture[:, 32:] = 255
    vertices, faces, uv = quad()
    tilt = np.radians(60)
    rotation = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
    tilted = vertices @ rotation.T
    camera = fit_camera(tilted, center=(0, 0, 0), distance_mm=3.0, fov_deg=40)
    image = render_mesh(tilted, faces, uv=uv, texture=texture, camera=camera, size=256, lit=False,
                        background=(255, 0, 0))
    row = image[128]
    on_quad = np.flatnonzero(row[:, 1] == row[:, 0])                  # black or white, not the red background
    switch = np.flatnonzero(np.diff((row[on_quad, 0] > 127).astype(int)))
    assert len(switch) == 1
    # The midline x = 0 of the quad is the orbit centre: it projects to the image centre.
    assert on_quad[switch[0]] + 1 == pytest.approx(128, abs=1.5)


def test_z_buffer_shows_the_nearer_triangle_whatever_the_order():
    near, _, _ = quad(z=0.5, half=0.5)
    far, faces, _ = quad(z=-0.5, half=1.0)
    vertices = np.vstack([far, near])
    colors = np.vstack([np.tile([255, 0, 0], (4, 1)), np.tile([0, 0, 255], (4, 1))]).astype(np.uint8)
    camera = fit_camera(vertices, center=(0, 0, 0), distance_mm=5.0)
    for order in ([0, 1, 2, 3], [2, 3, 0, 1]):
        all_faces = np.vstack([faces, faces + 4])[order]
        image = render_mesh(vertices, all_faces, vertex_colors=colors, camera=camera, size=100, lit=False)
        assert (image[50, 50] == [0, 0, 255]).all()         # centre: the near blue quad covers the far red one
        assert (image[50, 15] == [255, 0, 0]).all()          # outside the small quad: the far one
        fragments = rasterize(vertices, all_faces, camera, size=100)
        assert fragments.depth_mm[50, 50] == pytest.approx(4.5, abs=1e-6)


def test_lighting_darkens_surfaces_turned_away(sphere):
    image = render_mesh(*sphere, size=128, light_dir=(0, 0, 1), ambient=0.2, diffuse=0.8,
                        base_color=(255, 255, 255), background=(0, 0, 0)).astype(int)
    centre, rim = image[64, 64, 0], image[64, 5, 0]
    assert centre > 240 and rim < centre - 80


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_has_the_right_frame_count(tmp_path, sphere, suffix):
    vertices, faces = sphere
    colors = ((vertices * 0.5 + 0.5) * 255).astype(np.uint8)
    frames = turntable(vertices, faces, frame_count=6, vertex_colors=colors, size=(63, 48))   # odd width
    assert len(frames) == 6 and frames[0].shape == (48, 63, 3)
    assert not np.array_equal(frames[0], frames[1])
    path = write_video(tmp_path / f"turn{suffix}", frames, fps=12)
    if suffix == ".gif":
        with Image.open(path) as gif:
            assert gif.n_frames == 6
    else:
        # Decode with imageio-ffmpeg's own binary (imageio's reader leaks pipes: ResourceWarning).
        run = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(path), "-f", "rawvideo",
                              "-pix_fmt", "rgb24", "-"], capture_output=True, check=True)
        decoded = np.frombuffer(run.stdout, np.uint8).reshape(-1, 48, 64, 3)   # padded to even width
        assert len(decoded) == 6
        assert np.abs(decoded[0][:, :63].astype(int) - frames[0]).mean() < 12   # lossy, but the same picture
    assert [p.name for p in tmp_path.iterdir()] == [path.name]             # no temporary files left


def test_video_rejects_unknown_format(tmp_path):
    with pytest.raises(FaceRegError, match="unsupported video format"):
        write_video(tmp_path / "a.avi", [np.zeros((4, 4, 3), np.uint8)])


def test_sequence_uses_one_camera_and_reports_progress(sphere):
    vertices, faces = sphere
    frames = np.stack([vertices, vertices * 0.5])
    calls = []
    images = render_sequence(frames, faces, size=64, background=(0, 0, 0), progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 2), (2, 2)]
    big, small = [(image.sum(axis=2) > 0).sum() for image in images]
    assert small < 0.35 * big                                               # half radius, quarter area


def test_contact_sheet_places_images_and_labels():
    red = np.full((30, 40, 3), [255, 0, 0], np.uint8)
    blue = np.full((20, 20, 3), [0, 0, 255], np.uint8)
    sheet = contact_sheet([[red, blue], [None, red]], row_labels=["joy", "surprise"], col_labels=["A", "B"],
                          padding=6)
    assert sheet.dtype == np.uint8 and sheet.ndim == 3
    assert (sheet == [255, 0, 0]).all(axis=2).sum() == 2 * red.shape[0] * red.shape[1]
    assert (sheet == [0, 0, 255]).all(axis=2).sum() == blue.shape[0] * blue.shape[1]
    dark = sheet.sum(axis=2) < 200
    assert dark[:, : sheet.shape[1] // 4].any()                             # row labels drawn on the left
    with pytest.raises(ValueError, match="row_labels"):
        contact_sheet([[red]], row_labels=["a", "b"])


def test_save_png_round_trip(tmp_path):
    image = np.random.default_rng(3).integers(0, 256, (12, 9, 3), dtype=np.uint8)
    path = save_png(tmp_path / "sub" / "x.png", image)
    assert np.array_equal(np.asarray(Image.open(path)), image)
