/*
 * pairs_impl.h -- the computations of the pair kernels (_pairs_c.c), as static functions on raw
 * arrays, so that another extension (_exposure_c.c, the one call of the hybrid estimator's
 * usual exposure) runs exactly the same operations in the same order. _pairs_c.c keeps the
 * Python argument handling (buffer protocol, shape and index checks) and calls these.
 *
 * References (numpy, the readable equations; these functions follow them step by step):
 *   pairs_build_core        core/measurement.py   build_pair_measurements (paper eqs. 5, 9, 10)
 *   pairs_information_core  core/estimators.py    _pair_information (tangent_factors,
 *                                                 pair_noise_factor, G = F^T F + eps I, the
 *                                                 solve, H^T C^+ H, H^T C^+ y)
 *   pairs_strips_core       core/estimators.py    FeasibleSetFilter._consistency,
 *                                                 _strip_halfspaces
 *   pairs_gls_core          core/estimators.py    GlsEstimator.assimilate (symmetrize,
 *                                                 np.linalg.solve, np.linalg.inv of the 3 x 3
 *                                                 information), bit-identical to numpy's
 *                                                 OpenBLAS on x86-64 (see lu3)
 * The callers check every shape and star index first: these functions read only the rows the
 * indices name. No global mutable state; the loops run in one fixed order (deterministic).
 */
#ifndef STARTRACKER_ALIGN_PAIRS_IMPL_H
#define STARTRACKER_ALIGN_PAIRS_IMPL_H

#include "kernel_common.h"
#include "kernel_lapack3.h"
#include "kernel_rotations.h"

#include <float.h>
#include <math.h>
#include <stdlib.h>

/* np.pi (M_PI is not part of C99) */
static const double STA_PI = 3.141592653589793;

/* angular_distance_bound for one pair: worst |cos psi~ - cos psi| over |psi~ - psi| <= d. */
static double angular_distance_bound(double cos_psi, double d)
{
    double c = cos_psi < -1.0 ? -1.0 : (cos_psi > 1.0 ? 1.0 : cos_psi);
    double psi = acos(c);
    double cp = cos(psi);
    double lo_arg = psi - d > 0.0 ? psi - d : 0.0;
    double hi_arg = psi + d < STA_PI ? psi + d : STA_PI;
    double lower = cos(lo_arg) - cp;
    double upper = cp - cos(hi_arg);
    return lower > upper ? lower : upper;
}

/* tangent_factors for one unit vector: L (3x2, row-major) with Sigma = L L^T.
 * model 0 = isotropic, 1 = polar_angles (second column scaled by sin beta). */
static void tangent_factor(const double u[3], double sigma, int model, double l[6])
{
    double x = u[0], y = u[1], z = u[2];
    double rho = hypot(x, y);
    int on_axis = rho < 1e-15;
    double ca = on_axis ? 1.0 : x / rho;
    double sa = on_axis ? 0.0 : y / rho;
    double col1 = model == 1 ? rho : 1.0;
    l[0] = ca * z * sigma;
    l[2] = sa * z * sigma;
    l[4] = -rho * sigma;
    l[1] = -sa * col1 * sigma;
    l[3] = ca * col1 * sigma;
    l[5] = 0.0 * col1 * sigma;
}

/* --- build ------------------------------------------------------------------------------------ */

/* build_pair_measurements for the n pairs (ii[l], jj[l]) (indices already checked against m1,
 * m2): rm, rc (m1, 3), om, oc (m2, 3), q_nom (4,), theta (3,); outputs innov, noise, coscat
 * (n,), h, rmeas, shat (n, 3) and, when `linear` is not NULL, linear (n,) = innov + h @ theta
 * with numpy's rounding of the product (OpenBLAS: dgemv for n >= 2, ddot for n = 1). */
