"""Does a candidate model pass the release gate of docs/experiments.md ("Release gate, set before the next
candidate is scored")? Prints each check with its numbers and exits 0 only if all hold.

Synthetic held-out sets: ``--set NAME BASE_RUN CAND_RUN`` (repeatable; the ``scores.json`` of
``scripts/eval_heldout.sh`` in each run folder); keyframe-averaged abs_rel and scene-averaged F@5cm, both
rounded to 3 decimals as in the tables. A set named ``studio_test`` is the unseen generator.
Real pair: ``--real LOG``, the output of ``benchmarks/real_pair.py --weights CANDIDATE`` (its first row is the
shipped model, the second the candidate).
Real captures: ``--capture NAME BASE_RUN CAND_RUN`` (repeatable), the run folders of ``simplerecon reconstruct``
on a real posed capture with GT depth (for example the DeepVideoMVS HoloLens office sample, validation only),
base and candidate weights with the same settings; keyframe-averaged abs_rel and δ<1.05 from ``scores.json``.

Rules: on every synthetic set abs_rel at most 0.001 above the base and F at most 0.005 below; on the real pair
abs_rel at most 0.0025 above and δ<1.05 at most 2 points below, and the same on each real capture; and a gain
beyond those margins somewhere: studio abs_rel 0.002 lower or F 0.010 higher, or on the real pair or a real
capture abs_rel 0.003 lower or δ<1.05 3 points higher.

    python scripts/release_gate.py --set synth_test runs/heldout_mix runs/heldout_X \\
        --set studio_test runs/studio_mix runs/studio_X --real logs/real_pair_X.txt \\
        --capture hololens runs/hololens_base runs/hololens_X
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SYNTH_ABS_REL_UP, SYNTH_F_DOWN = 0.001, 0.005
REAL_ABS_REL_UP, REAL_A5_DOWN = 0.0025, 2.0
GAIN_STUDIO_ABS_REL, GAIN_STUDIO_F = 0.002, 0.010
GAIN_REAL_ABS_REL, GAIN_REAL_A5 = 0.003, 3.0
EPS = 1e-9  # margins are inclusive on rounded values


def synthetic_scores(run: str) -> tuple[float, float]:
    """(abs_rel, F@5cm) of a run folder, rounded to 3 decimals."""
    path = Path(run) / "scores.json"
    try:
        j = json.loads(path.read_text())
        return round(j["depth"]["frame_average"]["abs_rel"], 3), round(j["mesh"]["scene_average"]["fscore"], 3)
    except (OSError, KeyError, ValueError) as e:
        raise SystemExit(f"{path}: cannot read the held-out scores ({e})") from None


def real_pair_scores(log: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """((abs_rel, δ<1.05 %) of the shipped model, the same of the candidate) from a real_pair.py log."""
    try:
        rows = [ln for ln in Path(log).read_text().splitlines() if ln.startswith("| ") and "(lite" in ln]
        vals = [[float(c) for c in ln.strip("|").split("|")[1:6]] for ln in rows[:2]]
        if len(vals) < 2:
            raise ValueError("fewer than two model rows")
        return (vals[0][0], vals[0][3]), (vals[1][0], vals[1][3])
    except (OSError, ValueError) as e:
        raise SystemExit(f"{log}: cannot read the real-pair table ({e})") from None


def capture_scores(run: str) -> tuple[float, float]:
    """(abs_rel, δ<1.05 %) of a ``reconstruct`` run folder on one real capture (or a many-scan run's frame
    average), rounded to 4 and 1 decimals."""
    path = Path(run) / "scores.json"
    try:
        d = json.loads(path.read_text())["depth"]
        d = d.get("frame_average", d)
        return round(float(d["abs_rel"]), 4), round(float(d["a5"]), 1)
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"{path}: cannot read the capture's depth scores ({e})") from None


def _real_check(label: str, base: tuple[float, float], cand: tuple[float, float]) -> tuple[bool, bool]:
    """(holds, a gain) of a real-data row: the real pair's margins."""
    (b_rel, b_a5), (c_rel, c_a5) = base, cand
    hold = c_rel <= b_rel + REAL_ABS_REL_UP + EPS and c_a5 >= b_a5 - REAL_A5_DOWN - EPS
    better = c_rel <= b_rel - GAIN_REAL_ABS_REL + EPS or c_a5 >= b_a5 + GAIN_REAL_A5 - EPS
    print(
        f"{label}: abs_rel {b_rel:.4f} -> {c_rel:.4f}, δ<1.05 {b_a5:.1f} -> {c_a5:.1f} %: "
        f"{'holds' if hold else 'WORSE'}" + (", a gain" if better else "")
    )
    return hold, better


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", nargs=3, action="append", default=[], metavar=("NAME", "BASE_RUN", "CAND_RUN"))
    ap.add_argument("--real", help="benchmarks/real_pair.py output with the candidate as --weights")
    ap.add_argument("--capture", nargs=3, action="append", default=[], metavar=("NAME", "BASE_RUN", "CAND_RUN"))
    a = ap.parse_args(argv)
    ok, gain = True, False
    for name, base_run, cand_run in a.set:
        (b_rel, b_f), (c_rel, c_f) = synthetic_scores(base_run), synthetic_scores(cand_run)
        hold = c_rel <= b_rel + SYNTH_ABS_REL_UP + EPS and c_f >= b_f - SYNTH_F_DOWN - EPS
        better = name == "studio_test" and (
            c_rel <= b_rel - GAIN_STUDIO_ABS_REL + EPS or c_f >= b_f + GAIN_STUDIO_F - EPS
        )
        print(
            f"{name}: abs_rel {b_rel:.3f} -> {c_rel:.3f}, F {b_f:.3f} -> {c_f:.3f}: {'holds' if hold else 'WORSE'}"
            + (", a gain" if better else "")
        )
        ok &= hold
        gain |= better
    real = [("real pair", *real_pair_scores(a.real))] if a.real else []
    real += [(name, capture_scores(b), capture_scores(c)) for name, b, c in a.capture]
    for label, base, cand in real:
        hold, better = _real_check(label, base, cand)
        ok &= hold
        gain |= better
    verdict = "release" if ok and gain else ("no gain beyond the margins" if ok else "a held-out set is worse")
    print(f"gate: {verdict}")
    return 0 if ok and gain else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
