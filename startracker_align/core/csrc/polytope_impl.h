/*
 * polytope_impl.h -- the computations of the polytope kernel (_polytope_c.c) as static
 * functions on raw arrays, shared with _exposure_c.c (the one call of the hybrid estimator's
 * usual exposure), so both run exactly the same operations in the same order.
 * _polytope_c.c keeps the Python argument handling and calls these.
 *
 * The kernel (core/polytope.py, FeasiblePolytope): one call does the
 * whole of `intersect` (normalise the half-spaces, prefilter, deepest-first sequential `_clip`
 * with `_dedupe`, then `_prune_with_incidence` and `_euler_ok`); the rare paths (Qhull after a
 * failed Euler check, the facet cap, the grid `_dedupe` of more than 64 new vertices) stay in
 * Python, which this kernel tells by its status. Also the queries `support_range`,
 * `radius_about`, `centroid` and the fast path of `widened`.
 *
 * Bit-identical to the numpy reference on x86-64 (numpy's OpenBLAS, Haswell/SkylakeX kernels):
 * every floating-point result is formed by the same operations in the same order as the
 * reference's numpy/OpenBLAS calls, with fma() where those kernels fuse (measured, see
 * test/test_kernel_polytope.py):
 *   - `x @ y.T` with both sides >= 2 rows (dgemm, K = 3, up to 192 rows of x; polytope.py's
 *     KERNEL_MAX_ROWS):                    fma(x2, y2, fma(x1, y1, x0 y0));
 *   - `x @ y` with y a vector (dgemv):     fma(x2, y2, fma(x0, y0, x1 y1));
 *   - these are used for comparisons with a tolerance or for extremes: formed first without
 *     fma under a rounding bound, exactly only when the bound leaves the outcome open
 *     (ROUNDING_MARGIN);
 *   - np.linalg.solve (dgesv = getf2 + two trsv, 3 x 3, one right-hand side) and
 *     np.linalg.det (getrf, then sign * exp(sum log |u_ii|)): lu3/solve3/det3 below;
 *   - np.linalg.norm of a row (add.reduce of 3 squares): (s0 + s1) + s2;
 *   - mean over rows (axis 0): sequential sum, then / N; einsum("ij,ij->i"): (p0 + p2) + p1.
 * A BLAS with other kernels (another CPU) rounds differently; the reference then differs from
 * itself across machines as much as from this kernel.
 *
 * No global mutable state; memory is malloc'ed once per call (grown geometrically when a clip
 * adds more vertices than foreseen) and freed on every path.
 */
#ifndef STARTRACKER_ALIGN_POLYTOPE_IMPL_H
#define STARTRACKER_ALIGN_POLYTOPE_IMPL_H
#include "kernel_common.h"
#include "kernel_lapack3.h"

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#if defined(__SSE2__)
#include <emmintrin.h>      /* baseline on x86-64: two doubles per instruction, same IEEE ops */
#endif

/* the constants of core/polytope.py (checked against it by the test) */
#define INCIDENCE_RTOL 1e-10
#define POSITION_RTOL 1e-13
#define DETERMINANT_MIN 1e-9
#define DEDUPE_GRID_MIN 64          /* _dedupe: more rows than this with n_fixed == 0 -> grid */

/* status of intersect */
#define ST_UNCHANGED 0      /* no half-space cuts: return self */
#define ST_DONE 1           /* outputs = pruned facets and vertices, Euler's check passed */
#define ST_EULER_FAILED 2   /* outputs = pruned facets and (unchanged) vertices: Qhull next */
#define ST_EMPTY 3          /* a half-space leaves no interior point (EmptySetError) */
#define ST_REFERENCE 4      /* a path this kernel does not take (grid dedupe): use numpy */
#define ST_CAPACITY 5       /* outputs too small: sizes needed in (m_out, n_out) */

/* -- arithmetic in the reference's rounding order ------------------------------------------- */

/* One element of `x @ y.T` (dgemm, K = 3). */
static inline double dot_mm(const double *x, const double *y)
{
    return fma(x[2], y[2], fma(x[1], y[1], x[0] * y[0]));
}

/* One element of `x @ y` for a vector y (dgemv). */
static inline double dot_mv(const double *x, const double *y)
{
    return fma(x[2], y[2], fma(x[0], y[0], x[1] * y[1]));
}

/* Speed without changing a bit: the slacks and depths are first formed without fma (cheap,
 * vectorisable, no libm call), with a bound on their difference from the reference's rounded
 * value; only a comparison that this bound leaves undecided is redone with dot_mm/dot_mv.
 * Both roundings are within 3u S of the exact dot (S = sum |x_k y_k|, u = 2^-53), and the
 * subtraction of the offset adds u |result| to each, so the two differ by less than
 * 6u S + 2u |result|; ROUNDING_MARGIN (S + |result| + tol) is 36 times that (and covers the
 * rounding of tol -+ margin). */
#define ROUNDING_MARGIN 4e-15

static inline double dot_fast(const double *x, const double *y)
{
    return (x[0] * y[0] + x[1] * y[1]) + x[2] * y[2];
}

static inline double abs_dot(const double *x, const double *y)
{
    return (fabs(x[0] * y[0]) + fabs(x[1] * y[1])) + fabs(x[2] * y[2]);
}

/* out[j] = dot_fast(x, (px[j], py[j], pz[j])) for the vertices by coordinate; SSE2 on x86-64
 * (two at a time, the same IEEE products and sums in the same order). */
