"""`facereg landmarks convert IN OUT`: between facereg JSON, MeshLab .pp and menpo .ljson."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from facereg.cli import app
from facereg.io.landmarks import read_landmarks

runner = CliRunner()


def test_ljson_to_pp_to_json_and_back_keeps_names_and_positions(menpo_dir, tmp_path):
    source = read_landmarks(menpo_dir / "james.ljson", unit="mm")
    chain = [menpo_dir / "james.ljson", tmp_path / "a.pp", tmp_path / "b.json", tmp_path / "c.ljson"]
    for a, b in zip(chain, chain[1:]):
        result = runner.invoke(app, ["landmarks", "convert", str(a), str(b), "--unit", "mm"])
        assert result.exit_code == 0, result.output
        assert f"{b}: 68 landmarks (ibug68)" in result.output.replace("\n", "")
    for path in chain[1:]:
        back = read_landmarks(path, unit="mm")
        assert back.names == source.names
        assert np.allclose(back.positions, source.positions, atol=1e-5)


def test_out_unit_scales_the_written_positions(menpo_dir, tmp_path):
    result = runner.invoke(app, ["landmarks", "convert", str(menpo_dir / "james.ljson"), str(tmp_path / "cm.pp"),
                                 "--unit", "mm", "--out-unit", "cm"])
    assert result.exit_code == 0, result.output
    source = read_landmarks(menpo_dir / "james.ljson", unit="mm")
    assert np.allclose(read_landmarks(tmp_path / "cm.pp", unit="cm").positions, source.positions, atol=1e-4)
    assert np.allclose(read_landmarks(tmp_path / "cm.pp", unit="mm").positions * 10, source.positions, atol=1e-3)


@pytest.mark.parametrize("out, message", [
    ("same", "is IN, an input: it must not be overwritten; pass another OUT"),
    ("x.obj", "not a landmark file name; give OUT a .json, .pp, .ljson name"),
    ("missing/x.json", "does not exist; create it or pass another OUT"),
])
def test_bad_outputs_exit_2_with_one_line(menpo_dir, tmp_path, out, message):
    source = tmp_path / "in.json"
    runner.invoke(app, ["landmarks", "convert", str(menpo_dir / "james.ljson"), str(source), "--unit", "mm"])
    before = source.read_bytes()
    target = source if out == "same" else tmp_path / out
    result = runner.invoke(app, ["landmarks", "convert", str(source), str(target)])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) <= 2 and lines[0].startswith("error: ") and message in " ".join(lines)
    assert source.read_bytes() == before
