"""Request-level security of the correction server: what another web page, a rebinding DNS name, a
broken or hostile client can and cannot do. Each test talks HTTP (http.client or a raw socket) to a
server started in-process on 127.0.0.1, port 0."""

from __future__ import annotations

import http.client
import json
import socket
import struct
import threading

import numpy as np
import pytest

import facereg.viewer.server as server_module
from facereg.io.landmarks import Landmarks
from facereg.viewer.server import CorrectionSession, serve
from helpers import grid_mesh

GETS = ["/", "/viewer.js", "/api/mesh", "/api/mesh.bin", "/api/landmarks", "/api/texture.jpg"]


def _unchanged(session, before):
    return np.array_equal(session.landmarks.positions, before.positions) and not session.landmarks.pinned.any()


# -- token --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", GETS)
def test_every_get_without_the_token_is_forbidden(running, path):
    client, _, _ = running
    status, _, body = client.get(path, headers={"Cookie": None})
    assert status == 403
    assert json.loads(body)["error"] == "missing or wrong token: open the URL that `facereg correct` (or `mark`) printed"
    wrong = f"{client.server.cookie_name}={'x' * len(client.server.token)}"
    assert client.get(path, headers={"Cookie": wrong})[0] == 403
    assert client.get(path + "?token=guess", headers={"Cookie": None})[0] == 403


def test_post_without_the_token_is_forbidden_and_changes_nothing(running, tmp_path):
    client, session, _ = running
    before = session.landmarks
    status, body = client.post("/api/move", {"index": 1, "point": [0, 0, 0]}, headers={"Cookie": None})
    assert status == 403 and _unchanged(session, before)
    assert client.post("/api/save", headers={"Cookie": "garbage;;=\x7f"})[0] == 403
    assert not (tmp_path / "fixed.json").exists()


def test_url_token_becomes_a_strict_httponly_cookie_and_is_dropped_from_the_url(running):
    client, _, _ = running
    status, headers, _ = client.get(f"/?token={client.server.token}", headers={"Cookie": None})
    assert status == 303 and headers["Location"] == "/"
    cookie = headers["Set-Cookie"]
    assert cookie.startswith(f"{client.server.cookie_name}={client.server.token};")
    attributes = {part.strip() for part in cookie.split(";")[1:]}
    assert {"HttpOnly", "SameSite=Strict", "Path=/"} <= attributes
    # The printed URL is the server's, with the token.
    assert client.server.url == f"http://127.0.0.1:{client.port}/?token={client.server.token}"
    assert len(client.server.token) >= 32


def test_two_servers_have_different_tokens_and_cookie_names(running, tmp_path):
    client, session, _ = running
    other = serve(CorrectionSession(session.mesh, session.landmarks, out_path=tmp_path / "b.json"))
    try:
        assert other.token != client.server.token and other.cookie_name != client.server.cookie_name
    finally:
        other.server_close()


# -- Host (DNS rebinding) -------------------------------------------------------------------------------
@pytest.mark.parametrize("host", ["evil.example", "evil.example:{port}", "127.0.0.1", "127.0.0.1:1",
                                  "localhost", "0.0.0.0:{port}", None])
def test_a_foreign_host_header_is_refused_even_with_the_cookie(running, host):
    client, _, _ = running
    headers = {"Host": None if host is None else host.format(port=client.port)}
    status, _, body = client.get("/api/landmarks", headers=headers)
    assert status == 421
    assert json.loads(body)["error"] == (f"this server answers only to 127.0.0.1:{client.port} and "
                                         f"localhost:{client.port}")
    assert client.post("/api/save", headers=headers)[0] == 421


def test_localhost_and_127_0_0_1_are_both_served(running):
    client, _, _ = running
    for host in (f"127.0.0.1:{client.port}", f"localhost:{client.port}", f"LOCALHOST:{client.port}"):
        assert client.get("/api/landmarks", headers={"Host": host})[0] == 200


