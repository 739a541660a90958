/* Sparse voxel-block TSDF kernels (CPU), used by simplerecon.fusion.tsdf_torch.TorchTSDFVolume.

   sr_tsdf_update: the per-voxel official update as one vectorised loop with the same float32
   arithmetic as the tensor ops of TorchTSDFVolume._update_blocks (nearest pixel), without their
   ~40 tensor passes. sr_tsdf_touched_blocks: block allocation with the boxes of
   TorchTSDFVolume._touched_blocks. Both give bit-identical volumes to the tensor ops; built once by
   simplerecon.core.native with -ffp-contract=off (no fused multiply-adds: the same rounding as torch). */

#include <math.h>
#include <stdint.h>
#include <string.h>

void sr_tsdf_update(float *restrict tw, float *restrict color, const int64_t *restrict slots,
                    const float *restrict base, const float *restrict off, const float *restrict dpad,
                    const float *restrict colpad, int m, int n, int S, float trunc, float maxd,
                    float conf_range, int b0, int bstep, uint8_t *restrict touched);
int64_t sr_tsdf_touched_blocks(const float *dpad, int S, int H, int W, const double *P, const int64_t *grid,
                               uint8_t *mark, int64_t *coords, int64_t cap, int64_t *out_bounds);

#define CH 256 /* voxels per pass (stack buffers) */
/* clamp as selects (fminf / fmaxf keep IEEE NaN rules, which stops vectorisation) */
#define CLAMP(x, lo, hi) ((x) < (lo) ? (lo) : ((x) > (hi) ? (hi) : (x)))

/* tw [cap, 2, n] (tsdf, weight), color [cap, n, 3] or 0, slots [m], base [m, 3] (K [R|t] of the block
   origins), off [3, n] (K R of the voxel offsets), dpad [S*S] depth map whose border (index 0
   included) holds "no depth", colpad [S*S*3] or 0. Blocks b0, b0 + bstep, ... are updated;
   touched[b] = any voxel of block b updated. Written branch-free so that the compiler vectorises
   both passes (projection; gather of the depth and update). */
void sr_tsdf_update(float *restrict tw, float *restrict color, const int64_t *restrict slots,
                    const float *restrict base, const float *restrict off, const float *restrict dpad,
                    const float *restrict colpad, int m, int n, int S, float trunc, float maxd,
                    float conf_range, int b0, int bstep, uint8_t *restrict touched)
{
    const float hi = (float)(S - 2);
    const float *ox = off, *oy = off + n, *oz = off + 2 * n;
    int32_t pix[CH];
    float zz[CH];
    uint8_t upd_m[CH];
    float wo[CH], wn[CH]; /* this pass's old and new weights (colour) */
    for (int b = b0; b < m; b += bstep) {
        const int64_t s = slots[b];
        float *restrict ts = tw + s * 2 * (int64_t)n, *restrict ws = ts + n;
        float *restrict cs = color ? color + s * 3 * (int64_t)n : 0;
        const float bx = base[3 * b], by = base[3 * b + 1], bz = base[3 * b + 2];
        int any = 0;
        for (int v0 = 0; v0 < n; v0 += CH) {
            const int len = n - v0 < CH ? n - v0 : CH;
            for (int j = 0; j < len; ++j) {
                const float z = bz + oz[v0 + j];
                const float r = 1.0f / z;
                const float u = CLAMP(floorf((bx + ox[v0 + j]) * r), -1.0f, hi);
                const float y = CLAMP(floorf((by + oy[v0 + j]) * r), -1.0f, hi);
                const int ok = (z > 0.0f) & (z < maxd);
                const int32_t p = ((int32_t)y + 1) * S + ((int32_t)u + 1);
                pix[j] = ok ? p : 0; /* outside (0, max_depth): the no-depth corner */
                zz[j] = z;
            }
            int a = 0;
            for (int j = 0; j < len; ++j) {
                const float d = dpad[pix[j]];
                const float sdf = d - zz[j];
                float cf = CLAMP(1.0f - (d - 0.5f) / conf_range, 0.0f, 1.0f);
                cf = cf * cf;
                const float w_old = ws[v0 + j], t_old = ts[v0 + j];
                float w_new = (cf < w_old ? 0.02f : 0.05f) * cf;
                w_new = sdf > -trunc ? w_new : 0.0f;
                const float t_new = CLAMP(sdf / trunc, -1.0f, 1.0f);
                const float w_sum = w_old + w_new;
                const int upd = w_new > 0.0f;
                const float safe = upd ? w_sum : 1.0f;
                const float val = (t_old * w_old + t_new * w_new) / safe;
                ts[v0 + j] = upd ? val : t_old;
                ws[v0 + j] = w_sum > 1.0f ? 1.0f : w_sum;
                upd_m[j] = (uint8_t)upd;
                wo[j] = w_old;
                wn[j] = w_new;
                a |= upd;
            }
            if (a && cs) {
                for (int j = 0; j < len; ++j) {
                    if (!upd_m[j]) continue;
                    const float w_sum = wo[j] + wn[j];
                    const float ka = wo[j] / w_sum, kc = wn[j] / w_sum;
                    float *c = cs + 3 * (int64_t)(v0 + j);
                    const float *cn = colpad + 3 * (int64_t)pix[j];
                    for (int k = 0; k < 3; ++k) c[k] = c[k] * ka + cn[k] * kc;
                }
            }
            any |= a;
        }
        touched[b] = (uint8_t)any;
    }
}

