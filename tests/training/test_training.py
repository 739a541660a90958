"""Training loop: a tiny model overfits one tuple, resume continues exactly, DDP ranks stay identical."""

from __future__ import annotations

import json
import os
import pickle
import signal
import time
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch
import torch.nn as nn

from simplerecon.cli import main
from simplerecon.core.errors import ConfigError
from simplerecon.data.formats import load_scan
from simplerecon.data.tuples import FrameTuple, write_tuples
from simplerecon.model import load_model, save_model
from simplerecon.model.depth_model import DepthModel
from simplerecon.model.presets import get_preset
from simplerecon.training.config import TrainConfig, config_from_dict
from simplerecon.training.init import plane_depths, plane_resampling_matrix, resample_planes
from simplerecon.training.module import (
    AtomicCheckpointIO,
    DepthDataModule,
    DepthTrainingModule,
    build_model_for,
    lr_factor,
)
from simplerecon.training.rates import element_rates, install_element_rates, lr_groups
from simplerecon.training.train import (
    TrainingStopped,
    average_checkpoints,
    export_checkpoint,
    train,
    validate,
)

TINY = {"num_planes": 8, "cv_channels": [16, 32, 48, 64], "dec_channels": [16, 16, 32, 48], "mlp_hidden": [16, 16]}


def tiny_config(room_root: Path, out: Path, **kw) -> TrainConfig:
    """A tiny CPU run; ``kw`` are config keys, flat ones of the older layout (``lr``, ``max_steps``,
    ``model_overrides``, ...) included, and ``data`` a dict of data settings."""
    data = dict(
        train_root=str(room_root),
        num_views=3,
        image_width=64,
        image_height=64,
        batch_size=1,
        num_workers=0,
        color_jitter=0.0,
        flip_prob=0.0,
    )
    data.update(kw.pop("data", {}))
    base = dict(
        model_overrides=dict(TINY),
        init_imagenet=False,
        image_prior_flip=False,
        lr=1e-3,
        log_every=1,
        image_log_every=0,
        checkpoint_every=1000,
        val_interval=1000,
        out_dir=str(out),
        threads=1,
        accelerator="cpu",
        devices=1,
    )
    base.update(kw)
    return config_from_dict({"data": data, **base})


@pytest.fixture(scope="module")
def tuple_file(room_root, tmp_path_factory) -> Path:
    scan = load_scan(room_root / "scene0000_00")
    ids = scan.frame_ids
    tuples = [FrameTuple(scan.name, ids[r], (ids[r - 2], ids[r + 2])) for r in (3, 5, 7, 9)]
    return write_tuples(tmp_path_factory.mktemp("tuples") / "train.txt", tuples)


def test_lr_schedule_steps():
    assert [lr_factor(s, [10, 20], 0.1) for s in (0, 9, 10, 19, 20, 99)] == pytest.approx([1, 1, 0.1, 0.1, 0.01, 0.01])


def test_lr_multipliers_give_a_part_of_the_network_its_own_rate():
    """The longest matching prefix sets a parameter's LR factor; the rest keep the base rate, which the
    schedule then scales group by group; a prefix that matches nothing or a bad factor is refused."""
    model = DepthModel(get_preset("lite", **{**TINY, "image_width": 64, "image_height": 64, "num_views": 3}))
    block, conv1 = "cost_volume_net.convs.ds_conv_0.", "cost_volume_net.convs.ds_conv_0.conv1."
    groups = lr_groups(model, {block: 20, conv1: 5})
    by_id = {id(p): f for f, ps in groups.items() for p in ps}
    names = dict(model.named_parameters())
    assert by_id[id(names[conv1 + "weight"])] == 5 and by_id[id(names[block + "conv2.weight"])] == 20
    assert sum(len(ps) for ps in groups.values()) == len(names) and len(groups[1.0]) == sum(
        not n.startswith(block) for n in names
    )
    cfg = TrainConfig()
    cfg.optim.lr, cfg.optim.lr_steps, cfg.optim.lr_gamma, cfg.optim.lr_multipliers = 1e-3, [2], 0.5, {block: 20}
    module = DepthTrainingModule(cfg.to_dict(), model=model)
    opt_sched = module.configure_optimizers()
    opt, sched = opt_sched["optimizer"], opt_sched["lr_scheduler"]["scheduler"]
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-3, 2e-2])
    for _ in range(2):
        opt.step()
        sched.step()
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([5e-4, 1e-2])
    with pytest.raises(ConfigError, match="no parameter of the model starts with 'decoder.nope'"):
        lr_groups(model, {"decoder.nope": 2})
    with pytest.raises(ConfigError, match="positive number"):
        lr_groups(model, {block: 0})


