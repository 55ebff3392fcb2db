/*
 * _attitude_c.c -- the fused attitude of one exposure (startracker_align.core._attitude_c).
 *
 * The compiled form of core/attitude.py's fuse_exposure numpy path (_PreparedTrackers.build,
 * .solve and the outlier screen around them): one call does the preparation, the solution and
 * the whole star-rejection loop. The equations, symbols and their reasons are in the module
 * docstring of core/attitude.py; this file follows its numpy code step by step (same loop
 * order, same tests), and a property test (test/test_kernel_attitude.py) holds the two equal.
 * Two entries: fuse() on stacked arrays (fuse_exposure's call), and fuse_matched(), the
 * engine's (ExposureFusion.fuse_arrays): the same computation (fuse_inputs) on the exposures'
 * star arrays and the estimates as they are, stacked and symmetrised here, the per-tracker
 * star counts handed back as dicts -- the Python glue of the old call moved into this file
 * (test/test_fuse_fast.py holds the two entries equal bit for bit).
 *
 * The one difference of method: the Wahba start. numpy takes the SVD of the attitude profile
 * B = U S V^T (LAPACK); here it is Davenport's q-method -- the quaternion of the largest
 * eigenvalue of the 4x4 symmetric K(B) -- by cyclic Jacobi. Why: it gives the optimal *proper*
 * rotation directly (no det U det V correction, no completion of U when B has rank 2, as with
 * two stars), Jacobi is accurate to rounding in its eigenvectors relative to the gap and is a
 * short, fixed loop without allocation; the gap lambda1 - lambda2 = 2 (s2 + d s3) it depends
 * on is the same quantity that conditions the Wahba problem (and the SVD route) itself. QUEST's
 * Newton iteration on the characteristic polynomial would be cheaper but loses accuracy when
 * the gap is small. With every alignment covariance zero the Wahba point is the result; with
 * the alignment refinement it is only the start of Gauss-Newton (which converges to the same
 * point from either start).
 *
 * Symmetric 3x3 eigenvalues (the star-spread test, lambda_max of C_t and of the fused
 * covariance in the outlier gate) use the same Jacobi routine; 3x3 inverses use Gauss-Jordan
 * elimination with partial pivoting (LAPACK's getrf/getri are LU with partial pivoting: the
 * same backward stability, the last bits may differ).
 */
#include "kernel_common.h"
#include "kernel_rotations.h"
#include <math.h>
#include <stdlib.h>

/* the constants of core/attitude.py (passed in by the caller, checked there) */
typedef struct {
    double min_spread;      /* MIN_SPREAD */
    double gate_sigma;      /* OUTLIER_GATE_SIGMA */
    double converged_rad;   /* CONVERGED_RAD */
    long long max_iter;     /* MAX_ITERATIONS */
} att_const;

enum { ATT_OK = 0, ATT_TOO_FEW_STARS = 1, ATT_SINGULAR = 2 };

/* ------------------------------------------------------------------------------------------ */
/* small dense linear algebra (row-major) */

/* Eigenvalues d[n] (unsorted) and, if v != NULL, eigenvectors as the columns of v[n*n] of the
 * symmetric a[n*n] (n <= 4; a is destroyed). Cyclic Jacobi (Golub & Van Loan 8.5; the rotation
 * formulas of Numerical Recipes' jacobi, which avoid cancellation). */
static void jacobi_eig(double *a, int n, double *d, double *v)
{
    if (v != NULL) {
        for (int i = 0; i < n * n; i++) {
            v[i] = 0.0;
        }
        for (int i = 0; i < n; i++) {
            v[i * n + i] = 1.0;
        }
    }
    for (int sweep = 0; sweep < 60; sweep++) {
        double off = 0.0;
        for (int p = 0; p < n; p++) {
            for (int q = p + 1; q < n; q++) {
                off += fabs(a[p * n + q]);
            }
        }
        if (off == 0.0) {
            break;
        }
        for (int p = 0; p < n; p++) {
            for (int q = p + 1; q < n; q++) {
                double apq = a[p * n + q];
                if (apq == 0.0) {
                    continue;
                }
                double app = a[p * n + p], aqq = a[q * n + q];
                double g = 100.0 * fabs(apq);
                /* negligible against both diagonal entries: set to zero (the NR test) */
                if (fabs(app) + g == fabs(app) && fabs(aqq) + g == fabs(aqq)) {
                    a[p * n + q] = a[q * n + p] = 0.0;
                    continue;
                }
                double h = aqq - app, t;
                if (fabs(h) + g == fabs(h)) {
                    t = apq / h;                            /* t = 1 / (2 theta) */
                } else {
                    double theta = 0.5 * h / apq;
                    t = 1.0 / (fabs(theta) + sqrt(1.0 + theta * theta));
                    if (theta < 0.0) {
                        t = -t;
                    }
                }
                double c = 1.0 / sqrt(1.0 + t * t), s = t * c;
                a[p * n + p] = app - t * apq;
                a[q * n + q] = aqq + t * apq;
                a[p * n + q] = a[q * n + p] = 0.0;
                for (int r = 0; r < n; r++) {
                    if (r == p || r == q) {
                        continue;
                    }
                    double arp = a[r * n + p], arq = a[r * n + q];
                    a[r * n + p] = a[p * n + r] = c * arp - s * arq;
                    a[r * n + q] = a[q * n + r] = s * arp + c * arq;
                }
                if (v != NULL) {
                    for (int r = 0; r < n; r++) {
                        double vrp = v[r * n + p], vrq = v[r * n + q];
                        v[r * n + p] = c * vrp - s * vrq;
                        v[r * n + q] = s * vrp + c * vrq;
                    }
                }
            }
        }
    }
    for (int i = 0; i < n; i++) {
        d[i] = a[i * n + i];
    }
}

/* Smallest and largest eigenvalue of the symmetric 3x3 m. */
static void eig3_range(const double *m, double *lo, double *hi)
{
    double a[9], d[3];
    memcpy(a, m, sizeof a);
    jacobi_eig(a, 3, d, NULL);
    *lo = fmin(d[0], fmin(d[1], d[2]));
    *hi = fmax(d[0], fmax(d[1], d[2]));
}

