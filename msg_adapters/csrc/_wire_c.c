/*
 * _wire_c.c -- the compiled one-step reader of the two tracker message types (issue 11):
 * serialized CDR bytes of geometry_msgs/QuaternionStamped and of the contract's stars
 * sensor_msgs/PointCloud2 straight to the values of msg_adapters.wire's Python readers.
 *
 * Rule ("proven valid or decline"): a function returns values only for bytes on which every
 * check of the Python reader it accelerates passes; anything else -- another encapsulation, a
 * length past the end, another frame, a field list other than the contract's exact one, padded
 * rows, an empty or too large cloud, a value at or past a tolerance -- is declined (None), and
 * msg_adapters.wire then runs its Python reader (the reference), which decides. The C accepts a
 * subset of what the Python reader accepts, and on that subset returns the same values bit for
 * bit (the bytes are copied, never converted).
 *
 * The unit tests use the reference's own floating-point operations in its order (the build
 * has no -ffast-math and, in ISO C mode, no contraction into fused multiply-adds):
 *   - quaternion (single reader, Python floats): sqrt(((x*x + y*y) + z*z) + w*w);
 *   - quaternion rows of the batch reader and star vectors, numpy einsum('ij,ij->i') on
 *     C-contiguous rows: numpy's sum_of_products_contig_contig_outstride0_two with 2-lane
 *     float64 vectors (x86-64 baseline SSE; one row is shorter than its unrolled loop, so it
 *     takes the tail): lanes (x*x + z*z, y*y [+ w*w]), then lane 0 + lane 1, i.e.
 *     (x*x + z*z) + y*y and (x*x + z*z) + (y*y + w*w). test/test_wire_c.py checks that order
 *     against np.einsum on this build, and the verdicts at the tolerance edge, ulp by ulp.
 *   then |sqrt(s) - 1| <= limit with limit = unit_tolerance - NORM_MARGIN formed by Python.
 *
 * Untrusted bytes: every read is bounded by a length test against the buffer size first
 * (sizes in 64-bit, products of 32-bit values cannot overflow), no global state, every buffer
 * and reference released on every path. The arrays written (quaternion's `out`, the arrays
 * stars' `alloc` makes) may share no byte with a message or with each other (ValueError,
 * kernel_common.h's sta_outputs_disjoint / sta_overlap, before any read): a row written would
 * otherwise change a message proven but not yet copied. A little-endian host is required for the byte copies;
 * elsewhere every function declines.
 */
#include "kernel_common.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(__BYTE_ORDER__) && defined(__ORDER_LITTLE_ENDIAN__) && \
    __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
#define WIRE_LITTLE_ENDIAN_HOST 1
#else
#define WIRE_LITTLE_ENDIAN_HOST 0
#endif

#define WIRE_NS_PER_S 1000000000LL
/* After the 4-byte encapsulation header: int32 sec, uint32 nanosec, uint32 len(frame_id). */
#define WIRE_HEAD_SIZE 16
#define WIRE_POINT_STEP 56
/* Star ids sorted on the stack up to this many points, malloc above. */
#define WIRE_STACK_IDS 256
/* quaternion_batch holds its messages' buffers on the stack up to this many, PyMem above. */
#define WIRE_STACK_VIEWS 32

static uint32_t rd_u32(const unsigned char *p)
{
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}

static int32_t rd_i32(const unsigned char *p)
{
    int32_t v;
    memcpy(&v, p, 4);
    return v;
}

static double rd_f64(const unsigned char *p)
{
    double v;
    memcpy(&v, p, 8);
    return v;
}

/* |sqrt(s) - 1| <= limit (a NaN fails). */
static int unit_ok(double sum_of_squares, double limit)
{
    return fabs(sqrt(sum_of_squares) - 1.0) <= limit;
}

