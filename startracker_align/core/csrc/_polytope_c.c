/*
 * _polytope_c.c -- compiled kernel of core/polytope.py (FeasiblePolytope): the Python entry
 * points (argument parsing and exact shape checks through the buffer protocol; no output may
 * share memory with another argument: ValueError, before any work); the computations, and the
 * account of how they reproduce the numpy reference bit for bit, are in polytope_impl.h
 * (shared with _exposure_c.c).
 */
#include "polytope_impl.h"

/* intersect(normals (m,3), offsets (m,), vertices (N,3), rows (n,3), beta (n,),
 *           out_normals (F,3), out_offsets (F,), out_vertices (V,3)[, out_source (V,) int64])
 *           -> (status, m', N')
 * See the ST_* codes; on ST_CAPACITY (m', N') are the sizes needed. out_source (optional,
 * written with the vertices on ST_DONE and ST_EULER_FAILED): for each output vertex the row of
 * the input vertex it is (the same bytes, carried over), -1 for a new one. */
static PyObject *py_intersect(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[9];
    o[8] = Py_None;
    if (!PyArg_ParseTuple(args, "OOOOOOOO|O", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8])) {
        return NULL;
    }
    sta_buffer buf[9];
    for (int q = 0; q < 9; q++) {
        buf[q].held = 0;
    }
    PyObject *result = NULL;
    Py_ssize_t sa[2] = {-1, 3}, sb[1] = {-1}, sv[2] = {-1, 3}, sr[2] = {-1, 3}, sbeta[1] = {-1};
    Py_ssize_t soa[2] = {-1, 3}, sob[1] = {-1}, sov[2] = {-1, 3};
    if (sta_get_f64(o[0], &buf[0], "normals", 2, sa, 0) != 0) {
        goto fail;
    }
    sb[0] = sa[0];
    if (sta_get_f64(o[1], &buf[1], "offsets", 1, sb, 0) != 0
        || sta_get_f64(o[2], &buf[2], "vertices", 2, sv, 0) != 0
        || sta_get_f64(o[3], &buf[3], "rows", 2, sr, 0) != 0) {
        goto fail;
    }
    sbeta[0] = sr[0];
    if (sta_get_f64(o[4], &buf[4], "beta", 1, sbeta, 0) != 0
        || sta_get_f64(o[5], &buf[5], "out_normals", 2, soa, 1) != 0) {
        goto fail;
    }
    sob[0] = soa[0];
    if (sta_get_f64(o[6], &buf[6], "out_offsets", 1, sob, 1) != 0
        || sta_get_f64(o[7], &buf[7], "out_vertices", 2, sov, 1) != 0) {
        goto fail;
    }
    Py_ssize_t sos[1] = {sov[0]};
    int want_source = o[8] != Py_None;
    if (want_source && sta_get_i64(o[8], &buf[8], "out_source", 1, sos, 1) != 0) {
        goto fail;
    }
    static const char *const names[9] = {"normals", "offsets", "vertices", "rows", "beta",
                                         "out_normals", "out_offsets", "out_vertices",
                                         "out_source"};
    static const unsigned char outputs[9] = {0, 0, 0, 0, 0, 1, 1, 1, 1};
    if (sta_outputs_disjoint(buf, outputs, names, 9, "intersect") != 0) {
        goto fail;
    }
    Py_ssize_t m = sa[0], nv0 = sv[0], n = sr[0];
    if (nv0 < 1 || m < 1) {
        PyErr_SetString(PyExc_ValueError, "intersect: expected at least one vertex and facet");
        goto fail;
    }
    int status = ST_UNCHANGED;
    Py_ssize_t m_out = 0, n_out = 0;
    if (poly_intersect_core(STA_F64(buf[0]), STA_F64(buf[1]), m, STA_F64(buf[2]), nv0,
                            STA_F64(buf[3]), STA_F64(buf[4]), n, STA_F64(buf[5]), soa[0],
                            STA_F64(buf[6]), STA_F64(buf[7]), sov[0],
                            want_source ? STA_I64(buf[8]) : NULL, &status, &m_out,
                            &n_out) != 0) {
        goto fail;
    }
    result = Py_BuildValue("(inn)", status, m_out, n_out);