/* out = inverse of the 3x3 m (Gauss-Jordan, partial pivoting); -1 if m is exactly singular. */
static int inv3(const double *m, double *out)
{
    double a[3][6];
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            a[i][j] = m[3 * i + j];
            a[i][3 + j] = (i == j) ? 1.0 : 0.0;
        }
    }
    for (int col = 0; col < 3; col++) {
        int piv = col;
        for (int r = col + 1; r < 3; r++) {
            if (fabs(a[r][col]) > fabs(a[piv][col])) {
                piv = r;
            }
        }
        if (a[piv][col] == 0.0 || !isfinite(a[piv][col])) {
            return -1;
        }
        if (piv != col) {
            for (int j = 0; j < 6; j++) {
                double tmp = a[col][j];
                a[col][j] = a[piv][j];
                a[piv][j] = tmp;
            }
        }
        double p = a[col][col];
        for (int j = 0; j < 6; j++) {
            a[col][j] /= p;
        }
        for (int r = 0; r < 3; r++) {
            if (r == col) {
                continue;
            }
            double f = a[r][col];
            if (f != 0.0) {
                for (int j = 0; j < 6; j++) {
                    a[r][j] -= f * a[col][j];
                }
            }
        }
    }
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            out[3 * i + j] = a[i][3 + j];
        }
    }
    return 0;
}

/* out = x y (3x3; out may not alias x or y) */
static void mul3(const double *x, const double *y, double *out)
{
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            out[3 * i + j] = x[3 * i] * y[j] + x[3 * i + 1] * y[3 + j] + x[3 * i + 2] * y[6 + j];
        }
    }
}

/* out = x y^T (3x3) */
static void mul3_t(const double *x, const double *y, double *out)
{
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            out[3 * i + j] = x[3 * i] * y[3 * j] + x[3 * i + 1] * y[3 * j + 1]
                + x[3 * i + 2] * y[3 * j + 2];
        }
    }
}

/* m = (m + m^T) / 2 in place */
static void sym3(double *m)
{
    for (int i = 0; i < 3; i++) {
        for (int j = i + 1; j < 3; j++) {
            double s = 0.5 * (m[3 * i + j] + m[3 * j + i]);
            m[3 * i + j] = m[3 * j + i] = s;
        }
    }
}

/* ------------------------------------------------------------------------------------------ */
/* rotations: kernel_rotations.h (the formulas of core/rotations.py) */

/* C = sym(J_l(theta) P J_l(theta)^T), the alignment covariance of the left error of q_rel
 * (_exposure_inputs; left_jacobian: J_l = I + c1 [theta]x + c2 [theta]x^2, series below 1e-5).
 * theta = 0 gives J_l = I exactly, so an already mapped, symmetric P comes back unchanged. */
static void left_error_covariance(const double *theta, const double *p, double *c)
{
    double jl[9], tmp[9];
    left_jacobian(theta, jl);
    mul3(jl, p, tmp);
    mul3_t(tmp, jl, c);
    sym3(c);
}

/* the canonical unit quaternion of the rotation matrix r (matrix_to_quat: Shepperd) */
static void matrix_to_quat(const double *r, double *q)
{
    double tr = r[0] + r[4] + r[8];
    double cands[4] = {r[0], r[4], r[8], tr};
    int i = 0;
    for (int k = 1; k < 4; k++) {
        if (cands[k] > cands[i]) {
            i = k;                                          /* first of equals: np.argmax */
        }
    }
    if (i == 3) {
        double w = 0.5 * sqrt(1.0 + tr);
        q[0] = (r[7] - r[5]) / (4 * w);
        q[1] = (r[2] - r[6]) / (4 * w);
        q[2] = (r[3] - r[1]) / (4 * w);
        q[3] = w;
    } else {
        int j = (i + 1) % 3, k = (i + 2) % 3;
        double qi = 0.5 * sqrt(1.0 + r[4 * i] - r[4 * j] - r[4 * k]);
        q[i] = qi;
        q[j] = (r[3 * j + i] + r[3 * i + j]) / (4 * qi);
        q[k] = (r[3 * k + i] + r[3 * i + k]) / (4 * qi);
        q[3] = (r[3 * k + j] - r[3 * j + k]) / (4 * qi);
    }
    double nrm = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int c = 0; c < 4; c++) {
        q[c] /= nrm;
    }
    /* quat_canonical: w >= 0; for w == 0 the first non-zero of x, y, z > 0 */
    const int order[4] = {3, 0, 1, 2};
    for (int c = 0; c < 4; c++) {
        double v = q[order[c]];
        if (v != 0.0) {
            if (v < 0.0) {
                for (int e = 0; e < 4; e++) {
                    q[e] = -q[e];
                }
            }
            break;
        }
    }
}

/* A = argmin sum w |r - A b|^2 over rotations from the attitude profile B = sum w r b^T:
 * Davenport's q-method. With b -> r the standard problem's "reference -> body" map, the
 * optimal quaternion is the eigenvector of the largest eigenvalue of
 *     K = [[S - sigma I, z], [z^T, sigma]],  S = B + B^T,  sigma = tr B,
 *     z = (B23 - B32, B31 - B13, B12 - B21),
 * in Shuster's (passive) convention; A is its transpose, i.e. R of the conjugate here. */
static void wahba_q_method(const double *bm, double *a_out)
{
    double k[16], d[4], v[16];
    double sigma = bm[0] + bm[4] + bm[8];
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            k[4 * i + j] = bm[3 * i + j] + bm[3 * j + i] - (i == j ? sigma : 0.0);
        }
    }
    double z[3] = {bm[5] - bm[7], bm[6] - bm[2], bm[1] - bm[3]};
    for (int i = 0; i < 3; i++) {
        k[4 * i + 3] = k[12 + i] = z[i];
    }
    k[15] = sigma;
    jacobi_eig(k, 4, d, v);
    int best = 0;
    for (int i = 1; i < 4; i++) {
        if (d[i] > d[best]) {
            best = i;
        }
    }
    double q[4];
    double nrm = 0.0;
    for (int i = 0; i < 4; i++) {
        q[i] = v[4 * i + best];
        nrm += q[i] * q[i];
    }
    nrm = sqrt(nrm);
    /* the conjugate, normalised (Shuster's A(q) = R(q)^T) */
    q[0] = -q[0] / nrm;
    q[1] = -q[1] / nrm;
    q[2] = -q[2] / nrm;
    q[3] = q[3] / nrm;
    quat_to_matrix(q, a_out);
}

/* ------------------------------------------------------------------------------------------ */
/* the exposure */

/* What one call knows: the inputs (n stars of T trackers, tracker t owning rows
 * start[t]:start[t+1]) and the per-star / per-tracker work space prepared once. */