/* The raw bytes of `obj` as a C-contiguous buffer; 0 (no error set) if it has none. */
static int get_bytes(PyObject *obj, Py_buffer *view)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS) != 0) {
        PyErr_Clear();
        return 0;
    }
    return 1;
}

/* The CDR_LE header and a std_msgs/Header with sec >= 0, nanosec < 1e9 and the frame_id bytes
 * (NUL included) equal to `want`: 1 with the stamp and the position after frame_id, else 0. */
static int read_header(const unsigned char *b, size_t n, const char *want, size_t want_len,
                       long long *stamp_ns, size_t *after)
{
    if (n < WIRE_HEAD_SIZE || b[0] != 0x00 || b[1] != 0x01) {
        return 0;
    }
    int32_t sec = rd_i32(b + 4);
    uint32_t nanosec = rd_u32(b + 8);
    uint32_t length = rd_u32(b + 12);
    if (sec < 0 || nanosec >= (uint32_t)WIRE_NS_PER_S) {
        return 0;
    }
    if ((size_t)length != want_len || want_len > n - WIRE_HEAD_SIZE ||
        memcmp(b + WIRE_HEAD_SIZE, want, want_len) != 0) {
        return 0;
    }
    *stamp_ns = (long long)sec * WIRE_NS_PER_S + (long long)nanosec;
    *after = WIRE_HEAD_SIZE + want_len;
    return 1;
}

/* Position `pos` rounded up to a multiple of 4 (the body starts at 4: 4-alignment in the body
 * is 4-alignment in the message). */
static size_t align4(size_t pos)
{
    return pos + ((4 - (pos & 3)) & 3);
}

/* -- QuaternionStamped --------------------------------------------------------------------- */

/* 1 and the stamp, q written to `q`, when the bytes pass every check of the Python reader
 * (`einsum_order`: the batch reader's norm, else the single reader's); else 0. */
static int read_quaternion(const unsigned char *b, size_t n, const char *want, size_t want_len,
                           double limit, int einsum_order, long long *stamp_ns, double *q)
{
    size_t end;
    if (!read_header(b, n, want, want_len, stamp_ns, &end)) {
        return 0;
    }
    size_t at = end + ((8 - ((end - 4) & 7)) & 7);     /* float64 aligned to 8 in the body */
    if (at > n || n - at < 32) {
        return 0;
    }
    double x = rd_f64(b + at), y = rd_f64(b + at + 8), z = rd_f64(b + at + 16),
           w = rd_f64(b + at + 24);
    /* the reference's order: math.sqrt(x*x + y*y + z*z + w*w) of Python floats, or the
     * batch's einsum (2 lanes: (x*x + z*z), (y*y + w*w), then their sum) */
    double s = einsum_order ? (x * x + z * z) + (y * y + w * w)
                            : ((x * x + y * y) + z * z) + w * w;
    if (!unit_ok(s, limit)) {
        return 0;
    }
    memcpy(q, b + at, 32);
    return 1;
}

/* A writable C-contiguous float64 buffer of `rows` x 4 (ValueError otherwise). */
static int get_quaternion_out(PyObject *obj, sta_buffer *out, Py_ssize_t rows, int ndim)
{
    Py_ssize_t shape[2] = {rows, 4};
    if (ndim == 1) {
        shape[0] = 4;
    }
    return sta_get_f64(obj, out, "out", ndim, shape, 1);
}

