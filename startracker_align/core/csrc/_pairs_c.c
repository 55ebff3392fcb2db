/*
 * _pairs_c.c -- compiled kernel of the per-exposure pair numerics (issue 11): the Python entry
 * points (argument parsing, exact shape and star-index checks through the buffer protocol of
 * kernel_common.h, no output sharing memory with another argument: ValueError, before any
 * work); the computations are pairs_impl.h's (shared with _exposure_c.c), where the numpy
 * references each follows are listed.
 *
 *   build()           pairs_build_core        measurement.build_pair_measurements
 *   information()     pairs_information_core  estimators._pair_information
 *   strips()          pairs_strips_core       FeasibleSetFilter._consistency, _strip_halfspaces
 *   gls_assimilate()  pairs_gls_core          GlsEstimator.assimilate
 */
#include "pairs_impl.h"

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
    (void)self;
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
    static const char *const names[NBUF] = {
        "ref_meas", "ref_cat", "other_meas", "other_cat", "q_nom", "theta", "i", "j",
        "innovation", "h", "noise_bound", "cos_cat", "r_meas", "s_hat", "linear"};
    static const unsigned char outputs[NBUF] = {
        [INNOV] = 1, [H] = 1, [NOISE] = 1, [COSCAT] = 1, [RMEAS] = 1, [SHAT] = 1, [LINEAR] = 1};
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
    if (sta_outputs_disjoint(b, outputs, names, NBUF, "build") != 0) goto fail;
    const Py_ssize_t m1 = s_rm[0], m2 = s_om[0];
    const long long *ii = STA_I64(b[I_IDX]), *jj = STA_I64(b[J_IDX]);
    if (check_indices(ii, n, m1, "i") != 0 || check_indices(jj, n, m2, "j") != 0) goto fail;

    pairs_build_core(STA_F64(b[REF_MEAS]), STA_F64(b[REF_CAT]), STA_F64(b[OTH_MEAS]),
                     STA_F64(b[OTH_CAT]), STA_F64(b[QNOM]), STA_F64(b[THETA]), d, ii, jj, n,
                     STA_F64(b[INNOV]), STA_F64(b[H]), STA_F64(b[NOISE]), STA_F64(b[COSCAT]),
                     STA_F64(b[RMEAS]), STA_F64(b[SHAT]),
                     want_linear ? STA_F64(b[LINEAR]) : NULL);
    release_all(b, NBUF);
    Py_RETURN_NONE;
fail:
    release_all(b, NBUF);
    return NULL;
}

/* --- information ------------------------------------------------------------------------------ */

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
    (void)self;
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
    static const char *const names[NBUF] = {
        "ref_meas", "other_meas", "q_nom", "theta", "ref_index", "other_index", "r_meas",
        "s_hat", "h", "y", "info", "vec"};
    static const unsigned char outputs[NBUF] = {[INFO] = 1, [VEC] = 1};
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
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
    if (sta_outputs_disjoint(b, outputs, names, NBUF, "information") != 0) goto fail;
    const Py_ssize_t m1 = s_rm[0], m2 = s_om[0];
    const long long *ri = STA_I64(b[RIDX]), *oi = STA_I64(b[OIDX]);
    if (check_indices(ri, n, m1, "ref_index") != 0 ||
        check_indices(oi, n, m2, "other_index") != 0) goto fail;
    int status = pairs_information_core(
        STA_F64(b[REF_MEAS]), m1, STA_F64(b[OTH_MEAS]), m2, STA_F64(b[QNOM]), STA_F64(b[THETA]),
        sigma_ref, model_ref, sigma_other, model_other, ri, oi, n, STA_F64(b[RMEAS]),
        STA_F64(b[SHAT]), STA_F64(b[H]), STA_F64(b[Y]), STA_F64(b[INFO]), STA_F64(b[VEC]));
    release_all(b, NBUF);
    return status < 0 ? NULL : PyLong_FromLong(status);
fail:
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
    (void)self;
    PyObject *o[9];
    double lin_term, rtol;
    if (!PyArg_ParseTuple(args, "OOOOOddOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &lin_term,
                          &rtol, &o[5], &o[6], &o[7], &o[8])) {
        return NULL;
    }
    enum { H, Y, NOISE, LO, HI, DELTA, BAD, ROWS, OFFS, NBUF };
    static const char *const names[NBUF] = {"h", "y", "noise_bound", "lo", "hi", "delta", "bad",
                                            "rows", "offsets"};
    static const unsigned char outputs[NBUF] = {[DELTA] = 1, [BAD] = 1, [ROWS] = 1, [OFFS] = 1};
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
    if (sta_outputs_disjoint(b, outputs, names, NBUF, "strips") != 0) goto fail;
    Py_ssize_t n_bad = pairs_strips_core(STA_F64(b[H]), STA_F64(b[Y]), STA_F64(b[NOISE]),
                                         STA_F64(b[LO]), STA_F64(b[HI]), n, lin_term, rtol,
                                         STA_F64(b[DELTA]), (unsigned char *)b[BAD].view.buf,
                                         STA_F64(b[ROWS]), STA_F64(b[OFFS]));
    release_all(b, NBUF);
    return PyLong_FromSsize_t(n_bad);
fail:
    release_all(b, NBUF);
    return NULL;
}

/* --- gls_assimilate ---------------------------------------------------------------------------- */

PyDoc_STRVAR(gls_assimilate_doc,
"gls_assimilate(information, info_vector, info, vec, scale, out_information, out_vector,\n"
"               out_theta, out_covariance, out_shape) -> status\n\n"
"GlsEstimator.assimilate after the pair information: L = symmetrize(information + info),\n"
"eta = info_vector + vec, theta = solve(L, eta), covariance = inv(L), shape = scale *\n"
"covariance; (3, 3) and (3,) float64, outputs written in place, as numpy computes them.\n"
"status 0, or LAPACK's info (a zero pivot: the caller's numpy reference raises).");

static PyObject *pairs_gls_assimilate(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[9];
    double scale;
    if (!PyArg_ParseTuple(args, "OOOOdOOOOO", &o[0], &o[1], &o[2], &o[3], &scale, &o[4], &o[5],
                          &o[6], &o[7], &o[8])) {
        return NULL;
    }
    enum { LAM, ETA, INFO, VEC, OLAM, OETA, OTH, OCOV, OSH, NBUF };
    static const char *const names[NBUF] = {"information", "info_vector", "info", "vec",
                                            "out_information", "out_vector", "out_theta",
                                            "out_covariance", "out_shape"};
    static const int is_matrix[NBUF] = {1, 0, 1, 0, 1, 0, 0, 1, 1};
    static const unsigned char outputs[NBUF] = {[OLAM] = 1, [OETA] = 1, [OTH] = 1, [OCOV] = 1,
                                                [OSH] = 1};
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    for (int k = 0; k < NBUF; k++) {
        Py_ssize_t sm[2] = {3, 3}, sv[1] = {3};
        if (sta_get_f64(o[k], &b[k], names[k], is_matrix[k] ? 2 : 1, is_matrix[k] ? sm : sv,
                        k >= OLAM) != 0) {
            goto fail;
        }
    }
    if (sta_outputs_disjoint(b, outputs, names, NBUF, "gls_assimilate") != 0) goto fail;
    int status = pairs_gls_core(STA_F64(b[LAM]), STA_F64(b[ETA]), STA_F64(b[INFO]),
                                STA_F64(b[VEC]), scale, STA_F64(b[OLAM]), STA_F64(b[OETA]),
                                STA_F64(b[OTH]), STA_F64(b[OCOV]), STA_F64(b[OSH]));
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