typedef struct {
    Py_ssize_t n, n_trackers;
    const double *catalog;          /* (n, 3) r_i, icrf */
    const long long *start;         /* (T + 1,) */
    double *c_align;                /* (T, 3, 3) C_t */
    double *body;                   /* (n, 3) b_i = R_t b~_i */
    double *sig_ref;                /* (n, 3, 3) R_t Sigma_i R_t^T */
    double *weight;                 /* (n,) w_i = 2 / tr Sigma_i */
    double *m_t;                    /* (T, 3, 3) M_t */
    double *k_t;                    /* (T, 3, 3) K_t */
    int *c_nonzero;                 /* (T,) C_t != 0 */
    int any_c;                      /* some C_t != 0 */
} att_problem;

/* one solution (AttitudeSolution) */
typedef struct {
    double q[4];
    double cov[9], cov_stars[9], cov_align[9];
    long long iterations;
} att_solution;

/* _PreparedTrackers.build: C_t; b_i, Sigma_i (tangent_covariances) in <ref> axes, w_i. */
static void prepare(att_problem *p, const double *measured, const double *q_rel,
                    const double *theta, const double *cov, const double *sigma,
                    const long long *model)
{
    for (Py_ssize_t t = 0; t < p->n_trackers; t++) {
        left_error_covariance(theta + 3 * t, cov + 9 * t, p->c_align + 9 * t);
        double rot[9];
        quat_to_matrix(q_rel + 4 * t, rot);
        for (long long i = p->start[t]; i < p->start[t + 1]; i++) {
            const double *u = measured + 3 * i;
            double *b = p->body + 3 * i;
            for (int j = 0; j < 3; j++) {                   /* b = R b~ */
                b[j] = u[0] * rot[3 * j] + u[1] * rot[3 * j + 1] + u[2] * rot[3 * j + 2];
            }
            /* tangent_factors: e_beta, e_alpha (x sin beta for polar_angles), times sigma */
            double x = u[0], y = u[1], z = u[2];
            double rho = hypot(x, y);                      /* sin beta */
            int on_axis = rho < 1e-15;
            double ca = on_axis ? 1.0 : x / rho, sa = on_axis ? 0.0 : y / rho;
            double f[3][2] = {{ca * z, -sa}, {sa * z, ca}, {-rho, 0.0}};
            for (int j = 0; j < 3; j++) {
                if (model[t] == 1) {
                    f[j][1] *= rho;
                }
                f[j][0] *= sigma[t];
                f[j][1] *= sigma[t];
            }
            double sig[9], tmp[9];
            for (int j = 0; j < 3; j++) {                   /* Sigma = L L^T (tracker frame) */
                for (int k = 0; k < 3; k++) {
                    sig[3 * j + k] = f[j][0] * f[k][0] + f[j][1] * f[k][1];
                }
            }
            p->weight[i] = 2.0 / (sig[0] + sig[4] + sig[8]);   /* w = 2 / tr Sigma */
            mul3(rot, sig, tmp);                                /* R Sigma R^T */
            mul3_t(tmp, rot, p->sig_ref + 9 * i);
        }
        const double *c = p->c_align + 9 * t;
        p->c_nonzero[t] = 0;
        for (int j = 0; j < 9; j++) {
            if (c[j] != 0.0) {
                p->c_nonzero[t] = 1;
            }
        }
        p->any_c |= p->c_nonzero[t];
    }
}

