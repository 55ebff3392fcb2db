/*
 * mvee_impl.h -- the computations of the ellipsoid-fit kernel (_mvee_c.c) as static functions
 * on raw arrays, shared with _exposure_c.c (the one call of the hybrid estimator's usual
 * exposure); _mvee_c.c keeps the Python argument handling and calls these.
 *
 * The kernel of core/mvee.py: one fit (Khachiyan's algorithm with Todd &
 * Yildirim's away steps, the warm-start checks, the certified final scaling) in one C call.
 *
 * The numpy code in core/mvee.py is the reference: this file follows it step by step, in the
 * same order (the same stopping rule, argmax/argmin ties to the lowest index and NaN first as
 * numpy does, the same Sherman-Morrison updates and the same resynchronisation period), so the
 * iteration counts are equal and the results agree to rounding (test/test_kernel_mvee.py).
 *
 * Where the reference calls LAPACK (np.linalg.inv, solve, eigvalsh) this file does the 3 x 3 /
 * 4 x 4 work by hand:
 *   - X(u) = sum u_i q_i q_i^T and S(u), M(u) are Gram matrices, symmetric positive definite
 *     when the weighted points span the space: Cholesky (no pivoting needed, backward stable,
 *     it fails exactly when the matrix is not numerically positive definite). The iteration
 *     needs X^-1 itself (its rank-one updates), so X^-1 = L^-T L^-1, symmetric by construction;
 *     a pivot below 64 eps of the largest diagonal element counts as failure (cond > 7e13);
 *     the Mahalanobis^2 of the final scaling are m_i = |L^-1 d_i|^2, sums of squares, never
 *     negative, one triangular solve each.
 *   - the warm-start and certificate conditions lambda_min > c lambda_max: cyclic Jacobi on the
 *     symmetric matrix (accurate eigenvalues for a small SPD matrix, fixed sweep order).
 *   - the containment factor f = 1 + max(1e-12, beta) on m_max (mvee._containment_factor, the
 *     derivation there): L^-1 of the same Cholesky factor, kappa_B = || |L^-1||L| ||_F^2 and
 *     tau = ||L^-1||_F^2, in the reference's order, so for the same S the same bits; beta above
 *     containment_margin_max hands the call to the reference, which raises LinAlgError.
 * Anything the reference would meet with an exception or a NaN (a non-finite input, a
 * Cholesky that fails, a non-positive scale) returns status 1: the Python wrapper then runs the
 * reference for the call, so such inputs get exactly the reference's behaviour.
 *
 * Memory: one malloc per call (N-sized scratch), freed on every path; no global mutable state.
 */
#ifndef STARTRACKER_ALIGN_MVEE_IMPL_H
#define STARTRACKER_ALIGN_MVEE_IMPL_H
#include "kernel_common.h"

#include <math.h>
#include <stdlib.h>

#define MV_DIM 3          /* the space of the points */
#define MV_NMAX 4         /* the lifted space of mvee (free centre) */

/* Status returned to Python. */
#define MV_OK 0
#define MV_USE_REFERENCE 1

/* The algorithm's constants, passed by core/mvee.py (one source for each). */
typedef struct {
    double kappa_target;             /* stop when max kappa <= this */
    Py_ssize_t max_iterations;       /* MAX_ITERATIONS */
    Py_ssize_t resync_period;        /* RESYNC_PERIOD */
    double warm_min_condition;       /* WARM_START_MIN_CONDITION */
    double certified_min_condition;  /* CERTIFIED_MIN_CONDITION */
    double certified_rtol;           /* CERTIFIED_RTOL */
    double containment_margin;       /* CONTAINMENT_MARGIN (the floor of the factor) */
    double containment_margin_max;   /* CONTAINMENT_MARGIN_MAX (beyond: the reference decides) */
} mv_params;

/* ---- small dense linear algebra (row-major n x n, n <= MV_NMAX) ---------------------------- */

