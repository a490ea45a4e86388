/*
 * fusiond.core._dmplag: the comparison step of the DMP lag estimate (fusiond/core/dmplag.py), compiled.
 *
 * DmpLagEstimator.dmp compares, for every candidate lag L, the DMP's body rotation r over an interval
 * [t0, t1] with the gyro's integral over the same interval moved back by L:
 *
 *     d(L) = G(t1 - L) - G(t0 - L)                   (linear interpolation of the integral's ring)
 *     S(L) <- forget * S(L) + |r - d(L)|^2
 *
 * and takes the minimiser of S, refined by the parabola through it and its neighbours.  The Python
 * (numpy) version is the reference; this one gives the same bits: np.interp's arithmetic case by case
 * (its end values, its exact-knot case, its slope formula and its NaN fallback), the squared residuals
 * summed over the three axes in numpy's order ((x + y) + z), np.argmin's first minimum (or first NaN),
 * and no fused multiply-add (setup.py builds this file with -ffp-contract=off).  Numpy's array creation,
 * interp, reductions and argmin touch much code for 36 values: paced at 200 Hz (cold caches) this step
 * cost ~250 us a time, against a few us here.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define MAX_CANDS 1024

/* item i of a list of floats (a Python int is taken too); -1.0 with an exception on failure */
static inline double item(PyObject *list, Py_ssize_t i)
{
    PyObject *x = PyList_GET_ITEM(list, i);
    return PyFloat_CheckExact(x) ? PyFloat_AS_DOUBLE(x) : PyFloat_AsDouble(x);
}

/* np.interp(x, xp, fp) for one x, xp increasing (n >= 1 knots), with numpy's default end values */
static double interp1(double x, const double *xp, const double *fp, const double *slopes, Py_ssize_t n)
{
    if (n == 1)
        return fp[0]; /* numpy's one-knot case: the end values are that knot's, for a NaN too */
    if (isnan(x))
        return x;
    if (x > xp[n - 1])
        return fp[n - 1];
    if (x < xp[0])
        return fp[0];
    /* the last knot at or before x: xp[j] <= x < xp[j + 1] (j = n - 1 when x is the last knot) */
    Py_ssize_t lo = 0, hi = n; /* xp[lo] <= x, and x < xp[hi] for hi < n */
    while (hi - lo > 1) {
        const Py_ssize_t mid = lo + (hi - lo) / 2;
        if (x < xp[mid])
            hi = mid;
        else
            lo = mid;
    }
    const Py_ssize_t j = lo;
    if (j == n - 1 || xp[j] == x)
        return fp[j];
    const double slope = slopes[j];
    double y = slope * (x - xp[j]) + fp[j];
    if (isnan(y)) { /* numpy: if we get nan in one direction, try the other */
        y = slope * (x - xp[j + 1]) + fp[j + 1];
        if (isnan(y) && fp[j] == fp[j + 1])
            y = fp[j];
    }
    return y;
}

/* the first index in [lo, hi) of the list whose item is > x (right) or >= x (left), as bisect does */
static Py_ssize_t bisect(PyObject *list, double x, Py_ssize_t lo, Py_ssize_t hi, int right)
{
    while (lo < hi) {
        const Py_ssize_t mid = lo + (hi - lo) / 2;
        const double v = item(list, mid);
        if (right ? x < v : !(v < x))
            hi = mid;
        else
            lo = mid + 1;
    }
    return lo;
}

/* a C-contiguous float64 buffer (writable if asked) of exactly n values (any number for n < 0), or NULL with an
 * exception */
static double *doubles(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *what)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return NULL;
    if (view->itemsize != 8 || view->format == NULL || view->format[0] != 'd' || view->format[1] != '\0'
        || (n >= 0 && view->len != n * 8)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s: a float64 buffer of %zd values", what, n);
        return NULL;
    }
    return (double *)view->buf;
}

/*
 * compare(t, G0, G1, G2, p, k, t0, t1, r0, r1, r2, cands, S, forget) -> lag (float) or None
 *
 * One comparison of DmpLagEstimator.dmp: t, G0, G1, G2 the ring (lists of 2 k floats, the newest k
 * at p .. p + k - 1), [t0, t1] the interval (us), r the DMP's rotation over it (rad), cands the
 * candidate lags (us, increasing, evenly spaced) and S their sums (float64 buffers of one length, S
 * writable and updated in place).  None, S untouched, when the ring does not cover the interval for every
 * candidate; else the minimiser of the new S with its parabolic refinement (us).
 */
