/*
 * fusiond.core._clock: the online clock aligner compiled.
 *
 * `ClockAligner` of fusiond/core/clock.py (the math is in that module's
 * docstring), the same methods and properties: `update`, `to_local`,
 * `residual_us`, `realign`, `ready`, `offset_us`, `drift_ppm`, `resets`,
 * `config`, with the state the offline fit reads (`_restarts`,
 * `_last_restart_at`).  Each stylus has three, and `update` + `to_local` run
 * for every datagram (4,400 a second at 4 styluses x 1 kHz): 3.7 us of Python
 * back to back, more at the live pace, against ~0.3 us here.
 *
 * The arithmetic is the Python's, step for step, so the state and every
 * mapped instant are the same to the bit (tests/core/test_clock_compiled.py
 * feeds both the same streams):
 *
 * - integers are exact: 128-bit here, arbitrary precision there (the
 *   protocol's times are below 2^64, and this type refuses integers beyond
 *   2^120 with OverflowError rather than wrap);
 * - an integer meets a float as Python has it: converted to the nearest
 *   double (round half to even, as int.__float__) before an arithmetic
 *   operation, and compared exactly (`lt_int_float`);
 * - round() is half to even (nearbyint in the default rounding mode);
 * - the envelope refit is the module's own `_refit`, called with the bins as
 *   Python lists (about ten times a second per clock), so it is the same fit;
 * - built with -ffp-contract=off: no fused multiply-add.
 *
 * Pure: no clock, no I/O.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <structmember.h>

typedef __int128 i128;

#define INT_LIMIT (((i128)1) << 120) /* integers taken: |x| < 2^120 */

static PyObject *refit_fn = NULL; /* fusiond.core.clock._refit, set by set_refit() */

/* ------------------------------------------------------------------------ */
/* integers */

/* int(o) as a 128-bit integer; -1 with an exception set when it is not an integer or beyond 2^120. */
static int as_i128(PyObject *o, i128 *out)
{
    if (PyLong_CheckExact(o)) {
        int overflow = 0;
        long long v = PyLong_AsLongLongAndOverflow(o, &overflow);
        if (!overflow) {
            if (v == -1 && PyErr_Occurred())
                return -1;
            *out = v;
            return 0;
        }
    }
    PyObject *n = PyNumber_Long(o); /* int(o): what the Python does with its argument */
    if (n == NULL)
        return -1;
    unsigned char b[16];
    int r = _PyLong_AsByteArray((PyLongObject *)n, b, 16, 1, 1);
    Py_DECREF(n);
    if (r < 0)
        goto big;
    i128 v = 0;
    for (int i = 15; i >= 0; i--)
        v = (v << 8) | b[i];
    if (v >= INT_LIMIT || v <= -INT_LIMIT)
        goto big;
    *out = v;
    return 0;
big:
    PyErr_Clear();
    PyErr_SetString(PyExc_OverflowError, "ClockAligner (compiled): an integer beyond 2^120");
    return -1;
}

static PyObject *from_i128(i128 v)
{
    if (v >= (i128)LLONG_MIN && v <= (i128)LLONG_MAX)
        return PyLong_FromLongLong((long long)v);
    unsigned char b[16];
    for (int i = 0; i < 16; i++) {
        b[i] = (unsigned char)(v & 0xff);
        v >>= 8;
    }
    return _PyLong_FromByteArray(b, 16, 1, 1);
}

/* int < float, exactly (Python's comparison): i < x  <=>  i < ceil(x) for an integer i and a finite x. */
static int lt_int_float(i128 i, double x)
{
    if (isnan(x))
        return 0;
    if (x >= 1.7e38)
        return 1;
    if (x <= -1.7e38)
        return 0;
    return i < (i128)ceil(x);
}

/* int > float, exactly: i > x  <=>  i > floor(x). */
static int gt_int_float(i128 i, double x)
{
    if (isnan(x))
        return 0;
    if (x >= 1.7e38)
        return 0;
    if (x <= -1.7e38)
        return 1;
    return i > (i128)floor(x);
}

/* floor division, as Python's // */
static i128 floordiv(i128 a, i128 b)
{
    i128 q = a / b;
    if ((a % b != 0) && ((a < 0) != (b < 0)))
        q -= 1;
    return q;
}