static inline void fast_dots(const double *x, const double *px, const double *py, const double *pz,
                      Py_ssize_t n, double *out)
{
    const double x0 = x[0], x1 = x[1], x2 = x[2];
    Py_ssize_t j = 0;
#if defined(__SSE2__)
    __m128d vx0 = _mm_set1_pd(x0), vx1 = _mm_set1_pd(x1), vx2 = _mm_set1_pd(x2);
    for (; j + 2 <= n; j += 2) {
        __m128d h = _mm_add_pd(_mm_add_pd(_mm_mul_pd(vx0, _mm_loadu_pd(px + j)),
                                          _mm_mul_pd(vx1, _mm_loadu_pd(py + j))),
                               _mm_mul_pd(vx2, _mm_loadu_pd(pz + j)));
        _mm_storeu_pd(out + j, h);
    }
#endif
    for (; j < n; j++) {
        out[j] = (x0 * px[j] + x1 * py[j]) + x2 * pz[j];
    }
}

/* out[j] = dot_fast(x, vertex j) as fast_dots, and their min, max and whether all are finite
 * (min/max are exact: their order does not matter; two accumulators against latency). */
static void fast_dots_range(const double *x, const double *px, const double *py,
                            const double *pz, Py_ssize_t n, double *out, double *lo,
                            double *hi, int *finite)
{
    const double x0 = x[0], x1 = x[1], x2 = x[2];
    double l = INFINITY, h = -INFINITY;
    int nan = 0;
    Py_ssize_t j = 0;
#if defined(__SSE2__)
    __m128d vx0 = _mm_set1_pd(x0), vx1 = _mm_set1_pd(x1), vx2 = _mm_set1_pd(x2);
    __m128d la = _mm_set1_pd(INFINITY), lb = la, ha = _mm_set1_pd(-INFINITY), hb = ha;
    __m128d un = _mm_setzero_pd();
    for (; j + 4 <= n; j += 4) {
        __m128d fa = _mm_add_pd(_mm_add_pd(_mm_mul_pd(vx0, _mm_loadu_pd(px + j)),
                                           _mm_mul_pd(vx1, _mm_loadu_pd(py + j))),
                                _mm_mul_pd(vx2, _mm_loadu_pd(pz + j)));
        __m128d fb = _mm_add_pd(_mm_add_pd(_mm_mul_pd(vx0, _mm_loadu_pd(px + j + 2)),
                                           _mm_mul_pd(vx1, _mm_loadu_pd(py + j + 2))),
                                _mm_mul_pd(vx2, _mm_loadu_pd(pz + j + 2)));
        _mm_storeu_pd(out + j, fa);
        _mm_storeu_pd(out + j + 2, fb);
        la = _mm_min_pd(fa, la);
        lb = _mm_min_pd(fb, lb);
        ha = _mm_max_pd(fa, ha);
        hb = _mm_max_pd(fb, hb);
        un = _mm_or_pd(un, _mm_or_pd(_mm_cmpunord_pd(fa, fa), _mm_cmpunord_pd(fb, fb)));
    }
    double t[8];
    _mm_storeu_pd(t, _mm_min_pd(la, lb));
    _mm_storeu_pd(t + 2, _mm_max_pd(ha, hb));
    l = t[1] < t[0] ? t[1] : t[0];
    h = t[3] > t[2] ? t[3] : t[2];
    nan = _mm_movemask_pd(un) != 0;
#endif
    for (; j < n; j++) {
        double f = (x0 * px[j] + x1 * py[j]) + x2 * pz[j];
        out[j] = f;
        l = f < l ? f : l;
        h = f > h ? f : h;
        nan |= isnan(f);
    }
    *lo = l;
    *hi = h;
    *finite = !nan && isfinite(l) && isfinite(h);
}

/* (N, 3) rows -> three coordinate arrays of N (malloc'ed; NULL with MemoryError set). */
static double *by_coordinate(const double *v, Py_ssize_t n)
{
    double *t = malloc((size_t)(n > 0 ? n : 1) * 4 * sizeof(double));   /* + n scratch */
    if (!t) {
        PyErr_NoMemory();
        return NULL;
    }
    for (Py_ssize_t j = 0; j < n; j++) {
        for (int q = 0; q < 3; q++) {
            t[q * n + j] = v[3 * j + q];
        }
    }
    return t;
}

/* |fl(x . y) - b| <= tol with the reference's (gemm) rounding, from fast = dot_fast - b;
 * s_bound >= sum |x_k y_k|. */
static inline int on_plane(double fast, const double *x, const double *y, double b, double tol,
                           double s_bound)
{
    double a = fabs(fast);
    double margin = ROUNDING_MARGIN * (s_bound + a + tol);
    if (a < tol - margin) {
        return 1;
    }
    if (a > tol + margin) {
        return 0;
    }
    return fabs(dot_mm(x, y) - b) <= tol;
}

/* Sign class of s = fl(x . n) - beta (gemv rounding) against +-tol: +1 (s > tol), -1
 * (s < -tol), 0, from fast = dot_fast - beta. */
static inline int side_of(double fast, const double *x, const double *n, double beta, double tol)
{
    double margin = ROUNDING_MARGIN * (abs_dot(x, n) + fabs(fast) + tol);
    if (fabs(fabs(fast) - tol) <= margin) {
        double s = dot_mv(x, n) - beta;
        return s > tol ? 1 : (s < -tol ? -1 : 0);
    }
    return fast > tol ? 1 : (fast < -tol ? -1 : 0);
}


/* np.linalg.det from the same LU: sign * exp(sum of log |u_ii|), 0 when singular. */
static double det3(double c[3][3], const int piv[2], int info)
{
    if (info != 0) {
        return 0.0;
    }
    double sign = ((piv[0] != 0) + (piv[1] != 1)) % 2 ? -1.0 : 1.0;
    double logdet = 0.0;
    for (int i = 0; i < 3; i++) {
        double u = c[i][i];
        if (u < 0.0) {
            sign = -sign;
            u = -u;
        }
        logdet += log(u);
    }
    return sign * exp(logdet);
}