/* ---- block allocation: boxes of block coordinates around each pixel's (or pixel tile's) truncation
   band, the same construction as TorchTSDFVolume._touched_blocks, in double precision.
   P (double[28]): A = R / block_size (row-major 3x3), c = t / block_size (3), Kinv (row-major 3x3),
   kunit (3), slack, trunc, max_depth, st. dpad [S*S]: depth with the image at [1:H+1, 1:W+1]. */

typedef struct { double A[9], c[3], Ki[9], ku[3], slack, trunc, maxd; int st; } sr_alloc_par;

static void sr_par(const double *P, sr_alloc_par *q)
{
    for (int i = 0; i < 9; ++i) { q->A[i] = P[i]; q->Ki[i] = P[12 + i]; }
    for (int i = 0; i < 3; ++i) { q->c[i] = P[9 + i]; q->ku[i] = P[21 + i]; }
    q->slack = P[24]; q->trunc = P[25]; q->maxd = P[26]; q->st = (int)P[27];
}

/* box of the segment ray * z, z in [dc - half, dc + half], widened by kap * dfar + kconst per axis */
static void sr_box(const sr_alloc_par *q, double px, double py, double dc, double half, double dfar, double fp,
                   int64_t lo[3], int64_t hi[3])
{
    const double r0 = q->Ki[0] * px + q->Ki[1] * py + q->Ki[2];
    const double r1 = q->Ki[3] * px + q->Ki[4] * py + q->Ki[5];
    const double r2 = q->Ki[6] * px + q->Ki[7] * py + q->Ki[8];
    for (int i = 0; i < 3; ++i) {
        const double g = q->A[3 * i] * r0 + q->A[3 * i + 1] * r1 + q->A[3 * i + 2] * r2;
        const double ctr = g * dc + q->c[i];
        const double e = fabs(g) * half + q->ku[i] * fp * (dfar + q->trunc) + q->slack;
        lo[i] = (int64_t)floor(ctr - e);
        hi[i] = (int64_t)floor(ctr + e);
    }
}

typedef void (*sr_box_cb)(void *ctx, const int64_t lo[3], const int64_t hi[3]);

/* every box of a frame: one per st x st tile holding valid depth, tiles spanning more than two blocks
   on an axis redone pixel by pixel (st = 1: one box per valid pixel) */