fail:
    for (int q = 0; q < 9; q++) {
        sta_release(&buf[q]);
    }
    return result;
}

/* widened(normals (m,3), offsets (m,), vertices (N,3), distance, out_offsets (m,),
 *         out_vertices (N,3)) -> bool: the fast path of FeasiblePolytope.widened (every vertex
 * on exactly three facets, each moved to the solution of its three widened planes, all moved
 * vertices inside every widened facet); False: the caller enumerates by Qhull. */
static PyObject *py_widened(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[5];
    double dist;
    if (!PyArg_ParseTuple(args, "OOOdOO", &o[0], &o[1], &o[2], &dist, &o[3], &o[4])) {
        return NULL;
    }
    sta_buffer buf[5];
    for (int q = 0; q < 5; q++) {
        buf[q].held = 0;
    }
    PyObject *result = NULL;
    Py_ssize_t *cols = NULL;
    Py_ssize_t sa[2] = {-1, 3}, sb[1] = {-1}, sv[2] = {-1, 3}, sob[1] = {-1}, sov[2] = {-1, 3};
    if (sta_get_f64(o[0], &buf[0], "normals", 2, sa, 0) != 0) {
        goto fail;
    }
    sb[0] = sob[0] = sa[0];
    if (sta_get_f64(o[1], &buf[1], "offsets", 1, sb, 0) != 0
        || sta_get_f64(o[2], &buf[2], "vertices", 2, sv, 0) != 0) {
        goto fail;
    }
    sov[0] = sv[0];
    if (sta_get_f64(o[3], &buf[3], "out_offsets", 1, sob, 1) != 0
        || sta_get_f64(o[4], &buf[4], "out_vertices", 2, sov, 1) != 0) {
        goto fail;
    }
    static const char *const names[5] = {"normals", "offsets", "vertices", "out_offsets",
                                         "out_vertices"};
    static const unsigned char outputs[5] = {0, 0, 0, 1, 1};
    if (sta_outputs_disjoint(buf, outputs, names, 5, "widened") != 0) {
        goto fail;
    }
    if (sv[0] < 1) {
        PyErr_SetString(PyExc_ValueError, "widened: expected at least one vertex");
        goto fail;
    }
    {
        const double *a = STA_F64(buf[0]), *b = STA_F64(buf[1]), *v = STA_F64(buf[2]);
        double *b2 = STA_F64(buf[3]), *v2 = STA_F64(buf[4]);
        Py_ssize_t m = sa[0], nv = sv[0];
        double tol = tolerance(v, nv);
        double a_max = 0.0;
        for (Py_ssize_t q = 0; q < 3 * m; q++) {
            a_max = fmax(a_max, fabs(a[q]));
        }
        for (Py_ssize_t j = 0; j < m; j++) {
            b2[j] = b[j] + dist;
        }
        cols = malloc((size_t)nv * 3 * sizeof(Py_ssize_t));
        if (!cols) {
            PyErr_NoMemory();
            goto fail;
        }
        int ok = 1;
        for (Py_ssize_t i = 0; i < nv && ok; i++) {
            const double *vi = v + 3 * i;
            double s_bound = ((fabs(vi[0]) + fabs(vi[1])) + fabs(vi[2])) * a_max * (1.0 + 1e-15);
            int quick = ROUNDING_MARGIN * (s_bound + 3.0 * tol) < 0.5 * tol;  /* incidence_row */
            int deg = 0;
            for (Py_ssize_t j = 0; j < m && deg <= 3; j++) {
                double fast = dot_fast(vi, a + 3 * j) - b[j];
                if (quick && fabs(fast) > 2.0 * tol) {
                    continue;
                }
                if (on_plane(fast, vi, a + 3 * j, b[j], tol, s_bound)) {
                    if (deg < 3) {
                        cols[3 * i + deg] = j;
                    }
                    deg++;
                }
            }
            ok = deg == 3;
        }
        for (Py_ssize_t i = 0; i < nv && ok; i++) {
            double mat[9], rhs[3], c[3][3];
            int piv[2];
            for (int r = 0; r < 3; r++) {
                memcpy(mat + 3 * r, a + 3 * cols[3 * i + r], 3 * sizeof(double));
                rhs[r] = b2[cols[3 * i + r]];
            }
            if (lu3(mat, c, piv) != 0) {
                ok = -1;                    /* numpy raises LinAlgError: let the reference */
                break;
            }
            solve3(c, piv, rhs, v2 + 3 * i);
        }
        /* all(v2 @ a.T - b2 <= tol) */
        for (Py_ssize_t i = 0; i < nv && ok == 1; i++) {
            const double *vi = v2 + 3 * i;
            double s_bound = ((fabs(vi[0]) + fabs(vi[1])) + fabs(vi[2])) * a_max * (1.0 + 1e-15);
            for (Py_ssize_t j = 0; j < m && ok == 1; j++) {
                double fast = dot_fast(vi, a + 3 * j) - b2[j];
                double margin = ROUNDING_MARGIN * (s_bound + fabs(fast) + fabs(tol));
                if (fast < tol - margin) {
                    continue;
                }
                if (fast > tol + margin || !(dot_mm(vi, a + 3 * j) - b2[j] <= tol)) {
                    ok = 0;
                }
            }
        }
        result = PyLong_FromLong(ok);
    }
fail:
    for (int q = 0; q < 5; q++) {
        sta_release(&buf[q]);
    }
    free(cols);
    return result;
}

