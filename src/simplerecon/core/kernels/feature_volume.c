/* Per-plane inputs of the metadata (MLP) feature volume (CPU), used by
   simplerecon.model.cost_volume.FeatureVolume's fast path.

   For a chunk of planes of one batch element, writes the MLP input buffer `var` [Fv, Dc, N] in the
   fast layout of FeatureVolume._chunk_inputs (each row [Dc, N] contiguous, float32):
     rows k*NC + c          warped source feature c of source k (bilinear, zero padding)
     row  M*NC + k          mask: z_k + eps > 0
     row  M*NC + M + k      z_k + eps
     row  M*NC + 2M + k     mask * <ref, warped_k>
     row  M*NC + 3M + k     cosine of the angle between the reference ray and the source ray
     rows M*NC + 4M + 3k+i  component i of the normalised source ray (point - source centre)
     row  M*NC + 7M         plane depth
   in one pass instead of dozens of elementwise tensor passes. The projection is done in double; the
   sampling is grid_sample's (align_corners=False, zero padding: ix = u - 0.5, iy = v - 0.5).
   Built once by simplerecon.core.native (plain C, no Python headers) with -DNC=<channels>; without
   a compiler the volume runs its PyTorch path. */

#include <math.h>

#ifndef NC
#define NC 16 /* (the loader always passes -DNC=<feature channels>) */
#endif
#if NC % 8 != 0
#error "NC must be a multiple of 8"
#endif

/* NC channels as NV vectors of 8 floats (GCC/clang vector extension). */
#define NV (NC / 8)
#define NB 32 /* pixels per tile: the sampled features of a tile are transposed into the rows */
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));
typedef int v8i __attribute__((vector_size(32)));

/* lanes of the concatenation (a, b) (indices 0-7: a, 8-15: b) */
#if defined(__clang__)
#define SHUF(a, b, ...) __builtin_shufflevector(a, b, __VA_ARGS__)
#else
#define SHUF(a, b, ...) __builtin_shuffle(a, b, (v8i){__VA_ARGS__})
#endif

/* Transpose 8 pixels x 8 channels: src + i * sstride (pixel i, 8 channels) -> dst + c * dstride
   (channel c, 8 pixels). */
static void transpose8(const float *src, long sstride, float *dst, long dstride)
{
    v8 r[8], t[8], s[8];
    for (int i = 0; i < 8; ++i) r[i] = *(const v8u *)(src + i * sstride);
    for (int i = 0; i < 8; i += 2) {
        t[i] = SHUF(r[i], r[i + 1], 0, 8, 1, 9, 4, 12, 5, 13);
        t[i + 1] = SHUF(r[i], r[i + 1], 2, 10, 3, 11, 6, 14, 7, 15);
    }
    for (int i = 0; i < 8; i += 4) {
        s[i] = SHUF(t[i], t[i + 2], 0, 1, 8, 9, 4, 5, 12, 13);
        s[i + 1] = SHUF(t[i], t[i + 2], 2, 3, 10, 11, 6, 7, 14, 15);
        s[i + 2] = SHUF(t[i + 1], t[i + 3], 0, 1, 8, 9, 4, 5, 12, 13);
        s[i + 3] = SHUF(t[i + 1], t[i + 3], 2, 3, 10, 11, 6, 7, 14, 15);
    }
    v8 o[8];
    for (int c = 0; c < 4; ++c) {
        o[c] = SHUF(s[c], s[c + 4], 0, 1, 2, 3, 8, 9, 10, 11);
        o[c + 4] = SHUF(s[c], s[c + 4], 4, 5, 6, 7, 12, 13, 14, 15);
    }
    for (int c = 0; c < 8; ++c) *(v8u *)(dst + c * dstride) = o[c];
}

/* Bilinear sample (grid_sample, zero padding) of the channels-last image f [H, W, NC] at (ix, iy)
   into acc; returns nothing, acc is zero when the sample is entirely outside. */
