"""Helpers of ``scripts/gpu_burst.sh``: validate the starting weights, and summarise the training run.

Usage:
  python scripts/burst_report.py baseline --weights W --val VAL_DIR --out base.json [--accelerator gpu] ...
  python scripts/burst_report.py report --run RUN_DIR --out OUT_DIR [--baseline base.json] [--summary S.txt]
      [--train-log train.log] [--train-rc RC] [--batch B]

``baseline`` prints (and writes as JSON) the validation losses and depth metrics of a saved model
(``.safetensors``) on VAL_DIR, with the tuples and settings a training run with the same data options
validates on, so the start and the end of a run compare directly.
``report`` writes OUT_DIR/val_curve.csv (one row per validation: the optimisation steps done before
it, loss, depth metrics; the starting weights at step 0) and OUT_DIR/results.txt (the shell's phase summary, steps done, time per
step, the first / best / last validation), read from the run's TensorBoard logs and last.ckpt.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import re
import statistics
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
if str(SRC) not in sys.path:  # (run from a checkout without the package installed)
    sys.path.insert(0, str(SRC))

#: CSV / table columns: name -> TensorBoard tag
VAL_TAGS = {
    "val_loss": "val/loss",
    "abs_rel": "val_metrics/abs_rel",
    "sq_rel": "val_metrics/sq_rel",
    "rmse": "val_metrics/rmse",
    "a5": "val_metrics/a5",
    "a10": "val_metrics/a10",
    "a25": "val_metrics/a25",
}


def baseline(args: argparse.Namespace) -> int:
    """Validate ``args.weights`` on ``args.val`` (as ``simplerecon train --validate`` does for a checkpoint)."""
    # lazy: torch and the training stack load only for this subcommand (`report` and --help stay light)
    import pytorch_lightning as pl
    import torch

    from simplerecon.model import load_model  # lazy: as above
    from simplerecon.training.config import config_from_dict  # lazy: as above
    from simplerecon.training.module import DepthDataModule, DepthTrainingModule  # lazy: as above
    from simplerecon.training.train import resolve_precision  # lazy: as above

    w, h = (int(x) for x in args.image_size.lower().split("x"))
    data = dict(val_root=args.val, image_width=w, image_height=h, val_batch_size=args.val_batch_size)
    data.update(max_val_tuples=args.max_tuples, num_workers=args.workers, cache_dir=args.cache_dir)
    cfg = config_from_dict(
        {"data": data, "model": {"init_imagenet": False}, "accelerator": args.accelerator, "val_batches": args.batches}
    ).validate()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    model = load_model(args.weights, image_size=(w, h))
    module = DepthTrainingModule(cfg.to_dict(), model=model)
    trainer = pl.Trainer(
        accelerator=args.accelerator,
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=args.batches,
        precision=resolve_precision(cfg),
    )
    trainer.validate(module, datamodule=DepthDataModule(cfg, model.image_size), verbose=False)
    out = {k: float(v) for k, v in trainer.callback_metrics.items()}
    Path(args.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
    print(json.dumps(out, indent=2, sort_keys=True))
    return 0


def read_scalars(run_dir: Path) -> dict[str, list[tuple[int, float, float]]]:
    """tag -> [(step, wall time, value)] over every TensorBoard event file under ``run_dir`` (later files win)."""
    # lazy: tensorboard is part of the optional `train` extra
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, dict[int, tuple[int, float, float]]] = {}
    for f in sorted(glob.glob(f"{run_dir}/**/events.out*", recursive=True)):
        ea = EventAccumulator(f, size_guidance={"scalars": 0})
        ea.Reload()
        for tag in ea.Tags()["scalars"]:
            for e in ea.Scalars(tag):
                out.setdefault(tag, {})[int(e.step)] = (int(e.step), float(e.wall_time), float(e.value))
    return {tag: sorted(v.values()) for tag, v in out.items()}


def val_rows(scalars: dict, base: dict[str, float] | None) -> list[dict]:
    """One dict per validation (step 0: the starting weights, when ``base`` is given). ``step``: the
    optimisation steps done, one more than the TensorBoard step of a validation inside the training loop
    (Lightning logs it before counting the step's batch; ``scripts/val_curves.py`` shows the raw one)."""
    by_step: dict[int, dict] = {}
    for name, tag in VAL_TAGS.items():
        for step, _, v in scalars.get(tag, []):
            by_step.setdefault(step + 1, {"step": step + 1, "weights": "trained"})[name] = v
    rows = [by_step[s] for s in sorted(by_step)]
    if base:
        start = {"step": 0, "weights": "start (init weights)"}
        start.update({name: base[tag] for name, tag in VAL_TAGS.items() if tag in base})
        rows.insert(0, start)
    return rows


def step_times(scalars: dict, batch: int) -> list[str]:
    """Lines on the time per training step, from the wall times of the logged training loss."""
    pts = scalars.get("train/loss", [])
    if len(pts) < 2:
        return ["time per step: - (fewer than two logged training steps)"]
    per = [(t1 - t0) / (s1 - s0) for (s0, t0, _), (s1, t1, _) in zip(pts, pts[1:]) if s1 > s0]
    med = statistics.median(per)
    mean = (pts[-1][1] - pts[0][1]) / max(1, pts[-1][0] - pts[0][0])
    lines = [
        f"time per step: median {med:.4f} s between logged steps; mean {mean:.4f} s over steps "
        f"{pts[0][0]}-{pts[-1][0]} (validation and checkpoints included)"
    ]
    if batch > 0 and med > 0:
        lines.append(f"throughput: {batch / med:.1f} tuples/s at batch {batch} (median step)")
    lines.append(f"train loss: {pts[0][2]:.4f} at step {pts[0][0]} -> {pts[-1][2]:.4f} at step {pts[-1][0]}")
    return lines


def precision_used(log_text: str) -> str:
    """The precision Lightning reported in the training log."""
    if re.search(r"16.?bit Automatic Mixed Precision", log_text):
        return "16-mixed (float16 autocast + gradient scaling)"
    if "bfloat16 Automatic Mixed Precision" in log_text:
        return "bf16-mixed"
    return "32-true" if log_text else "-"


def stop_reason(log_text: str, rc: int | None) -> str:
    """How the training call ended, read from its log and exit code."""
    if re.search(r"time budget of [\d.e+-]+ min spent", log_text):
        return "time budget (--max-minutes)"
    if "stopped by SIGTERM" in log_text or rc == 143:
        return "SIGTERM (the script's hard time limit); last.ckpt written at the step reached"
    if re.search(r"trained \d+ steps", log_text):
        return "max steps (--steps)"
    return f"failed (exit code {rc})" if rc else "unknown"


def checkpoint_step(path: Path) -> int | None:
    """``global_step`` of a training checkpoint, None if it is missing or unreadable."""
    if not path.is_file():
        return None
    from simplerecon.model.checkpoints import read_checkpoint  # lazy: torch loads only when there is one

    try:
        return int(read_checkpoint(path).get("global_step", 0))
    except Exception as e:  # (a report must not fail on a bad file: it says so)
        print(f"{path}: unreadable ({e})", file=sys.stderr)
        return None


def write_csv(rows: list[dict], path: Path) -> None:
    cols = ["step", "weights", *VAL_TAGS]
    with path.open("w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def report(args: argparse.Namespace) -> int:
    """Write ``val_curve.csv`` and ``results.txt`` into ``args.out``."""
    from simplerecon.core.tables import format_table  # lazy: keeps --help free of the package import

    run, out = Path(args.run), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = json.loads(Path(args.baseline).read_text()) if args.baseline and Path(args.baseline).is_file() else None
    scalars = read_scalars(run) if run.is_dir() else {}
    rows = val_rows(scalars, base)
    write_csv(rows, out / "val_curve.csv")
    log_text = Path(args.train_log).read_text(errors="replace") if args.train_log else ""
    summary = Path(args.summary) if args.summary else None
    lines = summary.read_text().splitlines() if summary is not None and summary.is_file() else []
    last = checkpoint_step(run / "checkpoints" / "last.ckpt")
    lines += ["", "## training", f"steps: {last if last is not None else '-'} (last.ckpt)"]
    lines.append(f"stopped by: {stop_reason(log_text, args.train_rc)}")
    lines.append(f"precision: {precision_used(log_text)}")
    lines += step_times(scalars, args.batch)
    lines += ["", "## validation (val_curve.csv has every row)"]
    if rows:
        trained = [r for r in rows if r["weights"] == "trained"]
        pick = [r for r in rows if r["weights"] != "trained"] + trained[:1]
        if trained:
            best = min(trained, key=lambda r: r.get("val_loss", float("inf")))
            pick += [dict(best, weights="best (min val loss)"), dict(trained[-1], weights="final")]
        lines.append(format_table(pick, ["step", "weights", *VAL_TAGS]))
    else:
        lines.append("no validation logged")
    (out / "results.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("baseline", help="validate a saved model (the run's starting weights)")
    b.add_argument("--weights", required=True)
    b.add_argument("--val", required=True, help="folder of validation scans")
    b.add_argument("--out", required=True, help="JSON file of the metrics")
    b.add_argument("--accelerator", default="auto")
    b.add_argument("--image-size", default="256x192")
    b.add_argument("--val-batch-size", type=int, default=2)
    b.add_argument("--batches", type=int, default=15)
    b.add_argument("--max-tuples", type=int, default=30)
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--threads", type=int, default=0)
    b.add_argument("--cache-dir", default=None)
    r = sub.add_parser("report", help="val_curve.csv and results.txt of a run")
    r.add_argument("--run", required=True, help="the training run folder")
    r.add_argument("--out", required=True, help="folder for val_curve.csv and results.txt")
    r.add_argument("--baseline", help="JSON of `baseline` (the starting weights' validation)")
    r.add_argument("--summary", help="text file whose lines start results.txt")
    r.add_argument("--train-log", help="the training call's log")
    r.add_argument("--train-rc", type=int, default=None, help="the training call's exit code")
    r.add_argument("--batch", type=int, default=0, help="training batch size")
    args = p.parse_args(argv)
    return baseline(args) if args.cmd == "baseline" else report(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
