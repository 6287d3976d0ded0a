"""The static server: serves the scene and the viewer, nothing else, with the right MIME types."""

from __future__ import annotations

import http.client
import os
import select
import socket
import threading
import time

import pytest

from orchestrator import serve as servemod


@pytest.fixture()
def site(tmp_path, request):
    scene = tmp_path / "scene"
    (scene / "L0_0_0").mkdir(parents=True)
    (scene / "manifest.json").write_text('{"format": "cityweb.manifest/1"}')
    (scene / "L0_0_0" / "scene_params.json").write_text("{}")
    (scene / "L0_0_0" / "a.png").write_bytes(b"\x89PNG\r\n\x1a\nfake")
    (scene / ".hidden").write_text("no")
    viewer = tmp_path / "viewer"
    viewer.mkdir()
    (viewer / "index.html").write_text("<!doctype html><title>v</title>")
    (viewer / "main.js").write_text("export const x = 1;\n")
    (viewer / "shader.glsl").write_text("void main(){}\n")
    (tmp_path / "secret.txt").write_text("top secret")
    (scene / "escape").symlink_to(tmp_path / "secret.txt")
    (scene / "escape_dir").symlink_to(tmp_path)
    (scene / "inside").symlink_to(scene / "L0_0_0" / "scene_params.json")
    limits = getattr(request, "param", {})  # indirect parametrisation: threads, timeout, queued
    srv = servemod.serve(scene, "127.0.0.1", 0, viewer_dir=viewer, **limits)
    yield srv
    srv.shutdown()
    srv.server_close()


def raw(srv, target: str, method: str = "GET"):
    """Send the request target byte-for-byte (no client-side normalisation)."""
    host, port = srv.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    conn.putrequest(method, target, skip_host=False, skip_accept_encoding=True)
    conn.endheaders()
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, dict(r.getheaders()), body


def test_binds_loopback_by_default(site):
    assert site.server_address[0] == "127.0.0.1"
    assert site.url.startswith("http://127.0.0.1:")


def test_serves_scene_and_viewer_with_mime_types(site):
    st, h, body = raw(site, "/scene/manifest.json")
    assert st == 200 and h["Content-Type"] == "application/json" and b"cityweb" in body
    st, h, _ = raw(site, "/viewer/main.js")
    assert st == 200 and h["Content-Type"].startswith("text/javascript")
    assert h["X-Content-Type-Options"] == "nosniff"
    st, h, _ = raw(site, "/viewer/index.html")
    assert st == 200 and h["Content-Type"].startswith("text/html")
    st, h, _ = raw(site, "/viewer/shader.glsl")
    assert st == 200 and h["Content-Type"].startswith("text/plain")
    st, h, body = raw(site, "/scene/L0_0_0/a.png")
    assert st == 200 and h["Content-Type"] == "image/png" and h["Content-Length"] == str(len(body))
    st, _, _ = raw(site, "/viewer/")
    assert st == 200


def test_root_redirects_to_viewer(site):
    st, h, _ = raw(site, "/")
    assert st == 302 and h["Location"].startswith("/viewer/index.html?manifest=/scene/")
    st, h, _ = raw(site, "/viewer")
    assert st == 302 and h["Location"] == "/viewer/"


def test_head_has_length_and_no_body(site):
    st, h, body = raw(site, "/scene/manifest.json", "HEAD")
    assert st == 200 and int(h["Content-Length"]) > 0 and body == b""


@pytest.mark.parametrize("target", [
    "/scene/../secret.txt",
    "/scene/%2e%2e/secret.txt",
    "/scene/%2E%2E%2Fsecret.txt",
    "/scene/L0_0_0/..%2f..%2fsecret.txt",
    "/scene/L0_0_0/%2e%2e%5c%2e%2e%5csecret.txt",
    "/scene/./manifest.json",
    "/viewer/../scene/manifest.json",
    "/../secret.txt",
    "/%2e%2e/secret.txt",
    "//etc/passwd",
    "http://example.com/scene/manifest.json",
    "/scene/manifest.json%00.png",
])
def test_refuses_traversal(site, target):
    st, _, body = raw(site, target)
    assert st in (400, 403, 404), (target, st)
    assert b"top secret" not in body