static PyObject *wire_quaternion(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *raw, *out_obj;
    const char *want;
    Py_ssize_t want_len;
    double limit;
    if (!PyArg_ParseTuple(args, "Oy#dO:quaternion", &raw, &want, &want_len, &limit, &out_obj)) {
        return NULL;
    }
    enum { RAW, OUT, NBUF };
    static const char *const names[NBUF] = {"raw", "out"};
    static const unsigned char outputs[NBUF] = {[OUT] = 1};
    sta_buffer b[NBUF];
    memset(b, 0, sizeof(b));
    if (get_quaternion_out(out_obj, &b[OUT], 4, 1) != 0) {
        return NULL;
    }
    b[RAW].held = WIRE_LITTLE_ENDIAN_HOST && get_bytes(raw, &b[RAW].view);
    if (sta_outputs_disjoint(b, outputs, names, NBUF, "quaternion") != 0) {
        sta_release(&b[RAW]);
        sta_release(&b[OUT]);
        return NULL;
    }
    long long stamp_ns = 0;
    int ok = 0;
    if (b[RAW].held) {
        ok = read_quaternion((const unsigned char *)b[RAW].view.buf, (size_t)b[RAW].view.len,
                             want, (size_t)want_len, limit, 0, &stamp_ns, STA_F64(b[OUT]));
    }
    sta_release(&b[RAW]);
    sta_release(&b[OUT]);
    if (!ok) {
        Py_RETURN_NONE;
    }
    return PyLong_FromLongLong(stamp_ns);
}

static PyObject *wire_quaternion_batch(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *raws_obj, *out_obj;
    const char *want;
    Py_ssize_t want_len;
    double limit;
    if (!PyArg_ParseTuple(args, "Oy#dO:quaternion_batch", &raws_obj, &want, &want_len, &limit,
                          &out_obj)) {
        return NULL;
    }
    PyObject *raws = PySequence_Fast(raws_obj, "raws must be a sequence");
    if (raws == NULL) {
        return NULL;
    }
    Py_ssize_t count = PySequence_Fast_GET_SIZE(raws);
    PyObject **items = PySequence_Fast_ITEMS(raws);
    sta_buffer out;
    if (get_quaternion_out(out_obj, &out, count, 2) != 0) {
        Py_DECREF(raws);
        return NULL;
    }
    /* the Python batch reader's choice: one record decode (einsum norm) when every message is
     * `bytes` of one length that holds the header, the expected frame and the quaternion;
     * else message by message (the single reader's norm) */
    int homogeneous = count > 0;
    Py_ssize_t length = count > 0 && PyBytes_CheckExact(items[0]) ? PyBytes_GET_SIZE(items[0])
                                                                   : -1;
    for (Py_ssize_t i = 0; i < count && homogeneous; i++) {
        homogeneous = PyBytes_CheckExact(items[i]) && PyBytes_GET_SIZE(items[i]) == length;
    }
    if (homogeneous) {
        size_t end = WIRE_HEAD_SIZE + (size_t)want_len;
        size_t at = end + ((8 - ((end - 4) & 7)) & 7);
        homogeneous = at + 32 <= (size_t)length;
    }
    /* every message's bytes taken first, and none may share a byte with out (kernel_common.h,
     * sta_outputs_disjoint: a row written would change a message not yet read) */
    PyObject *stamps = NULL, *result = NULL;
    sta_buffer stack_views[WIRE_STACK_VIEWS];
    sta_buffer *views = stack_views;
    if (count > WIRE_STACK_VIEWS) {
        views = PyMem_Calloc((size_t)count, sizeof(sta_buffer));
        if (views == NULL) {
            PyErr_NoMemory();
            goto done;
        }
    } else {
        memset(stack_views, 0, sizeof(stack_views));
    }
    for (Py_ssize_t i = 0; i < count; i++) {
        views[i].held = WIRE_LITTLE_ENDIAN_HOST && get_bytes(items[i], &views[i].view);
        if (views[i].held && sta_overlap(&views[i].view, &out.view)) {
            PyErr_Format(PyExc_ValueError, "quaternion_batch: out overlaps raws[%zd] (outputs "
                         "must be arrays of their own)", i);
            goto done;
        }
    }
    stamps = PyList_New(count);
    if (stamps == NULL) {
        goto done;
    }
    double *q = STA_F64(out);
    for (Py_ssize_t i = 0; i < count; i++) {
        long long stamp_ns = 0;
        int ok = 0;
        if (views[i].held) {
            ok = read_quaternion((const unsigned char *)views[i].view.buf,
                                 (size_t)views[i].view.len, want, (size_t)want_len, limit,
                                 homogeneous, &stamp_ns, q + 4 * i);
        }
        PyObject *value = ok ? PyLong_FromLongLong(stamp_ns) : Py_NewRef(Py_None);
        if (value == NULL) {
            goto done;
        }
        PyList_SET_ITEM(stamps, i, value);
    }
    result = Py_BuildValue("(NO)", PyBool_FromLong(homogeneous), stamps);
done:
    if (views != NULL) {
        for (Py_ssize_t i = 0; i < count; i++) {
            sta_release(&views[i]);
        }
        if (views != stack_views) {
            PyMem_Free(views);
        }
    }
    Py_XDECREF(stamps);
    sta_release(&out);
    Py_DECREF(raws);
    return result;
}

