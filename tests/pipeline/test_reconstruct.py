"""reconstruct: outputs, scores, resume, bad inputs, damaged frames, many scans."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from simplerecon.cli import UserError, main
from simplerecon.data.formats import load_scan
from simplerecon.data.tuples import make_tuples
from simplerecon.pipeline.many import expand_scan_args, shard
from simplerecon.pipeline.reconstruct import load_depth_npz, reconstruct_scan


def test_outputs_and_scores_with_exact_depth(tiny_scan_dir, tmp_path, oracle):
    scan = load_scan(tiny_scan_dir)
    plan = make_tuples(scan, "default", num_sources=oracle.config.num_sources)
    res = reconstruct_scan(scan, tmp_path / "out", oracle, mesh_eval_points=20_000, progress=False, points=True)
    out = tmp_path / "out"
    assert res.n_keyframes == len(plan) >= 8 and res.n_predicted == len(plan)
    for t in plan:
        rec = load_depth_npz(out / "depth" / f"{t.ref}.npz")
        assert rec is not None and rec["depth"].shape == (32, 48)
        np.testing.assert_allclose(rec["world_T_cam"], scan[scan.index_of(t.ref)].world_T_cam)
        np.testing.assert_allclose(rec["K"][0, 0], 70.0 * 48 / 96)
        assert set(rec["source_ids"]) <= set(t.sources) and rec["source_ids"]
        mm = np.asarray(Image.open(out / "depth" / f"{t.ref}.png"))
        assert mm.dtype == np.uint16
        ok = np.isfinite(rec["depth"])
        np.testing.assert_array_equal(mm[ok], np.round(rec["depth"][ok].astype(np.float64) * 1000).astype(np.uint16))
        assert (mm[~ok] == 0).all()
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) > 500
    pts = np.asarray(trimesh.load(out / "points.ply", process=False).vertices)
    # Distance of each fused point to the nearest wall / floor / ceiling of the 4 x 3 x 2.5 m room.
    dist = np.min(
        np.abs(
            np.stack([pts[:, 0] - 2, pts[:, 0] + 2, pts[:, 1] - 1.5, pts[:, 1] + 1.5, pts[:, 2], pts[:, 2] - 2.5], 1)
        ),
        axis=1,
    )
    assert len(pts) > 200 and np.percentile(dist, 95) < 0.03
    scores = json.loads((out / "scores.json").read_text())
    d, m = scores["depth"], scores["mesh"]
    assert d["n_frames"] == len(plan)
    # Exact depth, only quantised by nearest upsampling to the 96x72 GT: near-perfect scores.
    assert d["abs_rel"] < 0.03 and d["a25"] > 97.0
    # The cameras see part of the room: accurate (precision) but incomplete against the whole GT.
    assert m["acc"] < 0.03 and m["precision"] > 0.85 and 0.1 < m["recall"] < 0.9 and m["comp"] > m["acc"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["latency"]["fusion"]["n"] == len(plan)
    assert summary["latency"]["depth"]["p95_ms"] >= summary["latency"]["depth"]["p50_ms"] > 0


def test_resume_skips_finished_frames(tiny_scan_dir, tmp_path, oracle):
    scan = load_scan(tiny_scan_dir)
    out = tmp_path / "out"
    first = reconstruct_scan(scan, out, oracle, evaluate=False, progress=False)
    n = first.n_predicted
    npz = sorted((out / "depth").glob("*.npz"))
    assert len(npz) == n
    for p in npz[:2]:  # as if the run had been interrupted before these frames
        p.unlink()
    oracle.calls.clear()
    second = reconstruct_scan(load_scan(tiny_scan_dir), out, oracle, evaluate=False, progress=False)
    assert len(oracle.calls) == 2
    assert (second.n_predicted, second.n_resumed) == (2, n - 2)
    assert len(second.fusion_times) == n  # resumed frames are still fused
    assert abs(second.mesh_faces - first.mesh_faces) <= 0.01 * first.mesh_faces


def test_trunc_voxels_reaches_the_fuser(tiny_scan_dir, tmp_path, oracle):
    """A one-voxel truncation band observes fewer voxels around the surface than the default 3, and the
    single-walled mesh drops faces that touch unobserved voxels: fewer faces from the same exact depth."""
    faces = {}
    for t in (1.0, 3.0):
        res = reconstruct_scan(
            load_scan(tiny_scan_dir), tmp_path / f"t{t}", oracle, evaluate=False, progress=False, trunc_voxels=t
        )
        faces[t] = res.mesh_faces
    assert 0 < faces[1.0] < 0.95 * faces[3.0]
    with pytest.raises(UserError, match="trunc_voxels"):
        reconstruct_scan(
            load_scan(tiny_scan_dir), tmp_path / "bad", oracle, evaluate=False, progress=False, trunc_voxels=-1.0
        )


def test_cli_reconstruct_real_model(tiny_scan_dir, tmp_path, tiny_weights, capsys):
    out = tmp_path / "cli"
    rc = main(
        [
            "reconstruct",
            str(tiny_scan_dir),
            "--out",
            str(out),
            "--weights",
            str(tiny_weights),
            "--mesh-eval-points",
            "5000",
            "--video",
            "--color",
            "--points",
            "--max-depth",
            "4",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "scene_tiny" in text and "keyframes" in text and "mesh:" in text
    npz = list((out / "depth").glob("*.npz"))
    assert len(npz) >= 8 and len(list((out / "depth").glob("*.png"))) == len(npz)
    rec = load_depth_npz(npz[0])
    assert rec["depth"].shape == (32, 48)
    d = rec["depth"][np.isfinite(rec["depth"])]
    assert d.size and d.min() >= 0.25 - 1e-3 and d.max() <= 5.0 + 1e-3  # the model's depth range
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) > 0 and mesh.visual.kind == "vertex"  # coloured
    assert (out / "points.ply").is_file()
    assert (out / "depth.mp4").stat().st_size > 0 or (out / "depth.gif").stat().st_size > 0
    scores = json.loads((out / "scores.json").read_text())
    dm = scores["depth"]
    assert 0 <= dm["a5"] <= dm["a10"] <= dm["a25"] <= dm["a2"] <= dm["a3"] <= 100
    assert np.isfinite(dm["abs_rel"]) and dm["abs_diff"] > 0
    mm = scores["mesh"]
    if mm["fscore"] > 0:
        assert 0 < mm["acc"] <= 1.0 and 0 < mm["comp"] <= 1.0


def test_cli_reconstruct_writes_to_outputs_by_default(tiny_scan_dir, tmp_path, tiny_weights, capsys, monkeypatch):
    """Without --out one scan goes to outputs/reconstruct/<scan> in the working folder (as live: outputs/live/<scan>)."""
    monkeypatch.chdir(tmp_path)
    w = ["--weights", str(tiny_weights)]
    assert main(["reconstruct", str(tiny_scan_dir), *w, "--depth-source", "gt", "--no-eval", "--no-report", "-q"]) == 0
    out = Path("outputs") / "reconstruct" / "scene_tiny"
    assert f"mesh: {out / 'mesh.ply'}" in capsys.readouterr().out.splitlines()
    assert (tmp_path / out / "mesh.ply").stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "outputs").iterdir()) == ["reconstruct"]


def test_cli_flip_average_changes_the_depth_maps_and_resumes_only_its_own(
    tiny_scan_dir, tmp_path, tiny_weights, capsys
):
    """--flip-average reaches the model (same keyframes and sources, other depths); resume reuses only
    depth maps made with the same setting; the settings are recorded in summary.json."""

    def run(out, *extra):
        assert (
            main(
                [
                    "reconstruct",
                    str(tiny_scan_dir),
                    "--out",
                    str(out),
                    "--weights",
                    str(tiny_weights),
                    "--no-eval",
                    *extra,
                ]
            )
            == 0
        )
        return json.loads((out / "summary.json").read_text())

    plain, flip = tmp_path / "plain", tmp_path / "flip"
    run(plain)
    first = run(flip, "--flip-average", "--trunc-voxels", "2.5")
    assert first["flip_average"] is True and first["trunc_voxels"] == 2.5 and first["n_resumed"] == 0
    capsys.readouterr()
    depths = {d.name: {p.name: load_depth_npz(p) for p in sorted((d / "depth").glob("*.npz"))} for d in (plain, flip)}
    a_all, b_all = depths["plain"], depths["flip"]
    assert a_all.keys() == b_all.keys() and len(a_all) >= 8
    for k, a in a_all.items():
        b = b_all[k]
        assert a["source_ids"] == b["source_ids"] and not a["flip_average"] and b["flip_average"]
        assert np.isfinite(b["depth"]).all() and 0.25 - 1e-3 <= b["depth"].min() <= b["depth"].max() <= 5.0 + 1e-3
        assert np.abs(np.log(a["depth"]) - np.log(b["depth"])).max() > 1e-3
    again = run(flip, "--flip-average")
    assert (again["n_predicted"], again["n_resumed"]) == (0, len(b_all))
    switched = run(flip)  # the maps were flip averages: predicted again without the flag
    assert (switched["n_predicted"], switched["n_resumed"]) == (len(b_all), 0)
    for p in sorted((flip / "depth").glob("*.npz")):
        np.testing.assert_allclose(load_depth_npz(p)["depth"], a_all[p.name]["depth"], rtol=1e-5)
    capsys.readouterr()


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "expected an error message"
    return err[-1]


def test_resume_reuses_only_depth_of_the_same_weights(tiny_scan_dir, tmp_path, tiny_weights):
    """A run into a folder that holds depth maps of other weights (or of a version that recorded none)
    warns once and predicts every keyframe again; with the same weights it reuses them all."""
    from simplerecon.model import load_model, save_model
    from simplerecon.model.runtimes import weights_fingerprint
    from simplerecon.pipeline.outputs import save_depth

    a = load_model(tiny_weights)
    b = load_model(tiny_weights)
    assert weights_fingerprint(a) == weights_fingerprint(b)
    with torch.no_grad():
        next(b.parameters()).add_(0.05)
    assert weights_fingerprint(a) != weights_fingerprint(b)
    other = save_model(b, tmp_path / "other.safetensors")
    out = tmp_path / "out"

    def run(weights):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            assert (
                main(
                    ["reconstruct", str(tiny_scan_dir), "--out", str(out), "--weights", str(weights), "--no-eval", "-q"]
                )
                == 0
            )
        s = json.loads((out / "summary.json").read_text())
        stale = [x for x in w if "saved depth maps were made with" in str(x.message)]
        return s["n_predicted"], s["n_resumed"], len(stale)

    first = run(tiny_weights)
    n = first[0]
    assert n >= 8 and first[1:] == (0, 0)
    depth_a = {p.name: load_depth_npz(p)["depth"] for p in (out / "depth").glob("*.npz")}
    assert {load_depth_npz(p)["weights"] for p in (out / "depth").glob("*.npz")} == {weights_fingerprint(a)}
    assert run(tiny_weights) == (0, n, 0)
    assert run(other) == (n, 0, 1)  # one warning for the scan, not one per frame
    changed = [
        p for p in (out / "depth").glob("*.npz") if np.abs(load_depth_npz(p)["depth"] - depth_a[p.name]).max() > 1e-4
    ]
    assert len(changed) == n and {load_depth_npz(p)["weights"] for p in changed} == {weights_fingerprint(b)}
    assert run(other) == (0, n, 0)
    for p in sorted((out / "depth").glob("*.npz"))[:3]:  # as written before the fingerprint existed
        r = load_depth_npz(p)
        save_depth(out / "depth", r["frame_id"], r["depth"], r["K"], r["world_T_cam"], r["source_ids"])
    assert run(other) == (3, n - 3, 1)


def test_bad_inputs_give_one_clear_message(tiny_scan_dir, scan_copy, tmp_path, tiny_weights, capsys):
    w = ["--weights", str(tiny_weights)]
    assert main(["reconstruct", str(tmp_path / "nope"), "--out", str(tmp_path / "o1"), *w]) == 2
    msg = _err(capsys)
    assert "nope" in msg and "not found" in msg and "Traceback" not in msg

    for p in (scan_copy / "sensor_data").glob("*.pose.txt"):
        p.unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["reconstruct", str(scan_copy), "--out", str(tmp_path / "o2"), *w]) == 2
    assert "pose" in _err(capsys).lower()

    other = tmp_path / "other.pt"
    torch.save(torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3), torch.nn.Linear(8, 2)).state_dict(), other)
    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(tmp_path / "o3"), "--weights", str(other)]) == 2
    msg = _err(capsys)
    assert "other.pt" in msg and "cannot load weights" in msg

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(blocker / "out"), *w]) == 2
    msg = _err(capsys)
    assert "output folder cannot be written" in msg and "a_file" in msg

    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(tmp_path / "o5"), "--tuples", "sparse", *w]) == 2
    assert "--tuples sparse" in _err(capsys)


def test_corrupt_image_and_nan_pose_are_skipped(scan_copy, tmp_path, oracle):
    refs = {t.ref for t in make_tuples(load_scan(scan_copy), "default", num_sources=3)}
    assert {"5", "8"} <= refs  # both would be keyframes of the intact scan
    sd = scan_copy / "sensor_data"
    (sd / "frame-000005.color.jpg").write_bytes(b"not a jpeg at all")
    (sd / "frame-000008.pose.txt").write_text("nan nan nan nan\n" * 3 + "0 0 0 1\n")
    with pytest.warns(UserWarning) as rec:
        scan = load_scan(scan_copy)
        res = reconstruct_scan(scan, tmp_path / "out", oracle, mesh_eval_points=5000, progress=False)
    text = " ".join(str(w.message) for w in rec)
    assert "5" in text and "8" in text
    done = {p.stem for p in (tmp_path / "out" / "depth").glob("*.npz")}
    assert "5" not in done and "8" not in done
    assert len(done) >= 6 and res.n_predicted == len(done)
    assert (tmp_path / "out" / "mesh.ply").is_file() and (tmp_path / "out" / "scores.json").is_file()
    assert any(fid == "5" for fid, _ in res.skipped) and any(fid == "8" for fid, _ in res.skipped)


@pytest.fixture(scope="module")
def dataset_root(tiny_scan_dir, tmp_path_factory):
    """A dataset root holding two copies of the tiny scan, scene_a and scene_b."""
    import shutil

    root = tmp_path_factory.mktemp("dataset")
    for name in ("scene_a", "scene_b"):
        dst = root / name
        shutil.copytree(tiny_scan_dir, dst)
        (dst / "scene_tiny.txt").rename(dst / f"{name}.txt")
        (dst / "scene_tiny_vh_clean_2.ply").rename(dst / f"{name}_vh_clean_2.ply")
    return root


def _check_combined(out, table):
    assert "scene_a" in table and "scene_b" in table and "mean" in table
    for name in ("scene_a", "scene_b"):
        assert (out / name / "mesh.ply").is_file() and (out / name / "scores.json").is_file()
    combined = json.loads((out / "scores.json").read_text())
    assert set(combined["depth"]["scenes"]) == {"scene_a", "scene_b"}
    assert combined["depth"]["scene_average"]["n_scenes"] == 2
    a = combined["depth"]["scenes"]["scene_a"]["abs_rel"]
    b = combined["depth"]["scenes"]["scene_b"]["abs_rel"]
    np.testing.assert_allclose(combined["depth"]["scene_average"]["abs_rel"], (a + b) / 2, rtol=1e-9)
    assert set(combined["mesh"]["scenes"]) == {"scene_a", "scene_b"}
    assert (out / "summary.txt").read_text().count("scene_") == 2
    return combined


def test_many_scans_one_folder_each_and_combined_table(dataset_root, tmp_path, tiny_weights, capsys):
    root = dataset_root
    assert [p.name for p in expand_scan_args([str(root)])] == ["scene_a", "scene_b"]
    lst = tmp_path / "list.txt"
    lst.write_text(f"{root}/scene_b\n# comment\n{root}/scene_a\n")
    assert [p.name for p in expand_scan_args([str(lst)])] == ["scene_b", "scene_a"]
    out = tmp_path / "out"
    rc = main(
        [
            "reconstruct",
            str(root),
            "--out",
            str(out),
            "--weights",
            str(tiny_weights),
            "--mesh-eval-points",
            "2000",
            "--tuples",
            "offline",
        ]
    )
    assert rc == 0
    _check_combined(out, capsys.readouterr().out)


def test_many_scans_worker_processes(dataset_root, tmp_path, tiny_weights, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "reconstruct",
            str(dataset_root),
            "--out",
            str(out),
            "--weights",
            str(tiny_weights),
            "--mesh-eval-points",
            "2000",
            "--workers",
            "2",
        ]
    )
    assert rc == 0
    _check_combined(out, capsys.readouterr().out)


@pytest.mark.slow
def test_many_scans_torchrun_two_ranks(dataset_root, tmp_path, tiny_weights):
    import os
    import subprocess
    import sys

    out = tmp_path / "out"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",  # free port
        "-m",
        "simplerecon.cli",
        "reconstruct",
        str(dataset_root),
        "--out",
        str(out),
        "--weights",
        str(tiny_weights),
        "--mesh-eval-points",
        "2000",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-8000:]  # (the ranks' own errors come before torchrun's summary)
    combined = _check_combined(out, p.stdout)
    # Each rank did one scan: both folders exist and each scan was predicted exactly once.
    rows = {r["scan"]: r for r in combined["rows"]}
    assert rows["scene_a"]["predicted"] == rows["scene_b"]["predicted"] > 0


def test_shard_covers_every_item_once():
    items = list(range(11))
    parts = [shard(items, r, 3) for r in range(3)]
    assert sorted(sum(parts, [])) == items and parts[0] == [0, 3, 6, 9]
    with pytest.raises(ValueError):
        shard(items, 3, 3)


def test_weights_official_lightning_checkpoint_equals_project_file(tiny_scan_dir, tiny_weights, tmp_path):
    from simplerecon.pipeline.reconstruct import load_pipeline_model

    a = load_pipeline_model(tiny_weights)
    ckpt = tmp_path / "epoch=1-step=2.ckpt"  # the official Lightning layout: {"state_dict", "hyper_parameters"}
    torch.save({"state_dict": a.state_dict(), "hyper_parameters": {}}, ckpt)
    b = load_pipeline_model(ckpt)
    assert b.config == a.config
    scan = load_scan(tiny_scan_dir)
    (i0, K0), (i1, K1) = scan[3].load_color(a.image_size), scan[1].load_color(a.image_size)
    with torch.inference_mode():
        da = a.predict(np.array(i0), K0, scan[3].world_T_cam, [np.array(i1)], K1[None], scan[1].world_T_cam[None])
        db = b.predict(np.array(i0), K0, scan[3].world_T_cam, [np.array(i1)], K1[None], scan[1].world_T_cam[None])
    torch.testing.assert_close(da.depth, db.depth)


def test_tuple_file(tiny_scan_dir, tmp_path, oracle):
    from simplerecon.data.tuples import FrameTuple, write_tuples

    scan = load_scan(tiny_scan_dir)
    rows = [
        FrameTuple("scene_tiny", "6", ("5", "4", "3")),
        FrameTuple("scene_tiny", "9", ("8", "7", "6")),
        FrameTuple("scene_tiny", "99", ("8", "7", "6")),  # frame not in the scan: skipped
        FrameTuple("scene_other", "2", ("1", "0", "3")),
    ]  # another scan: ignored
    tf = write_tuples(tmp_path / "test_tuples.txt", rows)
    with pytest.warns(UserWarning, match="1 tuples"):
        res = reconstruct_scan(scan, tmp_path / "out", oracle, tuples=tf, evaluate=False, progress=False)
    assert res.n_predicted == 2
    assert sorted(p.stem for p in (tmp_path / "out" / "depth").glob("*.npz")) == ["6", "9"]
    assert load_depth_npz(tmp_path / "out" / "depth" / "9.npz")["source_ids"] == ["8", "7", "6"]


def test_depth_source_gt_fuses_ground_truth_not_the_model(tiny_scan_dir, tmp_path, tiny_weights, capsys):
    out = tmp_path / "gt"
    rc = main(
        [
            "reconstruct",
            str(tiny_scan_dir),
            "--out",
            str(out),
            "--weights",
            str(tiny_weights),
            "--mesh-eval-points",
            "20000",
            "--depth-source",
            "gt",
            "--max-depth",
            "4",
        ]
    )
    assert rc == 0
    assert not list((out / "depth").glob("*.npz"))  # nothing that a later run could resume as a prediction
    scores = json.loads((out / "scores.json").read_text())
    # The random-weight model is not used: GT depth at the output size (48x32) against the 96x72 GT
    # differs only where nearest downsampling picks another pixel at an edge.
    assert scores["depth"]["abs_rel"] < 0.02 and scores["depth"]["a25"] > 98.0
    assert scores["mesh"]["acc"] < 0.03 and scores["mesh"]["precision"] > 0.85
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_predicted"] == summary["n_keyframes"] >= 8 and summary["depth_source"] == "gt"
    scan = load_scan(tiny_scan_dir)
    with pytest.raises(UserError, match="unknown depth source"):
        reconstruct_scan(scan, tmp_path / "bad", None, depth_source="lidar")


def test_depth_source_gt_skips_a_corrupt_depth_file(scan_copy, tmp_path, oracle):
    scan = load_scan(scan_copy)
    plan = make_tuples(scan, "default", num_sources=oracle.config.num_sources)
    bad = plan[1].ref
    (scan_copy / "sensor_data" / f"frame-{int(bad):06d}.depth.png").write_bytes(b"not a png")
    with pytest.warns(UserWarning, match="GT depth unreadable"):
        res = reconstruct_scan(
            load_scan(scan_copy), tmp_path / "out", oracle, depth_source="gt", mesh_eval_points=5000, progress=False
        )
    assert res.n_skipped == 1 and res.n_predicted == len(plan) - 1 and res.skipped[-1][0] == bad
    assert not oracle.calls  # GT depth only: the model is never run