/* _PreparedTrackers.solve: the solution from the stars with keep[i] != 0. */
static int solve(att_problem *p, const long long *keep, int weight_alignment,
                 const att_const *k_, att_solution *sol)
{
    const Py_ssize_t n_tr = p->n_trackers;
    /* at least two non-parallel stars: lambda_min(n_used I - sum b b^T) >= MIN_SPREAD */
    double spread[9] = {0.0};
    long long n_used = 0;
    for (Py_ssize_t i = 0; i < p->n; i++) {
        if (!keep[i]) {
            continue;
        }
        const double *b = p->body + 3 * i;
        for (int j = 0; j < 3; j++) {
            for (int k = 0; k < 3; k++) {
                spread[3 * j + k] -= b[j] * b[k];
            }
        }
        n_used++;
    }
    if (n_used < 2) {
        return ATT_TOO_FEW_STARS;
    }
    for (int j = 0; j < 3; j++) {
        spread[4 * j] += (double)n_used;
    }
    double lo, hi;
    eig3_range(spread, &lo, &hi);
    if (lo < k_->min_spread) {
        return ATT_TOO_FEW_STARS;
    }
    int aligned = weight_alignment && p->any_c;
    /* Wahba start: w0 = w / (1 + w tr C_t) when aligned; B = sum w0 r b^T */
    double bm[9] = {0.0};
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        const double *c = p->c_align + 9 * t;
        double tr_c = c[0] + c[4] + c[8];
        for (long long i = p->start[t]; i < p->start[t + 1]; i++) {
            if (!keep[i]) {
                continue;
            }
            double w0 = aligned ? p->weight[i] / (1.0 + p->weight[i] * tr_c) : p->weight[i];
            const double *r = p->catalog + 3 * i, *b = p->body + 3 * i;
            for (int j = 0; j < 3; j++) {
                for (int k = 0; k < 3; k++) {
                    bm[3 * j + k] += w0 * r[j] * b[k];
                }
            }
        }
    }
    double a[9];
    wahba_q_method(bm, a);
    /* M_t = (sum w) I - sum w b b^T;  K_t = (I + M_t C_t)^-1 (I when C_t = 0);  Lambda */
    double lam[9] = {0.0};
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        double *m = p->m_t + 9 * t, *kt = p->k_t + 9 * t, sw = 0.0;
        memset(m, 0, 9 * sizeof(double));
        for (long long i = p->start[t]; i < p->start[t + 1]; i++) {
            if (!keep[i]) {
                continue;
            }
            const double *b = p->body + 3 * i;
            double w = p->weight[i];
            for (int j = 0; j < 3; j++) {
                for (int k = 0; k < 3; k++) {
                    m[3 * j + k] += w * b[j] * b[k];
                }
            }
            sw += w;
        }
        for (int j = 0; j < 9; j++) {
            m[j] = ((j % 4 == 0) ? sw : 0.0) - m[j];
        }
        if (aligned && p->c_nonzero[t]) {
            double imc[9];
            mul3(m, p->c_align + 9 * t, imc);
            for (int j = 0; j < 3; j++) {
                imc[4 * j] += 1.0;
            }
            if (inv3(imc, kt) != 0) {
                return ATT_SINGULAR;
            }
            double km[9];
            mul3(kt, m, km);
            for (int j = 0; j < 9; j++) {
                lam[j] += km[j];
            }
        } else {
            memset(kt, 0, 9 * sizeof(double));
            kt[0] = kt[4] = kt[8] = 1.0;
            for (int j = 0; j < 9; j++) {
                lam[j] += m[j];
            }
        }
    }
    sym3(lam);
    double lam_inv[9];
    if (inv3(lam, lam_inv) != 0) {
        return ATT_SINGULAR;
    }
    /* Gauss-Newton: d = b - A^T r;  g_t = -sum w b x d;  phi = Lambda^-1 sum K_t g_t */
    sol->iterations = 0;
    while (aligned) {
        double rhs[3] = {0.0, 0.0, 0.0};
        for (Py_ssize_t t = 0; t < n_tr; t++) {
            double g[3] = {0.0, 0.0, 0.0};
            for (long long i = p->start[t]; i < p->start[t + 1]; i++) {
                if (!keep[i]) {
                    continue;
                }
                const double *b = p->body + 3 * i, *r = p->catalog + 3 * i;
                double w = p->weight[i], d[3];
                for (int j = 0; j < 3; j++) {
                    d[j] = b[j] - (r[0] * a[j] + r[1] * a[3 + j] + r[2] * a[6 + j]);
                }
                g[0] -= w * (b[1] * d[2] - b[2] * d[1]);
                g[1] -= w * (b[2] * d[0] - b[0] * d[2]);
                g[2] -= w * (b[0] * d[1] - b[1] * d[0]);
            }
            const double *kt = p->k_t + 9 * t;
            for (int j = 0; j < 3; j++) {
                rhs[j] += kt[3 * j] * g[0] + kt[3 * j + 1] * g[1] + kt[3 * j + 2] * g[2];
            }
        }
        double phi[3], ex[9], an[9];
        for (int j = 0; j < 3; j++) {
            phi[j] = lam_inv[3 * j] * rhs[0] + lam_inv[3 * j + 1] * rhs[1]
                + lam_inv[3 * j + 2] * rhs[2];
        }
        rotvec_to_matrix(phi, ex);                          /* A <- A Exp(phi) */
        mul3(a, ex, an);
        memcpy(a, an, sizeof a);
        sol->iterations++;
        if (sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]) < k_->converged_rad
                || sol->iterations >= k_->max_iter) {
            break;
        }
    }
    /* sandwich: Lambda^-1 [sum K_t (S_t + M_t C_t M_t) K_t^T] Lambda^-1,
     * S_t = sum w^2 [b]x^T (R Sigma R^T) [b]x */
    double s_sum[9] = {0.0}, a_sum[9] = {0.0};
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        double s[9] = {0.0};
        for (long long i = p->start[t]; i < p->start[t + 1]; i++) {
            if (!keep[i]) {
                continue;
            }
            const double *b = p->body + 3 * i, *sg = p->sig_ref + 9 * i;
            double w2 = p->weight[i] * p->weight[i];
            double bx[9] = {0.0, -b[2], b[1], b[2], 0.0, -b[0], -b[1], b[0], 0.0};
            double tmp[9], x[9];
            mul3(sg, bx, tmp);                              /* Sigma [b]x */
            for (int j = 0; j < 3; j++) {                   /* [b]x^T (Sigma [b]x) */
                for (int k = 0; k < 3; k++) {
                    x[3 * j + k] = bx[j] * tmp[k] + bx[3 + j] * tmp[3 + k]
                        + bx[6 + j] * tmp[6 + k];
                }
            }
            for (int j = 0; j < 9; j++) {
                s[j] += w2 * x[j];
            }
        }
        const double *kt = p->k_t + 9 * t, *m = p->m_t + 9 * t;
        double tmp[9], ks[9];
        mul3(kt, s, tmp);                                   /* K_t S_t K_t^T */
        mul3_t(tmp, kt, ks);
        for (int j = 0; j < 9; j++) {
            s_sum[j] += ks[j];
        }
        if (p->c_nonzero[t]) {                              /* K_t M_t C_t M_t K_t^T */
            double km[9], kmc[9], kmcm[9], term[9];
            mul3(kt, m, km);
            mul3(km, p->c_align + 9 * t, kmc);
            mul3(kmc, m, kmcm);
            mul3_t(kmcm, kt, term);
            for (int j = 0; j < 9; j++) {
                a_sum[j] += term[j];
            }
        }
    }
    double tmp[9];
    mul3(lam_inv, s_sum, tmp);
    mul3(tmp, lam_inv, sol->cov_stars);
    sym3(sol->cov_stars);
    mul3(lam_inv, a_sum, tmp);
    mul3(tmp, lam_inv, sol->cov_align);
    sym3(sol->cov_align);
    for (int j = 0; j < 9; j++) {
        sol->cov[j] = sol->cov_stars[j] + sol->cov_align[j];
    }
    sym3(sol->cov);
    matrix_to_quat(a, sol->q);
    return ATT_OK;
}

/* fuse_exposure's outlier screen: drop the worst star beyond its gate, solve again, until none
 * is; keep[] is updated in place. */
static int screen(att_problem *p, long long *keep, const double *bound, int weight_alignment,
                  const att_const *k_, att_solution *sol, long long *n_rejected)
{
    double lam_align[64];
    double *lam_t = p->n_trackers <= 64 ? lam_align : malloc(p->n_trackers * sizeof(double));
    if (lam_t == NULL) {
        return -1;
    }
    for (Py_ssize_t t = 0; t < p->n_trackers; t++) {
        double lo;
        eig3_range(p->c_align + 9 * t, &lo, &lam_t[t]);
    }
    int status = ATT_OK;
    *n_rejected = 0;
    for (;;) {
        double a[9], lo, lam_fused;
        quat_to_matrix(sol->q, a);
        eig3_range(sol->cov, &lo, &lam_fused);
        Py_ssize_t worst = -1;
        double worst_excess = 0.0;
        for (Py_ssize_t t = 0; t < p->n_trackers; t++) {
            double gate = bound[t] + k_->gate_sigma * sqrt(lam_t[t] + lam_fused);
            for (long long i = p->start[t]; i < p->start[t + 1]; i++) {
                if (!keep[i]) {
                    continue;
                }
                const double *b = p->body + 3 * i, *r = p->catalog + 3 * i;
                double cosang = 0.0;
                for (int j = 0; j < 3; j++) {               /* b . (A^T r) */
                    cosang += b[j] * (r[0] * a[j] + r[1] * a[3 + j] + r[2] * a[6 + j]);
                }
                cosang = fmin(fmax(cosang, -1.0), 1.0);
                double excess = acos(cosang) - gate;
                if (excess > worst_excess) {                /* strictly: the first of equals */
                    worst = (Py_ssize_t)i;
                    worst_excess = excess;
                }
            }
        }
        if (worst < 0) {
            break;
        }
        keep[worst] = 0;
        (*n_rejected)++;
        status = solve(p, keep, weight_alignment, k_, sol);
        if (status != ATT_OK) {
            break;
        }
    }
    if (lam_t != lam_align) {
        free(lam_t);
    }
    return status;
}

