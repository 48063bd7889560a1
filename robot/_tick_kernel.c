/* The control tick's small-vector algebra in C: the resolved-rate servo's 6 x n algebra
 * (robot/servo.py: ResolvedRateServo) and the simulated arm's command and integration step
 * (robot/sim.py: SimulatedArm).
 *
 * The reference is each caller's numpy/LAPACK code path (what runs when the package is not
 * compiled); this file computes the same quantities, and tests/robot/test_tick_kernel.py holds
 * the two to 1e-12 on random and near-singular Jacobians (bit for bit for the arm's step).
 * Called from the compiled modules, one call replaces several numpy and LAPACK calls whose
 * argument handling costs more than the arithmetic on arrays this small.
 *
 *   dls(J, err, gain, damping_sq, dq_out) -> (ok, condition_number)
 *       A = J J^T (J is 6 x n, n <= 16); condition_number = sqrt(lmax / lmin) of A (inf when
 *       lmin <= 0); solves (A + damping_sq I) y = gain * err by Cholesky and writes
 *       dq_out = J^T y. ok is False (dq_out untouched) when err is not finite or the damped
 *       matrix is not positive definite.
 *   condition_number(J) -> the same condition number alone (the singularity gradient's probes).
 *   limit(J, q, dq, limits, limit_gain, max_linear, max_angular, twist_out) -> scale
 *       The servo's limits after the solve (ResolvedRateServo._joint_limits and the Cartesian
 *       caps in compute): limits is 3 x n, rows limit_gain * (upper - margin), limit_gain *
 *       (lower + margin) and v_max. Each joint moving towards a position limit is clamped, in
 *       place in dq, to the room it has left (limit_gain * q against the first two rows); then
 *       one uniform scale keeps every |dq_i| <= v_max_i, and twist_out = J dq whose linear and
 *       angular norms, scaled, stay within max_linear and max_angular. dq and twist_out are
 *       multiplied by that scale when it is below 1; it is returned.
 *   copy_finite(src, dst) -> ok
 *       dst[:] = src when both are float64 vectors of one length and every entry of src is
 *       finite; ok is False (dst untouched, and not checked) when an entry is NaN or infinite.
 *   advance(q, dq, dq_cmd, h, alpha, n)
 *       n sub-steps of h seconds of a first-order velocity lag, in place: dq += alpha *
 *       (dq_cmd - dq), then q += h * dq; alpha == 1 (no lag) sets dq = dq_cmd exactly.
 *
 * The eigenvalues: Householder reduction to tridiagonal form, then the implicit QL iteration
 * (eigenvalues only). Arrays come through the buffer protocol (any strides, float64), so the
 * build needs no numpy headers.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define ROWS 6
#define MAX_COLS 16

/* Copies a float64 buffer of the given shape (rows x cols, or a vector of *cols when rows == 0;
 * a negative *cols takes the vector's length, at most MAX_COLS, and sets it) into a dense
 * row-major array; raises and returns -1 on a wrong type or shape. */
static int read_matrix(PyObject *obj, Py_ssize_t rows, Py_ssize_t *cols, double *out,
                       const char *what) {
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_STRIDES | PyBUF_FORMAT) != 0) return -1;
    int ok = view.format != NULL && strcmp(view.format, "d") == 0;
    if (ok && rows == 0) {
        ok = view.ndim == 1 &&
             (*cols < 0 ? view.shape[0] <= MAX_COLS : view.shape[0] == *cols);
        if (ok) *cols = view.shape[0];
    } else if (ok) {
        ok = view.ndim == 2 && view.shape[0] == rows && view.shape[1] >= 1 &&
             view.shape[1] <= MAX_COLS;
        if (ok) *cols = view.shape[1];
    }
    if (!ok) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "%s: wrong shape or not float64", what);
        return -1;
    }
    const char *base = (const char *)view.buf;
    if (rows == 0) {
        for (Py_ssize_t j = 0; j < *cols; j++)
            out[j] = *(const double *)(base + j * view.strides[0]);
    } else {
        for (Py_ssize_t i = 0; i < rows; i++)
            for (Py_ssize_t j = 0; j < *cols; j++)
                out[i * *cols + j] =
                    *(const double *)(base + i * view.strides[0] + j * view.strides[1]);
    }
    PyBuffer_Release(&view);
    return 0;
}

