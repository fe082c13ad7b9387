"""The command line: info output, version, and user errors as one line with exit status 2."""

from __future__ import annotations

from typer.testing import CliRunner

from facereg import __version__
from facereg.cli import app

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"facereg {__version__}"


def test_info_on_james(menpo_dir):
    result = runner.invoke(app, ["info", str(menpo_dir / "james.obj")])
    assert result.exit_code == 0, result.output
    assert "vertices:        6393" in result.stdout
    assert "faces:           12228 triangles" in result.stdout
    assert "unit:            mm (guessed)" in result.stdout
    assert "UVs + texture (2400x1600 px, 6680 UVs)" in result.stdout


def test_info_on_template(menpo_dir):
    result = runner.invoke(app, ["info", str(menpo_dir / "template.ply")])
    assert result.exit_code == 0, result.output
    assert "vertices:        53349" in result.stdout
    assert "unit:            um (guessed)" in result.stdout
    assert "false colours" in result.stdout
    assert "180069 x 210725 x 148018 um" in result.stdout


def test_user_error_is_one_line_exit_2(tmp_path):
    path = tmp_path / "broken.obj"
    path.write_text("v 0 0 0\nv 1 x 0\nf 1 2 3\n")
    result = runner.invoke(app, ["info", str(path)])
    assert result.exit_code == 2
    assert result.stderr == f"error: {path}: line 2: cannot read vertex '1 x 0' (corrupt or truncated file?)\n"
    assert "Traceback" not in result.output


def test_unit_option(tmp_path):
    path = tmp_path / "m.obj"
    path.write_text("v 0 0 0\nv 0.15 0 0\nv 0 0.2 0\nf 1 2 3\n")
    result = runner.invoke(app, ["info", str(path), "--unit", "mm"])
    assert result.exit_code == 2
    assert "with --unit mm this mesh would be 0.2 mm across, not a face; its size suggests m" in result.stderr
    result = runner.invoke(app, ["info", str(path), "--unit", "m"])
    assert result.exit_code == 0 and "unit:            m (given)" in result.stdout


def test_render_png_and_bad_output(tmp_path):
    import numpy as np
    from PIL import Image

    from facereg.io import save_mesh
    from helpers import grid_mesh

    save_mesh(tmp_path / "g.obj", grid_mesh())
    # g.png is the texture of g.obj: rendering over it is refused, the texture left as it was.
    texture = (tmp_path / "g.png").read_bytes()
    result = runner.invoke(app, ["render", str(tmp_path / "g.obj"), "-o", str(tmp_path / "g.png"), "--size", "64"])
    assert result.exit_code == 2
    assert result.stderr == (f"error: {tmp_path / 'g.png'}: is an input of this command or a file an input uses; "
                             "write the output elsewhere\n")
    assert (tmp_path / "g.png").read_bytes() == texture
    result = runner.invoke(app, ["render", str(tmp_path / "g.obj"), "-o", str(tmp_path / "view.png"), "--size", "64"])
    assert result.exit_code == 0, result.output
    image = np.asarray(Image.open(tmp_path / "view.png"))
    assert image.shape == (64, 64, 3) and (image != 255).any()
    result = runner.invoke(app, ["render", str(tmp_path / "g.obj"), "-o", str(tmp_path / "g.bmp")])
    assert result.exit_code == 2
    assert result.stderr == f"error: {tmp_path / 'g.bmp'}: unsupported output '.bmp'; use .png, .gif or .mp4\n"


def test_sample_is_copied_from_shared_into_the_cache(menpo_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FACEREG_SHARED", str(menpo_dir.parents[1]))
    result = runner.invoke(app, ["data", "sample"])
    assert result.exit_code == 0, result.output
    folder = tmp_path / "cache" / "menpo3d-sample"
    assert result.stdout.strip() == str(folder)
    assert (folder / "james.obj").read_bytes() == (menpo_dir / "james.obj").read_bytes()
    assert (folder / "LICENSE.txt").is_file()


def test_landmark_command_template_to_james(menpo_dir, tmp_path):
    import numpy as np

    from facereg.io.landmarks import read_landmarks

    out = tmp_path / "james.json"
    args = ["landmark", str(menpo_dir / "james.obj"), "--model", str(menpo_dir / "template.ply"),
            "--model-landmarks", str(menpo_dir / "template.ljson"), "-o", str(out)]
    result = runner.invoke(app, args + ["--lam", "0.4"])
    assert result.exit_code == 0, result.output
    found = read_landmarks(out)
    truth = read_landmarks(menpo_dir / "james.ljson", unit="mm")
    assert found.names == truth.names and len(found.names) == 68
    inner = np.linalg.norm(found.positions - truth.positions, axis=1)[17:]
    assert inner.mean() < 6.0          # 4.6 mm measured (bench/landmarks.py, default weights)
    assert "confidence" in found.extras

    bad = runner.invoke(app, args + ["--appearance", "sift"])
    assert bad.exit_code == 2
    assert bad.output.strip().splitlines() == ["error: unknown --appearance 'sift'; use patch or point"]
    assert runner.invoke(app, args + ["--lam", "1.5"]).exit_code == 2
