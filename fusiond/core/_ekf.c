/*
 * fusiond.core._ekf: the estimator's two hot loops, compiled.
 *
 * The covariance step and the Kalman update of fusiond/core/estimator.py (the
 * math is in that module's docstring; this file computes exactly what the
 * pure-Python methods `_propagate_cov_py` and `_update_py` compute, which stay
 * the reference and the fallback when this module is not built).  Profiled
 * paced at arrival times on the 2-core Xeon, these two were half the core's
 * time (docs/LEARNING.md, "Cost"): a few hundred small numpy calls a second,
 * each paying its dispatch, plus the Python that builds their operands.
 *
 * Pure: no clock, no I/O, no state; every function takes its arrays and
 * numbers as arguments and writes only the covariance it is given.
 *
 * Layout (estimator.py): error state N = 38, rows 0-8 (attitude, position,
 * velocity) the only non-zero rows of the Jacobian A; mean m (39 floats) with
 * E_g at m[21:30] and E_a at m[30:39]; R row-major 3x3.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#include <structmember.h>

#define N 38
#define NDYN 9
#define M_EG 21
#define M_EA 30
#define NM 39

/* A writable, C-contiguous float64 buffer of at least `n` doubles; NULL (and an exception) otherwise. */
static double *get_doubles(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *what)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return NULL;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0
        || view->len < n * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous float64 array of %zd values", what, n);
        return NULL;
    }
    return (double *)view->buf;
}

/* `n` floats from a sequence (tuple or list of Python floats), into `out`; -1 on error. */
static int get_floats(PyObject *seq, double *out, Py_ssize_t n, const char *what)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) < n) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "%s: at least %zd values", what, n);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < n; i++) {
        double v = PyFloat_Check(items[i]) ? PyFloat_AS_DOUBLE(items[i]) : PyFloat_AsDouble(items[i]);
        if (v == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
        out[i] = v;
    }
    Py_DECREF(fast);
    return 0;
}

/*
 * The covariance step on raw arrays (propagate_cov below is its Python face; run_span calls it too):
 *
 *     B = A T (the 9 dynamic rows, 72 non-zeros)
 *     P <- P + B P + (B P)^T + B P B^T + Qd,   Qd = q1 T + q2 T^2 / 2 + q3 T^3 / 3
 *
 * q1, q2, q3: 44 values each, at the diagonal (38) then position-velocity and
 * velocity-position (3 + 3), as estimator._Q_IDX orders them; c = f_C, f = f_b.
 */
static void cov_step(double *P, const double *m, const double *R, const double *w, const double *u, const double *c,
                     const double *f, double T, const double *q1, const double *q2, const double *q3)
{
    const double *e = m + M_EG, *a = m + M_EA;
    const double k = 1000.0 * T;
    double B[NDYN][N];
    memset(B, 0, sizeof B);
    /* dtheta' = -[w]x dtheta - (I + E_g) db_g + U(u) dE_g */
    B[0][1] = w[2] * T;
    B[0][2] = -w[1] * T;
    B[1][0] = -w[2] * T;
    B[1][2] = w[0] * T;
    B[2][0] = w[1] * T;
    B[2][1] = -w[0] * T;
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            B[i][14 + j] = -T * ((i == j ? 1.0 : 0.0) + e[3 * i + j]);
            B[i][20 + 3 * i + j] = u[j] * T;
        }
        B[3 + i][6 + i] = T; /* dp' = dv */
    }
    /* dv' = 1000 (-R [f_C]x dtheta - R (I + E_a) db_a + R U(f_b) dE_a) */
    for (int i = 0; i < 3; i++) {
        const double r0 = R[3 * i], r1 = R[3 * i + 1], r2 = R[3 * i + 2];
        B[6 + i][0] = -k * (r1 * c[2] - r2 * c[1]);
        B[6 + i][1] = -k * (r2 * c[0] - r0 * c[2]);
        B[6 + i][2] = -k * (r0 * c[1] - r1 * c[0]);
        B[6 + i][17] = -k * (r0 * (1.0 + a[0]) + r1 * a[3] + r2 * a[6]);
        B[6 + i][18] = -k * (r0 * a[1] + r1 * (1.0 + a[4]) + r2 * a[7]);
        B[6 + i][19] = -k * (r0 * a[2] + r1 * a[5] + r2 * (1.0 + a[8]));
        for (int j = 0; j < 3; j++)
            for (int l = 0; l < 3; l++)
                B[6 + i][29 + 3 * j + l] = k * R[3 * i + j] * f[l];
    }
    /* the non-zero columns of each row of B (at most 12 of 38: 72 in all) */
    int nz_col[NDYN][N], nz_n[NDYN];
    for (int i = 0; i < NDYN; i++) {
        nz_n[i] = 0;
        for (int col = 0; col < N; col++)
            if (B[i][col] != 0.0)
                nz_col[i][nz_n[i]++] = col;
    }
    /* X = B P (9 x N), over those columns */
    double X[NDYN][N];
    for (int i = 0; i < NDYN; i++) {
        double *x = X[i];
        memset(x, 0, sizeof X[i]);
        for (int t = 0; t < nz_n[i]; t++) {
            const int col = nz_col[i][t];
            const double b = B[i][col];
            const double *p = P + col * N;
            for (int j = 0; j < N; j++)
                x[j] += b * p[j];
        }
    }
    /* X B^T (9 x 9), over the non-zero columns of B's row j */
    double XB[NDYN][NDYN];
    for (int i = 0; i < NDYN; i++)
        for (int j = 0; j < NDYN; j++) {
            double s = 0.0;
            for (int t = 0; t < nz_n[j]; t++)
                s += X[i][nz_col[j][t]] * B[j][nz_col[j][t]];
            XB[i][j] = s;
        }
    /* P[:9, :] += X;  P[:, :9] += X^T;  P[:9, :9] += X B^T */
    for (int i = 0; i < NDYN; i++)
        for (int j = 0; j < N; j++)
            P[i * N + j] += X[i][j];
    for (int i = 0; i < N; i++)
        for (int j = 0; j < NDYN; j++)
            P[i * N + j] += X[j][i];
    for (int i = 0; i < NDYN; i++)
        for (int j = 0; j < NDYN; j++)
            P[i * N + j] += XB[i][j];
    /* Qd */
    const double t2 = T * T / 2.0, t3 = T * T * T / 3.0;
    for (int i = 0; i < N; i++)
        P[i * (N + 1)] += q1[i] * T + q2[i] * t2 + q3[i] * t3;
    for (int i = 0; i < 3; i++) {
        P[(3 + i) * N + 6 + i] += q1[N + i] * T + q2[N + i] * t2 + q3[N + i] * t3;
        P[(6 + i) * N + 3 + i] += q1[N + 3 + i] * T + q2[N + 3 + i] * t2 + q3[N + 3 + i] * t3;
    }
}

/* The covariance step's buffers: P (N x N, writable) and q1, q2, q3 (N + 6 each), into v[0..3] and the
 * pointers; -1 (nothing held, an exception set) on failure.  Release with release_cov_buffers. */
static int get_cov_buffers(PyObject *P, PyObject *q1, PyObject *q2, PyObject *q3, Py_buffer *v, double **Pp,
                           const double **q)
{
    static const char *const names[3] = {"q1", "q2", "q3"};
    PyObject *const qs[3] = {q1, q2, q3};
    *Pp = get_doubles(P, &v[0], N * N, 1, "P");
    if (*Pp == NULL)
        return -1;
    for (int i = 0; i < 3; i++) {
        q[i] = get_doubles(qs[i], &v[1 + i], N + 6, 0, names[i]);
        if (q[i] == NULL) {
            for (int j = 0; j <= i; j++)
                PyBuffer_Release(&v[j]);
            return -1;
        }
    }
    return 0;
}

static void release_cov_buffers(Py_buffer *v)
{
    for (int i = 0; i < 4; i++)
        PyBuffer_Release(&v[i]);
}

/*
 * propagate_cov(P, m, R, w, u, fc, fb, T, q1, q2, q3) -> None
 *
 *     B = A T (the 9 dynamic rows, 72 non-zeros)
 *     P <- P + B P + (B P)^T + B P B^T + Qd,   Qd = q1 T + q2 T^2 / 2 + q3 T^3 / 3
 *
 * q1, q2, q3: 44 values each, at the diagonal (38) then position-velocity and
 * velocity-position (3 + 3), as estimator._Q_IDX orders them.
 */
