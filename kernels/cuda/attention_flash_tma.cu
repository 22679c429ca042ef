// attention_flash_tma.cu: the decoder's bidirectional attention over its fresh rows and, under reuse, the KV base's
// rows (no causal mask, no statistics), head_dim 128, bf16 in / f32 softmax and sums / bf16 out, for sm_90a (H100 / H200): TMA loads into
// shared memory, wgmma for both products, no per-thread address work. Compiled after hopper.cuh as its own optional
// family (kernels/src/cuda/mod.rs: TMA_FLASH_FAMILY); launched by kernels/src/cuda/attention_flash_tma.rs, which
// sends every other launch to attention_flash.cu's kernels.
//
// Why (benches/gpu/CUDA_NOTES.md, "A faster decoder attention"): at 375 rows × 375 keys × 32 heads the mma.sync
// kernels issue ≈ 6400 instructions a warp (ncu, s30a), most of them the cp.async loader's address and bound work and
// the per-tile barrier, at one instruction every ≈ 8 cycles. Here one thread queues every load as a handful of TMA
// boxes, each stage has its own mbarrier (no block-wide barrier in the key loop), and a warpgroup's key tile is
// 8 + 4 wgmma and the softmax.
//
// One CTA: 64·NQ query rows of one head, NQ warpgroups of 128 threads, each owning 64 rows (warp w of a group: rows
// 16w..16w+15, in mma.sync's fragment layout, as wgmma's accumulators land); with the key split (KS = 2) twice that
// many warpgroups, the second NQ walking the second half of the key tiles (merged at the end, below).
//   grid (⌈nq / (64·NQ)⌉, heads). Shared memory (1024-aligned: the 128-byte swizzle repeats every 1024 bytes):
//   Q: NQ × [2 boxes of 64 rows × 64 dims] (16 KB a group), loaded once;
//   ST stages of [K: 2 boxes of 64 keys × 64 dims][V: the same] (32 KB a stage), ST / KS of them a part, a part's
//   j-th key tile in its stage j % (ST / KS);
//   mbarriers: Q, full[ST] (the stage's 32 KB have landed), empty[ST] (every consumer warp of the part has finished
//   the tile: 4·NQ arrivals). Each part's first thread queues its first ST / KS tiles at once (thread 0 Q as well);
//   after its own warpgroup's P·V of a tile it waits for that stage's empty barrier and refills it with the part's
//   tile ST / KS on. With every tile resident nothing is refilled.
//   Keys past nf read as zeros (the TMA's out-of-bounds fill) and are masked to −inf in the last tile; query rows past
//   nq read as zeros and are not written.
//   The KV base (nb_total > 0): after the ⌈nf / 64⌉ fresh tiles come ⌈nb_total / 64⌉ tiles of the whole base (its rows
//   0.., through the maps tbk / tbv), and a base row is a key only if b_rows[0..nb) names it: each CTA sets a bitmap
//   of the named rows in shared memory (rows outside [0, nb_total) name nothing, as in the mma.sync kernel) while
//   its first loads are in flight, and masks the others. Attention is bidirectional, so a key's place in the order
//   does not matter; the launcher sends only launches whose b_rows are distinct (FlashRaw::base_distinct), where
//   the bitmap names the same set as the gather.
// Per key tile and warpgroup: S (64 × 64) = Q · Kᵀ as 8 m64n64k16 (both operands K-major in the swizzle the TMA
// writes; the k16 slice of dims 16kk.. is 32 bytes into its box), the online softmax in the log2 domain (the
// mma.sync kernel's arithmetic: raw row max, ex2(s·scale − m), O rescaled by ex2(m_old − m)), P rounded to bf16 in
// registers (the A-fragment layout), O (64 × 128) += P · V as 4 m64n128k16 with V MN-major (the next 64 dims are
// the next box, 8 KB on; the k16 slice of keys 16kk.. is 2048 bytes on).
// Semantics (CPU op, kernels/src/attention.rs): a NaN score makes its row-head NaN; a row-head whose scores are all
// −inf is NaN; no column at all (nf = 0) gives zeros.

#define FT_D 128
#define FT_BN 64
#define FT_BOX 8192u                 // one TMA box: 64 rows × 64 bf16 (128 bytes a row, the swizzle span)
#define FT_Q_BYTES (2u * FT_BOX)     // one warpgroup's Q: 64 rows × 128 dims
#define FT_KV_BYTES (2u * FT_BOX)    // one K or V tile: 64 keys × 128 dims
#define FT_STAGE (2u * FT_KV_BYTES)  // K then V

__device__ __forceinline__ float ft_ex2(float x) {
    float y;
    asm("ex2.approx.ftz.f32 %0, %1;\n" : "=f"(y) : "f"(x));
    return y;
}
// Two floats to bf16x2 (round to nearest even), lo in the low half.
__device__ __forceinline__ unsigned ft_pack(float lo, float hi) {
    unsigned r;
    asm("cvt.rn.bf16x2.f32 %0, %1, %2;\n" : "=r"(r) : "f"(hi), "f"(lo));
    return r;
}

// Byte offset of 16-byte chunk c (0..7) of row r in a box of 64 rows × 128 bytes in the 128-byte swizzle the TMA writes.
__device__ __forceinline__ unsigned ft_swz(int r, int c) { return (unsigned)r * 128u + ((unsigned)(c ^ (r & 7)) << 4); }

// Key tile c0.. (rows of the maps' matrix) of kv head column kcol into the stage at `st`: K's two boxes, then V's,
// counted on `bar`.
__device__ __forceinline__ void ft_load_kv(unsigned st, const HgTmaMap* tk, const HgTmaMap* tv, int kcol, int c0,
                                           unsigned bar) {
    hg_mb_expect_tx(bar, FT_STAGE);
    hg_tma2d(st, tk, kcol, c0, bar);
    hg_tma2d(st + FT_BOX, tk, kcol + 64, c0, bar);
    hg_tma2d(st + FT_KV_BYTES, tv, kcol, c0, bar);
    hg_tma2d(st + FT_KV_BYTES + FT_BOX, tv, kcol + 64, c0, bar);
}

