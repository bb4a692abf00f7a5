/* _mast_net_pass.h: one pass of LANES samples through the sensor networks, for one vector width.

   Included by _mast_net.c once per instruction set, with VW (floats per vector), SFX(name) (the
   instance's names) and TARGET (its target attribute) defined. Activations are laid out one row per
   unit, LANES samples per row (NVEC vectors), one sample per lane. */

typedef float SFX(vf) __attribute__((vector_size(VW * sizeof(float))));
typedef int32_t SFX(vi) __attribute__((vector_size(VW * sizeof(float))));
#define VF SFX(vf)
#define VI SFX(vi)
#define NVEC (LANES / VW)

/* out[j] = sum_k W[j][k] in[k] (each in[k], out[j] one row); two rows at a time so that every load of
   in[k] feeds two rows' accumulators, all of them in registers */
TARGET static void SFX(dense)(const float *restrict w, int rows, int cols, const VF *restrict in,
                              VF *restrict out) {
    int j = 0;
    for (; j + 1 < rows; j += 2) {
        const float *wa = w + (size_t)j * cols, *wb = wa + cols;
        VF acc_a[NVEC] = {{0}}, acc_b[NVEC] = {{0}};
        for (int k = 0; k < cols; k++) {
            const VF *x = in + (size_t)k * NVEC;
            const float ua = wa[k], ub = wb[k];
            for (int v = 0; v < NVEC; v++) {
                acc_a[v] += ua * x[v];
                acc_b[v] += ub * x[v];
            }
        }
        VF *o = out + (size_t)j * NVEC;
        for (int v = 0; v < NVEC; v++) {
            o[v] = acc_a[v];
            o[NVEC + v] = acc_b[v];
        }
    }
    for (; j < rows; j++) {
        const float *wa = w + (size_t)j * cols;
        VF acc[NVEC] = {{0}};
        for (int k = 0; k < cols; k++) {
            const VF *x = in + (size_t)k * NVEC;
            const float u = wa[k];
            for (int v = 0; v < NVEC; v++) {
                acc[v] += u * x[v];
            }
        }
        VF *o = out + (size_t)j * NVEC;
        for (int v = 0; v < NVEC; v++) {
            o[v] = acc[v];
        }
    }
}

/* ReLU in place over n vectors, NaN kept (as numpy.maximum(h, 0) does): only lanes < 0 become 0 */
TARGET static void SFX(relu)(VF *restrict h, int n) {
    const VF zero = {0};
    for (int i = 0; i < n; i++) {
        const VI negative = h[i] < zero;
        h[i] = (VF)((VI)h[i] & ~negative);
    }
}

/* tanh in place over n vectors: 1 - 2 / (exp(2x) + 1), the exponential by range reduction to
   [-ln2/2, ln2/2] (k rounded to nearest by adding and taking away 1.5 * 2^23), a degree-6 Taylor
   polynomial (relative error < 2e-7) and 2^k put together in the exponent bits; 2x clamped to
   [-80, 80] (tanh is +-1 in float32 long before). Absolute error below 3e-7; no calls, no branches. */
TARGET static void SFX(tanh)(VF *restrict h, int n) {
    const float log2e = 1.44269504f, ln2_hi = 0.693145752f, ln2_lo = 1.42860677e-6f;
    const float round = 12582912.0f; /* 1.5 * 2^23 */
    const VF zero = {0}, hi = zero + 80.0f, lo = zero - 80.0f;
    for (int i = 0; i < n; i++) {
        VF t = 2.0f * h[i];
        const VI over = t > hi, under = t < lo;
        t = (VF)(((VI)t & ~(over | under)) | ((VI)hi & over) | ((VI)lo & under));
        const VF k = (t * log2e + round) - round;
        const VF r = (t - k * ln2_hi) - k * ln2_lo;
        VF p = r * (1.0f / 720.0f) + 1.0f / 120.0f;
        p = p * r + 1.0f / 24.0f;
        p = p * r + 1.0f / 6.0f;
        p = p * r + 0.5f;
        p = p * r + 1.0f;
        p = p * r + 1.0f;
        const VI bits = (__builtin_convertvector(k, VI) + 127) << 23;
        h[i] = 1.0f - 2.0f / (p * (VF)bits + 1.0f);
    }
}

/* x (c0 rows: features, then ones) -> o (5 rows: cos, sin, speed, the two range bounds) */
TARGET static void SFX(pass)(const Net *net, const float *x, float *h0, float *z, float *o) {
    const int a = net->a, r0 = net->r0, r1 = net->r1;
    SFX(dense)(net->w0, r0, net->c0, (const VF *)x, (VF *)h0);
    SFX(relu)((VF *)h0, a * NVEC);
    SFX(dense)(net->w1, r1, a, (const VF *)h0, (VF *)z);
    SFX(relu)((VF *)z, r1 * NVEC);
    memcpy(z + (size_t)r1 * LANES, h0 + (size_t)a * LANES, sizeof(float) * LANES * (size_t)(r0 - a));
    SFX(tanh)((VF *)(z + (size_t)r1 * LANES), (r0 - a) * NVEC);
    SFX(dense)(net->w2, 5, net->c2, (const VF *)z, (VF *)o);
}

#undef VF
#undef VI
#undef NVEC