/* _tolerance(v) of `n` rows (n >= 1). */
static double tolerance(const double *v, Py_ssize_t n)
{
    double c[3] = {v[0], v[1], v[2]};
    for (Py_ssize_t i = 1; i < n; i++) {
        for (int k = 0; k < 3; k++) {
            c[k] += v[3 * i + k];
        }
    }
    for (int k = 0; k < 3; k++) {
        c[k] = c[k] / (double)n;
    }
    double r2max = -INFINITY;
    double amax = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double d0 = v[3 * i] - c[0], d1 = v[3 * i + 1] - c[1], d2 = v[3 * i + 2] - c[2];
        double r2 = (d0 * d0 + d2 * d2) + d1 * d1;   /* einsum's order */
        if (r2 > r2max || isnan(r2)) {
            r2max = isnan(r2max) ? r2max : r2;
        }
        for (int k = 0; k < 3; k++) {
            double a = fabs(v[3 * i + k]);
            if (a > amax || isnan(a)) {
                amax = isnan(amax) ? amax : a;
            }
        }
    }
    double radius = sqrt(r2max);
    return INCIDENCE_RTOL * radius + POSITION_RTOL * amax;
}

/* -- the working polytope of one intersect call --------------------------------------------- */

typedef struct {
    Py_ssize_t cap_f;       /* facet capacity (m + n): also the row stride of `slack` */
    Py_ssize_t cap_v;       /* vertex capacity (grown by ws_reserve) */
    Py_ssize_t nf, nv;      /* current counts */
    double *a;              /* (cap_f, 3) unit normals */
    double *b;              /* (cap_f,) offsets */
    double *v;              /* (cap_v, 3) vertices */
    double *slack;          /* (cap_v, cap_f) dot_fast(v_i, a_j) - b_j (see on_plane) */
    /* per-vertex scratch */
    double *s;              /* (cap_v,) dot_fast(v_i, n) - beta of the current cut */
    signed char *side;      /* (cap_v,) +1 out, -1 inside, 0 on the plane */
    Py_ssize_t *outside;    /* (cap_v,) the indices of the vertices out */
    uint64_t *bits;         /* (cap_v, words) incidence bitsets */
    long long *src;         /* (cap_v,) row of the input vertex each vertex is, -1 for a new one */
    Py_ssize_t words;
    double a_max;           /* max |a_jk| over the facets (bounds sum |v_k a_k| by |v|_1 a_max) */
    /* new vertices of one clip */
    Py_ssize_t cap_new;
    double *nw;             /* (cap_new, 3) */
    unsigned char *dup;     /* (cap_new,) */
} workspace;

static void ws_free(workspace *w)
{
    free(w->a);
    free(w->b);
    free(w->v);
    free(w->slack);
    free(w->s);
    free(w->side);
    free(w->outside);
    free(w->bits);
    free(w->src);
    free(w->nw);
    free(w->dup);
}

/* Vertex capacity >= need (contents kept). Returns 0 or -1 (MemoryError set). */
static int ws_reserve(workspace *w, Py_ssize_t need)
{
    if (need <= w->cap_v) {
        return 0;
    }
    Py_ssize_t cap = w->cap_v > 0 ? w->cap_v : 16;
    while (cap < need) {
        cap *= 2;
    }
    double *v = realloc(w->v, (size_t)cap * 3 * sizeof(double));
    if (v) {
        w->v = v;
    }
    double *sl = v ? realloc(w->slack, (size_t)cap * (size_t)w->cap_f * sizeof(double)) : NULL;
    if (sl) {
        w->slack = sl;
    }
    double *s = sl ? realloc(w->s, (size_t)cap * sizeof(double)) : NULL;
    if (s) {
        w->s = s;
    }
    signed char *side = s ? realloc(w->side, (size_t)cap) : NULL;
    if (side) {
        w->side = side;
    }
    Py_ssize_t *outside = side ? realloc(w->outside, (size_t)cap * sizeof(Py_ssize_t)) : NULL;
    if (outside) {
        w->outside = outside;
    }
    uint64_t *bits = outside ? realloc(w->bits, (size_t)cap * (size_t)w->words * 8) : NULL;
    if (bits) {
        w->bits = bits;
    }
    long long *src = bits ? realloc(w->src, (size_t)cap * sizeof(long long)) : NULL;
    if (src) {
        w->src = src;
    }
    if (!src) {
        PyErr_NoMemory();
        return -1;
    }
    w->cap_v = cap;
    return 0;
}

static int ws_reserve_new(workspace *w, Py_ssize_t need)
{
    if (need <= w->cap_new) {
        return 0;
    }
    Py_ssize_t cap = w->cap_new > 0 ? w->cap_new : 16;
    while (cap < need) {
        cap *= 2;
    }
    double *nw = realloc(w->nw, (size_t)cap * 3 * sizeof(double));
    if (nw) {
        w->nw = nw;
    }
    unsigned char *dup = nw ? realloc(w->dup, (size_t)cap) : NULL;
    if (!dup) {
        PyErr_NoMemory();
        return -1;
    }
    w->dup = dup;
    w->cap_new = cap;
    return 0;
}

/* Slack of vertex row i against facets [j0, nf). */
static void slack_row(workspace *w, Py_ssize_t i, Py_ssize_t j0)
{
    const double *vi = w->v + 3 * i;
    double *row = w->slack + i * w->cap_f;
    for (Py_ssize_t j = j0; j < w->nf; j++) {
        row[j] = dot_fast(vi, w->a + 3 * j) - w->b[j];
    }
}

