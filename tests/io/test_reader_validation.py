"""Bad inputs the readers must refuse with a one-line FaceRegError: truncation, declared sizes,
decompression bombs, NaN/huge landmarks, empty FAP streams, and the OBJ parser's equivalences."""

from __future__ import annotations

import json
import struct
import tracemalloc
import zlib

import numpy as np
import pytest

from facereg.errors import FaceRegError, InputFileError, LandmarkFitError, MeshQualityError
from facereg.io import load_mesh, save_mesh
from facereg.io.landmarks import Landmarks, read_landmarks, read_landmarks_on, write_landmarks
from facereg.io.obj import read_obj
from facereg.mesh import FaceMesh
from helpers import grid_mesh


def _peak_mb(function, *args):
    """(exception raised or None, peak traced allocation in MB) of function(*args)."""
    tracemalloc.start()
    try:
        function(*args)
        raised = None
    except FaceRegError as exc:
        raised = exc
    finally:
        peak = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
    return raised, peak


# ---- OBJ ------------------------------------------------------------------------------------------
def test_obj_cut_mid_face_is_an_error_not_a_smaller_mesh(tmp_path):
    save_mesh(tmp_path / "full.obj", grid_mesh(textured=False))
    text = (tmp_path / "full.obj").read_text()
    cut = text[: text.rindex("\nf ") + 8]          # "f 380 38" of the last triangle
    (tmp_path / "cut.obj").write_text(cut)
    last = cut.count("\n") + 1
    with pytest.raises(InputFileError) as info:
        load_mesh(tmp_path / "cut.obj", unit="mm")
    assert info.value.message == (f"line {last}: the last line {cut.rsplit(chr(10), 1)[1]!r} is cut short "
                                  "(the file ends without a line end; truncated file?)")


def test_obj_cut_in_the_vertex_block_is_an_error(tmp_path):
    save_mesh(tmp_path / "full.obj", grid_mesh(textured=False))
    text = (tmp_path / "full.obj").read_text()
    (tmp_path / "cut.obj").write_text(text[: text.index("\nv ", 200) + 9])
    with pytest.raises(FaceRegError, match="cut short|no vertices or no faces"):
        load_mesh(tmp_path / "cut.obj", unit="mm")


def test_obj_without_final_line_end_is_read_when_complete(tmp_path):
    mesh = grid_mesh(textured=False)
    save_mesh(tmp_path / "full.obj", mesh)
    (tmp_path / "open.obj").write_text((tmp_path / "full.obj").read_text().rstrip("\n"))
    assert np.array_equal(load_mesh(tmp_path / "open.obj", unit="mm").faces, mesh.faces)


@pytest.mark.parametrize("corner", ["99999999999999999999", "2147483648", "1.5", "-0"])
def test_obj_face_index_that_is_not_an_index_is_an_error(tmp_path, corner):
    (tmp_path / "f.obj").write_text(f"v 0 0 0\nv 100 0 0\nv 0 100 0\nf 1 2 {corner}\n")
    with pytest.raises(InputFileError, match="line 4: "):
        load_mesh(tmp_path / "f.obj", unit="mm")


def test_obj_parser_forms_match_their_meaning(tmp_path):
    """Index forms, negative indices, quads, tabs and CRLF give the arrays they mean."""
    text = ("v 0 0 0\r\nv\t100 0  0\nv 100 100 0 \n  v 0 100 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
            "f 1/1/1 2/2/1 3/3/1 4/4/1\nf -4/-4 -2/-2 -1/-1\n")
    (tmp_path / "forms.obj").write_text(text)
    arrays = read_obj(tmp_path / "forms.obj")
    assert arrays["vertices"].tolist() == [[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]]
    assert arrays["faces"].tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]
    assert arrays["face_uv"].tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]


def test_obj_decimals_are_read_exactly_as_python_reads_them(tmp_path):
    rng = np.random.default_rng(5)
    values = np.concatenate([rng.normal(0, 300, (300, 3)), [[-0.0, 1e-7, 123456789.123456]]])
    rows = "".join(f"v {float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in values) + "".join(
        f"v {a:.6f} {b:.3f} {c:.9f}\n" for a, b, c in values)
    (tmp_path / "d.obj").write_text(rows + "f 1 2 3\n")
    got = read_obj(tmp_path / "d.obj")["vertices"]
    want = np.array([[float(t) for t in line.split()[1:]] for line in rows.splitlines()])
    assert got.tobytes() == want.tobytes()          # bit for bit, signs of zeros included


# ---- PLY ------------------------------------------------------------------------------------------
def test_ply_declaring_a_billion_vertices_is_refused_before_allocating(tmp_path):
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\n"
              "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
              "end_header\n")
    (tmp_path / "big.ply").write_bytes(header.encode() + bytes(64))
    raised, peak = _peak_mb(load_mesh, tmp_path / "big.ply")
    assert isinstance(raised, MeshQualityError)
    assert raised.message.startswith("the PLY header declares 1,000,000,000 vertices")
    assert peak < 50