def test_indexed_lr_multiplier_is_a_learning_rate_of_those_elements_alone():
    """``NAME[index]`` keys give some elements of one parameter their own AdamW rate: the same trajectory
    as those elements in a parameter group of their own, while the other elements keep the base rate."""

    class One(nn.Module):
        def __init__(self):
            super().__init__()
            self.weight = nn.Parameter(torch.randn(4, 6, generator=torch.Generator().manual_seed(0)))

    m = One()
    a = nn.Parameter(m.weight.detach()[:, :2].clone())
    b = nn.Parameter(m.weight.detach()[:, 2:].clone())
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2, weight_decay=0.1)
    install_element_rates(opt, element_rates(m, {"weight[:, 2:]": 20}))
    ref = torch.optim.AdamW([{"params": [a]}, {"params": [b], "lr": 0.2}], lr=1e-2, weight_decay=0.1)
    gen = torch.Generator().manual_seed(1)
    for _ in range(5):
        g = torch.randn(4, 6, generator=gen)
        m.weight.grad, a.grad, b.grad = g.clone(), g[:, :2].clone(), g[:, 2:].clone()
        opt.step()
        ref.step()
    moved = (m.weight.detach() - One().weight.detach()).abs()
    assert moved[:, 2:].mean() > 10 * moved[:, :2].mean()
    # (tolerance: 20x the rounding of a float32 step)
    torch.testing.assert_close(m.weight.detach(), torch.cat([a, b], 1).detach(), rtol=1e-5, atol=2e-5)
    # through the training module, relative to a prefix group's factor
    model = DepthModel(get_preset("lite", **{**TINY, "image_width": 64, "image_height": 64, "num_views": 3}))
    block, w1 = "cost_volume_net.convs.ds_conv_0.", "cost_volume_net.convs.ds_conv_0.conv1.weight"
    deltas = []
    for mult in ({block: 2}, {block: 2, w1 + "[:, 1:]": 10}):
        cfg = TrainConfig()
        cfg.optim.lr, cfg.optim.lr_multipliers = 1e-3, mult
        start = {n: p.detach().clone() for n, p in model.named_parameters()}
        opt = DepthTrainingModule(cfg.to_dict(), model=model).configure_optimizers()["optimizer"]
        for p in model.parameters():
            p.grad = torch.ones_like(p)
        opt.step()
        deltas.append(dict(model.named_parameters())[w1].detach() - start[w1])
        with torch.no_grad():
            for n, p in model.named_parameters():
                p.copy_(start[n])
    torch.testing.assert_close(deltas[1][:, :1], deltas[0][:, :1])
    torch.testing.assert_close(deltas[1][:, 1:], 5 * deltas[0][:, 1:])
    for bad, match in (
        ({w1 + "[:, 99:]": 2}, "selects no element"),
        ({w1 + "[:, :, :, :, 0]": 2}, "too many indices"),
        ({"decoder.nope.weight[0]": 2}, "no trainable parameter"),
        ({w1 + "[:, x]": 2}, "not an integer or a start:stop slice"),
        ({w1 + "[:, 1:": 2}, "NAME\\[i, a:b"),
        ({w1 + "[:, 1:]": 2, w1 + "[0]": 3}, "overlaps another indexed key"),
    ):
        with pytest.raises(ConfigError, match=match):
            element_rates(model, bad)
    with pytest.raises(ConfigError, match="positive number"):
        config_from_dict({"optim": {"lr_multipliers": {w1 + "[0]": -1}}}).validate()  # before any model


def test_tiny_model_overfits_one_tuple(room_root, tuple_file, tmp_path):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = tiny_config(room_root, tmp_path, data={"train_tuples": str(tuple_file)}, lr=2e-3)
    module = DepthTrainingModule(cfg.to_dict())
    dm = DepthDataModule(cfg, (64, 64))
    dm.setup("fit")
    batch = {k: v[None] for k, v in dm.train_set[0].items()}
    opt = module.configure_optimizers()["optimizer"]
    module.model.train()
    losses = []
    for _ in range(150):
        out = module(batch)
        loss = module._losses(batch, out)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = losses[0], min(losses[-10:])
    assert first / last >= 5.0, (first, last)


class _StopAt(pl.Callback):
    def __init__(self, step):
        self.step = step

    def on_train_batch_end(self, trainer, *a):
        if trainer.global_step >= self.step:
            trainer.should_stop = True


class _SigtermAt(pl.Callback):
    """Sends this process SIGTERM once step ``step`` has finished, as ``kill PID`` would."""

    def __init__(self, step):
        self.step = step

    def on_train_batch_end(self, trainer, *a):
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGTERM)


def test_sigterm_writes_the_finished_step_and_resume_matches(room_root, tuple_file, tmp_path):
    torch.set_num_threads(1)
    # augmentation on, one worker process: order, flips and jitter must all come back the same
    common = dict(
        data={"train_tuples": str(tuple_file), "color_jitter": 0.2, "flip_prob": 0.5, "num_workers": 1},
        image_prior_flip=True,
        max_steps=5,
        checkpoint_every=1000,
    )
    ref = train(tiny_config(room_root, tmp_path / "ref", **common), resume=None, logger=False, export=False)
    cfg = tiny_config(room_root, tmp_path / "run", **common)
    with pytest.raises(TrainingStopped) as stop:
        train(cfg, resume="auto", extra_callbacks=[_SigtermAt(3)], logger=False, export=False)
    assert stop.value.step == 3
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ck["global_step"] == 3  # no periodic checkpoint was due: this one came from the SIGTERM
    resumed = train(cfg, resume="auto", logger=False, export=False)
    assert resumed.global_step == 5
    w_ref, w_res = _weights(ref), _weights(resumed)
    assert all(torch.allclose(w_ref[k].float(), w_res[k].float(), atol=1e-5) for k in w_ref)


