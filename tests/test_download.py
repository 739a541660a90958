"""simplerecon.core.download against an HTTP server on 127.0.0.1 (never the internet).

The server emulates a plain file with Range/If-Range support, a connection cut halfway, a response
without Content-Length, a wrong file, a Google Drive confirmation page (form, link and cookie
variants), a login page, and 404.
"""

from __future__ import annotations

import hashlib
import http.server
import json
import os
import threading
import urllib.parse
from pathlib import Path

import pytest

from simplerecon.core.download import (
    DownloadError,
    download,
    drive_file_id,
    parse_drive_confirmation,
    sha256_file,
    user_cache_dir,
)

DATA = bytes(range(256)) * 4096  # 1 MiB, not a multiple of the download chunk boundaries used below
SHA = hashlib.sha256(DATA).hexdigest()


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):  # keep pytest output clean
        pass

    def do_GET(self):
        srv = self.server
        u = urllib.parse.urlsplit(self.path)
        q = {k: v[0] for k, v in urllib.parse.parse_qs(u.query).items()}
        srv.requests.append(
            {
                "path": u.path,
                "query": q,
                "range": self.headers.get("Range"),
                "if_range": self.headers.get("If-Range"),
                "cookie": self.headers.get("Cookie"),
            }
        )
        route = srv.routes.get(u.path)
        if route is None:
            return self._send(404, b"not found", "text/plain")
        getattr(self, "_" + route["mode"])(route, q)

    # -- responses
    def _send(self, code, body, ctype="application/octet-stream", headers=(), length=None, close=False):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        if length is not False:
            self.send_header("Content-Length", str(len(body) if length is None else length))
        for k, v in headers:
            self.send_header(k, v)
        if close or length is False:
            self.send_header("Connection", "close")
            self.close_connection = True
        self.end_headers()
        self.wfile.write(body)
        self.wfile.flush()

    def _file(self, route, q):
        data, etag = route["data"], route.get("etag", '"v1"')
        rng = self.headers.get("Range")
        if_range = self.headers.get("If-Range")
        if rng and (if_range is None or if_range == etag):
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(data):
                return self._send(416, b"", headers=[("Content-Range", f"bytes */{len(data)}")])
            body = data[start:]
            cr = f"bytes {start}-{len(data) - 1}/{len(data)}"
            return self._send(206, body, headers=[("ETag", etag), ("Content-Range", cr), ("Accept-Ranges", "bytes")])
        self._send(200, data, headers=[("ETag", etag), ("Accept-Ranges", "bytes")])

    def _cut(self, route, q):
        """Announces the whole (remaining) file, sends bytes up to half of the file, then closes."""
        data = route["data"]
        route["hits"] = route.get("hits", 0) + 1
        if route.get("cut_times", 10**9) < route["hits"]:
            return self._file(route, q)
        rng = self.headers.get("Range")
        start = int(rng.split("=")[1].split("-")[0]) if rng else 0
        half = len(data) // 2
        body = data[start:half] if start < half else b""
        code = 206 if rng else 200
        headers = [("ETag", '"v1"')]
        if rng:
            headers.append(("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}"))
        self._send(code, body, headers=headers, length=len(data) - start, close=True)

    def _nolength(self, route, q):
        self._send(200, route["data"], length=False)

    def _drive_form(self, route, q):
        if q.get("confirm") == "t" and q.get("uuid") == "u-123":
            return self._file(route, q)
        action = f"http://127.0.0.1:{self.server.server_port}/download"
        page = (
            "<html><body><p>Google Drive can't scan this file for viruses.</p>"
            f'<form id="download-form" action="{action}" method="get">'
            '<input type="submit" id="uc-download-link" value="Download anyway"/>'
            f'<input type="hidden" name="id" value="{q.get("id", "")}">'
            '<input type="hidden" name="export" value="download">'
            '<input type="hidden" name="confirm" value="t">'
            '<input type="hidden" name="uuid" value="u-123"></form></body></html>'
        ).encode()
        self._send(200, page, "text/html; charset=utf-8")

    def _drive_link(self, route, q):
        if q.get("confirm") == "AbC1":
            return self._file(route, q)
        page = (
            b'<html><a id="uc-download-link" href="/uc?export=download&amp;confirm=AbC1&amp;id=FILE">'
            b"Download anyway</a></html>"
        )
        self._send(200, page, "text/html")

    def _drive_cookie(self, route, q):
        if q.get("confirm") == "TOKEN9" and "download_warning_42=TOKEN9" in (self.headers.get("Cookie") or ""):
            return self._file(route, q)
        page = b"<html><p>This file is too large for Google to scan for viruses.</p></html>"
        self._send(200, page, "text/html", headers=[("Set-Cookie", "download_warning_42=TOKEN9; Path=/")])

    def _login(self, route, q):
        self._send(200, b"<html><form action='/signin'><input name='user'></form></html>", "text/html")


