/* The vehicle guard's one-vehicle choice, compiled (runtime/vehicle_guard.py: VehicleGuardPy is its Python
 * twin and reference; tests/test_vehicle_guard.py holds the two equal).
 *
 * The same arithmetic, operation for operation, as VehicleGuardPy.choose and core/kinematics.follow_step_one:
 * Python's float min/max (the first argument unless the second is strictly beyond it), Python's float
 * modulo, libm's sqrt, atan2, sin and cos, and no fused multiply-add (setup.py builds with contraction off).
 */
#include "../core/_native.h"
#include <math.h>
#include <stdlib.h>
#include "_vehicle_guard.h"

#define PYMIN(a, b) ((b) < (a) ? (b) : (a))
#define PYMAX(a, b) ((b) > (a) ? (b) : (a))
#define MAX_LENGTHS 8
#define MAX_CANDIDATES (N_ACTIONS * MAX_LENGTHS + 1)
#define MAX_TIERS 16

typedef struct {
    double max_speed, accel, decel, speed_tau_s, max_yaw_rate, max_lat_accel, min_turn_radius, yaw_tau_s,
        lookahead_min, stop_radius, turn_speed_frac;
} Px;

typedef struct {
    PyObject_HEAD
    Px p;
    double *field;
    Py_ssize_t nx, ny;
    double cell, width, height, dt, brake_ahead, ball_radius, escape_clearance, rest_speed;
    int n_lengths, horizon, substeps, escape, n_order;
    double lengths[MAX_LENGTHS];
    double order_static[MAX_TIERS], order_ball[MAX_TIERS];
    int order_brake[MAX_TIERS];
    double act_x[N_ACTIONS], act_y[N_ACTIONS];
} VGuard;

