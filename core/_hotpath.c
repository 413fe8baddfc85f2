/* The runtime step's per-call paths in C: the state builder's one-state path, the fallback's gate, the
 * one-episode loop guard, the MAVLink frame checksum, the frame scanner's loop with the decode of the four
 * messages a step reads, and the step itself around its inference (docs/runtime.md, "Latency budget and
 * timing" and "Decode").
 *
 * Each function here is the fast path of a reference, and a test holds the two equal value for value:
 * fill_state ≡ qnav.core.state.build_state, is_unsure ≡ qnav.core.fallback.unsure, OneEpisodeGuard.choose ≡
 * qnav.runtime.loop_guard.LoopGuard.choose, append_crc ≡ qnav.link.mavwire.x25_crc, FrameReader.scan ≡ a plain
 * Python scan of the MAVLink frame format and its decode ≡ pymavlink's, StepCore ≡ its parts composed in
 * Python and qnav.link.packers.SetpointPacker.pack (tests/test_runtime_fastpaths.py, tests/test_mavwire.py,
 * tests/test_framing.py, tests/test_fastdecode.py, tests/test_runtime_step.py).
 * The arithmetic is the references' own, in the same order, in IEEE doubles; the build turns floating-point
 * contraction off (no fused multiply-add), so a squared distance rounds as numpy's does on every CPU.
 *
 * The state layout (qnav.core.state) is exported as constants, and SOURCE_SHA256 is this file's SHA-256 as
 * setup.py compiled it in; qnav.core.state checks both at import.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define STATE_DIM 24
#define N_RANGES 8
#define N_SLOTS 6
#define RANGES_AT 2
#define SLOTS_AT 10
#define GOAL_AT 22
#define N_ACTIONS 8
#define MAX_VALUES 64
static const double PAD_X = -100.0, PAD_Y = -100.0;
#ifndef QNAV_SOURCE_SHA256
#define QNAV_SOURCE_SHA256 "" /* built without setup.py */
#endif

/* ------------------------------------------------------------------------------------------ reading */

static int takes(const char *name, Py_ssize_t nargs, Py_ssize_t want) {
    /* 0 if a function called with `nargs` positional arguments takes `want`; else -1 with a TypeError. */
    if (nargs == want)
        return 0;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments (%zd given)", name, want, nargs);
    return -1;
}

static int is_format(const char *format, char code) {
    /* A buffer format of one native-order value of type `code` ("f", "@f", "=f", "<f" on little-endian). */
    if (format == NULL)
        return code == 'B';
    if (format[0] == '@' || format[0] == '=')
        format++;
#if PY_LITTLE_ENDIAN
    else if (format[0] == '<')
        format++;
#endif
    return format[0] == code && format[1] == '\0';
}

static inline int as_double(PyObject *o, double *v) {
    if (PyFloat_CheckExact(o)) {
        *v = PyFloat_AS_DOUBLE(o);
        return 0;
    }
    *v = PyFloat_AsDouble(o);
    return (*v == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* Values of a float32 or float64 C-contiguous buffer, or of a sequence of numbers, into `dst` (at most
 * `cap`). Returns how many, or -1 with an exception set. */
static Py_ssize_t read_values(PyObject *obj, double *dst, Py_ssize_t cap, const char *what) {
    if (PyObject_CheckBuffer(obj)) {
        Py_buffer view;
        if (PyObject_GetBuffer(obj, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
            Py_ssize_t n = -1;
            if (view.itemsize == 4 && is_format(view.format, 'f')) {
                n = view.len / 4;
                if (n <= cap)
                    for (Py_ssize_t i = 0; i < n; i++)
                        dst[i] = ((const float *)view.buf)[i];
            } else if (view.itemsize == 8 && is_format(view.format, 'd')) {
                n = view.len / 8;
                if (n <= cap)
                    memcpy(dst, view.buf, (size_t)n * sizeof(double));
            }
            PyBuffer_Release(&view);
            if (n >= 0 && n <= cap)
                return n;
            PyErr_Format(PyExc_ValueError, "%s: needs at most %zd float32 or float64 values in one C-contiguous "
                         "buffer", what, cap);
            return -1;
        }
        PyErr_Clear(); /* not contiguous: read it as a sequence */
    }
    PyObject *seq = PySequence_Fast(obj, "");
    if (seq == NULL) {
        PyErr_Format(PyExc_TypeError, "%s: needs a sequence of numbers, got %.80s", what, Py_TYPE(obj)->tp_name);
        return -1;
    }
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    if (n > cap) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "%s: needs at most %zd values, got %zd", what, cap, n);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t i = 0; i < n; i++) {
        if (as_double(items[i], &dst[i]) < 0) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return n;
}

static int read_exactly(PyObject *obj, double *dst, Py_ssize_t n, const char *what) {
    double tmp[MAX_VALUES];
    Py_ssize_t got = read_values(obj, tmp, MAX_VALUES, what);
    if (got < 0)
        return -1;
    if (got != n) {
        PyErr_Format(PyExc_ValueError, "%s: needs %zd values, got %zd", what, n, got);
        return -1;
    }
    memcpy(dst, tmp, (size_t)n * sizeof(double));
    return 0;
}

/* --------------------------------------------------------------------------------------- fill_state */

PyDoc_STRVAR(fill_state_doc,
"fill_state(out, robot_x, robot_y, ranges, obstacles, goal_x, goal_y) -> out\n\n"
"One state written into ``out`` (a writable C-contiguous float32 buffer of 24 values): the same values as\n"
"build_state of the same inputs. The obstacles are (x, y) pairs, ordered by squared distance from the\n"
"robot (stable on ties), the nearest 6 kept; a pair with a non-finite distance counts as missing; empty\n"
"slots get PAD_POINT. Doubles round to float32 to nearest (beyond float32: ±inf, as numpy).");

static int float_buffer(PyObject *obj, Py_buffer *view, Py_ssize_t n, const char *who, const char *what) {
    /* A writable C-contiguous buffer of exactly n float32 values, taken into `view` (the caller releases it);
     * -1 with a ValueError naming `who` and `what` otherwise. */
    if (PyObject_GetBuffer(obj, view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Format(PyExc_ValueError, "%s: %s must be a writable C-contiguous float32 buffer", who, what);
        return -1;
    }
    if (view->itemsize != 4 || !is_format(view->format, 'f') || view->len != n * 4) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "%s: %s must hold %zd float32 values", who, what, n);
        return -1;
    }
    return 0;
}

static int state_into(PyObject *out_obj, float *out, PyObject *rx_obj, PyObject *ry_obj, PyObject *ranges_obj,
                      PyObject *obstacles, PyObject *gx_obj, PyObject *gy_obj) {
    /* fill_state's work: the inputs are all read before anything is written. `out` NULL: the buffer of
     * `out_obj`, checked here; else the 24 floats to write (StepCore's held state buffer). 0, or -1 with an
     * exception set. */
    double rx, ry, gx, gy, ranges[N_RANGES];
    if (as_double(rx_obj, &rx) < 0 || as_double(ry_obj, &ry) < 0 || as_double(gx_obj, &gx) < 0 ||
        as_double(gy_obj, &gy) < 0 || read_exactly(ranges_obj, ranges, N_RANGES, "fill_state: ranges") < 0)
        return -1;

    double kd[N_SLOTS], kx[N_SLOTS], ky[N_SLOTS]; /* the nearest so far, nearest first */
    int kept = 0;
    PyObject *seq = PySequence_Fast(obstacles, "fill_state: obstacles must be a sequence of (x, y) pairs");
    if (seq == NULL)
        return -1;
    Py_ssize_t k = PySequence_Fast_GET_SIZE(seq);
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t i = 0; i < k; i++) {
        double ox, oy;
        PyObject *pair = items[i];
        if (PyTuple_CheckExact(pair) && PyTuple_GET_SIZE(pair) == 2) {
            if (as_double(PyTuple_GET_ITEM(pair, 0), &ox) < 0 || as_double(PyTuple_GET_ITEM(pair, 1), &oy) < 0) {
                Py_DECREF(seq);
                return -1;
            }
        } else {
            double xy[2];
            if (read_exactly(pair, xy, 2, "fill_state: an obstacle") < 0) {
                Py_DECREF(seq);
                return -1;
            }
            ox = xy[0];
            oy = xy[1];
        }
        double dx = ox - rx, dy = oy - ry;
        double d = dx * dx + dy * dy;
        if (!isfinite(d))
            continue;
        if (kept == N_SLOTS && !(d < kd[N_SLOTS - 1]))
            continue;
        int j = kept < N_SLOTS ? kept++ : N_SLOTS - 1;
        for (; j > 0 && d < kd[j - 1]; j--) { /* strict: an equal distance stays behind (input order) */
            kd[j] = kd[j - 1];
            kx[j] = kx[j - 1];
            ky[j] = ky[j - 1];
        }
        kd[j] = d;
        kx[j] = ox;
        ky[j] = oy;
    }
    Py_DECREF(seq);

    Py_buffer view;
    int held = out == NULL;
    if (held) {
        if (float_buffer(out_obj, &view, STATE_DIM, "fill_state", "out") < 0)
            return -1;
        out = (float *)view.buf;
    }
    out[0] = (float)rx;
    out[1] = (float)ry;
    for (int i = 0; i < N_RANGES; i++)
        out[RANGES_AT + i] = (float)ranges[i];
    for (int j = 0; j < N_SLOTS; j++) {
        out[SLOTS_AT + 2 * j] = (float)(j < kept ? kx[j] : PAD_X);
        out[SLOTS_AT + 2 * j + 1] = (float)(j < kept ? ky[j] : PAD_Y);
    }
    out[GOAL_AT] = (float)gx;
    out[GOAL_AT + 1] = (float)gy;
    if (held)
        PyBuffer_Release(&view);
    return 0;
}

