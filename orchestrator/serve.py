"""``python -m orchestrator serve SCENE``: a small static server for the viewer and one scene.

It serves exactly two trees and nothing else:

    /viewer/...   the WebGL2 viewer (this repository's ``viewer/`` folder)
    /scene/...    the packaged scene folder (``manifest.json`` and the baked block folders)
    /             redirects to ``/viewer/index.html?manifest=/scene/manifest.json``

Any other path, any ``..`` or ``.`` segment, a backslash, a NUL, a dot-file, an absolute or
percent-encoded traversal, and a symlink whose target leaves its tree answer 404 (403 for a path
that is syntactically a traversal), and so does a name too long for the file system. Only GET and
HEAD are allowed. It binds 127.0.0.1 unless told otherwise.

A stalled or hostile client must not exhaust it: connections share a fixed pool of ``threads``
workers, up to ``queued`` more wait for one and any beyond get 503; a request (line, headers and
body), and the idle wait before it on a keep-alive connection, must arrive within ``timeout``
seconds or the connection is closed; a body up to ``MAX_BODY`` bytes is read and dropped, anything
else is refused with ``Connection: close``, so no body is ever taken for the next request. Use from
tests:

    srv = serve(scene_dir, "127.0.0.1", 0)      # port 0: any free port; serving in a thread
    srv = serve(scene_dir, port=0, threads=4, timeout=0.5)   # limits (defaults: the constants below)
    srv.url                                       # "http://127.0.0.1:PORT"
    srv.shutdown(); srv.server_close()
"""

from __future__ import annotations

import argparse
import email.utils
import io
import os
import queue
import socket
import sys
import threading
import time
import urllib.parse
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

VIEWER_DIR = Path(__file__).resolve().parent.parent / "viewer"
MANIFEST_NAME = "manifest.json"

MIME = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".glsl": "text/plain; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
    ".md": "text/plain; charset=utf-8",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".webp": "image/webp",
    ".svg": "image/svg+xml",
    ".ico": "image/x-icon",
    ".bin": "application/octet-stream",
    ".npy": "application/octet-stream",
    ".wasm": "application/wasm",
    ".gz": "application/gzip",
}

_CHUNK = 1 << 16

MAX_THREADS = 32        # worker threads: connections handled at once
MAX_QUEUED = 128        # accepted connections that may wait for a worker; beyond: 503
REQUEST_TIMEOUT = 5.0   # seconds for a whole request to arrive (and for each send of a response)
MAX_BODY = 64 * 1024    # request bodies up to this are read and dropped; larger: 413

_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nRetry-After: 1\r\n"
         b"Connection: close\r\n\r\n")


class _Redirect(Exception):
    def __init__(self, location: str):
        super().__init__(location)
        self.location = location


class Refused(Exception):
    def __init__(self, status: HTTPStatus):
        super().__init__(status.phrase)
        self.status = status


def resolve(root: Path, rel: str) -> Path:
    """Map a decoded URL path below a tree to a real file in it, or raise ``Refused``.

    ``rel`` is the part after the tree's prefix, already percent-decoded exactly once.
    """
    if "\x00" in rel or "\\" in rel:
        raise Refused(HTTPStatus.FORBIDDEN)
    parts = rel.split("/")
    if any(p in ("..", ".") for p in parts):
        raise Refused(HTTPStatus.FORBIDDEN)
    parts = [p for p in parts if p]
    if any(p.startswith(".") for p in parts):  # dot-files and dot-folders: never served
        raise Refused(HTTPStatus.NOT_FOUND)
    if parts and (":" in parts[0] or os.path.isabs(parts[0])):  # drive letters and the like
        raise Refused(HTTPStatus.FORBIDDEN)
    root_real = Path(os.path.realpath(root))
    try:
        target = Path(os.path.realpath(root_real.joinpath(*parts))) if parts else root_real
        if not target.is_relative_to(root_real):  # a symlink (or anything) escaping the tree
            raise Refused(HTTPStatus.NOT_FOUND)
        if target.is_dir():
            target = target / "index.html"
        if not target.is_file():
            raise Refused(HTTPStatus.NOT_FOUND)
    except OSError:  # e.g. a name or path longer than the file system allows (ENAMETOOLONG)
        raise Refused(HTTPStatus.NOT_FOUND) from None
    return target


class _DeadlineReader(io.RawIOBase):
    """Socket reads against one deadline per request.

    A plain socket timeout restarts with every byte, so a client trickling its headers would hold a
    worker forever; here each read gets only the time left. Past the deadline, bytes that have
    already arrived are still taken (a connection that waited in the queue keeps its request).
    """

    def __init__(self, sock: socket.socket, io_timeout: float, deadline: float):
        self.sock, self.io_timeout, self.deadline = sock, io_timeout, deadline

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        try:
            self.sock.settimeout(max(self.deadline - time.monotonic(), 0.0))
            return self.sock.recv_into(b)
        except BlockingIOError:
            raise TimeoutError("request deadline passed") from None
        finally:
            self.sock.settimeout(self.io_timeout)  # for the response: a fresh timeout per send


