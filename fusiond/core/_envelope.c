/*
 * fusiond.core._envelope: the clock aligner's envelope fit, compiled.
 *
 * `envelope_line` of fusiond/core/clock.py (the math is in that module's
 * docstring): the lower convex hull of the per-bin minima (Andrew's monotone
 * chain) and the hull edge spanning the points' mean time.  The online aligner
 * refits it whenever a bin opens, ten times a second per sender clock, three
 * clocks per stylus; in Python that refit over 40 points was ~100 us, the
 * largest item of the clock's cost (profiled paced, docs/LEARNING.md, "Cost").
 *
 * The arithmetic is Python's, step for step, so the result is the same to the
 * bit: the points are integers (us), the hull's cross products exact (128-bit
 * integers here, arbitrary precision there), the mean the correctly rounded sum
 * divided by n (math.fsum), and the slope and offsets the same IEEE double
 * operations in the same order (built with -ffp-contract=off: no fused
 * multiply-add).  Inputs it cannot take exactly (not lists of integers, values
 * beyond 2^53) give None, and the caller runs the Python.
 *
 * Pure: no clock, no I/O, no state.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <limits.h>

#define EXACT_LIMIT 9007199254740992LL /* 2^53: integers a double holds exactly */
#define STACK_POINTS 128

typedef __int128 i128;

/* The integers of a list into `out`; 0 if any item is not an int within +/- 2^53 (no exception left set). */
static int get_ints(PyObject *list, long long *out, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *o = PyList_GET_ITEM(list, i);
        if (!PyLong_CheckExact(o))
            return 0;
        int overflow = 0;
        long long v = PyLong_AsLongLongAndOverflow(o, &overflow);
        if (overflow || v > EXACT_LIMIT || v < -EXACT_LIMIT) {
            PyErr_Clear();
            return 0;
        }
        out[i] = v;
    }
    return 1;
}

static int exact(long long v) { return v <= EXACT_LIMIT && v >= -EXACT_LIMIT; }

/*
 * envelope_line(ts, ds, prior_slope, max_slope, min_span) -> (t_a, d_a, slope) or None
 *
 *     t_a = sum(t_i) / n
 *     if the points span >= min_span: slope = the lower hull's edge over t_a (clipped to +/- max_slope)
 *     else slope = prior_slope
 *     d_a = min_i (d_i - slope (t_i - t_a))   (unless the hull edge gave the line)
 */
static PyObject *envelope_line(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "envelope_line(ts, ds, prior_slope, max_slope, min_span)");
        return NULL;
    }
    PyObject *tl = args[0], *dl = args[1];
    if (!PyList_CheckExact(tl) || !PyList_CheckExact(dl) || PyList_GET_SIZE(tl) != PyList_GET_SIZE(dl)
        || PyList_GET_SIZE(tl) == 0)
        Py_RETURN_NONE;
    double prior = PyFloat_AsDouble(args[2]), max_slope = PyFloat_AsDouble(args[3]);
    double min_span = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred())
        return NULL;
    Py_ssize_t n = PyList_GET_SIZE(tl);
    long long tbuf[STACK_POINTS], dbuf[STACK_POINTS];
    Py_ssize_t hbuf[STACK_POINTS];
    long long *t = tbuf, *d = dbuf;
    Py_ssize_t *h = hbuf;
    PyObject *result = NULL;
    if (n > STACK_POINTS) {
        t = PyMem_Malloc(n * sizeof(long long));
        d = PyMem_Malloc(n * sizeof(long long));
        h = PyMem_Malloc(n * sizeof(Py_ssize_t));
        if (t == NULL || d == NULL || h == NULL) {
            PyErr_NoMemory();
            goto done;
        }
    }
    if (!get_ints(tl, t, n) || !get_ints(dl, d, n)) {
        result = Py_NewRef(Py_None);
        goto done;
    }
    i128 sum = 0;
    for (Py_ssize_t i = 0; i < n; i++)
        sum += t[i];
    long long span = t[n - 1] - t[0];
    if (sum > (i128)LLONG_MAX || sum < (i128)LLONG_MIN || !exact(span)) { /* beyond what converts as Python does */
        result = Py_NewRef(Py_None);
        goto done;
    }
    double t_a = (double)(long long)sum / (double)n; /* math.fsum(ts) / n: the correctly rounded sum, then / n */
    double slope = prior;
    if (n >= 2 && (double)span >= min_span) {
        /* lower hull, monotone chain: pop while cross((o, a), (o, p)) <= 0 */
        Py_ssize_t m = 0;
        for (Py_ssize_t k = 0; k < n; k++) {
            while (m >= 2) {
                Py_ssize_t o = h[m - 2], a = h[m - 1];
                i128 cross = (i128)(t[a] - t[o]) * (i128)(d[k] - d[o]) - (i128)(d[a] - d[o]) * (i128)(t[k] - t[o]);
                if (cross <= 0)
                    m--;
                else
                    break;
            }
            h[m++] = k;
        }
        if (m >= 2) {
            Py_ssize_t i = 0;
            while (i < m - 2 && (double)t[h[i + 1]] < t_a)
                i++;
            long long t1 = t[h[i]], d1 = d[h[i]], t2 = t[h[i + 1]], d2 = d[h[i + 1]];
            if (t2 > t1) {
                long long dd = d2 - d1, dt = t2 - t1;
                if (!exact(dd) || !exact(dt)) {
                    result = Py_NewRef(Py_None);
                    goto done;
                }
                double s = (double)dd / (double)dt; /* slope of the hull edge spanning t_bar */
                if (-max_slope <= s && s <= max_slope) {
                    result = Py_BuildValue("(ddd)", t_a, (double)d1 + s * (t_a - (double)t1), s);
                    goto done;
                }
                slope = s > 0 ? max_slope : -max_slope;
            }
        }
    }
    double d_a = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) { /* the line through the lowest point */
        double v = (double)d[i] - slope * ((double)t[i] - t_a);
        if (i == 0 || v < d_a)
            d_a = v;
    }
    result = Py_BuildValue("(ddd)", t_a, d_a, slope);
done:
    if (t != tbuf) {
        PyMem_Free(t);
        PyMem_Free(d);
        PyMem_Free(h);
    }
    return result;
}

static PyMethodDef methods[] = {
    {"envelope_line", (PyCFunction)(void (*)(void))envelope_line, METH_FASTCALL,
     "envelope_line(ts, ds, prior_slope, max_slope, min_span) -> (t_a, d_a, slope), or None for inputs it cannot "
     "take exactly (fusiond.core.clock.envelope_line)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_envelope", "The clock aligner's envelope fit, compiled.",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__envelope(void) { return PyModule_Create(&module); }
