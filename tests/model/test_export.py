"""Export of the depth network (ONNX, torch.export .pt2), the runtime wrappers' ``predict``, and the CUDA checks.

Accuracy on real frames: a synthetic scan rendered by the package at the shipped model's size (256x192), the
shipped (trained) weights, inputs prepared exactly as ``predict`` prepares them. fp32 exports match PyTorch
within 1e-4 in log depth; the fp16 export within the looser bounds of :data:`FP16_LOG_DEPTH` (float16
weights and activations). The CUDA tests (marker ``cuda``) skip without a GPU.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from simplerecon import load_scan
from simplerecon.cli import main
from simplerecon.core import geometry
from simplerecon.core.errors import UserError
from simplerecon.data.synthetic import generate_scan
from simplerecon.model import export, order_sources, prepare_image, runtimes
from simplerecon.pipeline.weights import load_pipeline_model

torch.set_num_threads(2)

LOG_DEPTH_TOL = 1e-4  # fp32 export vs PyTorch, max |Δ log depth|
FP16_LOG_DEPTH = {"max": 5e-3, "mean": 5e-4}  # fp16 export vs PyTorch fp32 (measured 3.4e-4, 5.3e-5)
CUDA_REDUCED = {"fp16": {"max": 0.05, "mean": 0.01}, "bf16": {"max": 0.15, "mean": 0.03}}  # predict(precision=)
REF, SOURCES = 8, [0, 2, 4, 6, 10, 12, 14]  # frame indices of the tuple (frames are 1-3 cm apart)

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch.cuda.is_available() is False)")


def _max_log_diff(a, b) -> float:
    a, b = torch.as_tensor(np.asarray(a)).double(), torch.as_tensor(np.asarray(b)).double()
    return float((a.log() - b.log()).abs().max()) if a.min() > 0 else float((a - b).abs().max())


@pytest.fixture(scope="module")
def shipped():
    return load_pipeline_model(None)


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    return load_scan(generate_scan(tmp_path_factory.mktemp("export_scan"), seed=3, n_frames=16, width=256, height=192))


@pytest.fixture(scope="module")
def frames(scan):
    """(images uint8 [H, W, 3], K 3x3, world_T_cam 4x4) of the reference and its sources."""
    out = []
    for i in [REF, *SOURCES]:
        img, K = scan.frames[i].load_color()
        out.append((img, K, scan.frames[i].world_T_cam))
    return out


@pytest.fixture(scope="module")
def net_inputs(shipped, frames):
    """Graph inputs [1, V, ...] built as predict builds them (source order, resize, intrinsics at H x W)."""
    size = shipped.image_size
    ref, srcs = frames[0], frames[1:]
    order = order_sources(ref[2], np.stack([s[2] for s in srcs]), shipped.config.num_sources)
    views = [ref] + [srcs[i] for i in order]
    images = torch.stack([prepare_image(v[0], size) for v in views])[None]
    K = np.stack([geometry.scale_intrinsics(v[1], v[0].shape[1::-1], size) for v in views])
    K44 = np.tile(np.eye(4), (len(views), 1, 1))
    K44[:, :3, :3] = K
    T = np.stack([v[2] for v in views])
    return images, torch.from_numpy(K44)[None].float(), torch.from_numpy(T)[None].float()


@pytest.fixture(scope="module")
def torch_outputs(shipped, net_inputs):
    images, K, T = net_inputs
    cam_T_world = geometry.invert_pose(T.double()).float()
    with torch.inference_mode():
        return {
            fast: shipped(images, K, T, cam_T_world_bv44=cam_T_world, fast=fast, return_mask=True)
            for fast in (False, True)
        }


@pytest.fixture(scope="module")
def exported(shipped, tmp_path_factory):
    """The shipped model exported once (one traced program -> .pt2 and .onnx)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    d = tmp_path_factory.mktemp("exported")
    program = export.trace_program(shipped)
    return {
        "pt2": export.export_program(shipped, d / "lite.pt2", program=program),
        "onnx": export.export_onnx(shipped, d / "lite.onnx", program=program),
    }