// A warpgroup thread's two rows (g and g + 8 of its warp's 16): running max (log2 domain), partial sum of this
// thread's columns, and the last tile's rescale factors ex2(m_old − m).
struct FtRows {
    float m0, m1, l0, l1, al0, al1;
};

// Keys past nf (the last fresh tile's zero fill) and base rows the bitmap `named` does not set never contribute:
// their scores in tile t's S become −inf.
__device__ __forceinline__ void ft_mask(float (&sc)[32], int t, int nft, int nf, int t4, const unsigned* named) {
    const float NEG_INF = CG_NEG_INF;
    if (t < nft) {
        const int c0 = t * FT_BN;
        if (c0 + FT_BN > nf) {
#pragma unroll
            for (int n = 0; n < 8; ++n)
#pragma unroll
                for (int e = 0; e < 2; ++e) {
                    const bool ok = c0 + n * 8 + 2 * t4 + e < nf;
                    sc[4 * n + e] = ok ? sc[4 * n + e] : NEG_INF;
                    sc[4 * n + 2 + e] = ok ? sc[4 * n + 2 + e] : NEG_INF;
                }
        }
    } else {
        // The tile's 64 rows are two words of the bitmap (rows past nb_total have no bit set).
        const unsigned w0 = named[2 * (t - nft)], w1 = named[2 * (t - nft) + 1];
#pragma unroll
        for (int n = 0; n < 8; ++n)
#pragma unroll
            for (int e = 0; e < 2; ++e) {
                const int cc = n * 8 + 2 * t4 + e;
                const bool ok = (((cc < 32 ? w0 : w1) >> (cc & 31)) & 1u) != 0u;
                sc[4 * n + e] = ok ? sc[4 * n + e] : NEG_INF;
                sc[4 * n + 2 + e] = ok ? sc[4 * n + 2 + e] : NEG_INF;
            }
    }
}

// P (f32, in S's registers) to bf16 pairs in the A-fragment layout of the P·V product.
__device__ __forceinline__ void ft_pack_p(const float (&sc)[32], unsigned (&p)[4][4]) {
#pragma unroll
    for (int kk = 0; kk < 4; ++kk) {
        p[kk][0] = ft_pack(sc[8 * kk], sc[8 * kk + 1]);
        p[kk][1] = ft_pack(sc[8 * kk + 2], sc[8 * kk + 3]);
        p[kk][2] = ft_pack(sc[8 * kk + 4], sc[8 * kk + 5]);
        p[kk][3] = ft_pack(sc[8 * kk + 6], sc[8 * kk + 7]);
    }
}
// The online softmax of one tile's S (the mma.sync kernel's arithmetic: raw row max over the quad, ex2(s·scale − m)):
// updates st (m, l, and the factors al that O is to be rescaled by) and leaves P in bf16 in the A-fragment layout of
// the P·V product (keys 16kk.. : n-tiles 2kk, 2kk + 1). fmaxf skips NaN; a NaN score still makes its p, l and O NaN.
// PACK = false leaves P in f32 in sc (the pipelined loop packs it after the P·V in flight has landed: ft_pack_p).
template <bool PACK = true>
__device__ __forceinline__ void ft_softmax(float (&sc)[32], unsigned (&p)[4][4], FtRows& st, float scale_log2) {
    const float NEG_INF = CG_NEG_INF;
    float mx0 = NEG_INF, mx1 = NEG_INF;
#pragma unroll
    for (int n = 0; n < 8; ++n) {
        mx0 = fmaxf(mx0, fmaxf(sc[4 * n], sc[4 * n + 1]));
        mx1 = fmaxf(mx1, fmaxf(sc[4 * n + 2], sc[4 * n + 3]));
    }
    mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffffu, mx0, 1));
    mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffffu, mx0, 2));
    mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffffu, mx1, 1));
    mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffffu, mx1, 2));
    const float mn0 = fmaxf(st.m0, mx0 * scale_log2), mn1 = fmaxf(st.m1, mx1 * scale_log2);
    // Nothing finite seen yet: subtract 0 so that ex2 of the −inf entries is 0, not NaN.
    const float mu0 = mn0 == NEG_INF ? 0.0f : mn0, mu1 = mn1 == NEG_INF ? 0.0f : mn1;
    st.al0 = ft_ex2(st.m0 - mu0);
    st.al1 = ft_ex2(st.m1 - mu1);
    float rs0 = 0.0f, rs1 = 0.0f;
#pragma unroll
    for (int n = 0; n < 8; ++n) {
        sc[4 * n] = ft_ex2(fmaf(sc[4 * n], scale_log2, -mu0));
        sc[4 * n + 1] = ft_ex2(fmaf(sc[4 * n + 1], scale_log2, -mu0));
        sc[4 * n + 2] = ft_ex2(fmaf(sc[4 * n + 2], scale_log2, -mu1));
        sc[4 * n + 3] = ft_ex2(fmaf(sc[4 * n + 3], scale_log2, -mu1));
        rs0 += sc[4 * n] + sc[4 * n + 1];
        rs1 += sc[4 * n + 2] + sc[4 * n + 3];
    }
    st.l0 = st.l0 * st.al0 + rs0;
    st.l1 = st.l1 * st.al1 + rs1;
    st.m0 = mn0;
    st.m1 = mn1;
    if constexpr (PACK) ft_pack_p(sc, p);
}

// Pins a P operand's registers at this point of the program, as hg_reg_fence does an accumulator's.
__device__ __forceinline__ void ft_reg_fence_u(unsigned (&p)[4][4]) {
#pragma unroll
    for (int kk = 0; kk < 4; ++kk)
#pragma unroll
        for (int e = 0; e < 4; ++e) asm volatile("" : "+r"(p[kk][e])::"memory");
}