static PyObject *fill_state(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (takes("fill_state", nargs, 7) < 0 ||
        state_into(args[0], NULL, args[1], args[2], args[3], args[4], args[5], args[6]) < 0)
        return NULL;
    Py_INCREF(args[0]);
    return args[0];
}

/* ---------------------------------------------------------------------------------- Q-value checks */

PyDoc_STRVAR(is_unsure_doc,
"is_unsure(q, min_gap_q) -> bool\n\n"
"Whether the best two of the values ``q`` (a float32/float64 buffer or a sequence) are less than\n"
"``min_gap_q`` apart: qnav.core.fallback.unsure of one row (NaN values are passed over).");

static PyObject *is_unsure(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (takes("is_unsure", nargs, 2) < 0)
        return NULL;
    double q[MAX_VALUES], gap;
    Py_ssize_t n = read_values(args[0], q, MAX_VALUES, "is_unsure: q");
    if (n < 0 || as_double(args[1], &gap) < 0)
        return NULL;
    double best = -INFINITY, second = -INFINITY;
    for (Py_ssize_t i = 0; i < n; i++) {
        double v = q[i];
        if (v > best) {
            second = best;
            best = v;
        } else if (v > second) {
            second = v;
        }
    }
    return PyBool_FromLong(best - second < gap);
}

PyDoc_STRVAR(finite_argmax_doc,
"finite_argmax(q) -> int\n\n"
"The index of the first largest of the values ``q``, or -1 if any of them is NaN or ±inf.");

static long argmax_of_finite(const double *q, Py_ssize_t n) {
    long best = n > 0 ? 0 : -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!isfinite(q[i]))
            return -1;
        if (q[i] > q[best])
            best = (long)i;
    }
    return best;
}

static PyObject *finite_argmax(PyObject *self, PyObject *arg) {
    (void)self;
    double q[MAX_VALUES];
    Py_ssize_t n = read_values(arg, q, MAX_VALUES, "finite_argmax: q");
    if (n < 0)
        return NULL;
    return PyLong_FromLong(argmax_of_finite(q, n));
}

/* --------------------------------------------------------------------------------------- append_crc */

static unsigned int x25(const unsigned char *data, Py_ssize_t n, unsigned int crc) {
    /* MAVLink's X.25 CRC (CRC-16/MCRF4XX) of n bytes, continued from `crc` (0xFFFF to start). */
    for (Py_ssize_t i = 0; i < n; i++) {
        unsigned int tmp = data[i] ^ (crc & 0xFF);
        tmp ^= (tmp << 4) & 0xFF;
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF;
    }
    return crc;
}

PyDoc_STRVAR(append_crc_doc,
"append_crc(body, crc_extra) -> bytes\n\n"
"``body`` (a MAVLink frame's magic byte, header and payload) with its checksum appended: MAVLink's X.25\n"
"CRC (CRC-16/MCRF4XX) of everything after the magic byte and then the message's ``crc_extra`` byte, low byte\n"
"first; the same as qnav.link.mavwire.x25_crc.");

static PyObject *append_crc(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (takes("append_crc", nargs, 2) < 0)
        return NULL;
    long extra = PyLong_AsLong(args[1]);
    if (extra == -1 && PyErr_Occurred())
        return NULL;
    if (extra < 0 || extra > 255) {
        PyErr_SetString(PyExc_ValueError, "append_crc: crc_extra must be a byte (0..255)");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0)
        return NULL;
    if (view.len < 1) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "append_crc: the body needs at least its magic byte");
        return NULL;
    }
    const unsigned char *data = (const unsigned char *)view.buf;
    unsigned char last = (unsigned char)extra;
    unsigned int crc = x25(&last, 1, x25(data + 1, view.len - 1, 0xFFFF));
    PyObject *out = PyBytes_FromStringAndSize(NULL, view.len + 2);
    if (out != NULL) {
        char *dst = PyBytes_AS_STRING(out);
        memcpy(dst, data, (size_t)view.len);
        dst[view.len] = (char)(crc & 0xFF);
        dst[view.len + 1] = (char)(crc >> 8);
    }
    PyBuffer_Release(&view);
    return out;
}

/* ---------------------------------------------------------------------------------- OneEpisodeGuard */

typedef struct {
    PyObject_HEAD
    double move_x[N_ACTIONS], move_y[N_ACTIONS], reach[N_ACTIONS];
    int sensor[N_ACTIONS];
    double radius2, ball_reach2, deviation, real_slot_x;
    int horizon;
    int count, oldest;          /* positions remembered, and the ring index of the oldest */
    double *hist_x, *hist_y;    /* `horizon` each */
    int has_last, last_action, uncertain;
    double last_x, last_y;
    int n_last_balls;
    double last_bx[N_SLOTS], last_by[N_SLOTS];
} GuardObject;

static void guard_dealloc(GuardObject *g) {
    PyMem_Free(g->hist_x);
    PyMem_Free(g->hist_y);
    Py_TYPE(g)->tp_free((PyObject *)g);
}

static void guard_forget(GuardObject *g) {
    g->count = g->oldest = 0;
    g->has_last = g->last_action = g->uncertain = 0;
    g->n_last_balls = 0;
}

