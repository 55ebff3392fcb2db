/*
 * _exposure_c.c -- the hybrid estimator's usual exposure in one compiled call (issue 11):
 * HybridEstimator._update_compiled's chain of kernels without the Python between them.
 *
 *   pairs_build_core            measurement.build_pair_measurements (+ linear_measurement)
 *   poly_radius_about_core      FeasibleSetFilter._consistency: the linearisation remainder
 *   poly_support_range_core     ... the strips' consistency with the set
 *   pairs_strips_core           ... delta, `bad`, the half-spaces of every strip
 *   poly_intersect_core         FeasiblePolytope.intersect (its compiled path) + _finish
 *   pairs_information_core      estimators._pair_information of every pair
 *   pairs_gls_core              GlsEstimator._add_information
 *   (the weights' mapping)      _PolytopeEstimator._warm_weights, its usual case
 *   mv_fit_core                 mvee.mvee_centered (its compiled path, _mvee_c.fit)
 *   mv_max_mahalanobis2_points  _PolytopeEstimator._keep_weights' containment check
 *
 * the functions _pairs_c.c, _polytope_c.c and _mvee_c.c call, on the same inputs in the same
 * order, so the same bits. Anything that is not the usual exposure -- no pair, a set outside
 * the kernels' range, a strip that misses the set, an intersection that is empty or leaves the
 * kernel's path (Qhull after a failed Euler check, the facet cap, the grid dedupe, outputs too
 * small), an information the kernel declines, a singular GLS information -- returns
 * EXPOSURE_DECLINED having written nothing but the caller's outputs: the caller then runs its
 * general steps, which meet that case as they always do. The fit is left to the caller
 * (`fitted` 0, everything before it done) when the caller has no usual warm start to pass, the
 * warm start keeps too little weight (the Mahalanobis^8 start), the fit kernel hands the fit
 * to the reference, or the fit misses a vertex: the caller's _combine then does the fit as the
 * general steps would, and meets these cases as they do.
 *
 * Arrays come through the buffer protocol (kernel_common.h); every shape is checked exactly,
 * every star index range-checked before use, the constants checked (finite, the iteration
 * counts integers >= 1), and no output may share memory with another argument (ValueError,
 * kernel_common.h's sta_outputs_disjoint). Scratch: malloc'ed once per call, freed on every
 * path. No global mutable state.
 */
#include "pairs_impl.h"
#include "polytope_impl.h"
#include "mvee_impl.h"

/* hybrid_step's status */
#define EXPOSURE_CHANGED 0      /* the set was cut: outputs (m', N') rows of the out_* arrays */
#define EXPOSURE_UNCHANGED 1    /* no strip cuts the set: it stays as it is */
#define EXPOSURE_DECLINED 2     /* not the usual exposure: nothing done, run the general steps */

/* the constants array (estimators._EXPOSURE_CONSTANTS), one source for each in Python */
enum {
    K_LINEARIZATION,        /* measurement.LINEARIZATION_CONSTANT */
    K_CONSISTENCY_RTOL,     /* observers.CONSISTENCY_RTOL */
    K_MAX_ROWS,             /* polytope.KERNEL_MAX_ROWS */
    K_MAX_FACETS,           /* polytope.MAX_FACETS */
    K_GLS_SCALE,            /* estimators.COVARIANCE_ELLIPSOID_SCALE */
    K_WARM_MIN,             /* the warm start's least surviving weight (_warm_weights: 0.5) */
    K_KAPPA_TARGET,         /* mvee_centered's target: DIM (1 + VOLUME_RTOL)^(2 / DIM) */
    K_MAX_ITERATIONS,       /* mvee.MAX_ITERATIONS */
    K_RESYNC_PERIOD,        /* mvee.RESYNC_PERIOD */
    K_WARM_MIN_CONDITION,   /* mvee.WARM_START_MIN_CONDITION */
    K_CERTIFIED_MIN_CONDITION,  /* mvee.CERTIFIED_MIN_CONDITION */
    K_CERTIFIED_RTOL,       /* mvee.CERTIFIED_RTOL */
    K_CONTAINMENT_MARGIN,   /* mvee.CONTAINMENT_MARGIN */
    K_CONTAINMENT_MARGIN_MAX,   /* mvee.CONTAINMENT_MARGIN_MAX */
    K_SYMMETRY_RTOL,        /* ellipsoid.SYMMETRY_RTOL */
    K_PIVOT_MARGIN,         /* ellipsoid._PIVOT_MARGIN */
    K_SCALE_LOW,            /* ellipsoid._SCALE_RANGE[0] */
    K_SCALE_HIGH,           /* ellipsoid._SCALE_RANGE[1] */
    K_COUNT
};