// O *= the last softmax's factors (row g: al0, row g + 8: al1).
__device__ __forceinline__ void ft_rescale(float (&o)[64], const FtRows& st) {
#pragma unroll
    for (int j = 0; j < 16; ++j) {
        o[4 * j] *= st.al0;
        o[4 * j + 1] *= st.al0;
        o[4 * j + 2] *= st.al1;
        o[4 * j + 3] *= st.al1;
    }
}

// Thread 0's set-up of a CTA (shared memory and the maps only, so before the grid wait: under programmatic dependent
// launch it overlaps the kernel ahead): the Q barrier at bars, then full[st] (one arrival: the producer's expect_tx)
// and empty[st] (`warps` arrivals: the warps of the part that owns the stage), and the three maps' prefetch.
__device__ __forceinline__ void ft_init_barriers(unsigned bars, int st, unsigned warps, const HgTmaMap* tq,
                                                 const HgTmaMap* tk, const HgTmaMap* tv) {
    hg_mb_init(bars, 1);
    for (int s = 0; s < st; ++s) {
        hg_mb_init(bars + 8u * (unsigned)(1 + s), 1);
        hg_mb_init(bars + 8u * (unsigned)(1 + st + s), warps);
    }
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
    asm volatile("prefetch.tensormap [%0];\n" ::"l"((unsigned long long)tq) : "memory");
    asm volatile("prefetch.tensormap [%0];\n" ::"l"((unsigned long long)tk) : "memory");
    asm volatile("prefetch.tensormap [%0];\n" ::"l"((unsigned long long)tv) : "memory");
}

// The key split's merge (KS = 2), after every warpgroup has waited for its last products (so the stages are free):
// part 1's thread j leaves its O (NO floats), m and l in the stages at mb (element e at e·P + j: consecutive threads,
// consecutive words), and part 0's thread j merges them into its own, FlashAttention's combine of two key ranges (a
// part that saw no finite score has m = −inf and weighs 0). P: the threads of a part.
template <int NO, int P> __device__ __forceinline__ void ft_park(const float (&o)[NO], const FtRows& st, float* mb, int j) {
#pragma unroll
    for (int e = 0; e < NO; ++e) mb[e * P + j] = o[e];
    mb[NO * P + j] = st.m0;
    mb[(NO + 1) * P + j] = st.m1;
    mb[(NO + 2) * P + j] = st.l0;
    mb[(NO + 3) * P + j] = st.l1;
}
template <int NO, int P> __device__ __forceinline__ void ft_merge(float (&o)[NO], FtRows& st, const float* mb, int j) {
    const float NEG_INF = CG_NEG_INF;
    const float mb0 = mb[NO * P + j], mb1 = mb[(NO + 1) * P + j];
    const float mn0 = fmaxf(st.m0, mb0), mn1 = fmaxf(st.m1, mb1);
    const float mu0 = mn0 == NEG_INF ? 0.0f : mn0, mu1 = mn1 == NEG_INF ? 0.0f : mn1;
    const float fa0 = ft_ex2(st.m0 - mu0), fa1 = ft_ex2(st.m1 - mu1);
    const float fb0 = ft_ex2(mb0 - mu0), fb1 = ft_ex2(mb1 - mu1);
    st.l0 = st.l0 * fa0 + mb[(NO + 2) * P + j] * fb0;
    st.l1 = st.l1 * fa1 + mb[(NO + 3) * P + j] * fb1;
    st.m0 = mn0;
    st.m1 = mn1;
#pragma unroll
    for (int q = 0; q < NO / 4; ++q) {
        o[4 * q] = o[4 * q] * fa0 + mb[(4 * q) * P + j] * fb0;
        o[4 * q + 1] = o[4 * q + 1] * fa0 + mb[(4 * q + 1) * P + j] * fb0;
        o[4 * q + 2] = o[4 * q + 2] * fa1 + mb[(4 * q + 2) * P + j] * fb1;
        o[4 * q + 3] = o[4 * q + 3] * fa1 + mb[(4 * q + 3) * P + j] * fb1;
    }
}

// The epilogue of a warpgroup's 64 rows: O's first CH n-tiles (8 columns each), normalised and rounded, into the
// warpgroup's Q buffer at qa (free once its last S has landed) in Q's swizzled layout (a warp's 32 words in 32 banks;
// n-tile j is 16-byte chunk j % 8 of box j / 8), then, after the warpgroup's named barrier (1 + qg; 0 is
// __syncthreads'), the rows leave as 16-byte stores: row r (query row0 + r, skipped from nq on) to out_rows + (row0 +
// r)·rs, CH chunks. The 4-byte stores from the fragments straight to global memory were ≈ 12 % of tma2's stall
// samples at 375 rows (ncu, s30d). Semantics: nf = 0 gives zeros, a row-head whose scores were all −inf NaN.
template <int CH>
__device__ __forceinline__ void ft_store_o(const float* o, const FtRows& st, int nf, unsigned qa, int qg, bf16* out_rows,
                                           long long rs, int row0, int nq) {
    const int tid = threadIdx.x, warp = (tid >> 5) & 3, lane = tid & 31, g = lane >> 2, t4 = lane & 3;
    const float NEG_INF = CG_NEG_INF;
    float l0 = st.l0, l1 = st.l1;
    const float m0 = st.m0, m1 = st.m1;
    l0 += __shfl_xor_sync(0xffffffffu, l0, 1);
    l0 += __shfl_xor_sync(0xffffffffu, l0, 2);
    l1 += __shfl_xor_sync(0xffffffffu, l1, 1);
    l1 += __shfl_xor_sync(0xffffffffu, l1, 2);
    const float nan = __uint_as_float(0x7fc00000u);
#pragma unroll
    for (int hh = 0; hh < 2; ++hh) {
        const int r = warp * 16 + g + 8 * hh;
        const float lt = hh ? l1 : l0, mt = hh ? m1 : m0;
        const float inv = 1.0f / lt;
#pragma unroll
        for (int j = 0; j < CH; ++j) {
            float x0, x1;
            if (nf == 0) {
                x0 = 0.0f;
                x1 = 0.0f;
            } else if (mt == NEG_INF) {  // every score was −inf
                x0 = nan;
                x1 = nan;
            } else {
                x0 = o[4 * j + 2 * hh] * inv;
                x1 = o[4 * j + 2 * hh + 1] * inv;
            }
            const bf16 y0 = from_f32<bf16>(x0), y1 = from_f32<bf16>(x1);
            const unsigned a = qa + (unsigned)(j >> 3) * FT_BOX + ft_swz(r, j & 7) + 4u * (unsigned)t4;
            asm volatile("st.shared.b32 [%0], %1;\n" ::"r"(a), "r"((unsigned)y0.bits | ((unsigned)y1.bits << 16))
                         : "memory");
        }
    }
    asm volatile("bar.sync %0, 128;\n" ::"r"(1 + qg) : "memory");
    const int wt = tid & 127;
#pragma unroll
    for (int it = 0; it < (64 * CH + 127) / 128; ++it) {
        const int idx = it * 128 + wt, r = idx / CH, cc = idx - r * CH;  // row r, 16-byte chunk cc
        if (idx >= 64 * CH || row0 + r >= nq) continue;
        const unsigned a = qa + (unsigned)(cc >> 3) * FT_BOX + ft_swz(r, cc & 7);
        unsigned v0, v1, v2, v3;
        asm volatile("ld.shared.v4.b32 {%0, %1, %2, %3}, [%4];\n"
                     : "=r"(v0), "=r"(v1), "=r"(v2), "=r"(v3)
                     : "r"(a)
                     : "memory");
        const bf16* dst = out_rows + (long long)(row0 + r) * rs + cc * 8;
        asm volatile("st.global.v4.b32 [%0], {%1, %2, %3, %4};\n" ::"l"(dst), "r"(v0), "r"(v1), "r"(v2), "r"(v3)
                     : "memory");
    }
}