static int guard_init(GuardObject *g, PyObject *args, PyObject *kwargs) {
    static char *names[] = {"moves", "reach", "sensor", "radius", "ball_reach", "horizon", "deviation",
                            "real_slot_x", NULL};
    PyObject *moves, *reach, *sensor;
    double radius, ball_reach, deviation, real_slot_x;
    int horizon;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOddidd", names, &moves, &reach, &sensor, &radius,
                                     &ball_reach, &horizon, &deviation, &real_slot_x))
        return -1;
    double flat[2 * N_ACTIONS], sensors[N_ACTIONS];
    PyObject *seq = PySequence_Fast(moves, "OneEpisodeGuard: moves must be 8 (x, y) pairs");
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != N_ACTIONS) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "OneEpisodeGuard: moves must be 8 (x, y) pairs");
        return -1;
    }
    for (int a = 0; a < N_ACTIONS; a++) {
        if (read_exactly(PySequence_Fast_GET_ITEM(seq, a), &flat[2 * a], 2, "OneEpisodeGuard: a move") < 0) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    if (read_exactly(reach, g->reach, N_ACTIONS, "OneEpisodeGuard: reach") < 0 ||
        read_exactly(sensor, sensors, N_ACTIONS, "OneEpisodeGuard: sensor") < 0)
        return -1;
    if (horizon < 1) {
        PyErr_SetString(PyExc_ValueError, "OneEpisodeGuard: horizon must be at least 1");
        return -1;
    }
    for (int a = 0; a < N_ACTIONS; a++) {
        g->move_x[a] = flat[2 * a];
        g->move_y[a] = flat[2 * a + 1];
        if (!(sensors[a] >= 0 && sensors[a] < N_RANGES) || sensors[a] != (int)sensors[a]) {
            PyErr_SetString(PyExc_ValueError, "OneEpisodeGuard: a sensor index is not 0..7");
            return -1;
        }
        g->sensor[a] = (int)sensors[a];
    }
    g->radius2 = radius * radius;
    g->ball_reach2 = ball_reach * ball_reach;
    g->deviation = deviation;
    g->real_slot_x = real_slot_x;
    PyMem_Free(g->hist_x);
    PyMem_Free(g->hist_y);
    g->hist_x = PyMem_New(double, horizon);
    g->hist_y = PyMem_New(double, horizon);
    if (g->hist_x == NULL || g->hist_y == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    g->horizon = horizon;
    guard_forget(g);
    return 0;
}

static int tabu(const GuardObject *g, int a, double x, double y) {
    double cx = x + g->move_x[a], cy = y + g->move_y[a];
    for (int i = 0; i < g->count; i++) {
        int k = (g->oldest + i) % g->horizon;
        double dx = cx - g->hist_x[k], dy = cy - g->hist_y[k];
        if (dx * dx + dy * dy < g->radius2)
            return 1;
    }
    return 0;
}

static int unsafe(const GuardObject *g, int a, double x, double y, const double *state, int nb,
                  const double *bx, const double *by) {
    if (state[RANGES_AT + g->sensor[a]] < g->reach[a])
        return 1;
    double cx = x + g->move_x[a], cy = y + g->move_y[a];
    for (int j = 0; j < nb; j++) {
        double dx = cx - bx[j], dy = cy - by[j];
        if (dx * dx + dy * dy < g->ball_reach2)
            return 1;
    }
    return 0;
}

static int guard_pick(GuardObject *g, const double *q, const double *s, int commit);

PyDoc_STRVAR(guard_choose_doc,
"choose(q, state, commit=True) -> int\n\n"
"LoopGuard.choose of one episode: the action from the 8 finite Q-values ``q`` and the 24 state values\n"
"``state`` they were computed from (float32 buffers, or sequences of the values float32 holds).\n"
"``commit=False`` chooses without remembering anything.");

static PyObject *guard_choose(GuardObject *g, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames) {
    Py_ssize_t nkw = kwnames == NULL ? 0 : PyTuple_GET_SIZE(kwnames);
    PyObject *commit_obj = nargs > 2 ? args[2] : NULL;
    if (nargs < 2 || nargs + nkw > 3 ||
        (nkw == 1 && (commit_obj != NULL ||
                      !PyUnicode_Check(PyTuple_GET_ITEM(kwnames, 0)) ||
                      PyUnicode_CompareWithASCIIString(PyTuple_GET_ITEM(kwnames, 0), "commit") != 0))) {
        PyErr_SetString(PyExc_TypeError, "choose(q, state, commit=True)");
        return NULL;
    }
    if (nkw == 1)
        commit_obj = args[nargs];
    int commit = 1;
    if (commit_obj != NULL && (commit = PyObject_IsTrue(commit_obj)) < 0)
        return NULL;
    double q[N_ACTIONS], s[STATE_DIM];
    if (read_exactly(args[0], q, N_ACTIONS, "choose: q") < 0 || read_exactly(args[1], s, STATE_DIM, "choose: state") < 0)
        return NULL;
    for (int a = 0; a < N_ACTIONS; a++) {
        if (!isfinite(q[a])) {
            PyErr_SetString(PyExc_ValueError, "choose: the Q-values must be finite");
            return NULL;
        }
    }
    return PyLong_FromLong(guard_pick(g, q, s, commit));
}

static int guard_pick(GuardObject *g, const double *q, const double *s, int commit) {
    /* choose's work on 8 finite Q-values and the 24 state values. */
    double x = s[0], y = s[1];
    double bx[N_SLOTS], by[N_SLOTS];
    int nb = 0;
    for (int j = 0; j < N_SLOTS; j++) {
        if (s[SLOTS_AT + 2 * j] > g->real_slot_x) { /* the padding point (and NaN) is not a ball */
            bx[nb] = s[SLOTS_AT + 2 * j];
            by[nb] = s[SLOTS_AT + 2 * j + 1];
            nb++;
        }
    }
    int uncertain = g->uncertain;
    if (g->has_last && !uncertain) {
        double nx = g->last_x + g->move_x[g->last_action], ny = g->last_y + g->move_y[g->last_action];
        if (fabs(x - nx) > g->deviation || fabs(y - ny) > g->deviation) {
            uncertain = 1;
        } else {
            for (int j = 0; j < nb && !uncertain; j++) { /* a ball that was not there a step before */
                int seen = 0;
                for (int i = 0; i < g->n_last_balls && !seen; i++)
                    seen = bx[j] == g->last_bx[i] && by[j] == g->last_by[i];
                uncertain = !seen;
            }
        }
    }
    /* The greedy action first (ties: the lowest index, like argmax); the others only when it fails. */
    int best = 0;
    for (int a = 1; a < N_ACTIONS; a++)
        if (q[a] > q[best])
            best = a;
    if ((uncertain && unsafe(g, best, x, y, s, nb, bx, by)) || tabu(g, best, x, y)) {
        /* The first action, best Q first (ties by index), that is neither tabu nor unsafe; if none is, the
         * least (tabu, unsafe), best Q first: the least rank and, among those, the highest Q. */
        int order[N_ACTIONS];
        for (int i = 0; i < N_ACTIONS; i++) {
            int j = i;
            for (; j > 0 && q[order[j - 1]] < q[i]; j--)
                order[j] = order[j - 1];
            order[j] = i;
        }
        int best_rank = 4;
        for (int i = 0; i < N_ACTIONS; i++) {
            int a = order[i];
            int rank = 2 * tabu(g, a, x, y) + (uncertain && unsafe(g, a, x, y, s, nb, bx, by));
            if (rank < best_rank) {
                best = a;
                best_rank = rank;
                if (rank == 0)
                    break;
            }
        }
    }
    if (commit) {
        g->uncertain = uncertain;
        if (g->count < g->horizon) {
            int k = (g->oldest + g->count) % g->horizon;
            g->hist_x[k] = x;
            g->hist_y[k] = y;
            g->count++;
        } else {
            g->hist_x[g->oldest] = x;
            g->hist_y[g->oldest] = y;
            g->oldest = (g->oldest + 1) % g->horizon;
        }
        g->has_last = 1;
        g->last_x = x;
        g->last_y = y;
        g->last_action = best;
        if (!uncertain) { /* the balls seen are compared only while the world still looks deterministic */
            g->n_last_balls = nb;
            memcpy(g->last_bx, bx, sizeof(bx));
            memcpy(g->last_by, by, sizeof(by));
        }
    }
    return best;
}

static PyObject *guard_reset(GuardObject *g, PyObject *unused) {
    (void)unused;
    guard_forget(g);
    Py_RETURN_NONE;
}

static PyObject *guard_history(GuardObject *g, void *closure) {
    (void)closure;
    PyObject *list = PyList_New(g->count);
    if (list == NULL)
        return NULL;
    for (int i = 0; i < g->count; i++) {
        int k = (g->oldest + i) % g->horizon;
        PyObject *pair = Py_BuildValue("(dd)", g->hist_x[k], g->hist_y[k]);
        if (pair == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, pair);
    }
    return list;
}

static PyObject *guard_uncertain(GuardObject *g, void *closure) {
    (void)closure;
    return PyBool_FromLong(g->uncertain);
}

static PyObject *guard_last(GuardObject *g, void *closure) {
    (void)closure;
    if (!g->has_last)
        Py_RETURN_NONE;
    return Py_BuildValue("(ddi)", g->last_x, g->last_y, g->last_action);
}

static PyMethodDef guard_methods[] = {
    {"choose", (PyCFunction)(void (*)(void))guard_choose, METH_FASTCALL | METH_KEYWORDS, guard_choose_doc},
    {"reset", (PyCFunction)guard_reset, METH_NOARGS, "Forget the episode: a new one starts."},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef guard_getset[] = {
    {"history", (getter)guard_history, NULL, "The remembered positions (x, y), oldest first.", NULL},
    {"uncertain", (getter)guard_uncertain, NULL, "Whether the episode has shown the world is not deterministic.",
     NULL},
    {"last", (getter)guard_last, NULL, "(x, y, action) of the last committed step, or None.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject GuardType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "qnav.core._hotpath.OneEpisodeGuard",
    .tp_doc = PyDoc_STR("OneEpisodeGuard(moves, reach, sensor, radius, ball_reach, horizon, deviation, real_slot_x)\n\n"
                        "The memory and choice of qnav.runtime.loop_guard.LoopGuard for one episode."),
    .tp_basicsize = sizeof(GuardObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)guard_init,
    .tp_dealloc = (destructor)guard_dealloc,
    .tp_methods = guard_methods,
    .tp_getset = guard_getset,
};

/* -------------------------------------------------------------------------------------- FrameReader */

#if !PY_LITTLE_ENDIAN
#error "FrameReader reads MAVLink's little-endian fields in place"
#endif
#define MAGIC_V2 0xFD
#define MAGIC_V1 0xFE
#define HEADER_V2_LEN 10
#define HEADER_V1_LEN 6
#define CHECKSUM_LEN 2
#define SIGNATURE_LEN 13
#define IFLAG_SIGNED 0x01
#define MAX_PAYLOAD 255

/* The messages FrameReader decodes itself: their wire layouts (MAVLink's order: the base fields by type size,
 * stable, then the extensions), one field per entry. Types: B H I Q (unsigned 8/16/32/64 bits), f (float32;
 * `count` 4: a list of four), s (char[count]: the text up to its first NUL, ASCII with replacement characters,
 * as pymavlink gives it). tests/test_fastdecode.py holds each layout to pymavlink's format string and every
 * decoded field to pymavlink's decode of the same frame. */
typedef struct {
    const char *name;
    char type;
    int count;
} FieldSpec;
typedef struct {
    unsigned long msgid;
    const char *msgname;
    const FieldSpec *fields;
    int n_fields;
} Layout;

static const FieldSpec LOCAL_POSITION_NED_FIELDS[] = {
    {"time_boot_ms", 'I', 1}, {"x", 'f', 1}, {"y", 'f', 1}, {"z", 'f', 1},
    {"vx", 'f', 1}, {"vy", 'f', 1}, {"vz", 'f', 1},
};
static const FieldSpec DISTANCE_SENSOR_FIELDS[] = {
    {"time_boot_ms", 'I', 1}, {"min_distance", 'H', 1}, {"max_distance", 'H', 1}, {"current_distance", 'H', 1},
    {"type", 'B', 1}, {"id", 'B', 1}, {"orientation", 'B', 1}, {"covariance", 'B', 1},
    {"horizontal_fov", 'f', 1}, {"vertical_fov", 'f', 1}, {"quaternion", 'f', 4}, {"signal_quality", 'B', 1},
};
static const FieldSpec OBSTACLE_DISTANCE_3D_FIELDS[] = {
    {"time_boot_ms", 'I', 1}, {"x", 'f', 1}, {"y", 'f', 1}, {"z", 'f', 1}, {"min_distance", 'f', 1},
    {"max_distance", 'f', 1}, {"obstacle_id", 'H', 1}, {"sensor_type", 'B', 1}, {"frame", 'B', 1},
};
static const FieldSpec DEBUG_VECT_FIELDS[] = {
    {"time_usec", 'Q', 1}, {"x", 'f', 1}, {"y", 'f', 1}, {"z", 'f', 1}, {"name", 's', 10},
};
#define N_LAYOUTS 4
#define MAX_FIELDS 16
static const Layout LAYOUTS[N_LAYOUTS] = {
    {32, "LOCAL_POSITION_NED", LOCAL_POSITION_NED_FIELDS, 7},
    {132, "DISTANCE_SENSOR", DISTANCE_SENSOR_FIELDS, 12},
    {11037, "OBSTACLE_DISTANCE_3D", OBSTACLE_DISTANCE_3D_FIELDS, 9},
    {250, "DEBUG_VECT", DEBUG_VECT_FIELDS, 5},
};

static int layout_of(unsigned long msgid) {
    /* The index in LAYOUTS of the message id's layout, -1 if there is none. */
    for (int k = 0; k < N_LAYOUTS; k++)
        if (LAYOUTS[k].msgid == msgid)
            return k;
    return -1;
}

static int field_size(const FieldSpec *f) {
    switch (f->type) {
    case 'B': case 's': return f->count;
    case 'H': return 2 * f->count;
    case 'I': case 'f': return 4 * f->count;
    default: return 8 * f->count; /* Q */
    }
}

static int layout_size(const Layout *l) {
    int size = 0;
    for (int k = 0; k < l->n_fields; k++)
        size += field_size(&l->fields[k]);
    return size;
}

static PyObject *wire_formats(void) {
    /* {msgid: struct format of the layout}, e.g. 32: "<Iffffff" (the tests compare it with pymavlink's). */
    PyObject *out = PyDict_New();
    for (int k = 0; out != NULL && k < N_LAYOUTS; k++) {
        char format[64] = "<";
        size_t at = 1;
        for (int j = 0; j < LAYOUTS[k].n_fields; j++) {
            const FieldSpec *f = &LAYOUTS[k].fields[j];
            if (f->count > 1)
                at += (size_t)snprintf(format + at, sizeof format - at, "%d", f->count);
            format[at++] = f->type;
            format[at] = '\0';
        }
        PyObject *key = PyLong_FromUnsignedLong(LAYOUTS[k].msgid), *value = PyUnicode_FromString(format);
        if (key == NULL || value == NULL || PyDict_SetItem(out, key, value) < 0)
            Py_CLEAR(out);
        Py_XDECREF(key);
        Py_XDECREF(value);
    }
    return out;
}

static PyObject *field_value(const FieldSpec *f, const unsigned char *p) {
    if (f->type == 'f' && f->count > 1) {
        PyObject *list = PyList_New(f->count);
        for (int k = 0; list != NULL && k < f->count; k++) {
            float v;
            memcpy(&v, p + 4 * k, 4);
            PyObject *item = PyFloat_FromDouble((double)v);
            if (item == NULL)
                Py_CLEAR(list);
            else
                PyList_SET_ITEM(list, k, item);
        }
        return list;
    }
    switch (f->type) {
    case 'B': return PyLong_FromUnsignedLong(p[0]);
    case 'H': { uint16_t v; memcpy(&v, p, 2); return PyLong_FromUnsignedLong(v); }
    case 'I': { uint32_t v; memcpy(&v, p, 4); return PyLong_FromUnsignedLong(v); }
    case 'Q': { uint64_t v; memcpy(&v, p, 8); return PyLong_FromUnsignedLongLong(v); }
    case 'f': { float v; memcpy(&v, p, 4); return PyFloat_FromDouble((double)v); }
    default: { /* s */
        const void *nul = memchr(p, 0, (size_t)f->count);
        Py_ssize_t len = nul == NULL ? f->count : (const unsigned char *)nul - p;
        return PyUnicode_DecodeASCII((const char *)p, len, "replace");
    }
    }
}

typedef struct {
    PyObject_HEAD
    /* The dialect's ids and CRC_EXTRA bytes, sorted by id; the wanted ids, sorted (none: every id). */
    unsigned long *ids;
    unsigned char *extras;
    Py_ssize_t n_ids;
    unsigned long *wanted;
    Py_ssize_t n_wanted;
    int any_wanted;
    long max_failed;
    /* Per layout: the class its messages are made of (NULL: decoded by `slow`), where in an instance each
     * field's slot lies (then _seq, _src_system, _src_component), and the payload's size. */
    PyTypeObject *cls[N_LAYOUTS];
    Py_ssize_t offset[N_LAYOUTS][MAX_FIELDS + 3];
    int size[N_LAYOUTS];
    PyObject *slow;
} ReaderObject;

static int reader_traverse(ReaderObject *r, visitproc visit, void *arg) {
    for (int k = 0; k < N_LAYOUTS; k++)
        Py_VISIT(r->cls[k]);
    Py_VISIT(r->slow);
    return 0;
}

static int reader_clear(ReaderObject *r) {
    /* `slow` is usually a bound method of the reader's owner, which holds the reader: a cycle. */
    for (int k = 0; k < N_LAYOUTS; k++)
        Py_CLEAR(r->cls[k]);
    Py_CLEAR(r->slow);
    return 0;
}

static void reader_dealloc(ReaderObject *r) {
    PyObject_GC_UnTrack(r);
    reader_clear(r);
    PyMem_Free(r->ids);
    PyMem_Free(r->extras);
    PyMem_Free(r->wanted);
    Py_TYPE(r)->tp_free((PyObject *)r);
}

static int by_id(const void *a, const void *b) {
    unsigned long x = *(const unsigned long *)a, y = *(const unsigned long *)b;
    return (x > y) - (x < y);
}

static Py_ssize_t find_id(const unsigned long *ids, Py_ssize_t n, unsigned long id) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (ids[mid] < id)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo < n && ids[lo] == id ? lo : -1;
}

static Py_ssize_t slot_offset(PyObject *cls, const char *name) {
    /* Where the instances of `cls` (a class with __slots__) hold attribute `name`; -1 with an error if it is
     * not an object slot of the class. */
    PyObject *d = PyObject_GetAttrString(cls, name);
    if (d == NULL && PyErr_ExceptionMatches(PyExc_AttributeError))
        PyErr_Clear();
    else if (d == NULL)
        return -1;
    Py_ssize_t offset = -1;
    if (d != NULL && Py_IS_TYPE(d, &PyMemberDescr_Type) && ((PyMemberDescrObject *)d)->d_member->type == T_OBJECT_EX &&
        !(((PyMemberDescrObject *)d)->d_member->flags & READONLY) &&
        PyType_IsSubtype((PyTypeObject *)cls, ((PyDescrObject *)d)->d_type))
        offset = ((PyMemberDescrObject *)d)->d_member->offset;
    else
        PyErr_Format(PyExc_ValueError, "FrameReader: %s is not a slot of the class %R", name, cls);
    Py_XDECREF(d);
    return offset;
}

static int set_fast_class(ReaderObject *r, PyObject *key, PyObject *cls) {
    /* One entry of `fast`: a message id FrameReader has a layout for, and a class whose `fieldnames` and
     * `msgname` are the layout's and whose __slots__ hold each field, `_seq`, `_src_system` and
     * `_src_component` (the reader writes them there). */
    unsigned long msgid = PyLong_AsUnsignedLong(key);
    if (msgid == (unsigned long)-1 && PyErr_Occurred())
        return -1;
    int k = layout_of(msgid);
    if (k < 0) {
        PyErr_Format(PyExc_ValueError, "FrameReader has no layout for message id %lu", msgid);
        return -1;
    }
    if (!PyType_Check(cls)) {
        PyErr_Format(PyExc_TypeError, "FrameReader: the class of message id %lu is not a class", msgid);
        return -1;
    }
    const Layout *l = &LAYOUTS[k];
    PyObject *msgname = PyObject_GetAttrString(cls, "msgname");
    PyObject *fieldnames = msgname == NULL ? NULL : PyObject_GetAttrString(cls, "fieldnames");
    PyObject *wire = fieldnames == NULL ? NULL : PySet_New(fieldnames);
    PyObject *mine = wire == NULL ? NULL : PySet_New(NULL);
    int ok = mine != NULL;
    for (int j = 0; ok && j < l->n_fields; j++) {
        PyObject *name = PyUnicode_InternFromString(l->fields[j].name);
        ok = name != NULL && PySet_Add(mine, name) == 0;
        Py_XDECREF(name);
    }
    if (ok) {
        int same = PyUnicode_Check(msgname) && PyUnicode_CompareWithASCIIString(msgname, l->msgname) == 0 &&
                   PySequence_Size(fieldnames) == l->n_fields && PyObject_RichCompareBool(wire, mine, Py_EQ) == 1;
        if (!same) {
            PyErr_Format(PyExc_ValueError, "FrameReader: the class of message id %lu does not have the fields of "
                         "its wire layout (%s)", msgid, l->msgname);
            ok = 0;
        }
    }
    Py_XDECREF(msgname);
    Py_XDECREF(fieldnames);
    Py_XDECREF(wire);
    Py_XDECREF(mine);
    static const char *header[3] = {"_seq", "_src_system", "_src_component"};
    for (int j = 0; ok && j < l->n_fields + 3; j++) {
        r->offset[k][j] = slot_offset(cls, j < l->n_fields ? l->fields[j].name : header[j - l->n_fields]);
        ok = r->offset[k][j] >= 0;
    }
    if (!ok)
        return -1;
    Py_INCREF(cls);
    Py_XSETREF(r->cls[k], (PyTypeObject *)cls);
    r->size[k] = layout_size(l);
    return 0;
}

static int reader_init(ReaderObject *r, PyObject *args, PyObject *kwargs) {
    static char *names[] = {"crc_extras", "wanted", "fast", "slow", "max_failed", NULL};
    PyObject *extras, *wanted, *fast, *slow;
    long max_failed;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "O!OO!Ol:FrameReader", names, &PyDict_Type, &extras, &wanted,
                                     &PyDict_Type, &fast, &slow, &max_failed))
        return -1;
    if (!PyCallable_Check(slow)) {
        PyErr_SetString(PyExc_TypeError, "FrameReader: slow must be callable");
        return -1;
    }
    Py_ssize_t n = PyDict_Size(extras), pos = 0, k = 0;
    PyObject *key, *value;
    unsigned long (*pairs)[2] = PyMem_Calloc((size_t)(n > 0 ? n : 1), sizeof *pairs);
    if (pairs == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    while (PyDict_Next(extras, &pos, &key, &value)) {
        unsigned long id = PyLong_AsUnsignedLong(key), extra = PyLong_AsUnsignedLong(value);
        if (PyErr_Occurred() || id > 0xFFFFFF || extra > 255) {
            PyMem_Free(pairs);
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "FrameReader: crc_extras maps 24-bit ids to bytes");
            return -1;
        }
        pairs[k][0] = id;
        pairs[k][1] = extra;
        k++;
    }
    qsort(pairs, (size_t)n, sizeof *pairs, by_id);
    PyMem_Free(r->ids);
    PyMem_Free(r->extras);
    r->ids = PyMem_Calloc((size_t)(n > 0 ? n : 1), sizeof *r->ids);
    r->extras = PyMem_Calloc((size_t)(n > 0 ? n : 1), 1);
    if (r->ids == NULL || r->extras == NULL) {
        PyMem_Free(pairs);
        PyErr_NoMemory();
        return -1;
    }
    for (k = 0; k < n; k++) {
        r->ids[k] = pairs[k][0];
        r->extras[k] = (unsigned char)pairs[k][1];
    }
    r->n_ids = n;
    PyMem_Free(pairs);
    PyMem_Free(r->wanted);
    r->wanted = NULL;
    r->n_wanted = 0;
    r->any_wanted = wanted == Py_None;
    if (!r->any_wanted) {
        PyObject *seq = PySequence_Fast(wanted, "FrameReader: wanted must be None or a collection of ids");
        if (seq == NULL)
            return -1;
        Py_ssize_t m = PySequence_Fast_GET_SIZE(seq);
        r->wanted = PyMem_Calloc((size_t)(m > 0 ? m : 1), sizeof *r->wanted);
        if (r->wanted == NULL) {
            Py_DECREF(seq);
            PyErr_NoMemory();
            return -1;
        }
        for (k = 0; k < m; k++) {
            r->wanted[k] = PyLong_AsUnsignedLong(PySequence_Fast_GET_ITEM(seq, k));
            if (PyErr_Occurred()) {
                Py_DECREF(seq);
                return -1;
            }
        }
        Py_DECREF(seq);
        qsort(r->wanted, (size_t)m, sizeof *r->wanted, by_id);
        r->n_wanted = m;
    }
    for (int j = 0; j < N_LAYOUTS; j++) /* __init__ again: only the new `fast` counts */
        Py_CLEAR(r->cls[j]);
    pos = 0;
    while (PyDict_Next(fast, &pos, &key, &value))
        if (set_fast_class(r, key, value) < 0)
            return -1;
    Py_INCREF(slow);
    Py_XSETREF(r->slow, slow);
    r->max_failed = max_failed;
    return 0;
}