/* Incidence bits |slack| <= tol of vertex i, facets [j0, nf) (the others kept). */
static void incidence_row(workspace *w, Py_ssize_t i, Py_ssize_t j0, double tol)
{
    uint64_t *bi = w->bits + i * w->words;
    const double *row = w->slack + i * w->cap_f;
    const double *vi = w->v + 3 * i;
    double s_bound = ((fabs(vi[0]) + fabs(vi[1])) + fabs(vi[2])) * w->a_max * (1.0 + 1e-15);
    /* |slack| > 2 tol is off the plane whenever the margin at 2 tol is below tol / 2 */
    int quick = ROUNDING_MARGIN * (s_bound + 3.0 * tol) < 0.5 * tol;
    for (Py_ssize_t j = j0; j < w->nf; j++) {
        uint64_t mask = (uint64_t)1 << (j & 63);
        if (quick && fabs(row[j]) > 2.0 * tol) {
            bi[j >> 6] &= ~mask;
        } else if (on_plane(row[j], vi, w->a + 3 * j, w->b[j], tol, s_bound)) {
            bi[j >> 6] |= mask;
        } else {
            bi[j >> 6] &= ~mask;
        }
    }
}

/* Incidence bitsets |slack| <= tol of every vertex (facets [0, nf)). */
static void incidence_bits(workspace *w, double tol)
{
    for (Py_ssize_t i = 0; i < w->nv; i++) {
        memset(w->bits + i * w->words, 0, (size_t)w->words * 8);
        incidence_row(w, i, 0, tol);
    }
}

static inline int popcount64(uint64_t x)
{
#if defined(__GNUC__)
    return __builtin_popcountll(x);
#else
    int c = 0;
    while (x) {
        x &= x - 1;
        c++;
    }
    return c;
#endif
}

/* First set bit of x (x != 0). */
static inline int lowbit64(uint64_t x)
{
#if defined(__GNUC__)
    return __builtin_ctzll(x);
#else
    int k = 0;
    while (!(x & 1)) {
        x >>= 1;
        k++;
    }
    return k;
#endif
}

/* _clip by n theta <= beta. Returns 0 (done or no cut), 1 (empty), 2 (reference path), -1
 * (MemoryError). */
static int clip(workspace *w, const double *n, double beta, double tol)
{
    Py_ssize_t nv = w->nv, n_out = 0, n_in = 0;
    for (Py_ssize_t i = 0; i < nv; i++) {
        double s = dot_fast(w->v + 3 * i, n) - beta;
        int side = side_of(s, w->v + 3 * i, n, beta, tol);
        w->s[i] = s;
        w->side[i] = (signed char)side;
        n_out += side == 1;
        n_in += side == -1;
    }
    if (n_out == 0) {
        return 0;
    }
    if (n_in == 0) {
        return 1;
    }
    /* the incidence (tolerance `tol`) is kept up to date by the clips themselves */
    /* the crossing edges: inside i (ascending) x outside o (ascending) sharing >= 2 facets */
    Py_ssize_t k = 0, n_o = 0;
    for (Py_ssize_t i = 0; i < nv; i++) {
        if (w->side[i] == 1) {
            w->outside[n_o++] = i;
        }
    }
    for (Py_ssize_t i = 0; i < nv; i++) {
        if (w->side[i] != -1) {
            continue;
        }
        const uint64_t *bi = w->bits + i * w->words;
        for (Py_ssize_t oi = 0; oi < n_o; oi++) {
            Py_ssize_t o = w->outside[oi];
            const uint64_t *bo = w->bits + o * w->words;
            int shared = 0;
            for (Py_ssize_t q = 0; q < w->words && shared < 2; q++) {
                shared += popcount64(bi[q] & bo[q]);
            }
            if (shared < 2) {
                continue;
            }
            /* f1, f2: the first two shared facets (argmax of the boolean rows) */
            Py_ssize_t f[2];
            int got = 0;
            for (Py_ssize_t q = 0; q < w->words && got < 2; q++) {
                uint64_t x = bi[q] & bo[q];
                while (x && got < 2) {
                    int bit = lowbit64(x);
                    f[got++] = q * 64 + bit;
                    x &= x - 1;
                }
            }
            if (ws_reserve_new(w, k + 1) != 0) {
                return -1;
            }
            double mat[9], rhs[3], c[3][3];
            int piv[2];
            memcpy(mat, w->a + 3 * f[0], 3 * sizeof(double));
            memcpy(mat + 3, w->a + 3 * f[1], 3 * sizeof(double));
            memcpy(mat + 6, n, 3 * sizeof(double));
            rhs[0] = w->b[f[0]];
            rhs[1] = w->b[f[1]];
            rhs[2] = beta;
            int info = lu3(mat, c, piv);
            double det = det3(c, piv, info);
            double *x = w->nw + 3 * k;
            if (fabs(det) > DETERMINANT_MIN) {
                solve3(c, piv, rhs, x);
            } else {                        /* near-parallel planes: on the edge */
                const double *u = w->v + 3 * i, *ww = w->v + 3 * o;
                double su = dot_mv(u, n) - beta, sw = dot_mv(ww, n) - beta;
                double t = su / (su - sw);
                for (int q = 0; q < 3; q++) {
                    x[q] = u[q] + t * (ww[q] - u[q]);
                }
            }
            k++;
        }
    }
    /* _dedupe(vstack([on, new]), tol, len(on)) */
    Py_ssize_t n_on = nv - n_out - n_in;
    Py_ssize_t total = n_on + k;
    Py_ssize_t n_fixed_floor = n_on > 1 ? n_on : 1;
    memset(w->dup, 0, (size_t)(k > 0 ? k : 0));
    if (total > n_fixed_floor) {
        if (total > DEDUPE_GRID_MIN && n_on == 0) {
            return 2;
        }
        for (Py_ssize_t q = 0; q < k; q++) {
            const double *x = w->nw + 3 * q;
            int dup = 0;
            for (Py_ssize_t i = 0; i < nv && !dup; i++) {       /* the vertices on the plane */
                if (w->side[i] != 0) {
                    continue;
                }
                const double *y = w->v + 3 * i;
                double d = fmax(fmax(fabs(y[0] - x[0]), fabs(y[1] - x[1])), fabs(y[2] - x[2]));
                dup = d <= tol;
            }
            for (Py_ssize_t r = 0; r < q && !dup; r++) {          /* earlier new ones */
                const double *y = w->nw + 3 * r;
                double d = fmax(fmax(fabs(y[0] - x[0]), fabs(y[1] - x[1])), fabs(y[2] - x[2]));
                dup = d <= tol;
            }
            w->dup[q] = (unsigned char)dup;
        }
    }
    /* vertices: v[~out] in order, then the fresh ones; the new facet last */
    Py_ssize_t kept = 0;
    for (Py_ssize_t i = 0; i < nv; i++) {
        if (w->side[i] == 1) {
            continue;
        }
        if (kept != i) {
            memcpy(w->v + 3 * kept, w->v + 3 * i, 3 * sizeof(double));
            memcpy(w->slack + kept * w->cap_f, w->slack + i * w->cap_f,
                   (size_t)w->nf * sizeof(double));
            memcpy(w->bits + kept * w->words, w->bits + i * w->words, (size_t)w->words * 8);
            w->src[kept] = w->src[i];
        }
        kept++;
    }
    Py_ssize_t fresh = 0;
    for (Py_ssize_t q = 0; q < k; q++) {
        fresh += !w->dup[q];
    }
    if (ws_reserve(w, kept + fresh) != 0) {
        return -1;
    }
    Py_ssize_t j_new = w->nf;
    memcpy(w->a + 3 * j_new, n, 3 * sizeof(double));
    w->b[j_new] = beta;
    w->nf = j_new + 1;
    for (int q = 0; q < 3; q++) {
        w->a_max = fmax(w->a_max, fabs(n[q]));
    }
    for (Py_ssize_t i = 0; i < kept; i++) {
        slack_row(w, i, j_new);
        incidence_row(w, i, j_new, tol);
    }
    Py_ssize_t r = kept;
    for (Py_ssize_t q = 0; q < k; q++) {
        if (w->dup[q]) {
            continue;
        }
        memcpy(w->v + 3 * r, w->nw + 3 * q, 3 * sizeof(double));
        w->src[r] = -1;
        slack_row(w, r, 0);
        memset(w->bits + r * w->words, 0, (size_t)w->words * 8);
        incidence_row(w, r, 0, tol);
        r++;
    }
    w->nv = r;
    return 0;
}

