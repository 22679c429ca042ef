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

// rope_table: tab[p·half + i] = (cos, sin)(p · inv_freq[i]) for positions p < rows, the angle and sincosf exactly as
// the kernels above and fused.cu's qkv_rope_inplace compute them (so the same bits): the table the TMA flash kernels
// rotate q and k with in shared memory (attention_flash_tma.cu). A grid-stride loop over the entries.
extern "C" __global__ void rope_table_f32(float2* tab, const float* inv_freq, int rows, int half) {
    cg_grid_wait();
    const long long n = (long long)rows * half;
    for (long long e = (long long)blockIdx.x * blockDim.x + threadIdx.x; e < n; e += (long long)gridDim.x * blockDim.x) {
        const int p = (int)(e / half), i = (int)(e % half);
        float s, c;
        sincosf((float)p * inv_freq[i], &s, &c);
        tab[e] = make_float2(c, s);
    }
}