/* Writes n doubles into a writable 1-d float64 buffer of length n. */
static int write_vector(PyObject *obj, Py_ssize_t n, const double *values, const char *what) {
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_STRIDES | PyBUF_FORMAT | PyBUF_WRITABLE) != 0)
        return -1;
    if (view.format == NULL || strcmp(view.format, "d") != 0 || view.ndim != 1 ||
        view.shape[0] != n) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "%s: expected a writable float64 vector of %zd", what, n);
        return -1;
    }
    for (Py_ssize_t j = 0; j < n; j++)
        *(double *)((char *)view.buf + j * view.strides[0]) = values[j];
    PyBuffer_Release(&view);
    return 0;
}

/* Eigenvalues of the symmetric ROWS x ROWS matrix a (row-major, destroyed) into d; 0 on
 * success, -1 if the QL iteration did not converge. */
static int symmetric_eigenvalues(double a[ROWS][ROWS], double d[ROWS]) {
    const int n = ROWS;
    double e[ROWS];
    /* Householder: for each column k, reflect a[k+1:, k] onto a multiple of the first axis. */
    for (int k = 0; k < n - 2; k++) {
        double norm2 = 0.0;
        for (int i = k + 1; i < n; i++) norm2 += a[i][k] * a[i][k];
        d[k] = a[k][k];
        if (norm2 == 0.0) {
            e[k] = 0.0;
            continue;
        }
        double x0 = a[k + 1][k];
        double alpha = x0 >= 0.0 ? -sqrt(norm2) : sqrt(norm2);
        double v[ROWS], p[ROWS];
        for (int i = k + 1; i < n; i++) v[i] = a[i][k];
        v[k + 1] -= alpha;
        double vtv = norm2 - 2.0 * alpha * x0 + alpha * alpha;
        double beta = 2.0 / vtv;
        double vp = 0.0;
        for (int i = k + 1; i < n; i++) {
            double s = 0.0;
            for (int j = k + 1; j < n; j++) s += a[i][j] * v[j];
            p[i] = beta * s;
            vp += v[i] * p[i];
        }
        double kk = vp / vtv; /* q = p - kk v; the update is A -= v q^T + q v^T */
        for (int i = k + 1; i < n; i++) p[i] -= kk * v[i];
        for (int i = k + 1; i < n; i++)
            for (int j = k + 1; j < n; j++) a[i][j] -= v[i] * p[j] + p[i] * v[j];
        e[k] = alpha;
    }
    d[n - 2] = a[n - 2][n - 2];
    e[n - 2] = a[n - 1][n - 2];
    d[n - 1] = a[n - 1][n - 1];
    e[n - 1] = 0.0;
    /* Implicit QL on the tridiagonal (d, e), e[i] between d[i] and d[i + 1]. */
    for (int l = 0; l < n; l++) {
        int iterations = 0;
        int m;
        do {
            for (m = l; m < n - 1; m++) {
                double dd = fabs(d[m]) + fabs(d[m + 1]);
                if (fabs(e[m]) + dd == dd) break;
            }
            if (m != l) {
                if (iterations++ == 60) return -1;
                double g = (d[l + 1] - d[l]) / (2.0 * e[l]);
                double r = sqrt(g * g + 1.0);
                g = d[m] - d[l] + e[l] / (g + copysign(r, g));
                double s = 1.0, c = 1.0, p = 0.0;
                int i;
                for (i = m - 1; i >= l; i--) {
                    double f = s * e[i], b = c * e[i];
                    r = sqrt(f * f + g * g); /* hypot's overflow care costs 30 ns a call */
                    e[i + 1] = r;
                    if (r == 0.0) {
                        d[i + 1] -= p;
                        e[m] = 0.0;
                        break;
                    }
                    s = f / r;
                    c = g / r;
                    g = d[i + 1] - p;
                    r = (d[i] - g) * s + 2.0 * c * b;
                    p = s * r;
                    d[i + 1] = g + p;
                    g = c * r - b;
                }
                if (r == 0.0 && i >= l) continue;
                d[l] -= p;
                e[l] = g;
                e[m] = 0.0;
            }
        } while (m != l);
    }
    return 0;
}

/* sqrt(lmax / lmin) of A = J J^T (J is 6 x n, dense row-major); inf if lmin <= 0 or no
 * convergence. */
