/* The runtime's compiled paths, qnav.runtime._native: the step (StepCore) and the one-episode loop guard it
 * calls (OneEpisodeGuard, runtime/_loop_guard.c), docs/runtime.md, "Native code". Each is the fast twin of
 * Python that stays the reference, and the runtime uses that Python when this module is missing or stale:
 *
 *   StepCore        ≡ qnav.runtime.step.StepCorePy
 *   OneEpisodeGuard ≡ qnav.runtime.loop_guard.OneEpisodeGuardPy
 *
 * The step uses the core's state builder and argmax (core/_native.h) and the link's X.25 CRC
 * (link/_mavwire.h), compiled into this module from the rooms below.
 */
#include "_loop_guard.h"
#include "_vehicle_guard.h"
#include "../link/_mavwire.h"
#include <structmember.h>

/* qnav.runtime.step.StepPlanner's per-step work, one call each for plan and setpoint: the step's state into the
 * runner's input buffer, the runner's run() (the one call back into Python: onnxruntime, or a baseline's
 * network), the finite argmax of its Q-values, the budget check, the loop guard's choice and the move; then the
 * target's map px → NED and its SET_POSITION_TARGET_LOCAL_NED frame. The reference is StepCorePy, which composes
 * fill_state, finite_argmax and OneEpisodeGuard.choose, ScalarFrame.to_ned's arithmetic and the frame of
 * qnav.link.packers.SetpointPacker.pack; tests/test_runtime_step.py holds the step to that composition. */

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
    .tp_name = "qnav.runtime._native.StepCore",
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

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "qnav.runtime._native",
    "The runtime's compiled paths: StepCore, OneEpisodeGuard and VehicleGuardCore (runtime/_step.c, "
    "runtime/_loop_guard.c, runtime/_vehicle_guard.c).",
    -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__native(void) {
    if (PyType_Ready(&GuardType) < 0 || PyType_Ready(&StepType) < 0 || PyType_Ready(&VehicleGuardType) < 0)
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
    Py_INCREF(&StepType);
    Py_INCREF(&VehicleGuardType);
    if (PyModule_AddObject(m, "OneEpisodeGuard", (PyObject *)&GuardType) < 0 ||
        PyModule_AddObject(m, "StepCore", (PyObject *)&StepType) < 0 ||
        PyModule_AddObject(m, "VehicleGuardCore", (PyObject *)&VehicleGuardType) < 0 || add_layout_constants(m) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