def _check_graph_outputs(outs, torch_outputs):
    depth, log_depth, argmax, mask = outs
    ref = torch_outputs[False]
    assert tuple(depth.shape) == (1, 1, 96, 128) and depth.dtype == np.float32
    np.testing.assert_allclose(np.exp(log_depth), depth, rtol=1e-6)
    for fast in (False, True):  # the straightforward path and the fast path predict uses
        d = np.abs(log_depth - torch_outputs[fast]["log_depth_s0"].numpy()).max()
        assert d <= LOG_DEPTH_TOL, f"max |Δ log depth| {d:.2e} vs PyTorch (fast={fast})"
    assert np.isclose(argmax, ref["argmax_depth"].numpy(), rtol=1e-5).mean() > 0.999  # plane depths: exp in float32
    assert mask.dtype == np.bool_ and (mask == ref["mask"].numpy()).mean() > 0.999


@pytest.mark.slow
def test_onnx_matches_pytorch_on_real_frames(exported, net_inputs, torch_outputs):
    import onnxruntime as ort

    sess = ort.InferenceSession(str(exported["onnx"]), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["images", "K", "world_T_cam"]
    assert [o.name for o in sess.get_outputs()] == ["depth", "log_depth", "argmax_depth", "mask"]
    assert sess.get_inputs()[0].shape == [1, 8, 3, 192, 256]
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta[export.META_PRECISION] == "fp32" and '"name": "lite"' in meta[export.META_CONFIG]
    outs = sess.run(None, dict(zip(export.INPUT_NAMES, (x.numpy() for x in net_inputs))))
    _check_graph_outputs(outs, torch_outputs)


@pytest.mark.slow
def test_pt2_matches_pytorch_on_real_frames(exported, net_inputs, torch_outputs):
    program, meta = export.load_program(exported["pt2"])
    assert meta[export.META_OUTPUTS] == "depth,log_depth,argmax_depth,mask"
    with torch.inference_mode():
        outs = [o.numpy() for o in program.module()(*net_inputs)]
    _check_graph_outputs(outs, torch_outputs)


def _predict(model, frames, n_sources=7, **kw):
    ref, srcs = frames[0], frames[1 : 1 + n_sources]
    kw.setdefault("precision", "fp32")  # the shipped weights may pick bf16 under "auto" on a native-bf16 CPU
    return model.predict(
        ref[0], ref[1], ref[2], [s[0] for s in srcs], np.stack([s[1] for s in srcs]), [s[2] for s in srcs], **kw
    )


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["onnxruntime", "pt2"])
def test_runtime_predict_matches_depth_model_predict(kind, exported, shipped, frames):
    model = (
        runtimes.OnnxDepthModel(exported["onnx"])
        if kind == "onnxruntime"
        else runtimes.ProgramDepthModel(exported["pt2"])
    )
    assert model.config == shipped.config and model.image_size == shipped.image_size
    assert model.device == torch.device("cpu") and model.eval() is model
    for n_sources, flip in ((7, False), (3, True)):  # 3 sources: filled with repeats, as predict does
        got, want = (
            _predict(model, frames, n_sources, flip_average=flip),
            _predict(shipped, frames, n_sources, flip_average=flip),
        )
        assert got.source_order == want.source_order
        assert got.depth.shape == want.depth.shape == (96, 128)
        d = _max_log_diff(got.depth, want.depth)
        assert d <= LOG_DEPTH_TOL, f"{kind}: max |Δ log depth| {d:.2e} vs DepthModel.predict ({n_sources} sources)"
        torch.testing.assert_close(got.K, want.K)
        torch.testing.assert_close(got.K_argmax, want.K_argmax)
        assert (got.mask == want.mask).float().mean() > 0.999
        assert np.isclose(got.argmax_depth, want.argmax_depth, rtol=1e-5).mean() > 0.999


@pytest.mark.slow
def test_openvino_predict_matches_depth_model_predict(exported, shipped, frames):
    pytest.importorskip("openvino")
    model = runtimes.load_runtime_model(exported["onnx"], "openvino")
    got, want = _predict(model, frames), _predict(shipped, frames)
    d = _max_log_diff(got.depth, want.depth)
    assert d <= LOG_DEPTH_TOL, f"OpenVINO: max |Δ log depth| {d:.2e}"