/* -- stars PointCloud2 --------------------------------------------------------------------- */

/* The contract's fields (docs/interfaces.md), in the order stars_to_pointcloud2 writes them:
 * name, offset, datatype (PointField FLOAT64 = 8, UINT32 = 6, FLOAT32 = 7), count 1. */
static const struct {
    const char *name;
    uint32_t offset;
    unsigned char datatype;
} CONTRACT_FIELDS[8] = {
    {"x", 0, 8}, {"y", 8, 8}, {"z", 16, 8}, {"cat_x", 24, 8}, {"cat_y", 32, 8},
    {"cat_z", 40, 8}, {"star_id", 48, 6}, {"magnitude", 52, 7},
};

/* 1 with the stamp, the number of points and the data offset when the bytes are a cloud of
 * exactly the contract's fields, point_step 56, little-endian, packed rows (row_step = width *
 * point_step, len(data) = height * row_step), 1 <= height * width <= max_points (< 0: no
 * bound), is_dense a boolean byte; else 0. */
static int read_cloud_head(const unsigned char *b, size_t n, const char *want, size_t want_len,
                           long long max_points, long long *stamp_ns, size_t *n_points,
                           size_t *data_at)
{
    size_t pos;
    if (!read_header(b, n, want, want_len, stamp_ns, &pos)) {
        return 0;
    }
    pos = align4(pos);
    if (pos > n || n - pos < 12) {
        return 0;
    }
    uint64_t height = rd_u32(b + pos), width = rd_u32(b + pos + 4);
    uint32_t n_fields = rd_u32(b + pos + 8);
    pos += 12;
    if (n_fields != 8) {
        return 0;
    }
    for (int k = 0; k < 8; k++) {
        size_t name_len = strlen(CONTRACT_FIELDS[k].name) + 1;    /* the NUL included */
        pos = align4(pos);
        if (pos > n || n - pos < 4 || rd_u32(b + pos) != name_len) {
            return 0;
        }
        pos += 4;
        if (n - pos < name_len || memcmp(b + pos, CONTRACT_FIELDS[k].name, name_len) != 0) {
            return 0;
        }
        pos = align4(pos + name_len);
        /* uint32 offset, uint8 datatype, 3 bytes of padding (any value), uint32 count */
        if (pos > n || n - pos < 12 || rd_u32(b + pos) != CONTRACT_FIELDS[k].offset ||
            b[pos + 4] != CONTRACT_FIELDS[k].datatype || rd_u32(b + pos + 8) != 1) {
            return 0;
        }
        pos += 12;
    }
    if (pos >= n || b[pos] != 0) {                  /* is_bigendian: false only */
        return 0;
    }
    pos = align4(pos + 1);
    if (pos > n || n - pos < 12) {
        return 0;
    }
    uint64_t point_step = rd_u32(b + pos), row_step = rd_u32(b + pos + 4);
    uint64_t n_data = rd_u32(b + pos + 8);
    pos += 12;
    /* the data, then is_dense (a boolean: 0 or 1) */
    if (n_data >= n - pos || b[pos + n_data] > 1) {
        return 0;
    }
    uint64_t points = height * width;               /* < 2^64: two 32-bit factors */
    if (points == 0 || (max_points >= 0 && points > (uint64_t)max_points)) {
        return 0;
    }
    if (point_step != WIRE_POINT_STEP || row_step != width * point_step ||
        n_data != height * row_step) {
        return 0;
    }
    *n_points = (size_t)points;                     /* points * 56 = n_data < n */
    *data_at = pos;
    return 1;
}