/* The inputs of one exposure as the solution takes them: n stars of T trackers stacked in
 * tracker order (tracker t owns rows start[t]:start[t+1]) and the per-tracker arrays. */
typedef struct {
    Py_ssize_t n, n_trackers;
    const double *measured, *catalog;   /* (n, 3) b~_i, r_i */
    const long long *start;             /* (T + 1,) */
    const double *q_rel, *theta, *cov;  /* (T, 4), (T, 3), (T, 3, 3) */
    const double *sigma, *bound;        /* (T,) */
    const long long *model;             /* (T,) 0 isotropic, 1 polar_angles */
} att_inputs;

/* fuse_exposure's solution and outlier screen of `in` (keep (n,) in/out, 0/1): the status
 * (ATT_*), or -1 out of memory. The work space is one block per call, freed on every path. */
static int fuse_inputs(const att_inputs *in, int weight_alignment, int reject_outliers,
                       const att_const *k_, long long *keep, att_solution *sol,
                       long long *n_rejected)
{
    const Py_ssize_t n = in->n, n_tr = in->n_trackers;
    /* body (3n), sig_ref (9n), weight (n), M_t, K_t, C_t (9T each) */
    double *work = malloc((size_t)(13 * n + 27 * n_tr + 1) * sizeof(double));
    int *c_nonzero = malloc((size_t)(n_tr + 1) * sizeof(int));
    if (work == NULL || c_nonzero == NULL) {
        free(work);
        free(c_nonzero);
        return -1;
    }
    att_problem p = {n, n_tr, in->catalog, in->start, work + 13 * n + 18 * n_tr, work,
                     work + 3 * n, work + 12 * n, work + 13 * n, work + 13 * n + 9 * n_tr,
                     c_nonzero, 0};
    *n_rejected = 0;
    prepare(&p, in->measured, in->q_rel, in->theta, in->cov, in->sigma, in->model);
    int status = solve(&p, keep, weight_alignment, k_, sol);
    if (status == ATT_OK && reject_outliers) {
        status = screen(&p, keep, in->bound, weight_alignment, k_, sol, n_rejected);
    }
    free(work);
    free(c_nonzero);
    return status;
}

/* the arguments of fuse(), in order (weight_alignment, reject_outliers follow "bound") */
enum {
    A_MEASURED, A_CATALOG, A_START, A_Q_REL, A_THETA, A_COV, A_SIGMA, A_MODEL, A_BOUND,
    A_CONSTANTS, A_KEEP, A_USED, A_Q_OUT, A_COV_OUT, A_COV_STARS_OUT, A_COV_ALIGN_OUT, N_ARGS
};

