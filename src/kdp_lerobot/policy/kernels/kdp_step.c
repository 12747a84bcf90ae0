/* One call of the KDP denoiser on a few action tokens, in plain C, single-threaded.
 *
 * Why: at 8 tokens per observation every op of the Transformer is tiny, and in eager PyTorch each
 * op costs its dispatch overhead (~5-10 us on a small CPU) rather than its arithmetic; a denoising
 * loop makes ~100 such calls per decision. This file computes the same function as
 * kdp_lerobot.policy.fast_inference.FastDenoiser.step (the tests check it) in one C call with no
 * per-op overhead, and runs only the experts each token chose (true top-k per token).
 *
 * Layouts are the ones FastWeights / DecisionContext already hold (row-major, float32):
 *   linear weights transposed to [in, out]; expert weights stacked w1 [N, d, hid], w2 [N, hid, d];
 *   cross-attention keys with the query projection folded in, column m*nh + h (m = 0: time token).
 * The Python side (native.py) builds the pointer tables below once per decision.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

enum { ACT_SILU = 0, ACT_GELU = 1, ACT_RELU = 2 };

/* dims: B, H, A, d, nh, M, L, N, top_k, hid, causal, act, moe (13 int64). */
enum { D_B, D_H, D_A, D_D, D_NH, D_M, D_L, D_N, D_K, D_HID, D_CAUSAL, D_ACT, D_MOE, D_COUNT };

/* Global pointers, then per layer. */
enum { G_IN_T, G_X_BIAS, G_LNF_W, G_LNF_B, G_HEAD_T, G_HEAD_B, G_COUNT };
enum {
    P_LN1_W, P_LN1_B, P_QKV_T, P_QKV_B, P_SO_T, P_SO_B, P_LN2_W, P_LN2_B,
    P_KEYS, P_KEY_BIAS, P_VALUES, P_LN3_W, P_LN3_B,
    P_ROUTER_T, P_W1, P_B1, P_W2, P_B2, /* dense FFN: W1 = fc1_t [d, hid], B1, W2 = fc2_t [hid, d], B2 */
    P_COUNT
};
/* Per step and layer: the time token's folded key columns [d, nh], key bias [nh], values [nh, d]. */
enum { T_KEYS, T_KEY_BIAS, T_VALUES, T_COUNT };

#define NB 64 /* output columns per register block */
#define RB 4  /* rows per register block */

/* acc[rb][NB] += x[rb rows, K] @ W[K, n0:n0+NB]; inlined per constant rb so that the compiler keeps
 * acc in vector registers (the hot loop of every matmul here). */
static inline __attribute__((always_inline)) void block(const int rb, float acc[RB][NB], const float *restrict x,
                                                        int64_t K, const float *restrict W, int64_t N) {
    for (int64_t k = 0; k < K; k++) {
        const float *restrict w = W + k * N;
        for (int i = 0; i < rb; i++) {
            const float a = x[i * K + k];
            for (int j = 0; j < NB; j++) acc[i][j] += a * w[j];
        }
    }
}

/* out[R, N] = (accumulate ? out : 0) + (bias ? bias : 0) + x[R, K] @ W[K, N] */
static void linear(const float *restrict x, int64_t R, int64_t K, const float *restrict W, int64_t N,
                   const float *restrict bias, float *restrict out, int accumulate) {
    for (int64_t n0 = 0; n0 < N; n0 += NB) {
        const int64_t nb = N - n0 < NB ? N - n0 : NB;
        for (int64_t r0 = 0; r0 < R; r0 += RB) {
            const int64_t rb = R - r0 < RB ? R - r0 : RB;
            float acc[RB][NB];
            for (int64_t i = 0; i < rb; i++)
                for (int64_t j = 0; j < nb; j++)
                    acc[i][j] = (accumulate ? out[(r0 + i) * N + n0 + j] : 0.0f) + (bias ? bias[n0 + j] : 0.0f);
            const float *xr = x + r0 * K;
            if (nb == NB) {
                switch (rb) {
                    case 4: block(4, acc, xr, K, W + n0, N); break;
                    case 3: block(3, acc, xr, K, W + n0, N); break;
                    case 2: block(2, acc, xr, K, W + n0, N); break;
                    default: block(1, acc, xr, K, W + n0, N); break;
                }
            } else { /* narrow outputs (router logits, action head) */
                for (int64_t k = 0; k < K; k++) {
                    const float *restrict w = W + k * N + n0;
                    for (int64_t i = 0; i < rb; i++) {
                        const float a = xr[i * K + k];
                        for (int64_t j = 0; j < nb; j++) acc[i][j] += a * w[j];
                    }
                }
            }
            for (int64_t i = 0; i < rb; i++) memcpy(out + (r0 + i) * N + n0, acc[i], (size_t)nb * sizeof(float));
        }
    }
}

