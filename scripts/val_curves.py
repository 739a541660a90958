"""Validation curves of training runs side by side, read from their TensorBoard logs.

Usage: python scripts/val_curves.py NAME=RUN_DIR [NAME=RUN_DIR ...] [--tag val_metrics/abs_rel] [--every N]
Prints a markdown table: one row per validated step, one column per run (runs resumed several times
write several event files; the last value logged for a step wins).
"""

from __future__ import annotations

import argparse
import glob
import sys


def read_scalars(run_dir: str, tag: str) -> dict[int, float]:
    """step -> value of ``tag`` over every event file under ``run_dir``."""
    # lazy: tensorboard is part of the optional `train` extra; --help works without it
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[int, float] = {}
    files = sorted(glob.glob(f"{run_dir}/**/events.out*", recursive=True))
    if not files:
        raise SystemExit(f"{run_dir}: no TensorBoard event files")
    tags: set[str] = set()
    for f in files:
        ea = EventAccumulator(f, size_guidance={"scalars": 0})
        ea.Reload()
        tags.update(ea.Tags()["scalars"])
        if tag in ea.Tags()["scalars"]:
            for e in ea.Scalars(tag):
                out[int(e.step)] = float(e.value)
    if not out and tags:  # (a run that has not validated yet has no val tags at all)
        raise SystemExit(f"{run_dir}: no scalar {tag!r}; logged: {', '.join(sorted(tags))}")
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="NAME=RUN_DIR")
    p.add_argument("--tag", default="val_metrics/abs_rel")
    p.add_argument("--every", type=int, default=1, help="print every N-th validation (default all)")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error("--every must be >= 1")
    curves = {}
    for spec in args.runs:
        name, _, d = spec.partition("=")
        if not d:
            raise SystemExit(f"{spec}: expected NAME=RUN_DIR")
        curves[name] = read_scalars(d, args.tag)
    steps = sorted(set().union(*[c.keys() for c in curves.values()]))
    print(f"| step | {' | '.join(curves)} |")
    print("|---" * (len(curves) + 1) + "|")
    for i, s in enumerate(steps):
        if i % args.every and i != len(steps) - 1:
            continue
        cells = [f"{c[s]:.4f}" if s in c else "" for c in curves.values()]
        print(f"| {s} | {' | '.join(cells)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