static PyObject *fuse(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *obj[N_ARGS];
    int weight_alignment, reject_outliers;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOppOOOOOOO", &obj[0], &obj[1], &obj[2], &obj[3],
                          &obj[4], &obj[5], &obj[6], &obj[7], &obj[8], &weight_alignment,
                          &reject_outliers, &obj[9], &obj[10], &obj[11], &obj[12], &obj[13],
                          &obj[14], &obj[15])) {
        return NULL;
    }
    sta_buffer buf[N_ARGS];
    for (int i = 0; i < N_ARGS; i++) {
        buf[i].held = 0;
    }
    PyObject *result = NULL;
    Py_ssize_t sh_meas[2] = {-1, 3}, sh_start[1] = {-1};
    if (sta_get_f64(obj[A_MEASURED], &buf[A_MEASURED], "measured", 2, sh_meas, 0) != 0
            || sta_get_i64(obj[A_START], &buf[A_START], "start", 1, sh_start, 0) != 0) {
        goto done;
    }
    Py_ssize_t n = sh_meas[0], n_tr = sh_start[0] - 1;
    if (n_tr < 1) {
        PyErr_SetString(PyExc_ValueError, "start must have at least 2 entries");
        goto done;
    }
    Py_ssize_t sh_cat[2] = {n, 3}, sh_q[2] = {n_tr, 4}, sh_th[2] = {n_tr, 3};
    Py_ssize_t sh_c[3] = {n_tr, 3, 3}, sh_t1[1] = {n_tr}, sh_t2[1] = {n_tr}, sh_t3[1] = {n_tr};
    Py_ssize_t sh_t4[1] = {n_tr}, sh_const[1] = {4}, sh_keep[1] = {n}, sh_4[1] = {4};
    Py_ssize_t sh_33a[2] = {3, 3}, sh_33b[2] = {3, 3}, sh_33c[2] = {3, 3};
    if (sta_get_f64(obj[A_CATALOG], &buf[A_CATALOG], "catalog", 2, sh_cat, 0) != 0
            || sta_get_f64(obj[A_Q_REL], &buf[A_Q_REL], "q_rel", 2, sh_q, 0) != 0
            || sta_get_f64(obj[A_THETA], &buf[A_THETA], "theta", 2, sh_th, 0) != 0
            || sta_get_f64(obj[A_COV], &buf[A_COV], "cov", 3, sh_c, 0) != 0
            || sta_get_f64(obj[A_SIGMA], &buf[A_SIGMA], "sigma", 1, sh_t1, 0) != 0
            || sta_get_i64(obj[A_MODEL], &buf[A_MODEL], "model", 1, sh_t2, 0) != 0
            || sta_get_f64(obj[A_BOUND], &buf[A_BOUND], "bound", 1, sh_t3, 0) != 0
            || sta_get_f64(obj[A_CONSTANTS], &buf[A_CONSTANTS], "constants", 1, sh_const,
                           0) != 0
            || sta_get_i64(obj[A_KEEP], &buf[A_KEEP], "keep", 1, sh_keep, 1) != 0
            || sta_get_i64(obj[A_USED], &buf[A_USED], "used", 1, sh_t4, 1) != 0
            || sta_get_f64(obj[A_Q_OUT], &buf[A_Q_OUT], "q_out", 1, sh_4, 1) != 0
            || sta_get_f64(obj[A_COV_OUT], &buf[A_COV_OUT], "cov_out", 2, sh_33a, 1) != 0
            || sta_get_f64(obj[A_COV_STARS_OUT], &buf[A_COV_STARS_OUT], "cov_stars_out", 2,
                           sh_33b, 1) != 0
            || sta_get_f64(obj[A_COV_ALIGN_OUT], &buf[A_COV_ALIGN_OUT], "cov_align_out", 2,
                           sh_33c, 1) != 0) {
        goto done;
    }
    {
        static const char *const names[N_ARGS] = {
            "measured", "catalog", "start", "q_rel", "theta", "cov", "sigma", "model", "bound",
            "constants", "keep", "used", "q_out", "cov_out", "cov_stars_out", "cov_align_out"};
        static const unsigned char outputs[N_ARGS] = {
            [A_KEEP] = 1, [A_USED] = 1, [A_Q_OUT] = 1, [A_COV_OUT] = 1, [A_COV_STARS_OUT] = 1,
            [A_COV_ALIGN_OUT] = 1};
        /* `used` is filled by start's rows of `keep`: neither may be a view of `start` */
        if (sta_outputs_disjoint(buf, outputs, names, N_ARGS, "fuse") != 0) {
            goto done;
        }
    }
    const long long *start = STA_I64(buf[A_START]);
    if (start[0] != 0 || start[n_tr] != n) {
        PyErr_SetString(PyExc_ValueError, "start must run from 0 to the number of stars");
        goto done;
    }
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        if (start[t + 1] < start[t]) {
            PyErr_SetString(PyExc_ValueError, "start must be non-decreasing");
            goto done;
        }
    }
    const long long *model = STA_I64(buf[A_MODEL]);
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        if (model[t] != 0 && model[t] != 1) {
            PyErr_SetString(PyExc_ValueError, "model must be 0 (isotropic) or 1 (polar_angles)");
            goto done;
        }
    }
    const double *cst = STA_F64(buf[A_CONSTANTS]);
    if (!(cst[3] >= 1.0 && cst[3] <= 1000.0)) {
        PyErr_SetString(PyExc_ValueError, "constants[3] (MAX_ITERATIONS) must be in [1, 1000]");
        goto done;
    }
    att_const k_ = {cst[0], cst[1], cst[2], (long long)cst[3]};
    long long *keep = STA_I64(buf[A_KEEP]);
    for (Py_ssize_t i = 0; i < n; i++) {
        if (keep[i] != 0 && keep[i] != 1) {
            PyErr_SetString(PyExc_ValueError, "keep must hold 0 or 1");
            goto done;
        }
    }
    att_inputs in = {n, n_tr, STA_F64(buf[A_MEASURED]), STA_F64(buf[A_CATALOG]), start,
                     STA_F64(buf[A_Q_REL]), STA_F64(buf[A_THETA]), STA_F64(buf[A_COV]),
                     STA_F64(buf[A_SIGMA]), STA_F64(buf[A_BOUND]), model};
    att_solution sol;
    long long n_rejected = 0;
    int status;
    /* with the GIL held: the arithmetic reads the caller's buffers (start, keep), which
     * another thread could change while it ran, after their checks (a few µs: nothing gained) */
    status = fuse_inputs(&in, weight_alignment, reject_outliers, &k_, keep, &sol, &n_rejected);
    if (status < 0) {
        PyErr_NoMemory();
        goto done;
    }
    long long *used = STA_I64(buf[A_USED]);
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        used[t] = 0;
        for (long long i = start[t]; i < start[t + 1]; i++) {
            used[t] += keep[i];
        }
    }
    if (status == ATT_OK) {
        memcpy(STA_F64(buf[A_Q_OUT]), sol.q, 4 * sizeof(double));
        memcpy(STA_F64(buf[A_COV_OUT]), sol.cov, 9 * sizeof(double));
        memcpy(STA_F64(buf[A_COV_STARS_OUT]), sol.cov_stars, 9 * sizeof(double));
        memcpy(STA_F64(buf[A_COV_ALIGN_OUT]), sol.cov_align, 9 * sizeof(double));
    }
    result = Py_BuildValue("iLL", status, status == ATT_OK ? sol.iterations : 0LL, n_rejected);
done:
    for (int i = 0; i < N_ARGS; i++) {
        sta_release(&buf[i]);
    }
    return result;
}

/* ------------------------------------------------------------------------------------------ */
/* fuse_matched: the engine's call, on the objects and arrays as the engine holds them */

/* status of fuse_matched when its inputs are not as it takes them -- not T exposures and
 * T - 1 estimates for the T names, or an array not C-contiguous float64 of its shape (nothing
 * computed; the caller's general route then stacks and converts them, or raises) */
enum { ATT_NOT_TAKEN = 3 };

/* attribute names read by fuse_matched (interned once at import, never changed) */
static PyObject *s_stars, *s_measured_unit, *s_catalog_unit;

/* Take `obj` as a C-contiguous float64 array of `ndim` dimensions and `shape` (entries < 0
 * free, written back), as sta_get_f64, but a mismatch is no error: 0 taken, 1 not (no
 * exception left set). */
static int take_f64(PyObject *obj, sta_buffer *b, int ndim, Py_ssize_t *shape)
{
    if (sta_get_f64(obj, b, "array", ndim, shape, 0) != 0) {
        PyErr_Clear();
        return 1;
    }
    return 0;
}

/* The star arrays of one TrackerExposure `e` (e.stars.measured_unit, .catalog_unit, (m, 3)
 * float64 C-contiguous, one m) into *meas, *cat: 0 taken, 1 not (nothing held), -1 an error
 * set (no such attribute). */
static int take_stars(PyObject *e, sta_buffer *meas, sta_buffer *cat)
{
    PyObject *stars = PyObject_GetAttr(e, s_stars);
    if (stars == NULL) {
        return -1;
    }
    PyObject *mu = PyObject_GetAttr(stars, s_measured_unit);
    PyObject *cu = mu != NULL ? PyObject_GetAttr(stars, s_catalog_unit) : NULL;
    Py_DECREF(stars);
    int status = -1;
    if (cu != NULL) {                      /* (the buffers keep the arrays alive) */
        Py_ssize_t sh_m[2] = {-1, 3};
        status = take_f64(mu, meas, 2, sh_m);
        if (status == 0) {
            Py_ssize_t sh_c[2] = {sh_m[0], 3};
            status = take_f64(cu, cat, 2, sh_c);
            if (status != 0) {
                sta_release(meas);
            }
        }
    }
    Py_XDECREF(mu);
    Py_XDECREF(cu);
    return status;
}

