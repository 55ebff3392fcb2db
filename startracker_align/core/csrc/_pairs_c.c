/*
 * _pairs_c.c -- compiled kernel of the per-exposure pair numerics (issue 11).
 *
 * References (numpy, the readable equations; this file follows them step by step):
 *   build()        core/measurement.py   build_pair_measurements (paper eqs. 5, 9, 10)
 *   information()  core/estimators.py    _pair_information (tangent_factors, pair_noise_factor,
 *                                        G = F^T F + eps I, the solve, H^T C^+ H, H^T C^+ y)
 *   strips()       core/estimators.py    FeasibleSetFilter._consistency, _strip_halfspaces
 *   gls_assimilate() core/estimators.py  GlsEstimator.assimilate (symmetrize, np.linalg.solve,
 *                                        np.linalg.inv of the 3 x 3 information), bit-identical
 *                                        to numpy's OpenBLAS on x86-64 (see lu3)
 * Arrays come through the buffer protocol (kernel_common.h); every shape is checked exactly and
 * every star index is range-checked before it is used, so nothing is read out of bounds.
 * No global mutable state; the loops run in one fixed order (deterministic).
 */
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

/* --- argument helpers ------------------------------------------------------------------------ */

static int check_indices(const long long *idx, Py_ssize_t n, Py_ssize_t m, const char *name)
{
    for (Py_ssize_t l = 0; l < n; l++) {
        if (idx[l] < 0 || idx[l] >= m) {
            PyErr_Format(PyExc_ValueError, "%s[%zd] = %lld is not a star index in [0, %zd)",
                         name, l, idx[l], m);
            return -1;
        }
    }
    return 0;
}

static void release_all(sta_buffer *b, int count)
{
    for (int k = 0; k < count; k++) {
        sta_release(&b[k]);
    }
}

/* --- build ------------------------------------------------------------------------------------ */

PyDoc_STRVAR(build_doc,
"build(ref_meas, ref_cat, other_meas, other_cat, q_nom, theta, d_rad, i, j,\n"
"      innovation, h, noise_bound, cos_cat, r_meas, s_hat[, linear]) -> None\n\n"
"Pair measurements of measurement.build_pair_measurements, written into the outputs.\n"
"ref_* (m1, 3), other_* (m2, 3), q_nom (4,), theta (3,), i, j (n,) int64;\n"
"outputs innovation, noise_bound, cos_cat (n,), h, r_meas, s_hat (n, 3); linear (n,),\n"
"optional: PairMeasurements.linear_measurement, innovation + h @ theta with numpy's\n"
"rounding of the product (OpenBLAS: dgemv for n >= 2, ddot for n = 1).");