// The most base rows the bitmap holds (the launcher's limit: attention_flash_tma.rs MAX_BASE_ROWS).
#define FT_MAX_BASE 4096

template <int NQ, int KS, int ST, bool PIPE>
__device__ __forceinline__ void attention_flash_tma_k(const HgTmaMap* tq, const HgTmaMap* tk, const HgTmaMap* tv,
                                                      const HgTmaMap* tbk, const HgTmaMap* tbv, const int* b_rows,
                                                      bf16* out, int nq, int nf, int nb, int nb_total, int heads,
                                                      int kv_heads, float scale_log2, const int* rpos,
                                                      const float2* rtab, int rtab_rows, const float* inv_freq) {
    // NQ warpgroups of query rows, each group of them KS times over: part p (warpgroups p·NQ..) walks the p-th KS-th of
    // the key tiles through stages p·ST/KS.. of its own, and the parts' O, m and l are merged in shared memory at the
    // end (KS = 2: each warpgroup's chain of S, softmax and P·V is half as long, with twice the warpgroups an SM).
    constexpr int NWG = NQ * KS, SP = ST / KS;
    static_assert(ST % KS == 0 && (KS == 1 || KS == 2) && (KS == 1 || !PIPE), "the key split: 2 parts, plain loop");
    extern __shared__ unsigned char ft_raw[];
    __shared__ unsigned ft_named[FT_MAX_BASE / 32];  // bit r: base row r is a key (b_rows names it)
    const unsigned base = (hg_smem_addr(ft_raw) + 1023u) & ~1023u;
    const unsigned sq = base, skv = sq + NQ * FT_Q_BYTES, bars = skv + ST * FT_STAGE;
    auto full = [&](int s) { return bars + 8u * (unsigned)(1 + s); };
    auto empty = [&](int s) { return bars + 8u * (unsigned)(1 + ST + s); };
    const int tid = threadIdx.x, wg = tid >> 7, lane = tid & 31, t4 = lane & 3;
    const int qg = wg % NQ, part = wg / NQ;  // this warpgroup's 64 query rows and its share of the key tiles
    const int h = blockIdx.y, kcol = (h / (heads / kv_heads)) * FT_D;
    const int q0 = blockIdx.x * 64 * NQ;
    const int nft = (nf + FT_BN - 1) / FT_BN;  // fresh tiles, then the base's
    const int ntiles = nft + (nb_total + FT_BN - 1) / FT_BN;
    // The part's tiles t0 .. t1 (part 0 takes the odd one); the part's first thread queues and refills them.
    const int per = (ntiles + KS - 1) / KS;
    const int t0 = min(ntiles, part * per), t1 = min(ntiles, t0 + per);
    const bool producer = tid == part * NQ * 128;
    const float NEG_INF = CG_NEG_INF;
    // Tile t's rows: fresh rows t·64.. or base rows (t − nft)·64.. .
    auto load = [&](int t, unsigned st, unsigned bar) {
        if (t < nft) ft_load_kv(st, tk, tv, kcol, t * FT_BN, bar);
        else ft_load_kv(st, tbk, tbv, kcol, (t - nft) * FT_BN, bar);
    };
    // Shared memory only, so before the grid wait: under programmatic dependent launch this overlaps the kernel ahead.
    if (tid == 0) ft_init_barriers(bars, ST, 4 * NQ, tq, tk, tv);
    __syncthreads();
    cg_grid_wait();  // from here on the previous kernel's writes (q, k, v, the base rows) are visible
    if (tid == 0) {
        hg_mb_expect_tx(bars, NQ * FT_Q_BYTES);
        for (int w = 0; w < NQ; ++w) {
            hg_tma2d(sq + w * FT_Q_BYTES, tq, h * FT_D, q0 + 64 * w, bars);
            hg_tma2d(sq + w * FT_Q_BYTES + FT_BOX, tq, h * FT_D + 64, q0 + 64 * w, bars);
        }
    }
    if (producer)
        for (int t = t0; t < t0 + SP && t < t1; ++t) load(t, skv + (unsigned)(part * SP + t - t0) * FT_STAGE, full(part * SP + t - t0));
    if (nb_total > 0) {
        // The bitmap of the named base rows, built while the loads above are in flight.
        const int words = 2 * ((nb_total + FT_BN - 1) / FT_BN);  // whole tiles: a tile reads its two words
        for (int w = tid; w < words; w += 128 * NWG) ft_named[w] = 0u;
        __syncthreads();
        for (int i = tid; i < nb; i += 128 * NWG) {
            const int r = b_rows[i];
            if (r >= 0 && r < nb_total) atomicOr(&ft_named[r >> 5], 1u << (r & 31));
        }
        __syncthreads();
    }
    float o[64];  // O (64 × 128): n-tile j's fragment at o[4j..4j+3] (rows g, g + 8; columns 8j + 2·t4 + {0, 1})
    float sc[32];  // S (64 × 64), the same layout over 8 n-tiles
    unsigned pa[4][4];  // P of a tile in bf16, the P·V product's A operand
#pragma unroll
    for (int i = 0; i < 64; ++i) o[i] = 0.0f;
#pragma unroll
    for (int i = 0; i < 32; ++i) sc[i] = 0.0f;
    FtRows st{NEG_INF, NEG_INF, 0.0f, 0.0f, 1.0f, 1.0f};
    const unsigned qa = sq + qg * FT_Q_BYTES;
    // Tile t (of this part: t0 <= t < t1) sits in the part's stage (t − t0) % SP, its round (t − t0) / SP.
    auto slot = [&](int t) { return part * SP + (t - t0) % SP; };
    auto stage_of = [&](int t) { return skv + (unsigned)slot(t) * FT_STAGE; };
    auto wait_full = [&](int t) { hg_mb_wait(full(slot(t)), (unsigned)((t - t0) / SP) & 1u); };
    // Tile t's S group (committed, not waited for).
    auto issue_s = [&](int t) {
        const unsigned kb = stage_of(t);
#pragma unroll
        for (int kk = 0; kk < 8; ++kk) {
            const unsigned off = (unsigned)(kk >> 2) * FT_BOX + (unsigned)(kk & 3) * 32u;
            hg_wgmma64(sc, hg_desc(qa + off), hg_desc(kb + off), kk);
        }
        hg_wg_commit();
    };
    // O += P · V of tile t (committed, not waited for).
    auto issue_pv = [&](int t, const unsigned (&p)[4][4]) {
        const unsigned vb = stage_of(t) + FT_KV_BYTES;
#pragma unroll
        for (int kk = 0; kk < 4; ++kk) hg_wgmma_rs128_mn(o, p[kk], hg_desc_mn(vb + (unsigned)kk * 2048u, FT_BOX));
        hg_wg_commit();
    };
    // Tile t's stage is free once every warp of the part has waited for both its products; the part's producer
    // refills it with t + SP.
    auto release = [&](int t) {
        if (lane == 0) hg_mb_arrive(empty(slot(t)));
        if (producer && t + SP < t1) {
            hg_mb_wait(empty(slot(t)), (unsigned)((t - t0) / SP) & 1u);
            load(t + SP, stage_of(t), full(slot(t)));
        }
        __syncwarp();  // warp 0 reconverged before its next wgmma (.aligned: the whole warp at once)
    };
    auto mask = [&](int t) { ft_mask(sc, t, nft, nf, t4, ft_named); };
    hg_mb_wait(bars, 0);
    if (rtab != nullptr) {
        // RoPE (rotate-half, rope.cu's formula) in shared memory on this CTA's Q rows and every fresh key tile: the
        // launches whose q and k columns the decoder left unrotated (`FlashRaw::rope`: its unprobed, uncollected
        // layers, which then skip qkv_rope_inplace). Dims i and i + 64 of a row sit at the same offset of its two
        // boxes (16-byte chunk c of row r at r·128 + ((c ^ r % 8) << 4) in the 128-byte swizzle), so a task is one
        // chunk: 8 pairs of one row. (cos, sin) of (position, frequency) come from rtab (rtab_rows positions × 64,
        // made by rope_table with the rope kernels' sincosf: the same bits), or from sincosf past its rows. Every
        // fresh tile is in its part's first round of stages (the launcher's condition), so its full barrier's phase
        // 0 is the one to wait for. The block barrier after the stores orders them before any wgmma (async proxy).
        const int qtasks = NQ * 64 * 8, tasks = qtasks + nft * 64 * 8;
        // Fresh tile t's stage in its part's first round (whichever part walks it).
        auto first_slot = [&](int t) { return (t / per) * SP + t % per; };
        for (int t = 0; t < nft; ++t) hg_mb_wait(full(first_slot(t)), 0u);
        for (int k = tid; k < tasks; k += 128 * NWG) {
            int r, gi;
            unsigned box;
            if (k < qtasks) {
                const int qr = k >> 3;
                r = qr & 63;
                gi = q0 + qr;
                box = sq + (unsigned)(qr >> 6) * FT_Q_BYTES;
                if (gi >= nq) continue;
            } else {
                const int kr = (k - qtasks) >> 3;
                r = kr & 63;
                gi = kr;
                box = skv + (unsigned)first_slot(kr >> 6) * FT_STAGE;
                if (gi >= nf) continue;
            }
            const int c = k & 7;
            const unsigned off = ft_swz(r, c);
            bf16* lo_p = reinterpret_cast<bf16*>(ft_raw + (box + off - hg_smem_addr(ft_raw)));
            bf16* hi_p = lo_p + FT_BOX / 2;  // the row's second box (dims 64..), FT_BOX bytes on
            float a[8], b[8], lo[8], hi[8];
            cg_load8(lo_p, a);
            cg_load8(hi_p, b);
            const int p = rpos[gi];
#pragma unroll
            for (int j = 0; j < 8; ++j) {
                float sn, cs;
                if (p >= 0 && p < rtab_rows) {
                    const float2 v = rtab[(long long)p * 64 + c * 8 + j];
                    cs = v.x;
                    sn = v.y;
                } else {
                    sincosf((float)p * inv_freq[c * 8 + j], &sn, &cs);
                }
                lo[j] = a[j] * cs - b[j] * sn;
                hi[j] = b[j] * cs + a[j] * sn;
            }
            cg_store8(lo_p, lo);
            cg_store8(hi_p, hi);
        }
        asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
        __syncthreads();
    }
    if constexpr (!PIPE) {
        for (int t = t0; t < t1; ++t) {
            wait_full(t);
            hg_reg_fence<32>(sc);
            hg_wg_fence();
            issue_s(t);
            hg_wg_wait<0>();
            hg_reg_fence<32>(sc);
            mask(t);
            ft_softmax(sc, pa, st, scale_log2);
            ft_rescale(o, st);
            hg_reg_fence<64>(o);
            hg_wg_fence();
            issue_pv(t, pa);
            hg_wg_wait<0>();
            hg_reg_fence<64>(o);
            release(t);
        }
    } else if (ntiles > 0) {
        // Software-pipelined (FlashAttention-3's intra-warpgroup overlap): tile t's S is issued with tile t − 1's P·V
        // and its softmax runs while that P·V does; O is rescaled by tile t's factor and P packed into the operand
        // registers once the P·V has landed (as FA3 converts P after its wait: no register an in-flight wgmma reads
        // is written meanwhile), so the arithmetic and its order are the unpipelined loop's.
        wait_full(0);
        hg_wg_fence();
        issue_s(0);
        hg_wg_wait<0>();
        hg_reg_fence<32>(sc);
        mask(0);
        ft_softmax(sc, pa, st, scale_log2);
        ft_rescale(o, st);
        for (int t = 1; t < ntiles; ++t) {
            wait_full(t);
            hg_reg_fence<32>(sc);
            hg_reg_fence<64>(o);
            ft_reg_fence_u(pa);
            hg_wg_fence();
            issue_s(t);
            // Each product its own fence, as CUTLASS's gemm does: ptxas counts a pipeline stage from a fence, and with
            // one fence for both it took the softmax's writes of S (after S's wait, during P·V) as writes into the
            // stage and serialised every wgmma (C7513, s30c / s30d).
            hg_wg_fence();
            issue_pv(t - 1, pa);
            hg_wg_wait<1>();  // S of t (committed first): P·V of t − 1 may still run
            hg_reg_fence<32>(sc);
            mask(t);
            ft_softmax<false>(sc, pa, st, scale_log2);
            hg_wg_wait<0>();
            hg_reg_fence<64>(o);
            // P of t − 1 is pinned here, after the wait: the packing below must not be scheduled before it while the
            // P·V that reads those registers is in flight (ptxas then serialises every wgmma: C7513, s30c).
            ft_reg_fence_u(pa);
            hg_reg_fence<32>(sc);
            release(t - 1);
            ft_rescale(o, st);
            ft_pack_p(sc, pa);
        }
        hg_reg_fence<64>(o);
        hg_wg_fence();
        issue_pv(ntiles - 1, pa);
        hg_wg_wait<0>();
        hg_reg_fence<64>(o);
        release(ntiles - 1);
    }
    if constexpr (KS == 2) {
        // Part 1's O, m and l go through the stages to part 0 (ft_park / ft_merge).
        __syncthreads();
        float* mb = reinterpret_cast<float*>(ft_raw + (skv - hg_smem_addr(ft_raw)));
        const int j = tid - part * 128 * NQ;
        if (part == 1) ft_park<64, 128 * NQ>(o, st, mb, j);
        __syncthreads();
        if (part == 1) return;
        ft_merge<64, 128 * NQ>(o, st, mb, j);
    }
    // Through this warpgroup's Q buffer (2 boxes: dims 0..63, 64..127), 16 chunks a row of 256 bytes.
    const long long qc = (long long)heads * FT_D;
    ft_store_o<16>(o, st, nf, qa, qg, out + (long long)h * FT_D, qc, q0 + qg * 64, nq);
}