/* A Cholesky pivot below this fraction of the largest diagonal element means cond(a) > 1 / it
 * (every pivot is >= lambda_min, every diagonal element <= lambda_max): numerically singular.
 * The call then goes to the reference, whose LU decides (LinAlgError or numbers), so the two
 * backends do not part ways on matrices that neither inverts meaningfully. */
#define MV_SINGULAR_RTOL (64.0 * 2.220446049250313e-16)

/* Cholesky a = L L^T (lower L). Returns 0, or -1 when a pivot is not > MV_SINGULAR_RTOL times
 * the largest diagonal element (or is NaN). */
static int mv_cholesky(const double *a, int n, double *l)
{
    double diag_max = 0.0;
    for (int i = 0; i < n * n; i++) {
        l[i] = 0.0;
    }
    for (int j = 0; j < n; j++) {
        diag_max = a[j * n + j] > diag_max ? a[j * n + j] : diag_max;
    }
    for (int j = 0; j < n; j++) {
        double d = a[j * n + j];
        for (int k = 0; k < j; k++) {
            d -= l[j * n + k] * l[j * n + k];
        }
        if (!(d > MV_SINGULAR_RTOL * diag_max) || !isfinite(d)) {
            return -1;
        }
        double ljj = sqrt(d);
        l[j * n + j] = ljj;
        for (int i = j + 1; i < n; i++) {
            double s = a[i * n + j];
            for (int k = 0; k < j; k++) {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = s / ljj;
        }
    }
    return 0;
}

/* L^-1 (n x n, lower triangular, row-major) of the lower Cholesky factor l: forward
 * substitution on the columns of the identity, in this one order (mv_spd_inverse and
 * mv_containment_factor both use it; mvee._containment_factor mirrors it). */
static void mv_lower_inverse(const double *l, int n, double *li)
{
    for (int i = 0; i < n * n; i++) {
        li[i] = 0.0;
    }
    for (int c = 0; c < n; c++) {          /* forward substitution, column c of the identity */
        li[c * n + c] = 1.0 / l[c * n + c];
        for (int i = c + 1; i < n; i++) {
            double s = 0.0;
            for (int k = c; k < i; k++) {
                s += l[i * n + k] * li[k * n + c];
            }
            li[i * n + c] = -s / l[i * n + i];
        }
    }
}

/* Inverse of an SPD matrix through its Cholesky factor: a^-1 = L^-T L^-1. Returns 0 or -1. */
static int mv_spd_inverse(const double *a, int n, double *inv)
{
    double l[MV_NMAX * MV_NMAX];
    double li[MV_NMAX * MV_NMAX];         /* L^-1, lower triangular */
    if (mv_cholesky(a, n, l) != 0) {
        return -1;
    }
    mv_lower_inverse(l, n, li);
    for (int i = 0; i < n; i++) {
        for (int j = i; j < n; j++) {
            double s = 0.0;
            for (int k = j; k < n; k++) {  /* (L^-T L^-1)_ij = sum_k>=max(i,j) Li_ki Li_kj */
                s += li[k * n + i] * li[k * n + j];
            }
            inv[i * n + j] = s;
            inv[j * n + i] = s;
        }
    }
    for (int i = 0; i < n * n; i++) {
        if (!isfinite(inv[i])) {
            return -1;
        }
    }
    return 0;
}

/* Smallest and largest eigenvalue of a symmetric n x n matrix: cyclic Jacobi rotations
 * (Numerical Recipes' jacobi without eigenvectors), a fixed sweep order. Returns 0 or -1. */
static int mv_eig_extremes(const double *a_in, int n, double *lam_min, double *lam_max)
{
    double a[MV_NMAX * MV_NMAX];
    for (int i = 0; i < n * n; i++) {
        a[i] = a_in[i];
        if (!isfinite(a[i])) {
            return -1;
        }
    }
    for (int sweep = 1; sweep <= 60; sweep++) {
        double off = 0.0;
        for (int p = 0; p < n - 1; p++) {
            for (int r = p + 1; r < n; r++) {
                off += fabs(a[p * n + r]);
            }
        }
        if (off == 0.0) {
            break;
        }
        for (int p = 0; p < n - 1; p++) {
            for (int r = p + 1; r < n; r++) {
                double apr = a[p * n + r];
                double g = 100.0 * fabs(apr);
                double app = a[p * n + p];
                double arr = a[r * n + r];
                if (sweep > 4 && fabs(app) + g == fabs(app) && fabs(arr) + g == fabs(arr)) {
                    a[p * n + r] = 0.0;
                    a[r * n + p] = 0.0;
                    continue;
                }
                if (apr == 0.0) {
                    continue;
                }
                double h = arr - app;
                double t;
                if (fabs(h) + g == fabs(h)) {
                    t = apr / h;                         /* theta^2 would overflow */
                } else {
                    double theta = 0.5 * h / apr;
                    t = 1.0 / (fabs(theta) + sqrt(1.0 + theta * theta));
                    if (theta < 0.0) {
                        t = -t;
                    }
                }
                double c = 1.0 / sqrt(1.0 + t * t);
                double s = t * c;
                a[p * n + p] = app - t * apr;
                a[r * n + r] = arr + t * apr;
                a[p * n + r] = 0.0;
                a[r * n + p] = 0.0;
                for (int k = 0; k < n; k++) {
                    if (k == p || k == r) {
                        continue;
                    }
                    double akp = a[k * n + p];
                    double akr = a[k * n + r];
                    a[k * n + p] = c * akp - s * akr;
                    a[p * n + k] = a[k * n + p];
                    a[k * n + r] = s * akp + c * akr;
                    a[r * n + k] = a[k * n + r];
                }
            }
        }
    }
    double lo = a[0];
    double hi = a[0];
    for (int i = 1; i < n; i++) {
        double d = a[i * n + i];
        lo = d < lo ? d : lo;
        hi = d > hi ? d : hi;
    }
    *lam_min = lo;
    *lam_max = hi;
    return 0;
}

/* ---- the pieces of core/mvee.py ------------------------------------------------------------- */

/* X(u) = sum_i u_i q_i q_i^T, as the reference's (q * u[:, None]).T @ q (q: N x n). */
static void mv_moment(const double *q, const double *u, Py_ssize_t npts, int n, double *x)
{
    for (int k = 0; k < n * n; k++) {
        x[k] = 0.0;
    }
    for (Py_ssize_t i = 0; i < npts; i++) {
        const double *qi = q + i * n;
        for (int a = 0; a < n; a++) {
            double t = u[i] * qi[a];
            for (int b = 0; b < n; b++) {
                x[a * n + b] += t * qi[b];
            }
        }
    }
}

/* kappa_i = q_i^T X^-1 q_i, as einsum("ij,ij->i", q @ x_inv, q). */
static void mv_kappa(const double *q, const double *x_inv, Py_ssize_t npts, int n,
                     double *kappa)
{
    for (Py_ssize_t i = 0; i < npts; i++) {
        const double *qi = q + i * n;
        double s = 0.0;
        for (int k = 0; k < n; k++) {
            double r = 0.0;
            for (int l = 0; l < n; l++) {
                r += qi[l] * x_inv[l * n + k];
            }
            s += r * qi[k];
        }
        kappa[i] = s;
    }
}

/* X^-1 and kappa from u (the reference's full recomputation). Returns 0 or -1. */
static int mv_sync(const double *q, const double *u, Py_ssize_t npts, int n, double *x_inv,
                   double *kappa)
{
    double x[MV_NMAX * MV_NMAX];
    mv_moment(q, u, npts, n, x);
    if (mv_spd_inverse(x, n, x_inv) != 0) {
        return -1;
    }
    mv_kappa(q, x_inv, npts, n, kappa);
    return 0;
}

/* numpy's sum of a contiguous float64 vector (its pairwise summation, bit for bit). */
static double mv_np_sum(const double *a, Py_ssize_t n)
{
    if (n < 8) {
        double s = 0.0;                     /* numpy starts from -0.0; same for finite sums */
        for (Py_ssize_t i = 0; i < n; i++) {
            s += a[i];
        }
        return s;
    }
    if (n <= 128) {
        double r[8];
        for (int k = 0; k < 8; k++) {
            r[k] = a[k];
        }
        Py_ssize_t i;
        for (i = 8; i < n - (n % 8); i += 8) {
            for (int k = 0; k < 8; k++) {
                r[k] += a[i + k];
            }
        }
        double s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) {
            s += a[i];
        }
        return s;
    }
    Py_ssize_t n2 = n / 2;
    n2 -= n2 % 8;
    return mv_np_sum(a, n2) + mv_np_sum(a + n2, n - n2);
}