static PyObject *pairs_build(PyObject *self, PyObject *args)
{
    PyObject *o[15];
    double d;
    o[14] = Py_None;
    if (!PyArg_ParseTuple(args, "OOOOOOdOOOOOOOO|O", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &d, &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13],
                          &o[14])) {
        return NULL;
    }
    enum { REF_MEAS, REF_CAT, OTH_MEAS, OTH_CAT, QNOM, THETA, I_IDX, J_IDX, INNOV, H, NOISE,
           COSCAT, RMEAS, SHAT, LINEAR, NBUF };
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    Py_ssize_t s_rm[2] = {-1, 3}, s_om[2] = {-1, 3}, s_q[1] = {4}, s_t[1] = {3}, s_i[1] = {-1};
    if (sta_get_f64(o[REF_MEAS], &b[REF_MEAS], "ref_meas", 2, s_rm, 0) != 0) goto fail;
    Py_ssize_t s_rc[2] = {s_rm[0], 3};
    if (sta_get_f64(o[REF_CAT], &b[REF_CAT], "ref_cat", 2, s_rc, 0) != 0) goto fail;
    if (sta_get_f64(o[OTH_MEAS], &b[OTH_MEAS], "other_meas", 2, s_om, 0) != 0) goto fail;
    Py_ssize_t s_oc[2] = {s_om[0], 3};
    if (sta_get_f64(o[OTH_CAT], &b[OTH_CAT], "other_cat", 2, s_oc, 0) != 0) goto fail;
    if (sta_get_f64(o[QNOM], &b[QNOM], "q_nom", 1, s_q, 0) != 0) goto fail;
    if (sta_get_f64(o[THETA], &b[THETA], "theta", 1, s_t, 0) != 0) goto fail;
    if (sta_get_i64(o[I_IDX], &b[I_IDX], "i", 1, s_i, 0) != 0) goto fail;
    Py_ssize_t n = s_i[0];
    Py_ssize_t s_n[1] = {n}, s_n3[2] = {n, 3};
    if (sta_get_i64(o[J_IDX], &b[J_IDX], "j", 1, s_n, 0) != 0) goto fail;
    s_n[0] = n;
    if (sta_get_f64(o[INNOV], &b[INNOV], "innovation", 1, s_n, 1) != 0) goto fail;
    if (sta_get_f64(o[H], &b[H], "h", 2, s_n3, 1) != 0) goto fail;
    if (sta_get_f64(o[NOISE], &b[NOISE], "noise_bound", 1, s_n, 1) != 0) goto fail;
    if (sta_get_f64(o[COSCAT], &b[COSCAT], "cos_cat", 1, s_n, 1) != 0) goto fail;
    if (sta_get_f64(o[RMEAS], &b[RMEAS], "r_meas", 2, s_n3, 1) != 0) goto fail;
    if (sta_get_f64(o[SHAT], &b[SHAT], "s_hat", 2, s_n3, 1) != 0) goto fail;
    const int want_linear = o[LINEAR] != Py_None;
    if (want_linear && sta_get_f64(o[LINEAR], &b[LINEAR], "linear", 1, s_n, 1) != 0) goto fail;
    const Py_ssize_t m1 = s_rm[0], m2 = s_om[0];
    const long long *ii = STA_I64(b[I_IDX]), *jj = STA_I64(b[J_IDX]);
    if (check_indices(ii, n, m1, "i") != 0 || check_indices(jj, n, m2, "j") != 0) goto fail;

    const double *rm = STA_F64(b[REF_MEAS]), *rc = STA_F64(b[REF_CAT]);
    const double *om = STA_F64(b[OTH_MEAS]), *oc = STA_F64(b[OTH_CAT]);
    const double *theta = STA_F64(b[THETA]);
    double *innov = STA_F64(b[INNOV]), *h = STA_F64(b[H]), *noise = STA_F64(b[NOISE]);
    double *coscat = STA_F64(b[COSCAT]), *rmeas = STA_F64(b[RMEAS]), *shat = STA_F64(b[SHAT]);

    /* rot = Exp(theta) R(q_nom), as rotvec_to_matrix(theta) @ quat_to_matrix(q_nom) */
    double q_theta[4], r_theta[9], r_nom[9], rot[9], jl[9];
    rotvec_to_quat(theta, q_theta);
    quat_to_matrix(q_theta, r_theta);
    quat_to_matrix(STA_F64(b[QNOM]), r_nom);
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
        if (want_linear) {
            /* h @ theta as numpy forms it: dgemv's fma order for n >= 2 (the one of
             * _polytope_c.c dot_mv), ddot's for a single row */
            const double *x = h + 3 * l;
            double ht = n >= 2 ? fma(x[2], theta[2], fma(x[0], theta[0], x[1] * theta[1]))
                               : fma(x[2], theta[2], fma(x[1], theta[1], x[0] * theta[0]));
            STA_F64(b[LINEAR])[l] = innov[l] + ht;
        }
    }
    release_all(b, NBUF);
    Py_RETURN_NONE;
fail:
    release_all(b, NBUF);
    return NULL;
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