/* y[R, d] = LayerNorm(x) (biased variance, eps 1e-5 as torch.nn.LayerNorm) */
static void layer_norm(const float *restrict x, int64_t R, int64_t d, const float *restrict w,
                       const float *restrict b, float *restrict y) {
    for (int64_t r = 0; r < R; r++) {
        const float *xr = x + r * d;
        float *yr = y + r * d;
        float mean = 0.0f, var = 0.0f;
        for (int64_t j = 0; j < d; j++) mean += xr[j];
        mean /= (float)d;
        for (int64_t j = 0; j < d; j++) {
            const float c = xr[j] - mean;
            var += c * c;
        }
        const float inv = 1.0f / sqrtf(var / (float)d + 1e-5f);
        for (int64_t j = 0; j < d; j++) yr[j] = (xr[j] - mean) * inv * w[j] + b[j];
    }
}

/* exp(x) by range reduction and a degree-6 polynomial (Cephes expf, ~1 ulp) on 16 floats at once,
 * with GCC/Clang vector extensions: libm's expf is scalar and the auto-vectorizer does not turn the
 * bit-level 2^n into vector code. The compiler lowers the 64-byte vectors to what the CPU has. */
#if defined(__has_builtin)
#if __has_builtin(__builtin_convertvector)
#define KDP_VECTOR_EXP 1
#endif
#endif

#ifdef KDP_VECTOR_EXP
typedef float v16f __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));

static inline v16f select_v16(v16i mask, v16f a, v16f b) { /* mask ? a : b, per lane */
    return (v16f)(((v16i)a & mask) | ((v16i)b & ~mask));
}

static inline v16f exp_v16(v16f x) {
    const v16f lo = (v16f){0} - 87.0f, hi = (v16f){0} + 88.0f;
    x = select_v16(x < lo, lo, x);
    x = select_v16(x > hi, hi, x);
    const v16f t = x * 1.44269504088896341f + 0.5f;
    v16i ni = __builtin_convertvector(t, v16i); /* truncation; floor for t < 0: */
    ni -= (v16i)(__builtin_convertvector(ni, v16f) > t) & 1;
    const v16f n = __builtin_convertvector(ni, v16f);
    const v16f r = x - n * 0.693359375f + n * 2.12194440e-4f;
    v16f p = r * 1.9875691500e-4f + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    return p * (v16f)((ni + 127) << 23); /* times 2^n */
}
#endif /* KDP_VECTOR_EXP; without it (old compilers) SiLU uses libm's scalar expf */

static void silu(float *h, int64_t n) {
    int64_t i = 0;
#ifdef KDP_VECTOR_EXP
    for (; i + 16 <= n; i += 16) {
        v16f v;
        memcpy(&v, h + i, sizeof v);
        v = v / (1.0f + exp_v16(-v));
        memcpy(h + i, &v, sizeof v);
    }
#endif
    for (; i < n; i++) h[i] = h[i] / (1.0f + expf(-h[i]));
}

static void activation(float *restrict h, int64_t n, int64_t act) {
    if (act == ACT_SILU) {
        silu(h, n);
    } else if (act == ACT_GELU) { /* exact (erf) GELU, torch's default */
        for (int64_t i = 0; i < n; i++) h[i] = 0.5f * h[i] * (1.0f + erff(h[i] * 0.70710678118654752f));
    } else {
        for (int64_t i = 0; i < n; i++) h[i] = h[i] > 0.0f ? h[i] : 0.0f;
    }
}

static void softmax_inplace(float *v, int64_t n, int64_t stride) {
    float mx = v[0];
    for (int64_t i = 1; i < n; i++) mx = v[i * stride] > mx ? v[i * stride] : mx;
    float s = 0.0f;
    for (int64_t i = 0; i < n; i++) {
        v[i * stride] = expf(v[i * stride] - mx);
        s += v[i * stride];
    }
    for (int64_t i = 0; i < n; i++) v[i * stride] /= s;
}

/* Scratch floats kdp_step needs for these dims (the caller allocates them). */
int64_t kdp_workspace_floats(const int64_t *dims) {
    const int64_t R = dims[D_B] * dims[D_H], d = dims[D_D], hid = dims[D_HID];
    const int64_t MN = dims[D_M] * dims[D_NH], N = dims[D_N], k = dims[D_K];
    /* x, y, att, gathered rows, expert output: R*d each; qkv 3*R*d; hidden R*hid; scores R*MN and
       the self-attention row H; router logits R*N; top-k weights R*k; ints stored in floats' place:
       top-k index R*k, rows per expert N*R, count per expert N. */
    return 8 * R * d + R * hid + R * MN + dims[D_H] + R * N + 2 * R * k + N * R + N + R * dims[D_A];
}

