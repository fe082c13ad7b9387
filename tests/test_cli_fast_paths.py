"""The command line's start-up shortcuts give what the slow paths gave.

`facereg info` reads only the texture image's header; plain option values are coerced without
pydantic; plain text is printed without rich. Each is checked against the path it replaces.
"""

from __future__ import annotations

import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import typer.main
from typer._click.exceptions import BadParameter
from typer.testing import CliRunner

from facereg.cli import _PlainValue, _typer_runtime_param, app
from facereg.io import load_mesh, save_mesh
from facereg.io.obj import obj_texture_size
from facereg.mesh import format_mesh_report, mesh_report
from helpers import grid_mesh


def _fresh_python(code: str, *args) -> subprocess.CompletedProcess:
    """`code` run by a new interpreter (what a command imports is seen from a clean start)."""
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, check=True)


def _plain_parameters():
    group = typer.main.get_command(app)
    found = {}

    def walk(command):
        for param in command.params:
            descriptor = param.type_descriptor
            if _PlainValue.accepts(descriptor):
                info = descriptor.parameter_info
                found.setdefault((descriptor.annotation, info.min, info.max, info.exists), (param, descriptor))
        for sub in getattr(command, "commands", {}).values():
            walk(sub)

    walk(group)
    return list(found.values())


VALUES = [4, 0, -1, 2.5, 0.0, float("inf"), True, False, Path("out.obj"), Path(""), "3", "-2", "+7", "007", "16", "4000", "4001", "0.5", "1e3", "-1.5e-2", ".5", "5.", "nan", "inf",
          "abc", "", " 3", "3 ", "1_000", "0x10", "out.obj", "-", "/no/such/file.obj", "."]


def _outcome(runtime, value, param):
    try:
        result = runtime._coerce_value(value, param, None)
    except BadParameter as exc:
        return ("error", exc.format_message())
    return (type(result), result if not (isinstance(result, float) and np.isnan(result)) else "nan")


NO_HOOK = pytest.mark.skipif(_typer_runtime_param is None, reason="this typer has no pydantic coercion to bypass")


@NO_HOOK
@pytest.mark.parametrize("value", VALUES)
def test_plain_coercion_matches_typer(value):
    parameters = _plain_parameters()
    assert {d.annotation for _, d in parameters} >= {str, Path, int, float}
    for param, descriptor in parameters:
        expected = _outcome(_typer_runtime_param(descriptor), value, param)
        info = descriptor.parameter_info
        if (value == "nan" and descriptor.annotation is float and (info.min, info.max) != (None, None)
                and expected[0] == "error"):
            # the one deliberate difference: typer refuses a bounded float's NaN as out of range
            kind, message = _outcome(_PlainValue(descriptor), value, param)
            assert kind == "error" and message.endswith("'nan' is not a number"), message
            continue
        assert _outcome(_PlainValue(descriptor), value, param) == expected, (descriptor.annotation, value)


@NO_HOOK
def test_commands_start_without_pydantic(tmp_path):
    code = ("import sys\nfrom facereg.cli import app\nsys.argv = ['facereg', 'register', sys.argv[1], sys.argv[1], "
            "'-o', sys.argv[2]]\ntry:\n    app()\nexcept SystemExit as exc:\n    code = exc.code\n"
            "print(code, 'pydantic' in sys.modules)")
    result = _fresh_python(code, tmp_path / "missing.obj", tmp_path / "out.obj")
    assert result.stdout.split() == ["2", "False"], result.stdout + result.stderr


