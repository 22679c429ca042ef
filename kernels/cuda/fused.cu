// fused.cu: the fused kernels of the graph-captured forwards (service/src/model/gpu_*.rs). Each one replaces
// a chain of tensor-API ops and computes exactly what that chain computes (same f32 formulas, same roundings
// to T at the same points), so the graph path equals the op-by-op path. T = float | bf16, W = weight type.
//
// qkv_rope_inplace: the fused QKV GEMM's output (rows, (hq + 2·hkv)·d), RoPE (rotate-half, rope.cu's formula)
//   applied to its q and k heads in place (v left where it is), so the flash kernel reads q, k and v with
//   the qkv row stride: one pass over q and k (2/3 of the row) where a split into separate q, k, v tensors
//   read the whole row and wrote it again. Each thread reads and writes only its own (i, i + d/2) pairs, so
//   the update in place is race-free. When `kv_dst` is not null, row r's post-RoPE k and v are also written
//   to row kv_dst[r] of kc / vc (the per-layer K/V collection of a dense pass; −1 = not collected). One block
//   per row.
// swiglu_cat: gu (rows, 2·inter) = [gate | up] → y (rows, inter) = silu(gate)·up (common.cuh's cg_silu, as elementwise.cu's).
// residual_layernorm: x += (g ? round(r·g) : r) (rounded: layerscale then add), then, when y is not null,
//   y = layernorm(x)·w + b (norm.cu's two-pass formula). One block per row. x, r and y rows are `ld` ≥ cols
//   elements apart: ld > cols is a narrower backbone's rows in the zero-padded batch of both ViTs (columns
//   from cols on are neither read nor written).
// vit_assemble: the ViT token matrix of several views at once: for view v, row j < npre is prefix[j] and
//   row npre + i is round(patches[v·np + i] + pos[i]) (the add of the patch embedding and pos_embed); x's
//   rows `ld` apart, as above.

// qkv_rope_inplace's tasks a thread (launcher: kernels/src/cuda/launch.rs, rope_grid_rows, must match).
#define ROPE_TASKS 2
// One row of qkv_rope_inplace's vector path. Task t: head t / chunks (q heads, then k), dims i0 = 8·(t % chunks)
// .. +8 and their partners i0 + half; kcr: the row's K/V-collection k row or null. Member functions forced
// inline: as lambdas called from several sites, clang kept their captures in local memory.
template <typename T> struct RopeRow {
    T* xr;
    T* kcr;
    int d, half, chunks, hq;
    __device__ __forceinline__ void load(int t, float* a, float* b) const {
        const int h = t / chunks, i0 = (t - h * chunks) * 8;
        cg_load8(xr + h * d + i0, a);
        cg_load8(xr + h * d + i0 + half, b);
    }
    __device__ __forceinline__ void rotate(int t, const float* a, const float* b, const float* s_sin,
                                           const float* s_cos) const {
        const int h = t / chunks, i0 = (t - h * chunks) * 8;
        T* x = xr + h * d;
        float lo[8], hi[8];
#pragma unroll
        for (int j = 0; j < 8; ++j) {
            const float sn = s_sin[i0 + j], cs = s_cos[i0 + j];
            lo[j] = a[j] * cs - b[j] * sn;
            hi[j] = b[j] * cs + a[j] * sn;
        }
        cg_store8(x + i0, lo);
        cg_store8(x + i0 + half, hi);
        if (h >= hq && kcr != nullptr) {
            cg_store8(kcr + (h - hq) * d + i0, lo);
            cg_store8(kcr + (h - hq) * d + i0 + half, hi);
        }
    }
};
template <typename T>
__device__ void qkv_rope_inplace_k(T* qkv, const int* pos, const float* inv_freq, int hq, int hkv, int d,
                                   const int* kv_dst, T* kc, T* vc) {
    const long long row = blockIdx.x;
    const int qd = hq * d, kd = hkv * d, half = d / 2;
    T* xr = qkv + row * (long long)(qd + 2 * kd);  // hq q heads, then hkv k heads (contiguous), then v
    const int dst = kv_dst != nullptr ? kv_dst[row] : -1;
    T* kcr = dst >= 0 ? kc + (long long)dst * kd : nullptr;
    T* vcr = dst >= 0 ? vc + (long long)dst * kd : nullptr;
    const float p = (float)pos[row];
    // d % 16 == 0 makes every row and head start 16-byte aligned when qkv (and kc, vc) are.
    const bool vec = (d & 15) == 0 && half <= 128 && cg_al16(qkv) && (kcr == nullptr || (cg_al16(kc) && cg_al16(vc)));
    if (vec) {
        // One sincos per (row, frequency), shared by all q and k heads (the scalar loop recomputes it per head:
        // the same call on the same arguments, so the same values).
        __shared__ float s_sin[128], s_cos[128];
        const int chunks = half / 8, tasks = (hq + hkv) * chunks;
        // A thread's first ROPE_TASKS tasks (the launcher's block: tasks / ROPE_TASKS threads, so all of them)
        // have their loads issued before the sincos and the barrier, so their latency overlaps them; with one
        // task a thread the OFT rows were 512-thread blocks, 4 an SM, and 605 rows took two waves.
        const RopeRow<T> rr{xr, kcr, d, half, chunks, hq};
        float a[ROPE_TASKS][8], b[ROPE_TASKS][8];
#pragma unroll
        for (int u = 0; u < ROPE_TASKS; ++u)
            if (threadIdx.x + u * blockDim.x < tasks) rr.load(threadIdx.x + u * blockDim.x, a[u], b[u]);
        for (int i = threadIdx.x; i < half; i += blockDim.x) sincosf(p * inv_freq[i], &s_sin[i], &s_cos[i]);
        __syncthreads();
#pragma unroll
        for (int u = 0; u < ROPE_TASKS; ++u)
            if (threadIdx.x + u * blockDim.x < tasks) rr.rotate(threadIdx.x + u * blockDim.x, a[u], b[u], s_sin, s_cos);
        for (int t = threadIdx.x + ROPE_TASKS * blockDim.x; t < tasks; t += blockDim.x) {
            float a1[8], b1[8];
            rr.load(t, a1, b1);
            rr.rotate(t, a1, b1, s_sin, s_cos);
        }
        if (vcr != nullptr)
            for (int c = threadIdx.x * 8; c < kd; c += blockDim.x * 8) cg_copy8(vcr + c, xr + qd + kd + c);
        return;
    }
    // q and k heads as one list of (hq + hkv) heads, threads over (head, i < half) pairs.
    for (int t = threadIdx.x; t < (hq + hkv) * half; t += blockDim.x) {
        const int h = t / half, i = t % half;
        float s, c;
        sincosf(p * inv_freq[i], &s, &c);
        T* x = xr + h * d;
        const float a = to_f32(x[i]), b = to_f32(x[i + half]);
        const T lo = from_f32<T>(a * c - b * s), hi = from_f32<T>(b * c + a * s);
        x[i] = lo;
        x[i + half] = hi;
        if (h >= hq && kcr != nullptr) {
            kcr[(h - hq) * d + i] = lo;
            kcr[(h - hq) * d + i + half] = hi;
        }
    }
    if (vcr != nullptr)
        for (int c = threadIdx.x; c < kd; c += blockDim.x) vcr[c] = xr[qd + kd + c];
}