static PyObject *propagate_cov(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "propagate_cov(P, m, R, w, u, fc, fb, T, q1, q2, q3)");
        return NULL;
    }
    double m[NM], R[9], w[3], u[3], c[3], f[3];
    if (get_floats(args[1], m, NM, "m") < 0 || get_floats(args[2], R, 9, "R") < 0
        || get_floats(args[3], w, 3, "w") < 0 || get_floats(args[4], u, 3, "u") < 0
        || get_floats(args[5], c, 3, "fc") < 0 || get_floats(args[6], f, 3, "fb") < 0)
        return NULL;
    double T = PyFloat_AsDouble(args[7]);
    if (T == -1.0 && PyErr_Occurred())
        return NULL;
    if (T <= 0.0)
        Py_RETURN_NONE;
    Py_buffer v[4];
    double *P;
    const double *q[3];
    if (get_cov_buffers(args[0], args[8], args[9], args[10], v, &P, q) < 0)
        return NULL;
    cov_step(P, m, R, w, u, c, f, T, q[0], q[1], q[2]);
    release_cov_buffers(v);
    Py_RETURN_NONE;
}

/*
 * The Kalman update on P (N x N, in place) with H (3 x k, over the first k error states):
 *
 *     PHt = P[:, :k] H^T,  S = H PHt[:k] + Rm,  d2 = y^T S^-1 y
 *     K = PHt S^-1,  P <- P - K PHt^T,  P <- (P + P^T) / 2,  dx = K y
 *
 * Returns 0 (applied: *d2 and dx set), 1 (gate > 0 and d2 > gate: P unchanged), -1 (S singular).
 */
static int kalman(double *P, const double *H, int k, const double *y, const double *Rm, double gate, double *d2_out,
                  double *dx)
{
    double PHt[N][3];
    for (int i = 0; i < N; i++) {
        const double *p = P + i * N;
        for (int r = 0; r < 3; r++) {
            const double *h = H + r * k;
            double s = 0.0;
            for (int j = 0; j < k; j++)
                s += p[j] * h[j];
            PHt[i][r] = s;
        }
    }
    double S[9];
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++) {
            double s = 0.0;
            for (int j = 0; j < k; j++)
                s += H[r * k + j] * PHt[j][c];
            S[3 * r + c] = s + Rm[3 * r + c];
        }
    /* S^-1 by cofactors */
    const double a = S[0], b = S[1], c = S[2], d = S[3], e = S[4], f = S[5], g = S[6], h = S[7], i9 = S[8];
    const double A = e * i9 - f * h, Bc = f * g - d * i9, C = d * h - e * g;
    const double det = a * A + b * Bc + c * C;
    if (det == 0.0)
        return -1;
    const double q = 1.0 / det;
    const double Si[9] = {A * q, (c * h - b * i9) * q, (b * f - c * e) * q,
                          Bc * q, (a * i9 - c * g) * q, (c * d - a * f) * q,
                          C * q, (b * g - a * h) * q, (a * e - b * d) * q};
    double Sy[3];
    for (int r = 0; r < 3; r++)
        Sy[r] = Si[3 * r] * y[0] + Si[3 * r + 1] * y[1] + Si[3 * r + 2] * y[2];
    const double d2 = y[0] * Sy[0] + y[1] * Sy[1] + y[2] * Sy[2]; /* Mahalanobis distance of the innovation */
    if (gate > 0.0 && d2 > gate)
        return 1;
    double K[N][3];
    for (int i = 0; i < N; i++)
        for (int r = 0; r < 3; r++)
            K[i][r] = PHt[i][0] * Si[r] + PHt[i][1] * Si[3 + r] + PHt[i][2] * Si[6 + r];
    for (int i = 0; i < N; i++) {
        double *p = P + i * N;
        for (int j = 0; j < N; j++)
            p[j] -= K[i][0] * PHt[j][0] + K[i][1] * PHt[j][1] + K[i][2] * PHt[j][2];
    }
    for (int i = 0; i < N; i++)
        for (int j = i + 1; j < N; j++) {
            const double s = 0.5 * (P[i * N + j] + P[j * N + i]);
            P[i * N + j] = s;
            P[j * N + i] = s;
        }
    for (int i = 0; i < N; i++)
        dx[i] = K[i][0] * y[0] + K[i][1] * y[1] + K[i][2] * y[2];
    *d2_out = d2;
    return 0;
}

/* (d2, dx as a list), None (gated out), or NULL with an exception, from kalman()'s result */
static PyObject *kalman_result(int rc, double d2, const double *dx)
{
    if (rc < 0) {
        PyErr_SetString(PyExc_ZeroDivisionError, "update: singular innovation covariance");
        return NULL;
    }
    if (rc > 0)
        Py_RETURN_NONE;
    PyObject *lst = PyList_New(N);
    if (lst == NULL)
        return NULL;
    for (int i = 0; i < N; i++) {
        PyObject *v = PyFloat_FromDouble(dx[i]);
        if (v == NULL) {
            Py_DECREF(lst);
            return NULL;
        }
        PyList_SET_ITEM(lst, i, v);
    }
    return Py_BuildValue("(dN)", d2, lst);
}

/*
 * update(P, H, y, Rm, gate) -> (d2, dx) or None
 *
 * The Kalman update (kalman() above) with H a float64 array (3, k): Estimator._update_py.
 */
static PyObject *update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "update(P, H, y, Rm, gate)");
        return NULL;
    }
    double gate = PyFloat_AsDouble(args[4]);
    if (gate == -1.0 && PyErr_Occurred())
        return NULL;
    Py_buffer vp, vh, vy, vr;
    double *P = get_doubles(args[0], &vp, N * N, 1, "P");
    if (P == NULL)
        return NULL;
    if (PyObject_GetBuffer(args[1], &vh, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0) {
        PyBuffer_Release(&vp);
        return NULL;
    }
    if (vh.ndim != 2 || vh.shape[0] != 3 || vh.shape[1] < 1 || vh.shape[1] > N || vh.itemsize != 8
        || strcmp(vh.format, "d") != 0) {
        PyBuffer_Release(&vp);
        PyBuffer_Release(&vh);
        PyErr_SetString(PyExc_TypeError, "H: a C-contiguous float64 array of shape (3, k), k <= 38");
        return NULL;
    }
    const double *y = get_doubles(args[2], &vy, 3, 0, "y");
    if (y == NULL) {
        PyBuffer_Release(&vp);
        PyBuffer_Release(&vh);
        return NULL;
    }
    const double *Rm = get_doubles(args[3], &vr, 9, 0, "Rm");
    if (Rm == NULL) {
        PyBuffer_Release(&vp);
        PyBuffer_Release(&vh);
        PyBuffer_Release(&vy);
        return NULL;
    }
    double d2 = 0.0, dx[N];
    const int rc = kalman(P, (const double *)vh.buf, (int)vh.shape[1], y, Rm, gate, &d2, dx);
    PyBuffer_Release(&vp);
    PyBuffer_Release(&vh);
    PyBuffer_Release(&vy);
    PyBuffer_Release(&vr);
    return kalman_result(rc, d2, dx);
}


/* ---------------------------------------------------------------------------
 * the strapdown step (the mean), as Estimator._propagate_py writes it
 */

static void qmul(const double *a, const double *b, double *out)
{
    const double w1 = a[0], x1 = a[1], y1 = a[2], z1 = a[3], w2 = b[0], x2 = b[1], y2 = b[2], z2 = b[3];
    out[0] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2;
    out[1] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2;
    out[2] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2;
    out[3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2;
}

static void qexp(double x, double y, double z, double *out)
{
    const double a2 = x * x + y * y + z * z;
    if (a2 < 1e-16) { /* second-order series */
        out[0] = 1.0 - a2 / 8.0;
        out[1] = 0.5 * x;
        out[2] = 0.5 * y;
        out[3] = 0.5 * z;
        return;
    }
    const double a = sqrt(a2), s = sin(0.5 * a) / a;
    out[0] = cos(0.5 * a);
    out[1] = s * x;
    out[2] = s * y;
    out[3] = s * z;
}

static void qrot(const double *q, double *R)
{
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    R[0] = 1.0 - 2.0 * (y * y + z * z);
    R[1] = 2.0 * (x * y - w * z);
    R[2] = 2.0 * (x * z + w * y);
    R[3] = 2.0 * (x * y + w * z);
    R[4] = 1.0 - 2.0 * (x * x + z * z);
    R[5] = 2.0 * (y * z - w * x);
    R[6] = 2.0 * (x * z - w * y);
    R[7] = 2.0 * (y * z + w * x);
    R[8] = 1.0 - 2.0 * (x * x + y * y);
}

static PyObject *tuple_of(const double *v, int n)
{
    PyObject *t = PyTuple_New(n);
    if (t == NULL)
        return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (x == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, x);
    }
    return t;
}

#define M_P 4
#define M_V 7
#define M_BG 15
#define M_BA 18
#define GRAVITY 9.80665