def test_info_reads_the_texture_header_only(tmp_path):
    path = tmp_path / "grid.obj"
    mesh = grid_mesh(12)
    save_mesh(path, mesh)
    full = mesh_report(load_mesh(path))
    size = obj_texture_size(path)
    assert size == (mesh.texture.shape[1], mesh.texture.shape[0])
    header_only = mesh_report(load_mesh(path, load_texture=False), texture_size=size)
    assert format_mesh_report(header_only, path=path, unit_given=False) == \
        format_mesh_report(full, path=path, unit_given=False)
    result = CliRunner().invoke(app, ["info", str(path)])
    assert result.exit_code == 0, result.output
    assert result.stdout == format_mesh_report(full, path=path, unit_given=False) + "\n"
    # A texture cut short after its header: info still reports it; reading the scan refuses it.
    png = tmp_path / "grid.png"
    png.write_bytes(png.read_bytes()[:200])
    result = CliRunner().invoke(app, ["info", str(path)])
    assert result.exit_code == 0 and f"({mesh.texture.shape[1]}x{mesh.texture.shape[0]} px" in result.stdout
    png.unlink()
    result = CliRunner().invoke(app, ["info", str(path)])
    assert result.exit_code == 2 and "texture image 'grid.png' named in grid.mtl is missing" in result.output


def test_mesh_report_counts_match_the_edge_table():
    from facereg import geometry

    mesh = grid_mesh(15)
    # Two holes and a second component: boundary loops and components from the edge table.
    keep = np.ones(mesh.face_count, dtype=bool)
    keep[[40, 41, 120, 121, 122]] = False
    n = mesh.vertex_count
    vertices = np.concatenate([mesh.vertices, mesh.vertices + 500.0, mesh.vertices[:1]])   # + one unused
    faces = np.concatenate([mesh.faces[keep], mesh.faces + n])
    table = geometry.edge_table(faces)
    edges, counts = geometry.edge_counts(faces)
    assert np.array_equal(edges, table.edges) and np.array_equal(counts, table.face_count)
    loops = geometry.boundary_loop_count(faces, len(vertices), boundary=table.edges[table.face_count == 1])
    from facereg.mesh import FaceMesh

    report = mesh_report(FaceMesh(vertices=vertices, faces=faces))
    assert report.boundary_loops == loops >= 3
    labels = geometry.connected_component_labels(faces, len(vertices))
    used = np.unique(faces)
    assert report.components == len(np.unique(labels[used])) == 2 and report.unused_vertices == 1


def _pil_size(path):
    from PIL import Image

    with Image.open(path) as image:
        return image.size


@pytest.mark.parametrize("mode", ["RGB", "RGBA", "L", "LA", "P", "I;16", "1"])
@pytest.mark.parametrize("interlace", [False, True])
def test_png_header_size_is_pillows(tmp_path, mode, interlace):
    from PIL import Image

    from facereg.io.image import _png_header_size, image_size

    path = tmp_path / "t.png"
    Image.new(mode, (37, 23)).save(path, interlace=interlace)
    assert _png_header_size(path) == _pil_size(path) == image_size(path) == (37, 23)


def test_png_header_that_pillow_refuses_is_refused(tmp_path):
    from PIL import Image

    from facereg.errors import InputFileError
    from facereg.io.image import MAX_TEXTURE_PIXELS, _png_header_size, image_size

    assert MAX_TEXTURE_PIXELS == Image.MAX_IMAGE_PIXELS   # Pillow's guard, as decode_image applies it
    path = tmp_path / "t.png"
    Image.new("RGB", (40, 30)).save(path)
    good = path.read_bytes()
    # (byte, new value, checksum made valid): height without its checksum, the checksum, a bit depth,
    # a colour type, the compression and filter methods, a zero width, the signature.
    for at, value, checksum in ((23, 0x42, False), (30, 0x00, False), (24, 7, True), (25, 5, True),
                                (26, 1, True), (27, 1, True), (19, 0, True), (1, ord("Q"), False)):
        broken = bytearray(good)
        broken[at] = value if broken[at] != value else value + 1
        if checksum:
            broken[29:33] = zlib.crc32(bytes(broken[12:29])).to_bytes(4, "big")
        path.write_bytes(bytes(broken))
        assert _png_header_size(path) is None, at
        try:   # then Pillow decides, as before: the size when it opens the file, else the error
            expected = _pil_size(path)
        except Exception:
            with pytest.raises(InputFileError, match="cannot read image|too large"):
                image_size(path)
        else:
            assert image_size(path) == expected, at
    path.write_bytes(good[:20])
    assert _png_header_size(path) is None
    with pytest.raises(InputFileError, match="cannot read image"):
        image_size(path)
    jpeg = tmp_path / "t.jpg"
    Image.new("RGB", (40, 30)).save(jpeg)
    assert _png_header_size(jpeg) is None and image_size(jpeg) == (40, 30)


