/*
 * kernel_common.h -- the one way the compiled kernels of startracker_align.core read and write
 * numpy arrays: the Python buffer protocol (no numpy headers, so `pip install` and
 * `colcon build` need only a C compiler and Python.h).
 *
 * Rules every kernel follows (docs/architecture.md, "Compiled kernels"):
 *   - inputs are C-contiguous float64 (format "d") or int64 (format "q"/"l") buffers whose
 *     shape the kernel checks exactly; a mismatch raises ValueError, never reads out of bounds;
 *   - outputs are written into caller-allocated writable buffers (no allocation per call in C,
 *     no Python objects created in the arithmetic);
 *   - plain IEEE double arithmetic in the order of the numpy reference where it is cheap to do
 *     so; the build uses no -ffast-math (setup.py), so the results do not depend on the flags;
 *   - the numpy implementation stays the reference (core/kernels.py switches between them) and
 *     a property test compares the two on random inputs.
 */
#ifndef STARTRACKER_ALIGN_KERNEL_COMMON_H
#define STARTRACKER_ALIGN_KERNEL_COMMON_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

/* A float64 view of one argument. */
typedef struct {
    Py_buffer view;
    int held;
} sta_buffer;

/* Release a buffer taken by sta_get_f64 / sta_get_i64 (safe on one never taken). */
static inline void sta_release(sta_buffer *b)
{
    if (b->held) {
        PyBuffer_Release(&b->view);
        b->held = 0;
    }
}

/* Take `obj` as a C-contiguous buffer of `itemsize`-byte items of one of `formats`, with
 * `ndim` dimensions; shape[k] >= 0 is checked exactly, shape[k] < 0 is free and written back.
 * Returns 0, or -1 with ValueError/TypeError set. */
static inline int sta_get(PyObject *obj, sta_buffer *b, const char *name, const char *formats,
                          Py_ssize_t itemsize, int ndim, Py_ssize_t *shape, int writable)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, flags) != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous%s array", name,
                     writable ? " writable" : "");
        return -1;
    }
    b->held = 1;
    const char *fmt = b->view.format ? b->view.format : "B";
    if (fmt[0] == '<' || fmt[0] == '=' || fmt[0] == '@') {
        fmt++;
    }
    if (b->view.itemsize != itemsize || strlen(fmt) != 1 || strchr(formats, fmt[0]) == NULL) {
        PyErr_Format(PyExc_ValueError, "%s must have dtype of %zd-byte items '%s', got '%s'",
                     name, itemsize, formats, b->view.format ? b->view.format : "B");
        sta_release(b);
        return -1;
    }
    if (b->view.ndim != ndim) {
        PyErr_Format(PyExc_ValueError, "%s must have %d dimensions, got %d", name, ndim,
                     b->view.ndim);
        sta_release(b);
        return -1;
    }
    for (int k = 0; k < ndim; k++) {
        if (shape[k] >= 0 && b->view.shape[k] != shape[k]) {
            PyErr_Format(PyExc_ValueError, "%s: dimension %d must be %zd, got %zd", name, k,
                         shape[k], b->view.shape[k]);
            sta_release(b);
            return -1;
        }
        shape[k] = b->view.shape[k];
    }
    return 0;
}

/* float64 array argument (see sta_get). */
static inline int sta_get_f64(PyObject *obj, sta_buffer *b, const char *name, int ndim,
                              Py_ssize_t *shape, int writable)
{
    return sta_get(obj, b, name, "d", 8, ndim, shape, writable);
}

/* int64 array argument (see sta_get). */
static inline int sta_get_i64(PyObject *obj, sta_buffer *b, const char *name, int ndim,
                              Py_ssize_t *shape, int writable)
{
    return sta_get(obj, b, name, "ql", 8, ndim, shape, writable);
}

#define STA_F64(b) ((double *)(b).view.buf)
#define STA_I64(b) ((long long *)(b).view.buf)

#endif /* STARTRACKER_ALIGN_KERNEL_COMMON_H */
