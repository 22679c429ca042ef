// attention.cu: the simple (correct-first) multi-head attention with the KV-base splice and the
// head-averaged probe. Spec: kernels/src/attention.rs; read its header for the shapes.
//
// Columns are the nf fresh rows followed by the nb base rows selected by b_rows. One block per
// (query row, head): scores for every column in shared memory (f32), softmax in f32, then the weighted sum
// of V. Bidirectional, or causal by position (column position ≤ query position). A query with no visible
// column gets a zero output and probe; non-finite scores propagate (NaN-propagating max, as the CPU op).
// Summation orders follow the CPU reference where it is cheap to (not the softmax normaliser: a block sum).
//
// Probe: attn_probe_maps builds row_of (nq: the scratch slot of each probed query row, its last occurrence
// in query_rows, else -1) and probe_cols (n_pc: the first column whose position equals key_pos[j], else
// -1); both are computed grid-wide (session 3's one-block version scanned serially on one SM). Each probed block writes its head's probabilities to scratch (slot, heads, n_pc);
// attn_probe_reduce averages the heads, summed in order.

// NaN-propagating max (the CPU reference's rule): NaN if either operand is NaN.
__device__ __forceinline__ float nan_max(float a, float b) { return a != a ? a : (b != b ? b : fmaxf(a, b)); }

template <typename T>
__device__ void attention_simple_k(const T* q, const int* q_pos, const T* k, const T* v, const int* kv_pos,
                                   const T* bk, const T* bv, const int* b_rows, const int* b_pos, T* out,
                                   const int* probe_row_of, const int* probe_cols, float* probe_scratch, int nf,
                                   int nb, int nb_total, int heads, int kv_heads, int d, int causal, int n_pc,
                                   float scale, const int* row_list) {
    extern __shared__ float smem[];
    float* red = smem;       // 32
    float* qs = smem + 32;   // d
    float* s = qs + d;       // nf + nb
    // row_list (optional): the block computes query row row_list[blockIdx.x] (the probe-only launch that
    // follows attention_tiled passes probe.query_rows and out = null).
    const int i = row_list != nullptr ? row_list[blockIdx.x] : blockIdx.x, h = blockIdx.y;
    const int tid = threadIdx.x, bd = blockDim.x;
    const int kh = h / (heads / kv_heads);
    const long long qc = (long long)heads * d, kc = (long long)kv_heads * d;
    const int ncols = nf + nb;
    const int qp = q_pos[i];
    for (int t = tid; t < d; t += bd) qs[t] = to_f32(q[i * qc + h * d + t]);
    __syncthreads();

    // Visibility is kept apart from the scores (a genuine -inf or NaN score is not a masked column):
    // masked columns hold a meaningless 0 score and are skipped through CG_VISIBLE below.
    const int lane = tid & 31, warp = tid >> 5, nw = bd >> 5;
    float n_visible = 0.0f;
    for (int c = warp; c < ncols; c += nw) {
        const T* kr;
        int pos;
        bool valid = true;
        if (c < nf) {
            kr = k + c * kc + kh * d;
            pos = kv_pos[c];
        } else {
            const int r = b_rows[c - nf];
            pos = b_pos[c - nf];
            valid = r >= 0 && r < nb_total;
            kr = bk + (valid ? r : 0) * kc + kh * d;
        }
        const bool vis = valid && !(causal && pos > qp);
        float dot = 0.0f;
        if (vis)
            for (int t = lane; t < d; t += 32) dot += qs[t] * to_f32(kr[t]);
        dot = warp_sum(dot);
        if (lane == 0) {
            s[c] = dot * scale;
            if (vis) n_visible += 1.0f;
        }
    }
    n_visible = block_sum(n_visible, red);  // also orders the score stores before the reads below
    T* o = out != nullptr ? out + i * qc + h * d : nullptr;
    float* pdst = nullptr;
    if (probe_row_of != nullptr) {
        const int r = probe_row_of[i];
        if (r >= 0) pdst = probe_scratch + ((long long)r * heads + h) * n_pc;
    }
    if (n_visible == 0.0f) {  // nothing visible (uniform across the block): zero output and probe
        if (out != nullptr)
            for (int t = tid; t < d; t += bd) o[t] = from_f32<T>(0.0f);
        if (pdst != nullptr)
            for (int j = tid; j < n_pc; j += bd) pdst[j] = 0.0f;
        return;
    }
    // Visibility of column c, recomputed from the positions (cheaper than a second shared array).
#define CG_VISIBLE(c) \
    ((c) < nf ? !(causal && kv_pos[(c)] > qp) \
              : (b_rows[(c)-nf] >= 0 && b_rows[(c)-nf] < nb_total && !(causal && b_pos[(c)-nf] > qp)))
    float m = CG_NEG_INF;
    for (int c = tid; c < ncols; c += bd)
        if (CG_VISIBLE(c)) m = nan_max(m, s[c]);
    {  // block-wide NaN-propagating max
        for (int off = 16; off > 0; off >>= 1) m = nan_max(m, __shfl_xor_sync(0xffffffffu, m, off));
        __syncthreads();
        if (lane == 0) red[warp] = m;
        __syncthreads();
        if (warp == 0) {
            float t = lane < nw ? red[lane] : CG_NEG_INF;
            for (int off = 16; off > 0; off >>= 1) t = nan_max(t, __shfl_xor_sync(0xffffffffu, t, off));
            if (lane == 0) red[0] = t;
        }
        __syncthreads();
        m = red[0];
    }
    float z = 0.0f;
    for (int c = tid; c < ncols; c += bd) {
        const float e = CG_VISIBLE(c) ? expf(s[c] - m) : 0.0f;
        s[c] = e;
        z += e;
    }
    z = block_sum(z, red);
    for (int c = tid; c < ncols; c += bd) s[c] = s[c] / z;
    __syncthreads();

    for (int t = tid; t < d && out != nullptr; t += bd) {
        float acc = 0.0f;
        for (int c = 0; c < ncols; ++c) {
            const float p = s[c];
            if (p == 0.0f) continue;
            const T* vr;
            if (c < nf) {
                vr = v + c * kc;
            } else {
                const int r = b_rows[c - nf];
                if (r < 0 || r >= nb_total) continue;  // never a column (validated by the launcher's caller)
                vr = bv + r * kc;
            }
            acc += p * to_f32(vr[kh * d + t]);
        }
        o[t] = from_f32<T>(acc);
    }
#undef CG_VISIBLE
    if (pdst != nullptr)
        for (int j = tid; j < n_pc; j += bd) {
            const int col = probe_cols[j];
            pdst[j] = col >= 0 ? s[col] : 0.0f;
        }
}