/* Whether every idx[l] is a star index in [0, m) (else ValueError set). */
static int exp_indices_ok(const long long *idx, Py_ssize_t n, Py_ssize_t m, const char *name)
{
    for (Py_ssize_t l = 0; l < n; l++) {
        if (idx[l] < 0 || idx[l] >= m) {
            PyErr_Format(PyExc_ValueError, "%s[%zd] = %lld is not a star index in [0, %zd)",
                         name, l, idx[l], m);
            return 0;
        }
    }
    return 1;
}

/* Whether the constants are usable (else ValueError): finite, the fit's iteration counts
 * integers in [1, 2^31) (converted to Py_ssize_t only then: a cast of NaN or of a value out of
 * range is undefined behaviour), the kernels' row limit and facet cap >= 0. */
static int exp_constants_ok(const double *k, Py_ssize_t count)
{
    for (Py_ssize_t i = 0; i < count; i++) {
        if (!isfinite(k[i])) {
            PyErr_Format(PyExc_ValueError, "constants[%zd] is not finite", i);
            return 0;
        }
    }
    const int it[2] = {K_MAX_ITERATIONS, K_RESYNC_PERIOD};
    for (int t = 0; t < 2; t++) {
        const double x = k[it[t]];
        if (!(x >= 1.0 && x < 2147483648.0 && x == floor(x))) {
            PyErr_SetString(PyExc_ValueError,
                            "max_iterations and resync_period must be integers >= 1");
            return 0;
        }
    }
    if (!(k[K_MAX_ROWS] >= 0.0 && k[K_MAX_FACETS] >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "the row limit and the facet cap must be >= 0");
        return 0;
    }
    return 1;
}

/* Whether the published state (c (3,), p (3, 3) row-major) certainly passes the engine's
 * checks: c finite, and p accepted by ellipsoid.validate_shape_matrix without numpy's Cholesky,
 * i.e. its plain-float test and _cholesky_certain, ported here operation for operation in the
 * same order (IEEE double, no contraction at -std=c99, sqrt correctly rounded in both), so the
 * verdict is Python's bit for bit. 0 = not known: the caller runs the Python checks. */
static int exp_state_certified(const double *c, const double *p, const double *k)
{
    for (int i = 0; i < 3; i++) {
        if (!isfinite(c[i])) {
            return 0;
        }
    }
    for (int i = 0; i < 9; i++) {                   /* all(map(math.isfinite, v)) */
        if (!isfinite(p[i])) {
            return 0;
        }
    }
    double scale = fabs(p[0]);                      /* max(map(abs, v)) */
    for (int i = 1; i < 9; i++) {
        const double a = fabs(p[i]);
        if (a > scale) {
            scale = a;
        }
    }
    double asymmetry = fabs(p[1] - p[3]);           /* max(|v1-v3|, |v2-v6|, |v5-v7|) */
    const double a26 = fabs(p[2] - p[6]), a57 = fabs(p[5] - p[7]);
    if (a26 > asymmetry) {
        asymmetry = a26;
    }
    if (a57 > asymmetry) {
        asymmetry = a57;
    }
    if (scale == 0.0 || asymmetry > k[K_SYMMETRY_RTOL] * scale) {
        return 0;
    }
    if (!(k[K_SCALE_LOW] < scale && scale < k[K_SCALE_HIGH])) {
        return 0;
    }
    /* _cholesky_certain */
    const double a00 = p[0], a10 = p[3], a11 = p[4], a20 = p[6], a21 = p[7], a22 = p[8];
    if (!(a00 > 0.0)) {
        return 0;
    }
    const double l00 = sqrt(a00);
    const double l10 = a10 / l00, l20 = a20 / l00;
    const double d1 = a11 - l10 * l10;
    if (!(d1 > k[K_PIVOT_MARGIN] * a11)) {
        return 0;
    }
    const double l21 = (a21 - l20 * l10) / sqrt(d1);
    const double d2 = a22 - l20 * l20 - l21 * l21;
    return d2 > k[K_PIVOT_MARGIN] * a22;
}

