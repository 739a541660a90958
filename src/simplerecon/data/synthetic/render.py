"""Rendering of a synthetic room: exact z-depth and a realistic-looking colour image.

Two backends share one interface (``Renderer.render(world_T_cam) -> (radiance, depth)``):

* ``"gl"``: OpenGL 3.3 through moderngl on a headless EGL context (Mesa llvmpipe on a CPU-only
  machine). Lambertian shading (plus optional Blinn-Phong highlights per texture layer) with point lights and cube shadow maps (rendered once per room),
  hemispherical ambient light, emissive lamps/windows, 4× supersampled colour.
* ``"raycast"``: Open3D ``RaycastingScene`` (CPU) for depth plus the same shading in NumPy,
  with shadow rays; used when no OpenGL context can be created. Slower, otherwise equivalent.

GL textures are filtered anisotropically in the fragment shader (at most ``MAX_ANISO`` trilinear
taps), not by the sampler: llvmpipe's sampler anisotropy has no bound on the texels it visits, and
a frame in which a surface is seen almost exactly edge-on took minutes (issue 38).

Depth is the camera-frame z (metres) of the surface seen through each pixel centre
(u + 0.5, v + 0.5), for OpenCV pinhole intrinsics K. Poses are ``world_T_cam``
(camera -> world, OpenCV axes: x right, y down, z forward).

:func:`camera_effects` turns linear radiance into a uint8 photo: auto exposure, vignetting,
tone curve, slight blur, shot/read noise (JPEG compression happens when writing).
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Callable

import numpy as np

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import invert_pose
from simplerecon.data.synthetic.room import Room

__all__ = ["Renderer", "make_renderer", "camera_effects", "available_backends"]

NEAR, FAR = 0.02, 30.0
SHADOW_SIZE = 512
MAX_LIGHTS = 4
MAX_LAYERS = 64  # texture layers with their own specular settings
MAX_ANISO = 4  # most trilinear taps per pixel of the shader's anisotropic texture filter

_VS = """
#version 330
uniform mat4 cam_T_world;
uniform vec4 intr;      // fx, fy, cx, cy in pixels
uniform vec2 size;      // width, height in pixels
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv; in float in_layer; in vec3 in_tint; in float in_emit;
out vec3 v_world; out vec3 v_normal; out vec2 v_uv; out float v_layer; out vec3 v_tint; out float v_emit; out float v_z;
void main() {
    vec4 pc = cam_T_world * vec4(in_pos, 1.0);
    float z = pc.z;
    // OpenCV projection u = fx x/z + cx with the pixel-corner origin; NDC y grows with v so that
    // row 0 of the read-back buffer is the top image row.
    float xc = (2.0 * intr.x / size.x) * pc.x + (2.0 * intr.z / size.x - 1.0) * z;
    float yc = (2.0 * intr.y / size.y) * pc.y + (2.0 * intr.w / size.y - 1.0) * z;
    float zc = (%(FAR)s + %(NEAR)s) / (%(FAR)s - %(NEAR)s) * z - 2.0 * %(FAR)s * %(NEAR)s / (%(FAR)s - %(NEAR)s);
    gl_Position = vec4(xc, yc, zc, z);
    v_world = in_pos; v_normal = in_normal; v_uv = in_uv; v_layer = in_layer; v_tint = in_tint; v_emit = in_emit; v_z = z;
}
""".replace("%(FAR)s", repr(FAR)).replace("%(NEAR)s", repr(NEAR))

_FS_COLOUR = (
    """
