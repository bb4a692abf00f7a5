/* The MAST sensor networks' control-loop path in C: one call per 40 Hz tick.

   flowdrone_app.sensing._mast_net is an optional accelerator of SensorModel.world_block_stats
   (sensor_model.py), whose numpy implementation is the reference: the tests hold the two equal on
   random, out-of-range, NaN and degenerate blocks. Built by setup.py where a C compiler exists; where
   it does not, the numpy path runs (slower, same results).

   It evaluates the same three folded float32 layers as SensorModel._forward (weights from
   SensorModel._prepare: input normalization, biases, the range check and the output scaling already
   folded in), for up to LANES samples at a time, one sample per SIMD lane:

     x  = (v1..v5 [, v1^2..v5^2], 1)                 features and the row of ones
     h0 = W0 x;  rows [0, a) ReLU, rows [a, r0) tanh  (angle hidden 1 | unit | range | speed hidden)
     z  = (ReLU(W1 h0[:a]), h0[a:])                   (angle hidden 2 | unit | excess | speed hidden)
     o  = W2 z                                         (cos, sin, speed, speed-hi+excess, lo-speed+excess)

   then the air in the MAST frame speed * (cos, sin) / |(cos, sin)|, the affine map of the caller
   (the estimator's body -> world map) and the block's statistics over its newest `window` samples:
   (samples, max horizontal speed, sum x, sum y, newest x, newest y). A block in which any sample is
   not finite, outside the network's range, or gives a non-finite air velocity returns None: the
   caller then takes the full numpy path (the physical inversion fallback, the reasons).

   Pure: no state between calls, nothing kept but the network's own copy of its weights; the GIL is
   held throughout (a 25-sample block takes about 15 us). */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define LANES 32     /* samples per pass (a 40 Hz tick's 25 fit in one) */
#define N_CHANNELS 5 /* MAST elements */
#define MAX_ROWS 4096
#define CAPSULE_NAME "flowdrone_app.sensing._mast_net.Net"

#if defined(__x86_64__) || defined(__i386__)
#define HAVE_X86_DISPATCH 1 /* one build runs on any x86-64: the AVX2/FMA pass where the CPU has it */
#else
#define HAVE_X86_DISPATCH 0
#endif

typedef struct Net Net;
typedef void (*PassFn)(const Net *net, const float *x, float *h0, float *z, float *o);

struct Net {
    int r0, c0; /* W0: r0 x c0, c0 = features + 1 */
    int r1, c1; /* W1: r1 x c1, c1 = a */
    int r2, c2; /* W2: 5 x c2, c2 = r1 + (r0 - a) */
    int a;      /* the ReLU rows of layer 0 */
    int squares;
    float *w0, *w1, *w2;
    PassFn pass;       /* the instruction set's pass */
    const char *isa;   /* its name, for SensorModel.kernel */
};

/* One pass of LANES samples through the three layers, in GCC/Clang vector extensions, instantiated
   once per instruction set: 8-float vectors with AVX2 and FMA on x86-64 CPUs that have them (picked at
   run time), 4-float vectors (SSE2, NEON) everywhere. */
#define VW 4
#define SFX(name) name##_v4
#define TARGET
#include "_mast_net_pass.h"
#undef VW
#undef SFX
#undef TARGET
#if HAVE_X86_DISPATCH
#define VW 8
#define SFX(name) name##_v8
#define TARGET __attribute__((target("avx2,fma")))
#include "_mast_net_pass.h"
#undef VW
#undef SFX
#undef TARGET
#endif

static void net_free(PyObject *capsule) {
    Net *net = (Net *)PyCapsule_GetPointer(capsule, CAPSULE_NAME);
    if (net) {
        free(net->w0);
        free(net->w1);
        free(net->w2);
        free(net);
    }
}

/* A float32 (fmt 'f') or float64 ('d') C-contiguous 2-D buffer of the given shape (-1: any). */
static int get_matrix(PyObject *obj, Py_buffer *view, const char *name, char fmt, Py_ssize_t rows,
                      Py_ssize_t cols) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        return -1;
    }
    const char *f = view->format ? view->format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') {
        f++;
    }
    if (f[0] != fmt || f[1] != '\0' || view->ndim != 2 || (rows >= 0 && view->shape[0] != rows) ||
        (cols >= 0 && view->shape[1] != cols)) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous 2-D %s array%s", name,
                     fmt == 'f' ? "float32" : "float64", rows >= 0 || cols >= 0 ? " of the expected shape" : "");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static float *copy_matrix(const Py_buffer *view) {
    float *p = (float *)malloc((size_t)view->len);
    if (p) {
        memcpy(p, view->buf, (size_t)view->len);
    }
    return p;
}