PyDoc_STRVAR(state_certified_doc,
"state_certified(center, shape, constants) -> bool\n\n"
"hybrid_step's certificate on its own: whether center (3,) is finite and shape (3, 3) passes\n"
"ellipsoid.validate_shape_matrix's plain-float acceptance (_cholesky_certain); False = not\n"
"known. constants: estimators._EXPOSURE_CONSTANTS. For the equivalence tests.");

static PyObject *exposure_state_certified(PyObject *self, PyObject *const *args,
                                          Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "state_certified expects 3 arguments, got %zd", nargs);
        return NULL;
    }
    sta_buffer b[3];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    Py_ssize_t s_c[1] = {3}, s_p[2] = {3, 3}, s_k[1] = {K_COUNT};
    if (sta_get_f64(args[0], &b[0], "center", 1, s_c, 0) != 0
        || sta_get_f64(args[1], &b[1], "shape", 2, s_p, 0) != 0
        || sta_get_f64(args[2], &b[2], "constants", 1, s_k, 0) != 0) {
        goto fail;
    }
    result = PyBool_FromLong(exp_state_certified(STA_F64(b[0]), STA_F64(b[1]), STA_F64(b[2])));
fail:
    for (int q = 0; q < 3; q++) {
        sta_release(&b[q]);
    }
    return result;
}

/* A Python float (or int) argument; -1 with the exception set. */
static int exp_double(PyObject *o, const char *name, double *out)
{
    double x = PyFloat_AsDouble(o);
    if (x == -1.0 && PyErr_Occurred()) {
        PyErr_Format(PyExc_TypeError, "%s must be a float", name);
        return -1;
    }
    *out = x;
    return 0;
}

/* A noise model code (0 isotropic, 1 polar_angles: estimators._noise_model_code). */
static int exp_model(PyObject *o, const char *name, int *out)
{
    long x = PyLong_AsLong(o);
    if (x == -1 && PyErr_Occurred()) {
        return -1;
    }
    if (x != 0 && x != 1) {
        PyErr_Format(PyExc_ValueError, "%s must be 0 or 1", name);
        return -1;
    }
    *out = (int)x;
    return 0;
}