/* int(round(x)) as Python does it: half to even; ValueError / OverflowError for NaN / infinity. */
static int round_i128(double x, i128 *out)
{
    if (isnan(x)) {
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
        return -1;
    }
    if (isinf(x)) {
        PyErr_SetString(PyExc_OverflowError, "cannot convert float infinity to integer");
        return -1;
    }
    double r = nearbyint(x);
    if (fabs(r) >= 1.3e36) {
        PyErr_SetString(PyExc_OverflowError, "ClockAligner (compiled): an integer beyond 2^120");
        return -1;
    }
    *out = (i128)r;
    return 0;
}

/* ------------------------------------------------------------------------ */
/* growable arrays of integers */

typedef struct {
    i128 *v;
    Py_ssize_t n, cap;
} Vec;

static int vec_reserve(Vec *a, Py_ssize_t n)
{
    if (n <= a->cap)
        return 0;
    Py_ssize_t cap = a->cap ? a->cap : 8;
    while (cap < n)
        cap *= 2;
    i128 *v = PyMem_Realloc(a->v, (size_t)cap * sizeof(i128));
    if (v == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    a->v = v;
    a->cap = cap;
    return 0;
}

static int vec_insert(Vec *a, Py_ssize_t j, i128 x)
{
    if (vec_reserve(a, a->n + 1) < 0)
        return -1;
    memmove(a->v + j + 1, a->v + j, (size_t)(a->n - j) * sizeof(i128));
    a->v[j] = x;
    a->n += 1;
    return 0;
}

static void vec_del_head(Vec *a, Py_ssize_t k)
{
    memmove(a->v, a->v + k, (size_t)(a->n - k) * sizeof(i128));
    a->n -= k;
}

static PyObject *vec_list(const Vec *a)
{
    PyObject *l = PyList_New(a->n);
    if (l == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < a->n; i++) {
        PyObject *x = from_i128(a->v[i]);
        if (x == NULL) {
            Py_DECREF(l);
            return NULL;
        }
        PyList_SET_ITEM(l, i, x);
    }
    return l;
}

/* ------------------------------------------------------------------------ */
/* the aligner */

typedef struct {
    PyObject_HEAD
    PyObject *config;
    /* from the config (ClockAligner.__init__) */
    i128 bin_us;
    Py_ssize_t nbins;
    i128 jump;
    double max_slope, drift_span, ready_span;
    Py_ssize_t jump_count, ready_samples;
    /* kept across jumps */
    double slope;
    long long resets, restarts, seen, last_restart_at;
    /* cleared at a jump (_clear) */
    int has_ref;
    i128 ref;
    Vec idx, bt, bd;
    double t_a, d_a;
    i128 max_t, min_t;
    long long count;
    Vec run_s, run_a; /* pending out-of-envelope packets (sender, arrival) */
    int run_sign;
} Clock;

static void clear_state(Clock *c)
{
    c->has_ref = 0;
    c->ref = 0;
    c->idx.n = c->bt.n = c->bd.n = 0;
    c->t_a = 0.0;
    c->d_a = 0.0;
    c->max_t = c->min_t = 0;
    c->count = 0;
    c->run_s.n = c->run_a.n = 0;
    c->run_sign = 0;
}

static int is_ready(const Clock *c)
{
    /* ref set, count >= ready_samples, max_t - min_t >= ready_span */
    return c->has_ref && c->count >= c->ready_samples && !isnan(c->ready_span) &&
           !lt_int_float(c->max_t - c->min_t, c->ready_span);
}

static int refit(Clock *c)
{
    PyObject *ts = vec_list(&c->bt), *ds = ts ? vec_list(&c->bd) : NULL;
    PyObject *r = NULL;
    if (ds != NULL) {
        PyObject *args[5] = {ts, ds, PyFloat_FromDouble(c->slope), PyFloat_FromDouble(c->max_slope),
                             PyFloat_FromDouble(c->drift_span)};
        if (args[2] && args[3] && args[4])
            r = PyObject_Vectorcall(refit_fn, args, 5, NULL); /* (t_a, d_a, slope) */
        Py_XDECREF(args[2]);
        Py_XDECREF(args[3]);
        Py_XDECREF(args[4]);
    }
    Py_XDECREF(ts);
    Py_XDECREF(ds);
    if (r == NULL)
        return -1;
    if (!PyTuple_Check(r) || PyTuple_GET_SIZE(r) != 3) {
        Py_DECREF(r);
        PyErr_SetString(PyExc_TypeError, "_refit must return (t_a, d_a, slope)");
        return -1;
    }
    double t_a = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 0));
    double d_a = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 1));
    double slope = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 2));
    Py_DECREF(r);
    if (PyErr_Occurred())
        return -1;
    c->t_a = t_a;
    c->d_a = d_a;
    c->slope = slope;
    return 0;
}

