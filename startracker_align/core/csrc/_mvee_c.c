/*
 * _mvee_c.c -- compiled kernel of core/mvee.py: the Python entry points (argument parsing and
 * exact shape checks through the buffer protocol; no output may share memory with another
 * argument: ValueError, before any work); the fit itself, and how it follows the numpy
 * reference, is in mvee_impl.h (shared with _exposure_c.c).
 */
#include "mvee_impl.h"

/* ---- the Python entry ----------------------------------------------------------------------- */

static const char fit_doc[] =
    "fit(points, center, weights, kappa_target, max_iterations, resync_period,\n"
    "    warm_min_condition, certified_min_condition, certified_rtol, containment_margin,\n"
    "    containment_margin_max, out_weights, out_center, out_shape)\n"
    "    -> (status, iterations, volume_ratio_bound, margin)\n\n"
    "One fit of core/mvee.py: center None -> mvee (free centre, lifted to R^4), else\n"
    "mvee_centered about center (3,). points (N, 3), weights (N,) or None (cold start),\n"
    "outputs (N,), (3,), (3, 3) float64 written in place. status 0: done; 1: run the numpy\n"
    "reference for this call (a non-finite input, a matrix that is not numerically SPD, or a\n"
    "containment margin above containment_margin_max). margin: the factor on m_max minus 1.";

static PyObject *mv_fit(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o_points, *o_center, *o_weights, *o_uw, *o_uc, *o_us;
    mv_params prm;
    if (!PyArg_ParseTuple(args, "OOOdnndddddOOO", &o_points, &o_center, &o_weights,
                          &prm.kappa_target, &prm.max_iterations, &prm.resync_period,
                          &prm.warm_min_condition, &prm.certified_min_condition,
                          &prm.certified_rtol, &prm.containment_margin,
                          &prm.containment_margin_max, &o_uw, &o_uc, &o_us)) {
        return NULL;
    }
    if (prm.max_iterations < 1 || prm.resync_period < 1) {
        PyErr_SetString(PyExc_ValueError, "max_iterations and resync_period must be >= 1");
        return NULL;
    }
    enum { POINTS, CENTER, WEIGHTS, OUT_W, OUT_C, OUT_S, NBUF };
    static const char *const names[NBUF] = {"points", "center", "weights", "out_weights",
                                            "out_center", "out_shape"};
    static const unsigned char outputs[NBUF] = {[OUT_W] = 1, [OUT_C] = 1, [OUT_S] = 1};
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    int status = MV_USE_REFERENCE;
    Py_ssize_t iterations = 0;
    double ratio = 0.0;
    double margin = 0.0;
    const int centered = o_center != Py_None;

    Py_ssize_t sh_points[2] = {-1, MV_DIM};
    if (sta_get_f64(o_points, &b[POINTS], "points", 2, sh_points, 0) != 0) {
        goto done;
    }
    const Py_ssize_t npts = sh_points[0];
    Py_ssize_t sh_c[1] = {MV_DIM};
    if (centered && sta_get_f64(o_center, &b[CENTER], "center", 1, sh_c, 0) != 0) {
        goto done;
    }
    Py_ssize_t sh_w[1] = {npts};
    if (o_weights != Py_None && sta_get_f64(o_weights, &b[WEIGHTS], "weights", 1, sh_w, 0) != 0) {
        goto done;
    }
    Py_ssize_t sh_uw[1] = {npts};
    Py_ssize_t sh_uc[1] = {MV_DIM};
    Py_ssize_t sh_us[2] = {MV_DIM, MV_DIM};
    if (sta_get_f64(o_uw, &b[OUT_W], "out_weights", 1, sh_uw, 1) != 0 ||
        sta_get_f64(o_uc, &b[OUT_C], "out_center", 1, sh_uc, 1) != 0 ||
        sta_get_f64(o_us, &b[OUT_S], "out_shape", 2, sh_us, 1) != 0) {
        goto done;
    }
    if (sta_outputs_disjoint(b, outputs, names, NBUF, "fit") != 0) {
        goto done;
    }
    if (npts < (centered ? MV_DIM : MV_DIM + 1)) {
        PyErr_Format(PyExc_ValueError, "Expected at least %d points, got %zd",
                     centered ? MV_DIM : MV_DIM + 1, npts);
        goto done;
    }
    const double *v = STA_F64(b[POINTS]);
    const double *w = o_weights != Py_None ? STA_F64(b[WEIGHTS]) : NULL;
    double *u = STA_F64(b[OUT_W]);
    double *center_out = STA_F64(b[OUT_C]);
    double *shape_out = STA_F64(b[OUT_S]);
    if (mv_fit_core(v, npts, centered ? STA_F64(b[CENTER]) : NULL, w, &prm, u, center_out,
                    shape_out, &status, &iterations, &ratio, &margin) != 0) {
        goto done;
    }
    result = Py_BuildValue("(indd)", status, iterations, ratio, margin);
done:
    for (int q = 0; q < NBUF; q++) {
        sta_release(&b[q]);
    }
    return result;
}