/* _initial_weights: u0 from the warm start `w` (or NULL), and whether it is "conditioned". */
static int mv_initial_weights(const double *q, Py_ssize_t npts, int n, const double *w,
                              const mv_params *prm, double *u, int *conditioned)
{
    double uniform = 1.0 / (double)npts;
    *conditioned = 0;
    int valid = w != NULL;
    for (Py_ssize_t i = 0; valid && i < npts; i++) {
        if (!isfinite(w[i]) || w[i] < 0.0) {
            valid = 0;
        }
    }
    double total = valid ? mv_np_sum(w, npts) : 0.0;
    if (!valid || !(total > 0.0)) {
        for (Py_ssize_t i = 0; i < npts; i++) {
            u[i] = uniform;
        }
        return 0;
    }
    for (Py_ssize_t i = 0; i < npts; i++) {
        u[i] = w[i] / total;
    }
    double x[MV_NMAX * MV_NMAX];
    double lo, hi;
    mv_moment(q, u, npts, n, x);
    if (mv_eig_extremes(x, n, &lo, &hi) != 0) {
        return -1;
    }
    if (!(lo > prm->warm_min_condition * hi)) {
        for (Py_ssize_t i = 0; i < npts; i++) {
            u[i] = 0.5 * u[i] + 0.5 * uniform;
        }
        return 0;
    }
    *conditioned = 1;
    return 0;
}

