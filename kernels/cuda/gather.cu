// gather.cu: row gather/scatter by an i32 index list, and embedding lookup. Spec: kernels/src/gather.rs.
// The launchers validate indices on the host; the kernels still never touch memory outside the buffers
// (an out-of-range index reads as a zero row / is skipped), so a bad index inside a replayed graph cannot
// corrupt memory.

// out[j] = x[idx[j]]; x (n, c), out (m, c). One block per output row.
template <typename S, typename D>
__device__ void gather_rows_k(const S* x, const int* idx, D* out, int n, int c) {
    const long long j = blockIdx.x;
    const int i = idx[j];
    D* o = out + j * c;
    if (i < 0 || i >= n) {
        for (int t = threadIdx.x; t < c; t += blockDim.x) o[t] = from_f32<D>(0.0f);
        return;
    }
    const S* s = x + (long long)i * c;
    for (int t = threadIdx.x; t < c; t += blockDim.x) o[t] = from_f32<D>(to_f32(s[t]));
}

// dst[idx[j]] = src[j]; dst (n, c), src (m, c). With repeated indices the last j wins, as in the
// sequential CPU reference: a block whose index appears again later writes nothing.
template <typename T>
__device__ void scatter_rows_k(T* dst, const T* src, const int* idx, int m, int n, int c) {
    const int j = blockIdx.x;
    const int i = idx[j];
    if (i < 0 || i >= n) return;
    int later = 0;
    for (int t = j + 1 + threadIdx.x; t < m; t += blockDim.x) later |= (idx[t] == i);
    if (__syncthreads_or(later)) return;
    T* d = dst + (long long)i * c;
    const T* s = src + (long long)j * c;
    for (int t = threadIdx.x; t < c; t += blockDim.x) d[t] = s[t];
}

#define GATHER(S, D, suffix)                                                                                   \
    extern "C" __global__ void gather_rows_##suffix(const S* x, const int* idx, D* out, int n, int c) {        \
        cg_grid_wait();                                                                                        \
        gather_rows_k<S, D>(x, idx, out, n, c);                                                                \
    }
// gather_rows_<table>_<out>; the same kernels serve the embedding lookup (table = x, ids = idx).
GATHER(float, float, f32_f32)
GATHER(bf16, bf16, bf16_bf16)
GATHER(bf16, float, bf16_f32)
GATHER(float, bf16, f32_bf16)

extern "C" __global__ void scatter_rows_f32(float* dst, const float* src, const int* idx, int m, int n, int c) {
    cg_grid_wait();
    scatter_rows_k<float>(dst, src, idx, m, n, c);
}
extern "C" __global__ void scatter_rows_bf16(bf16* dst, const bf16* src, const int* idx, int m, int n, int c) {
    cg_grid_wait();
    scatter_rows_k<bf16>(dst, src, idx, m, n, c);
}