static double condition_number(const double *J, Py_ssize_t n, double A[ROWS][ROWS]) {
    double work[ROWS][ROWS], w[ROWS];
    for (int i = 0; i < ROWS; i++)
        for (int j = 0; j <= i; j++) {
            double s = 0.0;
            for (Py_ssize_t k = 0; k < n; k++) s += J[i * n + k] * J[j * n + k];
            A[i][j] = A[j][i] = s;
        }
    memcpy(work, A, sizeof(work));
    if (symmetric_eigenvalues(work, w) != 0) return INFINITY;
    double lo = w[0], hi = w[0];
    for (int i = 1; i < ROWS; i++) {
        if (w[i] < lo) lo = w[i];
        if (w[i] > hi) hi = w[i];
    }
    return lo > 0.0 ? sqrt(hi / lo) : INFINITY;
}

static PyObject *servo_condition_number(PyObject *self, PyObject *arg) {
    (void)self;
    double J[ROWS * MAX_COLS], A[ROWS][ROWS];
    Py_ssize_t n = 0;
    if (read_matrix(arg, ROWS, &n, J, "J") != 0) return NULL;
    return PyFloat_FromDouble(condition_number(J, n, A));
}

static PyObject *servo_dls(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "dls(J, err, gain, damping_sq, dq_out)");
        return NULL;
    }
    double J[ROWS * MAX_COLS], err[ROWS];
    Py_ssize_t n = 0, six = ROWS;
    if (read_matrix(args[0], ROWS, &n, J, "J") != 0) return NULL;
    if (read_matrix(args[1], 0, &six, err, "err") != 0) return NULL;
    double gain = PyFloat_AsDouble(args[2]);
    double damping_sq = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;

    double A[ROWS][ROWS];
    double condition = condition_number(J, n, A);
    int finite = 1;
    for (int i = 0; i < ROWS; i++) finite &= isfinite(err[i]);
    /* Cholesky of A + damping_sq I (lower), then the two triangular solves. */
    double L[ROWS][ROWS], y[ROWS];
    int ok = finite;
    for (int j = 0; ok && j < ROWS; j++) {
        double s = A[j][j] + damping_sq;
        for (int k = 0; k < j; k++) s -= L[j][k] * L[j][k];
        if (!(s > 0.0)) {
            ok = 0;
            break;
        }
        L[j][j] = sqrt(s);
        for (int i = j + 1; i < ROWS; i++) {
            double t = A[i][j];
            for (int k = 0; k < j; k++) t -= L[i][k] * L[j][k];
            L[i][j] = t / L[j][j];
        }
    }
    if (ok) {
        for (int i = 0; i < ROWS; i++) {
            double s = gain * err[i];
            for (int k = 0; k < i; k++) s -= L[i][k] * y[k];
            y[i] = s / L[i][i];
        }
        for (int i = ROWS - 1; i >= 0; i--) {
            double s = y[i];
            for (int k = i + 1; k < ROWS; k++) s -= L[k][i] * y[k];
            y[i] = s / L[i][i];
        }
        double dq[MAX_COLS];
        for (Py_ssize_t k = 0; k < n; k++) {
            double s = 0.0;
            for (int i = 0; i < ROWS; i++) s += J[i * n + k] * y[i];
            dq[k] = s;
        }
        if (write_vector(args[4], n, dq, "dq_out") != 0) return NULL;
    }
    return Py_BuildValue("(Od)", ok ? Py_True : Py_False, condition);
}

