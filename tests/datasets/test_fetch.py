"""`facereg data fap-samples` / `data ict`: pinned files fetched from a local HTTP server on 127.0.0.1
(serving copies of the shared files from a temporary folder), resumed with a Range request, checked
by sha256, and a clear offline error naming --from PATH."""

from __future__ import annotations

import http.server
import shutil
import threading

import pytest
from typer.testing import CliRunner

from facereg.cli import app
from facereg.datasets.fetch import data_set, fetch_data
from facereg.errors import DatasetError

runner = CliRunner()


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Static files with ``Range: bytes=N-`` support; records the ranges asked for."""

    ranges: list

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = self.translate_path(self.path)
        try:
            with open(path, "rb") as handle:
                data = handle.read()
        except OSError:
            self.send_error(404)
            return
        asked = self.headers.get("Range")
        start = int(asked.removeprefix("bytes=").rstrip("-")) if asked else 0
        self.ranges.append((self.path, start))
        self.send_response(206 if asked else 200)
        if asked:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.send_header("Content-Length", str(len(data) - start))
        self.end_headers()
        self.wfile.write(data[start:])


@pytest.fixture()
def server(tmp_path, fap_dir):
    served = tmp_path / "served"
    shutil.copytree(fap_dir, served)
    ranges = []
    handler = type("Handler", (_Handler,), {"ranges": ranges})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), lambda *a: handler(*a, directory=str(served)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", served, ranges
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_fetch_resumes_checks_and_copies(tmp_path, server, fap_dir):
    url, served, ranges = server
    spec = data_set("fap-samples")
    assert len(spec.files) == 20 and all(f.url.startswith("https://raw.githubusercontent.com/") for f in spec.files)
    dest = tmp_path / "dest"
    # half of one file from an interrupted run: continued from there
    (dest / "xface").mkdir(parents=True)
    whole = (fap_dir / "xface" / "joy.fap").read_bytes()
    (dest / "xface" / "joy.fap.part").write_bytes(whole[:10000])
    assert fetch_data("fap-samples", dest=dest, mirror=url) == dest
    for item in spec.files:
        assert (dest / item.path).read_bytes() == (fap_dir / item.path).read_bytes()
    assert ("/xface/joy.fap", 10000) in ranges and not list(dest.rglob("*.part"))
    # complete: nothing fetched again
    ranges.clear()
    fetch_data("fap-samples", dest=dest, mirror=url)
    assert ranges == []
    # a file that is not the pinned one is refused and not kept
    (served / "vreng" / "joy.fap").write_bytes(b"2.1 something else\n")
    with pytest.raises(DatasetError, match=r"vreng/joy.fap from http://127.0.0.1:\d+ is not the pinned file"):
        fetch_data("fap-samples", dest=tmp_path / "other", mirror=url)
    assert not (tmp_path / "other" / "vreng" / "joy.fap").exists()
    # from a local folder, checked the same way
    fetch_data("fap-samples", dest=tmp_path / "copied", from_path=fap_dir)
    assert (tmp_path / "copied" / "greta" / "1-Welcome_1.fap").read_bytes() == (
        fap_dir / "greta" / "1-Welcome_1.fap").read_bytes()


@pytest.mark.parametrize("name", ["fap-samples", "ict"])
def test_offline_names_from_path(name, tmp_path, monkeypatch):
    import socket

    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    with socket.socket() as probe:         # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    result = runner.invoke(app, ["data", name, "--mirror", f"http://127.0.0.1:{port}"])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"error: http://127.0.0.1:{port}/")
    assert result.stderr.rstrip().endswith(f"`facereg data {name} --from PATH`")


def test_fetched_copies_are_found_without_shared(tmp_path, monkeypatch, fap_dir):
    """A fresh machine: no ../shared; what `facereg data ...` fetched is found by the library (and by
    the test fixtures, which use the same find_data), only once complete."""
    from facereg.models.ict import default_ict_source
    from facereg.paths import find_data, missing_data_hint

    monkeypatch.setenv("FACEREG_SHARED", str(tmp_path / "no-shared"))
    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    for name in ("fap-samples", "ict"):
        assert find_data(name) is None
        assert f"run `facereg data {name}` to fetch it" in missing_data_hint(name)
    assert default_ict_source() == tmp_path / "no-shared" / "data" / "ict-facekit" / "FaceXModel.tar.xz"

    fetched = fetch_data("fap-samples", from_path=fap_dir)
    assert fetched == tmp_path / "cache" / "mpeg4-fap-samples" and find_data("fap-samples") == fetched
    (fetched / "vreng" / "surp.fap").unlink()              # a fetch stopped half-way: not found
    assert find_data("fap-samples") is None

    # the ICT files in place with their pinned sizes (sparse stand-ins: only the sizes are looked at)
    folder = tmp_path / "cache" / "ict-facekit"
    for item in data_set("ict").files:
        (folder / item.path).parent.mkdir(parents=True, exist_ok=True)
        with open(folder / item.path, "wb") as handle:
            handle.truncate(item.size)
    assert find_data("ict") == folder and default_ict_source() == folder

    # ../shared wins over the cache
    shared = tmp_path / "no-shared" / "data" / "mpeg4-fap-samples"
    shutil.copytree(fap_dir, shared)
    assert find_data("fap-samples") == shared


def test_fixture_skip_reason_names_the_command(tmp_path, monkeypatch, fap_dir):
    import importlib.util
    from pathlib import Path

    # tests/conftest.py by its path (other folders have a conftest module too): what the
    # ict_archive / fap_dir fixtures call
    spec = importlib.util.spec_from_file_location("root_conftest", Path(__file__).parents[1] / "conftest.py")
    root_conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(root_conftest)
    _need_data = root_conftest._need_data

    monkeypatch.setenv("FACEREG_SHARED", str(tmp_path / "no-shared"))
    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    with pytest.raises(pytest.skip.Exception, match=r"run `facereg data fap-samples` to fetch it"):
        _need_data("fap-samples")
    fetch_data("fap-samples", from_path=fap_dir)
    assert _need_data("fap-samples") == tmp_path / "cache" / "mpeg4-fap-samples"