/* The outcome of fuse_matched: (status, stars_used, stars_rejected), the dicts by tracker
 * name (`names`, a fast sequence of T), rejected = m_t - used_t. */
static PyObject *matched_result(int status, PyObject *names, Py_ssize_t n_tr,
                                const long long *start, const long long *used)
{
    PyObject *d_used = PyDict_New(), *d_rej = PyDict_New();
    if (d_used == NULL || d_rej == NULL) {
        goto fail;
    }
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        PyObject *name = PySequence_Fast_GET_ITEM(names, t);
        PyObject *u = PyLong_FromLongLong(used[t]);
        PyObject *r = PyLong_FromLongLong(start[t + 1] - start[t] - used[t]);
        int bad = u == NULL || r == NULL || PyDict_SetItem(d_used, name, u) != 0
            || PyDict_SetItem(d_rej, name, r) != 0;
        Py_XDECREF(u);
        Py_XDECREF(r);
        if (bad) {
            goto fail;
        }
    }
    return Py_BuildValue("iNN", status, d_used, d_rej);
fail:
    Py_XDECREF(d_used);
    Py_XDECREF(d_rej);
    return NULL;
}

/* the arguments of fuse_matched(), in order */
enum { F_EXPOSURES, F_ESTIMATES, F_PARAMS, F_NAMES, F_Q_OUT, F_COV_OUT, F_NARGS };

static PyObject *fuse_matched(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != F_NARGS) {
        PyErr_Format(PyExc_TypeError, "fuse_matched takes %d arguments, got %zd", F_NARGS,
                     nargs);
        return NULL;
    }
    PyObject *result = NULL, *exps = NULL, *ests = NULL, *names = NULL;
    sta_buffer b_params, b_q, b_cov, *bufs = NULL;
    b_params.held = b_q.held = b_cov.held = 0;
    Py_ssize_t n_bufs = 0;                                  /* entries of bufs */
    double *dwork = NULL;
    long long *iwork = NULL;
    exps = PySequence_Fast(args[F_EXPOSURES], "exposures must be a sequence");
    ests = PySequence_Fast(args[F_ESTIMATES], "estimates must be a sequence");
    names = PySequence_Fast(args[F_NAMES], "names must be a sequence");
    if (exps == NULL || ests == NULL || names == NULL) {
        goto done;
    }
    const Py_ssize_t n_tr = PySequence_Fast_GET_SIZE(names);
    if (n_tr < 1) {
        PyErr_SetString(PyExc_ValueError, "expected at least one tracker name");
        goto done;
    }
    if (PySequence_Fast_GET_SIZE(exps) != n_tr || PySequence_Fast_GET_SIZE(ests) != n_tr - 1) {
        /* not this call's: the caller's general route raises its errors */
        result = Py_BuildValue("iOO", ATT_NOT_TAKEN, Py_None, Py_None);
        goto done;
    }
    Py_ssize_t sh_params[1] = {4 + 3 * n_tr}, sh_q[1] = {4}, sh_cov[2] = {3, 3};
    if (sta_get_f64(args[F_PARAMS], &b_params, "params", 1, sh_params, 0) != 0
            || sta_get_f64(args[F_Q_OUT], &b_q, "q_out", 1, sh_q, 1) != 0
            || sta_get_f64(args[F_COV_OUT], &b_cov, "cov_out", 2, sh_cov, 1) != 0) {
        goto done;
    }
    {
        /* the outputs apart from the parameters and each other (the stars and estimates are
         * copied before any work, so an output sharing their memory changes nothing read) */
        const sta_buffer taken[3] = {b_params, b_q, b_cov};
        static const char *const names3[3] = {"params", "q_out", "cov_out"};
        static const unsigned char outputs3[3] = {0, 1, 1};
        if (sta_outputs_disjoint(taken, outputs3, names3, 3, "fuse_matched") != 0) {
            goto done;
        }
    }
    /* params: the constants (4, as fuse's), sigma (T), bound (T), model code (T) */
    const double *prm = STA_F64(b_params);
    if (!(prm[3] >= 1.0 && prm[3] <= 1000.0)) {
        PyErr_SetString(PyExc_ValueError, "params[3] (MAX_ITERATIONS) must be in [1, 1000]");
        goto done;
    }
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        double code = prm[4 + 2 * n_tr + t];
        if (code != 0.0 && code != 1.0) {
            PyErr_SetString(PyExc_ValueError, "model codes must be 0 (isotropic) or 1 "
                            "(polar_angles)");
            goto done;
        }
    }
    att_const k_ = {prm[0], prm[1], prm[2], (long long)prm[3]};
    /* the buffers: measured and catalog stars of every tracker, then q_rel, theta, P of
     * every estimate; any one not a C-contiguous float64 of its shape: ATT_NOT_TAKEN */
    n_bufs = 5 * n_tr - 3;
    bufs = malloc((size_t)n_bufs * sizeof(sta_buffer));
    if (bufs == NULL) {
        n_bufs = 0;
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i < n_bufs; i++) {
        bufs[i].held = 0;
    }
    sta_buffer *b_meas = bufs, *b_cat = bufs + n_tr, *b_est = bufs + 2 * n_tr;
    int not_taken = 0;
    Py_ssize_t n = 0;
    for (Py_ssize_t t = 0; t < n_tr && !not_taken; t++) {
        not_taken = take_stars(PySequence_Fast_GET_ITEM(exps, t), &b_meas[t], &b_cat[t]);
        if (not_taken < 0) {
            goto done;
        }
        n += not_taken ? 0 : b_meas[t].view.shape[0];
    }
    for (Py_ssize_t e = 0; e < n_tr - 1 && !not_taken; e++) {
        PyObject *est = PySequence_Fast_GET_ITEM(ests, e);
        if (!PyTuple_Check(est) || PyTuple_GET_SIZE(est) != 3) {
            PyErr_SetString(PyExc_ValueError, "each estimate must be a tuple (q_rel, theta, P)");
            goto done;
        }
        Py_ssize_t sh_qr[1] = {4}, sh_th[1] = {3}, sh_p[2] = {3, 3};
        not_taken = take_f64(PyTuple_GET_ITEM(est, 0), &b_est[3 * e], 1, sh_qr)
            || take_f64(PyTuple_GET_ITEM(est, 1), &b_est[3 * e + 1], 1, sh_th)
            || take_f64(PyTuple_GET_ITEM(est, 2), &b_est[3 * e + 2], 2, sh_p);
    }
    if (not_taken) {
        result = Py_BuildValue("iOO", ATT_NOT_TAKEN, Py_None, Py_None);
        goto done;
    }
    /* fuse()'s stacked inputs: stars (3n + 3n), q_rel (4T), theta (3T), C (9T); start
     * (T + 1), keep (n), model (T), used (T) */
    dwork = malloc((size_t)(6 * n + 16 * n_tr) * sizeof(double));
    iwork = malloc((size_t)(n + 3 * n_tr + 1) * sizeof(long long));
    if (dwork == NULL || iwork == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    double *measured = dwork, *catalog = dwork + 3 * n, *q_rel = dwork + 6 * n;
    double *theta = q_rel + 4 * n_tr, *cov = theta + 3 * n_tr;
    long long *start = iwork, *keep = iwork + n_tr + 1, *model = keep + n, *used = model + n_tr;
    start[0] = 0;
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        Py_ssize_t m = b_meas[t].view.shape[0];
        start[t + 1] = start[t] + m;
        memcpy(measured + 3 * start[t], b_meas[t].view.buf, (size_t)(3 * m) * sizeof(double));
        memcpy(catalog + 3 * start[t], b_cat[t].view.buf, (size_t)(3 * m) * sizeof(double));
        model[t] = (long long)prm[4 + 2 * n_tr + t];
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        keep[i] = 1;                                        /* every star kept to begin with */
    }
    /* tracker 0, the reference: q = 1, theta = 0, C = 0 */
    memset(q_rel, 0, 4 * sizeof(double));
    q_rel[3] = 1.0;
    memset(theta, 0, 3 * sizeof(double));
    memset(cov, 0, 9 * sizeof(double));
    for (Py_ssize_t e = 0; e < n_tr - 1; e++) {
        const Py_ssize_t t = e + 1;
        memcpy(q_rel + 4 * t, b_est[3 * e].view.buf, 4 * sizeof(double));
        memcpy(theta + 3 * t, b_est[3 * e + 1].view.buf, 3 * sizeof(double));
        /* estimate_covariance_rad2's _sym: s = P + P^T; s *= 0.5 (the same operations) */
        const double *p = STA_F64(b_est[3 * e + 2]);
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j < 3; j++) {
                cov[9 * t + 3 * i + j] = (p[3 * i + j] + p[3 * j + i]) * 0.5;
            }
        }
    }
    for (Py_ssize_t i = 0; i < n_bufs; i++) {               /* all read: copied above */
        sta_release(&bufs[i]);
    }
    att_inputs in = {n, n_tr, measured, catalog, start, q_rel, theta, cov, prm + 4,
                     prm + 4 + n_tr, model};
    att_solution sol;
    long long n_rejected = 0;
    int status;
    /* with the GIL held, as fuse (the parameters are the caller's buffer) */
    status = fuse_inputs(&in, 1, 1, &k_, keep, &sol, &n_rejected);
    if (status < 0) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t t = 0; t < n_tr; t++) {
        used[t] = 0;
        for (long long i = start[t]; i < start[t + 1]; i++) {
            used[t] += keep[i];
        }
    }
    if (status == ATT_OK) {
        memcpy(STA_F64(b_q), sol.q, 4 * sizeof(double));
        memcpy(STA_F64(b_cov), sol.cov, 9 * sizeof(double));
    }
    result = matched_result(status, names, n_tr, start, used);