#define ATTN(T, suffix)                                                                                         \
    extern "C" __global__ void attention_simple_##suffix(                                                       \
        const T* q, const int* q_pos, const T* k, const T* v, const int* kv_pos, const T* bk, const T* bv,      \
        const int* b_rows, const int* b_pos, T* out, const int* probe_row_of, const int* probe_cols,            \
        float* probe_scratch, int nf, int nb, int nb_total, int heads, int kv_heads, int d, int causal,         \
        int n_pc, float scale, const int* row_list) {                                                           \
        cg_grid_wait();                                                                                         \
        attention_simple_k<T>(q, q_pos, k, v, kv_pos, bk, bv, b_rows, b_pos, out, probe_row_of, probe_cols,     \
                              probe_scratch, nf, nb, nb_total, heads, kv_heads, d, causal, n_pc, scale,         \
                              row_list);                                                                        \
    }
ATTN(float, f32)
ATTN(bf16, bf16)

// One block. row_of (nq), probe_cols (n_pc).
extern "C" __global__ void attn_probe_maps(const int* query_rows, int n_pr, int nq, int* row_of, const int* key_pos,
                                           int n_pc, const int* kv_pos, int nf, const int* b_pos, int nb,
                                           int* probe_cols) {
    cg_grid_wait();
    // Any grid of 256-thread blocks (the launcher: enough for one warp per probe column and one thread per
    // query row). Columns: one warp per column (grid-wide), a warp-cooperative scan, 32 candidates per step,
    // the first match wins (__ffs of the ballot). Rows: one thread per query row qi (grid-wide), the last r
    // with query_rows[r] == qi, scanning query_rows staged through shared memory (no reset, no atomics).
    __shared__ int qr_s[256];
    const int lane = threadIdx.x & 31;
    const long long gw = ((long long)blockIdx.x * blockDim.x + threadIdx.x) >> 5;
    const long long nw = ((long long)gridDim.x * blockDim.x) >> 5;
    for (long long j = gw; j < n_pc; j += nw) {
        const int p = key_pos[j];
        int col = -1;
        for (int c0 = 0; c0 < nf && col < 0; c0 += 32) {
            const int c = c0 + lane;
            const unsigned hit = __ballot_sync(0xffffffffu, c < nf && kv_pos[c] == p);
            if (hit != 0u) col = c0 + __ffs(hit) - 1;
        }
        for (int c0 = 0; c0 < nb && col < 0; c0 += 32) {
            const int c = c0 + lane;
            const unsigned hit = __ballot_sync(0xffffffffu, c < nb && b_pos[c] == p);
            if (hit != 0u) col = nf + c0 + __ffs(hit) - 1;
        }
        if (lane == 0) probe_cols[j] = col;
    }
    // Block-uniform: every thread of a block that owns query rows takes part in the staging barriers.
    for (long long base = (long long)blockIdx.x * blockDim.x; base < nq; base += (long long)gridDim.x * blockDim.x) {
        const long long qi = base + threadIdx.x;
        int last = -1;
        for (int r0 = 0; r0 < n_pr; r0 += 256) {
            __syncthreads();
            if (r0 + (int)threadIdx.x < n_pr) qr_s[threadIdx.x] = query_rows[r0 + threadIdx.x];
            __syncthreads();
            const int n = n_pr - r0 < 256 ? n_pr - r0 : 256;
            for (int t = 0; t < n; ++t)
                if (qr_s[t] == qi) last = r0 + t;
        }
        if (qi < nq) row_of[qi] = last;
    }
}