static int compare_u32(const void *a, const void *b)
{
    uint32_t x = *(const uint32_t *)a, y = *(const uint32_t *)b;
    return (x > y) - (x < y);
}

/* The value checks of msg_adapters.batch._stars_proven on the raw points: both vectors of
 * every star unit (einsum's order), no infinite magnitude, distinct non-zero ids. 1 if all
 * pass, 0 if one fails, -1 with MemoryError set. */
static int stars_proven(const unsigned char *data, size_t n_points, double limit)
{
    uint32_t stack_ids[WIRE_STACK_IDS];
    uint32_t *ids = stack_ids;
    size_t known = 0;
    int ok = 1;
    if (n_points > WIRE_STACK_IDS) {
        ids = malloc(n_points * sizeof(uint32_t));
        if (ids == NULL) {
            PyErr_NoMemory();
            return -1;
        }
    }
    for (size_t i = 0; i < n_points && ok; i++) {
        const unsigned char *p = data + i * WIRE_POINT_STEP;
        double x = rd_f64(p), y = rd_f64(p + 8), z = rd_f64(p + 16);
        double cx = rd_f64(p + 24), cy = rd_f64(p + 32), cz = rd_f64(p + 40);
        float magnitude;
        memcpy(&magnitude, p + 52, 4);
        uint32_t id = rd_u32(p + 48);
        /* einsum's order on a row (see the header), both vectors, then the magnitude */
        ok = unit_ok((x * x + z * z) + y * y, limit) &&
             unit_ok((cx * cx + cz * cz) + cy * cy, limit) && !isinf(magnitude);
        if (id != 0) {
            ids[known++] = id;
        }
    }
    if (ok && known > 1) {
        qsort(ids, known, sizeof(uint32_t), compare_u32);
        for (size_t k = 1; k < known && ok; k++) {
            ok = ids[k] != ids[k - 1];
        }
    }
    if (ids != stack_ids) {
        free(ids);
    }
    return ok;
}

/* The buffers stars_value takes: the message's bytes, then the four arrays it fills. */
enum { ST_RAW, ST_MEASURED, ST_CATALOG, ST_ID, ST_MAGNITUDE, ST_NBUF };

/* Copy the columns of the proven points at b[ST_RAW]'s `data_at` into the four arrays
 * `alloc(n)` made: returns (stamp_ns, stars), None (declined), or NULL with the error set
 * (ValueError when an array shares a byte with the message or another array: `func` named).
 * alloc is Python code run after the proof: a message whose bytes it could change (anything
 * but a `bytes` object) is proven again, on the same held buffer, before the copy. */