@pytest.mark.slow
def test_fp16_onnx_export_accuracy(shipped, frames, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    path = export.export_onnx(shipped, tmp_path / "lite16.onnx", precision="fp16")
    model = runtimes.OnnxDepthModel(path)
    assert model.precision == "fp16"
    got, want = _predict(model, frames, precision="fp16"), _predict(shipped, frames)
    dl = (got.depth.double().log() - want.depth.double().log()).abs()
    print(f"fp16 ONNX vs PyTorch fp32: max |Δ log depth| {dl.max():.2e}, mean {dl.mean():.2e}")
    assert dl.max() <= FP16_LOG_DEPTH["max"] and dl.mean() <= FP16_LOG_DEPTH["mean"]
    with pytest.raises(UserError, match="exported in fp16, cannot run in bf16"):
        _predict(model, frames, precision="bf16")


@pytest.mark.slow
def test_runtime_errors(exported, tmp_path):
    with pytest.raises(UserError, match="no such exported model file"):
        runtimes.OnnxDepthModel(tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(UserError, match="bad.onnx: onnxruntime cannot load it"):
        runtimes.OnnxDepthModel(bad)
    with pytest.raises(UserError, match="ends in .onnx or .pt2"):
        runtimes.load_runtime_model(tmp_path / "model.bin")
    with pytest.raises(UserError, match="--runtime must be"):
        runtimes.load_runtime_model(exported["onnx"], "tensorrt")
    with pytest.raises(UserError, match="not a torch.export program"):
        export.load_program(bad)


@pytest.mark.slow
def test_with_runtime_exports_once_then_reuses(exported, shipped, monkeypatch, tmp_path):
    assert runtimes.with_runtime(shipped, "torch") is shipped
    monkeypatch.setenv("SIMPLERECON_EXPORT_DIR", str(tmp_path))
    path = runtimes.cached_export_path(shipped)
    assert path.parent == tmp_path and path.suffix == ".onnx"
    calls = []
    monkeypatch.setattr(runtimes, "export_onnx", lambda model, p: (calls.append(p), shutil.copy(exported["onnx"], p)))
    for _ in range(2):
        model = runtimes.with_runtime(shipped, "onnxruntime")
        assert isinstance(model, runtimes.OnnxDepthModel) and model.path == path
    assert calls == [path]
    with pytest.raises(UserError, match="--runtime must be one of"):
        runtimes.with_runtime(shipped, "tflite")


def test_cli_export_rejects_bad_options_before_tracing(tmp_path, capsys):
    assert main(["export", str(tmp_path / "model.tflite")]) == 2
    assert "must end in .onnx" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "m.onnx"), "--views", "5"]) == 2
    assert "takes exactly 8 views" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "m.pt2"), "--size", "100x96"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_cli_export_any_preset_and_views(tmp_path, frames, capsys):
    """`export --weights dot_product --views 3 --size 128x96`: a preset with another number of views."""
    out = tmp_path / "dot.pt2"
    torch.manual_seed(0)
    assert main(["export", str(out), "--weights", "dot_product", "--views", "3", "--size", "128x96"]) == 0
    assert "3 views" in capsys.readouterr().out
    torch.manual_seed(0)
    ref = load_pipeline_model("dot_product")
    ref.set_image_size(128, 96)
    ref.config = ref.config.replace(num_views=3)  # predict fills to 2 sources, as for the graph
    model = runtimes.load_runtime_model(out)
    assert model.config.num_views == 3 and model.image_size == (128, 96) and model.config.volume == "dot_product"
    got, want = _predict(model, frames, 2), _predict(ref, frames, 2)
    assert got.mask is None and want.mask is None
    assert _max_log_diff(got.depth, want.depth) <= LOG_DEPTH_TOL


# ---------------------------------------------------------------------------------------------- CUDA