static void sample(const float *f, int H, int W, double ix, double iy, v8 *acc)
{
    for (int j = 0; j < NV; ++j) acc[j] = (v8){0};
    if (!(ix > -1.0 && ix < (double)W && iy > -1.0 && iy < (double)H)) return;
    const double fx = floor(ix), fy = floor(iy);
    const int x0 = (int)fx, y0 = (int)fy;
    const float wx1 = (float)(ix - fx), wy1 = (float)(iy - fy);
    const float wx0 = 1.0f - wx1, wy0 = 1.0f - wy1;
    const int xa = x0 >= 0, xb = x0 + 1 < W;
    if (y0 >= 0) {
        const float *p = f + ((long)y0 * W + x0) * NC;
        if (xa) for (int j = 0; j < NV; ++j) acc[j] += (wy0 * wx0) * *(const v8u *)(p + 8 * j);
        if (xb) for (int j = 0; j < NV; ++j) acc[j] += (wy0 * wx1) * *(const v8u *)(p + NC + 8 * j);
    }
    if (y0 + 1 < H) {
        const float *p = f + ((long)(y0 + 1) * W + x0) * NC;
        if (xa) for (int j = 0; j < NV; ++j) acc[j] += (wy1 * wx0) * *(const v8u *)(p + 8 * j);
        if (xb) for (int j = 0; j < NV; ++j) acc[j] += (wy1 * wx1) * *(const v8u *)(p + NC + 8 * j);
    }
}

/* One tile: plane depth dd, pixels n0 .. n0 + nb, written at var[row * DN + j] (var points at the
   tile's first column, DN is the row stride). */
static void tile(const float *feats, const float *ref, const double *P,
                 const double *rays, const double *centres, int M, int H, int W, long N, long DN,
                 double dd, long n0, int nb, double eps, float *var)
{
    double ixs[NB], iys[NB], zes[NB], rn[NB];
    float tmp[NB * NC] __attribute__((aligned(32))), dots[NB];
    const double *rx = rays + n0, *ry = rx + N, *rz = ry + N;
    for (int j = 0; j < nb; ++j) rn[j] = sqrt(rx[j] * rx[j] + ry[j] * ry[j] + rz[j] * rz[j]);
    float *o_mask = var + (long)M * NC * DN, *o_z = o_mask + M * DN, *o_dot = o_z + M * DN;
    float *o_ang = o_dot + M * DN, *o_ray = o_ang + M * DN;
    for (int k = 0; k < M; ++k) {
        const double *pk = P + 12 * k;
        for (int j = 0; j < nb; ++j) { /* projection as geometry.project_points, in double */
            const double ax = pk[0] * rx[j] + pk[1] * ry[j] + pk[2] * rz[j];
            const double ay = pk[4] * rx[j] + pk[5] * ry[j] + pk[6] * rz[j];
            const double az = pk[8] * rx[j] + pk[9] * ry[j] + pk[10] * rz[j];
            const double cx = dd * ax + pk[3], cy = dd * ay + pk[7], cz = dd * az + pk[11];
            const double ze = cz + eps;
            const double div = fabs(cz) > eps ? ze : 1.0; /* (branch-free: x / 1 == x) */
            ixs[j] = cx / div - 0.5;
            iys[j] = cy / div - 0.5;
            zes[j] = ze;
        }
        const float *f = feats + (long)k * N * NC;
        for (int j = 0; j < nb; ++j) { /* sampling, dot product with the reference features */
            v8 acc[NV];
            sample(f, H, W, ixs[j], iys[j], acc);
            const float *r = ref + (n0 + j) * NC;
            v8 prod = acc[0] * *(const v8u *)r;
            for (int q = 1; q < NV; ++q) prod += acc[q] * *(const v8u *)(r + 8 * q);
            prod += SHUF(prod, prod, 4, 5, 6, 7, 0, 1, 2, 3);
            prod += SHUF(prod, prod, 2, 3, 0, 1, 6, 7, 4, 5);
            dots[j] = prod[0] + prod[1];
            for (int q = 0; q < NV; ++q) *(v8 *)(tmp + j * NC + 8 * q) = acc[q];
        }
        /* transpose the tile's channels-last samples into the rows */
        float *wk = var + (long)k * NC * DN;
        int j8 = 0;
        for (; j8 + 8 <= nb; j8 += 8)
            for (int q = 0; q < NV; ++q) transpose8(tmp + j8 * NC + 8 * q, NC, wk + 8 * q * DN + j8, DN);
        for (int c = 0; c < NC; ++c)
            for (int j = j8; j < nb; ++j) wk[c * DN + j] = tmp[j * NC + c];
        float *mk = o_mask + k * DN, *zk = o_z + k * DN, *dk = o_dot + k * DN;
        for (int j = 0; j < nb; ++j) { /* source mask, depth, masked dot product */
            const int m = zes[j] > 0.0;
            mk[j] = m ? 1.0f : 0.0f;
            zk[j] = (float)zes[j];
            dk[j] = m ? dots[j] : 0.0f;
        }
        const double ox = centres[3 * k], oy = centres[3 * k + 1], oz = centres[3 * k + 2];
        float *restrict ak = o_ang + k * DN, *restrict sx = o_ray + 3L * k * DN;
        float *restrict sy = sx + DN, *restrict sz = sy + DN;
        for (int j = 0; j < nb; ++j) { /* normalised source ray and its angle to the reference ray */
            const double dx = dd * rx[j] - ox, dy = dd * ry[j] - oy, dz = dd * rz[j] - oz;
            const double nrm = sqrt(dx * dx + dy * dy + dz * dz);
            const double invn = 1.0 / (nrm > 1e-12 ? nrm : 1e-12);
            const double rdotc = (ox * rx[j] + oy * ry[j] + oz * rz[j]) / rn[j];
            sx[j] = (float)(dx * invn);
            sy[j] = (float)(dy * invn);
            sz[j] = (float)(dz * invn);
            ak[j] = (float)((dd * rn[j] - rdotc) * invn);
        }
    }
    float *dep = o_ray + 3L * M * DN;
    for (int j = 0; j < nb; ++j) dep[j] = (float)dd;
}

