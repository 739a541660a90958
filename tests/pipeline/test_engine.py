"""One engine for every mode: live and reconstruct give the same depth, CLI defaults come from the configs,
failed runs leave nothing behind, and ``--help`` stays torch-free."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from simplerecon.cli import build_parser, main
from simplerecon.cli import live as live_cli
from simplerecon.cli import reconstruct as reconstruct_cli
from simplerecon.core.image import resize_color
from simplerecon.data.formats import load_scan
from simplerecon.data.formats.writers import write_scannet, write_sevenscenes
from simplerecon.fusion import FusionConfig, TSDFFuser
from simplerecon.model import load_model
from simplerecon.pipeline.config import LiveConfig, ReconstructConfig
from simplerecon.pipeline.live import LiveReconstructor
from simplerecon.pipeline.outputs import load_depth_npz
from simplerecon.pipeline.reconstruct import Reconstructor


@pytest.fixture(scope="module")
def sevenscenes_scan(tiny_scan_dir, tmp_path_factory):
    """The tiny room written in the 7-Scenes layout (colour resized bicubic, as the official loader)."""
    src = load_scan(tiny_scan_dir)
    cols = [f.load_color()[0] for f in src.frames]
    deps = [f.load_depth()[0] for f in src.frames]
    poses = np.stack([f.world_T_cam for f in src.frames])
    root = tmp_path_factory.mktemp("seven")
    seq = write_sevenscenes(root, "room", "seq-01", cols, poses, deps)
    return load_scan(seq)


class _Recording(LiveReconstructor):
    """A live reconstructor that keeps what every frame gave."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.results = {}

    def add_frame(self, *a, **kw):
        r = super().add_frame(*a, **kw)
        self.results[r.frame_id] = r
        return r


def test_live_and_reconstruct_give_the_same_depth_on_a_bicubic_format(sevenscenes_scan, tiny_weights, tmp_path):
    scan = sevenscenes_scan
    model = load_model(tiny_weights).eval()
    assert scan.frames[0].color_resample == "bicubic"
    img = scan.frames[0].load_color()[0]
    assert img.shape[1::-1] != tuple(model.image_size)  # the network input is a resize of the file
    # the filter matters: the old live path (bilinear) fed the network other pixels
    assert not np.array_equal(
        resize_color(img, model.image_size, "bilinear"), scan.frames[0].load_color(model.image_size)[0]
    )

    offline = Reconstructor(model, ReconstructConfig(evaluate=False, progress=False, keep_predictions=True))
    res = offline.run(scan, tmp_path / "offline")
    live = _Recording(model, LiveConfig(mesh_every=0))
    live_cli._replay(scan, live)
    compared = 0
    for fid, rec in res.predictions.items():
        npz = load_depth_npz(tmp_path / "offline" / "depth" / f"{fid}.npz")
        got = live.results.get(fid)
        if got is None or got.depth is None or list(got.source_ids) != npz["source_ids"]:
            continue
        np.testing.assert_allclose(got.depth, rec["depth"], rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.K, rec["K"], rtol=0, atol=1e-9)
        compared += 1
    assert compared >= 3


def test_cli_defaults_are_the_config_defaults():
    parser = build_parser()
    args = parser.parse_args(["reconstruct", "scan", "--out", "o"])
    assert reconstruct_cli.config_from_args(args) == ReconstructConfig()
    args = parser.parse_args(["live", "scan"])
    assert live_cli.config_from_args(args) == LiveConfig()
    f = TSDFFuser()
    assert (f.voxel_size, f.max_depth, f.trunc_voxels, f.backend) == (0.04, 3.0, 3.0, "torch")
    assert f.config == FusionConfig()
    changed = reconstruct_cli.config_from_args(
        parser.parse_args(["reconstruct", "s", "--out", "o", "--voxel-size", "0.02", "--trunc-voxels", "5"])
    )
    assert changed.fusion == FusionConfig(voxel_size=0.02, trunc_voxels=5.0)


def test_reconstruct_scan_keywords_map_onto_the_config():
    cfg = ReconstructConfig.from_kwargs(voxel_size=0.05, fuser="open3d", tuples="dense", color=True)
    assert cfg.fusion == FusionConfig(voxel_size=0.05, backend="open3d") and cfg.tuples == "dense" and cfg.color
    with pytest.raises(TypeError, match="no_such"):
        ReconstructConfig.from_kwargs(no_such=1)


def test_a_run_that_fails_before_writing_leaves_no_folder(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    src = load_scan(tiny_scan_dir)
    frames = src.frames[:4]
    cols = [f.load_color()[0] for f in frames]
    still = np.stack([frames[0].world_T_cam] * 4)  # a camera that never moves: no keyframe has sources
    scan_dir = write_scannet(tmp_path / "scans", "still", cols, still, frames[0].K)
    out = tmp_path / "runs" / "a" / "b"
    assert main(["reconstruct", str(scan_dir), "--out", str(out), "--weights", str(tiny_weights)]) == 2
    assert "no keyframe with source frames" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_help_does_not_import_torch():
    code = "import sys; from simplerecon.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_runtime_names_agree_and_cuda_with_a_cpu_runtime_is_refused(tiny_scan_dir, tmp_path, capsys):
    from simplerecon.model.runtimes import RUNTIMES as model_runtimes
    from simplerecon.pipeline.config import RUNTIMES

    assert RUNTIMES == model_runtimes
    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(tmp_path / "o"), "--runtime", "onnxruntime",
                 "--device", "cuda"]) == 2  # fmt: skip
    assert "runs on the CPU" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