/* np.argmax: the first NaN, else the first maximum. */
static Py_ssize_t mv_argmax(const double *v, Py_ssize_t npts)
{
    Py_ssize_t best = 0;
    if (isnan(v[0])) {
        return 0;
    }
    for (Py_ssize_t i = 1; i < npts; i++) {
        if (isnan(v[i])) {
            return i;
        }
        if (v[i] > v[best]) {
            best = i;
        }
    }
    return best;
}

/* sup[np.argmin(kappa[sup])] over the support u != 0: the first NaN, else the first minimum;
 * -1 when the support is empty. */
static Py_ssize_t mv_argmin_support(const double *kappa, const double *u, Py_ssize_t npts)
{
    Py_ssize_t best = -1;
    for (Py_ssize_t i = 0; i < npts; i++) {
        if (u[i] == 0.0) {
            continue;
        }
        if (isnan(kappa[i])) {
            return i;
        }
        if (best < 0 || kappa[i] < kappa[best]) {
            best = i;
        }
    }
    return best;
}

/* _khachiyan: u (in/out) to max kappa <= target; *iterations as the reference returns it.
 * Scratch: kappa (N). Returns 0 or -1. */
static int mv_khachiyan(const double *q, Py_ssize_t npts, int n, double *u, double *kappa,
                        const mv_params *prm, Py_ssize_t *iterations)
{
    const double dn = (double)n;
    double x_inv[MV_NMAX * MV_NMAX];
    if (mv_sync(q, u, npts, n, x_inv, kappa) != 0) {
        return -1;
    }
    Py_ssize_t since_sync = 0;
    for (Py_ssize_t it = 1; it <= prm->max_iterations; it++) {
        Py_ssize_t j_up = mv_argmax(kappa, npts);
        double k_up = kappa[j_up];
        if (k_up <= prm->kappa_target) {
            if (since_sync == 0) {
                *iterations = it;
                return 0;
            }
            if (mv_sync(q, u, npts, n, x_inv, kappa) != 0) {    /* confirm on fresh values */
                return -1;
            }
            since_sync = 0;
            continue;
        }
        Py_ssize_t j_dn = mv_argmin_support(kappa, u, npts);
        if (j_dn < 0) {
            return -1;
        }
        double k_dn = kappa[j_dn];
        Py_ssize_t j;
        double alpha;
        if (k_up / dn - 1.0 >= 1.0 - k_dn / dn) {
            j = j_up;                                            /* toward j_up */
            alpha = (k_up - dn) / (dn * (k_up - 1.0));
            for (Py_ssize_t i = 0; i < npts; i++) {
                u[i] = (1.0 - alpha) * u[i];
            }
            u[j] += alpha;
        } else {
            j = j_dn;                                            /* away from j_dn */
            double a_max = u[j] / (1.0 - u[j]);
            double a;
            if (k_dn <= 1.0) {
                a = a_max;
            } else {
                double a_ls = (dn - k_dn) / (dn * (k_dn - 1.0));
                a = a_max < a_ls ? a_max : a_ls;                 /* Python's min(a_ls, a_max) */
            }
            alpha = -a;
            for (Py_ssize_t i = 0; i < npts; i++) {
                u[i] = (1.0 - alpha) * u[i];
            }
            u[j] += alpha;
            if (a == a_max) {
                u[j] = 0.0;
            }
        }
        since_sync++;
        if (since_sync >= prm->resync_period) {
            if (mv_sync(q, u, npts, n, x_inv, kappa) != 0) {
                return -1;
            }
            since_sync = 0;
            continue;
        }
        /* Sherman-Morrison: g = X^-1 q_j, kappa+ and X^-1+ (the reference's expressions) */
        const double *qj = q + j * n;
        double g[MV_NMAX];
        for (int a = 0; a < n; a++) {
            double s = 0.0;
            for (int b = 0; b < n; b++) {
                s += x_inv[a * n + b] * qj[b];
            }
            g[a] = s;
        }
        double k_j = kappa[j];
        double denom = 1.0 - alpha + alpha * k_j;
        double f = alpha / denom;
        double shrink = 1.0 - alpha;
        for (Py_ssize_t i = 0; i < npts; i++) {
            const double *qi = q + i * n;
            double w = 0.0;
            for (int b = 0; b < n; b++) {
                w += qi[b] * g[b];
            }
            kappa[i] = (kappa[i] - f * w * w) / shrink;
        }
        for (int a = 0; a < n; a++) {
            for (int b = 0; b < n; b++) {
                x_inv[a * n + b] = (x_inv[a * n + b] - f * (g[a] * g[b])) / shrink;
            }
        }
    }
    *iterations = prm->max_iterations;
    return 0;
}