/* The sample's derived terms at the state m (rotation R): f_b = f - b_a, f_C = (I + E_a) f_b,
 * a = 1000 (R f_C - G e_z), mm/s^2 (Estimator._forces and _accel) */
static void forces(const double *m, const double *R, const double *f, double *fb, double *fc, double *a)
{
    const double *ea = m + M_EA;
    for (int i = 0; i < 3; i++)
        fb[i] = f[i] - m[M_BA + i];
    for (int i = 0; i < 3; i++)
        fc[i] = fb[i] + ea[3 * i] * fb[0] + ea[3 * i + 1] * fb[1] + ea[3 * i + 2] * fb[2];
    for (int i = 0; i < 3; i++)
        a[i] = 1000.0 * (R[3 * i] * fc[0] + R[3 * i + 1] * fc[1] + R[3 * i + 2] * fc[2] - (i == 2 ? GRAVITY : 0.0));
}

/* m[0:4] <- q Exp(v) normalised, with q = m[0:4] */
static void rotate_by(double *m, double x, double y, double z)
{
    double dq[4], q[4];
    qexp(x, y, z, dq);
    qmul(m, dq, q);
    const double s = 1.0 / sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; i++)
        m[i] = q[i] * s;
}

/* A tuple of n tuples of floats: parts[j] holding sizes[j] values; NULL with an exception on failure */
static PyObject *tuple_of_parts(const double *const *parts, const int *sizes, int n)
{
    PyObject *out = PyTuple_New(n);
    if (out == NULL)
        return NULL;
    for (int j = 0; j < n; j++) {
        PyObject *t = tuple_of(parts[j], sizes[j]);
        if (t == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, j, t);
    }
    return out;
}

/* mlist[idx[j]] <- m[idx[j]] for the n indices (a list of floats, in place); -1 on failure */
static int write_back(PyObject *mlist, const double *m, const int *idx, int n)
{
    for (int j = 0; j < n; j++) {
        PyObject *x = PyFloat_FromDouble(m[idx[j]]);
        if (x == NULL)
            return -1;
        PyList_SetItem(mlist, idx[j], x); /* steals x, releases the old item */
    }
    return 0;
}

/*
 * strapdown(m, g_prev, g, f, w_end, a_prev, dt) -> (R, u, w, w_end, alpha, fb, fc, a, step_rot, step_dp)
 *
 * One IMU step (estimator.py's module docstring), m (the mean, a list) updated in place:
 *
 *     u = (g_prev + g) / 2 - b_g,  w = (I + E_g) u,  q <- q Exp(w dt) (normalised)
 *     f_b = f - b_a,  f_C = (I + E_a) f_b,  a = 1000 (R f_C - G e_z)
 *     p <- p + v dt + (a_prev + a) dt^2 / 4,  v <- v + (a_prev + a) dt / 2
 */
/* One strapdown step of the mean m (a C array, in place) from the previous rate gp, the sample (g, f),
 * the previous end rate wp and acceleration ap over dt s; the derived terms into out (R, u, w, we,
 * alpha, fb, fc, a, rot, dp: 9 + 9 x 3 doubles, the order strapdown returns them in). */
static void step(double *m, const double *gp, const double *g, const double *f, const double *wp, const double *ap,
                 double dt, double *out)
{
    double *R = out, *u = out + 9, *w = out + 12, *we = out + 15, *alpha = out + 18, *fb = out + 21, *fc = out + 24,
           *a = out + 27, *rot = out + 30, *dp = out + 33;
    const double *e = m + M_EG;
    double gb[3];
    for (int i = 0; i < 3; i++) {
        u[i] = 0.5 * (gp[i] + g[i]) - m[M_BG + i];
        gb[i] = g[i] - m[M_BG + i];
    }
    for (int i = 0; i < 3; i++) {
        w[i] = u[i] + e[3 * i] * u[0] + e[3 * i + 1] * u[1] + e[3 * i + 2] * u[2];
        we[i] = gb[i] + e[3 * i] * gb[0] + e[3 * i + 1] * gb[1] + e[3 * i + 2] * gb[2];
    }
    for (int i = 0; i < 3; i++)
        alpha[i] = (we[i] - wp[i]) / dt;
    rotate_by(m, w[0] * dt, w[1] * dt, w[2] * dt); /* q <- q Exp(w dt) */
    qrot(m, R);
    forces(m, R, f, fb, fc, a);
    const double h = 0.5 * dt;
    for (int i = 0; i < 3; i++) {
        const double mv = h * (ap[i] + a[i]); /* dv = (a_prev + a) dt / 2 */
        dp[i] = (m[M_V + i] + 0.5 * mv) * dt;
        m[M_P + i] += dp[i];
        m[M_V + i] += mv;
        rot[i] = w[i] * dt;
    }
}

/* q, p, v: what a step changes in m */
static const int step_changed[] = {0, 1, 2, 3, M_P, M_P + 1, M_P + 2, M_V, M_V + 1, M_V + 2};
#define N_STEP_CHANGED ((int)(sizeof step_changed / sizeof step_changed[0]))
/* every index of m */
static const int m_all[NM] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19,
                              20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38};

/* The 10-tuple of a step's derived terms (out as step writes it) */
static PyObject *step_result(const double *out)
{
    const double *const parts[10] = {out, out + 9, out + 12, out + 15, out + 18, out + 21, out + 24, out + 27,
                                     out + 30, out + 33};
    static const int sizes[10] = {9, 3, 3, 3, 3, 3, 3, 3, 3, 3};
    return tuple_of_parts(parts, sizes, 10);
}

/*
 * strapdown(m, g_prev, g, f, w_end, a_prev, dt) -> (R, u, w, w_end, alpha, fb, fc, a, step_rot, step_dp)
 *
 * One IMU step (estimator.py's module docstring), m (the mean, a list) updated in place:
 *
 *     u = (g_prev + g) / 2 - b_g,  w = (I + E_g) u,  q <- q Exp(w dt) (normalised)
 *     f_b = f - b_a,  f_C = (I + E_a) f_b,  a = 1000 (R f_C - G e_z)
 *     p <- p + v dt + (a_prev + a) dt^2 / 4,  v <- v + (a_prev + a) dt / 2
 */
static PyObject *strapdown(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "strapdown(m, g_prev, g, f, w_end, a_prev, dt)");
        return NULL;
    }
    PyObject *mlist = args[0];
    if (!PyList_CheckExact(mlist) || PyList_GET_SIZE(mlist) != NM) {
        PyErr_SetString(PyExc_TypeError, "m: a list of 39 floats");
        return NULL;
    }
    double m[NM], gp[3], g[3], f[3], wp[3], ap[3];
    if (get_floats(mlist, m, NM, "m") < 0 || get_floats(args[1], gp, 3, "g_prev") < 0
        || get_floats(args[2], g, 3, "g") < 0 || get_floats(args[3], f, 3, "f") < 0
        || get_floats(args[4], wp, 3, "w_end") < 0 || get_floats(args[5], ap, 3, "a_prev") < 0)
        return NULL;
    const double dt = PyFloat_AsDouble(args[6]);
    if (dt == -1.0 && PyErr_Occurred())
        return NULL;
    double out[36];
    step(m, gp, g, f, wp, ap, dt, out);
    if (write_back(mlist, m, step_changed, N_STEP_CHANGED) < 0)
        return NULL;
    return step_result(out);
}

/* A snapshot's buffer: the mean state (m, then R, w, u, fc, fb, a_prev, g_prev, w_end, alpha) and P */
#define SNAP_MEAN (NM + 9 + 8 * 3)
#define SNAP_BYTES ((Py_ssize_t)(SNAP_MEAN + N * N) * (Py_ssize_t)sizeof(double))
static const int snap_sizes[9] = {9, 3, 3, 3, 3, 3, 3, 3, 3}; /* R, w, u, fc, fb, a_prev, g_prev, w_end, alpha */

/* (buffer, f, Rpos): Estimator.snapshot's value from the mean m, the nine parts (snap_sizes) and P */
static PyObject *snapshot_of(const double *m, const double *const *parts, const double *P, PyObject *f,
                             PyObject *Rpos)
{
    PyObject *buf = PyBytes_FromStringAndSize(NULL, SNAP_BYTES);
    if (buf == NULL)
        return NULL;
    double *d = (double *)PyBytes_AS_STRING(buf);
    memcpy(d, m, NM * sizeof(double));
    d += NM;
    for (int i = 0; i < 9; i++) {
        memcpy(d, parts[i], snap_sizes[i] * sizeof(double));
        d += snap_sizes[i];
    }
    memcpy(d, P, N * N * sizeof(double));
    return Py_BuildValue("(NOO)", buf, f, Rpos);
}

