"""Shared test geometry for the evaluation tests (a module name unique across tests/)."""

import numpy as np
import trimesh


def grid_plane(size_x=0.5, size_y=0.5, spacing=0.0025, z=0.0, x0=0.0, y0=0.0):
    """Axis-aligned plane z = const tessellated on a regular grid (vertices = dense GT points)."""
    nx = int(round(size_x / spacing)) + 1
    ny = int(round(size_y / spacing)) + 1
    xs = x0 + np.linspace(0, size_x, nx)
    ys = y0 + np.linspace(0, size_y, ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    Fc = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(V, Fc, process=False)
