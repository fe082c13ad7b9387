"""`facereg correct` refuses, before serving, what would make Save overwrite an input."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from facereg.cli import app

runner = CliRunner()


@pytest.mark.parametrize("out, what", [
    ("james.ljson", "the input landmarks"),
    ("template.ljson", "the model's landmarks"),
])
def test_output_that_is_an_input_exits_2_before_serving(menpo_dir, out, what):
    result = runner.invoke(app, ["correct", str(menpo_dir / "james.obj"), str(menpo_dir / "james.ljson"),
                                 "-o", str(menpo_dir / out), "--model", str(menpo_dir / "template.ply"),
                                 "--model-landmarks", str(menpo_dir / "template.ljson"), "--no-browser"])
    assert result.exit_code == 2
    assert f"is {what}, an input: it must not be overwritten; pass another -o" in result.output.replace("\n", "")
    assert "correction tool at" not in result.output


@pytest.mark.parametrize("port", ["-1", "65536"])
def test_bad_port_exits_2(menpo_dir, tmp_path, port):
    result = runner.invoke(app, ["correct", str(menpo_dir / "james.obj"), str(menpo_dir / "james.ljson"),
                                 "-o", str(tmp_path / "o.json"), "--port", port, "--no-browser"])
    assert result.exit_code == 2 and result.output.startswith("error: --port: input should be")
    assert "correction tool at" not in result.output


def test_mark_templates_from_a_scheme_a_name_list_or_a_landmark_file(menpo_dir, tmp_path):
    import json

    from facereg.errors import InputFileError
    from facereg.viewer.session import template_names

    scheme, names = template_names(scheme="facereg48")
    assert scheme == "facereg48" and len(names) == 48
    (tmp_path / "names.json").write_text(json.dumps(["nose", "chin"]))
    assert template_names(names_path=tmp_path / "names.json") == ("custom", ("nose", "chin"))
    assert len(template_names(names_path=menpo_dir / "james.ljson")[1]) == 68
    for content, message in (('["a", "a"]', "names must be unique"),
                             ('[]', "a names file must be a non-empty JSON list of non-empty strings"),
                             ('[1]', "a names file must be a non-empty JSON list of non-empty strings")):
        (tmp_path / "bad.json").write_text(content)
        with pytest.raises(InputFileError) as info:
            template_names(names_path=tmp_path / "bad.json")
        assert info.value.message == message
    with pytest.raises(InputFileError, match="unknown --scheme 'x'; use one of ibug68, facereg48"):
        template_names(scheme="x")


def test_mark_continues_from_an_existing_output_and_refuses_inputs(menpo_dir, tmp_path):
    from facereg.errors import InputFileError
    from facereg.io.landmarks import read_landmarks, write_landmarks
    from facereg.viewer.session import open_mark_session

    fresh = open_mark_session(menpo_dir / "james.obj", tmp_path / "m.json", scheme="ibug68")
    assert fresh.mode == "mark" and not fresh.placed.any()
    # An earlier complete annotation with the same names is the starting point.
    write_landmarks(tmp_path / "m.json", read_landmarks(menpo_dir / "james.ljson", unit="mm"))
    again = open_mark_session(menpo_dir / "james.obj", tmp_path / "m.json", names_path=menpo_dir / "james.ljson")
    assert again.placed.all()
    with pytest.raises(InputFileError, match="already holds other points than the template; pass another -o"):
        open_mark_session(menpo_dir / "james.obj", tmp_path / "m.json", scheme="facereg48")
    result = runner.invoke(app, ["mark", str(menpo_dir / "james.obj"), "--names", str(menpo_dir / "james.ljson"),
                                 "-o", str(menpo_dir / "james.ljson"), "--no-browser"])
    assert result.exit_code == 2
    assert "is the names file, an input: it must not be overwritten" in result.output.replace("\n", "")


def test_preview_is_one_glb_and_not_for_a_batch(tmp_path):
    from facereg.viewer.demo_scene import write_demo_files

    paths = write_demo_files(tmp_path)
    result = runner.invoke(app, ["correct", "--batch", str(tmp_path), "--preview", str(paths["preview"]), "--no-browser"])
    assert result.exit_code == 2
    assert result.output.replace("\n", "") == ("error: --batch reviews a folder: give no INPUT_MESH, LANDMARKS, -o or "
                                               "--preview with it")
    result = runner.invoke(app, ["correct", str(paths["scan"]), str(paths["landmarks"]), "-o", str(tmp_path / "o.json"),
                                 "--preview", str(paths["model"]), "--no-browser"])
    assert result.exit_code == 2 and "--preview takes a .glb (e.g. from facereg export)" in result.output.replace("\n", "")
    assert "correction tool at" not in result.output