/* _prune_with_incidence then _euler_ok on the workspace; writes the kept facets to
 * (out_a, out_b). Returns 1 when Euler's check passed, 0 when not, -1 on MemoryError. */
static int prune_and_check(workspace *w, double *out_a, double *out_b, Py_ssize_t *m_out)
{
    Py_ssize_t nv = w->nv, nf = w->nf;
    double tol = tolerance(w->v, nv);
    incidence_bits(w, tol);
    int rc = -1;
    Py_ssize_t *count = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(Py_ssize_t));
    double *key = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(double));
    Py_ssize_t *order = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(Py_ssize_t));
    unsigned char *keep = malloc((size_t)(nf > 0 ? nf : 1));
    Py_ssize_t *colmap = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(Py_ssize_t));
    uint64_t *kb = malloc((size_t)(nv > 0 ? nv : 1) * (size_t)w->words * 8);
    if (!count || !key || !order || !keep || !colmap || !kb) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t j = 0; j < nf; j++) {
        count[j] = 0;
        key[j] = 0.0;
    }
    for (Py_ssize_t i = 0; i < nv; i++) {
        double q = (double)(i + 1);
        for (Py_ssize_t t = 0; t < w->words; t++) {
            uint64_t x = w->bits[i * w->words + t];
            while (x) {
                Py_ssize_t j = t * 64 + lowbit64(x);
                count[j]++;
                key[j] += q * q;            /* exact: integers far below 2^53 */
                x &= x - 1;
            }
        }
    }
    for (Py_ssize_t j = 0; j < nf; j++) {
        keep[j] = count[j] >= 3;
        order[j] = j;
    }
    /* stable argsort of the keys (insertion sort: nf is small) */
    for (Py_ssize_t p = 1; p < nf; p++) {
        Py_ssize_t x = order[p], q = p;
        while (q > 0 && key[order[q - 1]] > key[x]) {
            order[q] = order[q - 1];
            q--;
        }
        order[q] = x;
    }
    for (Py_ssize_t p = 0; p + 1 < nf; p++) {
        Py_ssize_t ja = order[p], jb = order[p + 1];
        if (key[ja] != key[jb]) {
            continue;
        }
        Py_ssize_t j0 = ja < jb ? ja : jb, j1 = ja < jb ? jb : ja;
        int same = 1;
        for (Py_ssize_t i = 0; i < nv && same; i++) {
            const uint64_t *bi = w->bits + i * w->words;
            same = ((bi[j0 >> 6] >> (j0 & 63)) & 1) == ((bi[j1 >> 6] >> (j1 & 63)) & 1);
        }
        if (same) {
            keep[j1] = 0;
        }
    }
    Py_ssize_t m = 0;
    for (Py_ssize_t j = 0; j < nf; j++) {
        if (keep[j]) {
            memcpy(out_a + 3 * m, w->a + 3 * j, 3 * sizeof(double));
            out_b[m] = w->b[j];
            colmap[m] = j;
            order[j] = m;                   /* now: the kept index of facet j */
            m++;
        }
    }
    *m_out = m;
    /* _euler_ok on the kept columns */
    Py_ssize_t kw = (m + 63) / 64;
    kw = kw > 0 ? kw : 1;
    int simple = 1;
    for (Py_ssize_t i = 0; i < nv; i++) {
        uint64_t *dst = kb + i * kw;
        const uint64_t *src = w->bits + i * w->words;
        memset(dst, 0, (size_t)kw * 8);
        int degree = 0;
        for (Py_ssize_t t = 0; t < w->words; t++) {
            uint64_t x = src[t];
            while (x) {
                Py_ssize_t j = t * 64 + lowbit64(x);
                if (keep[j]) {
                    Py_ssize_t jj = order[j];
                    dst[jj >> 6] |= (uint64_t)1 << (jj & 63);
                    degree++;
                }
                x &= x - 1;
            }
        }
        simple &= degree == 3;
    }
    int cols_ok = 1;
    for (Py_ssize_t jj = 0; jj < m; jj++) {
        cols_ok &= count[colmap[jj]] >= 3;
    }
    if (simple) {
        rc = nv == 2 * m - 4 && cols_ok;
    } else {
        Py_ssize_t edges = 0;
        for (Py_ssize_t i = 0; i < nv; i++) {
            for (Py_ssize_t q = i + 1; q < nv; q++) {
                int shared = 0;
                for (Py_ssize_t t = 0; t < kw && shared < 2; t++) {
                    shared += popcount64(kb[i * kw + t] & kb[q * kw + t]);
                }
                edges += shared >= 2;
            }
        }
        rc = nv - edges + m == 2 && cols_ok;
    }