/* feats [M, H, W, NC] float (channels-last per source), ref [N, NC] float (N = H*W), P [M, 3, 4]
   double (rows 0-2 of K_k . src_k_T_ref), rays [3, N] double (reference invK . pixel centre),
   centres [M, 3] double (source centres in the reference frame), planes [D] double. Writes the
   columns q0 <= q < q1 (q = d * N + n: plane d, pixel n) of every row of an MLP input buffer with
   row stride ld, var pointing at column q0 of row 0 (rows as above, Fv = M*NC + 7M + 1): `var`
   [Fv, Dc, N] of planes s .. s + Dc is q0 = s N, q1 = (s + Dc) N, ld = Dc N. A point on plane d is
   d * ray, projected as d P[:, :3] . ray + P[:, 3]. */
void sr_feature_volume(const float *feats, const float *ref, const double *P, const double *rays,
                       const double *centres, const double *planes, int M, int H, int W, long q0,
                       long q1, long ld, double eps, float *var);

void sr_feature_volume(const float *feats, const float *ref, const double *P, const double *rays,
                       const double *centres, const double *planes, int M, int H, int W, long q0,
                       long q1, long ld, double eps, float *var)
{
    const long N = (long)H * W;
    for (long q = q0; q < q1;) {
        const long d = q / N, n0 = q - d * N;
        long n1 = n0 + NB;
        if (n1 > N) n1 = N;
        if (n1 - n0 > q1 - q) n1 = n0 + (q1 - q);
        tile(feats, ref, P, rays, centres, M, H, W, N, ld, planes[d], n0, (int)(n1 - n0), eps,
             var + (q - q0));
        q += n1 - n0;
    }
}