/*
 * snapshot(m, R, w, u, fc, fb, a_prev, g_prev, w_end, alpha, P, f, Rpos) -> (buffer, f, Rpos)
 *
 * Estimator.snapshot: the state a rewind returns to, its floats in one bytes object.
 */
static PyObject *snapshot(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "snapshot(m, R, w, u, fc, fb, a_prev, g_prev, w_end, alpha, P, f, Rpos)");
        return NULL;
    }
    static const char *const names[9] = {"R", "w", "u", "fc", "fb", "a_prev", "g_prev", "w_end", "alpha"};
    double m[NM], vals[9 + 8 * 3];
    const double *parts[9];
    if (get_floats(args[0], m, NM, "m") < 0)
        return NULL;
    double *v = vals;
    for (int i = 0; i < 9; i++) {
        if (get_floats(args[1 + i], v, snap_sizes[i], names[i]) < 0)
            return NULL;
        parts[i] = v;
        v += snap_sizes[i];
    }
    Py_buffer vp;
    const double *P = get_doubles(args[10], &vp, N * N, 0, "P");
    if (P == NULL)
        return NULL;
    PyObject *snap = snapshot_of(m, parts, P, args[11], args[12]);
    PyBuffer_Release(&vp);
    return snap;
}

/*
 * restore(buffer, m, P) -> (R, w, u, fc, fb, a_prev, g_prev, w_end, alpha)
 *
 * Estimator.restore: a snapshot's buffer back into the mean m (a list, in place) and P (in place); the
 * nine parts as tuples.
 */
static PyObject *restore(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "restore(buffer, m, P)");
        return NULL;
    }
    PyObject *buf = args[0], *mlist = args[1];
    if (!PyBytes_CheckExact(buf) || PyBytes_GET_SIZE(buf) != SNAP_BYTES) {
        PyErr_Format(PyExc_TypeError, "buffer: the bytes of a snapshot (%zd)", SNAP_BYTES);
        return NULL;
    }
    if (!PyList_CheckExact(mlist) || PyList_GET_SIZE(mlist) != NM) {
        PyErr_SetString(PyExc_TypeError, "m: a list of 39 floats");
        return NULL;
    }
    Py_buffer vp;
    double *P = get_doubles(args[2], &vp, N * N, 1, "P");
    if (P == NULL)
        return NULL;
    const double *d = (const double *)PyBytes_AS_STRING(buf);
    memcpy(P, d + SNAP_MEAN, N * N * sizeof(double));
    PyBuffer_Release(&vp);
    if (write_back(mlist, d, m_all, NM) < 0)
        return NULL;
    const double *parts[9];
    d += NM;
    for (int i = 0; i < 9; i++) {
        parts[i] = d;
        d += snap_sizes[i];
    }
    return tuple_of_parts(parts, snap_sizes, 9);
}

/*
 * run_span(m, g_prev, w_end, a_prev, dts, fs, gs, rots, ts, j0, j1, t_cov, step_us, P, q1, q2, q3, Rpos, rej,
 *          base, snap_k, snap_v, fix_last) -> (t_cov, the last step's terms or None)
 *
 * Ticks j0 .. j1-1 that carry no fix and no correction (Timeline.tick, Timeline._rewind), exactly as
 * Timeline._run runs them one by one: the strapdown step of each (each tick's rate the next one's g_prev,
 * rots[j] set to its step rotation), and at every tick due a covariance step (ts[j] - t_cov >= step_us,
 * us) the step over T = (ts[j] - t_cov) 1e-6 s (cov_step, P in place), then t_cov = ts[j] and the
 * snapshot Estimator.snapshot would take: snap_k gets base + j, snap_v gets ((m, P.tobytes(), R, w, u, fc,
 * fb, a, g, fs[j], Rpos, w_end, alpha), ts[j], rej).  With fix_last the last tick carries fixes: its
 * step and its covariance step (whatever the interval), no snapshot (the caller applies the fixes,
 * then takes it).  m is written back once, at the end.
 */
static PyObject *run_span(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 23) {
        PyErr_SetString(PyExc_TypeError, "run_span(m, g_prev, w_end, a_prev, dts, fs, gs, rots, ts, j0, j1, t_cov, "
                                         "step_us, P, q1, q2, q3, Rpos, rej, base, snap_k, snap_v, fix_last)");
        return NULL;
    }
    PyObject *mlist = args[0], *dts = args[4], *fs = args[5], *gs = args[6], *rots = args[7], *ts = args[8];
    PyObject *Rpos = args[17], *rej = args[18], *snap_k = args[20], *snap_v = args[21];
    if (!PyList_CheckExact(mlist) || PyList_GET_SIZE(mlist) != NM) {
        PyErr_SetString(PyExc_TypeError, "m: a list of 39 floats");
        return NULL;
    }
    if (!PyList_CheckExact(dts) || !PyList_CheckExact(fs) || !PyList_CheckExact(gs) || !PyList_CheckExact(rots)
        || !PyList_CheckExact(ts) || !PyList_CheckExact(snap_k) || !PyList_CheckExact(snap_v)) {
        PyErr_SetString(PyExc_TypeError, "dts, fs, gs, rots, ts, snap_k, snap_v: lists");
        return NULL;
    }
    const Py_ssize_t j0 = PyLong_AsSsize_t(args[9]), j1 = PyLong_AsSsize_t(args[10]);
    long long t_cov = PyLong_AsLongLong(args[11]);
    const long long step_us = PyLong_AsLongLong(args[12]);
    const Py_ssize_t base = PyLong_AsSsize_t(args[19]);
    const int fix_last = PyObject_IsTrue(args[22]);
    if (PyErr_Occurred() || fix_last < 0)
        return NULL;
    if (j0 < 0 || j1 > PyList_GET_SIZE(dts) || PyList_GET_SIZE(fs) < j1 || PyList_GET_SIZE(gs) < j1
        || PyList_GET_SIZE(rots) < j1 || PyList_GET_SIZE(ts) < j1) {
        PyErr_SetString(PyExc_IndexError, "run_span: j0 .. j1 outside the lists");
        return NULL;
    }
    if (j1 <= j0)
        return Py_BuildValue("(LO)", t_cov, Py_None);
    double m[NM], gp[3], wp[3], ap[3], g[3], f[3], out[36];
    if (get_floats(mlist, m, NM, "m") < 0 || get_floats(args[1], gp, 3, "g_prev") < 0
        || get_floats(args[2], wp, 3, "w_end") < 0 || get_floats(args[3], ap, 3, "a_prev") < 0)
        return NULL;
    Py_buffer v[4];
    double *P = NULL; /* the covariance's buffers, taken at the span's first covariance step: most one-tick spans */
    const double *q[3]; /* (a new tick) make none, and numpy's buffer export cost more than their step */
    PyObject *result = NULL;
    for (Py_ssize_t j = j0; j < j1; j++) {
        const double dt = PyFloat_AsDouble(PyList_GET_ITEM(dts, j));
        const long long t = PyLong_AsLongLong(PyList_GET_ITEM(ts, j));
        if (PyErr_Occurred())
            goto done;
        PyObject *fobj = PyList_GET_ITEM(fs, j);
        if (get_floats(PyList_GET_ITEM(gs, j), g, 3, "g") < 0 || get_floats(fobj, f, 3, "f") < 0)
            goto done;
        step(m, gp, g, f, wp, ap, dt, out);
        PyObject *rot = tuple_of(out + 30, 3);
        if (rot == NULL)
            goto done;
        PyList_SetItem(rots, j, rot); /* steals rot */
        for (int i = 0; i < 3; i++) {
            gp[i] = g[i];
            wp[i] = out[15 + i]; /* w_end */
            ap[i] = out[27 + i]; /* a_prev */
        }
        const int fixed = fix_last && j == j1 - 1;
        if (!fixed && t - t_cov < step_us)
            continue;
        /* the covariance step (R, w, u, f_C, f_b of this step), then the snapshot */
        if (P == NULL && get_cov_buffers(args[13], args[14], args[15], args[16], v, &P, q) < 0)
            return NULL; /* nothing held; m as it was (written back only at the end) */
        const double T = (double)(t - t_cov) * 1e-6;
        if (T > 0.0) /* as propagate_cov: nothing over an empty interval */
            cov_step(P, m, out, out + 12, out + 9, out + 24, out + 21, T, q[0], q[1], q[2]);
        t_cov = t;
        if (fixed)
            break;
        /* (buffer, f, Rpos), as Estimator.snapshot: the buffer holds m, R, w, u, fc, fb, a_prev, g_prev, w_end,
         * alpha, then P, as float64 (one object for ~50: they are made ~250 times a second and freed as the
         * history moves on, cold) */
        const double *const parts[9] = {out, out + 12, out + 9, out + 24, out + 21, out + 27, g, out + 15, out + 18};
        PyObject *snap = snapshot_of(m, parts, P, fobj, Rpos);
        if (snap == NULL)
            goto done;
        PyObject *entry = Py_BuildValue("(NLO)", snap, t, rej);
        PyObject *kk = entry == NULL ? NULL : PyLong_FromSsize_t(base + j);
        if (kk == NULL || PyList_Append(snap_k, kk) < 0 || PyList_Append(snap_v, entry) < 0) {
            Py_XDECREF(kk);
            Py_XDECREF(entry);
            goto done;
        }
        Py_DECREF(kk);
        Py_DECREF(entry);
    }
    if (write_back(mlist, m, step_changed, N_STEP_CHANGED) < 0)
        goto done;
    PyObject *terms = step_result(out);
    if (terms != NULL)
        result = Py_BuildValue("(LN)", t_cov, terms);
