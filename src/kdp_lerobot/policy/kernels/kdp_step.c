/* The KDP denoiser's eval-mode function and the reverse process of one decision, in plain C,
 * single-threaded.
 *
 * Why: at 8 action tokens per observation every op of the Transformer is tiny, and in eager PyTorch
 * each op costs its dispatch overhead (~5-10 us on a small CPU) rather than its arithmetic; a
 * denoising loop makes ~100 such calls per decision. kdp_sample runs a whole decision in one call
 * with no per-op overhead, and the MoE runs only the experts each token chose (true top-k per token).
 * It computes kdp_lerobot.policy.denoiser.KDPDenoiser.denoise (tests compare it with the module).
 *
 * The layout is not defined here: kdp_lerobot.policy.native generates the enums D_* (dims), G_*
 * (global weights), L_* (per-layer weights), C_* (per-step coefficients), ACT_* (activations) and
 * KDP_LAYOUT (their names, reported by kdp_layout()) from its Python table and prepends them to this
 * file at build time; nothing here depends on the order of the entries, only on their names.
 * Weights are the module's parameters, row-major float32, linear weights transposed to [in, out],
 * expert weights stacked w1 [N, d, hid], w2 [N, hid, d] as SparseMoE stores them.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#ifndef KDP_LAYOUT
#error "built without the generated layout (kdp_lerobot.policy.native.layout_header)"
#endif

const char *kdp_layout(void) { return KDP_LAYOUT; }

/* A register block: RB rows x NB columns of accumulators (16 AVX-512 registers; with AVX2 the
 * compiler spills part of them). RB = 8 covers a decision's 8 action tokens, so each weight is read
 * once per matmul and feeds 8 FMAs. */
#define NB 32 /* output columns per register block */
#define RB 8  /* rows per register block */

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
                    case 8: block(8, acc, xr, K, W + n0, N); break;
                    case 7: block(7, acc, xr, K, W + n0, N); break;
                    case 6: block(6, acc, xr, K, W + n0, N); break;
                    case 5: block(5, acc, xr, K, W + n0, N); break;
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

/* Workspace floats for these dims (the caller allocates them; ints are stored in floats' place). */
int64_t kdp_workspace_floats(const int64_t *dims) {
    const int64_t R = dims[D_B] * dims[D_H], d = dims[D_D], M = dims[D_M];
    const int64_t hid = dims[D_HID] > dims[D_SHID] ? dims[D_HID] : dims[D_SHID]; /* experts' or shared */
    const int64_t N = dims[D_N], k = dims[D_K], L = dims[D_L];
    const int64_t srow = dims[D_H] > M ? dims[D_H] : M;
    /* x, y, q, att, gathered rows, expert output: R*d each; qkv 3*R*d; hidden R*hid (the wider of
       a routed and the shared expert); score row; router logits R*N; top-k weights and indices
       2*R*k; members N*R; counts N; prediction R*A; memory keys/values of the observation tokens
       L*B*(M-1)*2d and of one time token L*2d (kdp_denoise's). */
    return 9 * R * d + R * hid + srow + R * N + 2 * R * k + N * R + N + R * dims[D_A] +
           L * dims[D_B] * (M - 1) * 2 * d + L * 2 * d;
}

/* Pointers into the workspace (same order as kdp_workspace_floats counts them). */
typedef struct {
    float *x, *y, *q, *att, *rows, *eout, *qkv, *hbuf, *srow, *logits, *gate, *pred, *okv, *tkv_buf;
    int32_t *topi, *members, *count;
    const float *tkv;   /* this step's time-token keys/values: layer l's [2d] at tkv + l * tkv_stride */
    int64_t tkv_stride;
    const float *scene; /* the caller's scene logits [L, B, N] (ROUTE_SCENE, ROUTE_TOKEN_SCENE), else NULL */
} Work;