static const char max_mahalanobis2_doc[] =
    "max_mahalanobis2(points, center, shape) -> float | None\n\n"
    "max_i (v_i - c)^T P^-1 (v_i - c) over the rows of points (N >= 1, 3) for center (3,) and\n"
    "shape P (3, 3): |L^-1 (v_i - c)|^2 with P = L L^T (the containment check of the estimators'\n"
    "ellipsoid fit). None when P is not numerically positive definite (a Cholesky pivot below\n"
    "64 eps of the largest diagonal element) or a value is not finite: the caller then runs its\n"
    "numpy reference, which decides.";

static PyObject *mv_max_mahalanobis2_py(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o_points, *o_center, *o_shape;
    if (!PyArg_ParseTuple(args, "OOO", &o_points, &o_center, &o_shape)) {
        return NULL;
    }
    sta_buffer b_p, b_c, b_s;
    b_p.held = b_c.held = b_s.held = 0;
    Py_ssize_t sp[2] = {-1, MV_DIM}, sc[1] = {MV_DIM}, ss[2] = {MV_DIM, MV_DIM};
    PyObject *result = NULL;
    if (sta_get_f64(o_points, &b_p, "points", 2, sp, 0) != 0
        || sta_get_f64(o_center, &b_c, "center", 1, sc, 0) != 0
        || sta_get_f64(o_shape, &b_s, "shape", 2, ss, 0) != 0) {
        goto done;
    }
    Py_ssize_t n = sp[0];
    if (n < 1) {
        PyErr_SetString(PyExc_ValueError, "max_mahalanobis2: expected at least one point");
        goto done;
    }
    double m_max = 0.0;
    int rc = mv_max_mahalanobis2_points(STA_F64(b_p), n, STA_F64(b_c), STA_F64(b_s), &m_max);
    if (rc == 0) {
        result = PyFloat_FromDouble(m_max);
    } else if (rc == 1) {
        result = Py_None;
        Py_INCREF(result);
    }
done:
    sta_release(&b_p);
    sta_release(&b_c);
    sta_release(&b_s);
    return result;
}

static const char containment_factor_doc[] =
    "containment_factor(s, m_max, rows_rounding, centre_bound, containment_margin,\n"
    "                   containment_margin_max)\n"
    "    -> float | None\n\n"
    "The containment factor fit() applies to m_max for the moment matrix s (3, 3): its Cholesky\n"
    "factor, then mvee._containment_factor's operations (the test of the two backends' factor,\n"
    "bit for bit). None when s is not numerically positive definite or the margin exceeds\n"
    "containment_margin_max (the reference raises LinAlgError there).";

static PyObject *mv_containment_factor_py(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o_s;
    double m_max, rows_rounding, centre_bound;
    mv_params prm = {0};
    if (!PyArg_ParseTuple(args, "Oddddd", &o_s, &m_max, &rows_rounding, &centre_bound,
                          &prm.containment_margin, &prm.containment_margin_max)) {
        return NULL;
    }
    sta_buffer b_s = {0};
    Py_ssize_t ss[2] = {MV_DIM, MV_DIM};
    if (sta_get_f64(o_s, &b_s, "s", 2, ss, 0) != 0) {
        return NULL;
    }
    double l[MV_DIM * MV_DIM];
    double factor = -1.0;
    if (mv_cholesky(STA_F64(b_s), MV_DIM, l) == 0) {
        factor = mv_containment_factor(l, m_max, rows_rounding, centre_bound, &prm);
    }
    sta_release(&b_s);
    if (!(factor > 0.0)) {
        Py_RETURN_NONE;
    }
    return PyFloat_FromDouble(factor);
}

static PyMethodDef mv_methods[] = {
    {"fit", mv_fit, METH_VARARGS, fit_doc},
    {"max_mahalanobis2", mv_max_mahalanobis2_py, METH_VARARGS, max_mahalanobis2_doc},
    {"containment_factor", mv_containment_factor_py, METH_VARARGS, containment_factor_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef mv_module = {
    PyModuleDef_HEAD_INIT,
    "_mvee_c",
    "Compiled kernel of startracker_align.core.mvee (the numpy code there is the reference).",
    -1,
    mv_methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__mvee_c(void)
{
    return PyModule_Create(&mv_module);
}
