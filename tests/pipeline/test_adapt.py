"""``reconstruct --adapt``: self-supervised adaptation on a scan's own frames lowers its loss, leaves the
loaded model untouched, never reads depth, and is reported, saved and re-loadable."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from simplerecon import load_scan
from simplerecon.cli import main
from simplerecon.data.scan import Frame
from simplerecon.pipeline.reconstruct import plan_tuples
from simplerecon.pipeline.weights import load_pipeline_model
from simplerecon.selfsup.adapt import adapt_to_scan
from simplerecon.selfsup.config import AdaptConfig

CFG = AdaptConfig(steps=12, batch=2, lr=1e-3, warmup=2)


def _adapt(scan_dir, weights, cfg=CFG):
    scan = load_scan(scan_dir)
    model = load_pipeline_model(str(weights))
    plan = plan_tuples(scan, "default", model.config.num_sources)
    return model, *adapt_to_scan(model, scan, plan, cfg, progress=False)


def test_adaptation_lowers_the_self_supervised_loss_and_leaves_the_model_alone(tiny_scan_dir, tiny_weights):
    model, adapted, rep = _adapt(tiny_scan_dir, tiny_weights)
    before = {k: v.clone() for k, v in load_pipeline_model(str(tiny_weights)).state_dict().items()}
    assert rep.steps == 12 and len(rep.history) == 12 and rep.keyframes >= 2
    assert rep.loss_after < 0.97 * rep.loss_before, (rep.loss_before, rep.loss_after)
    for k, v in model.state_dict().items():  # the loaded model is unchanged
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)
    moved = [
        k for k, v in adapted.state_dict().items() if k.startswith("depth_decoder") and not torch.equal(v, before[k])
    ]
    assert moved, "the decoder did not change"
    frozen = [k for k in before if k.startswith(("matching_model", "cost_volume.")) and "num_batches" not in k]
    assert all(torch.equal(adapted.state_dict()[k], before[k]) for k in frozen)
    assert not adapted.training and not any(p.requires_grad for p in adapted.parameters())


def test_adaptation_reads_no_depth(tiny_scan_dir, tiny_weights, tmp_path, monkeypatch):
    _, with_depth, rep_a = _adapt(tiny_scan_dir, tiny_weights)
    copy = tmp_path / tiny_scan_dir.name
    shutil.copytree(tiny_scan_dir, copy)
    removed = [p.unlink() or p for p in copy.rglob("*.depth.png")]
    assert removed

    def no_depth(self, *a, **k):
        raise AssertionError(f"adaptation read the depth of frame {self.frame_id}")

    monkeypatch.setattr(Frame, "load_depth", no_depth)
    _, without, rep_b = _adapt(copy, tiny_weights)
    assert rep_b.history == rep_a.history
    for k, v in with_depth.state_dict().items():
        torch.testing.assert_close(without.state_dict()[k], v, rtol=0, atol=0)


def test_the_anchor_term_keeps_the_adapted_depth_near_the_loaded_models(tiny_scan_dir, tiny_weights):
    model, free, _ = _adapt(tiny_scan_dir, tiny_weights)
    _, held, rep = _adapt(tiny_scan_dir, tiny_weights, CFG.replace(anchor=100.0))
    scan = load_scan(tiny_scan_dir)
    tup = plan_tuples(scan, "default", model.config.num_sources)[-1]
    frames = [scan[scan.index_of(f)] for f in (tup.ref, *tup.sources)]
    views = [(f.load_color()[0], f.load_color()[1], f.world_T_cam) for f in frames]

    def log_depth(m):
        (img, K, T), src = views[0], views[1:]
        with torch.inference_mode():
            d = m.predict(img, K, T, [s[0] for s in src], np.stack([s[1] for s in src]), np.stack([s[2] for s in src]))
        return torch.log(d.depth.float().clamp(min=1e-3))

    base = log_depth(model)
    drift_free = float((log_depth(free) - base).abs().mean())
    drift_held = float((log_depth(held) - base).abs().mean())
    assert rep.steps == CFG.steps and drift_held < 0.5 * drift_free, (drift_held, drift_free)


def test_cli_adapt_reports_saves_and_reloads(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    out, saved = tmp_path / "rec", tmp_path / "adapted.safetensors"
    args = ["reconstruct", str(tiny_scan_dir), "--out", str(out), "--weights", str(tiny_weights), "--quiet"]
    rc = main(args + ["--adapt-steps", "3", "--save-adapted", str(saved), "--mesh-eval-points", "2000"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "adaptation: 3 steps" in printed and str(saved) in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["adaptation"]["steps"] == 3 and len(summary["adaptation"]["history"]) == 3
    assert json.loads((out / "adaptation.json").read_text())["loss_before"] > 0
    assert "Self-supervised adaptation" in (out / "report.html").read_text()
    reloaded = load_pipeline_model(str(saved))
    assert not reloaded.bf16_validated  # the adapted weights carry no bf16 record of their own
    # the saved weights predict the depth the adapted run wrote
    scan = load_scan(tiny_scan_dir)
    ref_id = summary["keyframes"][-1]
    rec = np.load(out / "depth" / f"{ref_id}.npz")
    t = next(t for t in plan_tuples(scan, "default", reloaded.config.num_sources) if t.ref == ref_id)
    f = scan[scan.index_of(ref_id)]
    img, K = f.load_color(reloaded.image_size)
    srcs = [scan[scan.index_of(s)] for s in t.sources]
    loaded = [s.load_color(reloaded.image_size) for s in srcs]
    pred = reloaded.predict(
        img, K, f.world_T_cam, [x[0] for x in loaded], np.stack([x[1] for x in loaded]),
        np.stack([s.world_T_cam for s in srcs]), precision="fp32",
    )  # fmt: skip
    np.testing.assert_allclose(pred.depth.numpy(), rec["depth"], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--save-adapted", "x.safetensors"], "--save-adapted needs --adapt"),
        (["--adapt", "--save-adapted", "x.pt"], "must end in .safetensors"),
        (["--adapt", "--runtime", "onnxruntime"], "use --runtime torch"),
        (["--adapt-steps", "-2"], "--adapt-steps must be >= 0"),
    ],
)
def test_cli_adapt_bad_settings_give_one_clear_message(tiny_scan_dir, tmp_path, tiny_weights, capsys, extra, message):
    out = tmp_path / "rec"
    rc = main(["reconstruct", str(tiny_scan_dir), "--out", str(out), "--weights", str(tiny_weights), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err
    assert not out.exists()