static inline void pairs_build_core(const double *rm, const double *rc, const double *om,
                                    const double *oc, const double *q_nom, const double *theta,
                                    double d, const long long *ii, const long long *jj,
                                    Py_ssize_t n, double *innov, double *h, double *noise,
                                    double *coscat, double *rmeas, double *shat, double *linear)
{
    /* rot = Exp(theta) R(q_nom), as rotvec_to_matrix(theta) @ quat_to_matrix(q_nom) */
    double q_theta[4], r_theta[9], r_nom[9], rot[9], jl[9];
    rotvec_to_quat(theta, q_theta);
    quat_to_matrix(q_theta, r_theta);
    quat_to_matrix(q_nom, r_nom);
    mat3_mul(r_theta, r_nom, rot);
    left_jacobian(theta, jl);

    for (Py_ssize_t l = 0; l < n; l++) {
        const double *r = rm + 3 * ii[l], *sm = om + 3 * jj[l];
        const double *r_cat = rc + 3 * ii[l], *s_cat = oc + 3 * jj[l];
        double s[3];                                      /* s^ = rot s~ */
        for (int k = 0; k < 3; k++) {
            s[k] = sm[0] * rot[3 * k] + sm[1] * rot[3 * k + 1] + sm[2] * rot[3 * k + 2];
        }
        double cos_cat = r_cat[0] * s_cat[0] + r_cat[1] * s_cat[1] + r_cat[2] * s_cat[2];
        double cos_meas = r[0] * s[0] + r[1] * s[1] + r[2] * s[2];
        double cr[3] = {s[1] * r[2] - s[2] * r[1],        /* s^ x r~ */
                        s[2] * r[0] - s[0] * r[2],
                        s[0] * r[1] - s[1] * r[0]};
        innov[l] = cos_cat - cos_meas;
        coscat[l] = cos_cat;
        noise[l] = angular_distance_bound(cos_cat, d);
        for (int k = 0; k < 3; k++) {
            h[3 * l + k] = cr[0] * jl[k] + cr[1] * jl[3 + k] + cr[2] * jl[6 + k];
            rmeas[3 * l + k] = r[k];
            shat[3 * l + k] = s[k];
        }
        if (linear != NULL) {
            /* h @ theta as numpy forms it: dgemv's fma order for n >= 2 (the one of
             * polytope_impl.h dot_mv), ddot's for a single row */
            const double *x = h + 3 * l;
            double ht = n >= 2 ? fma(x[2], theta[2], fma(x[0], theta[0], x[1] * theta[1]))
                               : fma(x[2], theta[2], fma(x[1], theta[1], x[0] * theta[0]));
            linear[l] = innov[l] + ht;
        }
    }
}

/* --- information ------------------------------------------------------------------------------ */
/* estimators.PAIR_COVARIANCE_MIN_PIVOT: C = F F^T (n <= 2 (m1 + m2)) is solved directly when
 * every Cholesky pivot^2 exceeds this times its largest diagonal element. */
#define PAIR_COVARIANCE_MIN_PIVOT 1e-10

/* In-place Cholesky G = L L^T of the lower triangle (row-major, n x n); 0, or -1 when a pivot
 * is not positive and finite (the caller then runs the numpy reference). */
static int cholesky(double *g, Py_ssize_t n)
{
    for (Py_ssize_t c = 0; c < n; c++) {
        double diag = g[c * n + c];
        for (Py_ssize_t k = 0; k < c; k++) {
            diag -= g[c * n + k] * g[c * n + k];
        }
        if (!(diag > 0.0) || !isfinite(diag)) {
            return -1;
        }
        double root = sqrt(diag);
        g[c * n + c] = root;
        for (Py_ssize_t r = c + 1; r < n; r++) {
            double v = g[r * n + c];
            for (Py_ssize_t k = 0; k < c; k++) {
                v -= g[r * n + k] * g[c * n + k];
            }
            g[r * n + c] = v / root;
        }
    }
    return 0;
}

/* Solve L L^T X = B in place, B (n x 4) row-major. */
static void cholesky_solve4(const double *l, Py_ssize_t n, double *x)
{
    for (Py_ssize_t r = 0; r < n; r++) {                 /* L Z = B */
        for (int c = 0; c < 4; c++) {
            double v = x[4 * r + c];
            for (Py_ssize_t k = 0; k < r; k++) {
                v -= l[r * n + k] * x[4 * k + c];
            }
            x[4 * r + c] = v / l[r * n + r];
        }
    }
    for (Py_ssize_t r = n - 1; r >= 0; r--) {            /* L^T X = Z */
        for (int c = 0; c < 4; c++) {
            double v = x[4 * r + c];
            for (Py_ssize_t k = r + 1; k < n; k++) {
                v -= l[k * n + r] * x[4 * k + c];
            }
            x[4 * r + c] = v / l[r * n + r];
        }
    }
}