/* the envelope line at relative sender time t: d_a + slope * (t - t_a) */
static double line_at(const Clock *c, i128 t) { return c->d_a + c->slope * ((double)t - c->t_a); }

/* Put one in-envelope observation into its bin and refit when the envelope may move (ClockAligner._accept). */
static int accept(Clock *c, i128 s, i128 a)
{
    if (!c->has_ref) {
        c->has_ref = 1;
        c->ref = s;
    }
    i128 t = s - c->ref;
    i128 d = a - s;
    c->count += 1;
    if (c->count == 1) {
        c->min_t = c->max_t = t;
    } else if (t > c->max_t) {
        c->max_t = t;
    } else if (t < c->min_t) {
        c->min_t = t;
    }
    i128 b = floordiv(t, c->bin_us);
    Vec *idx = &c->idx, *bt = &c->bt, *bd = &c->bd;
    int do_refit = 0;
    if (idx->n == 0 || b > idx->v[idx->n - 1]) {
        if (vec_insert(idx, idx->n, b) < 0 || vec_insert(bt, bt->n, t) < 0 || vec_insert(bd, bd->n, d) < 0)
            return -1;
        Py_ssize_t drop = 0;
        while (idx->v[drop] <= b - c->nbins)
            drop += 1;
        if (drop) {
            vec_del_head(idx, drop);
            vec_del_head(bt, drop);
            vec_del_head(bd, drop);
            if (bt->v[0] > c->min_t)
                c->min_t = bt->v[0];
        }
        do_refit = 1;
    } else {
        Py_ssize_t lo = 0, hi = idx->n; /* bisect_left(idx, b) */
        while (lo < hi) {
            Py_ssize_t mid = (lo + hi) / 2;
            if (idx->v[mid] < b)
                lo = mid + 1;
            else
                hi = mid;
        }
        Py_ssize_t j = lo;
        if (j < idx->n && idx->v[j] == b) {
            if (d < bd->v[j]) {
                bt->v[j] = t;
                bd->v[j] = d;
                do_refit = lt_int_float(d, line_at(c, t));
            }
        } else if (j > 0 || idx->n < c->nbins) {
            /* an older bin not yet seen (reordering); older than the window: ignored */
            if (vec_insert(idx, j, b) < 0 || vec_insert(bt, j, t) < 0 || vec_insert(bd, j, d) < 0)
                return -1;
            do_refit = 1;
        }
    }
    return do_refit ? refit(c) : 0;
}

/* Sender clock jump: refill a cleared window with the run's packets, drift kept (ClockAligner._restart). */
static int restart_run(Clock *c, const i128 *ss, const i128 *as, Py_ssize_t n)
{
    if (is_ready(c))
        c->resets += 1;
    c->restarts += 1;
    c->last_restart_at = c->seen - (long long)n;
    /* clear_state only sets the run's length to 0 and accept() never writes the run, so its packets (or the
       caller's one) stay readable while the window is refilled from them: no copy needed */
    clear_state(c);
    int r = 0;
    for (Py_ssize_t i = 0; i < n && r == 0; i++)
        r = accept(c, ss[i], as[i]);
    return r;
}

static int update(Clock *c, i128 s, i128 a)
{
    c->seen += 1;
    if (!c->has_ref)
        return accept(c, s, a);
    i128 t = s - c->ref;
    double r = (double)(a - s) - line_at(c, t); /* residual over the envelope */
    int sign;
    if (gt_int_float(-c->jump, r)) {
        sign = -1; /* r < -jump */
    } else if (lt_int_float(c->jump, r)) {
        sign = 1; /* r > jump */
    } else {
        if (c->run_s.n) {
            c->run_s.n = c->run_a.n = 0;
            c->run_sign = 0;
        }
        return accept(c, s, a);
    }
    if (sign < 0 && !is_ready(c))
        return accept(c, s, a); /* before the estimate is ready a lower point just lowers the envelope */
    if (sign != c->run_sign) {
        c->run_s.n = c->run_a.n = 0;
        c->run_sign = sign;
    }
    if (vec_insert(&c->run_s, c->run_s.n, s) < 0 || vec_insert(&c->run_a, c->run_a.n, a) < 0)
        return -1;
    Py_ssize_t k = c->jump_count;
    if (c->run_s.n > 10 * k) {
        vec_del_head(&c->run_s, 1);
        vec_del_head(&c->run_a, 1);
    }
    if (c->run_s.n < k)
        return 0;
    if (sign > 0) {
        i128 s_span = c->run_s.v[c->run_s.n - 1] - c->run_s.v[0];
        i128 a_span = c->run_a.v[c->run_a.n - 1] - c->run_a.v[0];
        if (2 * a_span < s_span)
            return 0; /* bunched arrivals: a burst after a stall, not a clock jump */
    }
    return restart_run(c, c->run_s.v, c->run_a.v, c->run_s.n);
}

