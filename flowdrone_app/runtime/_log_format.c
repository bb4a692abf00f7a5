/* The flight log's rows as CSV text: Python's "%.7g" % x for every value, in C.
 *
 * format_rows(rows, n_columns) -> bytes gives exactly "".join(",".join(["%.7g"] * n) % tuple(r) + "\n"
 * for r in rows).encode(): the same characters, never a different digit (tests/test_log_format.py holds
 * it to Python's formatting over ~600 000 values, ties and boundaries included).
 *
 * Two ways to the digits of one value:
 * - Python's own (PyOS_double_to_string(x, 'g', 7, 0), what "%.7g" calls: correctly rounded, half to
 *   even), used for zero, NaN, infinities, magnitudes below ~1e-15 or above 1e20 (where the power of
 *   ten needed is no longer exact), and every value the fast way cannot decide;
 * - the fast way: |x| scaled by an exact power of ten into [1e6, 1e7) with one rounding (at most half a
 *   unit in the last place, 2^-30 there), then rounded to an integer. Where the scaled value lies within
 *   2^-20 of a half (a possible tie, or too close to call) the fast way gives up and Python's decides,
 *   so the fast way only answers where the correctly rounded result is certain. About 2 values in a
 *   million take Python's way on that account.
 * The digits are then laid out as %g does: fixed notation for decimal exponents -4 .. 6, else
 * d.dddddde+XX; trailing zeros dropped, and the point with them.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define PRECISION 7
#define MAX_CHARS 32 /* "-1.234567e-308" is 14; Python's "%.7g" never exceeds this */

static const double POW10[] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8,  1e9,  1e10, 1e11,
                               1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* Python's formatting of x into out; returns the length, -1 with an exception set */
static int python_way(double x, char *out) {
    char *s = PyOS_double_to_string(x, 'g', PRECISION, 0, NULL);
    if (s == NULL) return -1;
    size_t k = strlen(s);
    if (k >= MAX_CHARS) { /* cannot happen for %.7g; refused rather than overrun */
        PyMem_Free(s);
        PyErr_SetString(PyExc_SystemError, "a formatted value longer than expected");
        return -1;
    }
    memcpy(out, s, k);
    PyMem_Free(s);
    return (int)k;
}

/* |x| * 10^p with one rounding (p in -22 .. 22: 10^|p| is exact as a double) */
static double scaled(double ax, int p) { return p >= 0 ? ax * POW10[p] : ax / POW10[-p]; }

/* The fast way: the 7 significant digits of x (> 0, finite) and its decimal exponent, or 0 when it
 * cannot decide (the caller then takes Python's way). */
static int fast_digits(double ax, long *digits, int *exp10) {
    if (!(ax >= 1e-20 && ax <= 1e20)) return 0;
    int b;
    (void)frexp(ax, &b); /* ax in [2^(b-1), 2^b) */
    /* floor(log10(ax)) or one less: log10 of [2^(b-1), 2^b) spans 0.30103 decades (corrected below) */
    int e = (int)floor((b - 1) * 0.30102999566398120);
    int p = PRECISION - 1 - e;
    if (p < -22 || p > 22) return 0;
    double y = scaled(ax, p);
    if (y < 1e6) {
        e -= 1;
        p += 1;
        if (p > 22) return 0;
        y = scaled(ax, p);
    } else if (y >= 1e7) {
        e += 1;
        p -= 1;
        if (p < -22) return 0;
        y = scaled(ax, p);
    }
    if (!(y >= 1e6 && y < 1e7)) return 0;
    double fl = floor(y), frac = y - fl; /* exact: y < 2^24 */
    if (fabs(frac - 0.5) <= 0x1p-20) return 0; /* a tie, or too close to one to call */
    long r = (long)fl + (frac > 0.5);
    if (r == 10000000L) { /* rounded up to the next power of ten */
        r = 1000000L;
        e += 1;
    }
    *digits = r;
    *exp10 = e;
    return 1;
}

/* %g's layout of 7 digits (1000000 <= digits <= 9999999) at decimal exponent e; returns the length */
static int layout(int negative, long digits, int e, char *out) {
    char d[PRECISION];
    for (int i = PRECISION - 1; i >= 0; i--) {
        d[i] = (char)('0' + digits % 10);
        digits /= 10;
    }
    int nd = PRECISION;
    while (nd > 1 && d[nd - 1] == '0') nd--; /* trailing zeros go */
    int k = 0;
    if (negative) out[k++] = '-';
    if (e >= -4 && e < PRECISION) {
        if (e < 0) {
            out[k++] = '0';
            out[k++] = '.';
            for (int i = 0; i < -e - 1; i++) out[k++] = '0';
            memcpy(out + k, d, (size_t)nd);
            k += nd;
        } else {
            int whole = e + 1; /* digits before the point */
            for (int i = 0; i < whole; i++) out[k++] = i < nd ? d[i] : '0';
            if (nd > whole) {
                out[k++] = '.';
                memcpy(out + k, d + whole, (size_t)(nd - whole));
                k += nd - whole;
            }
        }
    } else {
        out[k++] = d[0];
        if (nd > 1) {
            out[k++] = '.';
            memcpy(out + k, d + 1, (size_t)(nd - 1));
            k += nd - 1;
        }
        out[k++] = 'e';
        out[k++] = e < 0 ? '-' : '+';
        int a = e < 0 ? -e : e;
        if (a >= 100) out[k++] = (char)('0' + a / 100);
        out[k++] = (char)('0' + (a / 10) % 10);
        out[k++] = (char)('0' + a % 10);
    }
    return k;
}