static PyObject *stars_value(sta_buffer *b, size_t n_points, size_t data_at, long long stamp_ns,
                             const char *want, size_t want_len, long long max_points,
                             double limit, PyObject *raw, PyObject *alloc, const char *func)
{
    static const char *const names[ST_NBUF] = {"raw", "measured", "catalog", "star_id",
                                               "magnitude"};
    static const unsigned char outputs[ST_NBUF] = {0, 1, 1, 1, 1};
    Py_ssize_t n = (Py_ssize_t)n_points;
    PyObject *made = PyObject_CallFunction(alloc, "n", n);
    if (made == NULL) {
        return NULL;
    }
    if (!PyTuple_CheckExact(made) || PyTuple_GET_SIZE(made) != 5) {
        PyErr_SetString(PyExc_ValueError,
                        "alloc(n) must return (stars, measured, catalog, star_id, magnitude)");
        Py_DECREF(made);
        return NULL;
    }
    Py_ssize_t shape_m[2] = {n, 3}, shape_c[2] = {n, 3}, shape_i[1] = {n}, shape_g[1] = {n};
    PyObject *result = NULL;
    if (sta_get_f64(PyTuple_GET_ITEM(made, 1), &b[ST_MEASURED], "measured", 2, shape_m, 1) == 0
        && sta_get_f64(PyTuple_GET_ITEM(made, 2), &b[ST_CATALOG], "catalog", 2, shape_c, 1) == 0
        && sta_get(PyTuple_GET_ITEM(made, 3), &b[ST_ID], "star_id", "I", 4, 1, shape_i, 1) == 0
        && sta_get(PyTuple_GET_ITEM(made, 4), &b[ST_MAGNITUDE], "magnitude", "f", 4, 1, shape_g,
                   1) == 0
        && sta_outputs_disjoint(b, outputs, names, ST_NBUF, func) == 0) {
        const unsigned char *raw_b = b[ST_RAW].view.buf;
        int proven = 1;
        if (!PyBytes_CheckExact(raw)) {
            long long stamp_again;
            size_t n_again, at_again;
            proven = read_cloud_head(raw_b, (size_t)b[ST_RAW].view.len, want, want_len,
                                     max_points, &stamp_again, &n_again, &at_again)
                     && stamp_again == stamp_ns && n_again == n_points && at_again == data_at;
            proven = proven ? stars_proven(raw_b + data_at, n_points, limit) : 0;
        }
        if (proven < 0) {
            result = NULL;
        } else if (!proven) {
            result = Py_NewRef(Py_None);
        } else {
            const unsigned char *data = raw_b + data_at;
            unsigned char *m = b[ST_MEASURED].view.buf, *c = b[ST_CATALOG].view.buf;
            unsigned char *i_out = b[ST_ID].view.buf, *g = b[ST_MAGNITUDE].view.buf;
            for (size_t i = 0; i < n_points; i++) {
                const unsigned char *p = data + i * WIRE_POINT_STEP;
                memcpy(m + 24 * i, p, 24);
                memcpy(c + 24 * i, p + 24, 24);
                memcpy(i_out + 4 * i, p + 48, 4);
                memcpy(g + 4 * i, p + 52, 4);
            }
            result = Py_BuildValue("(LO)", stamp_ns, PyTuple_GET_ITEM(made, 0));
        }
    }
    for (int q = ST_MEASURED; q < ST_NBUF; q++) {
        sta_release(&b[q]);
    }
    Py_DECREF(made);
    return result;
}

/* One cloud: (stamp_ns, stars), None (declined), or NULL with an error set. */
static PyObject *read_stars(PyObject *raw, const char *want, size_t want_len,
                            long long max_points, double limit, PyObject *alloc,
                            const char *func)
{
    sta_buffer b[ST_NBUF];
    memset(b, 0, sizeof(b));
    if (!WIRE_LITTLE_ENDIAN_HOST || !get_bytes(raw, &b[ST_RAW].view)) {
        Py_RETURN_NONE;
    }
    b[ST_RAW].held = 1;
    const unsigned char *data = b[ST_RAW].view.buf;
    long long stamp_ns;
    size_t n_points, data_at;
    PyObject *result;
    if (!read_cloud_head(data, (size_t)b[ST_RAW].view.len, want, want_len, max_points,
                         &stamp_ns, &n_points, &data_at)) {
        result = Py_NewRef(Py_None);
    } else {
        int proven = stars_proven(data + data_at, n_points, limit);
        if (proven < 0) {
            result = NULL;
        } else if (!proven) {
            result = Py_NewRef(Py_None);
        } else {
            result = stars_value(b, n_points, data_at, stamp_ns, want, want_len, max_points,
                                 limit, raw, alloc, func);
        }
    }
    sta_release(&b[ST_RAW]);
    return result;
}