static double py_mod(double a, double b) {
    /* Python's float a % b (b > 0 here): the result has the sign of b. */
    double m = fmod(a, b);
    if (m != 0.0) {
        if ((b < 0.0) != (m < 0.0))
            m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

static void follow_one(const Px *p, double *x, double *y, double *psi, double *v, double *w, double cx, double cy,
                       double dt) {
    double ex = cx - *x, ey = cy - *y;
    double dist = sqrt(ex * ex + ey * ey);
    double alpha = py_mod(atan2(ey, ex) - *psi + M_PI, 2.0 * M_PI) - M_PI;
    double cos_a = cos(alpha);
    double curvature;
    if (cos_a < 0.0)
        curvature = alpha >= 0.0 ? 1e9 : -1e9;
    else
        curvature = 2.0 * sin(alpha) / PYMAX(dist, p->lookahead_min);
    double tightest = PYMIN(fabs(curvature), 1.0 / p->min_turn_radius);
    double corner = sqrt(p->max_lat_accel / PYMAX(tightest, 1e-12));
    double brake = sqrt(2.0 * p->decel * PYMAX(dist - p->stop_radius, 0.0));
    double v_cmd = dist > p->stop_radius
                       ? PYMIN(PYMIN(p->max_speed, brake), corner) * PYMAX(p->turn_speed_frac, cos_a)
                       : 0.0;
    double dv = (v_cmd - *v) * PYMIN(1.0, dt / p->speed_tau_s);
    double vv = PYMAX(*v + PYMIN(PYMAX(dv, -p->decel * dt), p->accel * dt), 0.0);
    double limit = PYMIN(PYMIN(p->max_yaw_rate, p->max_lat_accel / PYMAX(vv, 1e-9)), vv / p->min_turn_radius);
    double w_cmd = PYMIN(PYMAX(vv * curvature, -limit), limit);
    double ww = *w + (w_cmd - *w) * PYMIN(1.0, dt / p->yaw_tau_s);
    ww = PYMIN(PYMAX(ww, -limit), limit);
    double ps = py_mod(*psi + ww * dt + M_PI, 2.0 * M_PI) - M_PI;
    *x = *x + vv * dt * cos(ps);
    *y = *y + vv * dt * sin(ps);
    *psi = ps;
    *v = vv;
    *w = ww;
}

static double field_at(const VGuard *g, double x, double y) {
    if (!(0.0 < x && x < g->width && 0.0 < y && y < g->height))
        return -1.0;
    Py_ssize_t ix = (Py_ssize_t)(x / g->cell), iy = (Py_ssize_t)(y / g->cell);
    ix = PYMIN(ix, g->nx - 1);
    iy = PYMIN(iy, g->ny - 1);
    return g->field[ix * g->ny + iy];
}

/* (static, ball, escape) least clearances of the path chasing offset (ox, oy); VehicleGuardPy.clearances. */
static void clearances(const VGuard *g, double x, double y, double psi, double v, double w, double ox, double oy,
                       const double *bx, const double *by, double out[3]) {
    double st = INFINITY, gap = INFINITY, esc = INFINITY;
    for (int r = 0; r < g->horizon; r++) {
        if (r == g->escape)
            esc = PYMIN(st, gap);
        double cx = x + ox, cy = y + oy;
        for (int s = 0; s < g->substeps; s++)
            follow_one(&g->p, &x, &y, &psi, &v, &w, cx, cy, g->dt);
        st = PYMIN(st, field_at(g, x, y));
        for (int j = 0; j < N_SLOTS; j++) {
            double dx = x - bx[j], dy = y - by[j];
            gap = PYMIN(gap, sqrt(dx * dx + dy * dy) - g->ball_radius);
        }
    }
    if (g->escape == g->horizon)
        esc = PYMIN(st, gap);
    out[0] = st;
    out[1] = gap;
    out[2] = esc;
}

PyDoc_STRVAR(vg_choose_doc,
"choose(q, state, x, y, psi, v, w) -> (carrot_x, carrot_y, index): VehicleGuardPy.choose, compiled.");

static PyObject *vg_choose(VGuard *g, PyObject *const *args, Py_ssize_t nargs) {
    if (takes("choose", nargs, 7) < 0)
        return NULL;
    double q[N_ACTIONS], st[STATE_DIM], x, y, psi, v, w;
    if (read_exactly(args[0], q, N_ACTIONS, "VehicleGuardCore.choose: q") < 0 ||
        read_exactly(args[1], st, STATE_DIM, "VehicleGuardCore.choose: state") < 0 || as_double(args[2], &x) < 0 ||
        as_double(args[3], &y) < 0 || as_double(args[4], &psi) < 0 || as_double(args[5], &v) < 0 ||
        as_double(args[6], &w) < 0)
        return NULL;
    int order[N_ACTIONS];
    for (int a = 0; a < N_ACTIONS; a++) { /* stable insertion sort, best Q first */
        int k = a;
        while (k > 0 && q[order[k - 1]] < q[a]) {
            order[k] = order[k - 1];
            k--;
        }
        order[k] = a;
    }
    double ox[MAX_CANDIDATES], oy[MAX_CANDIDATES], known[MAX_CANDIDATES][3];
    int n = 0;
    for (int i = 0; i < N_ACTIONS; i++)
        for (int l = 0; l < g->n_lengths; l++, n++) {
            ox[n] = g->lengths[l] * g->act_x[order[i]];
            oy[n] = g->lengths[l] * g->act_y[order[i]];
        }
    ox[n] = cos(psi) * g->brake_ahead;
    oy[n] = sin(psi) * g->brake_ahead;
    int brake = n, n_known = 0;
    double bx[N_SLOTS], by[N_SLOTS];
    for (int j = 0; j < N_SLOTS; j++) {
        bx[j] = st[SLOTS_AT + 2 * j];
        by[j] = st[SLOTS_AT + 2 * j + 1];
    }
    int resting = v <= g->rest_speed, pick = -1;
    for (int t = 0; t < g->n_order && pick < 0; t++) {
        double ms = g->order_static[t], mb = g->order_ball[t];
        if (g->order_brake[t]) {
            if (resting)
                continue;
            if (n_known == brake)
                clearances(g, x, y, psi, v, w, ox[brake], oy[brake], bx, by, known[n_known++]);
            if (known[brake][0] >= ms && known[brake][1] >= mb)
                pick = brake;
            continue;
        }
        for (int k = 0; k < brake; k++) {
            if (k == n_known)
                clearances(g, x, y, psi, v, w, ox[k], oy[k], bx, by, known[n_known++]);
            if (known[k][0] >= ms && known[k][1] >= mb) {
                pick = k;
                break;
            }
        }
    }
    if (pick < 0) {
        if (n_known == brake)
            clearances(g, x, y, psi, v, w, ox[brake], oy[brake], bx, by, known[n_known++]);
        for (int k = 0; k <= brake && pick < 0; k++)
            if (known[k][2] >= g->escape_clearance && !(resting && k == brake))
                pick = k;
    }
    if (pick < 0) {
        double best = -INFINITY;
        for (int k = 0; k <= brake; k++) {
            double c = PYMIN(known[k][0], known[k][1]);
            if (pick < 0 || c > best) {
                best = c;
                pick = k;
            }
        }
    }
    return Py_BuildValue("(ddi)", x + ox[pick], y + oy[pick], pick);
}

static int read_order(VGuard *g, PyObject *order) {
    PyObject *seq = PySequence_Fast(order, "VehicleGuardCore: order must be a sequence of (static, ball, brake)");
    if (seq == NULL)
        return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    if (n < 1 || n > MAX_TIERS) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "VehicleGuardCore: 1 to 16 tiers");
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        double t[3];
        if (read_exactly(PySequence_Fast_GET_ITEM(seq, i), t, 3, "VehicleGuardCore: a tier") < 0) {
            Py_DECREF(seq);
            return -1;
        }
        g->order_static[i] = t[0];
        g->order_ball[i] = t[1];
        g->order_brake[i] = t[2] != 0.0;
    }
    g->n_order = (int)n;
    Py_DECREF(seq);
    return 0;
}