done:
    if (P != NULL)
        release_cov_buffers(v);
    return result;
}

/* ------------------------------------------------------------------------ */
/* Timeline._span without its Python: the span's arguments read from, and its results written to, the
 * slots of the Timeline and its Estimator, by offset (bind()).  Python 3.11's attribute bytecodes are
 * specialised and fast, but a span's call from Python still reads 17 attributes, packs 23 arguments,
 * unpacks 10 results and runs two frames, a tick and again for every span of a rewind (~500 times a
 * second at 200 Hz, paced cold).  Generic attribute access from C (PyObject_GetAttr) was measured slower
 * than the bytecodes (session 15): a slot's offset is one load. */

enum { TL_EST, TL_T, TL_DT, TL_F, TL_G, TL_ROT, TL_BASE, TL_SNAP_K, TL_SNAP_V, TL_T_COV, TL_COV_STEP, TL_REJECTS,
       TL_N };
static const char *const tl_names[TL_N] = {"est", "t", "dt", "f", "g", "rot", "base", "snap_k", "snap_v", "t_cov",
                                           "cov_step_us", "rejects"};
enum { ES_M, ES_G_PREV, ES_W_END, ES_A_PREV, ES_P, ES_Q1, ES_Q2, ES_Q3, ES_RPOS, ES_R, ES_U, ES_W, ES_ALPHA, ES_FB,
       ES_FC, ES_STEP_ROT, ES_STEP_DP, ES_F, ES_N };
static const char *const es_names[ES_N] = {"m", "g_prev", "w_end", "a_prev", "P", "_q1", "_q2", "_q3", "Rpos", "R",
                                           "u", "w", "alpha", "fb", "fc", "step_rot", "step_dp", "f"};
/* the strapdown terms run_span returns, in its order: R, u, w, w_end, alpha, fb, fc, a_prev, step_rot, step_dp */
static const int es_terms[10] = {ES_R, ES_U, ES_W, ES_W_END, ES_ALPHA, ES_FB, ES_FC, ES_A_PREV, ES_STEP_ROT,
                                 ES_STEP_DP};
static PyTypeObject *tl_type = NULL, *es_type = NULL;
static Py_ssize_t tl_off[TL_N], es_off[ES_N];

/* The offsets of cls's writable object slots named names[0..n-1] into off; -1 with a TypeError otherwise */
static int slot_offsets(PyObject *cls, const char *const *names, int n, Py_ssize_t *off)
{
    if (!PyType_Check(cls)) {
        PyErr_SetString(PyExc_TypeError, "bind: classes");
        return -1;
    }
    for (int i = 0; i < n; i++) {
        PyObject *d = PyDict_GetItemString(((PyTypeObject *)cls)->tp_dict, names[i]); /* borrowed */
        if (d == NULL || !Py_IS_TYPE(d, &PyMemberDescr_Type)
            || ((PyMemberDescrObject *)d)->d_member->type != T_OBJECT_EX
            || (((PyMemberDescrObject *)d)->d_member->flags & READONLY)) {
            PyErr_Format(PyExc_TypeError, "bind: %s.%s is not a writable slot", ((PyTypeObject *)cls)->tp_name,
                         names[i]);
            return -1;
        }
        off[i] = ((PyMemberDescrObject *)d)->d_member->offset;
    }
    return 0;
}

/*
 * bind(Timeline, Estimator) -> None
 *
 * Where span() finds the two classes' attributes (their __slots__).
 */
static PyObject *bind(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "bind(Timeline, Estimator)");
        return NULL;
    }
    Py_ssize_t to[TL_N], eo[ES_N]; /* the bound offsets change only when both classes pass */
    if (slot_offsets(args[0], tl_names, TL_N, to) < 0 || slot_offsets(args[1], es_names, ES_N, eo) < 0)
        return NULL;
    memcpy(tl_off, to, sizeof to);
    memcpy(es_off, eo, sizeof eo);
    Py_INCREF(args[0]);
    Py_INCREF(args[1]);
    Py_XSETREF(tl_type, (PyTypeObject *)args[0]);
    Py_XSETREF(es_type, (PyTypeObject *)args[1]);
    Py_RETURN_NONE;
}

/* obj's slot at off (borrowed), or NULL with an AttributeError when it is unset */
static inline PyObject *slot_get(PyObject *obj, Py_ssize_t off, const char *name)
{
    PyObject *v = *(PyObject **)((char *)obj + off);
    if (v == NULL)
        PyErr_Format(PyExc_AttributeError, "%s is not set", name);
    return v;
}

/* obj's slot at off <- v (a new reference, stolen) */
static inline void slot_set(PyObject *obj, Py_ssize_t off, PyObject *v)
{
    PyObject **p = (PyObject **)((char *)obj + off);
    PyObject *old = *p;
    *p = v;
    Py_XDECREF(old);
}

/*
 * span(timeline, i, e, fix_last) -> None
 *
 * Timeline._span's call, ticks i .. e-1 (absolute): Estimator.run_span's work (run_span above, the same
 * call) with its arguments from the timeline's and its estimator's slots, and its results into them: the
 * timeline's t_cov; the estimator's strapdown terms, g_prev (a new tuple of the last tick's rates) and f.
 */
static PyObject *span(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "span(timeline, i, e, fix_last)");
        return NULL;
    }
    PyObject *tl = args[0];
    if (tl_type == NULL || !PyObject_TypeCheck(tl, tl_type)) {
        PyErr_SetString(PyExc_TypeError, "span: a Timeline (after bind())");
        return NULL;
    }
    PyObject *tv[TL_N], *ev[ES_N];
    for (int k = 0; k < TL_N; k++)
        if ((tv[k] = slot_get(tl, tl_off[k], tl_names[k])) == NULL)
            return NULL;
    PyObject *est = tv[TL_EST];
    if (!PyObject_TypeCheck(est, es_type)) {
        PyErr_SetString(PyExc_TypeError, "span: the timeline's est is not an Estimator");
        return NULL;
    }
    for (int k = 0; k <= ES_RPOS; k++) /* the inputs */
        if ((ev[k] = slot_get(est, es_off[k], es_names[k])) == NULL)
            return NULL;
    PyObject *rejects = tv[TL_REJECTS];
    if (!PyList_CheckExact(rejects) || PyList_GET_SIZE(rejects) != 2) {
        PyErr_SetString(PyExc_TypeError, "span: rejects is a list of two counts");
        return NULL;
    }
    const Py_ssize_t base = PyLong_AsSsize_t(tv[TL_BASE]), i = PyLong_AsSsize_t(args[1]),
                     e = PyLong_AsSsize_t(args[2]);
    if (PyErr_Occurred())
        return NULL;
    PyObject *j0 = PyLong_FromSsize_t(i - base), *j1 = PyLong_FromSsize_t(e - base);
    PyObject *rej = PyTuple_Pack(2, PyList_GET_ITEM(rejects, 0), PyList_GET_ITEM(rejects, 1));
    if (j0 == NULL || j1 == NULL || rej == NULL) {
        Py_XDECREF(j0);
        Py_XDECREF(j1);
        Py_XDECREF(rej);
        return NULL;
    }
    /* run_span(m, g_prev, w_end, a_prev, dts, fs, gs, rots, ts, j0, j1, t_cov, step_us, P, q1, q2, q3, Rpos,
     *          rej, base, snap_k, snap_v, fix_last) */
    PyObject *argv[23] = {ev[ES_M], ev[ES_G_PREV], ev[ES_W_END], ev[ES_A_PREV], tv[TL_DT], tv[TL_F], tv[TL_G],
                          tv[TL_ROT], tv[TL_T], j0, j1, tv[TL_T_COV], tv[TL_COV_STEP], ev[ES_P], ev[ES_Q1],
                          ev[ES_Q2], ev[ES_Q3], ev[ES_RPOS], rej, tv[TL_BASE], tv[TL_SNAP_K], tv[TL_SNAP_V], args[3]};
    /* all held until the end (j0, j1 and rej are already ours): an allocation may run the GC, whose
     * finalisers could rebind a slot */
    for (int k = 0; k < 23; k++)
        if (k != 9 && k != 10 && k != 18)
            Py_INCREF(argv[k]);
    Py_INCREF(est);
    PyObject *res = run_span(NULL, argv, 23), *result = NULL;
    if (res == NULL)
        goto done;
    PyObject *t_cov = PyTuple_GET_ITEM(res, 0), *terms = PyTuple_GET_ITEM(res, 1);
    if (terms != Py_None) {
        /* as Estimator.run_span: the terms, g_prev = (g[0], g[1], g[2]) of the last tick, f = its fs entry */
        PyObject *g = PyList_GET_ITEM(tv[TL_G], e - base - 1), *f = PyList_GET_ITEM(tv[TL_F], e - base - 1);
        PyObject *g0 = PySequence_GetItem(g, 0), *g1 = g0 == NULL ? NULL : PySequence_GetItem(g, 1),
                 *g2 = g1 == NULL ? NULL : PySequence_GetItem(g, 2);
        PyObject *gp = g2 == NULL ? NULL : PyTuple_Pack(3, g0, g1, g2);
        Py_XDECREF(g0);
        Py_XDECREF(g1);
        Py_XDECREF(g2);
        if (gp == NULL)
            goto done;
        for (int k = 0; k < 10; k++) {
            PyObject *x = PyTuple_GET_ITEM(terms, k);
            Py_INCREF(x);
            slot_set(est, es_off[es_terms[k]], x);
        }
        slot_set(est, es_off[ES_G_PREV], gp);
        Py_INCREF(f);
        slot_set(est, es_off[ES_F], f);
    }
    Py_INCREF(t_cov);
    slot_set(tl, tl_off[TL_T_COV], t_cov);
    Py_INCREF(Py_None);
    result = Py_None;
