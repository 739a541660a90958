"""A wrong path or flag is reported before the heavy layers load: one line, exit code 2, torch never imported.

All cases run in one fresh interpreter (one start-up instead of one per case, on a shared 2-core machine),
one after another; after each, the child records the exit code, stderr, the seconds ``main`` took and
whether torch or open3d had been imported by then (a case that imports one shows first, later ones follow).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

_CHILD = """
import contextlib, io, json, sys, time
import simplerecon.cli as cli
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    heavy = sorted(m for m in ("torch", "open3d") if m in sys.modules)
    out.append({"rc": rc, "err": err.getvalue(), "seconds": time.perf_counter() - t0, "heavy": heavy})
print(json.dumps(out))
"""

WEIGHTS_HINT = "weights file not found (see `simplerecon weights list` for the published names)"


def _cases(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """name -> (argv, the exact stderr line); ``tmp`` is an existing folder holding only ``scans.txt``."""
    m = tmp / "missing"
    return {
        "reconstruct": (["reconstruct", str(m), "--out", str(tmp / "o")], f"{m}: scan folder not found"),
        "reconstruct-several": (["reconstruct", str(tmp), str(m)], f"{m}: scan folder not found"),
        "reconstruct-list": (["reconstruct", str(tmp / "scans.txt")], f"{m}: scan folder not found"),
        "reconstruct-weights": (
            ["reconstruct", str(tmp), "--weights", f"{m}.safetensors"],
            f"{m}.safetensors: {WEIGHTS_HINT}",
        ),
        "reconstruct-tuples": (
            ["reconstruct", str(tmp), "--tuples", f"{m}.txt"],
            f"--tuples {m}.txt: not one of default, dense, offline, dense_offline and no such tuple file",
        ),
        "reconstruct-workers": (["reconstruct", str(tmp), "--workers", "0"], "--workers must be >= 1, got 0"),
        "live": (["live", str(m)], f"{m}: scan folder not found"),
        "pose": (["pose", str(m), str(tmp / "o")], f"{m}: video file or image folder not found"),
        "pose-distance": (
            ["pose", str(tmp), str(tmp / "o"), "--known-distance", "a", "b", "x"],
            "--known-distance: the distance must be a number of metres, got 'x'",
        ),
        "info": (["info", str(m)], f"{m}: scan folder not found"),
        "convert": (["convert", str(m), str(tmp / "o")], f"{m}: scan folder not found"),
        "tuples": (["tuples", str(m), "--out", str(tmp / "t.txt")], f"{m}: scan folder not found"),
        "evaluate-depth": (
            ["evaluate", "depth", "--pred", str(m), "--scan", str(tmp)],
            f"--pred {m}: prediction folder not found",
        ),
        "evaluate-mesh": (
            ["evaluate", "mesh", "--pred", str(tmp / "p.ply"), "--gt", f"{m}.ply"],
            f"--gt {m}.ply: GT mesh not found",
        ),
        "export": (["export", str(tmp / "m.onnx"), "--weights", f"{m}.ckpt"], f"{m}.ckpt: {WEIGHTS_HINT}"),
        "train": (["train", "--data", str(m), "--out", str(tmp / "r")], f"{m}: training data folder not found"),
        "train-init-weights": (
            ["train", "--data", str(tmp), "--out", str(tmp / "r"), "--init-weights", f"{m}.safetensors"],
            f"{m}.safetensors: init weights file not found",
        ),
        "train-export": (
            ["train", "--export", f"{m}.ckpt", "--to", str(tmp / "w.safetensors")],
            f"{m}.ckpt: checkpoint not found",
        ),
        "weights-info": (["weights", "info", f"{m}.safetensors"], f"{m}.safetensors: {WEIGHTS_HINT}"),
        "weights-convert": (
            ["weights", "convert", f"{m}.ckpt", str(tmp / "w.safetensors")],
            f"{m}.ckpt: {WEIGHTS_HINT}",
        ),
        "demo": (
            ["demo", "--weights", f"{m}.safetensors", "--out", str(tmp / "d")],
            f"{m}.safetensors: {WEIGHTS_HINT}",
        ),
        "synth": (["synth", str(tmp / "s"), "--scenes", "0"], "--scenes must be >= 1, got 0"),
    }


_NAMES = list(_cases(Path("/x")))


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict[str, tuple[dict, list[str], str]]:
    """name -> (the child's record, argv, expected message) for every case, from one interpreter."""
    tmp = tmp_path_factory.mktemp("cli_errors")
    (tmp / "scans.txt").write_text(f"# a scan list naming a folder that is not there\n{tmp}\nmissing\n")
    cases = _cases(tmp)
    argvs = [argv for argv, _ in cases.values()]
    r = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(argvs)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    records = json.loads(r.stdout.strip().splitlines()[-1])
    return {name: (rec, argv, msg) for (name, (argv, msg)), rec in zip(cases.items(), records)}


@pytest.mark.parametrize("name", _NAMES)
def test_wrong_input_is_one_line_before_torch_loads(results, name):
    rec, argv, msg = results[name]
    assert rec["rc"] == 2, rec
    assert rec["err"] == f"simplerecon {argv[0]}: error: {msg}\n"
    assert rec["heavy"] == [], f"{name}: imported {rec['heavy']} before reporting the error"
    # (importing torch alone takes 2-15 s; parsing and the path checks take milliseconds)
    assert rec["seconds"] < 1.0, rec