/* support_range(rows (n,3), vertices (N,3), lo (n,), hi (n,)): min/max of rows @ vertices.T */
static PyObject *py_support_range(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[4];
    if (!PyArg_ParseTuple(args, "OOOO", &o[0], &o[1], &o[2], &o[3])) {
        return NULL;
    }
    sta_buffer buf[4];
    for (int q = 0; q < 4; q++) {
        buf[q].held = 0;
    }
    PyObject *result = NULL;
    Py_ssize_t sr[2] = {-1, 3}, sv[2] = {-1, 3}, slo[1] = {-1}, shi[1] = {-1};
    if (sta_get_f64(o[0], &buf[0], "rows", 2, sr, 0) != 0
        || sta_get_f64(o[1], &buf[1], "vertices", 2, sv, 0) != 0) {
        goto fail;
    }
    slo[0] = shi[0] = sr[0];
    if (sta_get_f64(o[2], &buf[2], "lo", 1, slo, 1) != 0
        || sta_get_f64(o[3], &buf[3], "hi", 1, shi, 1) != 0) {
        goto fail;
    }
    static const char *const names[4] = {"rows", "vertices", "lo", "hi"};
    static const unsigned char outputs[4] = {0, 0, 1, 1};
    if (sta_outputs_disjoint(buf, outputs, names, 4, "support_range") != 0) {
        goto fail;
    }
    if (sv[0] < 1) {
        PyErr_SetString(PyExc_ValueError, "support_range: expected at least one vertex");
        goto fail;
    }
    if (poly_support_range_core(STA_F64(buf[0]), sr[0], STA_F64(buf[1]), sv[0], STA_F64(buf[2]),
                                STA_F64(buf[3])) != 0) {
        goto fail;
    }
    result = Py_BuildValue("");
fail:
    for (int q = 0; q < 4; q++) {
        sta_release(&buf[q]);
    }
    return result;
}