# -- Origin (CSRF) ------------------------------------------------------------------------------------
@pytest.mark.parametrize("headers", [
    {"Origin": "http://evil.example"},
    {"Origin": "null"},
    {"Origin": "http://127.0.0.1:1"},
    {"Origin": "https://127.0.0.1:{port}"},
    {"Origin": None},
    {"Origin": None, "Sec-Fetch-Site": "cross-site"},
    {"Origin": None, "Sec-Fetch-Site": "same-site"},
])
def test_posts_from_another_origin_are_refused(running, tmp_path, headers):
    client, session, _ = running
    headers = {k: None if v is None else v.format(port=client.port) for k, v in headers.items()}
    before = session.landmarks
    status, body = client.post("/api/move", {"index": 1, "point": [0, 0, 0]}, headers=headers)
    assert status == 403 and body["error"].startswith(("requests from", "a POST needs an Origin"))
    assert client.post("/api/save", headers=headers)[0] == 403
    assert _unchanged(session, before) and not (tmp_path / "fixed.json").exists()


def test_same_origin_posts_are_served(running):
    client, _, _ = running
    for headers in ({"Origin": f"http://localhost:{client.port}"}, {"Origin": None, "Sec-Fetch-Site": "same-origin"}):
        assert client.post("/api/accept", {"index": 2}, headers=headers)[0] == 200


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded",
                                          "multipart/form-data; boundary=x", None])
def test_only_json_bodies_are_accepted(running, tmp_path, content_type):
    # text/plain and form posts are what a foreign page can send without a CORS preflight.
    client, session, _ = running
    before = session.landmarks
    status, body = client.post("/api/move", {"index": 1, "point": [0, 0, 0]}, headers={"Content-Type": content_type})
    assert status == 415 and body["error"] == "send the request body as application/json"
    assert client.post("/api/save", headers={"Content-Type": content_type})[0] == 415
    assert _unchanged(session, before) and not (tmp_path / "fixed.json").exists()


def test_responses_forbid_framing_sniffing_and_foreign_scripts(running):
    client, _, _ = running
    _, headers, _ = client.get("/")
    assert headers["X-Frame-Options"] == "DENY" and headers["X-Content-Type-Options"] == "nosniff"
    assert "frame-ancestors 'none'" in headers["Content-Security-Policy"]
    assert "script-src 'self'" in headers["Content-Security-Policy"]
    assert headers["Referrer-Policy"] == "no-referrer"


# -- sizes and lengths ----------------------------------------------------------------------------------
def _raw(client, request: bytes, *, timeout=15.0) -> bytes:
    """Send `request` on a raw socket and read until the server closes it; b"" if it closed silently."""
    with socket.create_connection(("127.0.0.1", client.port), timeout=timeout) as sock:
        sock.sendall(request)
        chunks = []
        while True:
            chunk = sock.recv(65536)
            if not chunk:
                return b"".join(chunks)
            chunks.append(chunk)


def _post_head(client, path, length_header: str) -> bytes:
    return (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{client.port}\r\nCookie: {client.cookie}\r\n"
            f"Origin: {client.origin}\r\nContent-Type: application/json\r\n{length_header}\r\n").encode()


def test_a_huge_body_is_refused_before_it_is_read(running):
    client, _, _ = running
    # 200 MB announced, nothing sent: the answer comes without the server waiting for the body.
    reply = _raw(client, _post_head(client, "/api/move", f"Content-Length: {200 << 20}\r\n"))
    assert reply.startswith(b"HTTP/1.0 413")
    assert b"the limit is 1048576" in reply
    reply = _raw(client, _post_head(client, "/api/move", f"Content-Length: {server_module.MAX_BODY_BYTES + 1}\r\n"))
    assert reply.startswith(b"HTTP/1.0 413")
    # At the limit a body is read (and then judged on its content).
    body = b'{"index": 1, "point": [0, 0, 0]}'
    assert client.post("/api/move", raw=body + b" " * (server_module.MAX_BODY_BYTES - len(body)))[0] == 200


@pytest.mark.parametrize("length, status", [("abc", 400), ("-1", 400), ("1e3", 400), (" ", 400),
                                            ("0x10", 400), (None, 411)])