class Handler(BaseHTTPRequestHandler):
    server_version = "cityweb-serve/1"
    protocol_version = "HTTP/1.1"
    trees: dict[str, Path] = {}
    quiet = True

    def __init__(self, request, client_address, server, accepted: float):
        self._accepted = accepted
        super().__init__(request, client_address, server)

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # its reads would each get a fresh timeout
        timeout = self.server.request_timeout
        self._reader = _DeadlineReader(self.connection, timeout, self._accepted + timeout)
        self.rfile = io.BufferedReader(self._reader)

    def handle_one_request(self) -> None:
        super().handle_one_request()
        self._reader.deadline = time.monotonic() + self.server.request_timeout  # the next request's

    def parse_request(self) -> bool:
        """Parse as usual, then read and drop any body: left unread, it would be taken for the next
        request. A body that cannot be framed or is too large is refused and the connection closed."""
        if not super().parse_request():
            return False
        if "Transfer-Encoding" in self.headers:
            self.send_error(HTTPStatus.LENGTH_REQUIRED)
            return False
        lengths = {v.strip() for v in self.headers.get_all("Content-Length", ())}
        if len(lengths) > 1 or not all(v.isascii() and v.isdigit() for v in lengths):
            self.send_error(HTTPStatus.BAD_REQUEST, "Bad Content-Length")
            return False
        size = int(lengths.pop()) if lengths else 0
        if size > MAX_BODY:
            self.send_error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE)
            return False
        if len(self.rfile.read(size)) < size:  # the client hung up mid-body
            self.close_connection = True
            return False
        return True

    def log_message(self, fmt, *args):  # noqa: D401 - keep test output clean
        if not self.quiet:
            super().log_message(fmt, *args)

    def _send_error(self, status: HTTPStatus) -> None:
        body = f"{status.value} {status.phrase}\n".encode()
        self.send_response(status)
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _redirect(self, location: str) -> None:
        self.send_response(HTTPStatus.FOUND)
        self.send_header("Location", location)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _route(self) -> Path | None:
        raw = urllib.parse.urlsplit(self.path)
        if raw.scheme or raw.netloc:  # absolute-form request target
            raise Refused(HTTPStatus.FORBIDDEN)
        path = raw.path
        if not path.startswith("/") or path.startswith("//"):
            raise Refused(HTTPStatus.FORBIDDEN)
        decoded = urllib.parse.unquote(path, errors="strict")
        if decoded in ("/", ""):
            return None
        for prefix, root in self.trees.items():
            head = f"/{prefix}"
            if decoded == head:
                raise _Redirect(head + "/")
            if decoded.startswith(head + "/"):
                return resolve(root, decoded[len(head) + 1:])
        # a traversal outside any tree is still a traversal
        if ".." in decoded.split("/") or "\\" in decoded or "\x00" in decoded:
            raise Refused(HTTPStatus.FORBIDDEN)
        raise Refused(HTTPStatus.NOT_FOUND)

    def _serve(self, send_body: bool) -> None:
        try:
            target = self._route()
        except _Redirect as r:
            self._redirect(r.location)
            return
        except Refused as e:
            self._send_error(e.status)
            return
        except (UnicodeDecodeError, ValueError):
            self._send_error(HTTPStatus.BAD_REQUEST)
            return
        if target is None:
            self._redirect(f"/viewer/index.html?manifest=/scene/{MANIFEST_NAME}")
            return
        ctype = MIME.get(target.suffix.lower(), "application/octet-stream")
        try:
            f = open(target, "rb")
        except OSError:
            self._send_error(HTTPStatus.NOT_FOUND)
            return
        with f:
            st = os.fstat(f.fileno())
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(st.st_size))
            self.send_header("Last-Modified", email.utils.formatdate(st.st_mtime, usegmt=True))
            self.send_header("Cache-Control", "no-cache")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if send_body:
                while chunk := f.read(_CHUNK):
                    self.wfile.write(chunk)

    def do_GET(self):  # noqa: N802
        self._serve(True)

    def do_HEAD(self):  # noqa: N802
        self._serve(False)

    def _not_allowed(self):
        self.send_response(HTTPStatus.METHOD_NOT_ALLOWED)
        self.send_header("Allow", "GET, HEAD")
        self.send_header("Content-Length", "0")
        self.end_headers()

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed


class Server(HTTPServer):
    """An HTTP server whose connections share a fixed pool of worker threads.

    One thread per connection would let stalled clients pile up threads without bound; here at
    most ``threads`` connections are handled at once, up to ``queued`` more wait for a worker, and
    any beyond are answered 503 by the accepting thread, which never waits on a client.
    """

    allow_reuse_address = True
    request_queue_size = MAX_QUEUED  # listen backlog: a burst of connects waits, not SYN retries

    def __init__(self, server_address, handler, threads: int = MAX_THREADS,
                 timeout: float = REQUEST_TIMEOUT, queued: int = MAX_QUEUED):
        self.threads, self.request_timeout, self.queued = threads, timeout, queued
        self._pending: queue.SimpleQueue = queue.SimpleQueue()  # set first: a failed bind closes
        super().__init__(server_address, handler)
        for i in range(threads):
            threading.Thread(target=self._work, name=f"cityweb-serve-{i}", daemon=True).start()

    def process_request(self, request, client_address) -> None:
        if self._pending.qsize() >= self.queued:
            self._refuse(request)
        else:
            self._pending.put((request, client_address, time.monotonic()))

    def _refuse(self, request) -> None:
        try:
            request.setblocking(False)
            request.send(_BUSY)
            request.recv(_CHUNK)  # what the client already sent: unread at close, it would be a reset
        except OSError:
            pass
        self.shutdown_request(request)

    def _work(self) -> None:
        while (item := self._pending.get()) is not None:
            request, client_address, accepted = item
            try:
                self.RequestHandlerClass(request, client_address, self, accepted)
            except Exception:
                self.handle_error(request, client_address)
            finally:
                self.shutdown_request(request)

    def server_close(self) -> None:
        """Close the listening socket, drop the connections still waiting, and stop the workers."""
        super().server_close()
        while True:
            try:
                item = self._pending.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                self.shutdown_request(item[0])
        for _ in range(self.threads):
            self._pending.put(None)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{port}"


def make_server(scene_dir: str | os.PathLike, host: str = "127.0.0.1", port: int = 8000,
                viewer_dir: str | os.PathLike | None = None, quiet: bool = True, *,
                threads: int = MAX_THREADS, timeout: float = REQUEST_TIMEOUT,
                queued: int = MAX_QUEUED) -> Server:
    """A server (not yet serving) for ``scene_dir`` under /scene and the viewer under /viewer."""
    scene = Path(scene_dir)
    if not scene.is_dir():
        raise FileNotFoundError(f"{scene}: scene folder not found")
    viewer = Path(viewer_dir) if viewer_dir is not None else VIEWER_DIR
    handler = type("BoundHandler", (Handler,), {
        "trees": {"viewer": viewer.resolve(), "scene": scene.resolve()}, "quiet": quiet})
    cls = Server
    if ":" in host:
        cls = type("Server6", (Server,), {"address_family": socket.AF_INET6})
    return cls((host, port), handler, threads, timeout, queued)


def serve(scene_dir: str | os.PathLike, host: str = "127.0.0.1", port: int = 0,
          viewer_dir: str | os.PathLike | None = None, quiet: bool = True, *,
          threads: int = MAX_THREADS, timeout: float = REQUEST_TIMEOUT,
          queued: int = MAX_QUEUED) -> Server:
    """Start serving in a daemon thread and return the server (``.url``, ``.shutdown()``)."""
    srv = make_server(scene_dir, host, port, viewer_dir, quiet, threads=threads, timeout=timeout,
                      queued=queued)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05},
                     name="cityweb-serve", daemon=True).start()
    return srv


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``serve`` subcommand to an argparse subparsers object (sets ``fn``)."""
    p = subparsers.add_parser("serve", help="serve a packaged scene and the WebGL2 viewer")
    p.add_argument("scene", help="packaged scene folder (holds manifest.json)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any free)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--verbose", action="store_true", help="log every request")
    p.set_defaults(fn=cmd_serve)
    return p


def cmd_serve(args) -> int:
    scene = Path(args.scene)
    if not scene.is_dir():
        print(f"error: {scene}: scene folder not found", file=sys.stderr)
        return 2
    if not (scene / MANIFEST_NAME).is_file():
        print(f"error: {scene / MANIFEST_NAME}: manifest not found (is this a packaged scene?)",
              file=sys.stderr)
        return 2
    try:
        srv = make_server(scene, args.host, args.port, quiet=not args.verbose)
    except OSError as e:
        print(f"error: {args.host}:{args.port}: cannot bind ({e.strerror or e})", file=sys.stderr)
        return 2
    print(f"serving {scene.resolve()} at {srv.url}/  (viewer: {srv.url}/viewer/index.html"
          f"?manifest=/scene/{MANIFEST_NAME}); Ctrl-C stops", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.server_close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m orchestrator serve", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    add_parser(sub)
    args = p.parse_args(["serve", *(sys.argv[1:] if argv is None else argv)])
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