PyDoc_STRVAR(hybrid_step_doc,
"hybrid_step(ref_meas, ref_cat, other_meas, other_cat, q_nom, theta, ref_index, other_index,\n"
"            normals, offsets, vertices, d_rad, sigma_ref, model_ref, sigma_other,\n"
"            model_other, constants, out_normals, out_offsets, out_vertices, out_source,\n"
"            info, vec, information, info_vector, out_information, out_vector, out_theta,\n"
"            out_covariance, out_gls_shape, weights, out_weights, out_center, out_shape)\n"
"            -> (status, m, n, fitted, certified)\n\n"
"HybridEstimator._update_compiled's steps for one exposure, from the pair measurements to the\n"
"published ellipsoid. ref_* (m1, 3), other_* (m2, 3), q_nom (4,), theta (3,) the\n"
"linearisation point (the GLS estimate), ref_index, other_index (n,) int64 the pairs; the\n"
"set: normals (m, 3), offsets (m,), vertices (N, 3); d_rad = the two noise bounds' sum,\n"
"sigma_* and model_* (0 isotropic, 1 polar_angles) the star noise; constants (CONSTANTS,)\n"
"float64: estimators._EXPOSURE_CONSTANTS; the GLS state information (3, 3), info_vector (3,);\n"
"weights (N,): the previous fit's weights on these vertices, or None (no usual warm start:\n"
"the fit is left to the caller). Outputs: the cut set out_normals (F, 3), out_offsets (F,),\n"
"out_vertices (V, 3), out_source (V,) int64 (its first m, n rows); info (3, 3), vec (3,);\n"
"the GLS update out_information, out_covariance, out_gls_shape (3, 3), out_vector,\n"
"out_theta (3,); the fit out_weights (V,) (first n), out_center (3,), out_shape (3, 3).\n"
"status 0: the set was cut; 1: it is unchanged (m, n: its own counts); 2: declined (not the\n"
"usual exposure: nothing to keep, run the general steps). fitted 1: the fit's outputs hold\n"
"the published ellipsoid; 0: the caller fits (everything before the fit is done).\n"
"certified 1 (only when fitted): out_center is finite and out_shape passes\n"
"ellipsoid.validate_shape_matrix's plain-float test (_cholesky_certain), the same verdict bit\n"
"for bit: the engine's checks of this state would pass; 0: not known, run them.\n"
"ValueError/TypeError: a shape, dtype, contiguity or writability off, a star index out of\n"
"range, a constant not finite (or an iteration count not an integer >= 1), an output sharing\n"
"memory with another argument; nothing is computed then.");

enum {
    A_REF_MEAS, A_REF_CAT, A_OTH_MEAS, A_OTH_CAT, A_QNOM, A_THETA, A_RIDX, A_OIDX,
    A_NORMALS, A_OFFSETS, A_VERTICES, A_D, A_SIGMA_REF, A_MODEL_REF, A_SIGMA_OTH, A_MODEL_OTH,
    A_CONSTANTS, A_OUT_A, A_OUT_B, A_OUT_V, A_OUT_SRC, A_INFO, A_VEC, A_LAM, A_ETA,
    A_OUT_LAM, A_OUT_ETA, A_OUT_THETA, A_OUT_COV, A_OUT_GSHAPE, A_WEIGHTS, A_OUT_W,
    A_OUT_CENTER, A_OUT_SHAPE, A_COUNT
};

static const char *const exp_names[] = {
    "ref_meas", "ref_cat", "other_meas", "other_cat", "q_nom", "theta", "ref_index",
    "other_index", "normals", "offsets", "vertices", "d_rad", "sigma_ref", "model_ref",
    "sigma_other", "model_other", "constants", "out_normals", "out_offsets", "out_vertices",
    "out_source", "info", "vec", "information", "info_vector", "out_information", "out_vector",
    "out_theta", "out_covariance", "out_gls_shape", "weights", "out_weights", "out_center",
    "out_shape"};
/* one name an argument (C99 has no _Static_assert: a negative array size fails the build) */
typedef char exp_names_cover_the_arguments[
    sizeof(exp_names) / sizeof(exp_names[0]) == A_COUNT ? 1 : -1];