done:
    Py_XDECREF(res);
    for (int k = 0; k < 23; k++)
        Py_DECREF(argv[k]);
    Py_DECREF(est);
    return result;
}

/*
 * tip_sigma(P, R, r, d) -> (sigma, attitude trace)
 *
 * The published tip's per-axis 1-sigma, mm: sqrt(trace(J P J^T) / 3) with J (3 x 38) non-zero at
 * dtheta: -R [r]x,  dp: I,  dv: d I,  dr: R  (FilterEngine._sigma); and the attitude block's trace,
 * (P[0, 0] + P[1, 1]) + P[2, 2], rad^2, which the orientation's sigma starts from (the same sum as numpy's
 * scalars give, without making them).
 */
static PyObject *tip_sigma(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "tip_sigma(P, R, r, d)");
        return NULL;
    }
    double R[9], r[3];
    if (get_floats(args[1], R, 9, "R") < 0 || get_floats(args[2], r, 3, "r") < 0)
        return NULL;
    const double d = PyFloat_AsDouble(args[3]);
    if (d == -1.0 && PyErr_Occurred())
        return NULL;
    Py_buffer vp;
    const double *P = get_doubles(args[0], &vp, N * N, 0, "P");
    if (P == NULL)
        return NULL;
    /* -(R [r]x), row by row: -(R_i x r) */
    double J[3][12];
    for (int i = 0; i < 3; i++) {
        const double r0 = R[3 * i], r1 = R[3 * i + 1], r2 = R[3 * i + 2];
        J[i][0] = -(r1 * r[2] - r2 * r[1]);
        J[i][1] = -(r2 * r[0] - r0 * r[2]);
        J[i][2] = -(r0 * r[1] - r1 * r[0]);
        for (int j = 0; j < 3; j++) {
            J[i][3 + j] = i == j ? 1.0 : 0.0;
            J[i][6 + j] = i == j ? d : 0.0;
            J[i][9 + j] = R[3 * i + j];
        }
    }
    static const int idx[12] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 12}; /* attitude, p, v, lever arm */
    double tr = 0.0;
    for (int i = 0; i < 3; i++)
        for (int a = 0; a < 12; a++) {
            double s = 0.0;
            for (int b = 0; b < 12; b++)
                s += P[idx[a] * N + idx[b]] * J[i][b];
            tr += J[i][a] * s;
        }
    const double att = P[0] + P[N + 1] + P[2 * N + 2];
    PyBuffer_Release(&vp);
    return Py_BuildValue("(dd)", sqrt(tr > 0.0 ? tr / 3.0 : 0.0), att);
}

/*
 * inject(m, dx, f) -> (R, fb, fc, a)
 *
 * Add the error estimate dx (38 floats) to the mean m (a list, in place): q <- q Exp(dtheta)
 * (normalised), m[k + 1] += dx[k] for the rest; then the sample's derived terms at the new
 * state, f_b = f - b_a, f_C = (I + E_a) f_b, a = 1000 (R f_C - G e_z) (Estimator._inject).
 */
static PyObject *inject(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "inject(m, dx, f)");
        return NULL;
    }
    PyObject *mlist = args[0];
    if (!PyList_CheckExact(mlist) || PyList_GET_SIZE(mlist) != NM) {
        PyErr_SetString(PyExc_TypeError, "m: a list of 39 floats");
        return NULL;
    }
    double m[NM], dx[N], f[3];
    if (get_floats(mlist, m, NM, "m") < 0 || get_floats(args[1], dx, N, "dx") < 0
        || get_floats(args[2], f, 3, "f") < 0)
        return NULL;
    rotate_by(m, dx[0], dx[1], dx[2]); /* q <- q Exp(dtheta) */
    for (int k = 3; k < N; k++)
        m[k + 1] += dx[k];
    if (write_back(mlist, m, m_all, NM) < 0)
        return NULL;
    double R[9], fb[3], fc[3], a[3];
    qrot(m, R);
    forces(m, R, f, fb, fc, a);
    const double *const parts[4] = {R, fb, fc, a};
    static const int sizes[4] = {9, 3, 3, 3};
    return tuple_of_parts(parts, sizes, 4);
}

/* Rotation vector (rad) of a unit quaternion, the shorter way round (poses.qlog) */
static void qlog(const double *q, double *out)
{
    double w = q[0], x = q[1], y = q[2], z = q[3];
    if (w < 0.0) {
        w = -w;
        x = -x;
        y = -y;
        z = -z;
    }
    const double s = sqrt(x * x + y * y + z * z);
    if (s < 1e-12) {
        out[0] = 2.0 * x;
        out[1] = 2.0 * y;
        out[2] = 2.0 * z;
        return;
    }
    const double f = 2.0 * atan2(s, w) / s; /* Log(q) = 2 atan2(|v|, w) v / |v| */
    out[0] = f * x;
    out[1] = f * y;
    out[2] = f * z;
}

#define M_PSI 10
#define X_PSI 9
#define X_BG 14

/*
 * dmp_update(P, m, w, q_m, dt, D, back, var, gate) -> (d2, dx) or None
 *
 * A DMP quaternion q_m (C in D) for dt s after the current tick (Estimator.update_orientation):
 *
 *     c = Exp(w dt), or with D (the fix is `back` s before the tick) c = D^-1 Exp(w dt)
 *     h = Rz(-psi) R c,  y = Log(h^T q_m)
 *     H: dtheta R(c)^T (I without D),  dpsi -h^T e_z,  db_g R(c)^T (I + E_g) back (with D)
 *     Rm = var I
 */