static PyObject *compare(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 14) {
        PyErr_SetString(PyExc_TypeError, "compare(t, G0, G1, G2, p, k, t0, t1, r0, r1, r2, cands, S, forget)");
        return NULL;
    }
    PyObject *t = args[0], *G[3] = {args[1], args[2], args[3]};
    for (int i = 0; i < 4; i++)
        if (!PyList_CheckExact(args[i])) {
            PyErr_SetString(PyExc_TypeError, "t, G0, G1, G2: lists of floats");
            return NULL;
        }
    const Py_ssize_t p = PyLong_AsSsize_t(args[4]), k = PyLong_AsSsize_t(args[5]);
    const double t0 = PyFloat_AsDouble(args[6]), t1 = PyFloat_AsDouble(args[7]);
    const double r[3] = {PyFloat_AsDouble(args[8]), PyFloat_AsDouble(args[9]), PyFloat_AsDouble(args[10])};
    const double forget = PyFloat_AsDouble(args[13]);
    if (PyErr_Occurred())
        return NULL;
    if (p < 0 || k < 1 || PyList_GET_SIZE(t) < p + k) {
        PyErr_SetString(PyExc_IndexError, "compare: p .. p + k - 1 outside the ring");
        return NULL;
    }
    for (int c = 0; c < 3; c++)
        if (PyList_GET_SIZE(G[c]) < p + k) {
            PyErr_SetString(PyExc_IndexError, "compare: the gyro integral's ring is shorter than t's");
            return NULL;
        }
    Py_buffer vc, vs;
    const double *cands = doubles(args[11], &vc, -1, 0, "cands");
    if (cands == NULL)
        return NULL;
    const Py_ssize_t n = vc.len / 8;
    if (n < 1 || n > MAX_CANDS) {
        PyBuffer_Release(&vc);
        PyErr_SetString(PyExc_ValueError, "compare: 1 to 1024 candidates");
        return NULL;
    }
    double *S = doubles(args[12], &vs, n, 1, "S");
    if (S == NULL) {
        PyBuffer_Release(&vc);
        return NULL;
    }
    PyObject *result = NULL;
    /* a = t0 - L, b = t1 - L: the smallest a and the largest b must lie in the ring */
    const double a_min = t0 - cands[n - 1], b_max = t1 - cands[0];
    double lo_t = item(t, p), hi_t = item(t, p + k - 1);
    if (PyErr_Occurred())
        goto done;
    if (a_min < lo_t || b_max > hi_t) {
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    /* only the samples around the queried instants: the same two neighbours for every query */
    const Py_ssize_t i0 = bisect(t, a_min, p, p + k, 1) - 1, i1 = bisect(t, b_max, p, p + k, 0) + 1;
    const Py_ssize_t m = i1 - i0;
    if (i0 < 0 || m < 1) {
        PyErr_SetString(PyExc_RuntimeError, "compare: the ring's times are not increasing");
        goto done;
    }
    double *buf = PyMem_Malloc((size_t)(3 * m) * sizeof(double));
    if (buf == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    double *xp = buf, *fp = buf + m, *slopes = buf + 2 * m; /* m - 1 slopes, per axis */
    for (Py_ssize_t i = 0; i < m; i++)
        xp[i] = item(t, i0 + i);
    double sum[MAX_CANDS];
    for (int c = 0; c < 3; c++) {
        for (Py_ssize_t i = 0; i < m; i++)
            fp[i] = item(G[c], i0 + i);
        if (PyErr_Occurred()) {
            PyMem_Free(buf);
            goto done;
        }
        for (Py_ssize_t i = 0; i + 1 < m; i++)
            slopes[i] = (fp[i + 1] - fp[i]) / (xp[i + 1] - xp[i]);
        for (Py_ssize_t i = 0; i < n; i++) {
            /* d = interp(b) - interp(a), then (r - d)^2 summed over the axes in order */
            const double d = interp1(t1 - cands[i], xp, fp, slopes, m) - interp1(t0 - cands[i], xp, fp, slopes, m);
            const double e = r[c] - d;
            sum[i] = c == 0 ? e * e : sum[i] + e * e;
        }
    }
    PyMem_Free(buf);
    Py_ssize_t j = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        S[i] = forget * S[i] + sum[i]; /* S <- forget S + |r - d|^2 */
        if (isnan(S[j]))
            continue; /* np.argmin: the first NaN, if any */
        if (isnan(S[i]) || S[i] < S[j])
            j = i;
    }
    double lag = cands[j];
    if (j > 0 && j < n - 1) {
        const double s0 = S[j - 1], s1 = S[j], s2 = S[j + 1];
        const double den = s0 - 2.0 * s1 + s2;
        if (den > 0)
            lag += 0.5 * (s0 - s2) / den * (cands[1] - cands[0]); /* the parabola's vertex */
    }
    result = PyFloat_FromDouble(lag);
done:
    PyBuffer_Release(&vc);
    PyBuffer_Release(&vs);
    return result;
}

static PyMethodDef methods[] = {
    {"compare", (PyCFunction)(void (*)(void))compare, METH_FASTCALL,
     "compare(t, G0, G1, G2, p, k, t0, t1, r0, r1, r2, cands, S, forget): one comparison of the DMP lag "
     "estimate (S in place); the refined minimiser, us, or None when the ring does not cover the interval."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dmplag",
                                    "The DMP lag estimate's comparison step (fusiond/core/dmplag.py), compiled.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__dmplag(void) { return PyModule_Create(&module); }
