"""Pictures: colourised depth / error / normal maps, headless mesh renders, videos, HTML reports with an
interactive WebGL mesh viewer and SVG plots."""

from simplerecon.viz.colormaps import (
    apply_cmap,
    colour_bar,
    depth_normals_rgb,
    depth_to_rgb,
    error_to_rgb,
    hstack,
    label_image,
    normals_to_rgb,
    ratio_to_rgb,
    vstack,
)
from simplerecon.viz.plots import line_plot_svg
from simplerecon.viz.render import look_at, orbit_cameras, render_mesh, render_mesh_views
from simplerecon.viz.report import HtmlReport, atomic_write_bytes, png_bytes, save_png
from simplerecon.viz.video import has_mp4_writer, write_video
from simplerecon.viz.viewer import DISPLAY_MAX_FACES, DisplayMesh, decimate_for_display, frustum_lines, viewer_html

__all__ = [
    "apply_cmap",
    "colour_bar",
    "depth_normals_rgb",
    "depth_to_rgb",
    "error_to_rgb",
    "ratio_to_rgb",
    "hstack",
    "vstack",
    "label_image",
    "normals_to_rgb",
    "look_at",
    "orbit_cameras",
    "render_mesh",
    "render_mesh_views",
    "HtmlReport",
    "atomic_write_bytes",
    "png_bytes",
    "save_png",
    "has_mp4_writer",
    "write_video",
    "line_plot_svg",
    "DISPLAY_MAX_FACES",
    "DisplayMesh",
    "decimate_for_display",
    "frustum_lines",
    "viewer_html",
]
