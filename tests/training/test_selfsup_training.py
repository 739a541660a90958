"""Self-supervised training (``data.selfsup_scans``): unlabelled posed scans train through the photometric
loss, mixed into the batches with labelled tuples, and their depth is never read."""

from __future__ import annotations

import json
import math

import pytest
import torch
from test_training import TINY, tiny_config

from simplerecon.core.errors import ScanError
from simplerecon.training.data import FrameCache, MixedDataset, TupleDataset
from simplerecon.training.module import DepthDataModule, DepthTrainingModule
from simplerecon.training.train import train


@pytest.fixture
def no_depth_reads(monkeypatch):
    """Depth may be read only for labelled tuples: count the reads."""
    reads = []
    real = FrameCache.depth

    def counted(self, frame, size):
        reads.append(frame.frame_id)
        return real(self, frame, size)

    monkeypatch.setattr(FrameCache, "depth", counted)
    return reads


def _selfsup_config(room_root, tmp_path, **kw):
    data = {"train_root": "", "selfsup_scans": [str(room_root / "scene0000_00")], **kw.pop("data", {})}
    return tiny_config(room_root, tmp_path, data=data, **kw)


def test_selfsup_tuples_read_no_depth_and_the_photometric_loss_falls(room_root, tmp_path, no_depth_reads):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = _selfsup_config(room_root, tmp_path, lr=1e-3)
    module = DepthTrainingModule(cfg.to_dict())
    dm = DepthDataModule(cfg, (64, 64))
    dm.setup("fit")
    assert isinstance(dm.train_set, TupleDataset) and not dm.train_set.labelled and len(dm.train_set) > 2
    item = dm.train_set[0]
    assert not bool(item["labelled"]) and bool(torch.isnan(item["depth_v1hw"]).all())
    batch = {k: v[None] for k, v in item.items()}
    opt = module.configure_optimizers()["optimizer"]
    module.model.train()
    photo = []
    for _ in range(60):
        losses = module._losses(batch, module(batch))
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        photo.append(float(losses["photometric_loss"]))
    assert losses["ms_loss"] == 0 and math.isfinite(photo[0])
    assert min(photo[-5:]) < 0.8 * photo[0], (photo[0], photo[-5:])
    assert no_depth_reads == []


def test_mixed_batches_add_the_supervised_and_the_self_supervised_terms(room_root, tmp_path, no_depth_reads):
    torch.manual_seed(0)
    cfg = _selfsup_config(room_root, tmp_path, data={"train_root": str(room_root)})
    module = DepthTrainingModule(cfg.to_dict())
    dm = DepthDataModule(cfg, (64, 64))
    dm.setup("fit")
    ds = dm.train_set
    assert isinstance(ds, MixedDataset) and len(ds) == sum(len(p) for p in ds.parts)
    lab, unl = ds[0], ds[len(ds) - 1]  # first labelled, last self-supervised
    assert bool(lab["labelled"]) and not bool(unl["labelled"])
    assert torch.equal(ds[(0, 7)]["images_v3hw"], ds.parts[0][(0, 7)]["images_v3hw"])
    batch = {k: torch.stack([lab[k], unl[k]]) for k in lab}
    module.eval()
    with torch.no_grad():
        mixed = module._losses(batch, module(batch))
        one = {k: v[:1] for k, v in batch.items()}
        sup = module._losses(one, module(one))
    w = module.loss_weights
    expected = sup["loss"] + w.photometric * mixed["photometric_loss"] + w.smoothness * mixed["smoothness_loss"]
    torch.testing.assert_close(mixed["loss"], expected, rtol=1e-4, atol=1e-6)
    assert float(mixed["photometric_loss"]) > 0 and float(sup["ms_loss"]) > 0
    assert len(no_depth_reads) > 0  # the labelled tuple's depth, and only that scan's frames
    assert len(set(no_depth_reads)) <= cfg.data.num_views * 2


def test_train_runs_self_supervised_only_and_writes_a_checkpoint(room_root, tmp_path, no_depth_reads):
    cfg = _selfsup_config(room_root, tmp_path, max_steps=3)
    trainer = train(cfg, resume=None, enable_progress_bar=False)
    assert trainer.global_step == 3
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert no_depth_reads == []


def test_selfsup_scans_without_tuples_give_one_clear_error(room_root, tmp_path):
    cfg = _selfsup_config(room_root, tmp_path, data={"selfsup_scans": [str(tmp_path / "missing")]})
    with pytest.raises(ScanError, match="missing"):
        DepthDataModule(cfg, (64, 64)).setup("fit")


def test_cli_self_supervised_trains_and_names_a_missing_scan(room_root, tmp_path, capsys):
    from simplerecon.cli import main

    base = ["train", "--out", str(tmp_path / "run"), "--image-size", "64x64", "--steps", "2", "--quiet"]
    base += ["--set", "data.num_views=3", "--set", "data.num_workers=0", "--set", "model.init_imagenet=false"]
    base += ["--set", f"model.model_overrides={json.dumps(TINY)}", "--threads", "1", "--accelerator", "cpu"]
    assert main([*base, "--self-supervised", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "--self-supervised" in err and "nope" in err and "not found" in err
    assert main([*base, "--self-supervised", str(room_root / "scene0000_00")]) == 0
    assert "trained 2 steps" in capsys.readouterr().out
