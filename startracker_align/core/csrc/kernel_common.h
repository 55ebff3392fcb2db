/*
 * kernel_common.h -- the one way the compiled kernels of startracker_align.core read and write
 * numpy arrays: the Python buffer protocol (no numpy headers, so `pip install` and
 * `colcon build` need only a C compiler and Python.h).
 *
 * Rules every kernel follows (docs/architecture.md, "Compiled kernels"):
 *   - inputs are C-contiguous float64 (format "d") or int64 (format "q"/"l") buffers whose
 *     shape the kernel checks exactly; a mismatch raises ValueError, never reads out of bounds;
 *   - outputs are written into caller-allocated writable buffers (no allocation per call in C,
 *     no Python objects created in the arithmetic), and no output may share a byte with another
 *     argument (sta_outputs_disjoint, called once every buffer is taken, before any work);
 *   - plain IEEE double arithmetic in the order of the numpy reference where it is cheap to do
 *     so; the build uses no -ffast-math (setup.py), so the results do not depend on the flags;
 *   - the numpy implementation stays the reference (core/kernels.py switches between them) and
 *     a property test compares the two on random inputs.
 */
#ifndef STARTRACKER_ALIGN_KERNEL_COMMON_H
#define STARTRACKER_ALIGN_KERNEL_COMMON_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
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

/* Whether the bytes of `a` and `b` overlap (an empty buffer overlaps nothing). The ranges are
 * compared as integers: comparing pointers into different objects is undefined in C. */
static inline int sta_overlap(const Py_buffer *a, const Py_buffer *b)
{
    if (a->len <= 0 || b->len <= 0) {
        return 0;
    }
    const uintptr_t a_lo = (uintptr_t)a->buf, a_hi = a_lo + (uintptr_t)a->len;
    const uintptr_t b_lo = (uintptr_t)b->buf, b_hi = b_lo + (uintptr_t)b->len;
    return a_lo < b_hi && b_lo < a_hi;
}

/* The most buffers sta_outputs_disjoint takes (its ranges are on the stack). */
#define STA_MAX_BUFFERS 64

/* Whether no output (is_output[q] != 0) among the `count` buffers b[] shares a byte with any
 * other buffer taken (b[q].held; untaken ones, e.g. an optional argument passed as None, are
 * skipped, and so are empty ones). 0, or -1 with ValueError "<func>: <output> overlaps <other>
 * (outputs must be arrays of their own)" naming the first such pair in argument order (the
 * output first; of two outputs, the earlier). Why: an output that aliases an input (or another
 * output) changes it under the kernel between its checks and its reads -- a star index, a
 * source row -- and can make it read out of bounds; and the computations assume C's
 * no-aliasing of their arguments (the numpy references never write their inputs). Inputs may
 * share memory with each other (nothing writes them). Call it once every buffer is taken and
 * its shape checked, before any work; count <= STA_MAX_BUFFERS (else SystemError).
 *
 * The usual call has no overlap, so it is made cheap: the byte ranges gathered as 64-bit
 * integers, outputs first, then every output against every later range without a branch:
 * [a, b) and [c, d) overlap iff a < d and c < b, i.e. iff a - d and c - b are both negative,
 * exact while every address is below 2^62 (user-space addresses; else the exact search
 * alone), and the sign bits OR-ed over the pairs (64-bit subtract/and/or: SSE2 vectorises it,
 * it has no 64-bit compare). Measured (this VM, 2026-12-16): ~50 ns for build's 16 buffers,
 * ~165 ns for hybrid_step's 34, against ~130 and ~700 for a compare and branch a pair and
 * ~620 for _exposure_c's former private check. Only when some pair overlaps, the pairs again
 * in argument order for the message. */
static inline int sta_outputs_disjoint(const sta_buffer *b, const unsigned char *is_output,
                                       const char *const *names, int count, const char *func)
{
    if (count > STA_MAX_BUFFERS) {
        PyErr_Format(PyExc_SystemError, "%s: more than %d buffers to check", func,
                     STA_MAX_BUFFERS);
        return -1;
    }
    /* the ranges as integers (comparing pointers into different objects is undefined):
     * outputs at [0, n_out), the other buffers at [first_in, STA_MAX_BUFFERS) */
    uint64_t lo[STA_MAX_BUFFERS], hi[STA_MAX_BUFFERS], top = 0;
    int n_out = 0, first_in = STA_MAX_BUFFERS;
    for (int q = 0; q < count; q++) {
        if (!b[q].held || b[q].view.len <= 0) {
            continue;
        }
        const int k = is_output[q] ? n_out++ : --first_in;
        lo[k] = (uint64_t)(uintptr_t)b[q].view.buf;
        hi[k] = lo[k] + (uint64_t)b[q].view.len;
        top |= hi[k];
    }
    if ((top >> 62) == 0) {
        uint64_t negative = 0;          /* bit 63: some output range overlaps a later one */
        for (int p = 0; p < n_out; p++) {
            const uint64_t lo_p = lo[p], hi_p = hi[p];
            for (int q = p + 1; q < n_out; q++) {
                negative |= (lo_p - hi[q]) & (lo[q] - hi_p);
            }
            for (int q = first_in; q < STA_MAX_BUFFERS; q++) {
                negative |= (lo_p - hi[q]) & (lo[q] - hi_p);
            }
        }
        if ((negative >> 63) == 0) {
            return 0;
        }
    }
    /* the exact search, in argument order (the message's pair) */
    for (int p = 0; p < count; p++) {
        if (!is_output[p] || !b[p].held) {
            continue;
        }
        for (int q = 0; q < count; q++) {
            /* a pair of outputs is named from the earlier one */
            if (q == p || !b[q].held || (is_output[q] && q < p)) {
                continue;
            }
            if (sta_overlap(&b[p].view, &b[q].view)) {
                PyErr_Format(PyExc_ValueError,
                             "%s: %s overlaps %s (outputs must be arrays of their own)", func,
                             names[p], names[q]);
                return -1;
            }
        }
    }
    return 0;
}

#define STA_F64(b) ((double *)(b).view.buf)
#define STA_I64(b) ((long long *)(b).view.buf)

#endif /* STARTRACKER_ALIGN_KERNEL_COMMON_H */