done:
    free(count);
    free(key);
    free(order);
    free(keep);
    free(colmap);
    free(kb);
    return rc;
}


/* FeasiblePolytope.intersect up to its Qhull / cap paths (see the ST_* codes) of the polytope
 * (A0 (m, 3), B0 (m,), V0 (nv0, 3), m, nv0 >= 1) with the half-spaces R (n, 3), BE (n,):
 * the kept facets into out_a (cap_f_out, 3), out_b (cap_f_out,), the vertices into out_v
 * (cap_v_out, 3) and, when out_src is not NULL, each vertex's input row (-1 for a new one) into
 * out_src (cap_v_out,), on ST_DONE and ST_EULER_FAILED; *status, and the counts (m', N') in
 * *m_res, *n_res (on ST_CAPACITY the sizes needed). Returns 0, or -1 with MemoryError set. */
static inline int poly_intersect_core(const double *A0, const double *B0, Py_ssize_t m,
                                      const double *V0, Py_ssize_t nv0, const double *R,
                                      const double *BE, Py_ssize_t n, double *out_a,
                                      Py_ssize_t cap_f_out, double *out_b, double *out_v,
                                      Py_ssize_t cap_v_out, long long *out_src, int *status_res,
                                      Py_ssize_t *m_res, Py_ssize_t *n_res)
{
    workspace w;
    memset(&w, 0, sizeof(w));
    double *an = NULL, *bn = NULL, *depth = NULL, *vsoa = NULL;
    Py_ssize_t *order = NULL;
    int ret = -1;
    int status = ST_UNCHANGED;
    Py_ssize_t m_out = 0, n_out = 0;
    size_t nn = (size_t)(n > 0 ? n : 1);
    an = malloc(nn * 3 * sizeof(double));
    bn = malloc(nn * sizeof(double));
    depth = malloc(nn * sizeof(double));
    order = malloc(nn * sizeof(Py_ssize_t));
    if (!an || !bn || !depth || !order) {
        PyErr_NoMemory();
        goto fail;
    }
    /* a[ok] / norm[ok], beta[ok] / norm[ok] */
    Py_ssize_t n_ok = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *x = R + 3 * i;
        double norm = sqrt((x[0] * x[0] + x[1] * x[1]) + x[2] * x[2]);
        if (norm > 0.0) {
            for (int q = 0; q < 3; q++) {
                an[3 * n_ok + q] = x[q] / norm;
            }
            bn[n_ok] = BE[i] / norm;
            n_ok++;
        }
    }
    /* depth = max_v a v - beta (a @ V.T: dgemm when both sides have >= 2 rows); first without
     * fma, exact only where the bound leaves `depth > tol` undecided (see on_plane) */
    int mm = n_ok >= 2 && nv0 >= 2;
    double tol = tolerance(V0, nv0);
    double v_l1 = 0.0;                      /* max |v|_1: sum |a_k v_k| <= v_l1 max |a_k| */
    for (Py_ssize_t j = 0; j < nv0; j++) {
        const double *y = V0 + 3 * j;
        v_l1 = fmax(v_l1, (fabs(y[0]) + fabs(y[1])) + fabs(y[2]));
    }
    /* the fast maxima: vertices by coordinate (contiguous loads), four independent maxima */
    vsoa = malloc((size_t)nv0 * 3 * sizeof(double));
    if (!vsoa) {
        PyErr_NoMemory();
        goto fail;
    }
    for (Py_ssize_t j = 0; j < nv0; j++) {
        for (int q = 0; q < 3; q++) {
            vsoa[q * nv0 + j] = V0[3 * j + q];
        }
    }
    for (Py_ssize_t i = 0; i < n_ok; i++) {
        const double x0 = an[3 * i], x1 = an[3 * i + 1], x2 = an[3 * i + 2];
        const double *px = vsoa, *py = vsoa + nv0, *pz = vsoa + 2 * nv0;
        double m0 = -INFINITY, m1 = -INFINITY, m2 = -INFINITY, m3 = -INFINITY;
        Py_ssize_t j = 0;
#if defined(__SSE2__)
        {
            /* the same products, sums and max as the scalar loop, two vertices at a time
             * (_mm_max_pd(h, m) is `h > m ? h : m`) */
            __m128d vx0 = _mm_set1_pd(x0), vx1 = _mm_set1_pd(x1), vx2 = _mm_set1_pd(x2);
            __m128d ma = _mm_set1_pd(-INFINITY), mb = _mm_set1_pd(-INFINITY);
            for (; j + 4 <= nv0; j += 4) {
                __m128d ha = _mm_add_pd(_mm_add_pd(_mm_mul_pd(vx0, _mm_loadu_pd(px + j)),
                                                   _mm_mul_pd(vx1, _mm_loadu_pd(py + j))),
                                        _mm_mul_pd(vx2, _mm_loadu_pd(pz + j)));
                __m128d hb = _mm_add_pd(_mm_add_pd(_mm_mul_pd(vx0, _mm_loadu_pd(px + j + 2)),
                                                   _mm_mul_pd(vx1, _mm_loadu_pd(py + j + 2))),
                                        _mm_mul_pd(vx2, _mm_loadu_pd(pz + j + 2)));
                ma = _mm_max_pd(ha, ma);
                mb = _mm_max_pd(hb, mb);
            }
            double lanes[4];
            _mm_storeu_pd(lanes, ma);
            _mm_storeu_pd(lanes + 2, mb);
            m0 = lanes[0];
            m1 = lanes[1];
            m2 = lanes[2];
            m3 = lanes[3];
        }
#endif
        for (; j + 4 <= nv0; j += 4) {
            double h0 = (x0 * px[j] + x1 * py[j]) + x2 * pz[j];
            double h1 = (x0 * px[j + 1] + x1 * py[j + 1]) + x2 * pz[j + 1];
            double h2 = (x0 * px[j + 2] + x1 * py[j + 2]) + x2 * pz[j + 2];
            double h3 = (x0 * px[j + 3] + x1 * py[j + 3]) + x2 * pz[j + 3];
            m0 = h0 > m0 ? h0 : m0;
            m1 = h1 > m1 ? h1 : m1;
            m2 = h2 > m2 ? h2 : m2;
            m3 = h3 > m3 ? h3 : m3;
        }
        for (; j < nv0; j++) {
            double h = (x0 * px[j] + x1 * py[j]) + x2 * pz[j];
            m0 = h > m0 ? h : m0;
        }
        m0 = m1 > m0 ? m1 : m0;
        m2 = m3 > m2 ? m3 : m2;
        depth[i] = m2 > m0 ? m2 : m0;     /* max is exact: the order does not matter */
    }
    Py_ssize_t n_cut = 0;
    for (Py_ssize_t i = 0; i < n_ok; i++) {
        const double *x = an + 3 * i;
        double hi_fast = depth[i];
        double a_inf = fmax(fmax(fabs(x[0]), fabs(x[1])), fabs(x[2]));
        double s_max = v_l1 * a_inf * (1.0 + 1e-15);
        double d_fast = hi_fast - bn[i];
        double margin = ROUNDING_MARGIN * (s_max + fabs(hi_fast) + fabs(bn[i]) + tol);
        if (isfinite(d_fast) && d_fast < tol - margin) {
            continue;                       /* certainly satisfied by every vertex */
        }
        double hi = -INFINITY;
        for (Py_ssize_t j = 0; j < nv0; j++) {
            double h = mm ? dot_mm(x, V0 + 3 * j) : dot_mv(V0 + 3 * j, x);
            if (h > hi || isnan(h)) {
                hi = isnan(hi) ? hi : h;
            }
        }
        depth[i] = hi - bn[i];
        if (depth[i] > tol) {
            order[n_cut++] = i;
        }
    }
    if (n_cut == 0) {
        goto out;
    }
    /* deepest first, ties by index (stable argsort of -depth) */
    for (Py_ssize_t p = 1; p < n_cut; p++) {
        Py_ssize_t x = order[p], q = p;
        while (q > 0 && -depth[order[q - 1]] > -depth[x]) {
            order[q] = order[q - 1];
            q--;
        }
        order[q] = x;
    }
    w.cap_f = m + n_cut;
    w.words = (w.cap_f + 63) / 64;
    w.a = malloc((size_t)w.cap_f * 3 * sizeof(double));
    w.b = malloc((size_t)w.cap_f * sizeof(double));
    if (!w.a || !w.b || ws_reserve(&w, 2 * nv0 + 16) != 0) {
        if (!PyErr_Occurred()) {
            PyErr_NoMemory();
        }
        goto fail;
    }
    memcpy(w.a, A0, (size_t)m * 3 * sizeof(double));
    memcpy(w.b, B0, (size_t)m * sizeof(double));
    memcpy(w.v, V0, (size_t)nv0 * 3 * sizeof(double));
    for (Py_ssize_t i = 0; i < nv0; i++) {
        w.src[i] = (long long)i;
    }
    w.nf = m;
    w.nv = nv0;
    w.a_max = 0.0;
    for (Py_ssize_t q = 0; q < 3 * m; q++) {
        w.a_max = fmax(w.a_max, fabs(A0[q]));
    }
    for (Py_ssize_t i = 0; i < nv0; i++) {
        slack_row(&w, i, 0);
    }
    incidence_bits(&w, tol);
    for (Py_ssize_t p = 0; p < n_cut; p++) {
        Py_ssize_t i = order[p];
        int rc = clip(&w, an + 3 * i, bn[i], tol);
        if (rc < 0) {
            goto fail;
        }
        if (rc == 1) {
            status = ST_EMPTY;
            goto out;
        }
        if (rc == 2) {
            status = ST_REFERENCE;
            goto out;
        }
    }
    if (w.nv > cap_v_out || w.nf > cap_f_out) {
        status = ST_CAPACITY;
        m_out = w.nf;
        n_out = w.nv;
        goto out;
    }
    {
        int ok = prune_and_check(&w, out_a, out_b, &m_out);
        if (ok < 0) {
            goto fail;
        }
        status = ok ? ST_DONE : ST_EULER_FAILED;
        n_out = w.nv;
        memcpy(out_v, w.v, (size_t)w.nv * 3 * sizeof(double));
        if (out_src != NULL) {
            memcpy(out_src, w.src, (size_t)w.nv * sizeof(long long));
        }
    }