def _weights(trainer):
    return {k: v.detach().clone() for k, v in trainer.lightning_module.state_dict().items()}


def test_resume_continues_where_it_stopped(room_root, tuple_file, tmp_path):
    torch.set_num_threads(1)
    common = dict(
        data={"train_tuples": str(tuple_file), "color_jitter": 0.2, "flip_prob": 0.5},
        image_prior_flip=True,
        max_steps=8,
        lr_steps=[6],
        checkpoint_every=4,
    )
    # uninterrupted reference run
    ref = train(tiny_config(room_root, tmp_path / "ref", **common), resume=None, logger=False, export=False)
    assert ref.global_step == 8
    # the same run killed after 4 steps (a checkpoint every 4), then resumed with the same command
    cfg = tiny_config(room_root, tmp_path / "run", snapshot_every=2, snapshot_from=3, **common)
    first = train(cfg, resume="auto", extra_callbacks=[_StopAt(4)], logger=False, export=False)
    assert first.global_step == 4
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    ck = torch.load(last, map_location="cpu", weights_only=False)
    assert ck["global_step"] == 4 and "rng_states" in ck and ck["hyper_parameters"]["config"]["optim"]["max_steps"] == 8
    assert ck["optimizer_states"][0]["state"]  # Adam moments saved
    snap4 = torch.load(
        tmp_path / "run" / "checkpoints" / "snapshot-000004.ckpt", map_location="cpu", weights_only=False
    )
    assert snap4["global_step"] == 4 and all(
        torch.equal(v, ck["state_dict"][k]) for k, v in snap4["state_dict"].items()
    )
    resumed = train(cfg, resume="auto", logger=False, export=True)
    assert resumed.global_step == 8
    # kept snapshots: the multiples of 2 from step 3 on (not 2), before and after the resume, no temp files
    snaps = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("snapshot-*"))
    assert snaps == ["snapshot-000004.ckpt", "snapshot-000006.ckpt", "snapshot-000008.ckpt"]
    snap = torch.load(tmp_path / "run" / "checkpoints" / snaps[1], map_location="cpu", weights_only=False)
    assert snap["global_step"] == 6 and "rng_states" in snap
    opt_state = resumed.optimizers[0].state_dict()["state"]
    assert all(int(s["step"]) == 8 for s in opt_state.values())  # optimizer continued, not restarted
    assert resumed.lr_scheduler_configs[0].scheduler.get_last_lr()[0] == pytest.approx(1e-4)  # past the step at 6
    w_ref, w_res = _weights(ref), _weights(resumed)
    for k in w_ref:
        assert torch.allclose(w_ref[k].float(), w_res[k].float(), atol=1e-5), k
    sd = _check_exports_and_validation(room_root, tmp_path, last, w_res)
    _check_a_fresh_run_moves_the_earlier_one_aside(room_root, tmp_path, common, snaps, sd)


def _check_exports_and_validation(room_root: Path, tmp_path: Path, last: Path, w_res: dict) -> dict:
    """The finished run's export loads as a model; --export, --validate and --half of its last.ckpt work.
    Returns the exported model's state dict."""
    exported = tmp_path / "run" / "model.safetensors"
    assert exported.is_file()
    m = load_model(exported)
    assert m.config.num_planes == 8 and m.image_size == (64, 64)
    sd = m.state_dict()
    k = next(k for k in sd if k.endswith("weight"))
    assert torch.allclose(sd[k], w_res["model." + k])
    export_checkpoint(last, tmp_path / "exported_dir")
    assert (tmp_path / "exported_dir" / "model.safetensors").is_file()
    vcfg = tiny_config(
        room_root, tmp_path / "val", data={"val_root": str(room_root), "max_val_tuples": 2, "val_batch_size": 1}
    )
    metrics = validate(vcfg, last)
    assert metrics["global_step"] == 8  # last.ckpt of the finished run
    assert 0 < metrics["val/loss"] < 100 and 0 <= metrics["val_metrics/abs_rel"] < 10
    assert 0 <= metrics["val_metrics/a25"] <= 100
    half = export_checkpoint(last, tmp_path / "half.safetensors", half=True)
    assert half.stat().st_size < 0.6 * (tmp_path / "exported_dir" / "model.safetensors").stat().st_size
    mh = load_model(half)
    ph = dict(mh.named_parameters())
    full = dict(load_model(tmp_path / "exported_dir").named_parameters())
    assert all(p.dtype == torch.float32 for p in ph.values())
    assert all(torch.allclose(ph[k], full[k], rtol=2e-3, atol=1e-4) for k in full)
    # buffers keep float32: the plane ramp and the projection epsilon are exact, not float16-rounded
    bh, bf = dict(mh.named_buffers()), dict(load_model(tmp_path / "exported_dir").named_buffers())
    for k in ("cost_volume.linear_ramp_1d11", "cost_volume.projector.eps"):
        assert torch.equal(bh[k], bf[k]) and float(bh[k].flatten()[-1]) > 0, k
    assert not torch.equal(bf["cost_volume.linear_ramp_1d11"].half().float(), bf["cost_volume.linear_ramp_1d11"])
    return sd


