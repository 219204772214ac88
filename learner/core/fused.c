/* Fused forward + backward of stacked tiny sigmoid MLPs for full-batch fitting.
 *
 * The torch path streams a (lanes, hidden, rows) array through memory for every element-wise
 * operation. Here the rows go through in blocks of BLOCK rows that stay in L1: forward through
 * every layer, backward, and add the block's gradient into per-parameter partial sums. Only the
 * inputs, targets and row weights are read, once per call.
 *
 * Layout (the same as StackedMLP.flat): per layer, weight (fan_out, fan_in) row-major, then bias
 * (fan_out). A sigmoid follows every layer, the output one included.
 *
 * GCC vector extensions give vectors of one machine register (16 floats with AVX-512, 8 with
 * AVX, 4 otherwise), and the exponential is our own (exact range reduction and a polynomial,
 * ~1 ulp), so the code vectorizes without -ffast-math (which would link crtfastmath.o and switch
 * the whole process to flush-to-zero). The paper's five sizes get their own fully unrolled copies.
 *
 * Precision: each float32 vector partial sum takes VECTORS * FLUSH_BLOCKS products before it is
 * added into float64 totals, so only the final rounding to float32 remains (4e-8 relative at 40k
 * rows, where torch's float32 path is off by 3e-7).
 */
#include <stdint.h>
#include <string.h>
#if defined(__SSE__) || defined(__AVX__)
#include <immintrin.h>
#endif

#if defined(__AVX512F__)
#define LANE 16                     /* floats per vector: one register */
#elif defined(__AVX__)
#define LANE 8
#else
#define LANE 4
#endif
#define VECTORS 4                   /* vectors per block */
#define BLOCK (LANE * VECTORS)      /* rows per block */
#define FLUSH_BLOCKS 4              /* blocks between float32 -> float64 flushes */
#define MAX_WIDTH 32                /* widest layer supported */
#define MAX_LAYERS 4                /* weight layers supported */
#define MAX_PARAMETERS 1536         /* parameters supported */

typedef float vf __attribute__((vector_size(4 * LANE)));
typedef int32_t vi __attribute__((vector_size(4 * LANE)));
typedef double vd __attribute__((vector_size(8 * LANE / 2)));  /* half a vf, as doubles */
typedef float vf_unaligned __attribute__((vector_size(4 * LANE), aligned(4), may_alias));