/* sample [B*H, A] -> pred [B*H, A]. wptr: G_COUNT global + L * P_COUNT per-layer pointers; tptr: this
 * step's L * T_COUNT time-token pointers. wsum/ssum: NULL, or L pointers to [B*H, N] sums to which
 * each token's top-k weights / selection counts are added (routing capture). Returns 0. */
int kdp_step(const int64_t *dims, const float *const *wptr, const float *const *tptr, const float *sample,
             float *pred, float *work, float *const *wsum, float *const *ssum) {
    const int64_t B = dims[D_B], H = dims[D_H], A = dims[D_A], d = dims[D_D], nh = dims[D_NH];
    const int64_t M = dims[D_M], L = dims[D_L], N = dims[D_N], top_k = dims[D_K], hid = dims[D_HID];
    const int64_t causal = dims[D_CAUSAL], act = dims[D_ACT], moe = dims[D_MOE];
    const int64_t R = B * H, MN = M * nh, dh = d / nh;
    const float scale = 1.0f / sqrtf((float)dh);

    float *x = work, *y = x + R * d, *att = y + R * d, *rows = att + R * d, *eout = rows + R * d;
    float *qkv = eout + R * d, *hbuf = qkv + 3 * R * d, *scores = hbuf + R * hid, *srow = scores + R * MN;
    float *logits = srow + H, *gate = logits + R * N;
    int32_t *topi = (int32_t *)(gate + R * top_k), *members = topi + R * top_k, *count = members + N * R;

    /* Action tokens: input embedding + (input bias + position embedding). */
    memcpy(x, wptr[G_X_BIAS], (size_t)(R * d) * sizeof(float));
    linear(sample, R, A, wptr[G_IN_T], d, NULL, x, 1);

    for (int64_t l = 0; l < L; l++) {
        const float *const *p = wptr + G_COUNT + l * P_COUNT;
        const float *const *tp = tptr + l * T_COUNT;

        /* Causal self-attention over the H action tokens of each sample. */
        layer_norm(x, R, d, p[P_LN1_W], p[P_LN1_B], y);
        linear(y, R, d, p[P_QKV_T], 3 * d, p[P_QKV_B], qkv, 0);
        for (int64_t b = 0; b < B; b++) {
            for (int64_t h = 0; h < nh; h++) {
                for (int64_t t = 0; t < H; t++) {
                    const float *q = qkv + (b * H + t) * 3 * d + h * dh;
                    const int64_t n_keys = causal ? t + 1 : H;
                    for (int64_t u = 0; u < n_keys; u++) {
                        const float *kk = qkv + (b * H + u) * 3 * d + d + h * dh;
                        float s = 0.0f;
                        for (int64_t j = 0; j < dh; j++) s += q[j] * kk[j];
                        srow[u] = s * scale;
                    }
                    softmax_inplace(srow, n_keys, 1);
                    float *o = att + (b * H + t) * d + h * dh;
                    for (int64_t j = 0; j < dh; j++) o[j] = 0.0f;
                    for (int64_t u = 0; u < n_keys; u++) {
                        const float *v = qkv + (b * H + u) * 3 * d + 2 * d + h * dh;
                        for (int64_t j = 0; j < dh; j++) o[j] += srow[u] * v[j];
                    }
                }
            }
        }
        linear(att, R, d, p[P_SO_T], d, p[P_SO_B], x, 1);

        /* Cross-attention to [time token, observation tokens] with folded keys/values. */
        layer_norm(x, R, d, p[P_LN2_W], p[P_LN2_B], y);
        for (int64_t b = 0; b < B; b++) {
            const float *keys = p[P_KEYS] + b * d * MN, *kbias = p[P_KEY_BIAS] + b * MN;
            const float *values = p[P_VALUES] + b * MN * d;
            for (int64_t t = 0; t < H; t++) {
                const float *yr = y + (b * H + t) * d;
                float *sc = scores + (b * H + t) * MN;
                for (int64_t c = 0; c < nh; c++) sc[c] = tp[T_KEY_BIAS][c];
                for (int64_t c = nh; c < MN; c++) sc[c] = kbias[c];
                for (int64_t kk = 0; kk < d; kk++) {
                    const float a = yr[kk];
                    const float *tk = tp[T_KEYS] + kk * nh, *ok = keys + kk * MN;
                    for (int64_t c = 0; c < nh; c++) sc[c] += a * tk[c];
                    for (int64_t c = nh; c < MN; c++) sc[c] += a * ok[c];
                }
                for (int64_t h = 0; h < nh; h++) softmax_inplace(sc + h, M, nh); /* over memory tokens */
                float *xr = x + (b * H + t) * d;
                for (int64_t c = 0; c < MN; c++) {
                    const float pc = sc[c];
                    const float *v = c < nh ? tp[T_VALUES] + c * d : values + c * d;
                    for (int64_t j = 0; j < d; j++) xr[j] += pc * v[j];
                }
            }
        }

        /* Feed-forward. */
        layer_norm(x, R, d, p[P_LN3_W], p[P_LN3_B], y);
        if (!moe) {
            linear(y, R, d, p[P_W1], hid, p[P_B1], hbuf, 0);
            activation(hbuf, R * hid, act);
            linear(hbuf, R, hid, p[P_W2], d, p[P_B2], x, 1);
            continue;
        }
        /* Router: top-k logits, softmax over them (= renormalized top-k probabilities). */
        linear(y, R, d, p[P_ROUTER_T], N, NULL, logits, 0);
        for (int64_t e = 0; e < N; e++) count[e] = 0;
        for (int64_t r = 0; r < R; r++) {
            const float *lg = logits + r * N;
            int32_t *ti = topi + r * top_k;
            float *g = gate + r * top_k;
            for (int64_t s = 0; s < top_k; s++) { /* selection, largest first, lowest index on ties */
                int32_t best = -1;
                for (int32_t e = 0; e < N; e++) {
                    int taken = 0;
                    for (int64_t q = 0; q < s; q++) taken |= ti[q] == e;
                    if (!taken && (best < 0 || lg[e] > lg[best])) best = e;
                }
                ti[s] = best;
                g[s] = lg[best];
            }
            softmax_inplace(g, top_k, 1);
            for (int64_t s = 0; s < top_k; s++) {
                const int32_t e = ti[s];
                members[e * R + count[e]++] = (int32_t)(r * top_k + s);
                if (wsum) {
                    wsum[l][r * N + e] += g[s];
                    ssum[l][r * N + e] += 1.0f;
                }
            }
        }
        /* Each expert runs once, on exactly the tokens that chose it. */
        for (int64_t e = 0; e < N; e++) {
            const int64_t c = count[e];
            if (!c) continue;
            for (int64_t i = 0; i < c; i++)
                memcpy(rows + i * d, y + (members[e * R + i] / top_k) * d, (size_t)d * sizeof(float));
            linear(rows, c, d, p[P_W1] + e * d * hid, hid, p[P_B1] + e * hid, hbuf, 0);
            activation(hbuf, c * hid, act);
            linear(hbuf, c, hid, p[P_W2] + e * hid * d, d, p[P_B2] + e * d, eout, 0);
            for (int64_t i = 0; i < c; i++) {
                const int32_t slot = members[e * R + i];
                const float g = gate[slot];
                float *xr = x + (slot / top_k) * d;
                const float *er = eout + i * d;
                for (int64_t j = 0; j < d; j++) xr[j] += g * er[j];
            }
        }
    }
    layer_norm(x, R, d, wptr[G_LNF_W], wptr[G_LNF_B], y);
    linear(y, R, d, wptr[G_HEAD_T], A, wptr[G_HEAD_B], pred, 0);
    return 0;
}