static void sr_boxes(const float *dpad, int S, int H, int W, const sr_alloc_par *q, sr_box_cb cb, void *ctx)
{
    const int st = q->st;
    int64_t lo[3], hi[3];
    for (int y0 = 0; y0 < H; y0 += st) {
        for (int x0 = 0; x0 < W; x0 += st) {
            int redo = st == 1;
            if (st > 1) {
                double dmax = -1e30, dmin = 1e30;
                for (int y = y0; y < y0 + st && y < H; ++y)
                    for (int x = x0; x < x0 + st && x < W; ++x) {
                        const double d = dpad[(int64_t)(y + 1) * S + x + 1];
                        if (d > dmax) dmax = d;
                        if (fabs(d) < dmin) dmin = fabs(d);
                    }
                if (!(dmin < q->maxd)) continue; /* no valid depth in the tile */
                dmax = dmax < 0.0 ? 0.0 : (dmax > q->maxd ? q->maxd : dmax);
                const double half = 0.5 * (dmax - dmin);
                sr_box(q, x0 + 0.5 * st, y0 + 0.5 * st, dmin + half, half + q->trunc, dmax, (double)st, lo, hi);
                for (int i = 0; i < 3; ++i) redo |= hi[i] - lo[i] > 1;
                if (!redo) { cb(ctx, lo, hi); continue; }
            }
            for (int y = y0; y < y0 + st && y < H; ++y)
                for (int x = x0; x < x0 + st && x < W; ++x) {
                    const double d = dpad[(int64_t)(y + 1) * S + x + 1];
                    if (!(fabs(d) < q->maxd)) continue;
                    sr_box(q, x + 0.5, y + 0.5, d, q->trunc, d, 1.0, lo, hi);
                    cb(ctx, lo, hi);
                }
        }
    }
}

typedef struct { uint8_t *mark; int64_t g0[3], g1[3], ny, nz, lo[3], hi[3], n; } sr_mark_ctx;

static void sr_mark_cb(void *p, const int64_t lo_in[3], const int64_t hi_in[3])
{
    sr_mark_ctx *m = (sr_mark_ctx *)p;
    int64_t lo[3], hi[3];
    for (int i = 0; i < 3; ++i) { /* (inside the frustum bound by construction; clamped for memory safety) */
        lo[i] = lo_in[i] < m->g0[i] ? m->g0[i] : lo_in[i];
        hi[i] = hi_in[i] > m->g1[i] ? m->g1[i] : hi_in[i];
        if (lo[i] > hi[i]) return;
        if (lo[i] < m->lo[i]) m->lo[i] = lo[i];
        if (hi[i] > m->hi[i]) m->hi[i] = hi[i];
    }
    m->n++;
    for (int64_t x = lo[0]; x <= hi[0]; ++x)
        for (int64_t y = lo[1]; y <= hi[1]; ++y) {
            uint8_t *row = m->mark + ((x - m->g0[0]) * m->ny + (y - m->g0[1])) * m->nz - m->g0[2];
            for (int64_t z = lo[2]; z <= hi[2]; ++z) row[z] = 1;
        }
}

/* Marks the blocks of every box in mark (nx*ny*nz bytes over the block bounds grid[0..5] = lo x, y, z,
   hi x, y, z, which must contain the frustum; zeroed here) and writes the marked block coordinates in
   ascending (x, y, z) order to coords [cap, 3] and their bounds to out_bounds[6]; returns their
   number (more than cap: only cap written). */
int64_t sr_tsdf_touched_blocks(const float *dpad, int S, int H, int W, const double *P, const int64_t *grid,
                               uint8_t *mark, int64_t *coords, int64_t cap, int64_t *out_bounds)
{
    sr_alloc_par q;
    sr_par(P, &q);
    const int64_t nx = grid[3] - grid[0] + 1, ny = grid[4] - grid[1] + 1, nz = grid[5] - grid[2] + 1;
    memset(mark, 0, (size_t)(nx * ny * nz));
    sr_mark_ctx m = {mark, {grid[0], grid[1], grid[2]}, {grid[3], grid[4], grid[5]}, ny, nz,
                     {INT64_MAX, INT64_MAX, INT64_MAX}, {INT64_MIN, INT64_MIN, INT64_MIN}, 0};
    sr_boxes(dpad, S, H, W, &q, sr_mark_cb, &m);
    if (m.n == 0) return 0;
    int64_t n = 0;
    for (int64_t x = m.lo[0]; x <= m.hi[0]; ++x)
        for (int64_t y = m.lo[1]; y <= m.hi[1]; ++y) {
            const uint8_t *row = mark + ((x - grid[0]) * ny + (y - grid[1])) * nz - grid[2];
            for (int64_t z = m.lo[2]; z <= m.hi[2]; ++z) {
                if (!row[z]) continue;
                if (n < cap) { coords[3 * n] = x; coords[3 * n + 1] = y; coords[3 * n + 2] = z; }
                ++n;
            }
        }
    for (int i = 0; i < 3; ++i) { out_bounds[i] = m.lo[i]; out_bounds[3 + i] = m.hi[i]; }
    return n;
}