def test_info_starts_without_pillow(tmp_path):
    path = tmp_path / "grid.obj"
    save_mesh(path, grid_mesh(8))
    code = ("import sys\nfrom facereg.cli import app\nsys.argv = ['facereg', 'info', sys.argv[1]]\ntry:\n    app()\n"
            "except SystemExit as exc:\n    assert not exc.code, exc.code\nprint('PIL' in sys.modules, file=sys.stderr)")
    result = _fresh_python(code, path)
    assert "UVs + texture" in result.stdout and result.stderr.split()[-1] == "False", result.stdout + result.stderr


def test_igl_import_leaves_numpys_unused_submodules_lazy_and_working():
    code = ("import sys\nimport numpy as np\nfrom facereg._imports import import_igl\nigl = import_igl()\n"
            "print('unittest' in sys.modules, 'numpy.f2py.crackfortran' in sys.modules)\n"
            "np.testing.assert_allclose([1.0], [1.0])\nfrom numpy.testing import assert_array_equal\n"
            "from numpy import ma\nprint(ma.masked_array([1, 2], mask=[0, 1]).sum(), callable(np.f2py.run_main))\n"
            "tree = igl.AABB()\ntree.init(np.eye(3), np.array([[0, 1, 2]]))\n"
            "print(round(float(tree.squared_distance(np.eye(3), np.array([[0, 1, 2]]), np.zeros((1, 3)))[0][0]), 4))")
    result = _fresh_python(code)
    assert result.stdout.split() == ["False", "False", "1", "True", "0.3333"], result.stdout + result.stderr


def test_scipy_primed_for_landmark_leaves_numpys_unused_submodules_lazy_and_working():
    # `landmark` imports scipy.spatial before libigl: the primed import keeps them lazy there too.
    code = ("import sys\nimport numpy as np\nfrom facereg._imports import prime_scipy\nprime_scipy()\n"
            "from scipy.spatial import cKDTree\nfrom scipy.spatial.transform import Rotation\n"
            "print('unittest' in sys.modules, 'numpy.polynomial.polynomial' in sys.modules)\n"
            "print(cKDTree(np.eye(3)).query([1.0, 0.0, 0.0])[1], round(float(Rotation.from_euler('z', 90, "
            "degrees=True).apply([1.0, 0.0, 0.0])[1]), 6), np.polynomial.Polynomial([1, 2])(1.0))")
    result = _fresh_python(code)
    assert result.stdout.split() == ["False", "False", "0", "1.0", "3.0"], result.stdout + result.stderr



def test_scipy_primed_for_landmark_imports_its_subpackages_with_working_functions_and_their_docstrings():
    # prime_scipy leaves scipy's import-time docstring rewriting out: the decorated functions work
    # as before (batched linalg, rng-keyword functions, special's ufuncs) and keep their own text
    # (cholesky's without the batching note scipy appends).
    code = ("import numpy as np\nfrom facereg._imports import prime_scipy\nprime_scipy()\n"
            "import scipy.linalg, scipy.special\nfrom scipy.spatial.transform import Rotation\n"
            "a = np.stack([np.eye(3) * 2.0, np.eye(3) * 4.0])\n"
            "print(scipy.linalg.solve(a, np.ones((2, 3, 1)))[:, 0, 0].tolist(), float(scipy.special.gamma(5.0)),\n"
            "      Rotation.random(3, rng=0).as_quat().shape, scipy.linalg.cholesky(a)[:, 0, 0].tolist(),\n"
            "      'Cholesky decomposition' in scipy.linalg.cholesky.__doc__,\n"
            "      'may have additional' in scipy.linalg.cholesky.__doc__)")
    result = _fresh_python(code)
    assert result.stdout.split() == ["[0.5,", "0.25]", "24.0", "(3,", "4)", "[1.4142135623730951,", "2.0]",
                                     "True", "False"], result.stdout + result.stderr