/* ------------------------------------------------------------------------ */
/* the Python type */

static int attr_double(PyObject *o, const char *name, double *out)
{
    PyObject *x = PyObject_GetAttrString(o, name);
    if (x == NULL)
        return -1;
    *out = PyFloat_AsDouble(x);
    Py_DECREF(x);
    return PyErr_Occurred() ? -1 : 0;
}

static int attr_i128(PyObject *o, const char *name, i128 *out)
{
    PyObject *x = PyObject_GetAttrString(o, name);
    if (x == NULL)
        return -1;
    int r = as_i128(x, out);
    Py_DECREF(x);
    return r;
}

static int Clock_init(Clock *c, PyObject *args, PyObject *kw)
{
    static char *names[] = {"config", NULL};
    PyObject *config = NULL;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "|O:ClockAligner", names, &config))
        return -1;
    if (config == NULL) {
        PyObject *mod = PyImport_ImportModule("fusiond.core.clock");
        PyObject *cls = mod ? PyObject_GetAttrString(mod, "ClockConfig") : NULL;
        Py_XDECREF(mod);
        config = cls ? PyObject_CallNoArgs(cls) : NULL;
        Py_XDECREF(cls);
        if (config == NULL)
            return -1;
    } else {
        Py_INCREF(config);
    }
    Py_XSETREF(c->config, config);
    double bin_s, window_s, max_ppm, drift_span_s, ready_span_s;
    i128 jump, jump_count, ready_samples;
    if (attr_double(config, "bin_s", &bin_s) < 0 || attr_double(config, "window_s", &window_s) < 0 ||
        attr_double(config, "max_drift_ppm", &max_ppm) < 0 || attr_double(config, "drift_span_s", &drift_span_s) < 0 ||
        attr_double(config, "ready_span_s", &ready_span_s) < 0 || attr_i128(config, "jump_us", &jump) < 0 ||
        attr_i128(config, "jump_count", &jump_count) < 0 || attr_i128(config, "ready_samples", &ready_samples) < 0)
        return -1;
    i128 bin_us;
    if (round_i128(bin_s * 1e6, &bin_us) < 0) /* max(1, int(round(bin_s * 1e6))) */
        return -1;
    c->bin_us = bin_us > 1 ? bin_us : 1;
    double nb = ceil(window_s / bin_s); /* max(2, int(math.ceil(window_s / bin_s))) */
    if (!(nb < 1e15)) {
        PyErr_SetString(PyExc_OverflowError, "ClockAligner (compiled): window_s / bin_s too large");
        return -1;
    }
    c->nbins = nb > 2 ? (Py_ssize_t)nb : 2;
    c->jump = jump;
    c->max_slope = max_ppm * 1e-6;
    c->drift_span = drift_span_s * 1e6;
    c->ready_span = ready_span_s * 1e6;
    if (jump_count > 1000000 || ready_samples > ((i128)1 << 62)) {
        PyErr_SetString(PyExc_OverflowError, "ClockAligner (compiled): jump_count or ready_samples too large");
        return -1;
    }
    c->jump_count = (Py_ssize_t)jump_count;
    c->ready_samples = (Py_ssize_t)ready_samples;
    c->slope = 0.0;
    c->resets = c->restarts = c->seen = c->last_restart_at = 0;
    clear_state(c);
    return 0;
}