static inline vf splat(float value) { return (vf){0} + value; }
static inline vf load(const float *p) { return *(const vf_unaligned *)p; }
static inline void store(float *p, vf v) { *(vf_unaligned *)p = v; }
#if defined(__AVX512F__)
static inline vf vmin(vf a, vf b) { return (vf)_mm512_min_ps((__m512)a, (__m512)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm512_max_ps((__m512)a, (__m512)b); }
#elif defined(__AVX__)
static inline vf vmin(vf a, vf b) { return (vf)_mm256_min_ps((__m256)a, (__m256)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm256_max_ps((__m256)a, (__m256)b); }
#elif defined(__SSE__)
static inline vf vmin(vf a, vf b) { return (vf)_mm_min_ps((__m128)a, (__m128)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm_max_ps((__m128)a, (__m128)b); }
#else
/* C has no vector ?:, so select through the comparison mask */
static inline vf vselect(vi mask, vf a, vf b) { return (vf)((mask & (vi)a) | (~mask & (vi)b)); }
static inline vf vmin(vf a, vf b) { return vselect(a < b, a, b); }
static inline vf vmax(vf a, vf b) { return vselect(a > b, a, b); }
#endif

/* 2^f for f in [-0.5, 0.5]: a degree-6 polynomial fitted for relative error (1.6e-8, below
 * float32 rounding). */
static inline vf exp2_reduced(vf f) {
    vf p = splat(1.534581242594868e-4f);
    p = p * f + 1.3399930903688073e-3f;
    p = p * f + 9.618489071726799e-3f;
    p = p * f + 5.550328642129898e-2f;
    p = p * f + 2.4022646248340607e-1f;
    p = p * f + 6.931471824645996e-1f;
    return p * f + 1.0f;
}

/* 1 / (1 + 2^t) through 2^t = 2^k 2^f with k = round(t); sigmoid(z) is this at t = -z log2(e). */
#if defined(__AVX512F__)
static inline vf logistic2(vf t) {
    /* beyond +-128 the float32 result is 0 or 1 (to within a denormal) anyway; the clamp keeps
     * infinite t from making f = inf - inf */
    t = vmin(vmax(t, splat(-128.0f)), splat(128.0f));
    const vf k = (vf)_mm512_roundscale_ps((__m512)t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const vf e = (vf)_mm512_scalef_ps((__m512)exp2_reduced(t - k), (__m512)k);  /* saturates to 0 / inf */
    return 1.0f / (1.0f + e);
}
#else
static inline vf logistic2(vf t) {
    t = vmin(vmax(t, splat(-126.0f)), splat(126.0f));  /* 2^k stays a normal float */
    const float round_magic = 12582912.0f;              /* 1.5 * 2^23: adding it rounds to an integer */
    const vf k = (t + round_magic) - round_magic;
    vi bits = (__builtin_convertvector(k, vi) + 127) << 23;
    vf scale;
    memcpy(&scale, &bits, sizeof scale);
    return 1.0f / (1.0f + exp2_reduced(t - k) * scale);
}
#endif

static inline vf sigmoid(vf z) { return logistic2(z * -1.44269504088896341f); }

/* Horizontal sum of a float vector added into a float64 vector accumulator. */
static inline void flush(vd *total, vf *partial) {
    vd low, high;
    float halves[LANE];
    memcpy(halves, partial, sizeof halves);
    for (int i = 0; i < LANE / 2; i++) { low[i] = halves[i]; high[i] = halves[i + LANE / 2]; }
    *total += low + high;
    *partial = splat(0.0f);
}

static inline double reduce(vd v) {
    double sum = 0.0;
    for (int i = 0; i < LANE / 2; i++) sum += v[i];
    return sum;
}

/* Offset of layer l's weight in the flat vector (its bias follows its fan_out * fan_in weights). */
static inline __attribute__((always_inline)) int weight_offset(const int *width, int l) {
    int offset = 0;
    for (int k = 0; k < l; k++) offset += width[k + 1] * (width[k] + 1);
    return offset;
}

/* Activations of one block: h[l][unit][vector], h[0] being the inputs. */
typedef vf Activations[MAX_LAYERS + 1][MAX_WIDTH][VECTORS];

/* The bodies below are always inlined into callers with compile-time widths (the paper's sizes)
 * and one with run-time widths, so the paper's sizes get fully unrolled, register-resident code. */
#define INLINE static inline __attribute__((always_inline))

INLINE void forward_block(int layers, const int *width, const float *flat, Activations h) {
    #pragma GCC unroll 4
    for (int l = 0; l < layers; l++) {
        const int in = width[l], out = width[l + 1];
        const float *w = flat + weight_offset(width, l), *b = w + out * in;
        #pragma GCC unroll 16
        for (int o = 0; o < out; o++) {
            vf z[VECTORS];
            for (int v = 0; v < VECTORS; v++) z[v] = splat(b[o]);
            #pragma GCC unroll 16
            for (int i = 0; i < in; i++) {
                const float wi = w[o * in + i];
                for (int v = 0; v < VECTORS; v++) z[v] += wi * h[l][i][v];
            }
            for (int v = 0; v < VECTORS; v++) h[l + 1][o][v] = sigmoid(z[v]);
        }
    }
}

/* Rows [start, start + count) of one (rows,) array into vectors; rows past count are zero. */
INLINE void load_rows(vf out[VECTORS], const float *p, long start, int count) {
    if (count == BLOCK) {
        for (int v = 0; v < VECTORS; v++) out[v] = load(p + start + v * LANE);
    } else {
        float buffer[BLOCK] = {0};
        memcpy(buffer, p + start, sizeof(float) * count);
        for (int v = 0; v < VECTORS; v++) out[v] = load(buffer + v * LANE);
    }
}

INLINE void load_inputs(vf h0[MAX_WIDTH][VECTORS], int features, const float *x, long feature_stride,
                        long start, int count) {
    for (int i = 0; i < features; i++) load_rows(h0[i], x + i * feature_stride, start, count);
}

/* One lane: loss and gradient. */
INLINE void lane_loss_grad(int layers, const int *width, const float *flat, long rows, const float *x,
                           long feature_stride, const float *target, const float *row_weight, float *loss_out,
                           float *grad_out) {
    vf partial[MAX_PARAMETERS];
    vd total[MAX_PARAMETERS];
    const int parameters = weight_offset(width, layers);
    for (int p = 0; p < parameters; p++) { partial[p] = splat(0.0f); total[p] = (vd){0}; }
    vf loss_partial = splat(0.0f);
    vd loss_total = (vd){0};
    Activations h;
    vf delta[MAX_WIDTH][VECTORS], below_delta[MAX_WIDTH][VECTORS];
    int since_flush = 0;

    for (long start = 0; start < rows; start += BLOCK) {
        const int count = rows - start < BLOCK ? (int)(rows - start) : BLOCK;
        vf w[VECTORS], t[VECTORS];
        load_rows(w, row_weight, start, count);
        /* a block of zero-weight rows (padding) adds exactly nothing: skip it */
        vi any = (vi){0};
        for (int v = 0; v < VECTORS; v++) any |= (w[v] != 0.0f);
        int nonzero = 0;
        for (int i = 0; i < LANE; i++) nonzero |= any[i];
        if (!nonzero) continue;
        load_rows(t, target, start, count);
        load_inputs(h[0], width[0], x, feature_stride, start, count);
        forward_block(layers, width, flat, h);

        /* output layer: d loss / d pre-activation */
        for (int v = 0; v < VECTORS; v++) {
            const vf y = h[layers][0][v];
            const vf error = y - t[v];
            const vf weighted = w[v] * error;
            loss_partial += weighted * error;
            delta[0][v] = 2.0f * weighted * y * (1.0f - y);
        }
        #pragma GCC unroll 4
        for (int l = layers - 1; l >= 0; l--) {
            const int in = width[l], out = width[l + 1];
            const float *weight = flat + weight_offset(width, l);
            vf *grad_w = partial + weight_offset(width, l);
            vf *grad_b = grad_w + out * in;
            #pragma GCC unroll 16
            for (int o = 0; o < out; o++) {
                vf sum = delta[o][0];
                for (int v = 1; v < VECTORS; v++) sum += delta[o][v];
                grad_b[o] += sum;
            }
            #pragma GCC unroll 16
            for (int i = 0; i < in; i++) {
                vf back[VECTORS];
                for (int v = 0; v < VECTORS; v++) back[v] = splat(0.0f);
                #pragma GCC unroll 16
                for (int o = 0; o < out; o++) {
                    vf products = delta[o][0] * h[l][i][0];
                    for (int v = 1; v < VECTORS; v++) products += delta[o][v] * h[l][i][v];
                    grad_w[o * in + i] += products;
                    if (l) {
                        const float wi = weight[o * in + i];
                        for (int v = 0; v < VECTORS; v++) back[v] += wi * delta[o][v];
                    }
                }
                if (l)
                    for (int v = 0; v < VECTORS; v++)
                        below_delta[i][v] = back[v] * h[l][i][v] * (1.0f - h[l][i][v]);
            }
            if (l) memcpy(delta, below_delta, sizeof(vf) * VECTORS * in);
        }
        if (++since_flush == FLUSH_BLOCKS) {
            for (int p = 0; p < parameters; p++) flush(&total[p], &partial[p]);
            flush(&loss_total, &loss_partial);
            since_flush = 0;
        }
    }
    for (int p = 0; p < parameters; p++) {
        flush(&total[p], &partial[p]);
        grad_out[p] = (float)reduce(total[p]);
    }
    flush(&loss_total, &loss_partial);
    *loss_out = (float)reduce(loss_total);
}

INLINE void lane_forward(int layers, const int *width, const float *flat, long rows, const float *x,
                         long feature_stride, float *out) {
    Activations h;
    for (long start = 0; start < rows; start += BLOCK) {
        const int count = rows - start < BLOCK ? (int)(rows - start) : BLOCK;
        load_inputs(h[0], width[0], x, feature_stride, start, count);
        forward_block(layers, width, flat, h);
        if (count == BLOCK) {
            for (int v = 0; v < VECTORS; v++) store(out + start + v * LANE, h[layers][0][v]);
        } else {
            float buffer[BLOCK];
            for (int v = 0; v < VECTORS; v++) store(buffer + v * LANE, h[layers][0][v]);
            memcpy(out + start, buffer, sizeof(float) * count);
        }
    }
}

#define LOSS_GRAD_ARGS const float *flat, long rows, const float *x, long feature_stride, const float *target, \
    const float *row_weight, float *loss, float *grad
#define FORWARD_ARGS const float *flat, long rows, const float *x, long feature_stride, float *out

/* The paper's sizes 4-A-B-1, compiled with their widths known. */
#define PAPER_SIZES(X) X(4, 3) X(5, 5) X(8, 5) X(8, 8) X(10, 10)
#define SPECIALIZE(A, B)                                                                          \
    static void loss_grad_##A##_##B(LOSS_GRAD_ARGS) {                                             \
        static const int width[4] = {4, A, B, 1};                                                 \
        lane_loss_grad(3, width, flat, rows, x, feature_stride, target, row_weight, loss, grad);  \
    }                                                                                             \
    static void forward_##A##_##B(FORWARD_ARGS) {                                                 \
        static const int width[4] = {4, A, B, 1};                                                 \
        lane_forward(3, width, flat, rows, x, feature_stride, out);                               \
    }
PAPER_SIZES(SPECIALIZE)

typedef void (*LossGrad)(LOSS_GRAD_ARGS);
typedef void (*Forward)(FORWARD_ARGS);

/* Checks the shape; sets the specialized entry points if it is a paper size (else leaves NULL). */
static int choose(int layers, const int *widths, LossGrad *loss_grad, Forward *forward) {
    if (layers < 1 || layers > MAX_LAYERS) return -1;
    for (int l = 0; l <= layers; l++)
        if (widths[l] < 1 || widths[l] > MAX_WIDTH) return -2;
    if (widths[layers] != 1) return -3;
    if (weight_offset(widths, layers) > MAX_PARAMETERS) return -4;
    *loss_grad = NULL;
    *forward = NULL;
#define MATCH(A, B)                                                                               \
    if (layers == 3 && widths[0] == 4 && widths[1] == A && widths[2] == B) {                      \
        *loss_grad = loss_grad_##A##_##B;                                                         \
        *forward = forward_##A##_##B;                                                             \
    }
    PAPER_SIZES(MATCH)
    return 0;
}

/* Loss (lanes,) and gradient (lanes, parameters), both contiguous, of the flat parameters
 * (lanes, parameters) with the given lane stride; x is (lanes, fan_in, rows) with the given lane
 * and feature strides (in floats) and unit row stride; target and row_weight are (lanes, rows).
 * Returns 0, or a negative code for an unsupported shape. */
/* Rows per block on this build (it follows the CPU's vector width): tests straddle it. */
int fused_block_rows(void) { return BLOCK; }

int fused_loss_grad(int lanes, long rows, int layers, const int *widths,
                    const float *x, long x_lane_stride, long x_feature_stride,
                    const float *target, long target_lane_stride,
                    const float *row_weight, long weight_lane_stride,
                    const float *flat, long flat_lane_stride,
                    float *loss, float *grad) {
    LossGrad special;
    Forward unused;
    const int status = choose(layers, widths, &special, &unused);
    if (status) return status;
    const int parameters = weight_offset(widths, layers);
    for (int lane = 0; lane < lanes; lane++) {
        const float *lane_flat = flat + lane * flat_lane_stride, *lane_x = x + lane * x_lane_stride;
        const float *lane_target = target + lane * target_lane_stride;
        const float *lane_weight = row_weight + lane * weight_lane_stride;
        float *lane_grad = grad + (long)lane * parameters;
        if (special)
            special(lane_flat, rows, lane_x, x_feature_stride, lane_target, lane_weight, loss + lane, lane_grad);
        else
            lane_loss_grad(layers, widths, lane_flat, rows, lane_x, x_feature_stride, lane_target, lane_weight,
                           loss + lane, lane_grad);
    }
    return 0;
}

/* Outputs (lanes, rows), contiguous, for inputs x (lanes, fan_in, rows) with the given strides. */
int fused_forward(int lanes, long rows, int layers, const int *widths,
                  const float *x, long x_lane_stride, long x_feature_stride,
                  const float *flat, long flat_lane_stride, float *out) {
    LossGrad unused;
    Forward special;
    const int status = choose(layers, widths, &unused, &special);
    if (status) return status;
    for (int lane = 0; lane < lanes; lane++) {
        const float *lane_flat = flat + lane * flat_lane_stride, *lane_x = x + lane * x_lane_stride;
        if (special)
            special(lane_flat, rows, lane_x, x_feature_stride, out + lane * rows);
        else
            lane_forward(layers, widths, lane_flat, rows, lane_x, x_feature_stride, out + lane * rows);
    }
    return 0;
}

/* One iRprop- step on every parameter, exactly as StackedRprop.update does it with torch ops (the
 * same float32 operations, so the same bits): lanes where active[lane] is 0 get a zero gradient. */
void fused_rprop(int lanes, int parameters, const float *grad, const uint8_t *active, float *previous,
                 float *steps, float *flat, float eta_plus, float eta_minus, float min_step, float max_step) {
    for (int lane = 0; lane < lanes; lane++) {
        /* a lane that has stopped keeps its whole state, the sign memory too: lanes are
           independent, and a lane's fit must not depend on how long the others run */
        if (!active[lane]) continue;
        const long base = (long)lane * parameters;
        for (int p = 0; p < parameters; p++) {
            float g = grad[base + p];
            const float agreement = g * previous[base + p];
            const float factor = agreement > 0.0f ? eta_plus : agreement < 0.0f ? eta_minus : 1.0f;
            float step = steps[base + p] * factor;
            step = step < min_step ? min_step : step;
            step = step > max_step ? max_step : step;
            steps[base + p] = step;
            if (agreement < 0.0f) g = 0.0f;  /* iRprop-: no step after a sign change */
            const float sign = g > 0.0f ? 1.0f : g < 0.0f ? -1.0f : g;
            flat[base + p] -= sign * step;
            previous[base + p] = g;
        }
    }
}
