"""The training time budget (``optim.max_minutes``, ``--max-minutes``), the report of ``scripts/gpu_burst.sh``
and its answer on a machine without a GPU. (Its dry run, ``BURST_DRY=1 bash scripts/gpu_burst.sh``, takes about
2 minutes on a 2-core CPU: too long for a test.)"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from simplerecon.cli.train import add_parser, build_config
from simplerecon.model.checkpoints import read_checkpoint
from simplerecon.training.config import ConfigError, TrainConfig, config_from_dict
from simplerecon.training.train import train

ROOT = Path(__file__).resolve().parents[2]
TINY = {"num_planes": 8, "cv_channels": [16, 32, 48, 64], "dec_channels": [16, 16, 32, 48], "mlp_hidden": [16, 16]}


def _tiny(room_root: Path, out: Path, **optim) -> TrainConfig:
    data = dict(
        train_root=str(room_root),
        val_root=str(room_root),
        num_views=3,
        image_width=64,
        image_height=64,
        batch_size=1,
        val_batch_size=1,
        max_val_tuples=2,
        num_workers=0,
        color_jitter=0.0,
        flip_prob=0.0,
    )
    model = dict(model_overrides=dict(TINY), init_imagenet=False, image_prior_flip=False)
    run = dict(log_every=1, image_log_every=0, checkpoint_every=1000, val_interval=1000, val_batches=1)
    run.update(out_dir=str(out), threads=1, accelerator="cpu", devices=1)
    return config_from_dict({"data": data, "model": model, "optim": {"lr": 1e-3, **optim}, **run})


def test_max_minutes_stops_early_writes_the_checkpoint_and_validates(room_root, tmp_path):
    torch.set_num_threads(1)
    # 60 microseconds from the start of the call: spent by the time the first step ends
    cfg = _tiny(room_root, tmp_path / "run", max_steps=50, max_minutes=1e-6)
    trainer = train(cfg, resume=None, logger=False)
    assert trainer.global_step == 1
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()  # checkpoint_every 1000: written by the time budget, not periodically
    assert read_checkpoint(ckpt)["global_step"] == 1
    assert "val/loss" in trainer.callback_metrics  # one more validation at the stop (val_interval is 1000)
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_no_time_budget_runs_every_step(room_root, tmp_path):
    torch.set_num_threads(1)
    trainer = train(_tiny(room_root, tmp_path / "run", max_steps=2), resume=None, logger=False, export=False)
    assert trainer.global_step == 2


def test_max_minutes_flag_and_checks(tmp_path):
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    args = p.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--max-minutes", "2.5"])
    assert build_config(args).optim.max_minutes == 2.5
    assert TrainConfig().optim.max_minutes == 0.0
    for bad in (-1.0, float("nan")):
        cfg = TrainConfig()
        cfg.optim.max_minutes = bad
        with pytest.raises(ConfigError, match="max_minutes"):
            cfg.validate()
    assert config_from_dict({"max_minutes": 3}).optim.max_minutes == 3.0  # flat key of the older layout


def _burst_report():
    spec = importlib.util.spec_from_file_location("burst_report", ROOT / "scripts" / "burst_report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_burst_report_of_a_run_stopped_by_its_time_budget(room_root, tmp_path, caplog):
    torch.set_num_threads(1)
    cfg = _tiny(room_root, tmp_path / "run", max_steps=50, max_minutes=1e-6)
    with caplog.at_level(logging.INFO, logger="simplerecon"):
        train(cfg, resume=None, export=False)  # with the TensorBoard logger: the report reads its scalars
    log_file = tmp_path / "train.log"
    log_file.write_text(caplog.text)
    out = tmp_path / "out"
    args = ["report", "--run", str(tmp_path / "run"), "--out", str(out), "--train-log", str(log_file), "--batch", "1"]
    assert _burst_report().main(args) == 0
    text = (out / "results.txt").read_text()
    assert "steps: 1 (last.ckpt)" in text and "stopped by: time budget" in text, text
    rows = (out / "val_curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,weights,val_loss,abs_rel") and rows[1].startswith("1,trained,"), rows


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("timeout") is None, reason="needs bash, timeout")
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the answer of a machine without a CUDA GPU")
def test_gpu_burst_without_a_gpu_says_so_and_exits_3(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path / "out"), BURST_WORK=str(tmp_path / "work"), WHEELS=str(tmp_path / "none"))
    env.pop("BURST_DRY", None)
    r = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_burst.sh")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 3, r.stdout[-2000:] + r.stderr[-2000:]
    text = (tmp_path / "out" / "results.txt").read_text()
    assert "no CUDA GPU is visible to torch" in text and "BURST_DRY=1" in text, text
    assert not (tmp_path / "work" / "train").exists()  # nothing was rendered


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_gpu_burst_refuses_an_unknown_scan_kind_before_writing_anything(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path / "out"), BURST_WORK=str(tmp_path / "work"), SYNTH_KINDS="wide large-huge")
    r = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_burst.sh")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert "unknown kind 'huge' in SYNTH_KINDS" in r.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "work").exists()