#version 330
uniform sampler2DArray tex;
uniform sampler3D vis;        // per-light visibility (shadows), one channel per light
uniform vec3 vis_origin;      // world position of texture coordinate 0 (m)
uniform vec3 vis_extent;      // world size covered by the volume (m)
uniform float vis_offset;     // lookup offset along the normal (m)
uniform vec3 light_pos[%(L)s];
uniform vec3 light_col[%(L)s];
uniform vec3 cam_pos;
uniform float ambient;
uniform float spec_k[%(NL)s];  // Blinn-Phong specular strength per texture layer (0: matte)
uniform float spec_n[%(NL)s];  // Blinn-Phong exponent per texture layer
uniform vec2 tex_size;        // texture layer size in texels
in vec3 v_world; in vec3 v_normal; in vec2 v_uv; in float v_layer; in vec3 v_tint; in float v_emit; in float v_z;
layout(location = 0) out vec4 out_colour;
layout(location = 1) out float out_depth;
// Anisotropic filtering in the shader, with a bounded number of taps: llvmpipe's own (sampler
// anisotropy > 1, Mesa 22.3) visits every texel of the footprint's bounding box with no cap, and
// on a surface seen almost exactly edge-on (the eye millimetres from its plane) that footprint,
// taken from coordinate differences across a 2x2 pixel quad, is enormous: one such triangle kept
// a frame busy for over 120 s (issue 38). Here: up to %(NA)s trilinear taps along the footprint's
// longer axis at the level of detail of its shorter one (the GL specification's rule), and the
// coarsest level for a non-finite footprint.
vec3 filtered_texel(vec2 uv, float layer) {
    vec2 dx = dFdx(uv), dy = dFdy(uv);
    float px = length(dx * tex_size), py = length(dy * tex_size);
    float pmax = max(px, py), pmin = min(px, py);
    if (!(pmax < 1e6)) return textureLod(tex, vec3(uv, layer), 1e3).rgb;
    float n = clamp(ceil(pmax / max(pmin, 1e-6)), 1.0, %(NA)s.0);
    float lod = log2(max(pmax / n, 1e-6));
    vec2 step = (px > py ? dx : dy) / n;
    vec3 c = vec3(0.0);
    for (int k = 0; k < %(NA)s; k++) {
        if (float(k) >= n) break;
        c += textureLod(tex, vec3(uv + (float(k) + 0.5 - 0.5 * n) * step, layer), lod).rgb;
    }
    return c / n;
}
void main() {
    vec3 albedo = pow(filtered_texel(v_uv, v_layer), vec3(2.2)) * v_tint;
    vec3 n = normalize(v_normal);
    if (dot(n, cam_pos - v_world) < 0.0) n = -n;
    vec4 visible = texture(vis, (v_world + n * vis_offset - vis_origin) / vis_extent);
    vec3 light = vec3(ambient * (0.75 + 0.25 * n.z));
    for (int i = 0; i < %(L)s; i++) {
        vec3 l = light_pos[i] - v_world;
        float d2 = dot(l, l);
        light += light_col[i] * (max(dot(n, l) * inversesqrt(d2), 0.0) / (d2 + 0.2) * visible[i]);
    }
    vec3 rgb = albedo * light + albedo * v_emit;
    int li = int(v_layer + 0.5);
    float ks = spec_k[li];
    if (ks > 0.0) {  // energy-normalised Blinn-Phong, relative to the diffuse term's scale
        vec3 vd = normalize(cam_pos - v_world);
        float e = spec_n[li];
        for (int i = 0; i < %(L)s; i++) {
            vec3 l = light_pos[i] - v_world;
            float d2 = dot(l, l);
            vec3 ld = l * inversesqrt(d2);
            float ndl = max(dot(n, ld), 0.0);
            float ndh = max(dot(n, normalize(ld + vd)), 0.0);
            rgb += light_col[i] * (ks * (e + 8.0) / 8.0 * pow(ndh, e) * ndl / (d2 + 0.2) * visible[i]);
        }
    }
    out_colour = vec4(rgb, log(dot(rgb, vec3(0.2126, 0.7152, 0.0722)) + 1e-4));  // alpha: for auto exposure
    out_depth = v_z;
}
""".replace("%(L)s", str(MAX_LIGHTS))
    .replace("%(NL)s", str(MAX_LAYERS))
    .replace("%(NA)s", str(MAX_ANISO))
)

_FS_DIST = """
#version 330
uniform vec3 light_p;
in vec3 v_world; in vec3 v_normal; in vec2 v_uv; in float v_layer; in vec3 v_tint; in float v_emit; in float v_z;
out float out_dist;
void main() { out_dist = v_emit > 0.3 ? 1e4 : length(v_world - light_p); }
"""


_VS_QUAD = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.0, 1.0); }
"""