// FT_KERNEL(name, NQ, KS, ST, PIPE): one entry point. rpos / rtab / rtab_rows / inv_freq: the RoPE of q and k done
// here (above; rtab null: q and k come rotated). The tensor maps (attention_flash_tma.rs): tq over q (nq rows, heads·128
// columns, its row stride), tk / tv over the fresh k / v (nf rows, kv_heads·128 columns), tbk / tbv over the base
// k / v (nb_total rows, packed; the fresh maps again when there is no base), boxes of 64 columns × 64 rows in the
// 128-byte swizzle. b_rows: nb base rows (i32; null when nb_total = 0). out: (nq, heads·128) bf16, packed.
#define FT_KERNEL(NAME, NQ, KS, ST, PIPE)                                                                          \
    extern "C" __global__ void __launch_bounds__(128 * NQ * KS, 1)                                                 \
        NAME(const __grid_constant__ HgTmaMap tq, const __grid_constant__ HgTmaMap tk,                             \
             const __grid_constant__ HgTmaMap tv, const __grid_constant__ HgTmaMap tbk,                            \
             const __grid_constant__ HgTmaMap tbv, const int* b_rows, bf16* out, int nq, int nf, int nb,           \
             int nb_total, int heads, int kv_heads, float scale_log2, const int* rpos, const float2* rtab,          \
             int rtab_rows, const float* inv_freq) {                                                               \
        attention_flash_tma_k<NQ, KS, ST, PIPE>(&tq, &tk, &tv, &tbk, &tbv, b_rows, out, nq, nf, nb, nb_total,      \
                                                heads, kv_heads, scale_log2, rpos, rtab, rtab_rows, inv_freq);     \
    }