/* (H^T C^+ H, H^T C^+ y) of estimators._pair_information into info (3, 3) and vec (3,) for the
 * n pairs (ri, oi) (checked against m1, m2): rm (m1, 3), om (m2, 3), q_nom (4,), theta (3,),
 * rmeas, shat, h (n, 3), y (n,); model_*: 0 isotropic, 1 polar_angles. By C = F F^T itself
 * when n <= 2 (m1 + m2) and it is well conditioned, else by G + eps I. Returns 0; 1 when there
 * is no pair or the Cholesky factorisation of G + eps I broke down (outputs then undefined: run
 * the reference); -1 with MemoryError set. */
static inline int pairs_information_core(const double *rm, Py_ssize_t m1, const double *om,
                                         Py_ssize_t m2, const double *q_nom, const double *theta,
                                         double sigma_ref, int model_ref, double sigma_other,
                                         int model_other, const long long *ri, const long long *oi,
                                         Py_ssize_t n, const double *rmeas, const double *shat,
                                         const double *h, const double *y, double *info,
                                         double *vec)
{
    if (n == 0) {               /* G = 0: the reference's own path (LU fails, pinv: zeros) */
        return 1;
    }
    const Py_ssize_t nn = 2 * (m1 + m2);
    if (nn > ((Py_ssize_t)1 << 30)) {       /* G is nn x nn: its size would overflow below */
        PyErr_NoMemory();
        return -1;
    }
    double *work = (double *)calloc((size_t)(nn * nn + 4 * nn + 6 * (m1 + m2) + 4 * n),
                                    sizeof(double));
    if (work == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    double *g = work, *a = work + nn * nn, *lr = a + 4 * nn, *ls = lr + 6 * m1;
    double *fv = ls + 6 * m2;

    /* rot = R(q(theta) o q_nom); the P2 factors in P1 axes: M_j = rot L_j */
    double q_theta[4], q_rel[4], rot[9];
    rotvec_to_quat(theta, q_theta);
    quat_multiply(q_theta, q_nom, q_rel);
    quat_to_matrix(q_rel, rot);
    for (Py_ssize_t i = 0; i < m1; i++) {
        tangent_factor(rm + 3 * i, sigma_ref, model_ref, lr + 6 * i);
    }
    for (Py_ssize_t j = 0; j < m2; j++) {
        double l[6];
        tangent_factor(om + 3 * j, sigma_other, model_other, l);
        for (int r = 0; r < 3; r++) {
            for (int c = 0; c < 2; c++) {
                ls[6 * j + 2 * r + c] = rot[3 * r] * l[c] + rot[3 * r + 1] * l[2 + c]
                                        + rot[3 * r + 2] * l[4 + c];
            }
        }
    }

    /* Row l of F (pair_noise_factor): -(s^_l^T L_i) at columns 2i, 2i+1 and -(r~_l^T M_j) at
     * 2(m1+j), 2(m1+j)+1. G = F^T F and A = F^T [H, y] from the 4 nonzeros of each row (the
     * dense F would be n x N with N - 4 zeros a row). */
    for (Py_ssize_t l = 0; l < n; l++) {
        const double *li = lr + 6 * ri[l], *mj = ls + 6 * oi[l];
        const double *s = shat + 3 * l, *r = rmeas + 3 * l;
        double *v = fv + 4 * l;
        for (int c = 0; c < 2; c++) {
            v[c] = -(s[0] * li[c] + s[1] * li[2 + c] + s[2] * li[4 + c]);
            v[2 + c] = -(r[0] * mj[c] + r[1] * mj[2 + c] + r[2] * mj[4 + c]);
        }
    }
    if (n <= nn) {
        /* C = F F^T: pairs a, b correlate through a shared P1 star (columns 2i, 2i+1) and a
         * shared P2 star (2(m1+j), +1); C^+ = C^-1 when C is well conditioned, and
         * H^T C^-1 H = Z_h^T Z_h with Z = L^-1 [H, y], C = L L^T: exact to ~ cond(C) u, where
         * the G route carries (u cond(G + eps I))^2 (G has a null space of N - n at least) */
        double diag_max = 0.0;
        for (Py_ssize_t p = 0; p < n; p++) {
            const double *vp = fv + 4 * p;
            for (Py_ssize_t q = 0; q <= p; q++) {
                const double *vq = fv + 4 * q;
                double cpq = 0.0;
                if (ri[p] == ri[q]) {
                    cpq += vp[0] * vq[0] + vp[1] * vq[1];
                }
                if (oi[p] == oi[q]) {
                    cpq += vp[2] * vq[2] + vp[3] * vq[3];
                }
                g[p * n + q] = cpq;
            }
            diag_max = fmax(diag_max, g[p * n + p]);
        }
        int direct = cholesky(g, n) == 0;
        for (Py_ssize_t p = 0; p < n && direct; p++) {
            direct = g[p * n + p] * g[p * n + p] > PAIR_COVARIANCE_MIN_PIVOT * diag_max;
        }
        if (direct) {
            for (Py_ssize_t r = 0; r < n; r++) {             /* L Z = [H, y] */
                const double rhs[4] = {h[3 * r], h[3 * r + 1], h[3 * r + 2], y[r]};
                for (int c = 0; c < 4; c++) {
                    double v = rhs[c];
                    for (Py_ssize_t k = 0; k < r; k++) {
                        v -= g[r * n + k] * a[4 * k + c];
                    }
                    a[4 * r + c] = v / g[r * n + r];
                }
            }
            for (int p = 0; p < 3; p++) {                     /* Z_h^T Z_h, Z_h^T Z_y */
                for (int q = 0; q < 3; q++) {
                    double s = 0.0;
                    for (Py_ssize_t k = 0; k < n; k++) {
                        s += a[4 * k + p] * a[4 * k + q];
                    }
                    info[3 * p + q] = s;
                }
                double s = 0.0;
                for (Py_ssize_t k = 0; k < n; k++) {
                    s += a[4 * k + p] * a[4 * k + 3];
                }
                vec[p] = s;
            }
            free(work);
            return 0;
        }
        memset(g, 0, (size_t)(nn * nn + 4 * nn) * sizeof(double));    /* G and A again */
    }
    for (Py_ssize_t l = 0; l < n; l++) {
        const double *v = fv + 4 * l;
        Py_ssize_t col[4] = {2 * ri[l], 2 * ri[l] + 1, 2 * (m1 + oi[l]), 2 * (m1 + oi[l]) + 1};
        const double rhs[4] = {h[3 * l], h[3 * l + 1], h[3 * l + 2], y[l]};
        for (int p = 0; p < 4; p++) {
            for (int q = 0; q < 4; q++) {
                g[col[p] * nn + col[q]] += v[p] * v[q];
                a[4 * col[p] + q] += v[p] * rhs[q];
            }
        }
    }
    /* G + eps I, eps = 1e-12 trace(G) / N (the reference's regularisation) */
    double trace = 0.0;
    for (Py_ssize_t c = 0; c < nn; c++) {
        trace += g[c * nn + c];
    }
    const double eps = 1e-12 * trace / (double)nn;
    for (Py_ssize_t c = 0; c < nn; c++) {
        g[c * nn + c] += eps;
    }
    /* Cholesky, not LU: G + eps I is symmetric positive definite by construction (eps > 0), so
     * the factorisation needs no pivoting (stable for SPD), does half the work and reads one
     * triangle. A breakdown (only from non-finite input or eps underflow) is reported, not
     * patched: the caller runs the reference (LU, then the pseudo-inverse). */
    if (cholesky(g, nn) != 0) {
        free(work);
        return 1;
    }
    cholesky_solve4(g, nn, a);                            /* a <- X = G^-1 [F^T H, F^T y] */
    for (int p = 0; p < 3; p++) {                         /* X_h^T X_h, X_h^T X_y */
        for (int q = 0; q < 3; q++) {
            double s = 0.0;
            for (Py_ssize_t k = 0; k < nn; k++) {
                s += a[4 * k + p] * a[4 * k + q];
            }
            info[3 * p + q] = s;
        }
        double s = 0.0;
        for (Py_ssize_t k = 0; k < nn; k++) {
            s += a[4 * k + p] * a[4 * k + 3];
        }
        vec[p] = s;
    }
    free(work);
    return 0;
}

/* --- strips ----------------------------------------------------------------------------------- */

/* FeasibleSetFilter._consistency and _strip_halfspaces of every pair, elementwise in numpy's
 * order (bit-identical): delta = noise + lin_term, slack = rtol (delta + 0.5 (hi - lo)),
 * bad = (y - delta - hi > slack) | (lo - y - delta > slack); rows = [h; -h],
 * offs = [y + delta; delta - y]. h (n, 3), y, noise, lo, hi (n,); outputs delta (n,), bad (n,)
 * (0/1 bytes), rows (2n, 3), offs (2n,). Returns the number of bad pairs. */
static inline Py_ssize_t pairs_strips_core(const double *h, const double *y, const double *noise,
                                           const double *lo, const double *hi, Py_ssize_t n,
                                           double lin_term, double rtol, double *delta,
                                           unsigned char *bad, double *rows, double *offs)
{
    Py_ssize_t n_bad = 0;
    for (Py_ssize_t l = 0; l < n; l++) {
        double d = noise[l] + lin_term;
        double slack = rtol * (d + 0.5 * (hi[l] - lo[l]));
        int is_bad = (y[l] - d - hi[l] > slack) | (lo[l] - y[l] - d > slack);
        delta[l] = d;
        bad[l] = (unsigned char)is_bad;
        n_bad += is_bad;
        for (int k = 0; k < 3; k++) {
            rows[3 * l + k] = h[3 * l + k];
            rows[3 * (n + l) + k] = -h[3 * l + k];
        }
        offs[l] = y[l] + d;
        offs[n + l] = d - y[l];
    }
    return n_bad;
}

/* --- gls_assimilate ---------------------------------------------------------------------------- */

/* The 3 x 3 LAPACK of GlsEstimator.assimilate reproduced bit for bit (numpy's OpenBLAS on
 * x86-64, its Haswell/SkylakeX kernels): lu3 and solve3 of kernel_lapack3.h (np.linalg.solve:
 * dgesv = getf2 + two trsv; shared with _polytope_c.c); gls_inv3 is np.linalg.inv (dgesv with
 * the identity: the same LU, then two trsm; the trsm kernel multiplies by the reciprocal pivot,
 * fuses the forward updates and the last update of row 0 only -- measured on 30000 random and
 * SPD matrices, test_kernel_pairs checks it). */

/* np.linalg.inv from the LU of lu3: the identity's columns through the row swaps, the
 * unit-lower then upper trsm (see above). out row-major. */
static void gls_inv3(double c[3][3], const int piv[2], double *out)
{
    double r2 = 1.0 / c[2][2], r1 = 1.0 / c[1][1], r0 = 1.0 / c[0][0];
    for (int col = 0; col < 3; col++) {
        double b[3] = {0.0, 0.0, 0.0};
        b[col] = 1.0;
        for (int i = 0; i < 2; i++) {
            int ip = piv[i];
            if (ip != i) {
                double t = b[i];
                b[i] = b[ip];
                b[ip] = t;
            }
        }
        b[1] = fma(-b[0], c[0][1], b[1]);
        b[2] = fma(-b[0], c[0][2], b[2]);
        b[2] = fma(-b[1], c[1][2], b[2]);
        b[2] *= r2;
        b[1] = b[1] - b[2] * c[2][1];
        b[1] *= r1;
        b[0] = fma(-b[1], c[1][0], b[0] - b[2] * c[2][0]);
        b[0] *= r0;
        for (int r = 0; r < 3; r++) {
            out[3 * r + col] = b[r];
        }
    }
}

/* GlsEstimator.assimilate after the pair information: olam = symmetrize(lam + info),
 * oeta = eta + vec, oth = solve(olam, oeta), ocov = inv(olam), osh = scale * ocov; (3, 3)
 * row-major and (3,), as numpy computes them. Returns 0, or LAPACK's info (a zero pivot: the
 * outputs are not written and the caller's numpy reference raises). */
static inline int pairs_gls_core(const double *lam, const double *eta, const double *info,
                                 const double *vec, double scale, double *olam, double *oeta,
                                 double *oth, double *ocov, double *osh)
{
    double sum[9], sym[9], cov[9], c[3][3], x[3], e[3];
    int piv[2];
    for (int k = 0; k < 9; k++) {
        sum[k] = lam[k] + info[k];
    }
    for (int i = 0; i < 3; i++) {                 /* symmetrize: 0.5 (P + P^T) */
        for (int j = 0; j < 3; j++) {
            sym[3 * i + j] = 0.5 * (sum[3 * i + j] + sum[3 * j + i]);
        }
    }
    for (int k = 0; k < 3; k++) {
        e[k] = eta[k] + vec[k];
    }
    int status = lu3(sym, c, piv);
    if (status == 0) {
        solve3(c, piv, e, x);
        gls_inv3(c, piv, cov);
        memcpy(olam, sym, sizeof(sym));
        memcpy(oeta, e, sizeof(e));
        memcpy(oth, x, sizeof(x));
        memcpy(ocov, cov, sizeof(cov));
        for (int k = 0; k < 9; k++) {
            osh[k] = scale * cov[k];
        }
    }
    return status;
}

#endif /* STARTRACKER_ALIGN_PAIRS_IMPL_H */