static int vg_init(VGuard *g, PyObject *args, PyObject *kwds) {
    PyObject *px, *field, *lengths, *order, *actions;
    double cell, width, height, dt, brake_ahead, ball_radius, escape_clearance, rest_speed;
    int horizon, substeps, escape;
    Py_ssize_t nx, ny;
    if (kwds != NULL && PyDict_GET_SIZE(kwds) > 0) {
        PyErr_SetString(PyExc_TypeError, "VehicleGuardCore takes positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOnndddOiiidOdOddd", &px, &field, &nx, &ny, &cell, &width, &height, &lengths,
                          &horizon, &substeps, &escape, &dt, &order, &brake_ahead, &actions, &ball_radius,
                          &escape_clearance, &rest_speed))
        return -1;
    double pv[11], act[2 * N_ACTIONS];
    if (read_exactly(px, pv, 11, "VehicleGuardCore: px") < 0 ||
        read_exactly(actions, act, 2 * N_ACTIONS, "VehicleGuardCore: actions") < 0)
        return -1;
    Py_ssize_t nl = read_values(lengths, g->lengths, MAX_LENGTHS, "VehicleGuardCore: lengths");
    if (nl < 1) {
        if (nl == 0)
            PyErr_SetString(PyExc_ValueError, "VehicleGuardCore: at least one carrot length");
        return -1;
    }
    if (nx < 1 || ny < 1 || horizon < 1 || substeps < 1 || escape < 1 || escape > horizon) {
        PyErr_SetString(PyExc_ValueError, "VehicleGuardCore: grid, horizon, substeps or escape out of range");
        return -1;
    }
    if (read_order(g, order) < 0)
        return -1;
    Py_buffer view;
    if (PyObject_GetBuffer(field, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    if (view.itemsize != 8 || !is_format(view.format, 'd') || view.len != nx * ny * 8) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "VehicleGuardCore: field must hold nx * ny float64 values");
        return -1;
    }
    double *copy = PyMem_Malloc((size_t)view.len);
    if (copy == NULL) {
        PyBuffer_Release(&view);
        PyErr_NoMemory();
        return -1;
    }
    memcpy(copy, view.buf, (size_t)view.len);
    PyBuffer_Release(&view);
    PyMem_Free(g->field);
    g->field = copy;
    memcpy(&g->p, pv, sizeof(pv));
    for (int a = 0; a < N_ACTIONS; a++) {
        g->act_x[a] = act[2 * a];
        g->act_y[a] = act[2 * a + 1];
    }
    g->nx = nx, g->ny = ny, g->cell = cell, g->width = width, g->height = height, g->dt = dt;
    g->n_lengths = (int)nl, g->horizon = horizon, g->substeps = substeps, g->escape = escape;
    g->brake_ahead = brake_ahead, g->ball_radius = ball_radius, g->escape_clearance = escape_clearance;
    g->rest_speed = rest_speed;
    return 0;
}

static void vg_dealloc(VGuard *g) {
    PyMem_Free(g->field);
    Py_TYPE(g)->tp_free((PyObject *)g);
}

static PyMethodDef vg_methods[] = {
    {"choose", (PyCFunction)(void (*)(void))vg_choose, METH_FASTCALL, vg_choose_doc},
    {NULL, NULL, 0, NULL},
};

PyDoc_STRVAR(vg_doc,
"VehicleGuardCore(px, field, nx, ny, cell, width, height, lengths, horizon, substeps, escape, dt, order,\n"
"                 brake_ahead, actions, ball_radius, escape_clearance, rest_speed)\n\n"
"The vehicle guard's one-vehicle choice (qnav.runtime.vehicle_guard.VehicleGuardPy says what each is).");

PyTypeObject VehicleGuardType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "qnav.runtime._native.VehicleGuardCore",
    .tp_basicsize = sizeof(VGuard),
    .tp_dealloc = (destructor)vg_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = vg_doc,
    .tp_methods = vg_methods,
    .tp_init = (initproc)vg_init,
    .tp_new = PyType_GenericNew,
};