/* Per-step update coefficients, as kdp_lerobot.policy.sampling.StepCoefficients holds them. */
enum { C_SQRT_ONE_MINUS_ABAR, C_SQRT_ABAR, C_X0, C_X, C_EPS, C_SIGMA, C_CLIP, C_PRED_SAMPLE, C_COUNT };

/* The whole reverse-diffusion loop of one decision: steps x [denoiser call, scheduler update], as
 * kdp_lerobot.policy.sampling.scheduler_step computes it. sample [B*H*A] is updated in place.
 * tptr_steps[i]: step i's time-token table (see kdp_step); coef: n_steps * C_COUNT floats (C_CLIP < 0:
 * no clipping; C_PRED_SAMPLE != 0: the model predicts x0, not the noise); noise[i]: the step's noise
 * draw, or NULL where the scheduler draws none. */
int kdp_sample(const int64_t *dims, const float *const *wptr, const float *const *const *tptr_steps, int64_t n_steps,
               const float *coef, const float *const *noise, float *sample, float *work, float *const *wsum,
               float *const *ssum) {
    const int64_t n = dims[D_B] * dims[D_H] * dims[D_A];
    float *pred = work + kdp_workspace_floats(dims) - n;
    for (int64_t i = 0; i < n_steps; i++) {
        const float *c = coef + i * C_COUNT;
        kdp_step(dims, wptr, tptr_steps[i], sample, pred, work, wsum, ssum);
        for (int64_t j = 0; j < n; j++) {
            float x0, eps;
            if (c[C_PRED_SAMPLE] == 0.0f) {
                eps = pred[j];
                x0 = (sample[j] + (-c[C_SQRT_ONE_MINUS_ABAR]) * eps) / c[C_SQRT_ABAR];
            } else {
                x0 = pred[j];
                eps = c[C_EPS] != 0.0f ? (sample[j] - c[C_SQRT_ABAR] * x0) / c[C_SQRT_ONE_MINUS_ABAR] : 0.0f;
            }
            if (c[C_CLIP] >= 0.0f) x0 = x0 < -c[C_CLIP] ? -c[C_CLIP] : (x0 > c[C_CLIP] ? c[C_CLIP] : x0);
            float out = x0 * c[C_X0];
            if (c[C_X] != 0.0f) out += c[C_X] * sample[j];
            if (c[C_EPS] != 0.0f) out += c[C_EPS] * eps;
            if (noise[i]) out += c[C_SIGMA] * noise[i][j];
            sample[j] = out;
        }
    }
    return 0;
}

