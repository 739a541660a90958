"""Resumable, verified HTTP downloads (stdlib ``urllib``), the Google Drive confirmation flow, the user cache.

:func:`download` fetches one URL into a file:

* the bytes go to ``<name>.part`` next to the target (with ``<name>.part.json`` holding the URL and the
  server's ``ETag`` / ``Last-Modified``); an interrupted download is resumed from there with an HTTP
  ``Range`` request guarded by ``If-Range``, so a file that changed on the server starts over;
* when complete, the size and the SHA-256 are checked against the expected values (when given) and
  the file is renamed onto the target: a file under the target name is always complete and verified;
* a cut connection keeps the ``.part`` file (the next call resumes it), a wrong size or hash removes
  it; either raises :class:`DownloadError` with one line saying what failed;
* a Google Drive "can't scan this file for viruses" page (HTML instead of the file) is parsed and
  its confirmation form or link followed, with the cookies Drive set;
* a progress bar (tqdm) is drawn on stderr when it is a terminal.

:func:`user_cache_dir` (defined in :mod:`simplerecon.core.paths`, kept importable from here) is
``$XDG_CACHE_HOME/simplerecon`` (default ``~/.cache/simplerecon``).
Nothing here knows about models: :mod:`simplerecon.model.registry` holds the known weights.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import html.parser
import http.client
import http.cookiejar
import json
import os
import re
import sys
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from tqdm import tqdm

from simplerecon.core.errors import SimpleReconError
from simplerecon.core.io import atomic_write_json, file_mode
from simplerecon.core.paths import user_cache_dir

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no advisory lock, downloads are still atomic
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "DownloadError",
    "download",
    "drive_file_id",
    "drive_download_url",
    "parse_drive_confirmation",
    "sha256_file",
    "user_cache_dir",
]

CHUNK = 1 << 20
USER_AGENT = "simplerecon-weights/1 (+urllib)"
_DRIVE_HOSTS = ("drive.google.com", "drive.usercontent.google.com", "docs.google.com")


class DownloadError(SimpleReconError, OSError):
    """A download that failed: the message names the URL, what went wrong and what is left on disk."""


def sha256_file(path: str | os.PathLike, chunk: int = CHUNK) -> str:
    """Hex SHA-256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- Google Drive
def drive_file_id(url: str) -> str | None:
    """The file id of a Google Drive link (``/file/d/<id>/...``, ``?id=<id>``), else None."""
    u = urllib.parse.urlsplit(url)
    if u.hostname not in _DRIVE_HOSTS:
        return None
    m = re.search(r"/file/d/([\w-]+)", u.path)
    if m:
        return m.group(1)
    ids = urllib.parse.parse_qs(u.query).get("id")
    return ids[0] if ids else None


def drive_download_url(file_id: str) -> str:
    """The direct-download URL of a Drive file id (Drive may answer it with a confirmation page)."""
    return f"https://drive.usercontent.google.com/download?id={file_id}&export=download"