static Py_ssize_t frame_length(const unsigned char *b, Py_ssize_t n, Py_ssize_t i) {
    /* The whole length of the frame that starts at b[i] as its header claims; 0: b ends before the length is
     * known; -1: no frame starts here (no magic byte, or MAVLink 2 incompatibility flags no version defines). */
    if (b[i] == MAGIC_V2) {
        if (n - i < 3)
            return 0;
        if (b[i + 2] & ~IFLAG_SIGNED)
            return -1;
        return HEADER_V2_LEN + b[i + 1] + CHECKSUM_LEN + (b[i + 2] ? SIGNATURE_LEN : 0);
    }
    if (b[i] == MAGIC_V1) {
        if (n - i < 2)
            return 0;
        return HEADER_V1_LEN + b[i + 1] + CHECKSUM_LEN;
    }
    return -1;
}

static Py_ssize_t next_magic(const unsigned char *b, Py_ssize_t n, Py_ssize_t i) {
    while (i < n && b[i] != MAGIC_V2 && b[i] != MAGIC_V1)
        i++;
    return i;
}

static unsigned long frame_id(const unsigned char *f) {
    return f[0] == MAGIC_V2 ? (unsigned long)f[7] | ((unsigned long)f[8] << 8) | ((unsigned long)f[9] << 16) : f[5];
}

