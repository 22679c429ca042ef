// common.cuh: helpers prepended to every kernel family in kernels/cuda/*.cu before NVRTC compiles it.
//
// The kernels include no CUDA header (cuda_bf16.h needs the toolkit's include path on the deploy machine),
// so bf16 is our own 2-byte struct with the same bit layout as __nv_bfloat16 and half::bf16:
//   - widening is exact (bits << 16);
//   - narrowing rounds to nearest even, NaN stays a quiet NaN (same rule as half::bf16::from_f32).
// Every kernel computes in f32 and rounds a bf16 result once, when it is stored.

struct __align__(2) bf16 {
    unsigned short bits;
};

__device__ __forceinline__ float to_f32(float v) { return v; }
__device__ __forceinline__ float to_f32(bf16 v) { return __uint_as_float(((unsigned int)v.bits) << 16); }

template <typename T> __device__ __forceinline__ T from_f32(float v);
template <> __device__ __forceinline__ float from_f32<float>(float v) { return v; }
template <> __device__ __forceinline__ bf16 from_f32<bf16>(float v) {
    unsigned int u = __float_as_uint(v);
    bf16 r;
    if ((u & 0x7fffffffu) > 0x7f800000u) {  // NaN: keep the sign and top payload bits, force quiet
        r.bits = (unsigned short)((u >> 16) | 0x0040u);
        return r;
    }
    u += 0x7fffu + ((u >> 16) & 1u);  // round to nearest, ties to even
    r.bits = (unsigned short)(u >> 16);
    return r;
}

#define CG_NEG_INF __uint_as_float(0xff800000u)

// silu(g) = g / (1 + exp(-g)), SwiGLU's gate (the CPU reference's formula), for activations of type T. f32 keeps
// the exact expf and the IEEE division. bf16 takes the fast exponential and division (ex2.approx, rcp.approx: a few
// f32 ulp, far under the store's bf16 rounding): with the exact ones, eight expf and divisions a chunk made
// swiglu_cat issue-bound, 10.4 µs a layer at 375 rows × 11008 (H100, session 22's profile) where its 25 MB of L2
// traffic take ≈ 4. NaN stays NaN; g below ≈ −87 gives −0 instead of a value under 1e-36.
template <typename T> __device__ __forceinline__ float cg_silu(float g) { return g / (1.0f + expf(-g)); }
template <> __device__ __forceinline__ float cg_silu<bf16>(float g) { return __fdividef(g, 1.0f + __expf(-g)); }

// Programmatic dependent launch (sm_90+; kernels/src/cuda/pdl.rs): a kernel launched with the programmatic
// stream-serialization attribute may be scheduled before the kernel ahead of it on its stream has finished.
// Every kernel calls this before it touches global memory: it waits until the previous grid has completed
// and its writes are visible (griddepcontrol.wait). A no-op for a kernel launched the ordinary way, and
// compiled out below sm_90 (and in the host emulators, where __CUDA_ARCH__ is not defined).
__device__ __forceinline__ void cg_grid_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
}

__device__ __forceinline__ float warp_sum(float v) {
    for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
    return v;
}

// fmaxf ignores a NaN operand, like Rust's f32::max in the CPU reference.
__device__ __forceinline__ float warp_max(float v) {
    for (int o = 16; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o));
    return v;
}

// Sum over the block. blockDim.x must be a multiple of 32 (≤ 1024); `sh` holds ≥ 32 floats. Every thread
// gets the result. Safe to call repeatedly with the same `sh`.
__device__ __forceinline__ float block_sum(float v, float* sh) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nwarps = blockDim.x >> 5;
    v = warp_sum(v);
    __syncthreads();
    if (lane == 0) sh[warp] = v;
    __syncthreads();
    if (warp == 0) {
        float t = lane < nwarps ? sh[lane] : 0.0f;
        t = warp_sum(t);
        if (lane == 0) sh[0] = t;
    }
    __syncthreads();
    return sh[0];
}

__device__ __forceinline__ float block_max(float v, float* sh) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nwarps = blockDim.x >> 5;
    v = warp_max(v);
    __syncthreads();
    if (lane == 0) sh[warp] = v;
    __syncthreads();
    if (warp == 0) {
        float t = lane < nwarps ? sh[lane] : CG_NEG_INF;
        t = warp_max(t);
        if (lane == 0) sh[0] = t;
    }
    __syncthreads();
    return sh[0];
}

// Grid-stride loop over n elements (64-bit index).
#define CG_GRID_STRIDE(i, n) \
    for (long long i = (long long)blockIdx.x * blockDim.x + threadIdx.x; i < (n); i += (long long)gridDim.x * blockDim.x)