@pytest.fixture
def server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.routes, srv.requests = {}, []
    srv.url = f"http://127.0.0.1:{srv.server_port}"
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def _leftovers(folder: Path, keep: str | None = None) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != keep)


def test_full_download_verified_and_atomic(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA}
    out = download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", size=len(DATA), sha256=SHA, progress=False)
    assert out.read_bytes() == DATA
    assert _leftovers(tmp_path) == ["w.ckpt"]  # no .part, .part.json or .lock left
    assert oct(out.stat().st_mode & 0o777) != oct(0o600)  # normal permissions, not mkstemp's
    n = len(server.requests)
    download(f"{server.url}/w.ckpt", out, size=len(DATA), sha256=SHA)  # present and verified: no request
    assert len(server.requests) == n


def test_resumes_partial_download_with_range_and_if_range(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA, "etag": '"v1"'}
    dest = tmp_path / "w.ckpt"
    (tmp_path / "w.ckpt.part").write_bytes(DATA[:300_000])
    url = f"{server.url}/w.ckpt"
    (tmp_path / "w.ckpt.part.json").write_text(json.dumps({"url": url, "etag": '"v1"', "last_modified": None}))
    download(url, dest, sha256=SHA, progress=False)
    assert dest.read_bytes() == DATA
    assert server.requests[-1]["range"] == "bytes=300000-"
    assert server.requests[-1]["if_range"] == '"v1"'
    assert _leftovers(tmp_path) == ["w.ckpt"]


def test_changed_file_on_server_restarts_instead_of_appending(server, tmp_path):
    """If-Range with the old ETag: the server sends the whole new file (200), which replaces the part."""
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA, "etag": '"v2"'}
    url = f"{server.url}/w.ckpt"
    (tmp_path / "w.ckpt.part").write_bytes(b"\xff" * 1000)  # bytes of an older version
    (tmp_path / "w.ckpt.part.json").write_text(json.dumps({"url": url, "etag": '"v1"'}))
    download(url, tmp_path / "w.ckpt", sha256=SHA, progress=False)
    assert (tmp_path / "w.ckpt").read_bytes() == DATA


def test_partial_file_of_another_url_is_not_resumed(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA}
    (tmp_path / "w.ckpt.part").write_bytes(b"\x00" * 5000)
    (tmp_path / "w.ckpt.part.json").write_text(json.dumps({"url": "http://elsewhere/w.ckpt", "etag": '"v1"'}))
    download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", sha256=SHA, progress=False)
    assert server.requests[-1]["range"] is None
    assert (tmp_path / "w.ckpt").read_bytes() == DATA


def test_connection_cut_halfway_keeps_part_and_the_next_call_resumes(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "cut", "data": DATA, "cut_times": 1}
    dest, url = tmp_path / "w.ckpt", f"{server.url}/w.ckpt"
    with pytest.raises(DownloadError) as ei:
        download(url, dest, size=len(DATA), sha256=SHA, retries=0, progress=False)
    msg = str(ei.value)
    assert url in msg and "cut after 524288 bytes" in msg and "resumes" in msg and "\n" not in msg
    assert not dest.exists()  # nothing that looks complete
    assert (tmp_path / "w.ckpt.part").stat().st_size == len(DATA) // 2
    download(url, dest, size=len(DATA), sha256=SHA, retries=0, progress=False)
    assert dest.read_bytes() == DATA
    assert server.requests[-1]["range"] == f"bytes={len(DATA) // 2}-"
    assert _leftovers(tmp_path) == ["w.ckpt"]


def test_cut_connection_is_retried_with_range_within_one_call(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "cut", "data": DATA, "cut_times": 1}
    notes = []
    out = download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", sha256=SHA, retries=1, on_retry=notes.append)
    assert out.read_bytes() == DATA
    assert len(notes) == 1 and "resuming" in notes[0]


def test_always_cut_gives_up_with_one_line(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "cut", "data": DATA}
    with pytest.raises(DownloadError, match=r"failed: connection cut after 524288 bytes of 1048576"):
        download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", size=len(DATA), retries=2, progress=False)
    assert not (tmp_path / "w.ckpt").exists()


def test_announced_size_differs_from_expected(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA}
    with pytest.raises(DownloadError, match=r"announces 1048576 bytes, the file should have 1048586"):
        download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", size=len(DATA) + 10, progress=False)
    assert _leftovers(tmp_path) == []


def test_complete_file_of_wrong_size_is_removed(server, tmp_path):
    """No Content-Length (connection-delimited body): only the final size check can catch it."""
    server.routes["/w.ckpt"] = {"mode": "nolength", "data": DATA[:1000]}
    with pytest.raises(DownloadError, match=r"got 1000 bytes, expected 1048576; the download was removed"):
        download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", size=len(DATA), progress=False)
    assert _leftovers(tmp_path) == []