_FS_POST = """
#version 330
uniform sampler2D rad;
uniform vec3 gain;       // white balance x exposure
uniform float vig;       // vignetting strength
uniform float blur_w;    // weight of each neighbour of the 3-tap blur
uniform float noise;     // relative noise std
uniform uvec2 seed;
out vec4 out_rgb;
uint hash(uint x) { x ^= x >> 16; x *= 0x7feb352du; x ^= x >> 15; x *= 0x846ca68bu; x ^= x >> 16; return x; }
float gauss(uint h) {
    uint a = hash(h), b = hash(h ^ 0x9e3779b9u);
    float u1 = (float(a >> 8) + 0.5) / 16777216.0;
    float u2 = float(b >> 8) / 16777216.0;
    return sqrt(-2.0 * log(u1)) * cos(6.28318530718 * u2);
}
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 sz = textureSize(rad, 0);
    float w[3] = float[3](blur_w, 1.0 - 2.0 * blur_w, blur_w);
    vec3 c = vec3(0.0);
    for (int dy = -1; dy <= 1; dy++) for (int dx = -1; dx <= 1; dx++) {
        ivec2 q = clamp(p + ivec2(dx, dy), ivec2(0), sz - 1);
        c += w[dx + 1] * w[dy + 1] * texelFetch(rad, q, 0).rgb;
    }
    vec2 d = (gl_FragCoord.xy - 0.5 * vec2(sz)) / (0.5 * float(sz.x));
    float r2 = dot(d, d);
    vec3 x = c * gain * (1.0 - vig * r2 + 0.25 * vig * r2 * r2);
    x = x * (1.0 + x / 16.0) / (1.0 + x);
    x = pow(clamp(x, 0.0, 1.0), vec3(1.0 / 2.2));
    uint k = (uint(p.y) * uint(sz.x) + uint(p.x)) * 3u;
    for (int ch = 0; ch < 3; ch++)
        x[ch] += noise * sqrt(x[ch] + 0.02) * gauss(hash(k + uint(ch) + seed.x) ^ seed.y);
    out_rgb = vec4(clamp(x, 0.0, 1.0), 1.0);
}
"""


def _blur_weight(sigma: float) -> float:
    """Neighbour weight of a normalised 3-tap Gaussian of ``sigma`` pixels."""
    if sigma <= 0:
        return 0.0
    w = math.exp(-1.0 / (2.0 * sigma * sigma))
    return w / (1.0 + 2.0 * w)


def _face_rotations() -> list[np.ndarray]:
    """cam_T_world rotations [3, 3] of the 6 cube faces (+x, -x, +y, -y, +z, -z forward)."""
    out = []
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)):
        fwd = np.zeros(3)
        fwd[axis] = sign
        helper = np.array([0.0, 0, 1]) if axis != 2 else np.array([0.0, 1, 0])
        right = np.cross(fwd, helper)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        out.append(np.stack([right, down, fwd]))  # rows: camera axes in world
    return out


def _preload_triton() -> None:
    """Load triton's LLVM before Mesa's.

    Mesa's llvmpipe (the EGL context) and triton (imported lazily by ``torch._dynamo``, e.g. via
    torchvision) each bring an LLVM; loading triton's *after* an EGL context exists segfaults. Loaded
    first, both coexist, so do it whenever a GL context is made in a process that has torch.
    """
    try:
        if importlib.util.find_spec("triton") is not None:
            # lazy: triton is optional, and loading it before the EGL context is the point of this function
            import triton  # noqa: F401
    except Exception:  # triton absent or broken: nothing to protect against
        pass


def _gl_context():
    """A headless EGL OpenGL context (triton's LLVM loaded first, see :func:`_preload_triton`)."""
    import moderngl  # lazy: the optional `render` extra; imported only when a GL context is wanted

    _preload_triton()
    return moderngl.create_standalone_context(backend="egl")


def available_backends() -> list[str]:
    """Backends that work in this process, in order of preference."""
    out = []
    try:
        ctx = _gl_context()
        ctx.release()
        out.append("gl")
    except Exception:
        pass
    try:
        # lazy: open3d is the optional `open3d` extra; this probes whether it is installed
        import open3d  # noqa: F401

        out.append("raycast")
    except Exception:
        pass
    return out