/* _certified: X(u) well conditioned and max kappa <= target (1 + rtol) on fresh values.
 * Returns 1 / 0, or -1 when the reference would meet a singular matrix. */
static int mv_certified(const double *q, Py_ssize_t npts, int n, const double *u,
                        double *kappa, const mv_params *prm)
{
    double x[MV_NMAX * MV_NMAX];
    double x_inv[MV_NMAX * MV_NMAX];
    double lo, hi;
    mv_moment(q, u, npts, n, x);
    if (mv_eig_extremes(x, n, &lo, &hi) != 0) {
        return -1;
    }
    if (!(lo > prm->certified_min_condition * hi)) {
        return 0;
    }
    if (mv_spd_inverse(x, n, x_inv) != 0) {
        return -1;
    }
    mv_kappa(q, x_inv, npts, n, kappa);
    double bound = prm->kappa_target * (1.0 + prm->certified_rtol);
    for (Py_ssize_t i = 0; i < npts; i++) {
        if (!(kappa[i] <= bound)) {                              /* NaN: not certified */
            return 0;
        }
    }
    return 1;
}

/* The weights u of one fit, cold or warm (with the reference's distrust of a warm start).
 * Returns 0 or -1. */
static int mv_weights(const double *q, Py_ssize_t npts, int n, const double *w,
                      const mv_params *prm, double *u, double *kappa, Py_ssize_t *iterations)
{
    int conditioned;
    if (mv_initial_weights(q, npts, n, w, prm, u, &conditioned) != 0) {
        return -1;
    }
    if (mv_khachiyan(q, npts, n, u, kappa, prm, iterations) != 0) {
        return -1;
    }
    if (w != NULL && !(*iterations == 1 && conditioned)) {
        int ok = mv_certified(q, npts, n, u, kappa, prm);
        if (ok < 0) {
            return -1;
        }
        if (!ok) {                                               /* distrust the warm start */
            return mv_weights(q, npts, n, NULL, prm, u, kappa, iterations);
        }
    }
    return 0;
}