/* prepare(w0, w1, w2, a, squares, portable=False) -> the network, as a capsule for block_stats;
   portable: the 4-float pass even where the CPU has AVX2 (for the tests of both passes) */
static PyObject *prepare(PyObject *self, PyObject *args) {
    PyObject *o0, *o1, *o2;
    int a, squares, portable = 0;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOip|p", &o0, &o1, &o2, &a, &squares, &portable)) {
        return NULL;
    }
    Py_buffer b0, b1, b2;
    if (get_matrix(o0, &b0, "w0", 'f', -1, -1) < 0) {
        return NULL;
    }
    if (get_matrix(o1, &b1, "w1", 'f', -1, -1) < 0) {
        PyBuffer_Release(&b0);
        return NULL;
    }
    if (get_matrix(o2, &b2, "w2", 'f', -1, -1) < 0) {
        PyBuffer_Release(&b0);
        PyBuffer_Release(&b1);
        return NULL;
    }
    PyObject *result = NULL;
    Net *net = (Net *)calloc(1, sizeof(Net));
    if (!net) {
        PyErr_NoMemory();
        goto done;
    }
    net->r0 = (int)b0.shape[0];
    net->c0 = (int)b0.shape[1];
    net->r1 = (int)b1.shape[0];
    net->c1 = (int)b1.shape[1];
    net->r2 = (int)b2.shape[0];
    net->c2 = (int)b2.shape[1];
    net->a = a;
    net->squares = squares;
    if (net->c0 != (squares ? 2 : 1) * N_CHANNELS + 1 || a < 1 || a > net->r0 || net->c1 != a ||
        net->r2 != 5 || net->c2 != net->r1 + (net->r0 - a) || net->r0 > MAX_ROWS || net->r1 > MAX_ROWS) {
        PyErr_Format(PyExc_ValueError,
                     "inconsistent layer shapes: w0 %dx%d, w1 %dx%d, w2 %dx%d with %d ReLU rows in layer 0",
                     net->r0, net->c0, net->r1, net->c1, net->r2, net->c2, a);
        free(net);
        goto done;
    }
    net->w0 = copy_matrix(&b0);
    net->w1 = copy_matrix(&b1);
    net->w2 = copy_matrix(&b2);
    if (!net->w0 || !net->w1 || !net->w2) {
        free(net->w0);
        free(net->w1);
        free(net->w2);
        free(net);
        PyErr_NoMemory();
        goto done;
    }
    net->pass = pass_v4;
    net->isa = "c-sse2";
#if HAVE_X86_DISPATCH
    if (!portable && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
        net->pass = pass_v8;
        net->isa = "c-avx2";
    }
#elif defined(__aarch64__)
    net->isa = "c-neon";
#else
    net->isa = "c";
#endif
    result = PyCapsule_New(net, CAPSULE_NAME, net_free);
    if (!result) {
        free(net->w0);
        free(net->w1);
        free(net->w2);
        free(net);
    }
done:
    PyBuffer_Release(&b0);
    PyBuffer_Release(&b1);
    PyBuffer_Release(&b2);
    return result;
}

/* block_stats(net, volts, r00, r01, c0, r10, r11, c1, window)
   volts: (n, 5) float64, any strides. The affine map (x, y) -> (r00 x + r01 y + c0, r10 x + r11 y + c1).
   -> (samples, top, sum_x, sum_y, newest_x, newest_y) over the newest min(n, window) samples, or None */