// 2 warpgroups (128 rows) and 6 stages: 32 + 192 KB (+ 1 KB of alignment and the barriers) of the 227 KB a block may
// have; the 375-key launches keep all their tiles resident. 1 warpgroup: 16 + 192 KB.
FT_KERNEL(attention_flash_tma2_d128, 2, 1, 6, false)
FT_KERNEL(attention_flash_tma1_d128, 1, 1, 6, false)
// The same with the pipelined key loop (S of tile t issued with P·V of t − 1; benchmark configurations until measured).
FT_KERNEL(attention_flash_tma2p_d128, 2, 1, 6, true)
FT_KERNEL(attention_flash_tma1p_d128, 1, 1, 6, true)
// The key split: the same query rows with twice the warpgroups, each half of the key tiles through 3 stages of its own
// (512 threads for 128 rows: at most 128 registers a thread; 256 for 64 rows).
FT_KERNEL(attention_flash_tma2s_d128, 2, 2, 6, false)
FT_KERNEL(attention_flash_tma1s_d128, 1, 2, 6, false)

// ---- The ViTs' attention (kernels/src/cuda/attention_flash_tmav.rs): head_dim 64 (DINOv2-L) or 72 (SigLIP-SO400M) ----
// Bidirectional, no base, no RoPE, no statistics; the views are independent sequences in grid z. Why: the mma.sync
// kernels ran these launches (2 views × 16 heads × 256–261 rows) at ≈ 33 TFLOP/s, 13–17 µs a layer, and leaving them
// out of the embedding graph shortened the vision stage by 0.39 ms (H100, session 29's ablation): the same
// per-thread loader and per-tile barrier cost as the decoder's before session 30.
// One CTA: 64·NQ query rows of one (head, view), NQ warpgroups (warpgroup qg: rows 64·qg..), KS times over with the
// key split (part p: warpgroups p·NQ.., the p-th KS-th of the key tiles through stages p·ST/KS.. of its own, merged at
// the end as in the decoder kernel); grid (⌈nq / (64·NQ)⌉, heads, views). q, k and v are read through 4-D tensor maps
// (head dim, head, row, view): boxes of 64 dims × 1 head × 64 rows × 1 view in the 128-byte swizzle, zeros past the
// head dim (SigLIP's dims 72..127: the second box) and past the view's rows, so keys past nf are zeros (masked to
// −inf) and query rows past nq zeros (not written).
//   Shared memory: NQ × Q (DB boxes), ST stages of [K: DB boxes][V: DB boxes], mbarriers Q, full[ST], empty[ST] (the
//   part's 4·NQ warp arrivals). Thread 0 queues Q; each part's first thread its first ST / KS tiles, and it refills a
//   stage after its own warp has released it.
// Per key tile and warpgroup: S (64 × 64) = Q · Kᵀ over KSL k16 slices (the zero dims past d add nothing: SigLIP stops
// at dims 0..79), the decoder kernel's online softmax, O (64 × 64·DB) += P · V as 4 m64n{64·DB}k16 (SigLIP's O
// columns 72.. stay zero and are not stored). O leaves through the warpgroup's Q buffer as 16-byte chunks, DO / 8 a row.
// out: (nq, heads·DO) bf16 a view, view z at z·out_zstride elements.
template <int DB, int KSL, int DO, int ST, int NQ, int KS>
__device__ __forceinline__ void attention_flash_tmav_k(const HgTmaMap* tq, const HgTmaMap* tk, const HgTmaMap* tv,
                                                       bf16* out, int nq, int nf, int heads, int kv_heads,
                                                       long long out_zstride, float scale_log2) {
    constexpr int NO = 32 * DB;  // O (64 × 64·DB f32) over a warpgroup's 128 threads
    constexpr int SP = ST / KS;
    constexpr unsigned QB = DB * FT_BOX, STG = 2u * DB * FT_BOX;
    constexpr int CH = DO / 8;  // 16-byte chunks of an output row
    static_assert(DO % 8 == 0 && DO <= 64 * DB && KSL * 16 >= DO && KSL <= 4 * DB, "head dim against the boxes");
    static_assert(ST % KS == 0 && (KS == 1 || KS == 2) && NQ >= 1 && NQ <= 2, "the key split: 2 parts");
    extern __shared__ unsigned char ft_raw[];
    const unsigned base = (hg_smem_addr(ft_raw) + 1023u) & ~1023u;
    const unsigned sq = base, skv = sq + NQ * QB, bars = skv + ST * STG;
    auto full = [&](int s) { return bars + 8u * (unsigned)(1 + s); };
    auto empty = [&](int s) { return bars + 8u * (unsigned)(1 + ST + s); };
    const int tid = threadIdx.x, wg = tid >> 7, lane = tid & 31, t4 = lane & 3;
    const int qg = wg % NQ, part = wg / NQ;
    const int h = blockIdx.y, z = blockIdx.z, kh = h / (heads / kv_heads);
    const int q0 = blockIdx.x * 64 * NQ;
    const int ntiles = (nf + FT_BN - 1) / FT_BN;
    // The part's tiles t0 .. t1 (part 0 takes the odd one).
    const int per = (ntiles + KS - 1) / KS;
    const int t0 = min(ntiles, part * per), t1 = min(ntiles, t0 + per);
    const bool producer = tid == part * NQ * 128;
    const float NEG_INF = CG_NEG_INF;
    // Tile t (t0 <= t < t1) sits in the part's stage (t − t0) % SP, its round (t − t0) / SP.
    auto slot = [&](int t) { return part * SP + (t - t0) % SP; };
    auto stage_of = [&](int t) { return skv + (unsigned)slot(t) * STG; };
    auto load = [&](int t) {
        const unsigned st = stage_of(t), bar = full(slot(t));
        hg_mb_expect_tx(bar, STG);
#pragma unroll
        for (int b = 0; b < DB; ++b) hg_tma4d(st + b * FT_BOX, tk, 64 * b, kh, t * FT_BN, z, bar);
#pragma unroll
        for (int b = 0; b < DB; ++b) hg_tma4d(st + (DB + b) * FT_BOX, tv, 64 * b, kh, t * FT_BN, z, bar);
    };
    // Shared memory only, so before the grid wait (programmatic dependent launch overlaps the kernel ahead).
    if (tid == 0) ft_init_barriers(bars, ST, 4 * NQ, tq, tk, tv);
    __syncthreads();
    cg_grid_wait();  // the qkv GEMM's output is visible from here on
    if (tid == 0) {
        hg_mb_expect_tx(bars, NQ * QB);
#pragma unroll
        for (int w = 0; w < NQ; ++w)
#pragma unroll
            for (int b = 0; b < DB; ++b) hg_tma4d(sq + w * QB + b * FT_BOX, tq, 64 * b, h, q0 + 64 * w, z, bars);
    }
    if (producer)
        for (int t = t0; t < t0 + SP && t < t1; ++t) load(t);
    float o[NO];
    float sc[32];
    unsigned pa[4][4];
#pragma unroll
    for (int i = 0; i < NO; ++i) o[i] = 0.0f;
#pragma unroll
    for (int i = 0; i < 32; ++i) sc[i] = 0.0f;
    FtRows st{NEG_INF, NEG_INF, 0.0f, 0.0f, 1.0f, 1.0f};
    const unsigned qa = sq + qg * QB;
    hg_mb_wait(bars, 0);
    for (int t = t0; t < t1; ++t) {
        hg_mb_wait(full(slot(t)), (unsigned)((t - t0) / SP) & 1u);
        const unsigned kb = stage_of(t);
        hg_reg_fence<32>(sc);
        hg_wg_fence();
#pragma unroll
        for (int kk = 0; kk < KSL; ++kk) {
            const unsigned off = (unsigned)(kk >> 2) * FT_BOX + (unsigned)(kk & 3) * 32u;
            hg_wgmma64(sc, hg_desc(qa + off), hg_desc(kb + off), kk);
        }
        hg_wg_commit();
        hg_wg_wait<0>();
        hg_reg_fence<32>(sc);
        ft_mask(sc, t, ntiles, nf, t4, nullptr);
        ft_softmax(sc, pa, st, scale_log2);
#pragma unroll
        for (int j = 0; j < NO / 4; ++j) {
            o[4 * j] *= st.al0;
            o[4 * j + 1] *= st.al0;
            o[4 * j + 2] *= st.al1;
            o[4 * j + 3] *= st.al1;
        }
        hg_reg_fence<NO>(o);
        hg_wg_fence();
        const unsigned vb = kb + DB * FT_BOX;
#pragma unroll
        for (int kk = 0; kk < 4; ++kk) {
            if constexpr (DB == 2) hg_wgmma_rs128_mn(o, pa[kk], hg_desc_mn(vb + (unsigned)kk * 2048u, FT_BOX));
            else hg_wgmma_rs64_mn(o, pa[kk], hg_desc_mn(vb + (unsigned)kk * 2048u, FT_BOX));
        }
        hg_wg_commit();
        hg_wg_wait<0>();
        hg_reg_fence<NO>(o);
        // The stage is free once every warp of the part has both products; the part's producer refills it.
        if (lane == 0) hg_mb_arrive(empty(slot(t)));
        if (producer && t + SP < t1) {
            hg_mb_wait(empty(slot(t)), (unsigned)((t - t0) / SP) & 1u);
            load(t + SP);
        }
        __syncwarp();  // warp 0 reconverged before its next wgmma (.aligned)
    }
    if constexpr (KS == 2) {
        // Part 1's O, m and l go through the stages to part 0 (ft_park / ft_merge).
        __syncthreads();
        float* mb = reinterpret_cast<float*>(ft_raw + (skv - hg_smem_addr(ft_raw)));
        const int j = tid - part * 128 * NQ;
        if (part == 1) ft_park<NO, 128 * NQ>(o, st, mb, j);
        __syncthreads();
        if (part == 1) return;
        ft_merge<NO, 128 * NQ>(o, st, mb, j);
    }
    // O's first DO columns through the warpgroup's Q buffer, DO / 8 chunks a row.
    ft_store_o<CH>(o, st, nf, qa, qg, out + (long long)z * out_zstride + (long long)h * DO, (long long)heads * DO,
                   q0 + qg * 64, nq);
}

