// norm.cu: RMSNorm, fused residual-add + RMSNorm, LayerNorm over the last dimension of (rows, cols).
// Spec: kernels/src/norm.rs. One block per row; statistics in f32; T = float | bf16 activations, W = weight
// type (float, or T). One rounding on store.

// The chunks a thread keeps in registers (common.cuh, cg_rc_load): the launcher's RMSNorm blocks give each
// thread RMS_CHUNKS = 4 (kernels/src/cuda/launch.rs), so at 4096 columns every chunk is cached; more chunks
// a thread (CLEANGATE_RMSNORM_CHUNKS=8) are re-read, with the same sums in the same order.
#define RMS_RC 4

// y = w * (x * 1/sqrt(mean(x²) + eps)); an 8-wide path when cols % 8 == 0 and the pointers are 16-byte aligned.
template <typename T, typename W>
__device__ void rmsnorm_k(const T* x, const W* w, T* y, int cols, float eps) {
    __shared__ float sh[32];
    const long long row = blockIdx.x;
    const T* xr = x + row * cols;
    T* yr = y + row * cols;
    if ((cols & 7) == 0 && cg_al16(x) && cg_al16(w) && cg_al16(y)) {
        // cg_rc_load's ownership (common.cuh). x == y (in place) is fine: a thread reads its chunks before it
        // writes them. The weights' loads go out with x's, before the reduction that the output waits for.
        const int c0 = threadIdx.x * 8, stride = blockDim.x * 8;
        float xs[RMS_RC][8], ws[RMS_RC][8];
        cg_rc_load(xr, cols, c0, stride, xs);
        cg_rc_load(w, cols, c0, stride, ws);
        float ss = 0.0f;  // chunk by chunk in the order c0, c0 + stride, … (the chunk loop's order before)
#pragma unroll
        for (int u = 0; u < RMS_RC; ++u)
            if (c0 + u * stride < cols)
#pragma unroll
                for (int k = 0; k < 8; ++k) ss += xs[u][k] * xs[u][k];
        for (int c = c0 + RMS_RC * stride; c < cols; c += stride) {
            float xv[8];
            cg_load8(xr + c, xv);
#pragma unroll
            for (int k = 0; k < 8; ++k) ss += xv[k] * xv[k];
        }
        ss = block_sum(ss, sh);
        cg_rms_out8(xr, w, yr, cols, c0, stride, xs, ws, 1.0f / sqrtf(ss / (float)cols + eps));
        return;
    }
    float ss = 0.0f;
    for (int c = threadIdx.x; c < cols; c += blockDim.x) {
        float v = to_f32(xr[c]);
        ss += v * v;
    }
    ss = block_sum(ss, sh);
    const float inv = 1.0f / sqrtf(ss / (float)cols + eps);
    for (int c = threadIdx.x; c < cols; c += blockDim.x) yr[c] = from_f32<T>(to_f32(w[c]) * (to_f32(xr[c]) * inv));
}

// Fused residual add + RMSNorm: h = x + r is stored back into x (rounded to T), then y = rmsnorm(h) using
// the rounded h, so the result equals add() followed by rmsnorm() exactly.
template <typename T, typename W>
__device__ void add_rmsnorm_k(T* x, const T* r, const W* w, T* y, int cols, float eps) {
    __shared__ float sh[32];
    const long long row = blockIdx.x;
    T* xr = x + row * cols;
    const T* rr = r + row * cols;
    T* yr = y + row * cols;
    if ((cols & 7) == 0 && cg_al16(x) && cg_al16(r) && cg_al16(w) && cg_al16(y)) {
        // cg_rc_load's ownership (common.cuh): a thread reads back only what it wrote (xs: the stored, rounded
        // sums of its cached chunks).
        const int c0 = threadIdx.x * 8, stride = blockDim.x * 8;
        float xs[RMS_RC][8], rs[RMS_RC][8], ws[RMS_RC][8];
        cg_rc_load(xr, cols, c0, stride, xs);
        cg_rc_load(rr, cols, c0, stride, rs);
        cg_rc_load(w, cols, c0, stride, ws);
        float ss = 0.0f;
#pragma unroll
        for (int u = 0; u < RMS_RC; ++u) {
            const int c = c0 + u * stride;
            if (c < cols) {
#pragma unroll
                for (int k = 0; k < 8; ++k) {
                    xs[u][k] = cg_round<T>(xs[u][k] + rs[u][k]);
                    ss += xs[u][k] * xs[u][k];
                }
                cg_store8(xr + c, xs[u]);
            }
        }
        for (int c = c0 + RMS_RC * stride; c < cols; c += stride) {
            float xv[8], rv[8];
            cg_load8(xr + c, xv);
            cg_load8(rr + c, rv);
#pragma unroll
            for (int k = 0; k < 8; ++k) {
                xv[k] = cg_round<T>(xv[k] + rv[k]);
                ss += xv[k] * xv[k];
            }
            cg_store8(xr + c, xv);
        }
        ss = block_sum(ss, sh);
        cg_rms_out8(xr, w, yr, cols, c0, stride, xs, ws, 1.0f / sqrtf(ss / (float)cols + eps));
        return;
    }
    float ss = 0.0f;
    for (int c = threadIdx.x; c < cols; c += blockDim.x) {
        T h = from_f32<T>(to_f32(xr[c]) + to_f32(rr[c]));
        xr[c] = h;
        float v = to_f32(h);
        ss += v * v;
    }
    ss = block_sum(ss, sh);  // its barriers also order the stores to xr before the reads below
    const float inv = 1.0f / sqrtf(ss / (float)cols + eps);
    for (int c = threadIdx.x; c < cols; c += blockDim.x) yr[c] = from_f32<T>(to_f32(w[c]) * (to_f32(xr[c]) * inv));
}