class _DrivePageParser(html.parser.HTMLParser):
    """Collects the download form (action + inputs) and the links of a Drive confirmation page."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.forms: list[tuple[str, dict[str, str]]] = []
        self.links: list[str] = []
        self._form: tuple[str, dict[str, str]] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "form":
            self._form = (a.get("action", ""), {})
            self.forms.append(self._form)
        elif tag == "input" and self._form is not None and a.get("name"):
            self._form[1][a["name"]] = a.get("value", "")
        elif tag == "a" and "href" in a:
            self.links.append(a["href"])

    def handle_endtag(self, tag: str) -> None:
        if tag == "form":
            self._form = None


def parse_drive_confirmation(page: str, page_url: str, cookies: dict[str, str] | None = None) -> str | None:
    """The URL that confirms a Drive large-file download, from the HTML page Drive answered with.

    Understands the three versions Drive has used: a ``download-form`` whose hidden inputs carry
    ``id``, ``export``, ``confirm`` and ``uuid``; a link whose query holds ``confirm=<token>``; and a
    ``download_warning*`` cookie holding the token (added to the original URL as ``confirm=``).
    None when the page has none of them (e.g. a login page or a quota message).
    """
    p = _DrivePageParser()
    with contextlib.suppress(Exception):  # html.parser never needs to be strict here
        p.feed(page)
    for action, fields in p.forms:
        if "confirm" in fields or "uuid" in fields or "id" in fields:
            target = urllib.parse.urljoin(page_url, action or page_url)
            return _with_query(target, fields)
    for href in p.links:
        full = urllib.parse.urljoin(page_url, href)
        if "confirm=" in urllib.parse.urlsplit(full).query:
            return full
    m = re.search(r"confirm=([0-9A-Za-z_-]+)", page)
    token = m.group(1) if m else None
    for name, value in (cookies or {}).items():
        if name.startswith("download_warning"):
            token = value
    if token:
        return _with_query(page_url, {"confirm": token})
    return None


def _with_query(url: str, fields: dict[str, str]) -> str:
    u = urllib.parse.urlsplit(url)
    q = dict(urllib.parse.parse_qsl(u.query))
    q.update(fields)
    return urllib.parse.urlunsplit(u._replace(query=urllib.parse.urlencode(q)))


# ----------------------------------------------------------------------------- download
@dataclass
class _Part:
    """The partial download next to the target and what the server said about it."""

    path: Path
    meta_path: Path
    url: str
    etag: str | None = None
    last_modified: str | None = None

    def size(self) -> int:
        try:
            return self.path.stat().st_size
        except FileNotFoundError:
            return 0

    def load_meta(self) -> None:
        try:
            meta = json.loads(self.meta_path.read_text())
        except (OSError, ValueError):
            return
        if meta.get("url") == self.url:
            self.etag, self.last_modified = meta.get("etag"), meta.get("last_modified")
        else:  # a partial file of another URL: do not append to it
            self.discard()

    def save_meta(self) -> None:
        atomic_write_json(self.meta_path, {"url": self.url, "etag": self.etag, "last_modified": self.last_modified})

    def discard(self) -> None:
        for p in (self.path, self.meta_path):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()


def _opener() -> urllib.request.OpenerDirector:
    return urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))


def _open(opener: urllib.request.OpenerDirector, url: str, headers: dict[str, str], timeout: float) -> Any:
    req = urllib.request.Request(url, headers={"User-Agent": USER_AGENT, **headers})
    return opener.open(req, timeout=timeout)


def _cookies(opener: urllib.request.OpenerDirector) -> dict[str, str]:
    for h in opener.handlers:
        if isinstance(h, urllib.request.HTTPCookieProcessor):
            return {c.name: c.value or "" for c in h.cookiejar}
    return {}


def _unreachable(url: str, dest: Path, reason: Any) -> DownloadError:
    return DownloadError(
        f"cannot download {url} ({reason}); with no network, download it by other means and put it at {dest} "
        "(or pass the downloaded file's path to --weights)"
    )


def _is_html(resp: Any) -> bool:
    return (resp.headers.get("Content-Type") or "").split(";")[0].strip().lower() == "text/html"


def _connect(opener, url: str, part: _Part, dest: Path, timeout: float, drive_hops: int = 2):
    """Open ``url`` (resuming ``part`` with Range/If-Range), following a Drive confirmation page."""
    offset = part.size()
    headers = {}
    if offset:
        headers["Range"] = f"bytes={offset}-"
        validator = part.etag or part.last_modified
        if validator:
            headers["If-Range"] = validator
    try:
        resp = _open(opener, url, headers, timeout)
    except urllib.error.HTTPError as e:
        if e.code == 416 and offset:  # the partial file is at least as long as the file: start over
            part.discard()
            return _connect(opener, url, part, dest, timeout, drive_hops)
        raise DownloadError(f"cannot download {url}: HTTP {e.code} {e.reason}") from None
    except (TimeoutError, urllib.error.URLError, ConnectionError, http.client.HTTPException) as e:
        raise _unreachable(url, dest, getattr(e, "reason", e)) from None
    if _is_html(resp):
        page = resp.read(2_000_000).decode("utf-8", "replace")
        resp.close()
        follow = parse_drive_confirmation(page, resp.geturl(), _cookies(opener)) if drive_hops else None
        if follow is None:
            raise DownloadError(
                f"cannot download {url}: the server sent an HTML page instead of the file (a login, quota or "
                f"moved-file page?); open the URL in a browser, save the file as {dest}"
            )
        return _connect(opener, follow, part, dest, timeout, drive_hops - 1)
    return resp, url


def _expected_total(resp: Any, offset: int) -> int | None:
    """Total file size from Content-Range (206) or Content-Length (200)."""
    cr = resp.headers.get("Content-Range")
    if resp.status == 206 and cr:
        m = re.match(r"bytes (\d+)-(\d+)/(\d+|\*)", cr)
        if m and m.group(3) != "*":
            return int(m.group(3))
    cl = resp.headers.get("Content-Length")
    if cl and cl.isdigit():
        return int(cl) + (offset if resp.status == 206 else 0)
    return None


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on ``path`` (another process downloading the same file: error)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as f:
        if fcntl is not None:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise DownloadError(f"{path}: another process is downloading this file; wait for it") from None
                raise
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                os.unlink(f.name)


def _copy_body(resp: Any, out: IO[bytes], hasher: Any, bar: Any, offset: int, total: int | None) -> int:
    """Stream the body into ``out``; returns the bytes written. Raises the transport's error when cut."""
    done = 0
    while True:
        block = resp.read(CHUNK)
        if not block:
            break
        out.write(block)
        hasher.update(block)
        done += len(block)
        bar.update(len(block))
    out.flush()
    if total is not None and offset + done < total:
        raise http.client.IncompleteRead(b"", total - offset - done)
    return done