template <typename T> __device__ void swiglu_cat_k(const T* gu, T* y, long long rows, int inter) {
    const long long n = rows * inter;
    if ((inter & 7) == 0 && cg_al16(gu) && cg_al16(y)) {
        const int per = inter / 8;
        CG_GRID_STRIDE(j, rows * per) {
            // 32-bit division where the index fits (every OFT shape: 605 × 1376 chunks); a 64-bit one is a
            // subroutine of ≈ 70 instructions in a kernel that has ≈ 60 others a chunk.
            const long long r = j <= 0xffffffffll ? (long long)((unsigned)j / (unsigned)per) : j / per;
            const int c = (int)(j - r * per) * 8;
            const T* row = gu + r * 2 * inter;
            float g[8], u[8];
            cg_load8(row + c, g);
            cg_load8(row + inter + c, u);
#pragma unroll
            for (int k = 0; k < 8; ++k) g[k] = cg_silu<T>(g[k]) * u[k];
            cg_store8(y + r * inter + c, g);
        }
        return;
    }
    CG_GRID_STRIDE(i, n) {
        const long long r = i / inter;
        const int c = (int)(i - r * inter);
        const T* row = gu + r * 2 * inter;
        const float g = to_f32(row[c]);
        y[i] = from_f32<T>(cg_silu<T>(g) * to_f32(row[inter + c]));
    }
}