PyDoc_STRVAR(information_doc,
"information(ref_meas, other_meas, q_nom, theta, sigma_ref, model_ref, sigma_other,\n"
"            model_other, ref_index, other_index, r_meas, s_hat, h, y, info, vec) -> int\n\n"
"(H^T C^+ H, H^T C^+ y) of estimators._pair_information written into info (3, 3) and\n"
"vec (3,): by C = F F^T itself when n <= 2 (m1 + m2) and it is well conditioned, else by\n"
"G + eps I. model_*: 0 isotropic, 1 polar_angles. Returns 0, or 1 when there is no pair\n"
"or the Cholesky factorisation of G + eps I broke down (outputs then undefined: run the\n"
"reference).");

static PyObject *pairs_information(PyObject *self, PyObject *args)
{
    PyObject *o[14];
    double sigma_ref, sigma_other;
    int model_ref, model_other;
    if (!PyArg_ParseTuple(args, "OOOOdidiOOOOOOOO", &o[0], &o[1], &o[2], &o[3], &sigma_ref,
                          &model_ref, &sigma_other, &model_other, &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9], &o[10], &o[11])) {
        return NULL;
    }
    if ((model_ref != 0 && model_ref != 1) || (model_other != 0 && model_other != 1)) {
        PyErr_SetString(PyExc_ValueError, "model_ref and model_other must be 0 or 1");
        return NULL;
    }
    enum { REF_MEAS, OTH_MEAS, QNOM, THETA, RIDX, OIDX, RMEAS, SHAT, H, Y, INFO, VEC, NBUF };
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    double *work = NULL;
    Py_ssize_t s_rm[2] = {-1, 3}, s_om[2] = {-1, 3}, s_q[1] = {4}, s_t[1] = {3}, s_i[1] = {-1};
    Py_ssize_t s_33[2] = {3, 3}, s_3[1] = {3};
    if (sta_get_f64(o[REF_MEAS], &b[REF_MEAS], "ref_meas", 2, s_rm, 0) != 0) goto fail;
    if (sta_get_f64(o[OTH_MEAS], &b[OTH_MEAS], "other_meas", 2, s_om, 0) != 0) goto fail;
    if (sta_get_f64(o[QNOM], &b[QNOM], "q_nom", 1, s_q, 0) != 0) goto fail;
    if (sta_get_f64(o[THETA], &b[THETA], "theta", 1, s_t, 0) != 0) goto fail;
    if (sta_get_i64(o[RIDX], &b[RIDX], "ref_index", 1, s_i, 0) != 0) goto fail;
    Py_ssize_t n = s_i[0];
    Py_ssize_t s_n[1] = {n}, s_n3[2] = {n, 3};
    if (sta_get_i64(o[OIDX], &b[OIDX], "other_index", 1, s_n, 0) != 0) goto fail;
    if (sta_get_f64(o[RMEAS], &b[RMEAS], "r_meas", 2, s_n3, 0) != 0) goto fail;
    if (sta_get_f64(o[SHAT], &b[SHAT], "s_hat", 2, s_n3, 0) != 0) goto fail;
    if (sta_get_f64(o[H], &b[H], "h", 2, s_n3, 0) != 0) goto fail;
    if (sta_get_f64(o[Y], &b[Y], "y", 1, s_n, 0) != 0) goto fail;
    if (sta_get_f64(o[INFO], &b[INFO], "info", 2, s_33, 1) != 0) goto fail;
    if (sta_get_f64(o[VEC], &b[VEC], "vec", 1, s_3, 1) != 0) goto fail;
    const Py_ssize_t m1 = s_rm[0], m2 = s_om[0];
    const long long *ri = STA_I64(b[RIDX]), *oi = STA_I64(b[OIDX]);
    if (check_indices(ri, n, m1, "ref_index") != 0 ||
        check_indices(oi, n, m2, "other_index") != 0) goto fail;
    if (n == 0) {               /* G = 0: the reference's own path (LU fails, pinv: zeros) */
        release_all(b, NBUF);
        return PyLong_FromLong(1);
    }

    /* one block for G (N x N), A = [F^T H, F^T y] (N x 4), the star factors and the nonzeros
     * of F (n x 4); with n <= N, C = F F^T (n x n) and Z = L^-1 [H, y] (n x 4) use G and A */
    const Py_ssize_t nn = 2 * (m1 + m2);
    work = (double *)calloc((size_t)(nn * nn + 4 * nn + 6 * (m1 + m2) + 4 * n), sizeof(double));
    if (work == NULL) {
        PyErr_NoMemory();
        goto fail;
    }
    double *g = work, *a = work + nn * nn, *lr = a + 4 * nn, *ls = lr + 6 * m1;
    double *fv = ls + 6 * m2;

    /* rot = R(q(theta) o q_nom); the P2 factors in P1 axes: M_j = rot L_j */
    double q_theta[4], q_rel[4], rot[9];
    rotvec_to_quat(STA_F64(b[THETA]), q_theta);
    quat_multiply(q_theta, STA_F64(b[QNOM]), q_rel);
    quat_to_matrix(q_rel, rot);
    const double *rm = STA_F64(b[REF_MEAS]), *om = STA_F64(b[OTH_MEAS]);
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
    const double *rmeas = STA_F64(b[RMEAS]), *shat = STA_F64(b[SHAT]);
    const double *h = STA_F64(b[H]), *y = STA_F64(b[Y]);
    double *info = STA_F64(b[INFO]), *vec = STA_F64(b[VEC]);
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
            release_all(b, NBUF);
            return PyLong_FromLong(0);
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
        release_all(b, NBUF);
        return PyLong_FromLong(1);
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
    release_all(b, NBUF);
    return PyLong_FromLong(0);