static void Clock_dealloc(Clock *c)
{
    Py_XDECREF(c->config);
    PyMem_Free(c->idx.v);
    PyMem_Free(c->bt.v);
    PyMem_Free(c->bd.v);
    PyMem_Free(c->run_s.v);
    PyMem_Free(c->run_a.v);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

static int check_refit(void)
{
    if (refit_fn == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "fusiond.core._clock.set_refit(_refit) was not called");
        return -1;
    }
    return 0;
}

/* The (sender_us, arrival_us) arguments of update, realign and residual_us; -1 with an exception set. */
static int sender_arrival(PyObject *const *args, Py_ssize_t nargs, const char *name, i128 *s, i128 *a)
{
    if (nargs != 2) {
        PyErr_Format(PyExc_TypeError, "%s(sender_us, arrival_us)", name);
        return -1;
    }
    return as_i128(args[0], s) < 0 || as_i128(args[1], a) < 0 ? -1 : 0;
}

static PyObject *Clock_update(Clock *c, PyObject *const *args, Py_ssize_t nargs)
{
    i128 s, a;
    if (sender_arrival(args, nargs, "update", &s, &a) < 0 || check_refit() < 0)
        return NULL;
    if (update(c, s, a) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *Clock_realign(Clock *c, PyObject *const *args, Py_ssize_t nargs)
{
    i128 s, a;
    if (sender_arrival(args, nargs, "realign", &s, &a) < 0 || check_refit() < 0)
        return NULL;
    c->seen += 1;
    if (restart_run(c, &s, &a, 1) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *Clock_to_local(Clock *c, PyObject *arg)
{
    if (!c->has_ref) {
        PyErr_SetString(PyExc_RuntimeError, "ClockAligner.to_local called before any update(): no clock estimate yet");
        return NULL;
    }
    i128 s, r;
    if (as_i128(arg, &s) < 0)
        return NULL;
    /* local = sender + round(line(sender - ref)) */
    if (round_i128(line_at(c, s - c->ref), &r) < 0)
        return NULL;
    return from_i128(s + r);
}

static PyObject *Clock_residual_us(Clock *c, PyObject *const *args, Py_ssize_t nargs)
{
    i128 s, a, r;
    if (nargs == 2 && !c->has_ref)
        Py_RETURN_NONE;
    if (sender_arrival(args, nargs, "residual_us", &s, &a) < 0)
        return NULL;
    /* round((arrival - sender) - line(sender - ref)) */
    if (round_i128((double)(a - s) - line_at(c, s - c->ref), &r) < 0)
        return NULL;
    return from_i128(r);
}

static PyObject *Clock_ready(Clock *c, void *closure)
{
    (void)closure;
    return PyBool_FromLong(is_ready(c));
}

static PyObject *Clock_offset_us(Clock *c, void *closure)
{
    (void)closure;
    if (!c->has_ref)
        return PyLong_FromLong(0);
    i128 r;
    if (round_i128(line_at(c, c->max_t), &r) < 0) /* the line at the newest sender instant */
        return NULL;
    return from_i128(r);
}

static PyObject *Clock_drift_ppm(Clock *c, void *closure)
{
    (void)closure;
    return PyFloat_FromDouble(-c->slope / (1.0 + c->slope) * 1e6); /* -slope / (1 + slope) */
}

static PyObject *Clock_resets(Clock *c, void *closure)
{
    (void)closure;
    return PyLong_FromLongLong(c->resets);
}

static PyObject *Clock_ref(Clock *c, void *closure)
{
    (void)closure;
    if (!c->has_ref)
        Py_RETURN_NONE;
    return from_i128(c->ref);
}

/* the bins, for tests: (idx, bt, bd) as lists */
static PyObject *Clock_bins(Clock *c, void *closure)
{
    (void)closure;
    PyObject *a = vec_list(&c->idx), *b = vec_list(&c->bt), *d = vec_list(&c->bd);
    PyObject *r = (a && b && d) ? PyTuple_Pack(3, a, b, d) : NULL;
    Py_XDECREF(a);
    Py_XDECREF(b);
    Py_XDECREF(d);
    return r;
}

static PyObject *Clock_run(Clock *c, void *closure)
{
    (void)closure;
    PyObject *l = PyList_New(c->run_s.n);
    for (Py_ssize_t i = 0; l != NULL && i < c->run_s.n; i++) {
        PyObject *s = from_i128(c->run_s.v[i]), *a = from_i128(c->run_a.v[i]);
        PyObject *p = (s && a) ? PyTuple_Pack(2, s, a) : NULL;
        Py_XDECREF(s);
        Py_XDECREF(a);
        if (p == NULL) {
            Py_DECREF(l);
            return NULL;
        }
        PyList_SET_ITEM(l, i, p);
    }
    return l;
}

static PyObject *Clock_counts(Clock *c, void *closure)
{
    (void)closure;
    PyObject *mn = from_i128(c->min_t), *mx = from_i128(c->max_t);
    PyObject *r = (mn && mx) ? Py_BuildValue("(LOOi)", c->count, mn, mx, c->run_sign) : NULL;
    Py_XDECREF(mn);
    Py_XDECREF(mx);
    return r;
}

static PyMethodDef Clock_methods[] = {
    {"update", (PyCFunction)(void (*)(void))Clock_update, METH_FASTCALL,
     "update(sender_us, arrival_us): add one observation (its tx, else its ts; its arrival on the daemon clock)."},
    {"realign", (PyCFunction)(void (*)(void))Clock_realign, METH_FASTCALL,
     "realign(sender_us, arrival_us): the sender restarted: start over from this packet (drift kept)."},
    {"to_local", (PyCFunction)Clock_to_local, METH_O, "to_local(sender_us) -> the daemon-clock instant, us."},
    {"residual_us", (PyCFunction)(void (*)(void))Clock_residual_us, METH_FASTCALL,
     "residual_us(sender_us, arrival_us) -> arrival - sender minus the envelope, us (None before data)."},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Clock_getset[] = {
    {"ready", (getter)Clock_ready, NULL, "True once ready_samples packets spanning ready_span_s were accepted.", NULL},
    {"offset_us", (getter)Clock_offset_us, NULL, "daemon - sender offset at the newest sender instant, us.", NULL},
    {"drift_ppm", (getter)Clock_drift_ppm, NULL, "rate error of the sender clock, ppm (positive: it runs fast).", NULL},
    {"resets", (getter)Clock_resets, NULL, "sender clock jumps detected while ready.", NULL},
    {"_ref", (getter)Clock_ref, NULL, "the sender instant internal times are relative to (None before data).", NULL},
    {"_bins", (getter)Clock_bins, NULL, "(bin indices, their sender times, their minima): tests.", NULL},
    {"_run", (getter)Clock_run, NULL, "pending out-of-envelope packets [(sender, arrival)]: tests.", NULL},
    {"_counts", (getter)Clock_counts, NULL, "(count, min_t, max_t, run_sign): tests.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMemberDef Clock_members[] = {
    {"config", T_OBJECT_EX, offsetof(Clock, config), READONLY, "the ClockConfig"},
    {"_slope", T_DOUBLE, offsetof(Clock, slope), READONLY, "the envelope's slope"},
    {"_t_a", T_DOUBLE, offsetof(Clock, t_a), READONLY, "the envelope's mean time, us"},
    {"_d_a", T_DOUBLE, offsetof(Clock, d_a), READONLY, "the envelope at t_a, us"},
    {"_seen", T_LONGLONG, offsetof(Clock, seen), READONLY, "updates so far"},
    {"_restarts", T_LONGLONG, offsetof(Clock, restarts), READONLY, "every clear, including ones before ready"},
    {"_last_restart_at", T_LONGLONG, offsetof(Clock, last_restart_at), READONLY,
     "update index of the first packet of the last restart run"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject ClockType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "fusiond.core._clock.ClockAligner",
    .tp_basicsize = sizeof(Clock),
    .tp_dealloc = (destructor)Clock_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The online lower-envelope clock aligner, compiled (fusiond.core.clock.ClockAligner's twin).",
    .tp_methods = Clock_methods,
    .tp_members = Clock_members,
    .tp_getset = Clock_getset,
    .tp_init = (initproc)Clock_init,
    .tp_new = PyType_GenericNew,
};

static PyObject *set_refit(PyObject *self, PyObject *fn)
{
    (void)self;
    if (!PyCallable_Check(fn)) {
        PyErr_SetString(PyExc_TypeError, "set_refit(fn): a callable");
        return NULL;
    }
    Py_XSETREF(refit_fn, Py_NewRef(fn));
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"set_refit", set_refit, METH_O, "set_refit(_refit): the envelope fit the aligner calls (fusiond.core.clock)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_clock", "The online clock aligner, compiled.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__clock(void)
{
    if (PyType_Ready(&ClockType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "ClockAligner", (PyObject *)&ClockType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