/* max_i d_i^T A^-1 d_i for the rows d_i of d (N x 3) and SPD A (3 x 3), by Cholesky:
 * |L^-1 d_i|^2; the factor L (3 x 3) is written to l. Returns 0 or -1. */
static int mv_max_mahalanobis2(const double *d, Py_ssize_t npts, const double *a,
                               double *m_max, double *l)
{
    if (mv_cholesky(a, MV_DIM, l) != 0) {
        return -1;
    }
    double best = 0.0;
    for (Py_ssize_t i = 0; i < npts; i++) {
        double y[MV_DIM];
        double m = 0.0;
        for (int r = 0; r < MV_DIM; r++) {
            double s = d[i * MV_DIM + r];
            for (int k = 0; k < r; k++) {
                s -= l[r * MV_DIM + k] * y[k];
            }
            y[r] = s / l[r * MV_DIM + r];
            m += y[r] * y[r];
        }
        if (!isfinite(m)) {
            return -1;
        }
        if (i == 0 || m > best) {
            best = m;
        }
    }
    *m_max = best;
    return 0;
}

/* Unit roundoff u = 2^-53 and the safety factor of mvee._containment_factor. */
#define MV_UNIT_ROUNDOFF 1.1102230246251565e-16
#define MV_MARGIN_SAFETY 1.01

/* mvee._containment_factor, operation for operation (its docstring has the derivation): the
 * factor on m_max for the Cholesky factor l (3 x 3 lower, of S), the largest computed
 * Mahalanobis^2 m_max, the rows' relative rounding k and the centre's bound h (units of u,
 * rows_rounding and centre_bound there). kappa_b =
 * ||(|L^-1| |L|)||_F^2, tau = ||L^-1||_F^2 (L^-1 as mv_spd_inverse forms it). Returns the factor,
 * or -1.0 when the margin exceeds prm->containment_margin_max (or is NaN). */
static double mv_containment_factor(const double *l, double m_max, double rows_rounding,
                                    double centre_bound, const mv_params *prm)
{
    const int n = MV_DIM;
    double li[MV_DIM * MV_DIM];
    mv_lower_inverse(l, n, li);
    double kappa_b = 0.0;
    double tau = 0.0;
    for (int i = 0; i < n; i++) {
        for (int j = 0; j <= i; j++) {
            double b = 0.0;                        /* (|L^-1| |L|)_ij, k from j to i */
            for (int k = j; k <= i; k++) {
                b += fabs(li[i * n + k]) * fabs(l[k * n + j]);
            }
            kappa_b += b * b;
            tau += li[i * n + j] * li[i * n + j];
        }
    }
    double a = 6.0 * kappa_b + 2.0 * (3.0 + rows_rounding) * sqrt(kappa_b)
               + 2.0 * centre_bound * sqrt(tau / m_max) + 5.0;
    double beta = MV_MARGIN_SAFETY * MV_UNIT_ROUNDOFF * a;
    if (!(beta <= prm->containment_margin_max)) {
        return -1.0;
    }
    return beta <= prm->containment_margin - 1.0 ? prm->containment_margin : 1.0 + beta;
}

