"""Mesh readers and writers: round trips, units, and every bad-input case with its message."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.errors import InputFileError, MeshQualityError, UnitsError
from facereg.io import load_mesh, save_mesh
from facereg.mesh import FaceMesh
from helpers import grid_mesh


def test_obj_round_trip_keeps_order_uvs_seams_and_texture(tmp_path):
    mesh = grid_mesh()
    files = save_mesh(tmp_path / "scan.obj", mesh)
    assert sorted(p.suffix for p in files) == [".mtl", ".obj", ".png"]
    back = load_mesh(tmp_path / "scan.obj", unit="mm")
    assert np.abs(back.vertices - mesh.vertices).max() < 1e-5
    assert np.array_equal(back.faces, mesh.faces)
    assert np.abs(back.uv - mesh.uv).max() < 1e-6
    assert np.array_equal(back.face_uv, mesh.face_uv)
    assert np.array_equal(back.texture, mesh.texture)
    assert back.color_kind == "texture"


def _skin_colours(count, seed=3):
    rng = np.random.default_rng(seed)
    skin = np.array([205, 150, 125]) * rng.uniform(0.6, 1.1, (count, 1)) + rng.normal(0, 8, (count, 3))
    return np.clip(skin, 0, 255).astype(np.uint8)


def test_false_colour_detector_tells_skin_from_a_jet_map():
    from matplotlib import colormaps

    from facereg.io import looks_false_colour

    jet = (colormaps["jet"](np.linspace(0, 1, 500))[:, :3] * 255).astype(np.uint8)
    assert looks_false_colour(jet)
    assert not looks_false_colour(_skin_colours(500))


def test_obj_vertex_colours_round_trip(tmp_path):
    mesh = grid_mesh(textured=False)
    colors = _skin_colours(mesh.vertex_count)
    mesh = FaceMesh(mesh.vertices, mesh.faces, vertex_colors=colors)
    save_mesh(tmp_path / "c.obj", mesh)
    back = load_mesh(tmp_path / "c.obj", unit="mm")
    assert np.abs(back.vertex_colors.astype(int) - colors).max() <= 1
    assert back.color_kind == "vertex"


def test_ply_round_trip_geometry_and_colours(tmp_path):
    mesh = grid_mesh(textured=False)
    colors = np.random.default_rng(4).integers(0, 256, (mesh.vertex_count, 3), dtype=np.uint8)
    mesh = FaceMesh(mesh.vertices, mesh.faces, vertex_colors=colors)
    save_mesh(tmp_path / "c.ply", mesh)
    back = load_mesh(tmp_path / "c.ply", unit="mm")
    assert np.abs(back.vertices - mesh.vertices).max() < 1e-4   # float32 in the file
    assert np.array_equal(back.faces, mesh.faces)
    assert np.array_equal(back.vertex_colors, colors)


def test_ply_ascii_with_texture_file_comment(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(tmp_path / "tex.png")
    header = ("ply\nformat ascii 1.0\ncomment TextureFile tex.png\nelement vertex 3\n"
              "property float x\nproperty float y\nproperty float z\nproperty float s\nproperty float t\n"
              "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = "0 0 0 0 0\n100 0 0 1 0\n0 100 0 0 1\n3 0 1 2\n"
    (tmp_path / "t.ply").write_text(header + body)
    mesh = load_mesh(tmp_path / "t.ply", unit="mm")
    assert mesh.color_kind == "texture"
    assert np.allclose(mesh.vertex_uv, [[0, 0], [1, 0], [0, 1]])


def test_glb_round_trip_is_metres_and_textured(tmp_path):
    mesh = grid_mesh(seam=False)
    save_mesh(tmp_path / "m.glb", mesh)
    back = load_mesh(tmp_path / "m.glb")
    assert back.source_unit == "m"
    assert back.color_kind == "texture"
    # GLB splits nothing here (no seams): same vertex set, mm after conversion.
    assert np.abs(np.sort(back.vertices, axis=0) - np.sort(mesh.vertices, axis=0)).max() < 1e-3


def test_stl_is_read(tmp_path):
    import trimesh

    mesh = grid_mesh(textured=False)
    trimesh.Trimesh(mesh.vertices, mesh.faces).export(tmp_path / "m.stl")
    back = load_mesh(tmp_path / "m.stl", unit="mm")
    assert back.face_count == mesh.face_count


def test_quads_and_polygons_are_fan_triangulated_and_negative_indices_resolve(tmp_path):
    text = ("v 0 0 0\nv 100 0 0\nv 100 100 0\nv 0 100 0\nv 50 150 0\n"
            "f 1 2 3 4\nf -2 -3 -1\n")
    (tmp_path / "q.obj").write_text(text)
    mesh = load_mesh(tmp_path / "q.obj", unit="mm")
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4]]


def test_negative_uv_indices_after_a_positive_first_face_keep_the_uvs(tmp_path):
    from facereg.io.obj import read_obj

    head = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
            "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n")
    positive = head + "f 1/1 2/2 3/3\nf 1/2 3/3 4/4\n"
    negative = head + "f 1/1 2/2 3/3\nf 1/-3 3/-2 4/-1\n"
    (tmp_path / "pos.obj").write_text(positive)
    (tmp_path / "neg.obj").write_text(negative)
    want = read_obj(tmp_path / "pos.obj")
    got = read_obj(tmp_path / "neg.obj")
    assert got.get("face_uv") is not None
    assert got["faces"].tolist() == want["faces"].tolist()
    assert got["face_uv"].tolist() == want["face_uv"].tolist()
    assert np.array_equal(got["uv"][got["face_uv"]], want["uv"][want["face_uv"]])


@pytest.mark.parametrize("unit,factor", [("m", 1000.0), ("cm", 10.0), ("mm", 1.0), ("um", 1e-3)])
def test_unit_is_guessed_from_size_and_converted_to_mm(tmp_path, unit, factor):
    mesh = grid_mesh(textured=False)
    scaled = FaceMesh(mesh.vertices / factor, mesh.faces)
    save_mesh(tmp_path / "s.obj", scaled)
    back = load_mesh(tmp_path / "s.obj")
    assert back.source_unit == unit
    assert np.allclose(back.vertices, mesh.vertices, atol=1e-3 * max(1.0, 1 / factor) * factor + 1e-3)


@pytest.mark.parametrize("extent,unit", [(75.0, "mm"), (120.0, "mm"), (700.0, "mm"), (950.0, "mm"), (55.0, "cm"),
                                         (0.7, "m"), (0.08, "m"), (0.05, None), (7e5, "um"), (1200.0, None), (5e-5, None)])
def test_unit_guess_covers_face_crops_to_head_and_shoulders(extent, unit):
    """Raw largest extent -> unit: a face alone (~80-150 mm) to a head-and-shoulders scan (610-800 mm)
    in mm; 60-100 raw is read as mm (a 6-10 cm patch), not as a 60-100 cm bust."""
    from facereg.units import guess_unit

    points = np.array([[0.0, 0.0, 0.0], [extent, 0.3 * extent, 0.2 * extent]])
    assert guess_unit(points) == unit


def test_inputs_are_never_modified(tmp_path):
    mesh = grid_mesh()
    save_mesh(tmp_path / "scan.obj", mesh)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    load_mesh(tmp_path / "scan.obj")
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD_CASES = [
    ("missing.obj", None, InputFileError, "file not found"),
    ("mesh.xyz", "", InputFileError, "unsupported format '.xyz'; use one of .glb, .gltf, .obj, .ply, .stl"),
    ("corrupt.obj", "v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n", InputFileError,
     "line 2: cannot read vertex '1 x 0' (corrupt or truncated file?)"),
    ("truncated.obj", "v 0 0 0\nv 100 0 0\nv 0 100 0\nf 1 2 3\nf 2 3 4\n", InputFileError,
     "line 5: face refers to vertex 4, but the file has 3 vertices (corrupt or truncated file?)"),
    ("badcorner.obj", "v 0 0 0\nv 100 0 0\nv 0 100 0\nf 1 2 x3\n", InputFileError,
     "line 4: cannot read face corner 'x3' (corrupt or truncated file?)"),
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 100 0\nf 1 2 3\n", MeshQualityError,
     "1 vertices have NaN or infinite coordinates (first: vertex 1); repair or re-export the scan"),
    ("empty.obj", "# nothing\n", MeshQualityError,
     "no vertices or no faces: facereg needs a triangle or quad mesh (point clouds are not supported)"),
    ("line.obj", "v 0 0 0\nv 100 0 0\nv 50 0 0\nf 1 2 3\n", MeshQualityError,
     "all vertices are (nearly) on one line or point: degenerate mesh"),
    ("notply.ply", "hello\n", InputFileError, "not a PLY file (it does not start with 'ply')"),
    ("noend.ply", "ply\nformat ascii 1.0\nelement vertex 3\n", InputFileError,
     "PLY header has no end_header (corrupt or truncated file)"),
    ("notex.obj", "mtllib notex.mtl\nv 0 0 0\nv 100 0 0\nv 0 100 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n",
     MeshQualityError, "texture image 'skin.png' named in notex.mtl is missing; put it beside the "
     "material file or pass --no-texture"),
    ("nomtl.obj", "mtllib gone.mtl\nv 0 0 0\nv 100 0 0\nv 0 100 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n",
     InputFileError, "material file 'gone.mtl' named by mtllib is missing; put it beside the OBJ or "
     "pass --no-texture"),
    # the OBJ's own error comes first, whatever its texture (decoded while the OBJ is parsed)
    ("nomtl_corrupt.obj", "mtllib gone.mtl\nv 0 0 0\nv 1 x 0\nv 0 100 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n",
     InputFileError, "line 3: cannot read vertex '1 x 0' (corrupt or truncated file?)"),
    ("tiny.obj", "v 0 0 0\nv 0.00001 0 0\nv 0 0.00001 0\nf 1 2 3\n", UnitsError,
     "cannot tell the unit of this mesh from its size (largest extent 1e-05); pass --unit m|cm|mm|um"),
]


@pytest.mark.parametrize("name,text,error,message", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_input_raises_one_clear_message(tmp_path, name, text, error, message):
    if text is not None:
        _write(tmp_path, name, text)
    if name == "notex.obj":
        _write(tmp_path, "notex.mtl", "newmtl a\nmap_Kd skin.png\n")
    with pytest.raises(error) as info:
        load_mesh(tmp_path / name)
    assert info.value.message == message
    assert str(info.value) == f"{tmp_path / name}: {message}"


def test_truncated_binary_ply_is_a_clear_error(tmp_path):
    mesh = grid_mesh(textured=False)
    save_mesh(tmp_path / "full.ply", mesh)
    data = (tmp_path / "full.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    header = data.index(b"end_header\n") + len(b"end_header\n")
    with pytest.raises(InputFileError) as info:
        load_mesh(tmp_path / "cut.ply", unit="mm")
    assert info.value.message == (f"the PLY header declares 400 vertices and 722 faces but the file ends "
                                  f"after {len(data) // 2 - header:,} bytes of data (truncated file?)")


def test_wrong_unit_given_is_refused(tmp_path):
    mesh = grid_mesh(textured=False)
    save_mesh(tmp_path / "m.obj", FaceMesh(mesh.vertices / 1000, mesh.faces))
    with pytest.raises(UnitsError) as info:
        load_mesh(tmp_path / "m.obj", unit="mm")
    assert info.value.message == "with --unit mm this mesh would be 0.15 mm across, not a face; its size suggests m"


def test_corrupt_texture_image_is_a_clear_error_after_the_objs_own(tmp_path):
    _write(tmp_path, "c.mtl", "newmtl a\nmap_Kd c.png\n")
    (tmp_path / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a PNG")
    text = "mtllib c.mtl\nv 0 0 0\nv 100 0 0\nv 0 100 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n"
    _write(tmp_path, "c.obj", text)
    with pytest.raises(InputFileError) as info:
        load_mesh(tmp_path / "c.obj")
    assert info.value.message.startswith("cannot read image (") and info.value.path == tmp_path / "c.png"
    _write(tmp_path, "d.obj", text.replace("f 1/1 2/2 3/3", "f 1/1 2/2 x3/3"))
    with pytest.raises(InputFileError) as info:
        load_mesh(tmp_path / "d.obj")
    assert info.value.message == "line 8: cannot read face corner 'x3/3' (corrupt or truncated file?)"


def test_texture_decoded_beside_the_parse_is_the_image(tmp_path):
    from facereg.io.image import read_image

    mesh = grid_mesh(12)
    save_mesh(tmp_path / "g.obj", mesh)
    read = load_mesh(tmp_path / "g.obj")
    assert np.array_equal(read.texture, mesh.texture) and np.array_equal(read.texture, read_image(tmp_path / "g.png"))


def test_no_texture_option_ignores_a_missing_image(tmp_path):
    _write(tmp_path, "n.mtl", "newmtl a\nmap_Kd gone.png\n")
    _write(tmp_path, "n.obj", "mtllib n.mtl\nv 0 0 0\nv 100 0 0\nv 0 100 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    mesh = load_mesh(tmp_path / "n.obj", load_texture=False)
    assert mesh.color_kind == "none" and mesh.uv is not None


def test_real_scan_james(menpo_dir):
    mesh = load_mesh(menpo_dir / "james.obj")
    assert (mesh.vertex_count, mesh.face_count) == (6393, 12228)
    assert mesh.source_unit == "mm" and mesh.color_kind == "texture"
    assert mesh.texture.shape == (1600, 2400, 3) and len(mesh.uv) == 6680


def test_real_template_is_micrometres_with_false_colour(menpo_dir):
    mesh = load_mesh(menpo_dir / "template.ply")
    assert (mesh.vertex_count, mesh.face_count) == (53349, 106111)
    assert mesh.source_unit == "um"
    assert mesh.color_kind == "false-colour" and not mesh.has_real_color
    assert 170 < np.ptp(mesh.vertices[:, 0]) < 190   # mm after conversion