// LayerNorm's vector path: the chunks a thread keeps in registers (cg_rc_load). The launcher's blocks (grid_rows:
// ≈ cols / 4 threads, at most 1024) give a thread at most 4 chunks up to 32768 columns, so the action head's
// 8 × 28672 LayerNorm reads its rows once; more chunks a thread are re-read.
#define LN_RC 4

// y = (x - mean) / sqrt(var + eps) * w + b, biased variance, two passes (as the CPU reference). The 8-wide path
// (cols and ld multiples of 8, every pointer 16-byte aligned) keeps a thread's chunks in registers through both
// reductions: the scalar loop read each row three times with 2-byte loads, one element a thread at a time, which
// at the head's 8 rows of 28672 (8 blocks) took ≈ 23 µs (H100, session 22's profile). Same formulas; the sums'
// order differs from the scalar loop's (the same kernel on both of a serve's paths, so they agree).
template <typename T, typename W>
__device__ void layernorm_k(const T* x, const W* w, const W* b, T* y, int cols, int ld, float eps) {
    __shared__ float sh[32];
    const long long row = blockIdx.x;
    const T* xr = x + row * ld;
    T* yr = y + row * ld;
    if ((cols & 7) == 0 && (ld & 7) == 0 && cg_al16(x) && cg_al16(y) && cg_al16(w) && cg_al16(b)) {
        // y may be x: a thread reads each of its chunks (passes 1 and 2) before it writes it (pass 3).
        const int c0 = threadIdx.x * 8, stride = blockDim.x * 8;
        float xs[LN_RC][8];
        cg_rc_load(xr, cols, c0, stride, xs);
        float s = 0.0f;
#pragma unroll
        for (int u = 0; u < LN_RC; ++u)
            if (c0 + u * stride < cols)
#pragma unroll
                for (int k = 0; k < 8; ++k) s += xs[u][k];
        for (int c = c0 + LN_RC * stride; c < cols; c += stride) {
            float xv[8];
            cg_load8(xr + c, xv);
#pragma unroll
            for (int k = 0; k < 8; ++k) s += xv[k];
        }
        const float mean = block_sum(s, sh) / (float)cols;
        float v2 = 0.0f;
#pragma unroll
        for (int u = 0; u < LN_RC; ++u)
            if (c0 + u * stride < cols) cg_add_sq_dev8(v2, xs[u], mean);
        for (int c = c0 + LN_RC * stride; c < cols; c += stride) {
            float xv[8];
            cg_load8(xr + c, xv);
            cg_add_sq_dev8(v2, xv, mean);
        }
        const float var = block_sum(v2, sh) / (float)cols;
        const float inv = 1.0f / sqrtf(var + eps);
#pragma unroll
        for (int u = 0; u < LN_RC; ++u) {
            const int c = c0 + u * stride;
            if (c < cols) {
                float wv[8], bv[8], yv[8];
                cg_load8(w + c, wv);
                cg_load8(b + c, bv);
#pragma unroll
                for (int k = 0; k < 8; ++k) yv[k] = (xs[u][k] - mean) * inv * wv[k] + bv[k];
                cg_store8(yr + c, yv);
            }
        }
        for (int c = c0 + LN_RC * stride; c < cols; c += stride) {
            float xv[8], wv[8], bv[8];
            cg_load8(xr + c, xv);
            cg_load8(w + c, wv);
            cg_load8(b + c, bv);
#pragma unroll
            for (int k = 0; k < 8; ++k) xv[k] = (xv[k] - mean) * inv * wv[k] + bv[k];
            cg_store8(yr + c, xv);
        }
        return;
    }
    float s = 0.0f;
    for (int c = threadIdx.x; c < cols; c += blockDim.x) s += to_f32(xr[c]);
    const float mean = block_sum(s, sh) / (float)cols;
    float v2 = 0.0f;
    for (int c = threadIdx.x; c < cols; c += blockDim.x) {
        float d = to_f32(xr[c]) - mean;
        v2 += d * d;
    }
    const float var = block_sum(v2, sh) / (float)cols;
    const float inv = 1.0f / sqrtf(var + eps);
    for (int c = threadIdx.x; c < cols; c += blockDim.x)
        yr[c] = from_f32<T>((to_f32(xr[c]) - mean) * inv * to_f32(w[c]) + to_f32(b[c]));
}

#define NORMS(T, W, suffix)                                                                                     \
    extern "C" __global__ void rmsnorm_##suffix(const T* x, const W* w, T* y, int cols, float eps) {             \
        cg_grid_wait();                                                                                         \
        rmsnorm_k<T, W>(x, w, y, cols, eps);                                                                    \
    }                                                                                                           \
    extern "C" __global__ void add_rmsnorm_##suffix(T* x, const T* r, const W* w, T* y, int cols, float eps) {   \
        cg_grid_wait();                                                                                         \
        add_rmsnorm_k<T, W>(x, r, w, y, cols, eps);                                                             \
    }                                                                                                           \
    extern "C" __global__ void layernorm_##suffix(const T* x, const W* w, const W* b, T* y, int cols, int ld,    \
                                                  float eps) {                                                  \
        cg_grid_wait();                                                                                         \
        layernorm_k<T, W>(x, w, b, y, cols, ld, eps);                                                           \
    }
NORMS(float, float, f32)
NORMS(bf16, bf16, bf16)
NORMS(bf16, float, bf16_wf32)