static Work carve(const int64_t *dims, float *w) {
    const int64_t R = dims[D_B] * dims[D_H], d = dims[D_D], M = dims[D_M];
    const int64_t hid = dims[D_HID] > dims[D_SHID] ? dims[D_HID] : dims[D_SHID];
    const int64_t N = dims[D_N], k = dims[D_K], L = dims[D_L];
    const int64_t srow = dims[D_H] > M ? dims[D_H] : M;
    Work s;
    s.x = w; s.y = s.x + R * d; s.q = s.y + R * d; s.att = s.q + R * d; s.rows = s.att + R * d;
    s.eout = s.rows + R * d; s.qkv = s.eout + R * d; s.hbuf = s.qkv + 3 * R * d; s.srow = s.hbuf + R * hid;
    s.logits = s.srow + srow; s.gate = s.logits + R * N; s.pred = s.gate + R * k;
    s.okv = s.pred + R * dims[D_A]; s.tkv_buf = s.okv + L * dims[D_B] * (M - 1) * 2 * d;
    s.topi = (int32_t *)(s.tkv_buf + L * 2 * d); s.members = s.topi + R * k; s.count = s.members + N * R;
    s.scene = NULL;
    s.tkv = s.tkv_buf;
    s.tkv_stride = 2 * d;
    return s;
}

/* Cross-attention keys/values of the observation tokens [B * (M-1), d], per layer (once per decision). */
static void observation_memory(const int64_t *dims, const float *const *w, const float *obs_tok, Work *s) {
    const int64_t rows = dims[D_B] * (dims[D_M] - 1), d = dims[D_D];
    for (int64_t l = 0; l < dims[D_L]; l++) {
        const float *const *p = w + G_COUNT + l * L_COUNT;
        linear(obs_tok, rows, d, p[L_KV_T], 2 * d, p[L_KV_B], s->okv + l * rows * 2 * d, 0);
    }
}

/* ... and of the time tokens [S, d] -> out [L, S, 2d]. The time token depends only on the step, so
 * the caller computes this once per schedule (kdp_time_memory), not once per decision and step. */
static void time_memory(const int64_t *dims, const float *const *w, const float *time_tok, int64_t n_steps,
                        float *out) {
    const int64_t d = dims[D_D];
    for (int64_t l = 0; l < dims[D_L]; l++) {
        const float *const *p = w + G_COUNT + l * L_COUNT;
        linear(time_tok, n_steps, d, p[L_KV_T], 2 * d, p[L_KV_B], out + l * n_steps * 2 * d, 0);
    }
}

/* Multi-head self-attention of the action tokens from the fused qkv [R, 3d] (q, k, v; heads inside)
 * -> att [R, d]; srow: one row of scores. */