done:
    for (Py_ssize_t i = 0; i < n_bufs; i++) {
        sta_release(&bufs[i]);
    }
    free(bufs);
    free(dwork);
    free(iwork);
    sta_release(&b_params);
    sta_release(&b_q);
    sta_release(&b_cov);
    Py_XDECREF(exps);
    Py_XDECREF(ests);
    Py_XDECREF(names);
    return result;
}

static PyMethodDef methods[] = {
    {"fuse", fuse, METH_VARARGS,
     "fuse(measured (n,3), catalog (n,3), start (T+1,) int64, q_rel (T,4), theta (T,3),\n"
     "     cov (T,3,3), sigma (T,), model (T,) int64 (0 isotropic, 1 polar_angles),\n"
     "     bound (T,), weight_alignment, reject_outliers, constants (4,) [MIN_SPREAD,\n"
     "     OUTLIER_GATE_SIGMA, CONVERGED_RAD, MAX_ITERATIONS], keep (n,) int64 in/out,\n"
     "     used (T,) int64 out, q_out (4,), cov_out (3,3), cov_stars_out (3,3),\n"
     "     cov_align_out (3,3)) -> (status, iterations, n_rejected)\n"
     "C_t = sym(J_l(theta_t) cov_t J_l(theta_t)^T) (theta = 0: cov_t as it is).\n"
     "status 0: solved; 1: fewer than two non-parallel stars; 2: a singular 3x3 matrix.\n"
     "The fused attitude of one exposure with its outlier screen (core/attitude.py)."},
    {"fuse_matched", (PyCFunction)(void (*)(void))fuse_matched, METH_FASTCALL,
     "fuse_matched(exposures [T TrackerExposure: .stars.measured_unit, .stars.catalog_unit\n"
     "             (m_t,3)], estimates [T-1 tuples (q_rel (4,), theta (3,), P (3,3))],\n"
     "             params (4+3T,) [constants as fuse's, sigma (T,), bound (T,),\n"
     "             model code (T,)], names [T], q_out (4,), cov_out (3,3))\n"
     "    -> (status, stars_used {name: int}, stars_rejected {name: int})\n"
     "fuse() with weight_alignment and reject_outliers on, tracker 0 the reference (q = 1,\n"
     "theta = 0, P = 0), the stars stacked and each P symmetrised ((P + P^T) * 0.5) here.\n"
     "status 0, 1, 2 as fuse's; 3: not T exposures and T - 1 estimates, or some array not\n"
     "C-contiguous float64 of its shape (nothing computed; the dicts are None)."},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_attitude_c",
    "Compiled fused attitude of one exposure (numpy reference: core/attitude.py).", -1, methods,
    NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__attitude_c(void)
{
    s_stars = PyUnicode_InternFromString("stars");
    s_measured_unit = PyUnicode_InternFromString("measured_unit");
    s_catalog_unit = PyUnicode_InternFromString("catalog_unit");
    if (s_stars == NULL || s_measured_unit == NULL || s_catalog_unit == NULL) {
        return NULL;
    }
    return PyModule_Create(&module);
}