static int fast_layout(const ReaderObject *r, unsigned long msgid) {
    /* The layout the reader decodes this id with itself (it has a class for it), else -1. */
    int k = layout_of(msgid);
    return k >= 0 && r->cls[k] != NULL ? k : -1;
}

static PyObject *decode_layout(const ReaderObject *r, int k, const unsigned char *f, Py_ssize_t total) {
    /* The message of layout k in the complete frame f: its payload zero-padded to the layout's size (MAVLink 2
     * cuts trailing zeros) and cut to it (bytes past this version's fields are ignored), as pymavlink does. */
    int v2 = f[0] == MAGIC_V2;
    Py_ssize_t start = v2 ? HEADER_V2_LEN : HEADER_V1_LEN, len = f[1];
    if (start + len + CHECKSUM_LEN > total) {
        PyErr_SetString(PyExc_ValueError, "FrameReader: the frame is shorter than its header says");
        return NULL;
    }
    unsigned char payload[MAX_PAYLOAD + 8];
    memset(payload, 0, sizeof payload);
    memcpy(payload, f + start, (size_t)(len < r->size[k] ? len : r->size[k]));
    PyTypeObject *cls = r->cls[k];
    PyObject *o = cls->tp_alloc(cls, 0);
    if (o == NULL)
        return NULL;
    const Layout *l = &LAYOUTS[k];
    const unsigned char *p = payload, *h = v2 ? f + 4 : f + 2; /* h: seq, sysid, compid */
    for (int j = 0; j < l->n_fields + 3; j++) {
        PyObject *value;
        if (j < l->n_fields) {
            value = field_value(&l->fields[j], p);
            p += field_size(&l->fields[j]);
        } else {
            value = PyLong_FromUnsignedLong(h[j - l->n_fields]);
        }
        if (value == NULL) {
            Py_DECREF(o);
            return NULL;
        }
        PyObject **slot = (PyObject **)((char *)o + r->offset[k][j]); /* empty: the instance is new */
        Py_XSETREF(*slot, value);
    }
    return o;
}

static PyObject *decode_frame(ReaderObject *r, PyObject *frame) {
    /* The message of a complete bytes frame: from its layout when the id has a class, else slow(frame). */
    const unsigned char *f = (const unsigned char *)PyBytes_AS_STRING(frame);
    Py_ssize_t total = PyBytes_GET_SIZE(frame);
    if (total < HEADER_V1_LEN || (f[0] == MAGIC_V2 && total < HEADER_V2_LEN) ||
        (f[0] != MAGIC_V2 && f[0] != MAGIC_V1)) {
        PyErr_SetString(PyExc_ValueError, "FrameReader: not a MAVLink frame");
        return NULL;
    }
    int k = fast_layout(r, frame_id(f));
    if (k >= 0)
        return decode_layout(r, k, f, total);
    if (r->slow == NULL) {
        PyErr_SetString(PyExc_ValueError, "FrameReader: no decoder for this message id");
        return NULL;
    }
    return PyObject_CallOneArg(r->slow, frame);
}