def _check_a_fresh_run_moves_the_earlier_one_aside(room_root, tmp_path, common: dict, snaps: list, sd: dict):
    """A fresh run into the same folder first moves the earlier run's checkpoints aside, so it never
    mixes its snapshots with them or exports them; 3 steps with a checkpoint every 4: the end is saved."""
    exported = tmp_path / "run" / "model.safetensors"
    ckdir = tmp_path / "run" / "checkpoints"
    fresh = train(
        tiny_config(room_root, tmp_path / "run", **{**common, "max_steps": 3}), resume=None, logger=False, export=True
    )
    assert fresh.global_step == 3
    (earlier,) = ckdir.glob("earlier-*")
    assert sorted(p.name for p in earlier.iterdir()) == ["last.ckpt", *snaps]
    assert torch.load(earlier / "last.ckpt", map_location="cpu", weights_only=True)["global_step"] == 8
    assert not list(ckdir.glob("snapshot-*")) and not [p for p in ckdir.iterdir() if ".tmp" in p.name]
    ck3 = torch.load(ckdir / "last.ckpt", map_location="cpu", weights_only=True)
    assert ck3["global_step"] == 3
    m3 = load_model(exported).state_dict()  # the export is this run's last state, not the earlier run's
    wk = next(n for n in m3 if n.endswith("weight") and m3[n].ndim == 4)
    assert torch.equal(m3[wk], ck3["state_dict"]["model." + wk]) and not torch.equal(m3[wk], sd[wk])


class SaveRankWeights(pl.Callback):
    """Writes each rank's final parameters (for the DDP test).

    BatchNorm running statistics are not parameters: DDP broadcasts them from rank 0 before each
    forward, so after the last step they hold each rank's own batch statistics (as officially,
    without sync_batchnorm)."""

    def __init__(self, folder: str):
        self.folder = folder

    def on_train_end(self, trainer, pl_module):
        sd = {k: v.detach().cpu() for k, v in pl_module.named_parameters()}
        torch.save({"sd": sd, "step": trainer.global_step}, Path(self.folder) / f"rank{trainer.global_rank}.pt")


@pytest.mark.slow
def test_ddp_two_cpu_processes_end_identical(room_root, tuple_file, tmp_path):
    cfg = tiny_config(
        room_root,
        tmp_path / "ddp",
        data={"train_tuples": str(tuple_file), "color_jitter": 0.2, "flip_prob": 0.5},
        max_steps=3,
        devices=2,
        strategy="ddp_spawn",
        image_prior_flip=True,
    )
    train(cfg, resume=None, extra_callbacks=[SaveRankWeights(str(tmp_path))], logger=False, export=False)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert r0["step"] == r1["step"] == 3
    pl.seed_everything(cfg.seed, verbose=False)
    init = dict(DepthTrainingModule(cfg.to_dict()).named_parameters())  # same seed -> the starting weights
    assert set(r0["sd"]) == set(init)
    moved = 0
    for k, v in r0["sd"].items():
        assert torch.equal(v, r1["sd"][k]), k
        if not torch.equal(v, init[k].detach()):
            moved += 1
    assert moved > 10  # the weights did train