static PyObject *block_stats(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 9) {
        PyErr_Format(PyExc_TypeError, "block_stats takes 9 arguments, got %zd", nargs);
        return NULL;
    }
    Net *net = (Net *)PyCapsule_GetPointer(args[0], CAPSULE_NAME);
    if (!net) {
        return NULL;
    }
    double aff[6];
    for (int i = 0; i < 6; i++) {
        aff[i] = PyFloat_AsDouble(args[2 + i]);
    }
    const long window = PyLong_AsLong(args[8]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (window < 1) {
        PyErr_SetString(PyExc_ValueError, "window must be >= 1");
        return NULL;
    }
    Py_buffer vb; /* any strides (a column slice of a recording, a transposed view) */
    if (PyObject_GetBuffer(args[1], &vb, PyBUF_STRIDES | PyBUF_FORMAT) < 0) {
        return NULL;
    }
    const char *vf = vb.format ? vb.format : "B";
    vf += (vf[0] == '<' || vf[0] == '=' || vf[0] == '@');
    if (vf[0] != 'd' || vf[1] != '\0' || vb.ndim != 2 || vb.shape[1] != N_CHANNELS) {
        PyErr_Format(PyExc_ValueError, "volts must be a 2-D float64 array of shape (n, %d)", N_CHANNELS);
        PyBuffer_Release(&vb);
        return NULL;
    }
    const Py_ssize_t n = vb.shape[0], stride_s = vb.strides[0], stride_c = vb.strides[1];
#define VOLT(i, c) (*(const double *)((const char *)vb.buf + (i) * stride_s + (c) * stride_c))
    const Py_ssize_t first = n > window ? n - window : 0;

    const int n_feat = net->c0, r0 = net->r0, c2 = net->c2;
    /* rows of LANES floats (128 bytes): every row starts aligned for the widest vectors */
    float *scratch = (float *)aligned_alloc(64, sizeof(float) * LANES * (size_t)(n_feat + r0 + c2 + 5));
    if (!scratch) {
        PyBuffer_Release(&vb);
        return PyErr_NoMemory();
    }
    float *x = scratch, *h0 = x + (size_t)LANES * n_feat, *z = h0 + (size_t)LANES * r0;
    float *o = z + (size_t)LANES * c2;

    int ok = n > 0;
    for (Py_ssize_t i = 0; i < n && ok; i++) {
        for (int c = 0; c < N_CHANNELS; c++) {
            ok &= isfinite(VOLT(i, c)) != 0;
        }
    }
    double top = 0.0, sx = 0.0, sy = 0.0, lx = 0.0, ly = 0.0;
    for (Py_ssize_t s0 = 0; s0 < n && ok; s0 += LANES) {
        const int m = (int)(n - s0 < LANES ? n - s0 : LANES);
        memset(x, 0, sizeof(float) * LANES * (size_t)n_feat);
        for (int s = 0; s < m; s++) {
            for (int c = 0; c < N_CHANNELS; c++) {
                const float v = (float)VOLT(s0 + s, c);
                x[c * LANES + s] = v;
                if (net->squares) {
                    x[(N_CHANNELS + c) * LANES + s] = v * v;
                }
            }
        }
        for (int s = 0; s < LANES; s++) {
            x[(n_feat - 1) * LANES + s] = 1.0f;
        }
        net->pass(net, x, h0, z, o);
        for (int s = 0; s < m; s++) {
            const float cs = o[s], sn = o[LANES + s], spd = o[2 * LANES + s];
            if (!(o[3 * LANES + s] <= 0.0f && o[4 * LANES + s] <= 0.0f)) { /* NaN fails too */
                ok = 0;
                break;
            }
            const float scale = spd / sqrtf(cs * cs + sn * sn); /* |(cos, sin)| is about 1: no overflow */
            const double ax = (double)(cs * scale), ay = (double)(sn * scale);
            if (!(isfinite(ax) && isfinite(ay))) {
                ok = 0;
                break;
            }
            if (s0 + s < first) {
                continue;
            }
            lx = aff[0] * ax + aff[1] * ay + aff[2];
            ly = aff[3] * ax + aff[4] * ay + aff[5];
            const double speed = sqrt(lx * lx + ly * ly);
            top = speed > top ? speed : top;
            sx += lx;
            sy += ly;
        }
    }
#undef VOLT
    free(scratch);
    PyBuffer_Release(&vb);
    if (!ok || !(isfinite(top) && isfinite(sx) && isfinite(sy))) {
        Py_RETURN_NONE;
    }
    return Py_BuildValue("(nddddd)", n - first, top, sx, sy, lx, ly);
}

/* isa(net) -> the instruction set its passes run on ("c-avx2", "c-sse2", "c-neon", "c") */
static PyObject *isa(PyObject *self, PyObject *capsule) {
    (void)self;
    Net *net = (Net *)PyCapsule_GetPointer(capsule, CAPSULE_NAME);
    return net ? PyUnicode_FromString(net->isa) : NULL;
}

static PyMethodDef methods[] = {
    {"isa", isa, METH_O, "isa(net) -> the instruction set the network's passes run on"},
    {"prepare", prepare, METH_VARARGS,
     "prepare(w0, w1, w2, a, squares, portable=False) -> the network (float32 C-contiguous layers), "
     "for block_stats; portable: the 4-float pass even where the CPU has AVX2"},
    {"block_stats", (PyCFunction)(void (*)(void))block_stats, METH_FASTCALL,
     "block_stats(net, volts, r00, r01, c0, r10, r11, c1, window) -> (samples, top, sum_x, sum_y, "
     "newest_x, newest_y) of the affine-mapped air over the newest `window` samples, or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_mast_net",
    .m_doc = "The MAST sensor networks' control-loop path (see _mast_net.c).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__mast_net(void) { return PyModule_Create(&module); }