def test_bad_content_length_is_answered_at_once(running, length, status):
    client, _, _ = running
    header = "" if length is None else f"Content-Length: {length}\r\n"
    reply = _raw(client, _post_head(client, "/api/move", header) + b'{"index": 1}')
    assert reply.startswith(f"HTTP/1.0 {status}".encode())


def test_chunked_bodies_are_refused(running):
    client, _, _ = running
    reply = _raw(client, _post_head(client, "/api/move", "Transfer-Encoding: chunked\r\n") + b"0\r\n\r\n")
    assert reply.startswith(b"HTTP/1.0 411")


# -- slow and silent clients --------------------------------------------------------------------------
@pytest.fixture()
def short_deadline(monkeypatch):
    monkeypatch.setattr(server_module, "REQUEST_DEADLINE_S", 1.0)


def test_a_silent_client_is_hung_up_on_and_does_not_block_others(running, short_deadline):
    client, _, _ = running
    with socket.create_connection(("127.0.0.1", client.port), timeout=20) as silent:
        assert client.get("/api/landmarks")[0] == 200      # served while the silent one waits
        assert silent.recv(100) == b""                     # then the server closes it


def test_a_client_that_stops_mid_body_is_hung_up_on(running, short_deadline):
    client, session, _ = running
    before = session.landmarks
    reply = _raw(client, _post_head(client, "/api/move", "Content-Length: 100\r\n") + b'{"index": 1,', timeout=20)
    # Hung up on (or told its body was short), never served as a move.
    assert reply == b"" or reply.startswith(b"HTTP/1.0 400")
    assert _unchanged(session, before)


def test_a_client_that_never_finishes_its_headers_is_hung_up_on(running, short_deadline):
    client, _, _ = running
    reply = _raw(client, f"GET /api/landmarks HTTP/1.1\r\nHost: 127.0.0.1:{client.port}\r\n".encode(), timeout=20)
    assert b"200 OK" not in reply


# -- values ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path, raw, message", [
    ("/api/move", b'{"index": 100000, "point": [0, 0, 0]}', "no landmark 100000; there are 48"),
    ("/api/move", b'{"index": -1, "point": [0, 0, 0]}', "no landmark -1; there are 48"),
    ("/api/move", b'{"index": true, "point": [0, 0, 0]}', "index must be an integer, got true"),
    ("/api/move", b'{"index": 1.5, "point": [0, 0, 0]}', "index must be an integer, got 1.5"),
    ("/api/move", b'{"index": "3", "point": [0, 0, 0]}', 'index must be an integer, got "3"'),
    ("/api/move", b'{"index": null, "point": [0, 0, 0]}', "index must be an integer, got null"),
    ("/api/move", b'{"index": 1, "point": [NaN, 0, 0]}', "NaN is not allowed; send finite numbers"),
    ("/api/move", b'{"index": 1, "point": [Infinity, 0, 0]}', "Infinity is not allowed; send finite numbers"),
    ("/api/move", b'{"index": 1, "point": [1e999, 0, 0]}', "point must be finite and within 1e+07 mm"),
    ("/api/move", b'{"index": 1, "point": [1e30, 0, 0]}', "point must be finite and within 1e+07 mm"),
    ("/api/move", b'{"index": 1, "point": [0, 0]}', "point must be a list of 3 numbers"),
    ("/api/move", b'{"index": 1, "point": [[0], 0, 0]}', "point must be a list of 3 numbers"),
    ("/api/move", b'{"index": 1, "point": {"x": 0}}', "point must be a list of 3 numbers"),
    ("/api/move", b'{"index": 1}', "/api/move needs point"),
    ("/api/move", b'[1, 2]', "body must be a JSON object"),
    ("/api/move", b'{"index": 1, "point": [0, 0, 0]', "body is not valid JSON (JSONDecodeError)"),
    ("/api/move", b'{"index": 1, "point": "\xff\xfe"}', "body is not valid JSON (UnicodeDecodeError)"),
    ("/api/move", b'[' * 100000 + b']' * 100000, "body is not valid JSON (RecursionError)"),
    ("/api/move", b'{"index": 1, "point": [0, 0, 0], "x": 1}',
     "unexpected fields ['index', 'point', 'x']; /api/move takes ['index', 'point']"),
    ("/api/unpin", b'{"index": -1}', "no landmark -1; there are 48"),
    ("/api/accept", b'{"index": 48}', "no landmark 48; there are 48"),
    ("/api/pick", b'{"origin": [0, 0, 0], "direction": [0, 0, 0]}', "direction must not be zero"),
    ("/api/pick", b'{"origin": [NaN, 0, 0], "direction": [0, 0, 1]}', "NaN is not allowed; send finite numbers"),
    ("/api/visible", b'{"eye": [0, 0, -Infinity]}', "-Infinity is not allowed; send finite numbers"),
    ("/api/quit", b'{"save": "yes"}', "save must be true or false"),
    ("/api/save", b'{"path": "/tmp/elsewhere.json"}', "unexpected fields ['path']; /api/save takes []"),
])
def test_bad_values_are_400_with_a_message_and_change_nothing(running, tmp_path, path, raw, message):
    client, session, _ = running
    before = session.landmarks
    status, body = client.post(path, raw=raw)
    assert status == 400 and body == {"error": message}
    assert _unchanged(session, before)
    assert not (tmp_path / "fixed.json").exists() and not (tmp_path / "elsewhere.json").exists()


