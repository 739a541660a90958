"""Convention checks before any network work, and `simplerecon info`."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from PIL import Image

from simplerecon.cli import main
from simplerecon.cli.options import SCAN_FORMATS
from simplerecon.core.errors import SimpleReconWarning
from simplerecon.core.geometry import invert_pose
from simplerecon.data.checks import check_conventions
from simplerecon.data.formats import FORMATS, load_scan
from simplerecon.data.summary import keyframe_baseline

GL = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def scan(synthetic_scan_dir):
    return load_scan(synthetic_scan_dir)


def _with_poses(scan, fn):
    s = dataclasses.replace(scan)
    s.frames = [dataclasses.replace(f, world_T_cam=fn(np.asarray(f.world_T_cam))) for f in scan.frames]
    return s


def test_a_correct_capture_gives_no_finding(scan):
    assert check_conventions(scan) == []


@pytest.mark.parametrize(
    "fn, needle",
    [(invert_pose, "world-to-camera"), (lambda T: T @ GL, "OpenGL camera axes")],
    ids=["inverted", "opengl"],
)
def test_swapped_or_opengl_poses_are_named_with_the_fix(scan, fn, needle):
    found = check_conventions(_with_poses(scan, fn))
    assert len(found) == 1 and needle in found[0] and scan.name in found[0]
    assert ("invert the poses" in found[0]) or ("diag(1, -1, -1, 1)" in found[0])


@pytest.mark.parametrize("factor, needle", [(1e-4, "cannot be in metres"), (1e3, "likely not in metres")])
def test_a_scale_that_cannot_be_metric_is_named(scan, factor, needle):
    def scaled(T):
        T = T.copy()
        T[:3, 3] *= factor
        return T

    found = [m for m in check_conventions(_with_poses(scan, scaled)) if "baseline" in m]
    assert len(found) == 1 and needle in found[0]


def test_exif_orientation_and_portrait_frames_are_named(scan, tmp_path):
    f = scan.frames[0]
    img = Image.open(f.color_path)
    rotated = tmp_path / "rot.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    img.save(rotated, exif=exif)
    portrait = tmp_path / "portrait.png"
    img.transpose(Image.Transpose.ROTATE_90).save(portrait)
    s1 = dataclasses.replace(scan)
    s1.frames = [dataclasses.replace(f, color_path=rotated), *scan.frames[1:]]
    assert any("EXIF orientation 6" in m and str(rotated) in m for m in check_conventions(s1))
    s2 = dataclasses.replace(scan)
    s2.frames = [dataclasses.replace(f, color_path=portrait), *scan.frames[1:]]
    assert any("portrait/landscape" in m and str(portrait) in m for m in check_conventions(s2))


def test_reconstruct_warns_before_network_work(scan, tmp_path):
    from simplerecon.model import build_model
    from simplerecon.pipeline.reconstruct import Reconstructor

    bad = _with_poses(scan, invert_pose)
    model = build_model("lite", image_width=96, image_height=64)

    def stop(*args, **kwargs):  # the first network call ends the run: the warning must already be out
        raise RuntimeError("stop")

    model.predict = stop
    with warnings.catch_warnings(record=True) as w, pytest.raises(RuntimeError, match="stop"):
        warnings.simplefilter("always")
        Reconstructor(model).run(bad, tmp_path / "out")
    assert any(issubclass(x.category, SimpleReconWarning) and "world-to-camera" in str(x.message) for x in w)


def test_info_prints_what_the_capture_holds(synthetic_scan_dir, capsys):
    assert main(["info", str(synthetic_scan_dir)]) == 0
    out = capsys.readouterr().out
    for needle in ("format:", "scannet", "30 usable", "160x120", "fx ", "trajectory length:", "keyframe baseline"):
        assert needle in out, needle
    assert "warnings: none" in out


def test_keyframe_baseline_is_at_least_the_keyframe_distance_rule(scan):
    assert 0.02 < keyframe_baseline(scan) < 1.0


def test_format_flag_choices_are_the_readers():
    assert set(SCAN_FORMATS) == {"auto", *FORMATS}