@pytest.mark.parametrize("target", [
    "/scene/escape", "/scene/escape_dir/secret.txt", "/scene/.hidden", "/etc/passwd",
    "/secret.txt", "/scene/nope.json", "/scene/%252e%252e/secret.txt", "/scene/L0_0_0/",
])
def test_not_found(site, target):
    st, _, body = raw(site, target)
    assert st == 404, (target, st)
    assert b"top secret" not in body


def test_symlink_inside_tree_is_served(site):
    st, _, body = raw(site, "/scene/inside")
    assert st == 200 and body == b"{}"


def test_only_get_and_head(site):
    st, h, _ = raw(site, "/scene/manifest.json", "POST")
    assert st == 405 and h["Allow"] == "GET, HEAD"


def test_resolve_unit(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "f.js").write_text("1")
    assert servemod.resolve(tmp_path, "a/f.js") == (tmp_path / "a" / "f.js").resolve()
    for bad, status in [("../x", 403), ("a/../../x", 403), ("a\\..\\x", 403), ("a/f.js\x00", 403),
                        ("a/.git", 404), ("a/missing", 404)]:
        with pytest.raises(servemod.Refused) as e:
            servemod.resolve(tmp_path, bad)
        assert e.value.status == status, bad


def test_real_viewer_folder_serves_modules(tmp_path):
    (tmp_path / "manifest.json").write_text("{}")
    srv = servemod.serve(tmp_path, "127.0.0.1", 0)
    try:
        js = sorted(p.name for p in servemod.VIEWER_DIR.glob("*.js"))
        assert js, "viewer/ has no modules"
        st, h, _ = raw(srv, f"/viewer/{js[0]}")
        assert st == 200 and h["Content-Type"].startswith("text/javascript")
        st, h, _ = raw(srv, "/viewer/index.html")
        assert st == 200
    finally:
        srv.shutdown()
        srv.server_close()


def test_cli_errors_and_parser(tmp_path, capsys):
    assert servemod.main([str(tmp_path / "missing")]) == 2
    assert "scene folder not found" in capsys.readouterr().err
    assert servemod.main([str(tmp_path)]) == 2
    assert "manifest not found" in capsys.readouterr().err
    # port already taken: a one-line error, not a traceback
    (tmp_path / "manifest.json").write_text("{}")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert servemod.main([str(tmp_path), "--port", str(port)]) == 2
        assert "cannot bind" in capsys.readouterr().err
    import argparse
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd")
    servemod.add_parser(sub)
    args = p.parse_args(["serve", str(tmp_path), "--port", "0"])
    assert args.host == "127.0.0.1" and args.port == 0 and args.fn is servemod.cmd_serve
    assert os.path.isdir(servemod.VIEWER_DIR)


def connect(srv) -> socket.socket:
    return socket.create_connection(srv.server_address[:2], timeout=10)


def responses(sock: socket.socket) -> list[tuple[int, dict, bytes]]:
    """Every response on a connection until the server closes it (framed by Content-Length)."""
    f = sock.makefile("rb")
    out = []
    while status := f.readline():
        headers = {}
        while (line := f.readline()) not in (b"\r\n", b""):
            k, _, v = line.decode("latin-1").partition(":")
            headers[k.strip().lower()] = v.strip()
        out.append((int(status.split()[1]), headers, f.read(int(headers.get("content-length", 0)))))
    return out


def closed_within(sock: socket.socket, seconds: float) -> bool:
    """Whether the server closes the connection (EOF, no bytes) within ``seconds``."""
    if not select.select([sock], [], [], seconds)[0]:
        return False
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True


@pytest.mark.parametrize("target", ["/scene/" + "a" * 300, "/scene/L0_0_0/" + "b" * 300 + "/x.json",
                                    "/viewer/" + "c" * 300, "/scene/" + "/".join(["d" * 200] * 30)])