def _hash_prefix(path: Path, n: int) -> Any:
    h = hashlib.sha256()
    if n:
        with open(path, "rb") as f:
            while block := f.read(min(CHUNK, n)):
                h.update(block)
                n -= len(block)
                if n <= 0:
                    break
    return h


def _transfer(opener, url: str, part: _Part, dest: Path, size: int | None, timeout: float, progress: bool):
    """One attempt: connect, check the announced size, append the body. Returns the running hash."""
    resp, final_url = _connect(opener, url, part, dest, timeout)
    with resp:
        offset = part.size() if resp.status == 206 else 0
        start = re.match(r"bytes (\d+)-", resp.headers.get("Content-Range") or "")
        if resp.status == 206 and (start is None or int(start.group(1)) != offset):
            part.discard()  # not the range asked for: appending it would corrupt the file
            raise DownloadError(f"cannot resume {url}: the server sent another byte range; run the command again")
        total = _expected_total(resp, offset)
        if size is not None and total is not None and total != size:
            part.discard()
            raise DownloadError(
                f"cannot download {url}: the server announces {total} bytes, the file should have {size}; "
                "the link may point to another file"
            )
        part.etag = resp.headers.get("ETag") or part.etag
        part.last_modified = resp.headers.get("Last-Modified") or part.last_modified
        part.save_meta()
        hasher = _hash_prefix(part.path, offset)
        mode = "ab" if offset else "wb"
        bar = tqdm(
            total=total or size,
            initial=offset,
            unit="B",
            unit_scale=True,
            unit_divisor=1024,
            desc=dest.name,
            disable=not (progress and sys.stderr.isatty()),
            file=sys.stderr,
            leave=False,
        )
        with bar, open(part.path, mode) as out:
            if offset:
                out.seek(offset)
                out.truncate()
            _copy_body(resp, out, hasher, bar, offset, total)
    return hasher


def download(
    url: str,
    dest: str | os.PathLike,
    *,
    size: int | None = None,
    sha256: str | None = None,
    retries: int = 2,
    timeout: float = 60.0,
    progress: bool = True,
    on_retry: Callable[[str], None] | None = None,
) -> Path:
    """Download ``url`` to ``dest`` (resumable, verified, atomic); returns ``Path(dest)``.

    ``size`` (bytes) and ``sha256`` (hex), when given, are checked; a ``dest`` that already exists
    and matches them is returned without any network access. A cut connection is resumed
    ``retries`` times (HTTP Range) before :class:`DownloadError` is raised; the ``.part`` file is
    then kept so the next call resumes it. A complete file of the wrong size or hash is removed.
    ``progress``: draw a tqdm bar on stderr when it is a terminal.
    """
    dest = Path(dest)
    if dest.is_file() and _matches(dest, size, sha256) is None:
        return dest
    part = _Part(dest.with_name(dest.name + ".part"), dest.with_name(dest.name + ".part.json"), url)
    opener = _opener()
    with _locked(dest):
        part.load_meta()
        for attempt in range(retries + 1):
            try:
                hasher = _transfer(opener, url, part, dest, size, timeout, progress)
                break
            except (http.client.IncompleteRead, ConnectionError, TimeoutError) as e:
                got = part.size()
                what = f"connection cut after {got} bytes" + (f" of {size}" if size else "") + f" ({_reason(e)})"
                if attempt < retries:
                    if on_retry is not None:
                        on_retry(f"{url}: {what}; resuming")
                    continue
                raise DownloadError(
                    f"download of {url} failed: {what}; the partial file {part.path} is kept and the same "
                    "command resumes it"
                ) from None
        problem = _matches(part.path, size, sha256, hasher.hexdigest())
        if problem is not None:
            part.discard()
            raise DownloadError(f"download of {url} failed: {problem}; the download was removed")
        os.chmod(part.path, file_mode())
        os.replace(part.path, dest)
        with contextlib.suppress(FileNotFoundError):
            part.meta_path.unlink()
    return dest


def _reason(e: BaseException) -> str:
    if isinstance(e, http.client.IncompleteRead):
        return f"{e.expected} bytes missing"
    return str(e) or type(e).__name__


def _matches(path: Path, size: int | None, sha256: str | None, digest: str | None = None) -> str | None:
    """None when ``path`` has the expected size and hash, else what differs."""
    got = path.stat().st_size
    if size is not None and got != size:
        return f"got {got} bytes, expected {size}"
    if sha256:
        digest = digest or sha256_file(path)
        if digest.lower() != sha256.lower():
            return f"sha256 {digest} does not match the expected {sha256.lower()}"
    return None