@cuda
@pytest.mark.cuda
def test_cuda_fast_path_equals_straightforward(shipped, net_inputs):
    """The fast path (chunked volume, batched encoder; no C kernel on CUDA) equals the straightforward path."""
    model = load_pipeline_model(None, "cuda")
    dot = load_pipeline_model("dot_product", "cuda")
    dot.set_image_size(*model.image_size)
    images, K, T = (x.cuda() for x in net_inputs)
    for m in (model, dot):
        with torch.inference_mode():
            slow, fast = (m(images, K, T, fast=f)["log_depth_s0"] for f in (False, True))
        d = float((slow - fast).abs().max())
        print(f"CUDA {m.config.name}: fast vs straightforward max |Δ log depth| {d:.2e}")
        assert d <= 1e-4


@cuda
@pytest.mark.cuda
def test_cuda_matches_cpu(shipped, frames):
    """fp32 predict on CUDA (TF32 convolutions off) equals the CPU's; with torch's default TF32 it is printed."""
    model = load_pipeline_model(None, "cuda")
    want = _predict(shipped, frames)
    tf32 = torch.backends.cudnn.allow_tf32
    try:
        torch.backends.cudnn.allow_tf32 = False
        d = _max_log_diff(_predict(model, frames).depth, want.depth)
    finally:
        torch.backends.cudnn.allow_tf32 = tf32
    d_tf32 = _max_log_diff(_predict(model, frames).depth, want.depth)
    print(f"CUDA vs CPU predict fp32: max |Δ log depth| {d:.2e} (TF32 off), {d_tf32:.2e} (TF32 {tf32})")
    assert d <= 1e-3


@cuda
@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_cuda_reduced_precision_accuracy(frames, precision):
    bound = CUDA_REDUCED[precision]
    model = load_pipeline_model(None, "cuda")
    got, want = _predict(model, frames, precision=precision), _predict(model, frames)
    dl = (got.depth.double().log() - want.depth.double().log()).abs()
    print(f"CUDA {precision} vs fp32: max |Δ log depth| {dl.max():.2e}, mean {dl.mean():.2e}")
    assert dl.max() <= bound["max"] and dl.mean() <= bound["mean"]


@cuda
@pytest.mark.cuda
def test_cuda_tsdf_matches_cpu(scan):
    """GT depth of the scan fused on CUDA (tensor-op update) and on the CPU (C kernel): the same blocks and values."""
    from simplerecon.fusion import TSDFFuser

    fusers = {dev: TSDFFuser(voxel_size=0.02, device=dev) for dev in ("cpu", "cuda")}
    for frame in scan.frames:
        depth, K = frame.load_depth()
        for f in fusers.values():
            f.integrate(depth, K, frame.world_T_cam)
    dumps = {dev: f.volume.dump() for dev, f in fusers.items()}
    keys = {dev: {tuple(c) for c in d.block_coords.tolist()} for dev, d in dumps.items()}
    common = keys["cpu"] & keys["cuda"]
    print(f"TSDF blocks: CPU {len(keys['cpu'])}, CUDA {len(keys['cuda'])}, common {len(common)}")
    assert len(common) >= 0.99 * max(len(keys["cpu"]), len(keys["cuda"]))
    vals = {}
    for dev, d in dumps.items():
        idx = {tuple(c): i for i, c in enumerate(d.block_coords.tolist())}
        sel = [idx[c] for c in sorted(common)]
        vals[dev] = (d.tsdf[sel], d.weight[sel])
    observed = (vals["cpu"][1] > 0) & (vals["cuda"][1] > 0)
    dt = np.abs(vals["cpu"][0] - vals["cuda"][0])[observed]
    print(
        f"TSDF CUDA vs CPU: max |Δ tsdf| {dt.max():.2e}, weights equal {np.mean(vals['cpu'][1] == vals['cuda'][1]):.4f}"
    )
    assert np.mean(vals["cpu"][1] == vals["cuda"][1]) > 0.999 and np.quantile(dt, 0.999) < 1e-3
    meshes = {dev: f.extract_mesh() for dev, f in fusers.items()}
    n = {dev: len(m.vertices) for dev, m in meshes.items()}
    assert abs(n["cpu"] - n["cuda"]) <= 0.01 * n["cpu"]