/* ---- one fit ---------------------------------------------------------------------------------- */

/* One fit of core/mvee.py on the points v (npts, 3) (npts >= 4 with a free centre, >= 3 with a
 * given one, checked by the caller): center NULL -> mvee (free centre, lifted to R^4), else
 * mvee_centered about center (3,); w (npts,) the warm start or NULL (cold). Outputs u (npts,),
 * center_out (3,), shape_out (3, 3) and *iterations, *ratio (volume_ratio_bound), *margin
 * (the factor on m_max minus 1). *status MV_OK: done; MV_USE_REFERENCE: run the numpy
 * reference for this call (a non-finite input, a matrix that is not numerically SPD, or a
 * containment margin above containment_margin_max). Returns 0, or -1 with MemoryError set. */
static inline int mv_fit_core(const double *v, Py_ssize_t npts, const double *center,
                              const double *w, const mv_params *prm, double *u, double *center_out,
                              double *shape_out, int *status_res, Py_ssize_t *iterations_res,
                              double *ratio_res, double *margin_res)
{
    double *scratch = NULL;
    int status = MV_USE_REFERENCE;
    Py_ssize_t iterations = 0;
    double ratio = 0.0;
    double margin = 0.0;
    const int centered = center != NULL;
    const int n = centered ? MV_DIM : MV_NMAX;

    for (Py_ssize_t i = 0; i < npts * MV_DIM; i++) {
        if (!isfinite(v[i])) {
            goto finished;                                       /* the reference's business */
        }
    }
    /* q (N x n), kappa (N), d (N x 3) */
    scratch = (double *)malloc(sizeof(double) * (size_t)npts * (size_t)(n + 1 + MV_DIM));
    if (scratch == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    double *q = scratch;
    double *kappa = q + npts * n;
    double *d = kappa + npts;
    double origin[MV_DIM];
    if (centered) {
        const double *c = center;
        for (int k = 0; k < MV_DIM; k++) {
            if (!isfinite(c[k])) {
                goto finished;
            }
            origin[k] = c[k];
        }
    } else {
        /* v.mean(axis=0): numpy adds the rows in order, then divides by N */
        for (int k = 0; k < MV_DIM; k++) {
            origin[k] = 0.0;
        }
        for (Py_ssize_t i = 0; i < npts; i++) {
            for (int k = 0; k < MV_DIM; k++) {
                origin[k] += v[i * MV_DIM + k];
            }
        }
        for (int k = 0; k < MV_DIM; k++) {
            origin[k] /= (double)npts;
        }
    }
    double scale = 0.0;
    for (Py_ssize_t i = 0; i < npts * MV_DIM; i++) {
        double a = fabs(v[i] - origin[i % MV_DIM]);
        scale = a > scale ? a : scale;
    }
    if (!(scale > 0.0)) {
        if (centered) {
            goto finished;                    /* the reference raises its ValueError */
        }
        scale = 1.0;                          /* the reference's `or 1.0` */
    }
    for (Py_ssize_t i = 0; i < npts; i++) {
        for (int k = 0; k < MV_DIM; k++) {
            q[i * n + k] = (v[i * MV_DIM + k] - origin[k]) / scale;
        }
        if (!centered) {
            q[i * n + MV_DIM] = 1.0;
        }
    }
    if (mv_weights(q, npts, n, w, prm, u, kappa, &iterations) != 0) {
        goto finished;
    }
    /* the certified final scaling: P = S max_i m_i (margin), m_i the Mahalanobis^2 in S */
    double c[MV_DIM] = {0.0, 0.0, 0.0};
    if (!centered) {
        for (Py_ssize_t i = 0; i < npts; i++) {                  /* c = u @ x */
            for (int k = 0; k < MV_DIM; k++) {
                c[k] += u[i] * q[i * n + k];
            }
        }
    }
    double s[MV_DIM * MV_DIM] = {0.0};
    for (Py_ssize_t i = 0; i < npts; i++) {
        for (int k = 0; k < MV_DIM; k++) {
            d[i * MV_DIM + k] = q[i * n + k] - c[k];             /* d = x - c */
        }
        for (int a = 0; a < MV_DIM; a++) {                       /* S = sum u d d^T */
            double t = d[i * MV_DIM + a] * u[i];
            for (int b = 0; b < MV_DIM; b++) {
                s[a * MV_DIM + b] += t * d[i * MV_DIM + b];
            }
        }
    }
    for (int a = 0; a < MV_DIM; a++) {                           /* symmetrize */
        for (int b = a + 1; b < MV_DIM; b++) {
            double avg = 0.5 * (s[a * MV_DIM + b] + s[b * MV_DIM + a]);
            s[a * MV_DIM + b] = avg;
            s[b * MV_DIM + a] = avg;
        }
    }
    double m_max;
    double l[MV_DIM * MV_DIM];
    if (mv_max_mahalanobis2(d, npts, s, &m_max, l) != 0) {
        goto finished;
    }
    double c_out[MV_DIM];
    for (int k = 0; k < MV_DIM; k++) {
        c_out[k] = centered ? origin[k] : origin[k] + c[k] * scale;
    }
    /* the rounding of the form's inputs (mvee: rows_rounding k, centre_bound h) */
    double rows_rounding = 2.0;
    double centre_bound = 0.0;
    if (!centered) {
        rows_rounding = 3.0;
        centre_bound = 3.0 * sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
                       + sqrt(c_out[0] * c_out[0] + c_out[1] * c_out[1] + c_out[2] * c_out[2])
                       / scale;
    }
    const double factor = mv_containment_factor(l, m_max, rows_rounding, centre_bound, prm);
    if (!(factor > 0.0)) {
        goto finished;                        /* not certifiable: the reference decides */
    }
    const double grow = m_max * factor;
    const double scale2 = scale * scale;
    for (int k = 0; k < MV_DIM * MV_DIM; k++) {
        shape_out[k] = (s[k] * grow) * scale2;
    }
    for (int k = 0; k < MV_DIM; k++) {
        center_out[k] = c_out[k];
    }
    margin = factor - 1.0;
    ratio = pow(m_max * (factor / prm->containment_margin) / (double)MV_DIM,
                (double)MV_DIM / 2.0);
    status = MV_OK;

finished:
    free(scratch);
    *status_res = status;
    *iterations_res = iterations;
    *ratio_res = ratio;
    *margin_res = margin;
    return 0;
}

/* max_i (v_i - c)^T P^-1 (v_i - c) over the rows of v (npts >= 1, 3) for c (3,) and P = a
 * (3, 3): |L^-1 (v_i - c)|^2 with P = L L^T (the containment check of the estimators'
 * ellipsoid fit, estimators._PolytopeEstimator._keep_weights) into *m_max. Returns 0; 1 when P
 * is not numerically positive definite or a value is not finite (the caller's numpy
 * reference decides); -1 with MemoryError set. */
static inline int mv_max_mahalanobis2_points(const double *v, Py_ssize_t npts, const double *c,
                                             const double *a, double *m_max)
{
    double *d = malloc((size_t)npts * MV_DIM * sizeof(double));
    if (!d) {
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t i = 0; i < npts; i++) {       /* d = v - c, as the reference forms it */
        for (int k = 0; k < MV_DIM; k++) {
            d[i * MV_DIM + k] = v[i * MV_DIM + k] - c[k];
        }
    }
    double l[MV_DIM * MV_DIM];
    int rc = mv_max_mahalanobis2(d, npts, a, m_max, l) != 0 ? 1 : 0;
    free(d);
    return rc;
}

#endif /* STARTRACKER_ALIGN_MVEE_IMPL_H */