/* radius_about(vertices (N,3), point (3,)) -> float */
static PyObject *py_radius_about(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[2];
    if (!PyArg_ParseTuple(args, "OO", &o[0], &o[1])) {
        return NULL;
    }
    sta_buffer buf[2] = {{.held = 0}, {.held = 0}};
    PyObject *result = NULL;
    Py_ssize_t sv[2] = {-1, 3}, sp[1] = {3};
    if (sta_get_f64(o[0], &buf[0], "vertices", 2, sv, 0) != 0
        || sta_get_f64(o[1], &buf[1], "point", 1, sp, 0) != 0) {
        goto fail;
    }
    if (sv[0] < 1) {
        PyErr_SetString(PyExc_ValueError, "radius_about: expected at least one vertex");
        goto fail;
    }
    result = PyFloat_FromDouble(poly_radius_about_core(STA_F64(buf[0]), sv[0], STA_F64(buf[1])));
fail:
    sta_release(&buf[0]);
    sta_release(&buf[1]);
    return result;
}

/* centroid(vertices (N,3), out (3,)): the mean over rows */
static PyObject *py_centroid(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[2];
    if (!PyArg_ParseTuple(args, "OO", &o[0], &o[1])) {
        return NULL;
    }
    sta_buffer buf[2] = {{.held = 0}, {.held = 0}};
    PyObject *result = NULL;
    Py_ssize_t sv[2] = {-1, 3}, so[1] = {3};
    if (sta_get_f64(o[0], &buf[0], "vertices", 2, sv, 0) != 0
        || sta_get_f64(o[1], &buf[1], "out", 1, so, 1) != 0) {
        goto fail;
    }
    static const char *const names[2] = {"vertices", "out"};
    static const unsigned char outputs[2] = {0, 1};
    if (sta_outputs_disjoint(buf, outputs, names, 2, "centroid") != 0) {
        goto fail;
    }
    if (sv[0] < 1) {
        PyErr_SetString(PyExc_ValueError, "centroid: expected at least one vertex");
        goto fail;
    }
    {
        const double *v = STA_F64(buf[0]);
        double *c = STA_F64(buf[1]);
        double acc[3] = {v[0], v[1], v[2]};
        for (Py_ssize_t i = 1; i < sv[0]; i++) {
            for (int k = 0; k < 3; k++) {
                acc[k] += v[3 * i + k];
            }
        }
        for (int k = 0; k < 3; k++) {
            c[k] = acc[k] / (double)sv[0];
        }
    }
    result = Py_BuildValue("");
fail:
    sta_release(&buf[0]);
    sta_release(&buf[1]);
    return result;
}

/* tolerance(vertices (N,3)) -> float: _tolerance (exposed for the equivalence test) */
static PyObject *py_tolerance(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o;
    if (!PyArg_ParseTuple(args, "O", &o)) {
        return NULL;
    }
    sta_buffer buf = {.held = 0};
    Py_ssize_t sv[2] = {-1, 3};
    if (sta_get_f64(o, &buf, "vertices", 2, sv, 0) != 0) {
        return NULL;
    }
    PyObject *result = NULL;
    if (sv[0] < 1) {
        PyErr_SetString(PyExc_ValueError, "tolerance: expected at least one vertex");
    } else {
        result = PyFloat_FromDouble(tolerance(STA_F64(buf), sv[0]));
    }
    sta_release(&buf);
    return result;
}

/* solve3(mats (k,3,3), rhs (k,3), x (k,3), det (k,)): np.linalg.solve and np.linalg.det of
 * each system (exposed for the equivalence test); x is NaN where singular. */