def test_ascii_ply_with_fewer_rows_than_declared_is_an_error(tmp_path):
    mesh = grid_mesh(textured=False)
    import trimesh

    data = trimesh.exchange.ply.export_ply(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False),
                                           encoding="ascii")
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 3])
    with pytest.raises(InputFileError, match="truncated"):
        load_mesh(tmp_path / "cut.ply", unit="mm")


# ---- images ---------------------------------------------------------------------------------------
def _png_declaring(width: int, height: int) -> bytes:
    """A tiny PNG whose header claims width x height pixels (a decompression bomb's signature)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) \
        + chunk(b"IEND", b"")


def test_texture_declaring_400_megapixels_is_refused_without_decoding(tmp_path):
    (tmp_path / "s.obj").write_text("mtllib s.mtl\nv 0 0 0\nv 100 0 0\nv 0 100 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                    "f 1/1 2/2 3/3\n")
    (tmp_path / "s.mtl").write_text("newmtl a\nmap_Kd bomb.png\n")
    (tmp_path / "bomb.png").write_bytes(_png_declaring(20000, 20000))
    raised, peak = _peak_mb(load_mesh, tmp_path / "s.obj")
    assert isinstance(raised, InputFileError)
    assert str(raised).startswith(f"{tmp_path / 'bomb.png'}: image is too large to decode (400,000,000 "
                                  "pixels; the limit is 89,478,485 pixels): resize the texture")
    assert peak < 50


def test_texture_is_decoded_once_per_file_version(tmp_path):
    from facereg.io.image import read_image

    mesh = grid_mesh()
    save_mesh(tmp_path / "scan.obj", mesh)
    first = read_image(tmp_path / "scan.png")
    assert read_image(tmp_path / "scan.png") is first
    assert not first.flags.writeable
    save_mesh(tmp_path / "scan.obj", FaceMesh(mesh.vertices, mesh.faces, uv=mesh.uv, face_uv=mesh.face_uv,
                                              texture=255 - mesh.texture))
    again = read_image(tmp_path / "scan.png")
    assert np.array_equal(again, 255 - mesh.texture)


# ---- GLB ------------------------------------------------------------------------------------------
def test_truncated_animated_glb_is_an_error(tmp_path):
    from facereg.export.gltf import read_glb_morphs, write_glb

    mesh = grid_mesh()
    n = mesh.vertex_count
    write_glb(tmp_path / "a.glb", vertices=mesh.vertices, faces=mesh.faces,
              morph_targets={"up": np.tile([0.0, 1.0, 0.0], (n, 1))},
              animation=(np.array([0.0, 1.0]), np.array([[0.0], [1.0]])))
    data = (tmp_path / "a.glb").read_bytes()
    (tmp_path / "cut.glb").write_bytes(data[: len(data) - 500])
    with pytest.raises(InputFileError) as info:
        read_glb_morphs(tmp_path / "cut.glb")
    assert str(info.value).startswith(f"{tmp_path / 'cut.glb'}: ")


# ---- landmarks ------------------------------------------------------------------------------------
def _ljson(points):
    return json.dumps({"version": 2, "landmarks": {"points": points}, "labels": []})


@pytest.fixture()
def mesh_and_points():
    mesh = grid_mesh()
    return mesh, mesh.vertices[[0, 19, 399, 380, 210]]


def test_null_ljson_point_is_refused_for_a_mesh(tmp_path, mesh_and_points):
    mesh, points = mesh_and_points
    rows = points.tolist()
    rows[2] = [None, None, None]
    (tmp_path / "p.ljson").write_text(_ljson(rows))
    with pytest.raises(LandmarkFitError) as info:
        read_landmarks_on(tmp_path / "p.ljson", mesh)
    assert info.value.message == ("1 landmarks have no position (null in the file; first: 'point_02'); "
                                  "place them with facereg correct")


def test_nan_string_ljson_point_is_not_a_number(tmp_path, mesh_and_points):
    mesh, points = mesh_and_points
    rows = points.tolist()
    rows[1][0] = "nan"
    (tmp_path / "p.ljson").write_text(_ljson(rows))
    with pytest.raises(InputFileError, match="LJSON points must hold numbers"):
        read_landmarks(tmp_path / "p.ljson", unit="mm")


@pytest.mark.parametrize("value,message", [
    (1e30, "landmark 3 is at [1e+30, 75.0, 0.0], beyond 1e+06 from the origin; fix or re-pick it"),
    (float("nan"), "landmark 3 has a NaN or infinite coordinate [nan, 75.0, 0.0]; fix or re-pick it"),
])
def test_pp_with_nan_or_huge_point_is_refused(tmp_path, mesh_and_points, value, message):
    mesh, points = mesh_and_points
    rows = [list(map(float, p)) for p in points]
    rows[3] = [value, 75.0, 0.0]
    (tmp_path / "p.pp").write_text("<!DOCTYPE PickedPoints>\n<PickedPoints>\n" + "".join(
        f'<point x="{x}" y="{y}" z="{z}" active="1" name="p{i}"/>\n' for i, (x, y, z) in enumerate(rows))
        + "</PickedPoints>\n")
    with pytest.raises(InputFileError) as info:
        read_landmarks_on(tmp_path / "p.pp", mesh)
    assert info.value.message == message


def test_one_landmark_far_off_the_face_is_refused(tmp_path, mesh_and_points):
    mesh, points = mesh_and_points
    points = points.copy()
    points[4, 2] += 200.0
    write_landmarks(tmp_path / "p.json", Landmarks("custom", tuple(f"p{i}" for i in range(5)), points))
    with pytest.raises(LandmarkFitError, match=r"landmark 'p4' is (199|200) mm from the surface"):
        read_landmarks_on(tmp_path / "p.json", mesh)


def test_json_landmark_with_string_coordinates_is_refused(tmp_path):
    data = {"format": "facereg.landmarks", "version": 1, "unit": "mm",
            "landmarks": [{"name": "a", "position": ["1", 2, 3]}]}
    (tmp_path / "p.json").write_text(json.dumps(data))
    with pytest.raises(InputFileError, match="a position"):
        read_landmarks(tmp_path / "p.json")


# ---- FAP ------------------------------------------------------------------------------------------
def test_fap_with_zero_frames_is_described(tmp_path):
    from facereg.mpeg4.describe import describe_fap_file

    (tmp_path / "empty.fap").write_text("2.1 empty 25 0\n")
    assert describe_fap_file(tmp_path / "empty.fap") == (f"{tmp_path / 'empty.fap'}: version 2.1, name "
                                                         "'empty', 25 fps, 0 frames (0.00 s)")


@pytest.mark.parametrize("line,message", [
    ("2.1 x 1e9 1", "line 1: frame rate '1e9' is more than 1000 frames per second (corrupt file?)"),
    ("2.1 x 25 ²", "line 1: frame count '²' is not a whole number >= 0"),
])
def test_fap_header_out_of_range_is_refused(tmp_path, line, message):
    from facereg.io.fap import read_fap

    (tmp_path / "x.fap").write_text(line + "\n", encoding="utf-8")
    with pytest.raises(InputFileError) as info:
        read_fap(tmp_path / "x.fap")
    assert info.value.message == message


def _glb_with_json_edit(data: bytes, edit) -> bytes:
    """`data` (a GLB) with its JSON chunk replaced by edit(json dict)."""
    length = struct.unpack_from("<I", data, 12)[0]
    document = edit(json.loads(data[20:20 + length]))
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + length:]
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def test_glb_accessor_declaring_a_billion_vertices_is_refused_before_allocating(tmp_path):
    from facereg.export.gltf import read_glb_morphs, write_glb

    mesh = grid_mesh()
    n = mesh.vertex_count
    write_glb(tmp_path / "a.glb", vertices=mesh.vertices, faces=mesh.faces,
              morph_targets={"up": np.tile([0.0, 1.0, 0.0], (n, 1))},
              animation=(np.array([0.0, 1.0]), np.array([[0.0], [1.0]])))

    def declare_billion(document):
        position = document["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
        document["accessors"][position]["count"] = 10**9
        return document

    (tmp_path / "big.glb").write_bytes(_glb_with_json_edit((tmp_path / "a.glb").read_bytes(), declare_billion))
    raised, peak = _peak_mb(read_glb_morphs, tmp_path / "big.glb")
    assert isinstance(raised, InputFileError)
    assert "reaches past the end of its data" in raised.message
    assert peak < 50


def test_obj_ending_in_a_quad_without_line_end_is_read(tmp_path):
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 100 0 0\nv 100 100 0\nv 0 100 0\nf 1 2 3\nf 1 2 3 4")
    assert load_mesh(tmp_path / "q.obj", unit="mm").faces.tolist() == [[0, 1, 2], [0, 1, 2], [0, 2, 3]]


def test_hidden_landmarks_with_positions_are_kept_on_the_mesh(tmp_path, mesh_and_points):
    """`visible: false` (the synthetic ground truth's occluded points, `facereg landmark`'s off-scan
    ones) is a position the scan does not show, not a missing one: `register` must accept it."""
    mesh, points = mesh_and_points
    visible = np.array([True, True, False, True, False])
    landmarks = Landmarks("custom", tuple(f"p{i}" for i in range(5)), points, extras={"visible": visible})
    write_landmarks(tmp_path / "hidden.json", landmarks, unit="mm")
    back = read_landmarks_on(tmp_path / "hidden.json", mesh)
    assert np.allclose(back.positions, points)
    assert back.extras["visible"].tolist() == visible.tolist()