PyDoc_STRVAR(reader_decode_doc,
"decode(frame) -> message\n\n"
"The message of one complete frame (bytes; its CRC is not checked): built from the wire layout when its id is\n"
"one of ``fast``, else ``slow(frame)``.");

static PyObject *reader_decode(ReaderObject *r, PyObject *frame) {
    if (!PyBytes_Check(frame)) {
        PyErr_SetString(PyExc_TypeError, "FrameReader.decode takes the frame as bytes");
        return NULL;
    }
    return decode_frame(r, frame);
}

PyDoc_STRVAR(reader_scan_doc,
"scan(buf, final, keep_skipped) -> (consumed, items, counts)\n\n"
"Every frame in ``buf`` (bytes or bytearray) whose CRC is good, in order: ``items`` is a list of (frame,\n"
"message), with (frame, None) for a good frame whose id is not wanted when ``keep_skipped``. A candidate that\n"
"fails its CRC, has an id outside ``crc_extras`` or that ``slow`` refuses (any Exception) is not a frame: the\n"
"scan resumes at the next magic byte after its first byte; after ``max_failed`` failed candidates the rest of\n"
"``buf`` is junk. ``final``: ``buf`` is a whole datagram (a frame cut at its end is junk); otherwise an\n"
"unfinished frame at the end is left, unconsumed. ``counts``: None when all are 0, else (junk_bytes,\n"
"bad_frames, truncated, unknown_ids, skipped, abandoned).");

static PyObject *reader_scan(ReaderObject *r, PyObject *const *args, Py_ssize_t nargs) {
    if (takes("FrameReader.scan", nargs, 3) < 0)
        return NULL;
    int final = PyObject_IsTrue(args[1]), keep_skipped = PyObject_IsTrue(args[2]);
    if (final < 0 || keep_skipped < 0)
        return NULL;
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0)
        return NULL;
    const unsigned char *b = (const unsigned char *)view.buf;
    Py_ssize_t n = view.len, i = 0, junk = 0, bad = 0, truncated = 0, unknown = 0, skipped = 0, abandoned = 0;
    long failed = 0;
    PyObject *items = PyList_New(0);
    if (items == NULL)
        goto fail;
    while (i < n) {
        if (failed > r->max_failed) { /* garbage: what is left of it costs nothing more */
            abandoned++;
            junk += n - i;
            i = n;
            break;
        }
        Py_ssize_t total = frame_length(b, n, i);
        if (total < 0) {
            failed += b[i] == MAGIC_V2 || b[i] == MAGIC_V1;
            Py_ssize_t next = next_magic(b, n, i + 1);
            junk += next - i;
            i = next;
            continue;
        }
        if (total == 0 || n - i < total)
            break;
        const unsigned char *f = b + i;
        unsigned long msgid = frame_id(f);
        Py_ssize_t at = find_id(r->ids, r->n_ids, msgid);
        int good = 0;
        if (at < 0) { /* no CRC_EXTRA: nothing can vouch for it */
            unknown++;
        } else {
            Py_ssize_t crc_at = total - CHECKSUM_LEN - (f[0] == MAGIC_V2 && (f[2] & IFLAG_SIGNED) ? SIGNATURE_LEN : 0);
            unsigned int crc = x25(&r->extras[at], 1, x25(f + 1, crc_at - 1, 0xFFFF));
            good = crc == ((unsigned int)f[crc_at] | ((unsigned int)f[crc_at + 1] << 8));
            bad += !good;
        }
        PyObject *msg = NULL, *frame = NULL;
        if (good) {
            int wanted = r->any_wanted || find_id(r->wanted, r->n_wanted, msgid) >= 0;
            if (!wanted && !keep_skipped) {
                skipped++;
                i += total;
                continue;
            }
            frame = PyBytes_FromStringAndSize((const char *)f, total);
            if (frame == NULL)
                goto fail;
            if (!wanted) {
                skipped++;
                i += total;
                PyObject *item = PyTuple_Pack(2, frame, Py_None);
                Py_DECREF(frame);
                if (item == NULL || PyList_Append(items, item) < 0) {
                    Py_XDECREF(item);
                    goto fail;
                }
                Py_DECREF(item);
                continue;
            }
            msg = decode_frame(r, frame);
            if (msg == NULL) {
                Py_DECREF(frame);
                if (!PyErr_ExceptionMatches(PyExc_Exception))
                    goto fail; /* KeyboardInterrupt and the like are not a bad frame */
                PyErr_Clear();
                bad++;
                good = 0;
            }
        }
        if (!good) {
            failed++;
            Py_ssize_t next = next_magic(b, n, i + 1);
            junk += next - i;
            i = next;
            continue;
        }
        PyObject *item = PyTuple_Pack(2, frame, msg);
        Py_DECREF(frame);
        Py_DECREF(msg);
        if (item == NULL || PyList_Append(items, item) < 0) {
            Py_XDECREF(item);
            goto fail;
        }
        Py_DECREF(item);
        i += total;
    }
    if (final && i < n) {
        truncated++;
        junk += n - i;
        i = n;
    }
    PyBuffer_Release(&view);
    if (junk || bad || truncated || unknown || skipped || abandoned)
        return Py_BuildValue("(nN(nnnnnn))", i, items, junk, bad, truncated, unknown, skipped, abandoned);
    return Py_BuildValue("(nNO)", i, items, Py_None);
fail:
    Py_XDECREF(items);
    PyBuffer_Release(&view);
    return NULL;
}

static PyMethodDef reader_methods[] = {
    {"scan", (PyCFunction)(void (*)(void))reader_scan, METH_FASTCALL, reader_scan_doc},
    {"decode", (PyCFunction)reader_decode, METH_O, reader_decode_doc},
    {NULL, NULL, 0, NULL},
};

PyDoc_STRVAR(reader_doc,
"FrameReader(crc_extras, wanted, fast, slow, max_failed)\n\n"
"The frame scanner's loop (qnav.link.framing): frames cut out of untrusted bytes, each candidate's X.25 CRC\n"
"checked with its id's byte of ``crc_extras`` ({id: CRC_EXTRA}) before anything is decoded. ``wanted``: the\n"
"ids worth decoding (None: all). ``fast``: {id: class} of the ids decoded here from their wire layout (see\n"
"FAST_WIRE_FORMATS); every other wanted id is ``slow(frame)``'s.");

static PyTypeObject ReaderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "qnav.core._hotpath.FrameReader",
    .tp_basicsize = sizeof(ReaderObject),
    .tp_dealloc = (destructor)reader_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = reader_doc,
    .tp_traverse = (traverseproc)reader_traverse,
    .tp_clear = (inquiry)reader_clear,
    .tp_methods = reader_methods,
    .tp_init = (initproc)reader_init,
    .tp_new = PyType_GenericNew,
};

/* ----------------------------------------------------------------------------------------- StepCore */

/* qnav.runtime.step.StepPlanner's per-step work, one call each for plan and setpoint: the step's state into the
 * runner's input buffer, the runner's run() (the one call back into Python: onnxruntime, or a baseline's
 * network), the finite argmax of its Q-values, the budget check, the loop guard's choice and the move; then the
 * target's map px → NED and its SET_POSITION_TARGET_LOCAL_NED frame. The references are StepPlanner's
 * composition of fill_state, finite_argmax and OneEpisodeGuard.choose, ScalarFrame.to_ned and
 * qnav.link.packers.SetpointPacker.pack (tests/test_runtime_fastpaths.py). */

enum { HOLD_NONE = 0, HOLD_INFERENCE = 1, HOLD_BUDGET = 2 };

typedef struct {
    PyObject_HEAD
    Py_buffer state, q;          /* the runner's float32 input (24) and output (8) buffers, held */
    int have_buffers;
    PyObject *run, *clock, *guard, *mav, *finish;
    double move_x[N_ACTIONS], move_y[N_ACTIONS];
    double ned[6];               /* NED of px (0, 0), then d(NED)/dx, then d(NED)/dy */
    long long budget_ns, inference_ns;
    int hold;
    double north, east;
    unsigned long msgid;
    int crc_extra;
    unsigned char tail[MAX_PAYLOAD];
    int tail_len;
} StepObject;

static PyObject *S_seq, *S_srcSystem, *S_srcComponent, *S_signing, *S_sign_outgoing;

static int step_traverse(StepObject *c, visitproc visit, void *arg) {
    if (c->have_buffers) {
        Py_VISIT(c->state.obj);
        Py_VISIT(c->q.obj);
    }
    Py_VISIT(c->run);
    Py_VISIT(c->clock);
    Py_VISIT(c->guard);
    Py_VISIT(c->mav);
    Py_VISIT(c->finish);
    return 0;
}