// 8-element vector access (16 bytes of bf16, 32 of f32) for the memory-bound kernels: one 16-byte load or
// store per 8 bf16 instead of eight 2-byte ones. The kernels take the vector path only when the row length
// is a multiple of 8 and every pointer is 16-byte aligned (checked in the kernel: a uniform branch), else
// the scalar loop; both compute the same f32 formulas with one rounding on store.
struct __align__(16) cg_v16 {
    unsigned int a, b, c, d;
};
__device__ __forceinline__ bool cg_al16(const void* p) { return (((unsigned long long)p) & 15ull) == 0ull; }
__device__ __forceinline__ void cg_load8(const bf16* p, float* f) {
    const cg_v16 v = *(const cg_v16*)p;
    const unsigned int w[4] = {v.a, v.b, v.c, v.d};
#pragma unroll
    for (int k = 0; k < 4; ++k) {
        f[2 * k] = __uint_as_float(w[k] << 16);
        f[2 * k + 1] = __uint_as_float(w[k] & 0xffff0000u);
    }
}
__device__ __forceinline__ void cg_load8(const float* p, float* f) {
    const cg_v16 lo = *(const cg_v16*)p, hi = *(const cg_v16*)(p + 4);
    f[0] = __uint_as_float(lo.a);
    f[1] = __uint_as_float(lo.b);
    f[2] = __uint_as_float(lo.c);
    f[3] = __uint_as_float(lo.d);
    f[4] = __uint_as_float(hi.a);
    f[5] = __uint_as_float(hi.b);
    f[6] = __uint_as_float(hi.c);
    f[7] = __uint_as_float(hi.d);
}
__device__ __forceinline__ void cg_store8(bf16* p, const float* f) {
    unsigned int w[4];
#pragma unroll
    for (int k = 0; k < 4; ++k)
        w[k] = (unsigned int)from_f32<bf16>(f[2 * k]).bits | ((unsigned int)from_f32<bf16>(f[2 * k + 1]).bits << 16);
    cg_v16 v;
    v.a = w[0];
    v.b = w[1];
    v.c = w[2];
    v.d = w[3];
    *(cg_v16*)p = v;
}
__device__ __forceinline__ void cg_store8(float* p, const float* f) {
    cg_v16 lo, hi;
    lo.a = __float_as_uint(f[0]);
    lo.b = __float_as_uint(f[1]);
    lo.c = __float_as_uint(f[2]);
    lo.d = __float_as_uint(f[3]);
    hi.a = __float_as_uint(f[4]);
    hi.b = __float_as_uint(f[5]);
    hi.c = __float_as_uint(f[6]);
    hi.d = __float_as_uint(f[7]);
    *(cg_v16*)p = lo;
    *(cg_v16*)(p + 4) = hi;
}
// The row kernels' vector paths: thread t owns the 8-column chunks c0 = 8t, c0 + stride, … of a row
// (stride = 8·blockDim.x) and keeps its first RC chunks in registers across the block reductions, so a later
// pass re-reads only the others (each thread reads back only what it wrote; with the launchers' RC chunks a
// thread at most there are no others). cg_rc_load issues every cached chunk's load before any is used: the
// chunk loop's load → use → next load made a thread of RMSNorm's 4-chunk blocks wait out four L2 round
// trips one after another (and the weights' loads a fifth, after the reduction).
template <int RC, typename T>
__device__ __forceinline__ void cg_rc_load(const T* p, int cols, int c0, int stride, float (&v)[RC][8]) {
#pragma unroll
    for (int u = 0; u < RC; ++u)
        if (c0 + u * stride < cols) cg_load8(p + c0 + u * stride, v[u]);
}
// The one-chunk form (x0 kept): chunk c of row xr from registers when it is the thread's first, else loaded.
template <typename T>
__device__ __forceinline__ void cg_chunk8(const T* xr, int c, int c0, const float* x0, float* xv) {
    if (c == c0) {
#pragma unroll
        for (int k = 0; k < 8; ++k) xv[k] = x0[k];
    } else {
        cg_load8(xr + c, xv);
    }
}
// RMSNorm's output pass over this thread's chunks: y = w ⊙ (x · inv); xs / ws: the cached chunks of x and w
// (cg_rc_load), the rest re-read.
template <int RC, typename T, typename W>
__device__ __forceinline__ void cg_rms_out8(const T* xr, const W* w, T* yr, int cols, int c0, int stride,
                                            const float (&xs)[RC][8], const float (&ws)[RC][8], float inv) {
#pragma unroll
    for (int u = 0; u < RC; ++u) {
        const int c = c0 + u * stride;
        if (c < cols) {
            float yv[8];
#pragma unroll
            for (int k = 0; k < 8; ++k) yv[k] = ws[u][k] * (xs[u][k] * inv);
            cg_store8(yr + c, yv);
        }
    }
    for (int c = c0 + RC * stride; c < cols; c += stride) {
        float xv[8], wv[8];
        cg_load8(xr + c, xv);
        cg_load8(w + c, wv);
#pragma unroll
        for (int k = 0; k < 8; ++k) xv[k] = wv[k] * (xv[k] * inv);
        cg_store8(yr + c, xv);
    }
}
// LayerNorm's second pass over one 8-element chunk: v2 += (x − mean)² element by element, in order.
__device__ __forceinline__ void cg_add_sq_dev8(float& v2, const float* xv, float mean) {
#pragma unroll
    for (int k = 0; k < 8; ++k) {
        const float d = xv[k] - mean;
        v2 += d * d;
    }
}
// Copies 8 elements of T unchanged (16 or 32 bytes).
template <typename T> __device__ __forceinline__ void cg_copy8(T* dst, const T* src) {
#pragma unroll
    for (int k = 0; k < (int)(8 * sizeof(T) / 16); ++k) ((cg_v16*)dst)[k] = ((const cg_v16*)src)[k];
}
// x rounded to T and widened back (the value a store to T followed by a load gives).
template <typename T> __device__ __forceinline__ float cg_round(float x) { return to_f32(from_f32<T>(x)); }