def test_unknown_paths_are_404(running):
    client, _, _ = running
    assert client.get("/../../etc/passwd")[0] == 404
    assert client.get("/static/index.html")[0] == 404
    assert client.post("/api/nope")[0] == 404


def test_save_writes_only_the_path_given_at_start(running, tmp_path):
    client, session, _ = running
    status, body = client.post("/api/save")
    assert status == 200 and body["path"] == str(tmp_path / "fixed.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.json"]


# -- clients that go away -------------------------------------------------------------------------------
def test_a_client_that_goes_away_leaves_no_traceback(tmp_path, capfd):
    mesh = grid_mesh(n=300)          # a mesh.bin of ~ 11 MB: far more than the socket buffers hold
    index = np.arange(0, mesh.vertex_count, mesh.vertex_count // 48)[:48]
    landmarks = Landmarks.from_scheme("facereg48", mesh.vertices[index], vertex_index=index)
    server = serve(CorrectionSession(mesh, landmarks, out_path=tmp_path / "out.json"))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    port = server.server_address[1]
    try:
        for _ in range(3):
            sock = socket.create_connection(("127.0.0.1", port), timeout=10)
            sock.sendall(f"GET /api/mesh.bin HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                         f"Cookie: {server.cookie_name}={server.token}\r\n\r\n".encode())
            sock.recv(1000)                           # the transfer has started
            # Close with a reset (linger 0), as a browser tab being closed does.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            sock.close()
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        connection.request("GET", "/api/landmarks", headers={"Cookie": f"{server.cookie_name}={server.token}"})
        assert connection.getresponse().status == 200     # still serving
        connection.close()
    finally:
        server.shutdown()
        server.server_close()
    captured = capfd.readouterr()
    assert "Traceback" not in captured.err and "Error" not in captured.err


def test_handle_error_stays_quiet_for_gone_clients_only(running, capfd):
    client, _, _ = running
    for gone in (BrokenPipeError(), ConnectionResetError(), ConnectionAbortedError()):
        try:
            raise gone
        except OSError:
            client.server.handle_error(None, ("127.0.0.1", 1))
    assert capfd.readouterr().err == ""
    try:
        raise RuntimeError("a real bug")
    except RuntimeError:
        client.server.handle_error(None, ("127.0.0.1", 1))
    assert "a real bug" in capfd.readouterr().err


def test_a_bug_in_an_action_is_a_500_with_a_message_and_a_traceback_in_the_terminal(running, capfd):
    client, session, _ = running

    def broken(current):
        raise ZeroDivisionError("oops")

    session.rematch_function = broken
    status, body = client.post("/api/rematch")
    assert status == 500 and body == {"error": "internal error (ZeroDivisionError); see the terminal"}
    assert "ZeroDivisionError: oops" in capfd.readouterr().err
    assert client.get("/api/landmarks")[0] == 200          # still serving