def _fake_checkpoint(path: Path, cfg: TrainConfig, seed: int) -> dict[str, torch.Tensor]:
    """A checkpoint file as Lightning writes it (config + ``model.``-prefixed state dict), random weights."""
    torch.manual_seed(seed)
    model = build_model_for(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_()
    sd = model.state_dict()
    torch.save(
        {
            "hyper_parameters": {"config": cfg.to_dict()},
            "state_dict": {"model." + k: v for k, v in sd.items()},
            "global_step": seed,
        },
        path,
    )
    return sd


def test_export_averages_the_weights_of_several_checkpoints(room_root, tmp_path):
    cfg = tiny_config(room_root, tmp_path / "run")
    sds = [_fake_checkpoint(tmp_path / f"s{i}.ckpt", cfg, seed=i) for i in range(3)]
    model, _, last = average_checkpoints([tmp_path / f"s{i}.ckpt" for i in range(3)])
    assert last["global_step"] == 2
    avg = model.state_dict()
    n_float = 0
    for k, v in avg.items():
        if v.is_floating_point():
            n_float += 1
            assert torch.allclose(v, (sds[0][k] + sds[1][k] + sds[2][k]) / 3, atol=1e-6), k
        else:  # integer buffers (BatchNorm step counters) come from the last checkpoint
            assert torch.equal(v, sds[2][k]), k
    assert n_float > 10
    # through the CLI: several --export checkpoints write their average
    out = tmp_path / "avg.safetensors"
    assert main(["train", "--export", str(tmp_path / "s0.ckpt"), str(tmp_path / "s2.ckpt"), "--to", str(out)]) == 0
    k = next(k for k, v in sds[0].items() if v.is_floating_point() and k.endswith("weight"))
    assert torch.allclose(load_model(out).state_dict()[k], (sds[0][k] + sds[2][k]) / 2, atol=1e-6)
    # a weights file (e.g. the model a fine-tune started from) averages with checkpoints
    soup = tmp_path / "soup.safetensors"
    assert main(["train", "--export", str(out), str(tmp_path / "s1.ckpt"), "--to", str(soup)]) == 0
    want = ((sds[0][k] + sds[2][k]) / 2 + sds[1][k]) / 2
    assert torch.allclose(load_model(soup).state_dict()[k], want, atol=1e-6)


def test_averaging_checkpoints_of_different_architectures_names_the_file(room_root, tmp_path, capsys):
    cfg = tiny_config(room_root, tmp_path / "run")
    _fake_checkpoint(tmp_path / "a.ckpt", cfg, seed=0)
    other = tiny_config(room_root, tmp_path / "run", model_overrides={**TINY, "mlp_hidden": [16, 8]})
    _fake_checkpoint(tmp_path / "b.ckpt", other, seed=1)
    assert (
        main(
            [
                "train",
                "--export",
                str(tmp_path / "a.ckpt"),
                str(tmp_path / "b.ckpt"),
                "--to",
                str(tmp_path / "x.safetensors"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "b.ckpt" in err and "differs" in err
    assert not (tmp_path / "x.safetensors").exists()


def test_averaging_a_model_of_another_depth_sweep_resamples_it_to_the_first_ones(tmp_path):
    """A start model (6 planes to 2 m) and its fine-tune extended by 2 planes of the same spacing average on
    the first member's sweep: the old planes are the mean of both, the new planes half the fine-tune's
    (the start reads them with weight 0); every other tensor is the plain mean."""
    arch = {**TINY, "image_width": 64, "image_height": 64, "num_views": 3}
    r = (2.0 / 0.25) ** (1 / 5)
    torch.manual_seed(2)
    start = DepthModel(get_preset("lite", **{**arch, "num_planes": 6, "max_depth": 2.0}))
    tuned = DepthModel(get_preset("lite", **{**arch, "num_planes": 8, "max_depth": 2.0 * r**2}))
    tuned.load_state_dict(resample_planes(start.state_dict(), plane_depths(start), tuned))
    with torch.no_grad():
        for p in tuned.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_model(start, tmp_path / "start.safetensors")
    save_model(tuned, tmp_path / "tuned.safetensors")
    model, _, _ = average_checkpoints([tmp_path / "tuned.safetensors", tmp_path / "start.safetensors"])
    assert model.config.num_planes == 8
    got, a, b = model.state_dict(), start.state_dict(), tuned.state_dict()
    w = "cost_volume_net.convs.ds_conv_0.conv1.weight"
    torch.testing.assert_close(got[w][:, :6], (a[w] + b[w][:, :6]) / 2)
    torch.testing.assert_close(got[w][:, 6:], b[w][:, 6:] / 2)
    d = "cost_volume_net.convs.ds_conv_0.downsample.0.weight"
    torch.testing.assert_close(got[d][:, :6], (a[d] + b[d][:, :6]) / 2)
    k = "depth_decoder.convs.in_conv_04.0.conv1.weight"
    torch.testing.assert_close(got[k], (a[k] + b[k]) / 2)
    # the other order gives the start's sweep (the new planes are cut, with a warning)
    assert (
        average_checkpoints([tmp_path / "start.safetensors", tmp_path / "tuned.safetensors"])[0].config.num_planes == 6
    )


class _WeightsAtStart(pl.Callback):
    def on_train_start(self, trainer, module):
        self.sd = {k: v.detach().clone() for k, v in module.model.state_dict().items()}


def _weights_at_start(room_root: Path, out: Path, **kw) -> dict[str, torch.Tensor]:
    """The model weights a 1-step run of ``tiny_config(room_root, out, **kw)`` starts training from."""
    seen = _WeightsAtStart()
    cfg = tiny_config(room_root, out, max_steps=1, **kw)
    t = train(cfg, resume=None, extra_callbacks=[seen], logger=False, export=False)
    assert t.global_step == 1
    return seen.sd


def test_init_weights_starts_a_new_run_from_a_saved_model(room_root, tmp_path, capsys):
    torch.set_num_threads(1)
    cfg = tiny_config(room_root, tmp_path / "run")
    src_sd = _fake_checkpoint(tmp_path / "src.ckpt", cfg, seed=3)
    shipped = tmp_path / "shipped.safetensors"
    export_checkpoint(tmp_path / "src.ckpt", shipped, half=True)  # as the package ships its weights
    seen = _weights_at_start(room_root, tmp_path / "new", init_weights=str(shipped))
    params = {k for k, _ in build_model_for(cfg).named_parameters()}
    n = 0
    for k, v in seen.items():
        if v.is_floating_point():
            n += 1
            # parameters in float16 storage: equal to half precision, buffers exact; the run trains in float32
            want = src_sd[k].half().float() if k in params else src_sd[k]
            assert v.dtype == torch.float32 and torch.equal(v, want), k
    assert n > 10
    # without init weights the same config starts elsewhere
    fresh = _weights_at_start(room_root, tmp_path / "fresh")
    k = next(k for k, v in src_sd.items() if v.is_floating_point() and k.endswith("weight"))
    assert not torch.allclose(fresh[k], seen[k])
    # another input size is the same architecture: accepted, same weights
    resized = _weights_at_start(
        room_root, tmp_path / "big", init_weights=str(shipped), data={"image_width": 96, "image_height": 64}
    )
    assert torch.equal(resized[k], seen[k])
    # another plane count is accepted: the plane-indexed weights are resampled (exactly: 15 planes hold the 8)
    replaned = _weights_at_start(
        room_root, tmp_path / "p", init_weights=str(shipped), model_overrides={**TINY, "num_planes": 15}
    )
    w8 = seen["cost_volume_net.convs.ds_conv_0.conv1.weight"]
    w15 = replaned["cost_volume_net.convs.ds_conv_0.conv1.weight"]
    assert w15.shape[1] == 15 and torch.equal(w15[:, ::2], w8) and torch.all(w15[:, 1::2] == 0)
    s8 = seen["cost_volume_net.convs.ds_conv_0.downsample.0.weight"]  # 8 planes -> 16 channels: a 1x1 conv
    s15 = replaned["cost_volume_net.convs.ds_conv_0.downsample.0.weight"]
    assert torch.equal(s15[:, ::2], s8) and torch.all(s15[:, 1::2] == 0)
    assert torch.equal(replaned[k], seen[k])
    # another architecture: refused before training, naming the file and the differing field
    other = tiny_config(
        room_root,
        tmp_path / "o",
        max_steps=1,
        init_weights=str(shipped),
        model_overrides={**TINY, "mlp_hidden": [16, 8]},
    )
    with pytest.raises(ValueError, match=r"shipped\.safetensors.*mlp_hidden=\(16, 16\) \(run: \(16, 8\)\)"):
        train(other, resume=None, logger=False, export=False)
    # CLI: a missing file is one clear line
    missing = str(tmp_path / "nope.safetensors")
    assert main(["train", "--data", str(room_root), "--out", str(tmp_path / "c"), "--init-weights", missing]) == 2
    assert "nope.safetensors: init weights file not found" in capsys.readouterr().err


@pytest.mark.parametrize("src,dst", [(8, 15), (16, 31), (6, 20), (16, 8), (16, 20)])
def test_plane_resampling_keeps_the_cost_volume_encoder(src, dst):
    """The resampled first encoder block on a new sweep computes what the old block computed on the old
    sweep, for any cost that is linear in log depth between the new planes (then the old planes' values
    are the interpolation R @ new): exact for every pair, including the shortcut changes (16 = the
    block's width: identity -> 1x1 conv) and fewer planes."""
    R = plane_resampling_matrix(src, dst)
    assert R.shape == (src, dst) and torch.allclose(R.sum(1), torch.ones(src, dtype=R.dtype))
    assert torch.all(R >= 0) and R[0, 0] == 1 and R[-1, -1] == 1  # the end planes coincide
    torch.manual_seed(src * 100 + dst)
    arch = {**TINY, "image_width": 64, "image_height": 64, "num_views": 3}
    a = DepthModel(get_preset("lite", **{**arch, "num_planes": src})).eval()
    b = DepthModel(get_preset("lite", **{**arch, "num_planes": dst})).eval()
    b.load_state_dict(resample_planes(a.state_dict(), src, b))
    new_cost = torch.randn(2, dst, 16, 16)  # a cost per new plane, linear in between
    old_cost = torch.einsum("kj,bjhw->bkhw", R.float(), new_cost)
    with torch.no_grad():
        ya = a.cost_volume_net.convs["ds_conv_0"](old_cost)
        yb = b.cost_volume_net.convs["ds_conv_0"](new_cost)
    assert torch.allclose(ya, yb, atol=1e-5), float((ya - yb).abs().max())
    assert b.cost_volume.depth_planes().shape == (dst,)


def _wave_tuple():
    """A 3-view 64x64 tuple of smooth waves with small sideways baselines: images, K, world_T_cam."""
    yy, xx = torch.meshgrid(torch.linspace(0, 6, 64), torch.linspace(0, 6, 64), indexing="ij")
    img = torch.stack([torch.sin(xx * 2 + yy), torch.cos(xx - yy * 3), torch.sin(xx * yy)], 0)
    images = torch.stack([img, img.roll(2, -1), img.roll(-2, -2)])[None]
    K = torch.tensor([[50.0, 0, 32, 0], [0, 50, 32, 0], [0, 0, 1, 0], [0, 0, 0, 1]]).repeat(1, 3, 1, 1)
    poses = torch.eye(4).repeat(1, 3, 1, 1)
    poses[0, 1, 0, 3], poses[0, 2, 1, 3] = 0.1, -0.1
    return images, K, poses


def test_plane_resampling_nested_sweeps_keep_the_depth_output():
    """When the new planes include the old ones (8 -> 15: every second plane), the whole model's output is
    unchanged on a real multi-view input."""
    torch.manual_seed(0)
    arch = {**TINY, "image_width": 64, "image_height": 64, "num_views": 3}
    a = DepthModel(get_preset("lite", **{**arch, "num_planes": 8})).eval()
    b = DepthModel(get_preset("lite", **{**arch, "num_planes": 15})).eval()
    b.load_state_dict(resample_planes(a.state_dict(), 8, b))
    assert torch.allclose(b.cost_volume.depth_planes()[::2], a.cost_volume.depth_planes())
    images, K, poses = _wave_tuple()
    with torch.no_grad():
        ca, cb = (m(images, K, poses, return_cost_volume=True) for m in (a, b))
    vol = next(k for k in ca if "cost" in k)
    assert torch.allclose(cb[vol][:, ::2], ca[vol], atol=1e-5)  # same costs on the shared planes
    assert torch.allclose(ca["log_depth_s0"], cb["log_depth_s0"], atol=1e-5)


def test_plane_resampling_extends_the_depth_range_exactly():
    """A sweep extended beyond its far plane with the same spacing (6 planes over 0.25-2 m -> 8 planes over
    0.25-2 * r^2 m, r the plane ratio) keeps the old planes, gives the new far planes weight 0 and so keeps
    the whole model's output; a range cut clamps the lost planes to the new end plane."""
    torch.manual_seed(1)
    arch = {**TINY, "image_width": 64, "image_height": 64, "num_views": 3}
    r = (2.0 / 0.25) ** (1 / 5)
    a = DepthModel(get_preset("lite", **{**arch, "num_planes": 6, "max_depth": 2.0})).eval()
    b = DepthModel(get_preset("lite", **{**arch, "num_planes": 8, "max_depth": 2.0 * r**2})).eval()
    R = plane_resampling_matrix(plane_depths(a), plane_depths(b))
    assert torch.equal(R, torch.eye(6, 8, dtype=R.dtype))  # old planes copied, new ones unread
    b.load_state_dict(resample_planes(a.state_dict(), plane_depths(a), b))
    assert torch.allclose(b.cost_volume.depth_planes()[:6], a.cost_volume.depth_planes(), rtol=1e-6)
    w = b.state_dict()["cost_volume_net.convs.ds_conv_0.conv1.weight"]
    assert float(w[:, 6:].abs().max()) == 0.0 and float(w[:, :6].abs().max()) > 0
    images, K, poses = _wave_tuple()
    with torch.no_grad():
        ya, yb = (m(images, K, poses)["log_depth_s0"] for m in (a, b))
    assert torch.allclose(ya, yb, atol=1e-5), float((ya - yb).abs().max())
    cut = plane_resampling_matrix(plane_depths(b), plane_depths(a))  # 8 -> 6 planes: the two far ones clamp
    assert torch.equal(cut[6:], torch.zeros(2, 6, dtype=cut.dtype).index_fill_(1, torch.tensor([5]), 1.0))
    with pytest.raises(ValueError, match="increasing"):
        plane_resampling_matrix(torch.tensor([1.0, 0.5]), 4)


def test_plane_resampling_refuses_what_it_cannot_hold():
    arch = {**TINY, "image_width": 64, "image_height": 64, "num_views": 3}
    a = DepthModel(get_preset("lite", **{**arch, "num_planes": 6}))
    # 16 planes = the encoder's first width: its shortcut is the identity, the old 1x1 projection does not fit
    b = DepthModel(get_preset("lite", **{**arch, "num_planes": 16}))
    with pytest.raises(ValueError, match="6 -> 16 planes"):
        resample_planes(a.state_dict(), 6, b)


def test_resume_refuses_a_truncated_or_foreign_checkpoint(room_root, tuple_file, tmp_path):
    cfg = tiny_config(room_root, tmp_path / "run", data={"train_tuples": str(tuple_file)}, max_steps=2)
    train(cfg, resume="auto", logger=False, export=False)
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 2  # final step saved
    # the same folder with another plane count: named, with the setting that differs
    other = tiny_config(
        room_root,
        tmp_path / "run",
        data={"train_tuples": str(tuple_file)},
        max_steps=4,
        model_overrides={**TINY, "num_planes": 6},
    )
    with pytest.raises(ConfigError, match=r"last\.ckpt: holds a model with other settings \(num_planes 8 -> 6\)"):
        train(other, resume="auto", logger=False, export=False)
    # cut off as by a kill during a (non-atomic) write
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 3])
    more = tiny_config(room_root, tmp_path / "run", data={"train_tuples": str(tuple_file)}, max_steps=4)
    with pytest.raises(ValueError, match=r"last\.ckpt: unreadable checkpoint to resume from"):
        train(more, resume="auto", logger=False, export=False)


def test_resume_after_a_session_shorter_than_the_checkpoint_interval_is_exact(
    room_root, tuple_file, tmp_path, killed_writer, live_writer
):
    """The end-of-run last.ckpt of a session with no periodic checkpoint continues like any other, also when
    an older version wrote it (flat config), and the resumed run removes the temporary files that writers
    killed mid-write left, but not a live writer's."""
    torch.set_num_threads(1)
    common = dict(
        data={"train_tuples": str(tuple_file), "color_jitter": 0.2, "flip_prob": 0.5},
        image_prior_flip=True,
        checkpoint_every=4,
    )
    ref = train(
        tiny_config(room_root, tmp_path / "ref", max_steps=6, **common), resume=None, logger=False, export=False
    )
    first = train(
        tiny_config(room_root, tmp_path / "run", max_steps=2, **common), resume="auto", logger=False, export=False
    )
    assert first.global_step == 2
    # as left by an older version: its flat config in the checkpoint and config.json ...
    run, ckdir = tmp_path / "run", tmp_path / "run" / "checkpoints"
    _flatten_stored_configs(run)
    # ... and the temporary files of writes killed mid-way: this host's (a writer SIGKILLed while writing
    # last.ckpt), another host's, an earlier version's, all from before the run; and one of a live writer
    orphans = [killed_writer(ckdir / "last.ckpt"), killed_writer(run / "config.json")]
    orphans += [_old_file(ckdir / ".last.ckpt.tmp-0123abcd-4242-xyz.ckpt"), _old_file(ckdir / ".last.ckpt.1234.tmp")]
    orphans += [_old_file(ckdir / "snapshot-000002.ckpt.tmp"), _old_file(run / ".config.json.k2j4h5g6.tmp.json")]
    with live_writer(ckdir / "best.ckpt") as live:
        resumed = train(tiny_config(room_root, run, max_steps=6, **common), resume="auto", logger=False, export=False)
        assert live.exists()  # a concurrent writer's file is kept
    assert resumed.global_step == 6
    assert not [p for p in orphans if p.exists()]
    left = [p for p in [*run.iterdir(), *ckdir.iterdir()] if ".tmp" in p.name]
    assert left == [live]  # (its writer was killed after the run: the next run removes it)
    w_ref, w_res = _weights(ref), _weights(resumed)
    assert max(float((w_ref[k].float() - w_res[k].float()).abs().max()) for k in w_ref) < 1e-5


def _flatten_stored_configs(run: Path) -> None:
    """Rewrite the config in ``run``'s last.ckpt and config.json in the flat layout of older versions."""
    ck_path = run / "checkpoints" / "last.ckpt"
    ck = torch.load(ck_path, map_location="cpu", weights_only=False)
    flat = ck["hyper_parameters"]["config"]
    for section in ("model", "optim"):
        flat.update(flat.pop(section))
    assert "max_steps" in flat and "optim" not in flat
    torch.save(ck, ck_path)
    (run / "config.json").write_text(json.dumps(flat))


def _old_file(path: Path) -> Path:
    """An empty file at ``path`` last modified an hour ago."""
    path.write_bytes(b"")
    os.utime(path, (time.time() - 3600, time.time() - 3600))
    return path


def test_checkpoint_writes_are_atomic(tmp_path):
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "w": torch.ones(3)}, path)
    with pytest.raises((pickle.PicklingError, AttributeError)):  # which one depends on where the lambda lives
        io.save_checkpoint({"global_step": 2, "bad": lambda: 0}, path)  # fails while writing (cannot pickle)
    assert torch.load(path, weights_only=True)["global_step"] == 1  # the previous file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]  # and no temporary file is left


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_gpu_accelerator_without_cuda_is_a_config_error(room_root, tmp_path):
    with pytest.raises(ConfigError, match="no CUDA device"):
        train(tiny_config(room_root, tmp_path / "g", accelerator="gpu", max_steps=1), resume=None, logger=False)


def test_mixed_precision_steps_run_on_the_cpu(room_root, tuple_file, tmp_path):
    """bf16 autocast on the CPU exercises the reduced-precision code paths that 16-mixed uses on a GPU
    (forward under autocast, losses, validation, export back to float32)."""
    torch.set_num_threads(1)
    cfg = tiny_config(
        room_root,
        tmp_path / "bf16",
        data={"train_tuples": str(tuple_file), "val_root": str(room_root), "max_val_tuples": 2, "val_batch_size": 1},
        max_steps=3,
        precision="bf16-mixed",
        val_interval=2,
        val_batches=1,
    )
    t = train(cfg, resume=None, logger=False, export=True)
    assert t.global_step == 3
    m = t.callback_metrics
    assert 0 < float(m["val/loss"]) < 100 and 0 <= float(m["val_metrics/abs_rel"]) < 10
    model = load_model(tmp_path / "bf16" / "model.safetensors")
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.slow  # the full-size official presets: 1.5-2 GB of training memory each, the suite's peak
@pytest.mark.parametrize("preset", ["hero", "dot_product"])
def test_official_presets_train_and_export(preset, room_root, tuple_file, tmp_path):
    """The official architectures (EfficientNetV2-S prior; metadata MLP or dot-product volume) take
    training steps end to end and export a model of their preset."""
    torch.set_num_threads(1)
    cfg = tiny_config(
        room_root,
        tmp_path / preset,
        data={"train_tuples": str(tuple_file)},
        max_steps=2,
        preset=preset,
        model_overrides={"num_planes": 8},
    )
    t = train(cfg, resume=None, logger=False, export=True)
    assert t.global_step == 2
    m = load_model(tmp_path / preset / "model.safetensors")
    assert m.config.image_encoder == "tf_efficientnetv2_s" and m.config.num_planes == 8
    assert (m.config.volume == "dot_product") == (preset == "dot_product")