static int step_clear(StepObject *c) {
    if (c->have_buffers) {
        c->have_buffers = 0;
        PyBuffer_Release(&c->state);
        PyBuffer_Release(&c->q);
    }
    Py_CLEAR(c->run);
    Py_CLEAR(c->clock);
    Py_CLEAR(c->guard);
    Py_CLEAR(c->mav);
    Py_CLEAR(c->finish);
    return 0;
}

static void step_dealloc(StepObject *c) {
    PyObject_GC_UnTrack(c);
    step_clear(c);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

static int step_init(StepObject *c, PyObject *args, PyObject *kwargs) {
    static char *names[] = {"state", "q", "run", "clock", "guard", "moves", "budget_ns", "ned", "mav", "msgid",
                            "crc_extra", "length", "tail", "finish", NULL};
    PyObject *state, *q, *run, *clock, *guard, *moves, *ned, *mav, *finish;
    long long budget_ns;
    unsigned long msgid;
    int crc_extra, length;
    Py_buffer tail;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOOOLOOkiiy*O", names, &state, &q, &run, &clock, &guard,
                                     &moves, &budget_ns, &ned, &mav, &msgid, &crc_extra, &length, &tail, &finish))
        return -1;
    int ok = 0;
    double flat[2 * N_ACTIONS];
    PyObject *seq = NULL;
    step_clear(c);
    if (!PyCallable_Check(run) || !PyCallable_Check(clock) || !PyCallable_Check(finish)) {
        PyErr_SetString(PyExc_TypeError, "StepCore: run, clock and finish must be callables");
        goto done;
    }
    if (guard != Py_None && !PyObject_TypeCheck(guard, &GuardType)) {
        PyErr_SetString(PyExc_TypeError, "StepCore: guard must be a OneEpisodeGuard or None");
        goto done;
    }
    if (crc_extra < 0 || crc_extra > 255 || msgid > 0xFFFFFF || tail.len < 1 || length > MAX_PAYLOAD ||
        length != 16 + tail.len || ((const unsigned char *)tail.buf)[tail.len - 1] == 0) {
        /* 16: time_boot_ms and x, y, z, first on the wire; a last byte of zero would be truncated */
        PyErr_SetString(PyExc_ValueError, "StepCore: the setpoint's layout is not time, x, y, z, then a tail "
                        "ending in a non-zero byte");
        goto done;
    }
    seq = PySequence_Fast(moves, "StepCore: moves must be 8 (x, y) pairs");
    if (seq == NULL)
        goto done;
    if (PySequence_Fast_GET_SIZE(seq) != N_ACTIONS) {
        PyErr_SetString(PyExc_ValueError, "StepCore: moves must be 8 (x, y) pairs");
        goto done;
    }
    for (int a = 0; a < N_ACTIONS; a++)
        if (read_exactly(PySequence_Fast_GET_ITEM(seq, a), &flat[2 * a], 2, "StepCore: a move") < 0)
            goto done;
    if (read_exactly(ned, c->ned, 6, "StepCore: ned") < 0)
        goto done;
    if (float_buffer(state, &c->state, STATE_DIM, "StepCore", "state") < 0)
        goto done;
    if (float_buffer(q, &c->q, N_ACTIONS, "StepCore", "q") < 0) {
        PyBuffer_Release(&c->state);
        goto done;
    }
    c->have_buffers = 1;
    for (int a = 0; a < N_ACTIONS; a++) {
        c->move_x[a] = flat[2 * a];
        c->move_y[a] = flat[2 * a + 1];
    }
    c->run = Py_NewRef(run);
    c->clock = Py_NewRef(clock);
    c->guard = guard == Py_None ? NULL : Py_NewRef(guard);
    c->mav = Py_NewRef(mav);
    c->finish = Py_NewRef(finish);
    c->budget_ns = budget_ns;
    c->inference_ns = 0;
    c->hold = HOLD_NONE;
    c->north = c->east = 0.0;
    c->msgid = msgid;
    c->crc_extra = crc_extra;
    memcpy(c->tail, tail.buf, (size_t)tail.len);
    c->tail_len = (int)tail.len;
    ok = 1;
done:
    Py_XDECREF(seq);
    PyBuffer_Release(&tail);
    return ok ? 0 : -1;
}