static void attend_self(const int64_t *dims, const float *qkv, float *att, float *srow) {
    const int64_t B = dims[D_B], H = dims[D_H], d = dims[D_D], nh = dims[D_NH], dh = d / nh;
    const float scale = 1.0f / sqrtf((float)dh);
    for (int64_t b = 0; b < B; b++)
        for (int64_t h = 0; h < nh; h++)
            for (int64_t t = 0; t < H; t++) {
                const float *q = qkv + (b * H + t) * 3 * d + h * dh;
                const int64_t n_keys = dims[D_CAUSAL] ? t + 1 : H;
                for (int64_t u = 0; u < n_keys; u++) {
                    const float *kk = qkv + (b * H + u) * 3 * d + d + h * dh;
                    float sc = 0.0f;
                    for (int64_t j = 0; j < dh; j++) sc += q[j] * kk[j];
                    srow[u] = sc * scale;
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

/* Cross-attention of the action tokens' queries q [R, d] to the memory [time token, observation
 * tokens]: keys/values tkv [2d] (shared by the batch) and okv [B, M-1, 2d] (k then v, heads inside). */
static void attend_memory(const int64_t *dims, const float *q, const float *tkv, const float *okv, float *att,
                          float *srow) {
    const int64_t B = dims[D_B], H = dims[D_H], d = dims[D_D], nh = dims[D_NH], M = dims[D_M], dh = d / nh;
    const float scale = 1.0f / sqrtf((float)dh);
    for (int64_t b = 0; b < B; b++)
        for (int64_t t = 0; t < H; t++)
            for (int64_t h = 0; h < nh; h++) {
                const float *qr = q + (b * H + t) * d + h * dh;
                for (int64_t m = 0; m < M; m++) {
                    const float *kk = (m == 0 ? tkv : okv + (b * (M - 1) + m - 1) * 2 * d) + h * dh;
                    float sc = 0.0f;
                    for (int64_t j = 0; j < dh; j++) sc += qr[j] * kk[j];
                    srow[m] = sc * scale;
                }
                softmax_inplace(srow, M, 1);
                float *o = att + (b * H + t) * d + h * dh;
                for (int64_t j = 0; j < dh; j++) o[j] = 0.0f;
                for (int64_t m = 0; m < M; m++) {
                    const float *v = (m == 0 ? tkv : okv + (b * (M - 1) + m - 1) * 2 * d) + d + h * dh;
                    for (int64_t j = 0; j < dh; j++) o[j] += srow[m] * v[j];
                }
            }
}

/* The MoE on y [R, d], added into x: per token the top-k logits, softmax over them (= the
 * renormalized top-k probabilities), then each expert once, on exactly the tokens that chose it.
 * Router logits per design (D_ROUTE): ROUTE_TOKEN y W_r; ROUTE_SCENE the sample's scene logits
 * (s->scene, the same for all its tokens and steps: its tokens all choose the same k experts);
 * ROUTE_TOKEN_SCENE y W_r + the sample's scene logits.
 * capture: NULL, or [2, L, R, N] sums of top-k weights / selections, layer l's part updated. */
static void moe(const int64_t *dims, const float *const *p, int64_t l, Work *s, float *capture) {
    const int64_t R = dims[D_B] * dims[D_H], d = dims[D_D], N = dims[D_N], top_k = dims[D_K], hid = dims[D_HID];
    const int64_t route = dims[D_ROUTE];
    if (route != ROUTE_SCENE) linear(s->y, R, d, p[L_ROUTER_T], N, NULL, s->logits, 0);
    if (route != ROUTE_TOKEN) {
        const float *sl = s->scene + l * dims[D_B] * N;
        for (int64_t r = 0; r < R; r++) {
            const float *row = sl + (r / dims[D_H]) * N;
            float *lg = s->logits + r * N;
            for (int64_t e = 0; e < N; e++) lg[e] = route == ROUTE_SCENE ? row[e] : lg[e] + row[e];
        }
    }
    for (int64_t e = 0; e < N; e++) s->count[e] = 0;
    for (int64_t r = 0; r < R; r++) {
        const float *lg = s->logits + r * N;
        int32_t *ti = s->topi + r * top_k;
        float *g = s->gate + r * top_k;
        for (int64_t k = 0; k < top_k; k++) { /* selection, largest first, lowest index on ties */
            int32_t best = -1;
            for (int32_t e = 0; e < N; e++) {
                int taken = 0;
                for (int64_t q = 0; q < k; q++) taken |= ti[q] == e;
                if (!taken && (best < 0 || lg[e] > lg[best])) best = e;
            }
            ti[k] = best;
            g[k] = lg[best];
        }
        softmax_inplace(g, top_k, 1);
        for (int64_t k = 0; k < top_k; k++) {
            const int32_t e = ti[k];
            s->members[e * R + s->count[e]++] = (int32_t)(r * top_k + k);
            if (capture) {
                capture[(l * R + r) * N + e] += g[k];
                capture[((dims[D_L] + l) * R + r) * N + e] += 1.0f;
            }
        }
    }
    for (int64_t e = 0; e < N; e++) {
        const int64_t c = s->count[e];
        if (!c) continue;
        for (int64_t i = 0; i < c; i++)
            memcpy(s->rows + i * d, s->y + (s->members[e * R + i] / top_k) * d, (size_t)d * sizeof(float));
        linear(s->rows, c, d, p[L_W1] + e * d * hid, hid, p[L_B1] + e * hid, s->hbuf, 0);
        activation(s->hbuf, c * hid, dims[D_ACT]);
        linear(s->hbuf, c, hid, p[L_W2] + e * hid * d, d, p[L_B2] + e * d, s->eout, 0);
        for (int64_t i = 0; i < c; i++) {
            const int32_t slot = s->members[e * R + i];
            const float g = s->gate[slot];
            float *xr = s->x + (slot / top_k) * d;
            const float *er = s->eout + i * d;
            for (int64_t j = 0; j < d; j++) xr[j] += g * er[j];
        }
    }
}

/* One denoiser call: sample [R, A] -> s->pred [R, A], with the memory keys/values already in s. */
static void denoise(const int64_t *dims, const float *const *w, const float *sample, Work *s, float *capture) {
    const int64_t B = dims[D_B], R = B * dims[D_H], A = dims[D_A], d = dims[D_D], hid = dims[D_HID];
    /* Action tokens: input embedding (+ bias) + position embedding (the same for every sample). */
    for (int64_t b = 0; b < B; b++) memcpy(s->x + b * dims[D_H] * d, w[G_POS], (size_t)(dims[D_H] * d) * sizeof(float));
    linear(sample, R, A, w[G_IN_T], d, w[G_IN_B], s->x, 1);
    for (int64_t l = 0; l < dims[D_L]; l++) {
        const float *const *p = w + G_COUNT + l * L_COUNT;
        /* Self-attention over the H action tokens of each sample (causal unless disabled). */
        layer_norm(s->x, R, d, p[L_LN1_W], p[L_LN1_B], s->y);
        linear(s->y, R, d, p[L_QKV_T], 3 * d, p[L_QKV_B], s->qkv, 0);
        attend_self(dims, s->qkv, s->att, s->srow);
        linear(s->att, R, d, p[L_SO_T], d, p[L_SO_B], s->x, 1);
        /* Cross-attention to the memory. */
        layer_norm(s->x, R, d, p[L_LN2_W], p[L_LN2_B], s->y);
        linear(s->y, R, d, p[L_CQ_T], d, p[L_CQ_B], s->q, 0);
        attend_memory(dims, s->q, s->tkv + l * s->tkv_stride, s->okv + l * B * (dims[D_M] - 1) * 2 * d, s->att,
                      s->srow);
        linear(s->att, R, d, p[L_CO_T], d, p[L_CO_B], s->x, 1);
        /* Feed-forward: MoE, or the dense FFN. */
        layer_norm(s->x, R, d, p[L_LN3_W], p[L_LN3_B], s->y);
        if (dims[D_MOE]) {
            moe(dims, p, l, s, capture);
            if (dims[D_SHID]) { /* the shared expert: every token, no gate (y is still ln3's output) */
                linear(s->y, R, d, p[L_SH1_T], dims[D_SHID], p[L_SH1_B], s->hbuf, 0);
                activation(s->hbuf, R * dims[D_SHID], dims[D_ACT]);
                linear(s->hbuf, R, dims[D_SHID], p[L_SH2_T], d, p[L_SH2_B], s->x, 1);
            }
        } else {
            linear(s->y, R, d, p[L_FC1_T], hid, p[L_FC1_B], s->hbuf, 0);
            activation(s->hbuf, R * hid, dims[D_ACT]);
            linear(s->hbuf, R, hid, p[L_FC2_T], d, p[L_FC2_B], s->x, 1);
        }
    }
    layer_norm(s->x, R, d, w[G_LNF_W], w[G_LNF_B], s->y);
    linear(s->y, R, d, w[G_HEAD_T], A, w[G_HEAD_B], s->pred, 0);
}

/* One denoiser call (tests): obs_tok [B*(M-1), d], time_tok [d], sample [B*H, A] -> pred [B*H, A]. */
int kdp_denoise(const int64_t *dims, const float *const *w, const float *obs_tok, const float *time_tok,
                const float *sample, float *pred, float *work, float *capture, const float *scene_logits) {
    Work s = carve(dims, work);
    s.scene = scene_logits;
    observation_memory(dims, w, obs_tok, &s);
    time_memory(dims, w, time_tok, 1, s.tkv_buf);
    denoise(dims, w, sample, &s, capture);
    memcpy(pred, s.pred, (size_t)(dims[D_B] * dims[D_H] * dims[D_A]) * sizeof(float));
    return 0;
}

/* The time tokens' cross-attention keys/values of a schedule: time_tok [n_steps, d] -> out
 * [L, n_steps, 2d], kdp_sample's time_memory. */
int kdp_time_memory(const int64_t *dims, const float *const *w, const float *time_tok, int64_t n_steps, float *out) {
    time_memory(dims, w, time_tok, n_steps, out);
    return 0;
}

/* The reverse process of one decision: per step the denoiser, then the scheduler update as
 * kdp_lerobot.policy.sampling.scheduler_step computes it. sample [B*H*A] (the initial noise) is
 * updated in place. tkv [L, n_steps, 2d]: kdp_time_memory of the steps' time tokens; coef
 * [n_steps, C_COUNT] (C_CLIP < 0: no clipping; C_PRED_SAMPLE != 0: the model predicts x0); noise
 * [n_steps, B*H*A]: the scheduler's draws, used where C_DRAW != 0 (drawn by the caller with the loop's generator order).
 * scene_logits [L, B, N]: the decision's scene logits (ROUTE_SCENE, ROUTE_TOKEN_SCENE), else NULL. */
int kdp_sample(const int64_t *dims, const float *const *w, const float *obs_tok, const float *tkv,
               int64_t n_steps, const float *coef, const float *noise, float *sample, float *work, float *capture,
               const float *scene_logits) {
    const int64_t n = dims[D_B] * dims[D_H] * dims[D_A];
    Work s = carve(dims, work);
    s.scene = scene_logits;
    s.tkv_stride = n_steps * 2 * dims[D_D];
    observation_memory(dims, w, obs_tok, &s);
    for (int64_t i = 0; i < n_steps; i++) {
        const float *c = coef + i * C_COUNT, *z = noise + i * n;
        s.tkv = tkv + i * 2 * dims[D_D];
        denoise(dims, w, sample, &s, capture);
        for (int64_t j = 0; j < n; j++) {
            float x0, eps;
            if (c[C_PRED_SAMPLE] == 0.0f) {
                eps = s.pred[j];
                x0 = (sample[j] + (-c[C_SQRT_ONE_MINUS_ABAR]) * eps) / c[C_SQRT_ABAR];
            } else {
                x0 = s.pred[j];
                eps = c[C_C_EPS] != 0.0f ? (sample[j] - c[C_SQRT_ABAR] * x0) / c[C_SQRT_ONE_MINUS_ABAR] : 0.0f;
            }
            if (c[C_CLIP] >= 0.0f) x0 = x0 < -c[C_CLIP] ? -c[C_CLIP] : (x0 > c[C_CLIP] ? c[C_CLIP] : x0);
            float out = x0 * c[C_C_X0];
            if (c[C_C_X] != 0.0f) out += c[C_C_X] * sample[j];
            if (c[C_C_EPS] != 0.0f) out += c[C_C_EPS] * eps;
            if (c[C_DRAW] != 0.0f) out += c[C_SIGMA] * z[j];
            sample[j] = out;
        }
    }
    return 0;
}
