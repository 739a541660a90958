/* Fused dot-product cost volume (CPU), used by simplerecon.model.cost_volume.fused_dot_volume.

   Bilinear warp of channels-last source features, dot product with the reference features, source
   mask and sum over sources in one pass, so the sampled features are never materialised. Built once
   by simplerecon.core.native (plain C, no Python headers) with -DNC=<channels>; without a compiler
   the cost volume runs its PyTorch path. */

#include <math.h>

#ifndef NC
#error "compile with -DNC=<feature channels, a multiple of 16>"
#endif
#if NC % 16 != 0
#error "NC must be a multiple of 16"
#endif

/* NC channels as NV vectors of 16 floats (GCC/clang vector extension: AVX-512 registers where
   available, split into narrower ones otherwise); NC must be a multiple of 16. */
#define NV (NC / 16)
typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));

/* feats [M, H, W, NC] float (channels-last per source), ref [N, NC] float (N = H*W),
   A [N, M, 3] double (P[:3,:3] . ray of pixel n for source k), t [M, 3] double (P[:3,3]),
   planes [D] double. For the planes d = d0, d0 + dstep, ... < D writes cost[d, n] (float [D, N]) =
   sum_k [z_k + eps > 0] <ref[n], bilinear_k(u - 0.5, v - 0.5)> with zero padding (grid_sample,
   align_corners=False); (u, v, z) = d A + t projected as in geometry.project_points, in double. */
void sr_dot_volume(const float *feats, const float *ref, const double *A, const double *t,
                   const double *planes, int M, int H, int W, int D, int d0, int dstep, double eps,
                   float *cost);

void sr_dot_volume(const float *feats, const float *ref, const double *A, const double *t,
                   const double *planes, int M, int H, int W, int D, int d0, int dstep, double eps,
                   float *cost)
{
    const long N = (long)H * W;
    for (int d = d0; d < D; d += dstep) {
        const double dd = planes[d];
        float *out = cost + (long)d * N;
        for (long n = 0; n < N; ++n) {
            const double *a = A + n * 3 * M;
            v16 acc[NV];
            for (int j = 0; j < NV; ++j) acc[j] = (v16){0};
            int any = 0;
            for (int k = 0; k < M; ++k, a += 3) {
                const double cz = dd * a[2] + t[3 * k + 2];
                const double ze = cz + eps;
                if (!(ze > 0.0)) continue; /* source mask: point behind the source camera */
                const double cx = dd * a[0] + t[3 * k], cy = dd * a[1] + t[3 * k + 1];
                double u = cx, v = cy;
                if (fabs(cz) > eps) { const double r = 1.0 / ze; u = cx * r; v = cy * r; }
                const double ix = u - 0.5, iy = v - 0.5;
                if (!(ix > -1.0 && ix < (double)W && iy > -1.0 && iy < (double)H)) continue;
                const double fx = floor(ix), fy = floor(iy);
                const int x0 = (int)fx, y0 = (int)fy;
                const float wx1 = (float)(ix - fx), wy1 = (float)(iy - fy);
                const float wx0 = 1.0f - wx1, wy0 = 1.0f - wy1;
                const float *f = feats + (long)k * N * NC;
                const int xa = x0 >= 0, xb = x0 + 1 < W;
                if (y0 >= 0) {
                    const float *p = f + ((long)y0 * W + x0) * NC;
                    if (xa) for (int j = 0; j < NV; ++j) acc[j] += (wy0 * wx0) * *(const v16u *)(p + 16 * j);
                    if (xb) for (int j = 0; j < NV; ++j) acc[j] += (wy0 * wx1) * *(const v16u *)(p + NC + 16 * j);
                }
                if (y0 + 1 < H) {
                    const float *p = f + ((long)(y0 + 1) * W + x0) * NC;
                    if (xa) for (int j = 0; j < NV; ++j) acc[j] += (wy1 * wx0) * *(const v16u *)(p + 16 * j);
                    if (xb) for (int j = 0; j < NV; ++j) acc[j] += (wy1 * wx1) * *(const v16u *)(p + NC + 16 * j);
                }
                any = 1;
            }
            float s = 0.0f;
            if (any) {
                v16 prod = acc[0] * *(const v16u *)(ref + n * NC);
                for (int j = 1; j < NV; ++j) prod += acc[j] * *(const v16u *)(ref + n * NC + 16 * j);
                for (int c = 0; c < 16; ++c) s += prod[c];
            }
            out[n] = s;
        }
    }
}
