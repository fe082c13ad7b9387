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
    assert result.exit_code == 2 and "is not a port number" in result.output