/* Per layer for kdp_prepare: the cross-attention projections and the decision's buffers to fill. */
enum { F_KV_T, F_KV_B, F_Q_W, F_Q_B, F_OUT_T, F_OUT_B, F_KEYS, F_KEY_BIAS, F_VALUES, F_COUNT };

/* Once per decision: the observation memory tokens' cross-attention keys and values with the query
 * and output projections folded in (see fast_inference.FastDenoiser._fold), written into each
 * layer's keys [B, d, M*nh] / key bias [B, M*nh] / values [B, M*nh, d] at columns m*nh + h, m >= 1.
 * tokens: [B * (M - 1), d]; scratch: 3 * d floats. */
int kdp_prepare(const int64_t *dims, const float *const *ptr, const float *tokens, float *scratch) {
    const int64_t B = dims[D_B], d = dims[D_D], nh = dims[D_NH], M = dims[D_M], L = dims[D_L];
    const int64_t MN = M * nh, dh = d / nh;
    const float scale = 1.0f / sqrtf((float)dh);
    for (int64_t l = 0; l < L; l++) {
        const float *const *p = ptr + l * F_COUNT;
        float *keys = (float *)p[F_KEYS], *kbias = (float *)p[F_KEY_BIAS], *values = (float *)p[F_VALUES];
        for (int64_t b = 0; b < B; b++) {
            for (int64_t m = 1; m < M; m++) {
                linear(tokens + (b * (M - 1) + m - 1) * d, 1, d, p[F_KV_T], 2 * d, p[F_KV_B], scratch, 0);
                const float *k = scratch, *v = scratch + d;
                for (int64_t h = 0; h < nh; h++) {
                    const int64_t c = m * nh + h;
                    /* key column: scale * W_q,h^T k_h (rows h*dh.. of W_q [out, in]); bias: scale * b_q,h . k_h */
                    float kb = 0.0f, *kc = scratch + 2 * d;
                    for (int64_t kk = 0; kk < d; kk++) kc[kk] = 0.0f;
                    for (int64_t j = 0; j < dh; j++) {
                        const float kj = k[h * dh + j] * scale;
                        const float *wq = p[F_Q_W] + (h * dh + j) * d;
                        for (int64_t kk = 0; kk < d; kk++) kc[kk] += kj * wq[kk];
                        kb += p[F_Q_B][h * dh + j] * kj;
                    }
                    for (int64_t kk = 0; kk < d; kk++) keys[(b * d + kk) * MN + c] = kc[kk];
                    kbias[b * MN + c] = kb;
                    /* value row: W_o,h v_h + b_o / nh (rows h*dh.. of W_o^T [in, out]) */
                    float *vr = values + (b * MN + c) * d;
                    for (int64_t j = 0; j < d; j++) vr[j] = p[F_OUT_B][j] / (float)nh;
                    for (int64_t j = 0; j < dh; j++) {
                        const float vj = v[h * dh + j];
                        const float *wo = p[F_OUT_T] + (h * dh + j) * d;
                        for (int64_t jj = 0; jj < d; jj++) vr[jj] += vj * wo[jj];
                    }
                }
            }
        }
    }
    return 0;
}
