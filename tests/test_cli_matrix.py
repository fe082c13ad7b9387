"""Bad values for every option of every command: exit 2, one ``error:`` line, nothing written.

The matrix is built from the command tree itself, so a new option is covered (and a numeric option
without bounds fails `test_every_numeric_option_is_bounded`).
"""

from __future__ import annotations

import os

import pytest
import typer.main
from typer.testing import CliRunner

from facereg.cli import app

runner = CliRunner()
ROOT = typer.main.get_command(app)
#: Options whose value is free text or a path (checked by the command, not by a range).
CHOICES = {"--unit": "furlong", "--model-unit": "furlong", "--method": "bogus", "--ease": "bogus",
           "--appearance": "bogus", "--alphabet": "klingon", "--landmarks": "bogus", "--base": "bogus",
           "--expressions": "boredom", "--parts": "bogus", "--sequence": "boredom",
           "--expression": "bogus=1", "--weights": "bogus=1", "--frame": "bogus"}
#: Commands that would start a server or fetch data when given good values (not run here).
SKIP = {("correct",), ("data", "sample"), ("data", "ict"), ("data", "fap-samples")}


def _commands(group=ROOT, path=()):
    for name, command in sorted(group.commands.items()):
        if hasattr(command, "commands"):
            yield from _commands(command, path + (name,))
        else:
            yield path + (name,), command


def _annotation(param):
    descriptor = getattr(param, "type_descriptor", None)
    return getattr(descriptor, "annotation", None)


def _numeric(param):
    return param.param_type_name == "option" and _annotation(param) in (int, float)


def _required_argv(path, command, folder):
    """Values for the required parameters: missing files under `folder`, a plain word otherwise."""
    from pathlib import Path

    argv = list(path)
    for param in command.params:
        if not param.required:
            continue
        value = str(folder / f"missing-{param.name}.obj") if _annotation(param) is Path else "s00"
        if param.param_type_name == "argument":
            argv.append(value)
        else:
            argv += [param.opts[0], value]
    return argv


def _bad_values(param):
    values = ["nan", "inf", "-inf", "abc", "1e400"]
    low, high = _bounds(param)
    if low is not None:
        values.append(str(low - 1) if isinstance(low, int) else repr(low - 1.0))
    if high is not None:
        values.append(str(high + 1) if isinstance(high, int) else repr(high * 10 + 1))
    return values


def _bounds(param):
    return getattr(param, "min", None), getattr(param, "max", None)


def _matrix():
    cases = []
    for path, command in _commands():
        if path in SKIP:
            continue
        for param in command.params:
            if param.param_type_name != "option" or not param.opts or param.opts[0] == "--help":
                continue
            flag = max(param.opts, key=len)
            if _numeric(param):
                cases += [pytest.param(path, flag, value, id=f"{' '.join(path)} {flag} {value}")
                          for value in _bad_values(param)]
            elif flag in CHOICES:
                cases.append(pytest.param(path, flag, CHOICES[flag], id=f"{' '.join(path)} {flag} {CHOICES[flag]}"))
    return cases


MATRIX = _matrix()


def test_the_matrix_covers_every_command():
    covered = {case.values[0] for case in MATRIX}
    with_numbers = {path for path, command in _commands() if path not in SKIP and any(map(_numeric, command.params))}
    assert with_numbers <= covered and len(MATRIX) > 150


def test_every_numeric_option_is_bounded():
    unbounded = [f"{' '.join(path)} {max(p.opts, key=len)}" for path, command in _commands()
                 for p in command.params if _numeric(p) and _bounds(p) == (None, None)]
    assert unbounded == []


@pytest.mark.parametrize("path, flag, value", MATRIX)
def test_bad_option_value_is_one_line_exit_2(tmp_path, path, flag, value):
    command = dict(_commands())[path]
    argv = _required_argv(path, command, tmp_path) + [flag, value]
    result = runner.invoke(app, argv)
    assert result.exit_code == 2, (argv, result.output)
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), (argv, result.stderr)
    assert "Traceback" not in result.output and not isinstance(result.exception, (ValueError, TypeError,
                                                                                   AttributeError, KeyError))
    assert os.listdir(tmp_path) == []   # nothing written, not even a temporary file


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_message_names_the_option(tmp_path, value):
    result = runner.invoke(app, ["caricature", "--dataset", str(tmp_path), "--person", "s00", "-o",
                                 str(tmp_path / "c.obj"), "--factor", value])
    assert result.exit_code == 2
    assert result.stderr.startswith("error: --factor: ")
    if value == "nan":   # not a bound it broke
        assert result.stderr.startswith("error: --factor: 'nan' is not a number; see `")


def test_unbounded_float_nan_is_refused_before_any_work(tmp_path):
    result = runner.invoke(app, ["ict", "instance", str(tmp_path / "i.obj"), "--expression", "jawOpen=nan"])
    assert result.exit_code == 2 and result.stderr.startswith("error: bad --expression 'jawOpen=nan'")
    assert os.listdir(tmp_path) == []


def test_render_size_is_bounded_by_memory(tmp_path):
    result = runner.invoke(app, ["render", str(tmp_path / "m.obj"), "-o", str(tmp_path / "r.png"),
                                 "--size", "8192", "--antialias", "8"])
    assert result.exit_code == 2
    assert "would need about 256.0 GiB" in result.stderr and result.stderr.count("\n") == 1


def test_missing_option_and_unknown_command_are_one_line():
    result = runner.invoke(app, ["register", "a.obj", "a.json"])
    assert result.exit_code == 2
    assert result.stderr.startswith("error: missing option '-o' / '--out'; see `") and result.stderr.count("\n") == 1
    result = runner.invoke(app, ["bogus"])
    assert result.exit_code == 2 and result.stderr.startswith("error: no such command 'bogus'")


def test_memory_and_disk_errors_are_one_line(tmp_path, monkeypatch):
    import errno

    import facereg.mpeg4.recipes as recipes

    def out_of_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(recipes, "phonemes_to_fap_stream", out_of_memory)
    result = runner.invoke(app, ["mpeg4", "fap-visemes", "p a", "-o", str(tmp_path / "v.fap")])
    assert result.exit_code == 2
    assert result.stderr.startswith("error: not enough memory") and result.stderr.count("\n") == 1

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "v.fap"))

    monkeypatch.setattr(recipes, "phonemes_to_fap_stream", disk_full)
    result = runner.invoke(app, ["mpeg4", "fap-visemes", "p a", "-o", str(tmp_path / "v.fap")])
    assert result.exit_code == 2
    assert result.stderr == (f"error: {tmp_path / 'v.fap'}: No space left on device; check free space and "
                             "permissions, or choose another path\n")
    assert os.listdir(tmp_path) == []