static int take_long(PyObject *r, long long *v) {
    /* The integer value of a new reference `r` (released); -1 with an exception set if r is NULL or no int. */
    if (r == NULL)
        return -1;
    *v = PyLong_AsLongLong(r);
    Py_DECREF(r);
    return (*v == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int now_ns(StepObject *c, long long *t) {
    return take_long(PyObject_CallNoArgs(c->clock), t);
}

PyDoc_STRVAR(step_plan_doc,
"plan(x, y, ranges, obstacles, goal_x, goal_y, rx_ns) -> (target_x, target_y, action)\n\n"
"The step's target in px and its action; action -1: hold at (x, y), for the reason :attr:`hold_reason`\n"
"gives (\"inference\": run() raised or gave a non-finite value; \"budget\": the budget from ``rx_ns``, the\n"
"clock's time the telemetry arrived, ran out). The state goes into the runner's input buffer; any Exception\n"
"of run() is a hold, not an error. :attr:`inference_ns` is the time of run() and the argmax.");

static PyObject *step_plan(StepObject *c, PyObject *const *args, Py_ssize_t nargs) {
    if (takes("plan", nargs, 7) < 0)
        return NULL;
    if (!c->have_buffers) {
        PyErr_SetString(PyExc_RuntimeError, "StepCore: not initialised");
        return NULL;
    }
    float *state = (float *)c->state.buf;
    const float *qf = (const float *)c->q.buf;
    long long rx_ns = PyLong_AsLongLong(args[6]);
    if (rx_ns == -1 && PyErr_Occurred())
        return NULL;
    if (state_into(NULL, state, args[0], args[1], args[2], args[3], args[4], args[5]) < 0)
        return NULL;
    long long t0, t1;
    if (now_ns(c, &t0) < 0)
        return NULL;
    long action;
    double q[N_ACTIONS];
    PyObject *r = PyObject_CallNoArgs(c->run);
    if (r == NULL) {
        if (!PyErr_ExceptionMatches(PyExc_Exception))
            return NULL; /* KeyboardInterrupt, SystemExit: not the session's failure */
        PyErr_Clear();   /* any failure of the session is a hold, not a crash */
        action = -1;
    } else {
        Py_DECREF(r);
        for (int a = 0; a < N_ACTIONS; a++)
            q[a] = qf[a];
        action = argmax_of_finite(q, N_ACTIONS); /* -1 if any value is NaN or ±inf */
    }
    if (now_ns(c, &t1) < 0)
        return NULL;
    c->inference_ns = t1 - t0;
    if (action < 0 || t1 - rx_ns > c->budget_ns) {
        c->hold = action < 0 ? HOLD_INFERENCE : HOLD_BUDGET;
        PyObject *minus_one = PyLong_FromLong(-1);
        if (minus_one == NULL)
            return NULL;
        PyObject *out = PyTuple_Pack(3, args[0], args[1], minus_one);
        Py_DECREF(minus_one);
        return out;
    }
    if (c->guard != NULL) { /* the guard reads the state as float32 holds it, as in eval */
        double s[STATE_DIM];
        for (int i = 0; i < STATE_DIM; i++)
            s[i] = state[i];
        action = guard_pick((GuardObject *)c->guard, q, s, 1);
    }
    double x, y;
    if (as_double(args[0], &x) < 0 || as_double(args[1], &y) < 0)
        return NULL;
    return Py_BuildValue("(ddl)", x + c->move_x[action], y + c->move_y[action], action);
}

static void to_ned(const StepObject *c, double x, double y, double *north, double *east) {
    /* ScalarFrame.to_ned, in its order of operations. */
    *north = c->ned[0] + x * c->ned[2] + y * c->ned[4];
    *east = c->ned[1] + x * c->ned[3] + y * c->ned[5];
}

PyDoc_STRVAR(step_to_ned_doc, "to_ned(x, y) -> (north, east)\n\nMap px to NED metres (ScalarFrame.to_ned).");

static PyObject *step_to_ned(StepObject *c, PyObject *const *args, Py_ssize_t nargs) {
    double x, y, north, east;
    if (takes("to_ned", nargs, 2) < 0 || as_double(args[0], &x) < 0 || as_double(args[1], &y) < 0)
        return NULL;
    to_ned(c, x, y, &north, &east);
    return Py_BuildValue("(dd)", north, east);
}

static int fits_float32(double v) {
    return isfinite(v) && isfinite((float)v);
}

static void put_u32(unsigned char *p, uint32_t v) {
    memcpy(p, &v, 4);
}

static void put_f32(unsigned char *p, double v) {
    float f = (float)v;
    memcpy(p, &f, 4);
}

static int attr_long(PyObject *obj, PyObject *name, long long *v) {
    return take_long(PyObject_GetAttr(obj, name), v);
}

PyDoc_STRVAR(step_setpoint_doc,
"setpoint(time_ms, x, y, down) -> bytes | None\n\n"
"The SET_POSITION_TARGET_LOCAL_NED frame of target (x, y) px at ``down`` metres, with the link encoder's\n"
"sequence number (advanced), ids and signing, as SetpointPacker.pack makes it; None, and nothing advanced,\n"
"if north, east or down would not be a finite float32. :attr:`last_ned` keeps the last frame's target.");

static PyObject *step_setpoint(StepObject *c, PyObject *const *args, Py_ssize_t nargs) {
    if (takes("setpoint", nargs, 4) < 0)
        return NULL;
    if (c->mav == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "StepCore: not initialised");
        return NULL;
    }
    double x, y, down, north, east;
    unsigned long long time_ms = PyLong_AsUnsignedLongLongMask(args[0]);
    if ((time_ms == (unsigned long long)-1 && PyErr_Occurred()) || as_double(args[1], &x) < 0 ||
        as_double(args[2], &y) < 0 || as_double(args[3], &down) < 0)
        return NULL;
    to_ned(c, x, y, &north, &east);
    if (!(fits_float32(north) && fits_float32(east) && fits_float32(down)))
        Py_RETURN_NONE;
    long long seq, sysid, compid;
    if (attr_long(c->mav, S_seq, &seq) < 0 || attr_long(c->mav, S_srcSystem, &sysid) < 0 ||
        attr_long(c->mav, S_srcComponent, &compid) < 0)
        return NULL;
    PyObject *signing = PyObject_GetAttr(c->mav, S_signing);
    if (signing == NULL)
        return NULL;
    PyObject *flag = PyObject_GetAttr(signing, S_sign_outgoing);
    Py_DECREF(signing);
    if (flag == NULL)
        return NULL;
    int signs = PyObject_IsTrue(flag);
    Py_DECREF(flag);
    if (signs < 0)
        return NULL;
    int length = 16 + c->tail_len;
    unsigned char frame[HEADER_V2_LEN + MAX_PAYLOAD + CHECKSUM_LEN];
    unsigned char *p = frame + HEADER_V2_LEN;
    frame[0] = MAGIC_V2;
    frame[1] = (unsigned char)length;
    frame[2] = signs ? IFLAG_SIGNED : 0;
    frame[3] = 0;
    frame[4] = (unsigned char)seq;
    frame[5] = (unsigned char)sysid;
    frame[6] = (unsigned char)compid;
    frame[7] = (unsigned char)(c->msgid & 0xFF);
    frame[8] = (unsigned char)((c->msgid >> 8) & 0xFF);
    frame[9] = (unsigned char)(c->msgid >> 16);
    put_u32(p, (uint32_t)(time_ms & 0xFFFFFFFFu));
    put_f32(p + 4, north);
    put_f32(p + 8, east);
    put_f32(p + 12, down);
    memcpy(p + 16, c->tail, (size_t)c->tail_len);
    PyObject *next = PyLong_FromLongLong((seq + 1) & 0xFF); /* Python's (seq + 1) % 256 */
    if (next == NULL || PyObject_SetAttr(c->mav, S_seq, next) < 0) {
        Py_XDECREF(next);
        return NULL;
    }
    Py_DECREF(next);
    c->north = north;
    c->east = east;
    Py_ssize_t body = HEADER_V2_LEN + length;
    if (signs) /* the signature is the link's (qnav.link.packers.finish_frame): it adds the CRC too */
        return PyObject_CallFunction(c->finish, "Oy#i", c->mav, (const char *)frame, body, c->crc_extra);
    unsigned char extra = (unsigned char)c->crc_extra;
    unsigned int crc = x25(&extra, 1, x25(frame + 1, body - 1, 0xFFFF));
    frame[body] = (unsigned char)(crc & 0xFF);
    frame[body + 1] = (unsigned char)(crc >> 8);
    return PyBytes_FromStringAndSize((const char *)frame, body + CHECKSUM_LEN);
}

static PyObject *step_hold_reason(StepObject *c, void *closure) {
    (void)closure;
    return PyUnicode_FromString(c->hold == HOLD_INFERENCE ? "inference" : c->hold == HOLD_BUDGET ? "budget" : "");
}

static PyObject *step_last_ned(StepObject *c, void *closure) {
    (void)closure;
    return Py_BuildValue("(dd)", c->north, c->east);
}

static PyMethodDef step_methods[] = {
    {"plan", (PyCFunction)(void (*)(void))step_plan, METH_FASTCALL, step_plan_doc},
    {"setpoint", (PyCFunction)(void (*)(void))step_setpoint, METH_FASTCALL, step_setpoint_doc},
    {"to_ned", (PyCFunction)(void (*)(void))step_to_ned, METH_FASTCALL, step_to_ned_doc},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef step_members[] = {
    {"inference_ns", T_LONGLONG, offsetof(StepObject, inference_ns), 0,
     "Nanoseconds of the last plan's run() and argmax (the runtime sets 0 for a step that held on stale "
     "telemetry)."},
    {"budget_ns", T_LONGLONG, offsetof(StepObject, budget_ns), READONLY, "The step's budget from rx_ns."},
    {NULL, 0, 0, 0, NULL},
};

static PyGetSetDef step_getset[] = {
    {"hold_reason", (getter)step_hold_reason, NULL,
     "Why the last hold held: \"inference\" or \"budget\" (\"\" before any hold).", NULL},
    {"last_ned", (getter)step_last_ned, NULL, "(north, east) of the last setpoint frame made.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

PyDoc_STRVAR(step_doc,
"StepCore(state, q, run, clock, guard, moves, budget_ns, ned, mav, msgid, crc_extra, length, tail, finish)\n\n"
"The runtime step's work (qnav.runtime.step.StepPlanner, which subclasses it and says what each argument is):\n"
":meth:`plan` and :meth:`setpoint`, one call each.");

static PyTypeObject StepType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "qnav.core._hotpath.StepCore",
    .tp_basicsize = sizeof(StepObject),
    .tp_dealloc = (destructor)step_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC | Py_TPFLAGS_BASETYPE,
    .tp_doc = step_doc,
    .tp_traverse = (traverseproc)step_traverse,
    .tp_clear = (inquiry)step_clear,
    .tp_methods = step_methods,
    .tp_members = step_members,
    .tp_getset = step_getset,
    .tp_init = (initproc)step_init,
    .tp_new = PyType_GenericNew,
};

/* ------------------------------------------------------------------------------------------- module */

static PyMethodDef module_methods[] = {
    {"fill_state", (PyCFunction)(void (*)(void))fill_state, METH_FASTCALL, fill_state_doc},
    {"is_unsure", (PyCFunction)(void (*)(void))is_unsure, METH_FASTCALL, is_unsure_doc},
    {"finite_argmax", (PyCFunction)finite_argmax, METH_O, finite_argmax_doc},
    {"append_crc", (PyCFunction)(void (*)(void))append_crc, METH_FASTCALL, append_crc_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "qnav.core._hotpath",
    "The runtime step's per-call paths in C (fill_state, is_unsure, finite_argmax, append_crc, OneEpisodeGuard, "
    "FrameReader, StepCore).",
    -1,
    module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__hotpath(void) {
    if (PyType_Ready(&GuardType) < 0 || PyType_Ready(&ReaderType) < 0 || PyType_Ready(&StepType) < 0)
        return NULL;
    S_seq = PyUnicode_InternFromString("seq");
    S_srcSystem = PyUnicode_InternFromString("srcSystem");
    S_srcComponent = PyUnicode_InternFromString("srcComponent");
    S_signing = PyUnicode_InternFromString("signing");
    S_sign_outgoing = PyUnicode_InternFromString("sign_outgoing");
    if (S_seq == NULL || S_srcSystem == NULL || S_srcComponent == NULL || S_signing == NULL || S_sign_outgoing == NULL)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&GuardType);
    Py_INCREF(&ReaderType);
    Py_INCREF(&StepType);
    if (PyModule_AddObject(m, "OneEpisodeGuard", (PyObject *)&GuardType) < 0 ||
        PyModule_AddObject(m, "FrameReader", (PyObject *)&ReaderType) < 0 ||
        PyModule_AddObject(m, "StepCore", (PyObject *)&StepType) < 0 ||
        PyModule_AddObject(m, "FAST_WIRE_FORMATS", wire_formats()) < 0 ||
        PyModule_AddIntConstant(m, "STATE_DIM", STATE_DIM) < 0 ||
        PyModule_AddIntConstant(m, "N_RANGES", N_RANGES) < 0 ||
        PyModule_AddIntConstant(m, "N_OBSTACLE_SLOTS", N_SLOTS) < 0 ||
        PyModule_AddIntConstant(m, "RANGES_START", RANGES_AT) < 0 ||
        PyModule_AddIntConstant(m, "OBSTACLES_START", SLOTS_AT) < 0 ||
        PyModule_AddIntConstant(m, "GOAL_START", GOAL_AT) < 0 ||
        PyModule_AddIntConstant(m, "N_ACTIONS", N_ACTIONS) < 0 ||
        PyModule_AddObject(m, "PAD_POINT", Py_BuildValue("(dd)", PAD_X, PAD_Y)) < 0 ||
        PyModule_AddStringConstant(m, "SOURCE_SHA256", QNAV_SOURCE_SHA256) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