static int format_value(double x, char *out) {
    long digits;
    int e;
    if (isfinite(x) && x != 0.0 && fast_digits(fabs(x), &digits, &e)) return layout(x < 0.0, digits, e, out);
    return python_way(x, out);
}

static PyObject *format_rows(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "format_rows(rows, n_columns) takes 2 arguments");
        return NULL;
    }
    Py_ssize_t ncols = PyLong_AsSsize_t(args[1]);
    if (ncols == -1 && PyErr_Occurred()) return NULL;
    if (ncols < 1) {
        PyErr_Format(PyExc_ValueError, "n_columns must be >= 1, got %zd", ncols);
        return NULL;
    }
    PyObject *rows = PySequence_Fast(args[0], "rows must be a sequence of rows");
    if (rows == NULL) return NULL;
    Py_ssize_t nrows = PySequence_Fast_GET_SIZE(rows);
    if (nrows > PY_SSIZE_T_MAX / ncols / (MAX_CHARS + 1)) {
        Py_DECREF(rows);
        return PyErr_NoMemory();
    }
    size_t cap = (size_t)nrows * (size_t)ncols * (MAX_CHARS + 1) + 1, len = 0;
    char *buf = PyMem_Malloc(cap);
    if (buf == NULL) {
        Py_DECREF(rows);
        return PyErr_NoMemory();
    }
    for (Py_ssize_t i = 0; i < nrows; i++) {
        PyObject *row = PySequence_Fast(PySequence_Fast_GET_ITEM(rows, i), "each row must be a sequence");
        if (row == NULL) goto fail;
        if (PySequence_Fast_GET_SIZE(row) != ncols) {
            /* what "%"-formatting says for a row too short or too long */
            PyErr_SetString(PyExc_TypeError, PySequence_Fast_GET_SIZE(row) < ncols
                                                 ? "not enough arguments for format string"
                                                 : "not all arguments converted during string formatting");
            Py_DECREF(row);
            goto fail;
        }
        PyObject **items = PySequence_Fast_ITEMS(row);
        for (Py_ssize_t j = 0; j < ncols; j++) {
            double x = PyFloat_AsDouble(items[j]); /* as "%g" converts: ints, bools, __float__ */
            if (x == -1.0 && PyErr_Occurred()) {
                Py_DECREF(row);
                goto fail;
            }
            int k = format_value(x, buf + len);
            if (k < 0) {
                Py_DECREF(row);
                goto fail;
            }
            len += (size_t)k;
            buf[len++] = j + 1 < ncols ? ',' : '\n';
        }
        Py_DECREF(row);
    }
    Py_DECREF(rows);
    PyObject *out = PyBytes_FromStringAndSize(buf, (Py_ssize_t)len);
    PyMem_Free(buf);
    return out;
fail:
    Py_DECREF(rows);
    PyMem_Free(buf);
    return NULL;
}

static PyObject *format_value_py(PyObject *module, PyObject *arg) {
    (void)module;
    double x = PyFloat_AsDouble(arg);
    if (x == -1.0 && PyErr_Occurred()) return NULL;
    char out[MAX_CHARS];
    int k = format_value(x, out);
    return k < 0 ? NULL : PyUnicode_FromStringAndSize(out, k);
}

static PyObject *fast_way_decides(PyObject *module, PyObject *arg) {
    (void)module;
    double x = PyFloat_AsDouble(arg);
    if (x == -1.0 && PyErr_Occurred()) return NULL;
    long digits;
    int e;
    return PyBool_FromLong(isfinite(x) && x != 0.0 && fast_digits(fabs(x), &digits, &e));
}

static PyMethodDef methods[] = {
    {"format_rows", (PyCFunction)(void (*)(void))format_rows, METH_FASTCALL,
     "format_rows(rows, n_columns) -> bytes: every value as '%.7g', comma-separated, a newline per row."},
    {"format_value", format_value_py, METH_O, "format_value(x) -> str: '%.7g' % x."},
    {"fast_way_decides", fast_way_decides, METH_O,
     "fast_way_decides(x) -> bool: whether the fast way formats x (False: Python's own formatting does)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_log_format", "The flight log's '%.7g' CSV rows, in C.", -1, methods,
    NULL,                  NULL,          NULL,                                     NULL,
};

PyMODINIT_FUNC PyInit__log_format(void) { return PyModule_Create(&module_def); }
