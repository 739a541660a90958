"""Published weights: the registry, `simplerecon weights list|fetch|convert|info`, `--weights NAME`.

Every download goes to an HTTP server on 127.0.0.1 that the test starts; the registry URLs are pointed
there with ``SIMPLERECON_WEIGHTS_URL_<NAME>``, the cache is ``$XDG_CACHE_HOME`` = a temporary folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import http.server
import json
import re
import sys
import threading
import types
import urllib.parse

import pytest
import torch

from simplerecon.cli import main
from simplerecon.core.errors import CheckpointError, UserError
from simplerecon.model import build_model, load_model, registry


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):
        pass

    def do_GET(self):
        u = urllib.parse.urlsplit(self.path)
        q = dict(urllib.parse.parse_qsl(u.query))
        self.server.requests.append(u.path)
        data = self.server.files.get(u.path)
        if data is None:
            body, ctype, code = b"no such file", "text/plain", 404
        elif u.path == "/uc" and q.get("confirm") != "t":  # Drive: large file, confirmation page first
            action = f"http://127.0.0.1:{self.server.server_port}/uc"
            body = (
                f'<form id="download-form" action="{action}"><input type="hidden" name="id" value="{q.get("id")}">'
                '<input type="hidden" name="confirm" value="t"><input type="hidden" name="uuid" value="9"></form>'
            ).encode()
            ctype, code = "text/html", 200
        else:
            body, ctype, code = data, "application/octet-stream", 200
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture
def server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.files, srv.requests = {}, []
    srv.url = f"http://127.0.0.1:{srv.server_port}"
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("SIMPLERECON_WEIGHTS_DIR", raising=False)
    for e in registry.REGISTRY.values():
        monkeypatch.delenv(registry._env_key(e.name), raising=False)
    return tmp_path / "xdg" / "simplerecon" / "weights"


@pytest.fixture(scope="module")
def lite():
    torch.manual_seed(1)
    return build_model("lite", image_width=128, image_height=96)


@pytest.fixture(scope="module")
def official_bytes(lite, tmp_path_factory):
    """An official-layout Lightning checkpoint (pickled ``options.Options``) of the small model, as bytes."""
    mod = types.ModuleType("options")

    @dataclasses.dataclass
    class Options:
        name: str = "hero_model"
        image_width: int = 128
        image_height: int = 96

    Options.__module__, Options.__qualname__ = "options", "Options"
    mod.Options = Options
    sys.modules["options"] = mod
    p = tmp_path_factory.mktemp("ck") / "hero_model.ckpt"
    try:
        torch.save({"state_dict": lite.state_dict(), "hyper_parameters": {"opts": Options()}}, p)
    finally:
        del sys.modules["options"]
    return p.read_bytes()


def _serve_as(monkeypatch, server, name, path, data):
    server.files[path.split("?")[0]] = data
    monkeypatch.setenv(registry._env_key(name), server.url + path)


def _same_weights(a, b):
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(va, vb), k


def test_registry_facts():
    assert list(registry.REGISTRY) == ["simplerecon-hero", "simplerecon-dot-product", "doubletake-simplerecon"]
    hero = registry.REGISTRY["simplerecon-hero"]
    assert "1hCuKZjEq-AghrYAmFxJs_4eeixIlP488" in hero.url and hero.preset == "hero"
    assert "13lW-VPgsl2eAo95E87RKWoK8KUZelkUK" in registry.REGISTRY["simplerecon-dot-product"].url
    dt = registry.REGISTRY["doubletake-simplerecon"]
    assert dt.url.endswith("/research/doubletake/simplerecon_model.ckpt") and dt.filename == "simplerecon_model.ckpt"
    assert hero.scores["abs_diff"] == 0.0868 and dt.scores["chamfer_cm"] == 5.29
    for e in registry.REGISTRY.values():
        assert e.non_commercial and "non-commercial" in e.licence
        assert set(e.scores) == set(registry.SCORE_KEYS)


def test_list_shows_licence_and_cache_state(cache, capsys):
    assert main(["weights", "list"]) == 0
    out = capsys.readouterr().out
    for name in registry.REGISTRY:
        assert name in out
    assert "NON-COMMERCIAL" in out and "0.0868" in out and str(cache) in out
    assert "yes" not in out.split("\n\n")[0]  # nothing cached yet
    cache.mkdir(parents=True)
    (cache / "simplerecon-dot-product.ckpt").write_bytes(b"x" * 10)
    main(["weights", "list", "--markdown"])
    table = capsys.readouterr().out.split("\n\n")[0]
    row = next(line for line in table.splitlines() if "simplerecon-dot-product" in line)
    assert row.startswith("| ") and row.rstrip().endswith("| yes |")


def test_fetch_needs_licence_acceptance_when_not_interactive(cache, server, monkeypatch, official_bytes, capsys):
    _serve_as(monkeypatch, server, "simplerecon-hero", "/hero.ckpt", official_bytes)
    monkeypatch.setattr(sys.stdin, "isatty", lambda: False, raising=False)
    assert main(["weights", "fetch", "simplerecon-hero"]) == 2
    err = capsys.readouterr().err
    assert "non-commercial" in err and "--accept-licence" in err and len(err.strip().splitlines()) == 1
    assert server.requests == [] and not cache.exists()


def test_fetch_asks_on_a_terminal_and_remembers(cache, server, monkeypatch, official_bytes, capsys):
    _serve_as(monkeypatch, server, "simplerecon-hero", "/hero.ckpt", official_bytes)
    monkeypatch.setattr(sys.stdin, "isatty", lambda: True, raising=False)
    answers = iter(["no"])
    monkeypatch.setattr("builtins.input", lambda prompt="": next(answers))
    assert main(["weights", "fetch", "simplerecon-hero"]) == 2
    assert "not accepted" in capsys.readouterr().err and server.requests == []
    answers = iter(["y"])
    assert main(["weights", "fetch", "simplerecon-hero"]) == 0
    assert registry.licence_accepted(registry.REGISTRY["simplerecon-hero"])
    # same licence, already accepted: no question (input would raise StopIteration)
    _serve_as(monkeypatch, server, "simplerecon-dot-product", "/dot.ckpt", official_bytes)
    assert main(["weights", "fetch", "simplerecon-dot-product"]) == 0


def test_fetch_stores_in_cache_records_hash_and_prints_path_last(
    cache, server, monkeypatch, official_bytes, capsys, lite
):
    _serve_as(monkeypatch, server, "simplerecon-hero", "/hero.ckpt", official_bytes)
    assert main(["weights", "fetch", "simplerecon-hero", "--accept-licence"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    stored = cache / "simplerecon-hero.ckpt"
    assert out[-1] == str(stored) and stored.read_bytes() == official_bytes
    assert sorted(p.name for p in cache.iterdir()) == ["hashes.json", "licences.json", "simplerecon-hero.ckpt"]
    rec = json.loads((cache / "hashes.json").read_text())["simplerecon-hero"]
    assert rec["sha256"] == hashlib.sha256(official_bytes).hexdigest() and rec["size"] == len(official_bytes)
    # a fetched name loads everywhere a checkpoint does
    _same_weights(load_model("simplerecon-hero"), lite)
    from simplerecon.pipeline.weights import load_pipeline_model

    _same_weights(load_pipeline_model("simplerecon-hero"), lite)
    main(["weights", "list"])
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("simplerecon-hero "))
    assert row.rstrip().endswith("yes")
    # fetching again: verified against the recorded hash, no download
    n = len(server.requests)
    assert main(["weights", "fetch", "simplerecon-hero"]) == 0
    captured = capsys.readouterr()
    assert len(server.requests) == n and captured.out.strip().splitlines()[-1] == str(stored)
    assert "already present, verified" in captured.err


def test_later_download_is_verified_against_the_first(cache, server, monkeypatch, official_bytes, capsys):
    _serve_as(monkeypatch, server, "simplerecon-hero", "/hero.ckpt", official_bytes)
    assert main(["weights", "fetch", "simplerecon-hero", "--accept-licence"]) == 0
    (cache / "simplerecon-hero.ckpt").unlink()
    server.files["/hero.ckpt"] = official_bytes[:-1] + bytes([official_bytes[-1] ^ 1])  # same size, other bytes
    capsys.readouterr()
    assert main(["weights", "fetch", "simplerecon-hero"]) == 2
    err = capsys.readouterr().err
    assert "does not match the expected" in err and "Traceback" not in err
    assert not (cache / "simplerecon-hero.ckpt").exists() and not (cache / "simplerecon-hero.ckpt.part").exists()


def test_fetch_through_drive_confirmation_and_to_dir(cache, server, monkeypatch, official_bytes, tmp_path, capsys):
    _serve_as(monkeypatch, server, "simplerecon-dot-product", "/uc?id=FILE&export=download", official_bytes)
    registry.accept_licence(registry.REGISTRY["simplerecon-dot-product"])
    out_dir = tmp_path / "mine"
    assert main(["weights", "fetch", "simplerecon-dot-product", "--to", str(out_dir), "--quiet"]) == 0
    path = capsys.readouterr().out.strip().splitlines()[-1]
    assert path == str(out_dir / "simplerecon-dot-product.ckpt")
    assert (out_dir / "simplerecon-dot-product.ckpt").read_bytes() == official_bytes
    assert server.requests == ["/uc", "/uc"]  # confirmation page, then the file


def test_fetch_any_url(cache, server, official_bytes, capsys):
    server.files["/some/other_model.ckpt"] = official_bytes
    assert main(["weights", "fetch", f"{server.url}/some/other_model.ckpt"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(cache / "other_model.ckpt")
    assert f"{server.url}/some/other_model.ckpt" in json.loads((cache / "hashes.json").read_text())
    assert main(["weights", "fetch", "not-a-name"]) == 2
    assert "neither a published weights name" in capsys.readouterr().err


def test_failed_fetches_are_one_line_without_traceback(cache, server, monkeypatch, capsys):
    registry.accept_licence(registry.REGISTRY["simplerecon-hero"])
    monkeypatch.setenv(registry._env_key("simplerecon-hero"), server.url + "/gone.ckpt")
    assert main(["weights", "fetch", "simplerecon-hero"]) == 2
    err = capsys.readouterr().err
    assert "HTTP 404" in err and "/gone.ckpt" in err and len(err.strip().splitlines()) == 1
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    monkeypatch.setenv(registry._env_key("simplerecon-hero"), f"http://127.0.0.1:{port}/hero.ckpt")
    assert main(["weights", "fetch", "simplerecon-hero"]) == 2
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}/hero.ckpt" in err and str(cache / "simplerecon-hero.ckpt") in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (cache / "simplerecon-hero.ckpt").exists()


def test_unknown_or_unfetched_names_say_what_to_do(cache):
    from simplerecon.pipeline.weights import load_pipeline_model

    with pytest.raises(CheckpointError, match=r"not fetched yet.*simplerecon weights fetch simplerecon-hero"):
        load_model("simplerecon-hero")
    with pytest.raises(
        UserError, match=r"--weights doubletake-simplerecon: .*not fetched yet.*known: simplerecon-hero"
    ):
        load_pipeline_model("doubletake-simplerecon")
    with pytest.raises(
        UserError, match=r"not found.*simplerecon-hero, simplerecon-dot-product, doubletake-simplerecon"
    ):
        load_pipeline_model("simplerecon-heroo")
    with pytest.raises(CheckpointError, match=r"published weights name \(simplerecon-hero"):
        load_model("no-such-weights")
    with pytest.raises(CheckpointError, match=r"unknown weights name 'x'; known: simplerecon-hero"):
        registry.get_entry("x")


def test_a_file_put_in_the_cache_by_hand_is_used(cache, official_bytes, lite):
    cache.mkdir(parents=True)
    (cache / "doubletake-simplerecon.ckpt").write_bytes(official_bytes)
    _same_weights(load_model("doubletake-simplerecon"), lite)


def test_convert_and_info_commands(cache, server, monkeypatch, official_bytes, tmp_path, capsys, lite):
    _serve_as(monkeypatch, server, "simplerecon-hero", "/hero.ckpt", official_bytes)
    assert main(["weights", "fetch", "simplerecon-hero", "--accept-licence"]) == 0
    out = cache / "simplerecon-hero.safetensors"
    assert main(["weights", "convert", "simplerecon-hero", str(out)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(out)
    assert registry.cached_file("simplerecon-hero") == out  # the converted file is preferred from now on
    _same_weights(load_model("simplerecon-hero"), lite)
    assert main(["weights", "info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "architecture" in info and "lite" in info and "128x96" in info
    assert f"{sum(p.numel() for p in lite.parameters()):,}" in info
    assert re.search(r"^source_registry_name\s+simplerecon-hero$", info, re.M)
    assert hashlib.sha256(official_bytes).hexdigest() in info
    assert main(["weights", "info", str(cache / "simplerecon-hero.ckpt")]) == 0
    info = capsys.readouterr().out
    assert re.search(r"^official_name\s+hero_model$", info, re.M)
    assert re.search(r"^registry_name\s+simplerecon-hero$", info, re.M)
    assert main(["weights", "convert", "simplerecon-hero", str(tmp_path / "x.pt")]) == 2
    assert "must end in .safetensors" in capsys.readouterr().err


def test_cache_dir_overrides(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "a"))
    monkeypatch.delenv("SIMPLERECON_WEIGHTS_DIR", raising=False)
    assert registry.weights_dir() == tmp_path / "a" / "simplerecon" / "weights"
    monkeypatch.setenv("SIMPLERECON_WEIGHTS_DIR", str(tmp_path / "b"))
    assert registry.weights_dir() == tmp_path / "b"
    e = registry.REGISTRY["doubletake-simplerecon"]
    monkeypatch.setenv("SIMPLERECON_WEIGHTS_URL_DOUBLETAKE_SIMPLERECON", "http://127.0.0.1:1/x")
    assert registry.entry_url(e) == "http://127.0.0.1:1/x"