// FTV_KERNEL(name, DB, KSL, DO, ST, NQ, KS): tq over q, tk / tv over k / v (attention_flash_tmav.rs: dims d, heads,
// rows, views).
#define FTV_KERNEL(NAME, DB, KSL, DO, ST, NQ, KS)                                                                  \
    extern "C" __global__ void __launch_bounds__(128 * NQ * KS, 1)                                                 \
        NAME(const __grid_constant__ HgTmaMap tq, const __grid_constant__ HgTmaMap tk,                             \
             const __grid_constant__ HgTmaMap tv, bf16* out, int nq, int nf, int heads, int kv_heads,              \
             long long out_zstride, float scale_log2) {                                                            \
        attention_flash_tmav_k<DB, KSL, DO, ST, NQ, KS>(&tq, &tk, &tv, out, nq, nf, heads, kv_heads, out_zstride,  \
                                                        scale_log2);                                               \
    }

// DINOv2 (one box a row): 64-row CTAs with the 5 key tiles of 261 tokens resident (8 + 80 KB); 128-row CTAs sharing
// them (16 + 80 KB); the key split, 3 + 2 tiles through 3 stages a part (8 + 96 KB). SigLIP (two boxes a row, dims
// 72.. zero): the same three over its 4 tiles (16 + 128, 32 + 128, 16 + 128 KB: 2 + 2 tiles).
FTV_KERNEL(attention_flash_tmav_d64, 1, 4, 64, 5, 1, 1)
FTV_KERNEL(attention_flash_tmav2_d64, 1, 4, 64, 5, 2, 1)
FTV_KERNEL(attention_flash_tmavs_d64, 1, 4, 64, 6, 1, 2)
FTV_KERNEL(attention_flash_tmav_d72, 2, 5, 72, 4, 1, 1)
FTV_KERNEL(attention_flash_tmav2_d72, 2, 5, 72, 4, 2, 1)
FTV_KERNEL(attention_flash_tmavs_d72, 2, 5, 72, 4, 1, 2)
