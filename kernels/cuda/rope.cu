// rope.cu: rotary position embedding, rotate-half convention, one position id per row from a device i32
// buffer. Spec: kernels/src/rope.rs. inv_freq (head_dim/2) f32 is computed on the host by rope::inv_freq,
// so the angle f = pos · inv_freq[i] is bit-identical to the CPU reference; sin/cos use accurate sincosf.
// x: (rows, heads·head_dim), in place. One block per row, threads over (head, i < half) pairs.

template <typename T>
__device__ void rope_k(T* x, const int* pos, const float* inv_freq, int heads, int head_dim) {
    const long long row = blockIdx.x;
    const int half = head_dim / 2;
    const float p = (float)pos[row];
    T* xr = x + row * (long long)heads * head_dim;
    for (int t = threadIdx.x; t < heads * half; t += blockDim.x) {
        const int h = t / half, i = t % half;
        float s, c;
        sincosf(p * inv_freq[i], &s, &c);
        T* v = xr + h * head_dim;
        const float a = to_f32(v[i]), b = to_f32(v[i + half]);
        v[i] = from_f32<T>(a * c - b * s);
        v[i + half] = from_f32<T>(b * c + a * s);
    }
}

extern "C" __global__ void rope_f32(float* x, const int* pos, const float* inv_freq, int heads, int head_dim) {
    cg_grid_wait();
    rope_k<float>(x, pos, inv_freq, heads, head_dim);
}
extern "C" __global__ void rope_bf16(bf16* x, const int* pos, const float* inv_freq, int heads, int head_dim) {
    cg_grid_wait();
    rope_k<bf16>(x, pos, inv_freq, heads, head_dim);
}