static PyObject *dmp_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "dmp_update(P, m, w, q_m, dt, D, back, var, gate)");
        return NULL;
    }
    double m[NM], w[3], qm[4], D[4];
    if (get_floats(args[1], m, NM, "m") < 0 || get_floats(args[2], w, 3, "w") < 0
        || get_floats(args[3], qm, 4, "q_m") < 0)
        return NULL;
    const int bridged = args[5] != Py_None;
    if (bridged && get_floats(args[5], D, 4, "D") < 0)
        return NULL;
    const double dt = PyFloat_AsDouble(args[4]), back = PyFloat_AsDouble(args[6]), var = PyFloat_AsDouble(args[7]),
                 gate = PyFloat_AsDouble(args[8]);
    if (PyErr_Occurred())
        return NULL;
    double c[4], q[4], h[4], t[4], y[3], Rh[9];
    qexp(w[0] * dt, w[1] * dt, w[2] * dt, c);
    if (bridged) {
        const double Di[4] = {D[0], -D[1], -D[2], -D[3]};
        double c2[4];
        qmul(Di, c, c2);
        memcpy(c, c2, sizeof c);
    }
    qmul(m, c, q); /* R Exp(w dt), or R C */
    const double half = -0.5 * m[M_PSI];
    const double rz[4] = {cos(half), 0.0, 0.0, sin(half)};
    qmul(rz, q, h); /* h = Rz(-psi) R C */
    const double hinv[4] = {h[0], -h[1], -h[2], -h[3]};
    qmul(hinv, qm, t);
    qlog(t, y); /* r = Log(h^T R_m) */
    qrot(h, Rh);
    const int k = bridged ? X_BG + 3 : X_PSI + 1;
    double H[3 * (X_BG + 3)];
    memset(H, 0, sizeof H);
    if (!bridged) {
        for (int i = 0; i < 3; i++)
            H[i * k + i] = 1.0;
    } else {
        double Rc[9];
        qrot(c, Rc);
        const double *e = m + M_EG;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                H[i * k + j] = Rc[3 * j + i]; /* Ct = R(c)^T */
                double s = 0.0;           /* (Ct (I + E_g))[i][j] */
                for (int l = 0; l < 3; l++)
                    s += Rc[3 * l + i] * ((l == j ? 1.0 : 0.0) + e[3 * l + j]);
                H[i * k + X_BG + j] = s * back;
            }
    }
    for (int i = 0; i < 3; i++)
        H[i * k + X_PSI] = -Rh[6 + i]; /* -h^T e_z: the world up axis in C */
    const double Rm[9] = {var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var};
    Py_buffer vp;
    double *P = get_doubles(args[0], &vp, N * N, 1, "P");
    if (P == NULL)
        return NULL;
    double d2 = 0.0, dx[N];
    const int rc = kalman(P, H, k, y, Rm, gate, &d2, dx);
    PyBuffer_Release(&vp);
    return kalman_result(rc, d2, dx);
}

#define M_LR 11

/*
 * ahead(m, w, alpha, a, d) -> (tip, q)
 *
 * The tip (mm) and orientation (wxyz, w >= 0) d s after the current tick, to second order
 * (Estimator.ahead): phi = w d + alpha d^2 / 2, q(d) = q Exp(phi),
 * tip(d) = p + v d + a d^2 / 2 + R(q(d)) r.
 */
static int ahead_of(PyObject *const *args, Py_ssize_t nargs, const char *usage, double *tip, double *q)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, usage);
        return -1;
    }
    double m[NM], w[3], al[3], a[3];
    if (get_floats(args[0], m, NM, "m") < 0 || get_floats(args[1], w, 3, "w") < 0
        || get_floats(args[2], al, 3, "alpha") < 0 || get_floats(args[3], a, 3, "a") < 0)
        return -1;
    const double d = PyFloat_AsDouble(args[4]);
    if (d == -1.0 && PyErr_Occurred())
        return -1;
    const double h = 0.5 * d * d;
    double dq[4], R[9];
    qexp(w[0] * d + al[0] * h, w[1] * d + al[1] * h, w[2] * d + al[2] * h, dq);
    qmul(m, dq, q);
    if (q[0] < 0.0)
        for (int i = 0; i < 4; i++)
            q[i] = -q[i];
    qrot(q, R);
    const double *r = m + M_LR;
    for (int i = 0; i < 3; i++)
        tip[i] = m[M_P + i] + m[M_V + i] * d + a[i] * h + R[3 * i] * r[0] + R[3 * i + 1] * r[1] + R[3 * i + 2] * r[2];
    return 0;
}

static PyObject *ahead(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    double tip[3], q[4];
    if (ahead_of(args, nargs, "ahead(m, w, alpha, a, d)", tip, q) < 0)
        return NULL;
    const double *const parts[2] = {tip, q};
    static const int sizes[2] = {3, 4};
    return tuple_of_parts(parts, sizes, 2);
}

/* Python's float % for a positive modulus: fmod, moved to the modulus's sign (float_rem) */
static double py_mod(double x, double w)
{
    double r = fmod(x, w);
    if (r != 0.0) {
        if ((w < 0.0) != (r < 0.0))
            r += w;
    } else {
        r = copysign(0.0, w);
    }
    return r;
}

/*
 * pose_ahead(m, w, alpha, a, d) -> (tip, q, ypr)
 *
 * ahead() and the published Euler angles of its q (deg, intrinsic Z-Y'-X'', the yaw wrapped into
 * [-180, 180)): FilterEngine.pose's quat_to_ypr_deg and wrap180, in one call, with the Python's
 * operations (math.atan2 / math.asin are libm's for these finite arguments, math.degrees is
 * x * (180 / pi), float % is py_mod).  tests/core/test_ekf_kernel.py compares the bits.
 */
static PyObject *pose_ahead(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    double tip[3], q[4], e[3];
    if (ahead_of(args, nargs, "pose_ahead(m, w, alpha, a, d)", tip, q) < 0)
        return NULL;
    static const double rad_to_deg = 180.0 / 3.14159265358979323846; /* CPython's math.degrees */
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    const double yaw = atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
    const double sp = 2.0 * (w * y - z * x);
    const double pitch = asin(sp > 1.0 ? 1.0 : sp < -1.0 ? -1.0 : sp);
    const double roll = atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y));
    e[0] = py_mod(yaw * rad_to_deg + 180.0, 360.0) - 180.0; /* wrap180: (y + 180) % 360 - 180 */
    e[1] = pitch * rad_to_deg;
    e[2] = roll * rad_to_deg;
    const double *const parts[3] = {tip, q, e};
    static const int sizes[3] = {3, 4, 3};
    return tuple_of_parts(parts, sizes, 3);
}

#define M_DTS 14
#define X_DTS 13

/* The tip (mm, W) dt s after the tick: p + v dt + R' r, R' = R(q Exp(w dt)), or R itself when dt is 0
 * (Estimator.tip); R' into Rp_out when given. */
static void tip_at(const double *m, const double *R, const double *w, double dt, double *tip, double *Rp_out)
{
    double Rp[9];
    if (dt != 0.0 || Rp_out != NULL) {
        double e[4], q[4];
        qexp(w[0] * dt, w[1] * dt, w[2] * dt, e);
        qmul(m, e, q);
        qrot(q, Rp);
    }
    const double *Rt = dt != 0.0 ? Rp : R;
    const double *r = m + M_LR;
    for (int i = 0; i < 3; i++)
        tip[i] = m[M_P + i] + m[M_V + i] * dt + Rt[3 * i] * r[0] + Rt[3 * i + 1] * r[1] + Rt[3 * i + 2] * r[2];
    if (Rp_out != NULL)
        memcpy(Rp_out, Rp, sizeof Rp);
}

/*
 * pos_update(P, m, R, w, z, dt, Rm, gate, H) -> ((d2, dx) or None, y)
 *
 * A stereo tip fix z (mm, W) for dt s after the current tick (Estimator.update_position):
 *
 *     dt' = dt + dts / 1000,  R' = R Exp(w dt'),  h = p + v dt' + R' r,  y = z - h
 *     H: dp I,  dv dt' I,  dtheta -[R' r]x R,  dr R',  ddts v_tip / 1000,   v_tip = v + R (w x r)
 *
 * the Kalman update with noise Rm (3 x 3); H (3 x 14, float64, written) is the model's Jacobian,
 * for the noise adaptation after it (pos_noise); y the innovation (mm).
 */