static PyObject *servo_limit(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError,
                        "limit(J, q, dq, limits, limit_gain, max_linear, max_angular, twist_out)");
        return NULL;
    }
    double J[ROWS * MAX_COLS], q[MAX_COLS], dq[MAX_COLS], lim[3 * MAX_COLS], tw[ROWS];
    Py_ssize_t n = 0, n_lim = 0;
    if (read_matrix(args[0], ROWS, &n, J, "J") != 0) return NULL;
    if (read_matrix(args[1], 0, &n, q, "q") != 0) return NULL;
    if (read_matrix(args[2], 0, &n, dq, "dq") != 0) return NULL;
    if (read_matrix(args[3], 3, &n_lim, lim, "limits") != 0) return NULL;
    if (n_lim != n) {
        PyErr_SetString(PyExc_ValueError, "limits: expected 3 rows of one entry per joint");
        return NULL;
    }
    double gain = PyFloat_AsDouble(args[4]);
    double max_v = PyFloat_AsDouble(args[5]);
    double max_w = PyFloat_AsDouble(args[6]);
    if (PyErr_Occurred()) return NULL;

    /* The joint position limits per joint, then the speed limits uniformly (the same
     * operations, in the same order, as ResolvedRateServo._joint_limits). */
    double worst = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double hi_g = lim[i], lo_g = lim[n + i], v_max = lim[2 * n + i];
        double di = dq[i], ratio = 0.0;
        if (di > 0.0) {
            double room = hi_g - gain * q[i];
            if (di > room) dq[i] = di = room > 0.0 ? room : 0.0;
            ratio = di / v_max;
        } else if (di < 0.0) {
            double room = gain * q[i] - lo_g;
            if (-di > room) dq[i] = di = room > 0.0 ? -room : 0.0;
            ratio = -di / v_max;
        }
        if (ratio > worst) worst = ratio;
    }
    double scale = worst > 1.0 ? 1.0 / worst : 1.0;
    for (int i = 0; i < ROWS; i++) {
        double s = 0.0;
        for (Py_ssize_t k = 0; k < n; k++) s += J[i * n + k] * dq[k];
        tw[i] = s;
    }
    double lin = sqrt(tw[0] * tw[0] + tw[1] * tw[1] + tw[2] * tw[2]);
    double ang = sqrt(tw[3] * tw[3] + tw[4] * tw[4] + tw[5] * tw[5]);
    if (lin * scale > max_v) scale = max_v / lin;
    if (ang * scale > max_w) scale = max_w / ang;
    if (scale < 1.0) {
        for (Py_ssize_t k = 0; k < n; k++) dq[k] *= scale;
        for (int i = 0; i < ROWS; i++) tw[i] *= scale;
    }
    if (write_vector(args[2], n, dq, "dq") != 0) return NULL;
    if (write_vector(args[7], ROWS, tw, "twist_out") != 0) return NULL;
    return PyFloat_FromDouble(scale);
}

static PyObject *tick_copy_finite(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "copy_finite(src, dst)");
        return NULL;
    }
    double src[MAX_COLS];
    Py_ssize_t n = -1;
    if (read_matrix(args[0], 0, &n, src, "src") != 0) return NULL;
    int ok = 1;
    for (Py_ssize_t i = 0; i < n; i++) ok &= isfinite(src[i]);
    if (ok && write_vector(args[1], n, src, "dst") != 0) return NULL;
    return PyBool_FromLong(ok);
}

static PyObject *tick_advance(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "advance(q, dq, dq_cmd, h, alpha, n)");
        return NULL;
    }
    double h = PyFloat_AsDouble(args[3]);
    double alpha = PyFloat_AsDouble(args[4]);
    long steps = PyLong_AsLong(args[5]);
    if (PyErr_Occurred()) return NULL;
    double q[MAX_COLS], dq[MAX_COLS], cmd[MAX_COLS];
    Py_ssize_t n = -1;
    if (read_matrix(args[0], 0, &n, q, "q") != 0) return NULL;
    if (read_matrix(args[1], 0, &n, dq, "dq") != 0) return NULL;
    if (read_matrix(args[2], 0, &n, cmd, "dq_cmd") != 0) return NULL;
    for (long k = 0; k < steps; k++) {
        for (Py_ssize_t i = 0; i < n; i++) {
            dq[i] = alpha == 1.0 ? cmd[i] : dq[i] + alpha * (cmd[i] - dq[i]);
            q[i] += h * dq[i];
        }
    }
    if (write_vector(args[0], n, q, "q") != 0) return NULL;
    if (write_vector(args[1], n, dq, "dq") != 0) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"dls", (PyCFunction)(void (*)(void))servo_dls, METH_FASTCALL,
     "dls(J, err, gain, damping_sq, dq_out) -> (ok, condition_number)"},
    {"condition_number", servo_condition_number, METH_O,
     "condition_number(J) -> sqrt(lmax / lmin) of J J^T"},
    {"limit", (PyCFunction)(void (*)(void))servo_limit, METH_FASTCALL,
     "limit(J, q, dq, limits, limit_gain, max_linear, max_angular, twist_out) -> scale"},
    {"copy_finite", (PyCFunction)(void (*)(void))tick_copy_finite, METH_FASTCALL,
     "copy_finite(src, dst) -> ok"},
    {"advance", (PyCFunction)(void (*)(void))tick_advance, METH_FASTCALL,
     "advance(q, dq, dq_cmd, h, alpha, n)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "robot._tick_kernel",
    "The control tick's small-vector algebra (see robot/servo.py, robot/sim.py).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__tick_kernel(void) { return PyModule_Create(&module); }
