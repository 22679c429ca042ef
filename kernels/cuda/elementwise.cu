// elementwise.cu: exact-erf GELU, ReLU, SwiGLU, residual add, LayerScale and dtype casts.
// Spec: kernels/src/activation.rs (CPU reference). T = float | bf16; f32 math; one rounding on store.
// In-place forms pass the same pointer as x and y (no __restrict__ on purpose).

template <typename T> __device__ void gelu_k(const T* x, T* y, long long n) {
    if ((n & 7) == 0 && cg_al16(x) && cg_al16(y)) {
        CG_GRID_STRIDE(j, n / 8) {
            float v[8];
            cg_load8(x + 8 * j, v);
#pragma unroll
            for (int k = 0; k < 8; ++k) v[k] = 0.5f * v[k] * (1.0f + erff(v[k] * 0.7071067811865476f));
            cg_store8(y + 8 * j, v);
        }
        return;
    }
    CG_GRID_STRIDE(i, n) {
        float v = to_f32(x[i]);
        y[i] = from_f32<T>(0.5f * v * (1.0f + erff(v * 0.7071067811865476f)));
    }
}

// NaN stays NaN; -0 and negatives give +0 (as the CPU reference).
template <typename T> __device__ void relu_k(const T* x, T* y, long long n) {
    CG_GRID_STRIDE(i, n) {
        float v = to_f32(x[i]);
        y[i] = from_f32<T>(v > 0.0f ? v : (v != v ? v : 0.0f));
    }
}

// silu(gate) * up, silu(g) = g / (1 + exp(-g)) (cg_silu: fast for bf16).
template <typename T> __device__ void swiglu_k(const T* gate, const T* up, T* y, long long n) {
    CG_GRID_STRIDE(i, n) {
        float g = to_f32(gate[i]);
        y[i] = from_f32<T>(cg_silu<T>(g) * to_f32(up[i]));
    }
}

// y = x + r (y may be x).
template <typename T> __device__ void add_k(const T* x, const T* r, T* y, long long n) {
    CG_GRID_STRIDE(i, n) { y[i] = from_f32<T>(to_f32(x[i]) + to_f32(r[i])); }
}

// y[r, c] = x[r, c] * gamma[c]  (x: rows × cols).
template <typename T, typename W> __device__ void layerscale_k(const T* x, const W* gamma, T* y, long long n, long long cols) {
    CG_GRID_STRIDE(i, n) { y[i] = from_f32<T>(to_f32(x[i]) * to_f32(gamma[i % cols])); }
}

template <typename S, typename D> __device__ void cast_k(const S* x, D* y, long long n) {
    CG_GRID_STRIDE(i, n) { y[i] = from_f32<D>(to_f32(x[i])); }
}

#define UNARY(name, T, suffix) \
    extern "C" __global__ void name##_##suffix(const T* x, T* y, long long n) { cg_grid_wait(); name##_k<T>(x, y, n); }
UNARY(gelu, float, f32)
UNARY(gelu, bf16, bf16)
UNARY(relu, float, f32)
UNARY(relu, bf16, bf16)

extern "C" __global__ void swiglu_f32(const float* g, const float* u, float* y, long long n) { cg_grid_wait(); swiglu_k<float>(g, u, y, n); }
extern "C" __global__ void swiglu_bf16(const bf16* g, const bf16* u, bf16* y, long long n) { cg_grid_wait(); swiglu_k<bf16>(g, u, y, n); }
extern "C" __global__ void add_f32(const float* x, const float* r, float* y, long long n) { cg_grid_wait(); add_k<float>(x, r, y, n); }
extern "C" __global__ void add_bf16(const bf16* x, const bf16* r, bf16* y, long long n) { cg_grid_wait(); add_k<bf16>(x, r, y, n); }

extern "C" __global__ void layerscale_f32(const float* x, const float* g, float* y, long long n, long long cols) {
    cg_grid_wait();
    layerscale_k<float, float>(x, g, y, n, cols);
}
extern "C" __global__ void layerscale_bf16(const bf16* x, const bf16* g, bf16* y, long long n, long long cols) {
    cg_grid_wait();
    layerscale_k<bf16, bf16>(x, g, y, n, cols);
}
extern "C" __global__ void layerscale_bf16_wf32(const bf16* x, const float* g, bf16* y, long long n, long long cols) {
    cg_grid_wait();
    layerscale_k<bf16, float>(x, g, y, n, cols);
}

extern "C" __global__ void cast_f32_bf16(const float* x, bf16* y, long long n) { cg_grid_wait(); cast_k<float, bf16>(x, y, n); }
extern "C" __global__ void cast_bf16_f32(const bf16* x, float* y, long long n) { cg_grid_wait(); cast_k<bf16, float>(x, y, n); }