static PyObject *wire_stars(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *raw, *alloc;
    const char *want;
    Py_ssize_t want_len;
    long long max_points;
    double limit;
    if (!PyArg_ParseTuple(args, "Oy#LdO:stars", &raw, &want, &want_len, &max_points, &limit,
                          &alloc)) {
        return NULL;
    }
    return read_stars(raw, want, (size_t)want_len, max_points, limit, alloc, "stars");
}

static PyObject *wire_stars_batch(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *raws_obj, *alloc;
    const char *want;
    Py_ssize_t want_len;
    long long max_points;
    double limit;
    if (!PyArg_ParseTuple(args, "Oy#LdO:stars_batch", &raws_obj, &want, &want_len,
                          &max_points, &limit, &alloc)) {
        return NULL;
    }
    PyObject *raws = PySequence_Fast(raws_obj, "raws must be a sequence");
    if (raws == NULL) {
        return NULL;
    }
    Py_ssize_t count = PySequence_Fast_GET_SIZE(raws);
    PyObject *out = PyList_New(count);
    if (out == NULL) {
        Py_DECREF(raws);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < count; i++) {
        PyObject *value = read_stars(PySequence_Fast_GET_ITEM(raws, i), want,
                                     (size_t)want_len, max_points, limit, alloc,
                                     "stars_batch");
        if (value == NULL) {
            Py_DECREF(out);
            Py_DECREF(raws);
            return NULL;
        }
        PyList_SET_ITEM(out, i, value);
    }
    Py_DECREF(raws);
    return out;
}

static PyMethodDef wire_methods[] = {
    {"quaternion", wire_quaternion, METH_VARARGS,
     "quaternion(raw, frame_bytes, limit, out) -> stamp_ns | None\n\n"
     "A serialized QuaternionStamped (plain CDR_LE): the stamp, and the quaternion written to\n"
     "out ((4,) float64), when the header has sec >= 0, nanosec < 1e9, frame_id bytes (NUL\n"
     "included) == frame_bytes and |sqrt(((x*x + y*y) + z*z) + w*w) - 1| <= limit; else None.\n"
     "ValueError (nothing read) when out shares memory with raw."},
    {"quaternion_batch", wire_quaternion_batch, METH_VARARGS,
     "quaternion_batch(raws, frame_bytes, limit, out) -> (homogeneous, [stamp_ns | None])\n\n"
     "quaternion() of every message, row i of out ((N, 4) float64) for message i; the norm\n"
     "in numpy einsum's order when `homogeneous` (every message bytes of one length holding\n"
     "the frame and the quaternion: msg_adapters.wire's record decode), else as quaternion().\n"
     "ValueError (nothing read) when out shares memory with a message."},
    {"stars", wire_stars, METH_VARARGS,
     "stars(raw, frame_bytes, max_points, limit, alloc) -> (stamp_ns, stars) | None\n\n"
     "A serialized stars PointCloud2 of exactly the contract's layout with every value check\n"
     "of msg_adapters.batch._stars_proven passing; alloc(n) -> (stars, measured (n, 3) f8,\n"
     "catalog (n, 3) f8, star_id (n,) u4, magnitude (n,) f4) makes the arrays filled here.\n"
     "max_points < 0: no bound. Anything else: None. ValueError when one of alloc's arrays\n"
     "shares memory with the message or another of them; a message alloc could change (not\n"
     "bytes) is proven again after alloc."},
    {"stars_batch", wire_stars_batch, METH_VARARGS,
     "stars_batch(raws, frame_bytes, max_points, limit, alloc) -> [(stamp_ns, stars) | None]"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef wire_module = {
    PyModuleDef_HEAD_INIT, "_wire_c",
    "Compiled one-step reader of serialized tracker messages (see msg_adapters.wire).", -1,
    wire_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__wire_c(void)
{
    return PyModule_Create(&wire_module);
}