def test_wrong_hash_is_removed(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA[::-1]}
    with pytest.raises(DownloadError, match=rf"sha256 [0-9a-f]{{64}} does not match the expected {SHA}"):
        download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", sha256=SHA.upper(), progress=False)
    assert _leftovers(tmp_path) == []


def test_existing_file_with_wrong_hash_is_replaced(server, tmp_path):
    server.routes["/w.ckpt"] = {"mode": "file", "data": DATA}
    (tmp_path / "w.ckpt").write_bytes(b"stale")
    download(f"{server.url}/w.ckpt", tmp_path / "w.ckpt", sha256=SHA, progress=False)
    assert sha256_file(tmp_path / "w.ckpt") == SHA


@pytest.mark.parametrize("mode", ["drive_form", "drive_link", "drive_cookie"])
def test_drive_confirmation_page_is_followed(server, tmp_path, mode):
    server.routes["/uc"] = server.routes["/download"] = {"mode": mode, "data": DATA}
    out = download(f"{server.url}/uc?export=download&id=FILE", tmp_path / "w.ckpt", sha256=SHA, progress=False)
    assert out.read_bytes() == DATA
    first, last = server.requests[0], server.requests[-1]
    assert "confirm" not in first["query"] and last["query"].get("confirm")
    if mode == "drive_form":
        assert last["path"] == "/download" and last["query"]["uuid"] == "u-123" and last["query"]["id"] == "FILE"
    if mode == "drive_cookie":
        assert "download_warning_42=TOKEN9" in last["cookie"]


def test_html_page_that_is_no_confirmation_fails_clearly(server, tmp_path):
    server.routes["/uc"] = {"mode": "login", "data": DATA}
    with pytest.raises(DownloadError, match=r"HTML page instead of the file.*save the file as .*w\.ckpt"):
        download(f"{server.url}/uc?id=X", tmp_path / "w.ckpt", progress=False)
    assert _leftovers(tmp_path) == []


def test_404_names_the_url(server, tmp_path):
    with pytest.raises(DownloadError, match=rf"{server.url}/missing\.ckpt: HTTP 404"):
        download(f"{server.url}/missing.ckpt", tmp_path / "m.ckpt", progress=False)
    assert _leftovers(tmp_path) == []


def test_no_network_names_the_url_and_where_to_put_the_file(tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    url = f"http://127.0.0.1:{port}/w.ckpt"
    with pytest.raises(DownloadError) as ei:
        download(url, tmp_path / "w.ckpt", progress=False, timeout=5)
    msg = str(ei.value)
    assert url in msg and str(tmp_path / "w.ckpt") in msg and "by other means" in msg


def test_parse_drive_confirmation_variants():
    page_url = "https://drive.google.com/uc?export=download&id=ABC"
    form = (
        '<form id="download-form" action="https://drive.usercontent.google.com/download" method="get">'
        '<input type="hidden" name="id" value="ABC"><input type="hidden" name="export" value="download">'
        '<input type="hidden" name="confirm" value="t"><input type="hidden" name="uuid" value="x-1"></form>'
    )
    got = urllib.parse.urlsplit(parse_drive_confirmation(form, page_url))
    assert got.netloc == "drive.usercontent.google.com"
    assert urllib.parse.parse_qs(got.query) == {
        "id": ["ABC"],
        "export": ["download"],
        "confirm": ["t"],
        "uuid": ["x-1"],
    }
    link = '<a href="/uc?export=download&amp;confirm=Zz_9&amp;id=ABC">Download anyway</a>'
    assert parse_drive_confirmation(link, page_url) == "https://drive.google.com/uc?export=download&confirm=Zz_9&id=ABC"
    via_cookie = parse_drive_confirmation("<p>too large</p>", page_url, {"download_warning_1_ABC": "tok"})
    assert "confirm=tok" in via_cookie and "id=ABC" in via_cookie
    assert parse_drive_confirmation("<html>sign in</html>", page_url) is None


def test_drive_file_ids_and_cache_dir(monkeypatch, tmp_path):
    assert drive_file_id("https://drive.google.com/file/d/1hCuKZjEq-AghrYAmFxJs_4eeixIlP488/view?usp=sharing") == (
        "1hCuKZjEq-AghrYAmFxJs_4eeixIlP488"
    )
    assert drive_file_id("https://drive.usercontent.google.com/download?id=XY_z&export=download") == "XY_z"
    assert drive_file_id("https://example.com/file/d/abc") is None
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert user_cache_dir("weights") == tmp_path / "simplerecon" / "weights"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert user_cache_dir() == Path(os.path.expanduser("~")) / ".cache" / "simplerecon"