static PyObject *pos_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "pos_update(P, m, R, w, z, dt, Rm, gate, H)");
        return NULL;
    }
    double m[NM], R[9], w[3], z[3];
    if (get_floats(args[1], m, NM, "m") < 0 || get_floats(args[2], R, 9, "R") < 0 || get_floats(args[3], w, 3, "w") < 0
        || get_floats(args[4], z, 3, "z") < 0)
        return NULL;
    const double dt = PyFloat_AsDouble(args[5]), gate = PyFloat_AsDouble(args[7]);
    if (PyErr_Occurred())
        return NULL;
    const int k = X_DTS + 1;
    const double dtp = dt + m[M_DTS] * 1e-3; /* the sample instant, corrected by the stereo time offset */
    double h[3], Rp[9], y[3];
    tip_at(m, R, w, dtp, h, Rp);
    for (int i = 0; i < 3; i++)
        y[i] = z[i] - h[i];
    const double *r = m + M_LR;
    double rw[3], c[3], vt[3];
    for (int i = 0; i < 3; i++) /* the lever arm in W at the fix's instant */
        rw[i] = Rp[3 * i] * r[0] + Rp[3 * i + 1] * r[1] + Rp[3 * i + 2] * r[2];
    c[0] = w[1] * r[2] - w[2] * r[1]; /* w x r */
    c[1] = w[2] * r[0] - w[0] * r[2];
    c[2] = w[0] * r[1] - w[1] * r[0];
    for (int i = 0; i < 3; i++)
        vt[i] = m[M_V + i] + R[3 * i] * c[0] + R[3 * i + 1] * c[1] + R[3 * i + 2] * c[2];
    const double sk[9] = {0.0, -rw[2], rw[1], rw[2], 0.0, -rw[0], -rw[1], rw[0], 0.0}; /* [R' r]x */
    Py_buffer vh, vp, vr;
    double *H = get_doubles(args[8], &vh, 3 * k, 1, "H");
    if (H == NULL)
        return NULL;
    memset(H, 0, 3 * k * sizeof(double));
    for (int i = 0; i < 3; i++) {
        double *row = H + i * k;
        for (int j = 0; j < 3; j++) {
            row[j] = -(sk[3 * i] * R[j] + sk[3 * i + 1] * R[3 + j] + sk[3 * i + 2] * R[6 + j]); /* -[R' r]x R */
            row[10 + j] = Rp[3 * i + j];
        }
        row[3 + i] = 1.0;
        row[6 + i] = dtp;
        row[X_DTS] = vt[i] * 1e-3; /* mm per ms of time offset */
    }
    const double *Rm = get_doubles(args[6], &vr, 9, 0, "Rm");
    if (Rm == NULL) {
        PyBuffer_Release(&vh);
        return NULL;
    }
    double *P = get_doubles(args[0], &vp, N * N, 1, "P");
    if (P == NULL) {
        PyBuffer_Release(&vh);
        PyBuffer_Release(&vr);
        return NULL;
    }
    double d2 = 0.0, dx[N];
    const int rc = kalman(P, H, k, y, Rm, gate, &d2, dx);
    PyBuffer_Release(&vp);
    PyBuffer_Release(&vh);
    PyBuffer_Release(&vr);
    PyObject *res = kalman_result(rc, d2, dx);
    if (res == NULL)
        return NULL;
    return Py_BuildValue("(NN)", res, tuple_of(y, 3));
}

/*
 * pos_noise(Rn, P, H, m, R, w, z, dt, a, floor) -> None
 *
 * The stereo fix noise learned from the post-fit residual (Estimator.update_position), into Rn (3 x 3,
 * float64, which holds R on entry):
 *
 *     e = z - h(x+),  Rn <- (1 - a) R + a (e e^T + H P+ H^T),  Rn <- (Rn + Rn^T) / 2 + floor I
 *
 * with H (3 x 14) the fix's Jacobian before the update and h(x+) the tip at dt + dts / 1000 of the
 * updated mean m and its R.
 */
static PyObject *pos_noise(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "pos_noise(Rn, P, H, m, R, w, z, dt, a, floor)");
        return NULL;
    }
    double m[NM], R[9], w[3], z[3];
    if (get_floats(args[3], m, NM, "m") < 0 || get_floats(args[4], R, 9, "R") < 0 || get_floats(args[5], w, 3, "w") < 0
        || get_floats(args[6], z, 3, "z") < 0)
        return NULL;
    const double dt = PyFloat_AsDouble(args[7]), a = PyFloat_AsDouble(args[8]), fl = PyFloat_AsDouble(args[9]);
    if (PyErr_Occurred())
        return NULL;
    const int k = X_DTS + 1;
    double h[3], e[3];
    tip_at(m, R, w, dt + m[M_DTS] * 1e-3, h, NULL);
    for (int i = 0; i < 3; i++)
        e[i] = z[i] - h[i]; /* post-fit residual */
    Py_buffer vn, vp, vh;
    double *Rn = get_doubles(args[0], &vn, 9, 1, "Rn");
    if (Rn == NULL)
        return NULL;
    const double *P = get_doubles(args[1], &vp, N * N, 0, "P");
    if (P == NULL) {
        PyBuffer_Release(&vn);
        return NULL;
    }
    const double *H = get_doubles(args[2], &vh, 3 * k, 0, "H");
    if (H == NULL) {
        PyBuffer_Release(&vn);
        PyBuffer_Release(&vp);
        return NULL;
    }
    double HP[3][X_DTS + 1], S[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < k; j++) {
            double s = 0.0;
            for (int l = 0; l < k; l++)
                s += H[i * k + l] * P[l * N + j];
            HP[i][j] = s;
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double s = 0.0;
            for (int l = 0; l < k; l++)
                s += HP[i][l] * H[j * k + l];
            S[3 * i + j] = (1.0 - a) * Rn[3 * i + j] + a * (e[i] * e[j] + s);
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            Rn[3 * i + j] = 0.5 * (S[3 * i + j] + S[3 * j + i]) + (i == j ? fl : 0.0);
    PyBuffer_Release(&vn);
    PyBuffer_Release(&vp);
    PyBuffer_Release(&vh);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"propagate_cov", (PyCFunction)(void (*)(void))propagate_cov, METH_FASTCALL,
     "propagate_cov(P, m, R, w, u, fc, fb, T, q1, q2, q3): the covariance step over T s, in place."},
    {"update", (PyCFunction)(void (*)(void))update, METH_FASTCALL,
     "update(P, H, y, Rm, gate): the Kalman update in place; (d2, dx) or None when gated out."},
    {"strapdown", (PyCFunction)(void (*)(void))strapdown, METH_FASTCALL,
     "strapdown(m, g_prev, g, f, w_end, a_prev, dt): one IMU step of the mean (m in place); the derived terms."},
    {"run_span", (PyCFunction)(void (*)(void))run_span, METH_FASTCALL,
     "run_span(m, g_prev, w_end, a_prev, dts, fs, gs, rots, ts, j0, j1, t_cov, step_us, P, q1, q2, q3, Rpos, rej, "
     "base, snap_k, snap_v, fix_last): ticks without fixes (fix_last: but the last): mean steps, the covariance "
     "steps due, their snapshots."},
    {"snapshot", (PyCFunction)(void (*)(void))snapshot, METH_FASTCALL,
     "snapshot(m, R, w, u, fc, fb, a_prev, g_prev, w_end, alpha, P, f, Rpos): (buffer, f, Rpos), the state's floats "
     "in one bytes object (Estimator.snapshot)."},
    {"restore", (PyCFunction)(void (*)(void))restore, METH_FASTCALL,
     "restore(buffer, m, P): a snapshot's buffer back into m and P (in place); (R, w, u, fc, fb, a_prev, g_prev, "
     "w_end, alpha)."},
    {"bind", (PyCFunction)(void (*)(void))bind, METH_FASTCALL,
     "bind(Timeline, Estimator): where span() finds their attributes (their slots)."},
    {"span", (PyCFunction)(void (*)(void))span, METH_FASTCALL,
     "span(timeline, i, e, fix_last): Timeline._span's run_span call, its arguments and results in the "
     "timeline's and its estimator's slots."},
    {"inject", (PyCFunction)(void (*)(void))inject, METH_FASTCALL,
     "inject(m, dx, f): add the error estimate to the mean (m in place); (R, fb, fc, a) at the new state."},
    {"dmp_update", (PyCFunction)(void (*)(void))dmp_update, METH_FASTCALL,
     "dmp_update(P, m, w, q_m, dt, D, back, var, gate): a DMP fix's Kalman update; (d2, dx) or None."},
    {"ahead", (PyCFunction)(void (*)(void))ahead, METH_FASTCALL,
     "ahead(m, w, alpha, a, d): tip (mm) and orientation d s after the tick, to second order."},
    {"pose_ahead", (PyCFunction)(void (*)(void))pose_ahead, METH_FASTCALL,
     "pose_ahead(m, w, alpha, a, d) -> (tip, q, ypr): ahead() and its Euler angles, deg (yaw wrapped), "
     "as FilterEngine.pose computes them"},
    {"pos_update", (PyCFunction)(void (*)(void))pos_update, METH_FASTCALL,
     "pos_update(P, m, R, w, z, dt, Rm, gate, H): a stereo fix's Kalman update (H written); ((d2, dx) or None, y)."},
    {"pos_noise", (PyCFunction)(void (*)(void))pos_noise, METH_FASTCALL,
     "pos_noise(Rn, P, H, m, R, w, z, dt, a, floor): the stereo noise adapted to the post-fit residual, into Rn."},
    {"tip_sigma", (PyCFunction)(void (*)(void))tip_sigma, METH_FASTCALL,
     "tip_sigma(P, R, r, d): the published tip's per-axis 1-sigma, mm, and the attitude block's trace, rad^2."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_ekf", "The estimator's covariance step and Kalman update, compiled (see _ekf.c).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__ekf(void) { return PyModule_Create(&module); }