fail:
    free(work);
    release_all(b, NBUF);
    return NULL;
}

/* --- strips ----------------------------------------------------------------------------------- */

PyDoc_STRVAR(strips_doc,
"strips(h, y, noise_bound, lo, hi, lin_term, rtol, delta, bad, rows, offsets) -> n_bad\n\n"
"FeasibleSetFilter._consistency and _strip_halfspaces of every pair, elementwise in numpy's\n"
"order (bit-identical): delta = noise_bound + lin_term, slack = rtol (delta + 0.5 (hi - lo)),\n"
"bad = (y - delta - hi > slack) | (lo - y - delta > slack); rows = [h; -h],\n"
"offsets = [y + delta; delta - y]. h (n, 3), y, noise_bound, lo, hi (n,); outputs delta (n,),\n"
"bad (n,) bool, rows (2n, 3), offsets (2n,). Returns the number of bad pairs.");

static PyObject *pairs_strips(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    double lin_term, rtol;
    if (!PyArg_ParseTuple(args, "OOOOOddOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &lin_term,
                          &rtol, &o[5], &o[6], &o[7], &o[8])) {
        return NULL;
    }
    enum { H, Y, NOISE, LO, HI, DELTA, BAD, ROWS, OFFS, NBUF };
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    Py_ssize_t s_h[2] = {-1, 3};
    if (sta_get_f64(o[H], &b[H], "h", 2, s_h, 0) != 0) goto fail;
    Py_ssize_t n = s_h[0];
    Py_ssize_t s_n[1] = {n}, s_2n[1] = {2 * n}, s_2n3[2] = {2 * n, 3};
    if (sta_get_f64(o[Y], &b[Y], "y", 1, s_n, 0) != 0) goto fail;
    if (sta_get_f64(o[NOISE], &b[NOISE], "noise_bound", 1, s_n, 0) != 0) goto fail;
    if (sta_get_f64(o[LO], &b[LO], "lo", 1, s_n, 0) != 0) goto fail;
    if (sta_get_f64(o[HI], &b[HI], "hi", 1, s_n, 0) != 0) goto fail;
    if (sta_get_f64(o[DELTA], &b[DELTA], "delta", 1, s_n, 1) != 0) goto fail;
    if (sta_get(o[BAD], &b[BAD], "bad", "?", 1, 1, s_n, 1) != 0) goto fail;
    if (sta_get_f64(o[ROWS], &b[ROWS], "rows", 2, s_2n3, 1) != 0) goto fail;
    if (sta_get_f64(o[OFFS], &b[OFFS], "offsets", 1, s_2n, 1) != 0) goto fail;
    const double *h = STA_F64(b[H]), *y = STA_F64(b[Y]), *noise = STA_F64(b[NOISE]);
    const double *lo = STA_F64(b[LO]), *hi = STA_F64(b[HI]);
    double *delta = STA_F64(b[DELTA]), *rows = STA_F64(b[ROWS]), *offs = STA_F64(b[OFFS]);
    unsigned char *bad = (unsigned char *)b[BAD].view.buf;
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
    release_all(b, NBUF);
    return PyLong_FromSsize_t(n_bad);
fail:
    release_all(b, NBUF);
    return NULL;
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

PyDoc_STRVAR(gls_assimilate_doc,
"gls_assimilate(information, info_vector, info, vec, scale, out_information, out_vector,\n"
"               out_theta, out_covariance, out_shape) -> status\n\n"
"GlsEstimator.assimilate after the pair information: L = symmetrize(information + info),\n"
"eta = info_vector + vec, theta = solve(L, eta), covariance = inv(L), shape = scale *\n"
"covariance; (3, 3) and (3,) float64, outputs written in place, as numpy computes them.\n"
"status 0, or LAPACK's info (a zero pivot: the caller's numpy reference raises).");

static PyObject *pairs_gls_assimilate(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    double scale;
    if (!PyArg_ParseTuple(args, "OOOOdOOOOO", &o[0], &o[1], &o[2], &o[3], &scale, &o[4], &o[5],
                          &o[6], &o[7], &o[8])) {
        return NULL;
    }
    enum { LAM, ETA, INFO, VEC, OLAM, OETA, OTH, OCOV, OSH, NBUF };
    static const char *names[NBUF] = {"information", "info_vector", "info", "vec",
                                      "out_information", "out_vector", "out_theta",
                                      "out_covariance", "out_shape"};
    static const int is_matrix[NBUF] = {1, 0, 1, 0, 1, 0, 0, 1, 1};
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    for (int k = 0; k < NBUF; k++) {
        Py_ssize_t sm[2] = {3, 3}, sv[1] = {3};
        if (sta_get_f64(o[k], &b[k], names[k], is_matrix[k] ? 2 : 1, is_matrix[k] ? sm : sv,
                        k >= OLAM) != 0) {
            goto fail;
        }
    }
    const double *lam = STA_F64(b[LAM]), *eta = STA_F64(b[ETA]);
    const double *info = STA_F64(b[INFO]), *vec = STA_F64(b[VEC]);
    double *olam = STA_F64(b[OLAM]), *oeta = STA_F64(b[OETA]), *oth = STA_F64(b[OTH]);
    double *ocov = STA_F64(b[OCOV]), *osh = STA_F64(b[OSH]);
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
    release_all(b, NBUF);
    return PyLong_FromLong(status);
fail:
    release_all(b, NBUF);
    return NULL;
}

static PyMethodDef pairs_methods[] = {
    {"build", pairs_build, METH_VARARGS, build_doc},
    {"strips", pairs_strips, METH_VARARGS, strips_doc},
    {"gls_assimilate", pairs_gls_assimilate, METH_VARARGS, gls_assimilate_doc},
    {"information", pairs_information, METH_VARARGS, information_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef pairs_module = {
    PyModuleDef_HEAD_INIT, "_pairs_c",
    "Compiled pair numerics of startracker_align.core (see core/measurement.py and "
    "core/estimators.py for the numpy references).",
    -1, pairs_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__pairs_c(void)
{
    PyObject *mod = PyModule_Create(&pairs_module);
    if (mod == NULL) {
        return NULL;
    }
    PyObject *pivot = PyFloat_FromDouble(PAIR_COVARIANCE_MIN_PIVOT);
    if (pivot == NULL || PyModule_AddObject(mod, "PAIR_COVARIANCE_MIN_PIVOT", pivot) < 0) {
        Py_XDECREF(pivot);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