// probe (n_pr, n_pc) = Σ_h scratch[row_of[query_rows[r]], h, j] / heads: a query row listed twice gets two
// identical rows (the CPU reference's rule).
extern "C" __global__ void attn_probe_reduce(const float* scratch, const int* query_rows, const int* row_of,
                                             float* probe, int n_pr, int heads, int n_pc, int nq) {
    cg_grid_wait();
    const long long n = (long long)n_pr * n_pc;
    CG_GRID_STRIDE(idx, n) {
        const int r = (int)(idx / n_pc), j = (int)(idx % n_pc);
        const int qi = query_rows[r];
        const int slot = (qi >= 0 && qi < nq) ? row_of[qi] : -1;
        float acc = 0.0f;
        if (slot >= 0)
            for (int h = 0; h < heads; ++h) acc += scratch[((long long)slot * heads + h) * n_pc + j] / (float)heads;
        probe[idx] = acc;
    }
}

// ---------------------------------------------------------------------------------------------------------
// attention_tiled: the same contract as attention_simple (outputs only; the probe still comes from
// attention_simple launched over the probed rows), with K/V staged in shared memory once per tile of
// TQ query rows instead of once per row. CUDA cores, f32 math, online softmax. One block = (TQ query rows,
// one head), 4 warps, each warp owning TQ/4 rows; a lane owns key column `lane` of a 32-column tile for
// the scores and output dims {lane, lane+32, ...} for the weighted sum. Requires d % 32 == 0, d ≤ 128.
// Non-finite semantics follow the CPU op: NaN-propagating max; masked columns never contribute; a zero
// probability never multiplies V; a row-head whose visible scores are all -inf is NaN; no visible column
// gives zeros.
#define TQ 16
#define TK 32
template <typename T>
__device__ void attention_tiled_k(const T* q, const int* q_pos, const T* k, const T* v, const int* kv_pos,
                                  const T* bk, const T* bv, const int* b_rows, const int* b_pos, T* out, int nq,
                                  int nf, int nb, int nb_total, int heads, int kv_heads, int d, int causal,
                                  float scale) {
    extern __shared__ float smem[];
    float* Qs = smem;                  // TQ × d
    float* Ks = Qs + TQ * d;           // TK × (d + 1)
    float* Vs = Ks + TK * (d + 1);     // TK × d
    int* cpos = (int*)(Vs + TK * d);   // TK
    int* cok = cpos + TK;              // TK: column exists (in range, valid base row)
    const int h = blockIdx.y, q0 = blockIdx.x * TQ;
    const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
    const int kh = h / (heads / kv_heads);
    const long long qc = (long long)heads * d, kc = (long long)kv_heads * d;
    const int ncols = nf + nb;
    const int ndl = d / 32;  // output dims per lane (≤ 4)
    constexpr int RPW = TQ / 4;

    for (int t = tid; t < TQ * d; t += blockDim.x) {
        const int r = t / d, c = t % d;
        Qs[t] = (q0 + r < nq) ? to_f32(q[(q0 + r) * qc + h * d + c]) : 0.0f;
    }
    int qpos[RPW];
    float m[RPW], l[RPW], o[RPW][4];
    bool anyvis[RPW];
#pragma unroll
    for (int rr = 0; rr < RPW; ++rr) {
        const int i = q0 + warp * RPW + rr;
        qpos[rr] = i < nq ? q_pos[i] : 0;
        m[rr] = CG_NEG_INF;
        l[rr] = 0.0f;
        anyvis[rr] = false;
#pragma unroll
        for (int j = 0; j < 4; ++j) o[rr][j] = 0.0f;
    }

    for (int c0 = 0; c0 < ncols; c0 += TK) {
        __syncthreads();  // previous tile fully consumed (and Qs written, on the first pass)
        if (tid < TK) {
            const int c = c0 + tid;
            int ok = 0, pos = 0;
            if (c < nf) {
                ok = 1;
                pos = kv_pos[c];
            } else if (c < ncols) {
                const int r = b_rows[c - nf];
                ok = r >= 0 && r < nb_total;
                pos = b_pos[c - nf];
            }
            cpos[tid] = pos;
            cok[tid] = ok;
        }
        for (int t = tid; t < TK * d; t += blockDim.x) {
            const int cc = t / d, e = t % d, c = c0 + cc;
            float kv = 0.0f, vv = 0.0f;
            if (c < nf) {
                kv = to_f32(k[c * kc + kh * d + e]);
                vv = to_f32(v[c * kc + kh * d + e]);
            } else if (c < ncols) {
                const int r = b_rows[c - nf];
                if (r >= 0 && r < nb_total) {
                    kv = to_f32(bk[r * kc + kh * d + e]);
                    vv = to_f32(bv[r * kc + kh * d + e]);
                }
            }
            Ks[cc * (d + 1) + e] = kv;
            Vs[cc * d + e] = vv;
        }
        __syncthreads();
#pragma unroll
        for (int rr = 0; rr < RPW; ++rr) {
            const float* qr = Qs + (warp * RPW + rr) * d;
            const bool vis = cok[lane] && !(causal && cpos[lane] > qpos[rr]);
            float s = 0.0f;
            if (vis) {
                const float* kr = Ks + lane * (d + 1);
                for (int e = 0; e < d; ++e) s += qr[e] * kr[e];
                s *= scale;
            }
            float tmax = vis ? s : CG_NEG_INF;
            for (int off = 16; off > 0; off >>= 1) tmax = nan_max(tmax, __shfl_xor_sync(0xffffffffu, tmax, off));
            const bool tile_vis = __any_sync(0xffffffffu, vis);
            anyvis[rr] = anyvis[rr] || tile_vis;
            const float mn = nan_max(m[rr], tmax);
            if (!tile_vis || mn == CG_NEG_INF) continue;  // nothing to add (all-(-inf) rows: NaN at the end)
            const float alpha = m[rr] == CG_NEG_INF ? 0.0f : expf(m[rr] - mn);
            const float p = vis ? expf(s - mn) : 0.0f;
            l[rr] = l[rr] * alpha + warp_sum(p);
#pragma unroll
            for (int j = 0; j < 4; ++j) o[rr][j] *= alpha;
            for (int cc = 0; cc < TK; ++cc) {
                const float pc = __shfl_sync(0xffffffffu, p, cc);
                if (pc == 0.0f) continue;  // warp-uniform
#pragma unroll
                for (int j = 0; j < 4; ++j)
                    if (j < ndl) o[rr][j] += pc * Vs[cc * d + lane + 32 * j];
            }
            m[rr] = mn;
        }
    }
#pragma unroll
    for (int rr = 0; rr < RPW; ++rr) {
        const int i = q0 + warp * RPW + rr;
        if (i >= nq) continue;
        T* orow = out + i * qc + h * d;
        const float nan = __uint_as_float(0x7fc00000u);
#pragma unroll
        for (int j = 0; j < 4; ++j) {
            if (j >= ndl) continue;
            float val;
            if (!anyvis[rr]) val = 0.0f;
            else if (m[rr] == CG_NEG_INF) val = nan;  // every visible score was -inf: exp(-inf - -inf) is NaN
            else val = o[rr][j] / l[rr];
            orow[lane + 32 * j] = from_f32<T>(val);
        }
    }
}

#define ATTN_TILED(T, suffix)                                                                                  \
    extern "C" __global__ void attention_tiled_##suffix(                                                       \
        const T* q, const int* q_pos, const T* k, const T* v, const int* kv_pos, const T* bk, const T* bv,      \
        const int* b_rows, const int* b_pos, T* out, int nq, int nf, int nb, int nb_total, int heads,           \
        int kv_heads, int d, int causal, float scale) {                                                         \
        cg_grid_wait();                                                                                         \
        attention_tiled_k<T>(q, q_pos, k, v, kv_pos, bk, bv, b_rows, b_pos, out, nq, nf, nb, nb_total, heads,   \
                             kv_heads, d, causal, scale);                                                       \
    }
ATTN_TILED(float, f32)
ATTN_TILED(bf16, bf16)
#undef TQ
#undef TK