template <typename T, typename W>
__device__ void residual_layernorm_k(T* x, const T* r, const W* g, const W* w, const W* b, T* y, int cols, int ld,
                                     float eps) {
    __shared__ float sh[32];
    const long long row = blockIdx.x;
    T* xr = x + row * ld;
    const T* rr = r + row * ld;
    const bool vec = (cols & 7) == 0 && (ld & 7) == 0 && cg_al16(x) && cg_al16(r) && (g == nullptr || cg_al16(g)) &&
                     (y == nullptr || (cg_al16(y) && cg_al16(w) && cg_al16(b)));
    if (vec) {
        // cg_chunk8's ownership (common.cuh): a thread reads back only what it wrote; its first chunk stays in
        // registers for the two later passes (the values stored, already rounded to T: a re-read's numbers).
        // The launcher gives a thread one chunk (cols / 8 threads), so the norm's w and b for it are loaded
        // with x, r and g, before the reductions: after them they were one more L2 round trip on every row's
        // way out (≈ 5 µs a launch, 98 launches in the two ViTs).
        const int c0 = threadIdx.x * 8;
        const bool norm = y != nullptr && c0 < cols;
        float x0[8], w0[8], b0[8];
        if (norm) {
            cg_load8(w + c0, w0);
            cg_load8(b + c0, b0);
        }
        float s = 0.0f;
        for (int c = c0; c < cols; c += blockDim.x * 8) {
            float xv[8], rv[8], gv[8];
            cg_load8(xr + c, xv);
            cg_load8(rr + c, rv);
            if (g != nullptr) {
                cg_load8(g + c, gv);
#pragma unroll
                for (int k = 0; k < 8; ++k) rv[k] = cg_round<T>(rv[k] * gv[k]);
            }
#pragma unroll
            for (int k = 0; k < 8; ++k) {
                xv[k] = cg_round<T>(xv[k] + rv[k]);
                s += xv[k];
                if (c == c0) x0[k] = xv[k];
            }
            cg_store8(xr + c, xv);
        }
        if (y == nullptr) return;
        T* yr = y + row * ld;
        const float mean = block_sum(s, sh) / (float)cols;
        float v2 = 0.0f;
        for (int c = c0; c < cols; c += blockDim.x * 8) {
            float xv[8];
            cg_chunk8(xr, c, c0, x0, xv);
            cg_add_sq_dev8(v2, xv, mean);
        }
        const float var = block_sum(v2, sh) / (float)cols;
        const float inv = 1.0f / sqrtf(var + eps);
        for (int c = c0; c < cols; c += blockDim.x * 8) {
            float xv[8], wv[8], bv[8];
            cg_chunk8(xr, c, c0, x0, xv);
            cg_chunk8(w, c, c0, w0, wv);
            cg_chunk8(b, c, c0, b0, bv);
#pragma unroll
            for (int k = 0; k < 8; ++k) xv[k] = (xv[k] - mean) * inv * wv[k] + bv[k];
            cg_store8(yr + c, xv);
        }
        return;
    }
    float s = 0.0f;
    for (int c = threadIdx.x; c < cols; c += blockDim.x) {
        const float rv = g != nullptr ? to_f32(from_f32<T>(to_f32(rr[c]) * to_f32(g[c]))) : to_f32(rr[c]);
        const T h = from_f32<T>(to_f32(xr[c]) + rv);
        xr[c] = h;
        s += to_f32(h);
    }
    if (y == nullptr) return;
    T* yr = y + row * ld;
    const float mean = block_sum(s, sh) / (float)cols;  // its barriers order the stores to xr before the reads
    float v2 = 0.0f;
    for (int c = threadIdx.x; c < cols; c += blockDim.x) {
        const float d = to_f32(xr[c]) - mean;
        v2 += d * d;
    }
    const float var = block_sum(v2, sh) / (float)cols;
    const float inv = 1.0f / sqrtf(var + eps);
    for (int c = threadIdx.x; c < cols; c += blockDim.x)
        yr[c] = from_f32<T>((to_f32(xr[c]) - mean) * inv * to_f32(w[c]) + to_f32(b[c]));
}

template <typename T>
__device__ void vit_assemble_k(const T* patches, const T* pos, const T* prefix, T* x, int npre, int np, int dim,
                               int ld) {
    const int per_view = npre + np;
    const long long row = blockIdx.x;  // over views · per_view
    const int v = (int)(row / per_view), j = (int)(row % per_view);
    T* xr = x + row * ld;
    if (j < npre) {
        const T* pr = prefix + (long long)j * dim;
        for (int c = threadIdx.x; c < dim; c += blockDim.x) xr[c] = pr[c];
        return;
    }
    const int i = j - npre;
    const T* pa = patches + ((long long)v * np + i) * dim;
    const T* po = pos + (long long)i * dim;
    for (int c = threadIdx.x; c < dim; c += blockDim.x) xr[c] = from_f32<T>(to_f32(pa[c]) + to_f32(po[c]));
}

#define FUSED(T, W, suffix)                                                                                     \
    extern "C" __global__ void qkv_rope_inplace_##suffix(T* qkv, const int* pos, const float* inv_freq, int hq, \
                                                         int hkv, int d, const int* kv_dst, T* kc, T* vc) {     \
        cg_grid_wait();                                                                                         \
        qkv_rope_inplace_k<T>(qkv, pos, inv_freq, hq, hkv, d, kv_dst, kc, vc);                                  \
    }                                                                                                           \
    extern "C" __global__ void swiglu_cat_##suffix(const T* gu, T* y, long long rows, int inter) {             \
        cg_grid_wait();                                                                                         \
        swiglu_cat_k<T>(gu, y, rows, inter);                                                                    \
    }                                                                                                           \
    extern "C" __global__ void residual_layernorm_##suffix(T* x, const T* r, const W* g, const W* w,            \
                                                           const W* b, T* y, int cols, int ld, float eps) {     \
        cg_grid_wait();                                                                                         \
        residual_layernorm_k<T, W>(x, r, g, w, b, y, cols, ld, eps);                                            \
    }                                                                                                           \
    extern "C" __global__ void vit_assemble_##suffix(const T* patches, const T* pos, const T* prefix, T* x,     \
                                                     int npre, int np, int dim, int ld) {                       \
        cg_grid_wait();                                                                                         \
        vit_assemble_k<T>(patches, pos, prefix, x, npre, np, dim, ld);                                          \
    }
FUSED(float, float, f32)
FUSED(bf16, float, bf16)