class Renderer:
    """Base class: ``render(world_T_cam [4, 4]) -> (radiance float32 [H, W, 3], depth float32 [H, W] m)``."""

    backend = ""
    #: why this backend renders the scene when it is not the preferred one (set by :func:`make_renderer`)
    note = ""

    def __init__(
        self, room: Room, width: int, height: int, K: np.ndarray, gloss: tuple[np.ndarray, np.ndarray] | None = None
    ):
        self.room, self.width, self.height = room, int(width), int(height)
        self.K = np.asarray(K, np.float64)[:3, :3]
        L = room.library.images.shape[0]
        if L > MAX_LAYERS:
            raise ValueError(f"{L} texture layers, at most {MAX_LAYERS} supported")
        # per texture layer (specular strength, Blinn-Phong exponent); None: every surface matte
        ks, e = gloss if gloss is not None else (np.zeros(L), np.ones(L))
        self.spec_k = np.zeros(MAX_LAYERS, np.float32)
        self.spec_n = np.ones(MAX_LAYERS, np.float32)
        self.spec_k[:L], self.spec_n[:L] = ks, e

    def render(self, world_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(linear radiance float32 [H, W, 3], z-depth float32 [H, W] m, NaN where nothing is hit)
        seen from ``world_T_cam`` [4, 4] (camera -> world)."""
        raise NotImplementedError

    def photo(
        self, world_T_cam: np.ndarray, rng: np.random.Generator, **effects: float | tuple[float, float, float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(uint8 RGB [H, W, 3] with :func:`camera_effects` ``effects``, depth float32 [H, W] m)."""
        rad, depth = self.render(world_T_cam)
        return camera_effects(rad, rng, **effects), depth

    def close(self) -> None:
        """Release the renderer's resources (GL context); it cannot render afterwards."""


class GLRenderer(Renderer):
    """moderngl / EGL renderer (see module docstring)."""

    backend = "gl"

    def __init__(
        self, room: Room, width: int, height: int, K: np.ndarray, gloss: tuple[np.ndarray, np.ndarray] | None = None
    ):
        super().__init__(room, width, height, K, gloss)
        self.ctx = ctx = _gl_context()
        m = room.mesh
        data = np.concatenate([m.pos, m.normal, m.uv, m.layer[:, None], m.tint, m.emit[:, None]], 1).astype("f4")
        self.vbo = ctx.buffer(data.tobytes())
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS_COLOUR)
        self.dist_prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS_DIST)
        names = ["in_pos", "in_normal", "in_uv", "in_layer", "in_tint", "in_emit"]
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f 3f 2f 1f 3f 1f", *names)])
        self.dist_vao = ctx.vertex_array(self.dist_prog, [(self.vbo, "3f 36x 1f", "in_pos", "in_emit")])
        imgs = room.library.images
        L, S = imgs.shape[0], imgs.shape[1]
        self.tex = ctx.texture_array((S, S, L), 3, np.ascontiguousarray(imgs).tobytes())
        self.tex.build_mipmaps()
        self.tex.filter = (ctx.LINEAR_MIPMAP_LINEAR, ctx.LINEAR)
        self.tex.anisotropy = 1.0  # the shader filters anisotropically (see _FS_COLOUR: llvmpipe's can hang)
        self.tex.repeat_x = self.tex.repeat_y = True
        self._shadows()
        W, H = self.width, self.height
        self.col_tex = ctx.texture((W, H), 4, dtype="f4")
        self.col_tex.filter = (ctx.LINEAR_MIPMAP_LINEAR, ctx.NEAREST)
        self.dep_rb = ctx.renderbuffer((W, H), 1, dtype="f4")
        self.zbuf = ctx.depth_renderbuffer((W, H))
        self.fbo = ctx.framebuffer([self.col_tex, self.dep_rb], self.zbuf)
        self.post_prog = ctx.program(vertex_shader=_VS_QUAD, fragment_shader=_FS_POST)
        tri = np.array([[-1.0, -1.0], [3.0, -1.0], [-1.0, 3.0]], "f4")
        self.post_vao = ctx.vertex_array(self.post_prog, [(ctx.buffer(tri.tobytes()), "2f", "in_xy")])
        self.out_rb = ctx.renderbuffer((W, H), 4)
        self.post_fbo = ctx.framebuffer([self.out_rb])
        self.top_level = int(math.floor(math.log2(max(W, H))))

    def _shadows(self) -> None:
        """Cube shadow maps of every light (one GL pass per face), baked into a 3-D visibility
        texture: Lambertian lighting is view independent, so shadows cost one lookup per pixel."""
        ctx, S = self.ctx, SHADOW_SIZE
        lights = self.room.lights[:MAX_LIGHTS]
        nl = max(len(lights), 1)
        atlas = ctx.renderbuffer((6 * S, nl * S), 1, dtype="f4")
        zb = ctx.depth_renderbuffer((6 * S, nl * S))
        fbo = ctx.framebuffer([atlas], zb)
        fbo.use()
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        fbo.clear(1e4, 1e4, 1e4, 1e4, depth=1.0)
        self.dist_prog["intr"].value = (S / 2, S / 2, S / 2, S / 2)
        self.dist_prog["size"].value = (S, S)
        for i, light in enumerate(lights):
            p = np.asarray(light.position, np.float64)
            self.dist_prog["light_p"].value = tuple(p)
            for f, R in enumerate(_face_rotations()):
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = -R @ p
                ctx.viewport = (f * S, i * S, S, S)
                self.dist_prog["cam_T_world"].write(T.T.astype("f4").tobytes())
                self.dist_vao.render()
        maps = np.frombuffer(fbo.read(components=1, dtype="f4"), "f4").reshape(nl * S, 6 * S).copy()
        fbo.release()
        zb.release()
        atlas.release()

        def visible(i: int, P: np.ndarray) -> np.ndarray:
            return _cube_lookup(maps[i * S : (i + 1) * S], np.asarray(lights[i].position, np.float64), P)

        origin, extent, vis = visibility_volume(self.room, visible)
        Z, Y, X = vis.shape[:3]
        self.vis_tex = ctx.texture3d((X, Y, Z), 4, np.ascontiguousarray(vis).tobytes())
        self.vis_tex.filter = (ctx.LINEAR, ctx.LINEAR)
        self.vis_tex.repeat_x = self.vis_tex.repeat_y = self.vis_tex.repeat_z = False
        pos = np.zeros((MAX_LIGHTS, 3), "f4")
        col = np.zeros((MAX_LIGHTS, 3), "f4")
        for i, l in enumerate(lights):
            pos[i] = l.position
            col[i] = np.asarray(l.colour) * l.intensity
        self.prog["light_pos"].write(pos.tobytes())
        self.prog["light_col"].write(col.tobytes())
        self.prog["vis_origin"].value = tuple(float(v) for v in origin)
        self.prog["vis_extent"].value = tuple(float(v) for v in extent)
        self.prog["vis_offset"].value = float(1.0 * extent[0] / X)
        self.prog["ambient"].value = float(self.room.ambient)
        self.prog["spec_k"].write(self.spec_k.tobytes())
        self.prog["spec_n"].write(self.spec_n.tobytes())
        self.prog["tex"].value = 0
        self.prog["vis"].value = 1
        S = self.room.library.images.shape[1]
        self.prog["tex_size"].value = (float(S), float(S))

    def render(self, world_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`Renderer.render`."""
        self._draw(world_T_cam)
        col = np.frombuffer(self.fbo.read(components=4, dtype="f4", attachment=0), "f4").reshape(
            self.height, self.width, 4
        )[..., :3]
        return np.ascontiguousarray(col, dtype=np.float32), self._depth()

    def _draw(self, world_T_cam: np.ndarray) -> None:
        ctx, W, H = self.ctx, self.width, self.height
        world_T_cam = np.asarray(world_T_cam, np.float64)
        self.fbo.use()
        ctx.viewport = (0, 0, W, H)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.prog["cam_T_world"].write(invert_pose(world_T_cam).T.astype("f4").tobytes())
        self.prog["intr"].value = (self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2])
        self.prog["size"].value = (W, H)
        self.prog["cam_pos"].value = tuple(float(v) for v in world_T_cam[:3, 3])
        self.tex.use(0)
        self.vis_tex.use(1)
        self.vao.render()

    def _depth(self) -> np.ndarray:
        dep = (
            np.frombuffer(self.fbo.read(components=1, dtype="f4", attachment=1), "f4")
            .reshape(self.height, self.width)
            .copy()
        )
        dep[dep <= 0] = np.nan  # nothing drawn
        return dep

    def photo(
        self,
        world_T_cam: np.ndarray,
        rng: np.random.Generator,
        exposure_bias: float = 1.0,
        vignetting: float = 0.3,
        blur_sigma_px: float = 0.6,
        noise: float = 0.012,
        white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> tuple[np.ndarray, np.ndarray]:
        """The camera effects of :func:`camera_effects` done on the GPU (auto exposure from the
        mip-mapped log luminance, blur, vignetting, tone curve, hashed Gaussian noise)."""
        self._draw(world_T_cam)
        depth = self._depth()
        self.col_tex.build_mipmaps()
        # mean log luminance from a ~20-texel-wide mip level (the last NPOT levels drop rows)
        small = np.frombuffer(self.col_tex.read(level=max(0, self.top_level - 4)), "f4").reshape(-1, 4)
        key = float(np.exp(small[:, 3].mean()))
        gain = np.asarray(white_balance, np.float64) * (0.22 * exposure_bias / max(key, 1e-6))
        p = self.post_prog
        p["gain"].value = tuple(float(v) for v in gain)
        p["vig"].value = float(vignetting)
        p["blur_w"].value = float(_blur_weight(blur_sigma_px))
        p["noise"].value = float(noise)
        p["seed"].value = tuple(int(v) for v in rng.integers(0, 2**32, 2, dtype=np.uint64))
        p["rad"].value = 0
        self.post_fbo.use()
        self.ctx.viewport = (0, 0, self.width, self.height)
        self.ctx.disable(self.ctx.DEPTH_TEST)
        self.col_tex.use(0)
        self.post_vao.render()
        img = np.frombuffer(self.post_fbo.read(components=3), np.uint8).reshape(self.height, self.width, 3).copy()
        return img, depth

    def close(self) -> None:
        """Release the GL context."""
        self.ctx.release()


_FACE_R = np.stack(_face_rotations()).astype(np.float32)  # [6, 3, 3]


def _cube_lookup(maps: np.ndarray, light_pos: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Visibility in {0, 1} of world points P [N, 3] from a point light, given its 6 cube-face
    distance maps side by side (``maps`` [S, 6 S], GL rows bottom-up, faces as _face_rotations)."""
    S = maps.shape[0]
    d = (P - light_pos).astype(np.float32)
    a = np.abs(d)
    axis = np.argmax(a, 1)
    neg = np.take_along_axis(d, axis[:, None], 1)[:, 0] <= 0
    face = axis * 2 + neg
    pc = np.einsum("nij,nj->ni", _FACE_R[face], d)
    z = np.maximum(pc[:, 2], 1e-6)
    x = np.clip((S / 2 * pc[:, 0] / z + S / 2).astype(np.int64), 0, S - 1)
    y = np.clip((S / 2 * pc[:, 1] / z + S / 2).astype(np.int64), 0, S - 1)
    stored = maps[y, face * S + x]
    dist = np.sqrt((d * d).sum(1))
    return (stored + 0.02 + 0.01 * dist >= dist).astype(np.float32)


def visibility_volume(
    room: Room, visible: Callable[[int, np.ndarray], np.ndarray], voxel: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-light visibility sampled on a voxel grid over the room.

    ``visible(i, P [N, 3] m) -> [N]`` in [0, 1] for light i; ``voxel``: grid spacing in metres
    (default: about 6e5 voxels, at least 5 cm). Returns (origin [3], extent [3], vis
    uint8 [Z, Y, X, 4]) where texture coordinate (0..1)^3 spans origin .. origin + extent.
    """
    W, D, H = room.size
    if voxel is None:
        voxel = max(0.05, (W * D * H / 6e5) ** (1 / 3))
    shape = [max(2, int(math.ceil(s / voxel)) + 2) for s in (W, D, H)]
    origin = np.array([-voxel, -voxel, -voxel])
    extent = np.array(shape) * voxel
    xs, ys, zs = (origin[k] + (np.arange(shape[k]) + 0.5) * voxel for k in range(3))
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    # voxels behind walls / below the floor take the value just inside the room, so surfaces at
    # the room boundary are not darkened by interpolation with the (shadowed) outside
    P = np.clip(P, 0.01, np.array([W, D, H]) - 0.01)
    vis = np.zeros((P.shape[0], 4), np.uint8)
    for i in range(min(len(room.lights), MAX_LIGHTS)):
        vis[:, i] = (np.clip(visible(i, P), 0, 1) * 255 + 0.5).astype(np.uint8)
    return origin, extent, vis.reshape(len(zs), len(ys), len(xs), 4)


class RaycastRenderer(Renderer):
    """Open3D RaycastingScene renderer with NumPy shading (CPU fallback, no OpenGL needed)."""

    backend = "raycast"

    def __init__(
        self, room: Room, width: int, height: int, K: np.ndarray, gloss: tuple[np.ndarray, np.ndarray] | None = None
    ):
        super().__init__(room, width, height, K, gloss)
        import open3d as o3d  # lazy: the optional `open3d` extra, needed only by this backend

        m = room.mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(m.pos, o3d.core.float32), o3d.core.Tensor(m.faces().astype(np.uint32), o3d.core.uint32)
        )
        self.o3d = o3d
        self.images = room.library.images.astype(np.float32) / 255.0
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        Kinv = np.linalg.inv(self.K)
        pix = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1).reshape(-1, 3)
        self.rays_cam = pix @ Kinv.T  # z = 1: t_hit is z-depth

    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        return self.scene.cast_rays(self.o3d.core.Tensor(rays))

    def render(self, world_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`Renderer.render`; shadows by ray casting towards every light."""
        T = np.asarray(world_T_cam, np.float64)
        d = self.rays_cam @ T[:3, :3].T
        o = np.broadcast_to(T[:3, 3], d.shape)
        hit = self._cast(o, d)
        t = hit["t_hit"].numpy().astype(np.float64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        bc = hit["primitive_uvs"].numpy().astype(np.float64)
        ok = np.isfinite(t) & (prim < 2**31)
        depth = np.where(ok, t, np.nan).astype(np.float32).reshape(self.height, self.width)
        m = self.room.mesh
        prim = np.where(ok, prim, 0)
        w = np.stack([1 - bc[:, 0] - bc[:, 1], bc[:, 0], bc[:, 1]], 1)
        idx = prim[:, None] * 3 + np.arange(3)
        bary = lambda a: (a[idx] * w[..., None]).sum(1)  # noqa: E731
        uv = bary(m.uv.astype(np.float64))
        layer = m.layer[idx[:, 0]].astype(np.int64)
        tint = m.tint[idx[:, 0]]
        emit = m.emit[idx[:, 0]]
        n = bary(m.normal.astype(np.float64))
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        n = np.where(((n * d).sum(1) > 0)[:, None], -n, n)
        S = self.images.shape[1]
        x = (uv[:, 0] % 1.0) * S - 0.5
        y = (uv[:, 1] % 1.0) * S - 0.5
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx_, fy_ = (x - x0)[:, None], (y - y0)[:, None]
        img = self.images
        g = lambda yy, xx: img[layer, yy % S, xx % S]  # noqa: E731
        albedo = (
            g(y0, x0) * (1 - fx_) * (1 - fy_)
            + g(y0, x0 + 1) * fx_ * (1 - fy_)
            + g(y0 + 1, x0) * (1 - fx_) * fy_
            + g(y0 + 1, x0 + 1) * fx_ * fy_
        )
        albedo = albedo**2.2 * tint
        p = o + d * np.where(ok, t, 0)[:, None]
        light = np.repeat((self.room.ambient * (0.75 + 0.25 * n[:, 2]))[:, None], 3, 1)
        ks, e = self.spec_k[layer].astype(np.float64), self.spec_n[layer].astype(np.float64)
        vd = -d / np.linalg.norm(d, axis=1, keepdims=True)
        spec = np.zeros_like(light)
        for L in self.room.lights[:MAX_LIGHTS]:
            lp = np.asarray(L.position)
            lv = lp - p
            d2 = (lv**2).sum(1)
            dist = np.sqrt(d2)
            ldir = lv / dist[:, None]
            ndl = np.maximum((n * ldir).sum(1), 0)
            sel = ok & (ndl > 0)
            vis = np.zeros(len(p))
            if sel.any():
                sh = self._cast(p[sel] + n[sel] * 2e-3, ldir[sel])
                th = sh["t_hit"].numpy()
                pid = sh["primitive_ids"].numpy().astype(np.int64)
                blocked = (th < dist[sel] - 0.02) & (m.emit[np.minimum(pid, m.n_triangles - 1) * 3] <= 0.3)
                vis[sel] = 1.0 - blocked
            light += (np.asarray(L.colour) * L.intensity)[None] * (ndl * vis / (d2 + 0.2))[:, None]
            if ks.any():
                h = ldir + vd
                ndh = np.maximum((n * h).sum(1) / (np.linalg.norm(h, axis=1) + 1e-12), 0)
                s_ = ks * (e + 8.0) / 8.0 * ndh**e * ndl * vis / (d2 + 0.2)
                spec += (np.asarray(L.colour) * L.intensity)[None] * s_[:, None]
        col = albedo * light + albedo * emit[:, None] + spec
        col[~ok] = 0
        return col.reshape(self.height, self.width, 3).astype(np.float32), depth


def make_renderer(
    room: Room,
    width: int,
    height: int,
    K: np.ndarray,
    backend: str = "auto",
    gloss: tuple[np.ndarray, np.ndarray] | None = None,
) -> Renderer:
    """A renderer for ``room`` at ``width`` × ``height`` with 3×3 intrinsics ``K`` (pixels).

    ``gloss``: per texture layer (specular strength, Blinn-Phong exponent), e.g. from
    :func:`.textures.gloss_table`; None renders every surface matte (Lambertian).

    ``backend``: "gl", "raycast" or "auto" (GL if an EGL context can be created, else raycast).
    The environment variable SIMPLERECON_SYNTH_BACKEND overrides "auto".
    """
    asked = backend
    if backend == "auto":
        backend = os.environ.get("SIMPLERECON_SYNTH_BACKEND", "auto")
    note = f"requested (SIMPLERECON_SYNTH_BACKEND={backend})" if asked == "auto" else "requested"
    if backend in ("auto", "gl"):
        try:
            return GLRenderer(room, width, height, K, gloss)
        except Exception as e:
            if backend == "gl":
                raise RuntimeError(f"OpenGL (moderngl + EGL) renderer unavailable: {e}") from None
            note = f"OpenGL (moderngl + EGL) unavailable: {e}"
    if backend in ("auto", "raycast"):
        try:
            r = RaycastRenderer(room, width, height, K, gloss)
        except ImportError as e:
            raise RuntimeError(f"no renderer available: install moderngl (EGL) or open3d ({e})") from None
        r.note = note  # the summary of a scan says why its frames were ray cast
        return r
    raise UserError(f"unknown renderer backend {backend!r}; use 'auto', 'gl' or 'raycast'")


_VIGNETTE_CACHE: dict[tuple[int, int, float], np.ndarray] = {}


def _vignette(width: int, height: int, strength: float) -> np.ndarray:
    """Radial fall-off [H, W] float32: 1 at the centre, about 1 - 0.75·strength at the corners."""
    key = (width, height, round(float(strength), 6))
    if key not in _VIGNETTE_CACHE:
        if len(_VIGNETTE_CACHE) > 8:
            _VIGNETTE_CACHE.clear()
        v, u = np.mgrid[0:height, 0:width].astype(np.float32)
        r2 = ((u + 0.5 - width / 2) / (width / 2)) ** 2 + ((v + 0.5 - height / 2) / (width / 2)) ** 2
        _VIGNETTE_CACHE[key] = (1.0 - strength * r2 + 0.25 * strength * r2**2).astype(np.float32)
    return _VIGNETTE_CACHE[key]


def _blur3(x: np.ndarray, sigma: float) -> np.ndarray:
    """Separable 3-tap Gaussian blur of [H, W, C] (edge pixels replicated); sigma in pixels (<~1)."""
    w = float(np.exp(-1.0 / (2.0 * sigma * sigma)))
    w = w / (1.0 + 2.0 * w)
    c = np.float32(1.0 - 2.0 * w)
    w = np.float32(w)
    y = x * c
    y[:, 1:] += w * x[:, :-1]
    y[:, 0] += w * x[:, 0]
    y[:, :-1] += w * x[:, 1:]
    y[:, -1] += w * x[:, -1]
    z = y * c
    z[1:] += w * y[:-1]
    z[0] += w * y[0]
    z[:-1] += w * y[1:]
    z[-1] += w * y[-1]
    return z


def camera_effects(
    radiance: np.ndarray,
    rng: np.random.Generator,
    exposure_bias: float = 1.0,
    vignetting: float = 0.3,
    blur_sigma_px: float = 0.6,
    noise: float = 0.012,
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> np.ndarray:
    """Simulate a phone camera: linear radiance [H, W, 3] -> uint8 RGB [H, W, 3].

    Auto exposure (log-average luminance mapped to mid-grey, times ``exposure_bias``),
    vignetting (relative fall-off at the image corners ≈ 0.75·``vignetting``), white balance, a
    Reinhard tone curve and gamma 2.2, a slight blur of ``blur_sigma_px`` pixels (3-tap
    Gaussian), and signal-dependent noise of relative std ``noise`` (from ``rng``: deterministic
    for a seed). JPEG compression happens when the frame is written.
    """
    H, W, _ = radiance.shape
    lum = radiance[::4, ::4] @ (np.array([0.2126, 0.7152, 0.0722], np.float32) * np.asarray(white_balance, np.float32))
    key = float(np.exp(np.mean(np.log(lum + 1e-4))))
    gain = np.asarray(white_balance, np.float32) * np.float32(0.22 * exposure_bias / max(key, 1e-6))
    x = radiance * _vignette(W, H, vignetting)[..., None]
    x *= gain
    x = x * (1.0 + x / 16.0) / (1.0 + x)  # Reinhard with white point 4
    np.clip(x, 0.0, 1.0, out=x)
    x = np.power(x, np.float32(1.0 / 2.2), dtype=np.float32)
    if blur_sigma_px > 0:
        x = _blur3(x, blur_sigma_px)
    if noise > 0:
        n = rng.standard_normal(x.shape, dtype=np.float32)
        n *= np.sqrt(x + np.float32(0.02)) * np.float32(noise)
        x += n
    np.clip(x, 0.0, 1.0, out=x)
    return (x * 255.0 + 0.5).astype(np.uint8)