static PyObject *exposure_hybrid_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != A_COUNT) {
        PyErr_Format(PyExc_TypeError, "hybrid_step expects %d arguments, got %zd", A_COUNT,
                     nargs);
        return NULL;
    }
    sta_buffer b[A_COUNT];
    memset(b, 0, sizeof(b));
    double *scratch = NULL, *weights = NULL;
    PyObject *result = NULL;
    double d, sigma_ref, sigma_other;
    int model_ref, model_other;
    if (exp_double(args[A_D], "d_rad", &d) != 0
        || exp_double(args[A_SIGMA_REF], "sigma_ref", &sigma_ref) != 0
        || exp_model(args[A_MODEL_REF], "model_ref", &model_ref) != 0
        || exp_double(args[A_SIGMA_OTH], "sigma_other", &sigma_other) != 0
        || exp_model(args[A_MODEL_OTH], "model_other", &model_other) != 0) {
        return NULL;
    }
    Py_ssize_t s_rm[2] = {-1, 3}, s_om[2] = {-1, 3}, s_q[1] = {4}, s_t[1] = {3}, s_i[1] = {-1};
    if (sta_get_f64(args[A_REF_MEAS], &b[A_REF_MEAS], "ref_meas", 2, s_rm, 0) != 0) goto fail;
    Py_ssize_t s_rc[2] = {s_rm[0], 3};
    if (sta_get_f64(args[A_REF_CAT], &b[A_REF_CAT], "ref_cat", 2, s_rc, 0) != 0) goto fail;
    if (sta_get_f64(args[A_OTH_MEAS], &b[A_OTH_MEAS], "other_meas", 2, s_om, 0) != 0) goto fail;
    Py_ssize_t s_oc[2] = {s_om[0], 3};
    if (sta_get_f64(args[A_OTH_CAT], &b[A_OTH_CAT], "other_cat", 2, s_oc, 0) != 0) goto fail;
    if (sta_get_f64(args[A_QNOM], &b[A_QNOM], "q_nom", 1, s_q, 0) != 0) goto fail;
    if (sta_get_f64(args[A_THETA], &b[A_THETA], "theta", 1, s_t, 0) != 0) goto fail;
    if (sta_get_i64(args[A_RIDX], &b[A_RIDX], "ref_index", 1, s_i, 0) != 0) goto fail;
    const Py_ssize_t n = s_i[0];
    Py_ssize_t s_n[1] = {n};
    if (sta_get_i64(args[A_OIDX], &b[A_OIDX], "other_index", 1, s_n, 0) != 0) goto fail;
    Py_ssize_t s_a[2] = {-1, 3}, s_v[2] = {-1, 3};
    if (sta_get_f64(args[A_NORMALS], &b[A_NORMALS], "normals", 2, s_a, 0) != 0) goto fail;
    Py_ssize_t s_b[1] = {s_a[0]};
    if (sta_get_f64(args[A_OFFSETS], &b[A_OFFSETS], "offsets", 1, s_b, 0) != 0) goto fail;
    if (sta_get_f64(args[A_VERTICES], &b[A_VERTICES], "vertices", 2, s_v, 0) != 0) goto fail;
    Py_ssize_t s_k[1] = {K_COUNT};
    if (sta_get_f64(args[A_CONSTANTS], &b[A_CONSTANTS], "constants", 1, s_k, 0) != 0) goto fail;
    if (!exp_constants_ok(STA_F64(b[A_CONSTANTS]), K_COUNT)) goto fail;
    Py_ssize_t s_oa[2] = {-1, 3}, s_ov[2] = {-1, 3};
    if (sta_get_f64(args[A_OUT_A], &b[A_OUT_A], "out_normals", 2, s_oa, 1) != 0) goto fail;
    Py_ssize_t s_ob[1] = {s_oa[0]};
    if (sta_get_f64(args[A_OUT_B], &b[A_OUT_B], "out_offsets", 1, s_ob, 1) != 0) goto fail;
    if (sta_get_f64(args[A_OUT_V], &b[A_OUT_V], "out_vertices", 2, s_ov, 1) != 0) goto fail;
    Py_ssize_t s_os[1] = {s_ov[0]};
    if (sta_get_i64(args[A_OUT_SRC], &b[A_OUT_SRC], "out_source", 1, s_os, 1) != 0) goto fail;
    static const int small[] = {A_INFO, A_VEC, A_LAM, A_ETA, A_OUT_LAM, A_OUT_ETA, A_OUT_THETA,
                                A_OUT_COV, A_OUT_GSHAPE, A_OUT_CENTER, A_OUT_SHAPE};
    for (size_t t = 0; t < sizeof(small) / sizeof(small[0]); t++) {
        const int q = small[t];
        const int vector = q == A_VEC || q == A_ETA || q == A_OUT_ETA || q == A_OUT_THETA
                           || q == A_OUT_CENTER;
        Py_ssize_t sm[2] = {3, 3}, sv[1] = {3};
        if (sta_get_f64(args[q], &b[q], exp_names[q], vector ? 1 : 2, vector ? sv : sm,
                        q != A_LAM && q != A_ETA) != 0) {
            goto fail;
        }
    }
    const int warm = args[A_WEIGHTS] != Py_None;
    Py_ssize_t s_w[1] = {s_v[0]}, s_ow[1] = {-1};
    if (warm && sta_get_f64(args[A_WEIGHTS], &b[A_WEIGHTS], "weights", 1, s_w, 0) != 0) {
        goto fail;
    }
    if (sta_get_f64(args[A_OUT_W], &b[A_OUT_W], "out_weights", 1, s_ow, 1) != 0) goto fail;
    static const unsigned char outputs[A_COUNT] = {
        [A_OUT_A] = 1, [A_OUT_B] = 1, [A_OUT_V] = 1, [A_OUT_SRC] = 1, [A_INFO] = 1, [A_VEC] = 1,
        [A_OUT_LAM] = 1, [A_OUT_ETA] = 1, [A_OUT_THETA] = 1, [A_OUT_COV] = 1,
        [A_OUT_GSHAPE] = 1, [A_OUT_W] = 1, [A_OUT_CENTER] = 1, [A_OUT_SHAPE] = 1};
    /* an output aliasing an input (or another output) would change it under the kernels
     * between the checks and the reads -- a star index, a source row -- and make them read out
     * of bounds (kernel_common.h) */
    if (sta_outputs_disjoint(b, outputs, exp_names, A_COUNT, "hybrid_step") != 0) goto fail;
    const Py_ssize_t m1 = s_rm[0], m2 = s_om[0], m = s_a[0], nv0 = s_v[0];
    const long long *ri = STA_I64(b[A_RIDX]), *oi = STA_I64(b[A_OIDX]);
    if (!exp_indices_ok(ri, n, m1, "ref_index") || !exp_indices_ok(oi, n, m2, "other_index")) {
        goto fail;
    }
    const double *k = STA_F64(b[A_CONSTANTS]);
    const double max_rows = k[K_MAX_ROWS];
    int status = EXPOSURE_DECLINED, fitted = 0, certified = 0;
    Py_ssize_t m_out = 0, n_out = 0;
    /* the kernels' range (_update_compiled's and FeasiblePolytope._intersect_compiled's tests:
     * 2 <= N <= KERNEL_MAX_ROWS, m + 2n <= KERNEL_MAX_ROWS), and at least one pair */
    if (n == 0 || m < 1 || nv0 < 2 || (double)nv0 > max_rows || (double)(m + 2 * n) > max_rows) {
        goto done;
    }
    /* scratch: innovation, noise, cos_cat, y, lo, hi, delta (n each), h, r_meas, s_hat (3n
     * each), rows (6n), offsets (2n), bad (n bytes, in n doubles) */
    scratch = malloc((size_t)n * 25 * sizeof(double));
    if (!scratch) {
        PyErr_NoMemory();
        goto fail;
    }
    double *innov = scratch, *noise = innov + n, *coscat = noise + n, *y = coscat + n;
    double *lo = y + n, *hi = lo + n, *delta = hi + n, *h = delta + n, *rmeas = h + 3 * n;
    double *shat = rmeas + 3 * n, *rows = shat + 3 * n, *offs = rows + 6 * n;
    unsigned char *bad = (unsigned char *)(offs + 2 * n);
    const double *rm = STA_F64(b[A_REF_MEAS]), *om = STA_F64(b[A_OTH_MEAS]);
    const double *q_nom = STA_F64(b[A_QNOM]), *theta = STA_F64(b[A_THETA]);
    const double *a0 = STA_F64(b[A_NORMALS]), *b0 = STA_F64(b[A_OFFSETS]);
    const double *v0 = STA_F64(b[A_VERTICES]);
    /* build_pair_measurements */
    pairs_build_core(rm, STA_F64(b[A_REF_CAT]), om, STA_F64(b[A_OTH_CAT]), q_nom, theta, d, ri,
                     oi, n, innov, h, noise, coscat, rmeas, shat, y);
    /* FeasibleSetFilter._consistency: delta with the remainder over the set, `bad` */
    const double rad = poly_radius_about_core(v0, nv0, theta);
    const double lin_term = k[K_LINEARIZATION] * rad * rad;
    if (poly_support_range_core(h, n, v0, nv0, lo, hi) != 0) {
        goto fail;
    }
    if (pairs_strips_core(h, y, noise, lo, hi, n, lin_term, k[K_CONSISTENCY_RTOL], delta, bad,
                          rows, offs) != 0) {
        goto done;                          /* a strip misses the set: the general screening */
    }
    /* FeasiblePolytope.intersect, and _finish's tests: the usual outcome or decline */
    int st = ST_UNCHANGED;
    if (poly_intersect_core(a0, b0, m, v0, nv0, rows, offs, 2 * n, STA_F64(b[A_OUT_A]),
                            s_oa[0], STA_F64(b[A_OUT_B]), STA_F64(b[A_OUT_V]), s_ov[0],
                            STA_I64(b[A_OUT_SRC]), &st, &m_out, &n_out) != 0) {
        goto fail;
    }
    if (!(st == ST_UNCHANGED || (st == ST_DONE && (double)m_out <= k[K_MAX_FACETS]))) {
        goto done;
    }
    if (st == ST_UNCHANGED) {
        m_out = m;
        n_out = nv0;
    }
    /* _pair_information of every pair (1: the kernel declines, the reference decides) */
    int rc = pairs_information_core(rm, m1, om, m2, q_nom, theta, sigma_ref, model_ref,
                                    sigma_other, model_other, ri, oi, n, rmeas, shat, h, y,
                                    STA_F64(b[A_INFO]), STA_F64(b[A_VEC]));
    if (rc < 0) {
        goto fail;
    }
    if (rc != 0) {
        goto done;
    }
    /* GlsEstimator._add_information (a zero pivot: the reference raises) */
    double *oth = STA_F64(b[A_OUT_THETA]);
    if (pairs_gls_core(STA_F64(b[A_LAM]), STA_F64(b[A_ETA]), STA_F64(b[A_INFO]),
                       STA_F64(b[A_VEC]), k[K_GLS_SCALE], STA_F64(b[A_OUT_LAM]),
                       STA_F64(b[A_OUT_ETA]), oth, STA_F64(b[A_OUT_COV]),
                       STA_F64(b[A_OUT_GSHAPE])) != 0) {
        goto done;
    }
    status = st == ST_UNCHANGED ? EXPOSURE_UNCHANGED : EXPOSURE_CHANGED;
    /* the fit (from here on, a case this call does not take leaves the fit to the caller) */
    const Py_ssize_t nv = n_out;
    if (!warm || nv < 3 || nv > s_ow[0]) {
        goto done;                          /* no usual warm start; mvee_centered's ValueError */
    }
    /* _warm_weights, its usual case (the only one the caller passes `weights` in): the set is
     * the fitted one (the weights themselves) or was clipped out of it (each vertex's weight
     * there by its source row, 0 for a new one) */
    const double *v = st == ST_UNCHANGED ? v0 : STA_F64(b[A_OUT_V]);
    const double *prev_w = STA_F64(b[A_WEIGHTS]);
    const double *w = prev_w;
    if (st != ST_UNCHANGED) {
        const long long *src = STA_I64(b[A_OUT_SRC]);
        weights = malloc((size_t)nv * sizeof(double));
        if (!weights) {
            PyErr_NoMemory();
            goto fail;
        }
        for (Py_ssize_t i = 0; i < nv; i++) {
            if (src[i] < -1 || src[i] >= nv0) {     /* intersect's rows: -1 or in [0, N) */
                PyErr_Format(PyExc_RuntimeError, "hybrid_step: source row %lld out of range",
                             src[i]);
                goto fail;
            }
            weights[i] = src[i] >= 0 ? prev_w[src[i]] : 0.0;
        }
        w = weights;
    }
    if (!(mv_np_sum(w, nv) >= k[K_WARM_MIN])) {
        goto done;                          /* the Mahalanobis^8 start */
    }
    /* mvee_centered about the GLS estimate (_mvee_c.fit's path) */
    mv_params prm;
    prm.kappa_target = k[K_KAPPA_TARGET];
    prm.max_iterations = (Py_ssize_t)k[K_MAX_ITERATIONS];
    prm.resync_period = (Py_ssize_t)k[K_RESYNC_PERIOD];
    prm.warm_min_condition = k[K_WARM_MIN_CONDITION];
    prm.certified_min_condition = k[K_CERTIFIED_MIN_CONDITION];
    prm.certified_rtol = k[K_CERTIFIED_RTOL];
    prm.containment_margin = k[K_CONTAINMENT_MARGIN];
    prm.containment_margin_max = k[K_CONTAINMENT_MARGIN_MAX];
    double *c_out = STA_F64(b[A_OUT_CENTER]), *p_out = STA_F64(b[A_OUT_SHAPE]);
    int fit_status;
    Py_ssize_t iterations;
    double ratio, margin;
    if (mv_fit_core(v, nv, oth, w, &prm, STA_F64(b[A_OUT_W]), c_out, p_out, &fit_status,
                    &iterations, &ratio, &margin) != 0) {
        goto fail;
    }
    if (fit_status != MV_OK) {
        goto done;                          /* the fit's reference decides */
    }
    /* _keep_weights: every vertex inside, up to the fit's margin (else LinAlgError) */
    double m_max;
    rc = mv_max_mahalanobis2_points(v, nv, c_out, p_out, &m_max);
    if (rc < 0) {
        goto fail;
    }
    fitted = rc == 0 && m_max <= 1.0 + margin;
    certified = fitted && exp_state_certified(c_out, p_out, k);