def test_overlong_name_or_path_is_answered(site, target):
    st, _, _ = raw(site, target)
    assert st in (404, 414), st
    assert raw(site, "/scene/manifest.json")[0] == 200


def test_post_body_is_not_taken_for_the_next_request(site):
    smuggled = b"GET /scene/manifest.json HTTP/1.1\r\nHost: x\r\n\r\n"
    with connect(site) as s:
        s.sendall(b"POST /scene/manifest.json HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n%s"
                  b"GET /viewer/main.js HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
                  % (len(smuggled), smuggled))
        got = responses(s)
    assert [st for st, _, _ in got] in ([405], [405, 200]), got
    assert got[0][1]["allow"] == "GET, HEAD"
    if len(got) == 1:
        assert got[0][1]["connection"] == "close"
    else:
        assert got[1][2] == b"export const x = 1;\n"  # the GET's own answer, not the smuggled one


@pytest.mark.parametrize("header, status", [
    ("Content-Length: 100000000", 413), ("Transfer-Encoding: chunked", 411),
    ("Content-Length: 5\r\nContent-Length: 6", 400), ("Content-Length: -1", 400)])
def test_unframed_or_large_body_is_refused_and_closed(site, header, status):
    with connect(site) as s:
        s.sendall(f"POST /scene/manifest.json HTTP/1.1\r\nHost: x\r\n{header}\r\n\r\n".encode())
        got = responses(s)
    assert [st for st, _, _ in got] == [status] and got[0][1]["connection"] == "close"


@pytest.mark.parametrize("site", [{"threads": 4, "timeout": 0.5}], indirect=True)
def test_half_sent_requests_do_not_grow_threads(site):
    base = threading.active_count()  # the pool is already running
    stalled = [connect(site) for _ in range(64)]
    try:
        for s in stalled:
            s.sendall(b"GET /scene/manif")
        peak, end = base, time.monotonic() + 0.5
        while time.monotonic() < end:
            peak = max(peak, threading.active_count())
            time.sleep(0.01)
        assert peak <= base, (peak, base)
        st, _, body = raw(site, "/scene/manifest.json")  # waits for a worker, then is served
        assert st == 200 and b"cityweb" in body
        assert all(closed_within(s, 5) for s in stalled)
    finally:
        for s in stalled:
            s.close()
    assert threading.active_count() <= base


@pytest.mark.parametrize("site", [{"timeout": 0.3}], indirect=True)
def test_idle_and_trickling_connections_are_closed(site):
    with connect(site) as s:  # never sends anything
        assert closed_within(s, 5)
    host, port = site.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    conn.request("GET", "/scene/manifest.json")
    r = conn.getresponse()
    assert r.status == 200 and r.read() and not r.will_close
    assert closed_within(conn.sock, 5)  # idle keep-alive connection after a response
    conn.close()
    with connect(site) as s:  # one byte at a time: the deadline is per request, not per byte
        end = time.monotonic() + 5
        for byte in b"GET /scene/manifest.json HTTP/1.1\r\nHost: x" * 10:
            assert time.monotonic() < end, "trickling connection kept open"
            try:
                s.sendall(bytes([byte]))
            except OSError:  # reset by the server: closed
                break
            if closed_within(s, 0.05):
                break
        else:
            pytest.fail("trickling connection kept open")


@pytest.mark.parametrize("site", [{"threads": 1, "queued": 1, "timeout": 1.0}], indirect=True)
def test_connections_beyond_pool_and_queue_get_503(site):
    host, port = site.server_address[:2]
    busy = http.client.HTTPConnection(host, port, timeout=10)
    busy.request("GET", "/scene/manifest.json")  # answered: the one worker now holds this connection
    assert busy.getresponse().read()
    with connect(site) as waiting, connect(site) as refused:
        got = responses(refused)
        assert [st for st, _, _ in got] == [503] and got[0][1]["connection"] == "close"
        assert closed_within(waiting, 5)  # it sent nothing: closed at its deadline
    busy.close()
    assert raw(site, "/scene/manifest.json")[0] == 200
