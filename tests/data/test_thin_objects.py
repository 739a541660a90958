"""Thin structures in the synthetic generator (``--objects thin``): tubes, the thin furniture, the option."""

from __future__ import annotations

import numpy as np
import pytest

from simplerecon.cli import main
from simplerecon.core.errors import UserError
from simplerecon.data.synthetic import SynthConfig, generate_scan
from simplerecon.data.synthetic.room import FURNITURE, THIN_OBJECTS, MeshBuilder, make_room
from simplerecon.data.synthetic.textures import make_library

LIB = make_library(np.random.default_rng(0), 16)


def test_a_tube_is_a_cylinder_of_its_radius_between_its_end_points():
    b = MeshBuilder(LIB)
    p0, p1, r = np.array([0.3, -0.2, 1.0]), np.array([-0.5, 0.4, 0.2]), 0.004
    b.tube(p0, p1, r, "metal", segments=6)
    pos = b.build().pos.astype(np.float64)
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    t = (pos - p0) @ axis
    radial = np.linalg.norm(pos - p0 - t[:, None] * axis, axis=1)
    np.testing.assert_allclose(radial, r, atol=1e-6)
    assert t.min() == pytest.approx(0.0, abs=1e-6) and t.max() == pytest.approx(np.linalg.norm(p1 - p0), abs=1e-6)
    assert b.build().n_triangles == 12  # 6 sides of 2 triangles, no caps


@pytest.mark.parametrize("kind", THIN_OBJECTS)
def test_thin_furniture_stays_in_its_footprint_and_has_parts_under_a_centimetre(kind):
    fn, lo, hi, _, _ = FURNITURE[kind]
    for seed in range(3):
        rng = np.random.default_rng(seed)
        w, d, h = (float(v) for v in rng.uniform(lo, hi))
        b = MeshBuilder(LIB)
        fn(b, rng, LIB, w, d, h)
        pos = b.build().pos
        tol = 0.025  # tube radii and rounded ends may stand out a little
        assert (np.abs(pos[:, 0]) <= w / 2 + tol).all() and (np.abs(pos[:, 1]) <= d / 2 + tol).all()
        assert pos[:, 2].min() >= -tol and pos[:, 2].max() <= h + tol
        # most triangles belong to parts at most 3 cm across (rods, wires, spokes, slats): their shortest edge
        tri = pos.reshape(-1, 3, 3)
        short = np.min(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
        assert (short <= 0.031).mean() > 0.5, kind


def test_thin_rooms_add_thin_objects_and_keep_the_room_structure():
    for seed in range(4):
        std, thin = make_room(seed, 16), make_room(seed, 16, objects="thin")
        assert std.size == thin.size and std.scene_type == thin.scene_type
        n = std.n_structure
        assert n == thin.n_structure
        np.testing.assert_array_equal(std.mesh.pos[:n], thin.mesh.pos[:n])  # walls, floor, openings
        kinds = [o.kind for o in thin.obstacles]
        assert sum(k in THIN_OBJECTS for k in kinds) >= 2
        assert not any(o.kind in THIN_OBJECTS for o in std.obstacles)


def test_object_set_option_stamp_errors_and_a_rendered_scan(tmp_path, capsys):
    assert "objects" not in SynthConfig(0, 4).stamp()
    assert SynthConfig(0, 4, objects="thin").stamp()["objects"] == "thin"
    with pytest.raises(UserError, match="object set 'wires'"):
        SynthConfig(0, 4, objects="wires").validate()
    with pytest.raises(UserError, match="object set 'wires'"):
        make_room(0, 16, objects="wires")
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path / "x"), "--objects", "wires"])
    assert "invalid choice: 'wires'" in capsys.readouterr().err
    scan = generate_scan(tmp_path / "thin", seed=5, n_frames=2, width=64, height=48, objects="thin")
    std = generate_scan(tmp_path / "std", seed=5, n_frames=2, width=64, height=48)
    assert sorted(p.name for p in scan.rglob("*.jpg")) == sorted(p.name for p in std.rglob("*.jpg"))