out:
    *status_res = status;
    *m_res = m_out;
    *n_res = n_out;
    ret = 0;
fail:
    ws_free(&w);
    free(an);
    free(bn);
    free(depth);
    free(vsoa);
    free(order);
    return ret;
}

/* FeasiblePolytope.support_range: lo[i], hi[i] = min, max over the vertices v (nv >= 1, 3) of
 * r_i . v for the rows r (nr, 3), as numpy's rows @ vertices.T rounds them. Returns 0, or -1
 * with MemoryError set. */
static inline int poly_support_range_core(const double *r, Py_ssize_t nr, const double *v,
                                          Py_ssize_t nv, double *lo, double *hi)
{
    /* fast values first; the exact (fma) value only for the vertices that can be the
     * extreme: within twice the rounding bound of the fast extreme (see on_plane) */
    int mm = nr >= 2 && nv >= 2;
    double v_l1 = 0.0;
    for (Py_ssize_t j = 0; j < nv; j++) {
        const double *y = v + 3 * j;
        v_l1 = fmax(v_l1, (fabs(y[0]) + fabs(y[1])) + fabs(y[2]));
    }
    double *vt = by_coordinate(v, nv);
    if (!vt) {
        return -1;
    }
    double *fd = vt + 3 * nv;
    for (Py_ssize_t i = 0; i < nr; i++) {
        const double *x = r + 3 * i;
        double lf, hf;
        int finite;
        fast_dots_range(x, vt, vt + nv, vt + 2 * nv, nv, fd, &lf, &hf, &finite);
        double a_inf = fmax(fmax(fabs(x[0]), fabs(x[1])), fabs(x[2]));
        double s_max = v_l1 * a_inf * (1.0 + 1e-15);
        double ml = 2.0 * ROUNDING_MARGIN * (s_max + fabs(lf));
        double mh = 2.0 * ROUNDING_MARGIN * (s_max + fabs(hf));
        double l = INFINITY, h = -INFINITY;
        double l_cut = lf + ml, h_cut = hf - mh;
        Py_ssize_t j = 0;
#if defined(__SSE2__)
        if (finite) {                   /* two at a time; lanes with no candidate skipped */
            __m128d vl = _mm_set1_pd(l_cut), vh = _mm_set1_pd(h_cut);
            for (; j + 2 <= nv; j += 2) {
                __m128d f = _mm_loadu_pd(fd + j);
                int lo_m = _mm_movemask_pd(_mm_cmple_pd(f, vl));
                int hi_m = _mm_movemask_pd(_mm_cmpge_pd(f, vh));
                for (int lane = 0; lane < 2 && (lo_m | hi_m); lane++) {
                    if (!(((lo_m | hi_m) >> lane) & 1)) {
                        continue;
                    }
                    const double *y = v + 3 * (j + lane);
                    double e = mm ? dot_mm(x, y) : dot_mv(y, x);
                    if ((lo_m >> lane) & 1) {
                        l = e < l ? e : l;
                    }
                    if ((hi_m >> lane) & 1) {
                        h = e > h ? e : h;
                    }
                }
            }
        }
#endif
        for (; j < nv; j++) {
            double f = finite ? fd[j] : 0.0;
            if (!finite || f <= l_cut || f >= h_cut) {
                double e = mm ? dot_mm(x, v + 3 * j) : dot_mv(v + 3 * j, x);
                if (!finite || f <= l_cut) {
                    if (e < l || isnan(e)) {
                        l = isnan(l) ? l : e;
                    }
                }
                if (!finite || f >= h_cut) {
                    if (e > h || isnan(e)) {
                        h = isnan(h) ? h : e;
                    }
                }
            }
        }
        lo[i] = l;
        hi[i] = h;
    }
    free(vt);
    return 0;
}

/* FeasiblePolytope.radius_about: max |v_i - p| over the vertices v (nv >= 1, 3), einsum's
 * order; NaN first as numpy's max. */
static inline double poly_radius_about_core(const double *v, Py_ssize_t nv, const double *p)
{
    double r2max = -INFINITY;
    for (Py_ssize_t i = 0; i < nv; i++) {
        double d0 = v[3 * i] - p[0], d1 = v[3 * i + 1] - p[1], d2 = v[3 * i + 2] - p[2];
        double r2 = (d0 * d0 + d2 * d2) + d1 * d1;   /* einsum's order */
        if (r2 > r2max || isnan(r2)) {
            r2max = isnan(r2max) ? r2max : r2;
        }
    }
    return sqrt(r2max);
}

#endif /* STARTRACKER_ALIGN_POLYTOPE_IMPL_H */
