"""``scripts/release_gate.py``: the release rule of the research log, applied to score files."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _gate():
    spec = importlib.util.spec_from_file_location("release_gate", ROOT / "scripts" / "release_gate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(tmp_path: Path, name: str, abs_rel: float, f: float) -> str:
    d = tmp_path / name
    d.mkdir()
    scores = {"depth": {"frame_average": {"abs_rel": abs_rel}}, "mesh": {"scene_average": {"fscore": f}}}
    (d / "scores.json").write_text(json.dumps(scores))
    return str(d)


def _real(tmp_path: Path, base: tuple[float, float], cand: tuple[float, float]) -> str:
    rows = [
        "| method | abs_rel | sq_rel | rmse (m) | δ<1.05 % | δ<1.10 % |",
        "|---|---:|---:|---:|---:|---:|",
        f"| shipped (lite, 256x192) | {base[0]} | 0.05 | 0.37 | {base[1]} | 79.0 |",
        f"| runs/x.safetensors (lite, 256x192) | {cand[0]} | 0.05 | 0.37 | {cand[1]} | 79.0 |",
        "| SGBM (256x192, filled) | 0.0467 | 0.0468 | 0.4103 | 83.59 | 86.84 |",
    ]
    p = tmp_path / "real.txt"
    p.write_text("header line\n\n" + "\n".join(rows) + "\n")
    return str(p)


@pytest.mark.parametrize(
    "studio, real, rc, verdict",
    [
        ((0.077, 0.350), ((0.0769, 59.5), (0.0758, 58.5)), 0, "release"),  # studio gain, real within margins
        ((0.078, 0.352), ((0.0769, 59.5), (0.0760, 58.0)), 1, "no gain"),  # everything within the margins
        ((0.077, 0.360), ((0.0769, 59.5), (0.0760, 57.0)), 1, "worse"),  # real δ 2.5 points down
        ((0.081, 0.380), ((0.0769, 59.5), (0.0700, 65.0)), 1, "worse"),  # studio abs_rel 0.002 up
    ],
)
def test_gate_releases_only_a_gain_with_no_set_beyond_its_margin(tmp_path, capsys, studio, real, rc, verdict):
    gate = _gate()
    args = ["--set", "synth_test", _run(tmp_path, "b1", 0.0331, 0.6618), _run(tmp_path, "c1", 0.0339, 0.657)]
    args += ["--set", "studio_test", _run(tmp_path, "b2", 0.079, 0.345), _run(tmp_path, "c2", *studio)]
    args += ["--real", _real(tmp_path, *real)]
    assert gate.main(args) == rc
    out = capsys.readouterr().out
    assert verdict in out.splitlines()[-1]
    assert "synth_test: abs_rel 0.033 -> 0.034, F 0.662 -> 0.657: holds" in out  # rounded, F within 0.005


def test_gate_names_an_unreadable_file(tmp_path):
    with pytest.raises(SystemExit, match="scores.json: cannot read"):
        _gate().main(["--set", "synth_test", str(tmp_path), str(tmp_path)])


def _capture_run(tmp_path: Path, name: str, abs_rel: float, a5: float) -> str:
    d = tmp_path / name
    d.mkdir()
    (d / "scores.json").write_text(json.dumps({"scan": "000", "depth": {"abs_rel": abs_rel, "a5": a5}, "mesh": None}))
    return str(d)


@pytest.mark.parametrize(
    "cand, rc, line",
    [
        ((0.0805, 55.2), 0, "hololens: abs_rel 0.0971 -> 0.0805, δ<1.05 48.6 -> 55.2 %: holds, a gain"),
        ((0.0990, 48.0), 1, "hololens: abs_rel 0.0971 -> 0.0990, δ<1.05 48.6 -> 48.0 %: holds"),
        ((0.0960, 46.0), 1, "hololens: abs_rel 0.0971 -> 0.0960, δ<1.05 48.6 -> 46.0 %: WORSE"),
    ],
)
def test_gate_scores_a_real_capture_run(tmp_path, capsys, cand, rc, line):
    args = ["--set", "synth_test", _run(tmp_path, "b1", 0.033, 0.662), _run(tmp_path, "c1", 0.033, 0.662)]
    args += ["--capture", "hololens", _capture_run(tmp_path, "hb", 0.09709, 48.62), _capture_run(tmp_path, "hc", *cand)]
    assert _gate().main(args) == rc
    assert line in capsys.readouterr().out.splitlines()