done:
    if (status == EXPOSURE_DECLINED) {
        m_out = 0;
        n_out = 0;
    }
    result = Py_BuildValue("(innii)", status, m_out, n_out, fitted, certified);
fail:
    free(scratch);
    free(weights);
    for (int q = 0; q < A_COUNT; q++) {
        sta_release(&b[q]);
    }
    return result;
}

static PyMethodDef exposure_methods[] = {
    {"hybrid_step", (PyCFunction)(void (*)(void))exposure_hybrid_step, METH_FASTCALL,
     hybrid_step_doc},
    {"state_certified", (PyCFunction)(void (*)(void))exposure_state_certified, METH_FASTCALL,
     state_certified_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef exposure_module = {
    PyModuleDef_HEAD_INIT, "_exposure_c",
    "The hybrid estimator's usual exposure in one compiled call (core/estimators.py, "
    "HybridEstimator._update_one_call; the kernels of _pairs_c, _polytope_c and _mvee_c "
    "chained).",
    -1, exposure_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__exposure_c(void)
{
    PyObject *mod = PyModule_Create(&exposure_module);
    if (mod == NULL) {
        return NULL;
    }
    if (PyModule_AddIntConstant(mod, "CHANGED", EXPOSURE_CHANGED) < 0
        || PyModule_AddIntConstant(mod, "UNCHANGED", EXPOSURE_UNCHANGED) < 0
        || PyModule_AddIntConstant(mod, "DECLINED", EXPOSURE_DECLINED) < 0
        || PyModule_AddIntConstant(mod, "CONSTANTS", K_COUNT) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