static PyObject *py_solve3(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o[4];
    if (!PyArg_ParseTuple(args, "OOOO", &o[0], &o[1], &o[2], &o[3])) {
        return NULL;
    }
    sta_buffer buf[4];
    for (int q = 0; q < 4; q++) {
        buf[q].held = 0;
    }
    PyObject *result = NULL;
    Py_ssize_t sm[3] = {-1, 3, 3}, sr[2] = {-1, 3}, sx[2] = {-1, 3}, sd[1] = {-1};
    if (sta_get_f64(o[0], &buf[0], "mats", 3, sm, 0) != 0) {
        goto fail;
    }
    sr[0] = sx[0] = sd[0] = sm[0];
    if (sta_get_f64(o[1], &buf[1], "rhs", 2, sr, 0) != 0
        || sta_get_f64(o[2], &buf[2], "x", 2, sx, 1) != 0
        || sta_get_f64(o[3], &buf[3], "det", 1, sd, 1) != 0) {
        goto fail;
    }
    static const char *const names[4] = {"mats", "rhs", "x", "det"};
    static const unsigned char outputs[4] = {0, 0, 1, 1};
    if (sta_outputs_disjoint(buf, outputs, names, 4, "solve3") != 0) {
        goto fail;
    }
    for (Py_ssize_t i = 0; i < sm[0]; i++) {
        double c[3][3];
        int piv[2];
        int info = lu3(STA_F64(buf[0]) + 9 * i, c, piv);
        STA_F64(buf[3])[i] = det3(c, piv, info);
        if (info == 0) {
            solve3(c, piv, STA_F64(buf[1]) + 3 * i, STA_F64(buf[2]) + 3 * i);
        } else {
            for (int q = 0; q < 3; q++) {
                STA_F64(buf[2])[3 * i + q] = NAN;
            }
        }
    }
    result = Py_BuildValue("");
fail:
    for (int q = 0; q < 4; q++) {
        sta_release(&buf[q]);
    }
    return result;
}

static PyMethodDef methods[] = {
    {"intersect", py_intersect, METH_VARARGS,
     "intersect(normals, offsets, vertices, rows, beta, out_normals, out_offsets, "
     "out_vertices[, out_source]) -> (status, m, n): FeasiblePolytope.intersect up to its "
     "Qhull/cap paths; out_source: each output vertex's input row, -1 for a new one."},
    {"widened", py_widened, METH_VARARGS,
     "widened(normals, offsets, vertices, distance, out_offsets, out_vertices) -> 1 | 0 | -1: "
     "the fast path of FeasiblePolytope.widened (0: Qhull next; -1: a singular system)."},
    {"support_range", py_support_range, METH_VARARGS,
     "support_range(rows, vertices, lo, hi): min/max over the vertices of each row's h v."},
    {"radius_about", py_radius_about, METH_VARARGS,
     "radius_about(vertices, point) -> max |v - point|."},
    {"centroid", py_centroid, METH_VARARGS, "centroid(vertices, out): mean of the rows."},
    {"tolerance", py_tolerance, METH_VARARGS, "tolerance(vertices) -> polytope._tolerance."},
    {"solve3", py_solve3, METH_VARARGS,
     "solve3(mats, rhs, x, det): np.linalg.solve and det of 3 x 3 systems."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_polytope_c",
    "Compiled kernel of core/polytope.py (FeasiblePolytope.intersect and its queries).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__polytope_c(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL) {
        return NULL;
    }
    if (PyModule_AddIntConstant(mod, "ST_UNCHANGED", ST_UNCHANGED) < 0
        || PyModule_AddIntConstant(mod, "ST_DONE", ST_DONE) < 0
        || PyModule_AddIntConstant(mod, "ST_EULER_FAILED", ST_EULER_FAILED) < 0
        || PyModule_AddIntConstant(mod, "ST_EMPTY", ST_EMPTY) < 0
        || PyModule_AddIntConstant(mod, "ST_REFERENCE", ST_REFERENCE) < 0
        || PyModule_AddIntConstant(mod, "ST_CAPACITY", ST_CAPACITY) < 0
        || PyModule_AddIntConstant(mod, "DEDUPE_GRID_MIN", DEDUPE_GRID_MIN) < 0
        || PyModule_AddObject(mod, "INCIDENCE_RTOL", PyFloat_FromDouble(INCIDENCE_RTOL)) < 0
        || PyModule_AddObject(mod, "POSITION_RTOL", PyFloat_FromDouble(POSITION_RTOL)) < 0
        || PyModule_AddObject(mod, "DETERMINANT_MIN", PyFloat_FromDouble(DETERMINANT_MIN)) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
