// attention_flash.cu: flash-style tensor-core attention (bf16 Q/K/V, f32 softmax and accumulation, bf16
// output) with the KV-base splice, and the probe kernel that recomputes QKᵀ for the probed rows from the
// row statistics the main kernel saves. Spec: kernels/src/attention.rs; launcher:
// kernels/src/cuda/attention_flash.rs. Needs sm_80+ (mma.sync m16n8k16 bf16, ldmatrix, cp.async).
//
// attention_flash_bf16_d<DP>: DP = head_dim rounded up to 16 (DP ∈ {16, 32, 64, 80, 128}; d itself is a
// multiple of 8 with DP - 16 < d ≤ DP; the columns d..DP are zero-filled in shared memory).
//   grid (⌈nq/BM⌉, heads, sequences), NW warps of MT m-tiles (BM = 16·NW·MT query rows, 32·NW threads; the
//   exported kernels use MT = 1 and NW = FL_NW = 4, 5 (_w5) and 8 (_w8)); warp w owns query rows
//   16·(w·MT + mi) + 0..15, mi < MT, of the CTA's BM. q and the fresh k/v are read with the row strides
//   q_rs / kv_rs (a fused qkv buffer needs no split).
//   Columns (fresh rows then the base rows selected by b_rows) go through shared memory in tiles of 64,
//   gathered by cp.async (16 bytes) straight from the fresh or base K/V rows, double-buffered (the copy of
//   tile t+1 is issued after the barrier that opens tile t, and overlaps tile t's math). Shared memory:
//   buffers [K0][V0][K1][V1], tiles of 64×(DP+8) bf16 (rows padded by 16 bytes: conflict-free ldmatrix; with
//   MT = 1 the Q tile, BM ≤ 128 rows, aliases K1+V1 until its fragments are in registers; with MT > 1 it
//   follows V1, BM×(DP+8) bf16, and its fragments are re-read per key tile) + 2×64 positions + 2×64
//   column-valid flags; MT = 1: DP = 128 70656 bytes (the launcher raises the dynamic limit), DP = 64 37888.
//   The ldmatrix of the K (V) fragments for step i+2 is issued before the two mma of step i (measured:
//   no faster than loading each just before its mma, which ptxas already schedules early; kept, same
//   arithmetic and order, bitwise equal).
//   S = Q·Kᵀ and O += P·V with mma.sync.m16n8k16 (bf16 in, f32 accumulate); Q fragments stay in registers;
//   K via ldmatrix, V via ldmatrix.trans; P is rounded to bf16 for the P·V product (the normaliser l is
//   summed from the f32 probabilities). Online softmax in the log2 domain (scores × scale·log2 e, ex2).
//   Semantics (CPU op): masked columns (causal by position; missing/invalid columns) never contribute; a
//   NaN score makes the row-head NaN; a row-head whose visible scores are all −inf is NaN; no visible
//   column gives zeros. Known difference: a non-finite V value at a visible column whose probability is
//   exactly 0, or at a causally masked column, gives NaN here (0·inf in the tensor core), where the CPU op
//   skips that column.
//   stat_m / stat_l (optional, nq×heads f32 each): the row-head's running max m (log2 domain) and the sum
//   l of ex2(s − m); l = −1 when no column is visible. attn_flash_probe_bf16 reads them.
//
// attn_flash_probe_bf16: grid (⌈n_pr/8⌉, heads, ⌈n_pc/64⌉), 256 threads; d ≤ 128; q and the fresh k read
// with the main kernel's row strides q_rs / kv_rs (the base k rows are kv_heads·d apart). For probe row r (query row
// query_rows[r]) and probe column j (column probe_cols[j], from attn_probe_maps in attention.cu) it writes
// scratch[(r·heads + h)·n_pc + j] = ex2(s − m)/l, or 0 where there is no such column / it is masked /
// nothing is visible, or NaN where the row-head's normaliser is NaN (the CPU op's rule). attn_probe_reduce
// (attention.cu) then averages the heads.

#define FL_BN 64
// The exported kernels' configuration (attention_flash.rs: FLASH_WARPS must match FL_NW).
#define FL_NW 4
// 3 resident blocks per SM (≤ 170 registers): measured 0.049 vs 0.070 ms at 605 rows, d 128 (configuration v2,
// H200, benches/RESULTS.md session 4); the d 64/80 kernels need fewer registers than that anyway.
#define FL_MINB 3

__device__ __forceinline__ unsigned fl_smem_addr(const void* p) {
    unsigned r;
    asm("{\n\t.reg .u64 fl_t;\n\tcvta.to.shared.u64 fl_t, %1;\n\tcvt.u32.u64 %0, fl_t;\n\t}\n"
                 : "=r"(r)
                 : "l"(p));
    return r;
}

__device__ __forceinline__ void fl_cp16(unsigned dst, const void* src) {
    asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(dst), "l"(src) : "memory");
}
// 4 bytes (a column's position), through L1 (cp.async's .cg is 16 bytes only).
__device__ __forceinline__ void fl_cp4(unsigned dst, const void* src) {
    asm volatile("cp.async.ca.shared.global [%0], [%1], 4;\n" ::"r"(dst), "l"(src) : "memory");
}
__device__ __forceinline__ void fl_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
__device__ __forceinline__ void fl_wait1() { asm volatile("cp.async.wait_group 1;\n" ::: "memory"); }
__device__ __forceinline__ void fl_wait0() { asm volatile("cp.async.wait_group 0;\n" ::: "memory"); }

__device__ __forceinline__ void fl_ldm_x4(unsigned addr, unsigned& r0, unsigned& r1, unsigned& r2, unsigned& r3) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
                 : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
                 : "r"(addr)
                 : "memory");
}
__device__ __forceinline__ void fl_ldm_x4_t(unsigned addr, unsigned& r0, unsigned& r1, unsigned& r2, unsigned& r3) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0, %1, %2, %3}, [%4];\n"
                 : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
                 : "r"(addr)
                 : "memory");
}

// c (16×8 f32) += a (16×16 bf16, row) · b (16×8 bf16, col).
__device__ __forceinline__ void fl_mma(float* c, unsigned a0, unsigned a1, unsigned a2, unsigned a3, unsigned b0,
                                       unsigned b1) {
    asm volatile(
        "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, {%8, %9}, "
        "{%0, %1, %2, %3};\n"
        : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
        : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}

// Named barrier `id` (1..15; 0 is __syncthreads') over `threads` threads of the block (a multiple of 32): the key
// groups of attention_flash_k (KG > 1) synchronise their own warps with it.
__device__ __forceinline__ void fl_bar(int id, int threads) {
    asm volatile("bar.sync %0, %1;\n" ::"r"(id), "r"(threads) : "memory");
}

// Two floats to bf16x2 (round to nearest even), lo in the low half.
__device__ __forceinline__ unsigned fl_pack_bf16(float lo, float hi) {
    unsigned r;
    asm("cvt.rn.bf16x2.f32 %0, %1, %2;\n" : "=r"(r) : "f"(hi), "f"(lo));
    return r;
}

__device__ __forceinline__ float fl_ex2(float x) {
    float y;
    asm("ex2.approx.ftz.f32 %0, %1;\n" : "=f"(y) : "f"(x));
    return y;
}

__device__ __forceinline__ void fl_zero16(void* dst) {
    unsigned* z = (unsigned*)dst;
    z[0] = 0u;
    z[1] = 0u;
    z[2] = 0u;
    z[3] = 0u;
}

// wgmma (sm_90a only; used by attention_flash_hopper.cu's kernels, never instantiated elsewhere, so the sm_90
// families never see these instructions). d (64×N f32 per warpgroup, N/2 per thread in mma.sync's C layout:
// d[4j + e] is n-tile j's fragment) += A (64×16 bf16: each warp's 16 rows in mma.sync's A-fragment layout, a[4])
// · B (16×N from shared memory through the descriptor `desc`; TB = 0: K-major, 1: MN-major). N ∈ {64, 80, 128}.
template <int N, int TB>
__device__ __forceinline__ void fl_wgmma(float* d, const unsigned* a, unsigned long long desc) {
    static_assert(N == 64 || N == 80 || N == 128, "a wgmma width with no instruction below");
    if constexpr (N == 64) {
        asm volatile(
            "{\n.reg .pred p;\nsetp.ne.b32 p, %37, 0;\n"
            "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, "
            "{%32, %33, %34, %35}, %36, p, 1, 1, %38;\n}\n"
            : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31])
            : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(desc), "r"(1), "n"(TB));
    } else if constexpr (N == 80) {
        asm volatile(
            "{\n.reg .pred p;\nsetp.ne.b32 p, %45, 0;\n"
            "wgmma.mma_async.sync.aligned.m64n80k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39}, "
            "{%40, %41, %42, %43}, %44, p, 1, 1, %46;\n}\n"
            : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39])
            : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(desc), "r"(1), "n"(TB));
    } else if constexpr (N == 128) {
        asm volatile(
            "{\n.reg .pred p;\nsetp.ne.b32 p, %69, 0;\n"
            "wgmma.mma_async.sync.aligned.m64n128k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63}, "
            "{%64, %65, %66, %67}, %68, p, 1, 1, %70;\n}\n"
            : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63])
            : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(desc), "r"(1), "n"(TB));
    }
}

// The wgmma helpers' synchronisation (sm_90a; templates, so only the kernels that use them emit them):
// fl_wg_fence orders this warpgroup's register writes (accumulators, A fragments) before the wgmma that
// follow; commit closes a group of wgmma; wait<N> blocks until at most N groups are pending;
// fl_fence_async makes this thread's earlier shared-memory writes (cp.async, plain stores) visible to the
// async proxy that wgmma reads shared memory through; fl_reg_fence pins an accumulator register at this
// point of the program (the compiler must neither read it before the wait nor write it after the fence).
template <int = 0> __device__ __forceinline__ void fl_wg_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
template <int = 0> __device__ __forceinline__ void fl_wg_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
template <int N> __device__ __forceinline__ void fl_wg_wait() { asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(N) : "memory"); }
template <int = 0> __device__ __forceinline__ void fl_fence_async() { asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory"); }
template <int R> __device__ __forceinline__ void fl_reg_fence(float* x) {
#pragma unroll
    for (int i = 0; i < R; ++i) asm volatile("" : "+f"(x[i])::"memory");
}

// Queues the cp.async copies of key/value columns c0..c0+63 into one tile buffer (Ks, Vs: 64×(DP+8) bf16)
// and writes their positions and valid flags. Missing columns, invalid base rows and the padding dims
// d..DP are zero-filled with plain stores.
// LEAN ≠ 0 (the exported kernels: 2; configuration v8: 1, v9: 3; v1..v7: 0): a tile of fresh rows only with every
// dim real (d = DP: each tile of a dense launch but its last) takes a path without the per-chunk choice of
// source, zero-fill and base lookup (LEAN = 1 on the H100 at 605 rows, d 128, 5 warps: 0.0433 vs 0.0484 ms,
// bitwise equal; benches/RESULTS.md session 7). LEAN = 2 also drops the per-chunk index math where the
// block's threads are a multiple of the chunks per row.
// The 64 positions go into cpos by cp.async, in the tile's group (read only after its wait and barrier),
// where a plain load and store made warps 0–1 wait for an L2 round trip per tile before their math (and
// the block at the next barrier): ncu on an H100, session 9, put 35 % of the wgmma kernel's stall cycles
// on L1TEX scoreboard waits, and these loads were the loop's only synchronous global ones on fresh tiles.
// LEAN | FL_SYNC_POS keeps the plain load (configuration v8s: v8 as measured before, for the comparison).
// CM = 1 (attention_flash_hopper.cu's wgmma kernels), with its own lean path: instead of padded rows, the
// no-swizzle canonical layout of wgmma's shared-memory operands, 8-row × 16-byte core matrices stored contiguously (128 bytes each): column c
// (key) 8-group rg = c / 8, dim chunk ch = dim / 8 at core matrix rg·CH + ch, its row c % 8 at 16 bytes each,
// so chunk index idx = (rg·CH + ch)·8 + c % 8 is byte offset 16·idx (one cp.async per idx, 8 consecutive
// threads filling one core matrix: conflict-free stores, and a warp reading 8 rows × 64 contiguous bytes).
// The same buffer is K for S = Q·Kᵀ (B operand, K-major: the next 8 dims 128 bytes on, the next 8 keys 16·DP)
// and V for O += P·V (B operand, MN-major: the next 8 dims 128 bytes on, the next 8 keys 16·DP).
#define FL_SYNC_POS 8
// LEAN | FL_PIPE (attention_flash_k, mma.sync with one m-tile only): three K/V buffers, the next tile's S issued
// before this tile's softmax (see the main loop). fl_load_tile ignores the bit.
#define FL_PIPE 16
template <int DP, int THREADS, int LEAN_, int CM = 0>
__device__ __forceinline__ void fl_load_tile(const bf16* k, const bf16* v, const int* kv_pos, const bf16* bk,
                                             const bf16* bv, const int* b_rows, const int* b_pos, int c0, int nf,
                                             int ncols, int nb_total, long long kfc, long long kc, int koff, int d, bf16* Ks,
                                             bf16* Vs, int* cpos, int* cok, int tid) {
    constexpr int CH = DP / 8, SROW = DP + 8;
    constexpr int LEAN = LEAN_ & (FL_SYNC_POS - 1);  // FL_SYNC_POS and FL_PIPE masked off
    constexpr bool SYNC_POS = (LEAN_ & FL_SYNC_POS) != 0;
    // The lean paths' positions (fresh columns c0..c0+63, all valid).
    auto lean_pos = [&]() {
        if (tid < FL_BN) {
            if constexpr (SYNC_POS) cpos[tid] = kv_pos[c0 + tid];
            else fl_cp4(fl_smem_addr(cpos + tid), kv_pos + c0 + tid);
            cok[tid] = 1;
        }
    };
    // Chunk idx of the tile: its key row, dim chunk and shared-memory element offset in either layout.
    auto row_of = [](int idx) { return CM ? (idx >> 3) / CH * 8 + (idx & 7) : idx / CH; };
    auto chunk_of = [](int idx) { return CM ? (idx >> 3) - (idx >> 3) / CH * CH : idx - idx / CH * CH; };
    auto smem_of = [&](int idx) { return CM ? idx * 8 : row_of(idx) * SROW + chunk_of(idx) * 8; };
    if (CM && c0 + FL_BN <= nf && d == DP) {  // fresh rows only, every dim real: no per-chunk choice of source
        const unsigned ks0 = fl_smem_addr(Ks), vs0 = fl_smem_addr(Vs);
#pragma unroll
        for (int idx = tid; idx < FL_BN * CH; idx += THREADS) {
            const long long go = (long long)(c0 + row_of(idx)) * kfc + koff + chunk_of(idx) * 8;
            fl_cp16(ks0 + (unsigned)idx * 16u, k + go);
            fl_cp16(vs0 + (unsigned)idx * 16u, v + go);
        }
        lean_pos();
        return;
    }
    if (!CM && LEAN != 0 && c0 + FL_BN <= nf && d == DP) {
        const unsigned ks0 = fl_smem_addr(Ks), vs0 = fl_smem_addr(Vs);
        if constexpr (LEAN >= 2 && THREADS % CH == 0) {
            // Thread t copies chunk t % CH of rows t / CH + i·RSTEP: one column offset, rows a fixed stride
            // apart, so each copy is a pointer step and a constant shared offset (no per-chunk index math).
            constexpr int RSTEP = THREADS / CH, PASSES = (FL_BN + RSTEP - 1) / RSTEP;
            constexpr int LAST = FL_BN - (PASSES - 1) * RSTEP;  // rows of the last pass
            const int r0 = tid / CH, ch = tid - (tid / CH) * CH;
            const long long go = (long long)(c0 + r0) * kfc + koff + ch * 8, step = (long long)RSTEP * kfc;
            const bf16* kr = k + go;
            const bf16* vr = v + go;
            const unsigned so = (unsigned)(r0 * SROW + ch * 8) * 2u;
#pragma unroll
            for (int i = 0; i < PASSES; ++i) {
                const unsigned si = so + (unsigned)(i * RSTEP * SROW * 2);
                if constexpr (LEAN == 3) {
                    // The pointers stepped pass by pass and only the last pass guarded (the SASS of LEAN = 2 kept
                    // a 64-bit multiply and a tid bound per pass: benches/gpu/CUDA_NOTES.md, session 7).
                    if (i + 1 < PASSES || LAST == RSTEP || r0 < LAST) {
                        fl_cp16(ks0 + si, kr);
                        fl_cp16(vs0 + si, vr);
                    }
                    kr += step;
                    vr += step;
                } else if (FL_BN % RSTEP == 0 || r0 + i * RSTEP < FL_BN) {
                    fl_cp16(ks0 + si, kr + i * step);
                    fl_cp16(vs0 + si, vr + i * step);
                }
            }
        } else {
            const bf16* kr = k + (long long)c0 * kfc + koff;
            const bf16* vr = v + (long long)c0 * kfc + koff;
            for (int idx = tid; idx < FL_BN * CH; idx += THREADS) {
                const int r = idx / CH, ch = idx - (idx / CH) * CH;
                const long long go = (long long)r * kfc + ch * 8;
                const unsigned so = (unsigned)(r * SROW + ch * 8) * 2u;
                fl_cp16(ks0 + so, kr + go);
                fl_cp16(vs0 + so, vr + go);
            }
        }
        lean_pos();
        return;
    }
    for (int idx = tid; idx < FL_BN * CH; idx += THREADS) {
        const int r = row_of(idx), ch = chunk_of(idx);
        const int c = c0 + r;
        const bf16* ks = nullptr;
        const bf16* vs = nullptr;
        if (ch * 8 < d) {
            if (c < nf) {
                ks = k + (long long)c * kfc + koff + ch * 8;
                vs = v + (long long)c * kfc + koff + ch * 8;
            } else if (c < ncols) {
                const int br = b_rows[c - nf];
                if (br >= 0 && br < nb_total) {
                    ks = bk + (long long)br * kc + koff + ch * 8;
                    vs = bv + (long long)br * kc + koff + ch * 8;
                }
            }
        }
        bf16* kd = Ks + smem_of(idx);
        bf16* vd = Vs + smem_of(idx);
        if (ks != nullptr) {
            fl_cp16(fl_smem_addr(kd), ks);
            fl_cp16(fl_smem_addr(vd), vs);
        } else {
            fl_zero16(kd);
            fl_zero16(vd);
        }
    }
    // Positions as in the lean paths: a copy by cp.async where the column has one (a fresh row's kv_pos, a
    // base row's b_pos), 0 past the columns; the valid flag needs the base row index, a plain load.
    if (tid < FL_BN) {
        const int c = c0 + tid;
        const int* src = c < nf ? kv_pos + c : c < ncols ? b_pos + (c - nf) : nullptr;
        int ok = c < nf ? 1 : 0;
        if (c >= nf && c < ncols) {
            const int br = b_rows[c - nf];
            ok = (br >= 0 && br < nb_total) ? 1 : 0;
        }
        if (src == nullptr) cpos[tid] = 0;
        else if constexpr (SYNC_POS) cpos[tid] = *src;
        else fl_cp4(fl_smem_addr(cpos + tid), src);
        cok[tid] = ok;
    }
}

// A wgmma shared-memory descriptor without swizzle: start address, leading byte offset (between core
// matrices along K), stride byte offset (along M / N), each >> 4 (PTX ISA, matrix descriptor format).
__device__ __forceinline__ unsigned long long fl_desc(unsigned addr, unsigned lbo, unsigned sbo) {
    return (unsigned long long)((addr & 0x3FFFFu) >> 4) | ((unsigned long long)((lbo >> 4) & 0x3FFFu) << 16) |
           ((unsigned long long)((sbo >> 4) & 0x3FFFu) << 32);
}

// One mma accumulator fragment (4 f32) to zero.
__device__ __forceinline__ void fl_zero_acc(float* c) {
    c[0] = 0.0f;
    c[1] = 0.0f;
    c[2] = 0.0f;
    c[3] = 0.0f;
}

template <int DP, int NW, int MT, int LEAN, int WG = 0, int KG = 1>
__device__ __forceinline__ void attention_flash_k(const bf16* q, const int* q_pos, const bf16* k, const bf16* v,
                                                  const int* kv_pos, const bf16* bk, const bf16* bv,
                                                  const int* b_rows, const int* b_pos, bf16* out, float* stat_m,
                                                  float* stat_l, int nq, int nf, int nb, int nb_total, int heads,
                                                  int kv_heads, int d, int causal, float scale_log2, int q_rs,
                                                  int kv_rs, int splits, float* part) {
    constexpr int SROW = DP + 8;   // padded row (bf16 elements)
    constexpr int CH = DP / 8;     // 16-byte chunks per row
    constexpr int KS = DP / 16;    // k-steps of Q·Kᵀ
    constexpr int NT = DP / 8;     // n-tiles of the output
    constexpr int NS = FL_BN / 8;  // n-tiles of the score tile
    constexpr int BM = 16 * NW * MT, THREADS = 32 * NW;
    constexpr int TILE = FL_BN * SROW;  // one K or V buffer (bf16 elements)
    // PIPE (LEAN | FL_PIPE): the key tiles software-pipelined. Iteration `tile` issues S of tile + 1 (into sn)
    // before the softmax and P·V of `tile` (whose S, in s, the previous iteration issued), so a warp has
    // independent mma in flight through its softmax instead of a softmax that waits on its own S. K/V tile
    // t + 2 is prefetched in iteration t, so three buffers; the loop starts one iteration early (tile =
    // t_begin − 1: Q's fragments and S of t_begin only). Each iteration still waits for all its copies and
    // has one barrier, which also retires the buffer being refilled (read last in iteration t − 1).
    constexpr bool PIPE = (LEAN & FL_PIPE) != 0;
    // With WG ≠ 0 as well (g4p / g8p, attention_flash_hopper.cu) the next tile's S is an asynchronous wgmma group
    // left in flight through this tile's softmax: it is waited for with this tile's P·V group (or, in the lead-in,
    // at once), and sn is read only after that wait.
    static_assert(!PIPE || MT == 1, "the pipelined loop has one m-tile a warp");
    constexpr int NBUF = PIPE ? 3 : 2;
    // MT = 1: the Q fragments stay in registers, loaded once, and the Q tile aliases K1+V1 until then.
    // MT > 1: a warp owns MT m-tiles (each K/V fragment feeds MT mma); holding MT·KS Q fragments as well as
    // MT accumulators would not fit in 255 registers, so the Q tile gets its own region after the K/V buffers
    // and each k-step's Q fragments are re-read from it (ldmatrix) for every key tile.
    constexpr bool QREG = MT == 1;
    static_assert(!QREG || BM <= 2 * FL_BN, "the Q tile must fit in K1+V1");
    // WG ≠ 0 (attention_flash_hopper.cu, sm_90a): S and P·V by wgmma, one warpgroup (4 warps, 64 query rows)
    // per wgmma, the K/V tiles in the canonical layout (fl_load_tile with CM = 1); WG = 2 swaps V's two descriptor
    // offsets (a diagnostic of the layout reading, never exported).
    static_assert(WG == 0 || (NW % 4 == 0 && MT == 1), "a wgmma kernel is whole warpgroups of one m-tile each");
    // KG > 1 (the key-group kernels): the block is KG groups of NW warps over the same BM query rows; group kg
    // walks its own contiguous share of the key tiles with its own buffers (GROUP_BYTES each, in group order) and
    // barrier (fl_bar id 1 + kg), and after the loop groups 1..KG−1 hand their m, l, visibility and unnormalised
    // O to group 0 through shared memory (the split-KV combine, without a second launch or global partials).
    // Why: a ViT or sparse LLM launch has ≤ 1 block an SM, and the block's key tiles run one after another on 2–3
    // warps a scheduler; KG groups shorten that chain KG-fold for one combine.
    static_assert(KG == 1 || (WG == 0 && MT == 1 && !PIPE), "key groups: the mma.sync kernel, one m-tile, unpipelined");
    static_assert(KG >= 1 && KG <= 4, "at most 4 key groups (named barriers 1..4)");
    constexpr int GROUP_BYTES = 2 * NBUF * TILE * 2 + (QREG ? 0 : BM * SROW * 2) + 2 * NBUF * FL_BN * 4;
    const int kg = KG > 1 ? (int)threadIdx.x / THREADS : 0;
    extern __shared__ __align__(16) unsigned char fl_smem[];
    // [K0][V0][K1][V1]([K2][V2] with PIPE): buffer b's K at Ks0 + 2b·TILE, V one TILE later. MT = 1: Q aliases
    // the last buffer (first refilled after every warp has its Q fragments); MT > 1: BM×SROW of its own.
    bf16* Ks0 = (bf16*)(fl_smem + kg * GROUP_BYTES);
    bf16* Qs = QREG ? Ks0 + 2 * (NBUF - 1) * TILE : Ks0 + 2 * NBUF * TILE;
    int* cpos0 = (int*)(Ks0 + 2 * NBUF * TILE + (QREG ? 0 : BM * SROW));  // [NBUF][FL_BN]
    int* cok0 = cpos0 + NBUF * FL_BN;                                      // [NBUF][FL_BN]

    // Split-KV (splits > 1): block x = query tile · splits + split; split sp walks key tiles
    // [sp·T/splits, (sp+1)·T/splits) and leaves its unnormalised O, m and l in `part` for attn_flash_combine.
    const int h = blockIdx.y, q0 = (blockIdx.x / splits) * BM, sp = blockIdx.x - (blockIdx.x / splits) * splits;
    const int tid = (int)threadIdx.x - kg * THREADS, lane = tid & 31, warp = tid >> 5;  // within the group
    const int g = lane >> 2, t4 = lane & 3;
    const int kh = h / (heads / kv_heads);
    const long long qc = (long long)heads * d, kc = (long long)kv_heads * d;
    const long long qrs = q_rs, kfc = kv_rs;  // row strides of q and of the fresh k/v (≥ qc, kc)
    const int koff = kh * d;
    const int ncols = nf + nb;
    const int ntiles = (ncols + FL_BN - 1) / FL_BN;
    const int s_begin = (int)((long long)sp * ntiles / splits), s_end = (int)((long long)(sp + 1) * ntiles / splits);
    // This group's share of the split's tiles (all of them with KG = 1).
    const int t_begin = s_begin + kg * (s_end - s_begin) / KG, t_end = s_begin + (kg + 1) * (s_end - s_begin) / KG;
    // The group's barrier: the whole block with KG = 1 (the kernels as before), its own warps otherwise.
    auto group_sync = [&]() {
        if constexpr (KG > 1) fl_bar(1 + kg, THREADS);
        else __syncthreads();
    };
    const float NEG_INF = CG_NEG_INF;

    // Q tile (rows past nq and dims past d are zeros), in the same cp.async group as the first K/V tile.
    for (int idx = tid; idx < BM * CH; idx += THREADS) {
        const int r = idx / CH, ch = idx - (idx / CH) * CH;
        const int i = q0 + r;
        bf16* dst = Qs + r * SROW + ch * 8;
        if (i < nq && ch * 8 < d) fl_cp16(fl_smem_addr(dst), q + (long long)i * qrs + (long long)h * d + ch * 8);
        else fl_zero16(dst);
    }
    auto load_tile = [&](int c0, bf16* Kb, bf16* Vb, int* cpos, int* cok) {
        fl_load_tile<DP, THREADS, LEAN, WG != 0>(k, v, kv_pos, bk, bv, b_rows, b_pos, c0, nf, ncols, nb_total, kfc, kc,
                                                 koff, d, Kb, Vb, cpos, cok, tid);
    };
    if (t_begin < t_end) load_tile(t_begin * FL_BN, Ks0, Ks0 + TILE, cpos0, cok0);
    fl_commit();

    // m-tile mi of this warp: CTA rows (warp·MT + mi)·16 + 0..15; this thread's two rows are g and g + 8 of it
    // (hh = 0, 1), query row q0 + tile_row(mi) + g + 8·hh.
    auto tile_row = [&](int mi) { return (warp * MT + mi) * 16; };
    int qp[MT][2];  // their positions
    float m[MT][2], l[MT][2];  // running max (log2 domain) and this thread's partial sums
    int vis[MT][2];
    float o[MT][NT][4];
#pragma unroll
    for (int mi = 0; mi < MT; ++mi) {
#pragma unroll
        for (int hh = 0; hh < 2; ++hh) {
            const int i = q0 + tile_row(mi) + g + 8 * hh;
            qp[mi][hh] = i < nq ? q_pos[i] : 0;
            m[mi][hh] = NEG_INF;
            l[mi][hh] = 0.0f;
            vis[mi][hh] = 0;
        }
#pragma unroll
        for (int j = 0; j < NT; ++j) {
            fl_zero_acc(o[mi][j]);
        }
    }
    unsigned qf[QREG ? KS : 1][4];  // MT = 1: every k-step's Q fragments
#pragma unroll
    for (int kk = 0; kk < (QREG ? KS : 1); ++kk) {
        qf[kk][0] = 0u;
        qf[kk][1] = 0u;
        qf[kk][2] = 0u;
        qf[kk][3] = 0u;
    }
    const int mat = lane >> 3, mrow = lane & 7;  // ldmatrix: which 8×8 matrix / row this lane addresses
    // The Q fragment of m-tile mi, k-step kk (a0: rows 0-7 / k 0-7, a1: rows 8-15 / k 0-7, a2: rows 0-7 /
    // k 8-15, a3: rows 8-15 / k 8-15).
    auto q_addr = [&](int mi, int kk) {
        const int row = tile_row(mi) + mrow + (mat & 1) * 8, col = kk * 16 + (mat >> 1) * 8;
        return fl_smem_addr(Qs + row * SROW + col);
    };

    float s[MT][NS][4];   // S of this iteration's tile (PIPE: issued in the iteration before)
    float sn[MT][NS][4];  // PIPE: S of the next tile, issued in this iteration (unused otherwise)
    // The buffer tile t is loaded into: a ring of NBUF from t_begin (t ≥ t_begin − 1, the PIPE lead-in's).
    auto buf_of = [&](int t) { return PIPE ? (t - t_begin + 3) % 3 : (t - t_begin) & 1; };
    for (int tile = PIPE ? t_begin - 1 : t_begin; tile < t_end; ++tile) {
        const int buf = buf_of(tile);  // this tile's (the lead-in reads none)
        fl_wait0();       // the only outstanding group: the next tile (PIPE) or this one (and Q, on the first pass)
        if constexpr (WG != 0) fl_fence_async();  // this thread's copies and zero stores, to wgmma's proxy
        group_sync();  // ... has landed for every thread; every warp is done with the previous tile
        if constexpr (QREG) {
            if (tile == (PIPE ? t_begin - 1 : t_begin)) {
#pragma unroll
                for (int kk = 0; kk < KS; ++kk) fl_ldm_x4(q_addr(0, kk), qf[kk][0], qf[kk][1], qf[kk][2], qf[kk][3]);
                group_sync();  // Q (the last buffer) is read before a prefetch overwrites it
            }
        }
        // Prefetch tile + 1 into the other buffer (PIPE: tile + 2 into the one iteration tile − 1 read last);
        // its last readers finished before the barrier above; it overlaps this iteration's math.
        constexpr int AHEAD = PIPE ? 2 : 1;
        if (tile + AHEAD < t_end) {
            const int nb = buf_of(tile + AHEAD);
            load_tile((tile + AHEAD) * FL_BN, Ks0 + nb * 2 * TILE, Ks0 + nb * 2 * TILE + TILE, cpos0 + nb * FL_BN,
                      cok0 + nb * FL_BN);
            fl_commit();
        }
        // Shared-window byte addresses of this tile's K and V buffers (ldmatrix operands).
        const unsigned kb_s = fl_smem_addr(Ks0) + buf * (2 * TILE * 2);
        const unsigned vb_s = kb_s + TILE * 2;
        const int* cp = cpos0 + buf * FL_BN;
        const int* co = cok0 + buf * FL_BN;

        // S = Q·Kᵀ for this warp's MT × 16 rows × 64 columns: of this tile into s, or (PIPE) of the next tile
        // into sn, from its buffer.
        float(&sd)[MT][NS][4] = PIPE ? sn : s;
        const unsigned kq_s = fl_smem_addr(Ks0) + buf_of(PIPE ? tile + 1 : tile) * (2 * TILE * 2);
        if (!PIPE || tile + 1 < t_end) {
#pragma unroll
            for (int mi = 0; mi < MT; ++mi)
#pragma unroll
                for (int n = 0; n < NS; ++n) fl_zero_acc(sd[mi][n]);
            if constexpr (WG != 0) {
                // One warpgroup: S (64 × 64) += Q (64 × 16, this warp's 16 rows in registers) · K tile k-step kk.
                float* sw = &sd[0][0][0];
                fl_reg_fence<NS * 4>(sw);
                fl_wg_fence();
#pragma unroll
                for (int kk = 0; kk < KS; ++kk)
                    fl_wgmma<FL_BN, 0>(sw, qf[kk], fl_desc(kq_s + (unsigned)kk * 256u, 128u, (unsigned)DP * 16u));
                fl_wg_commit();
                if constexpr (!PIPE) {
                    fl_wg_wait<0>();
                    fl_reg_fence<NS * 4>(sw);
                }
            } else {
                // Step i = (kk, np): b0/b1 of n-tile 2np (key rows 0-7: k 0-7 / 8-15), then of n-tile 2np+1 (key rows
                // 8-15), for k-step kk.
                constexpr int QK_STEPS = KS * (NS / 2);
                auto k_addr = [&](int i) {
                    const int kk = i / (NS / 2), np = i - (i / (NS / 2)) * (NS / 2);
                    const int row = np * 16 + mrow + (mat >> 1) * 8, col = kk * 16 + (mat & 1) * 8;
                    return kq_s + (row * SROW + col) * 2;
                };
                unsigned fb[3][4];  // a ring of three steps' fragments: step i+2 is loaded before step i's mma
                unsigned qa[MT][4];  // MT > 1: this k-step's Q fragments
#pragma unroll
                for (int i = 0; i < 2 && i < QK_STEPS; ++i) fl_ldm_x4(k_addr(i), fb[i][0], fb[i][1], fb[i][2], fb[i][3]);
#pragma unroll
                for (int i = 0; i < QK_STEPS; ++i) {
                    if (i + 2 < QK_STEPS) {
                        unsigned* n = fb[(i + 2) % 3];
                        fl_ldm_x4(k_addr(i + 2), n[0], n[1], n[2], n[3]);
                    }
                    const int kk = i / (NS / 2), np = i - (i / (NS / 2)) * (NS / 2);
                    if constexpr (!QREG) {
                        if (np == 0) {
#pragma unroll
                            for (int mi = 0; mi < MT; ++mi) fl_ldm_x4(q_addr(mi, kk), qa[mi][0], qa[mi][1], qa[mi][2], qa[mi][3]);
                        }
                    }
                    const unsigned* b = fb[i % 3];
#pragma unroll
                    for (int mi = 0; mi < MT; ++mi) {
                        const unsigned* a = QREG ? qf[kk] : qa[mi];
                        fl_mma(sd[mi][2 * np], a[0], a[1], a[2], a[3], b[0], b[1]);
                        fl_mma(sd[mi][2 * np + 1], a[0], a[1], a[2], a[3], b[2], b[3]);
                    }
                }
            }
        }
        // PIPE: s ← sn at the end of each iteration; the lead-in has no tile of its own.
        auto s_next = [&]() {
            if constexpr (PIPE) {
#pragma unroll
                for (int n = 0; n < NS; ++n)
#pragma unroll
                    for (int e = 0; e < 4; ++e) s[0][n][e] = sn[0][n][e];
            }
        };
        if (PIPE && tile < t_begin) {
            if constexpr (WG != 0) {
                fl_wg_wait<0>();  // the lead-in's S (of t_begin) before sn is read
                fl_reg_fence<NS * 4>(&sn[0][0][0]);
            }
            s_next();
            continue;
        }

        // Per m-tile: mask, row max over the quad (the 4 lanes sharing a row), online-softmax update in the
        // log2 domain (p = ex2(s·scale_log2 − m), one FFMA and one ex2 per score). fmaxf skips NaN: a NaN
        // score still makes its p (and so l and O) NaN.
        const bool all_fresh = !causal && (tile + 1) * FL_BN <= nf;  // block-uniform: 64 fresh columns, all visible
        unsigned pa[MT][FL_BN / 16][4];
#pragma unroll
        for (int mi = 0; mi < MT; ++mi) {
            float mx0 = NEG_INF, mx1 = NEG_INF;
            if (all_fresh) {
                vis[mi][0] = 1;
                vis[mi][1] = 1;
#pragma unroll
                for (int n = 0; n < NS; ++n) {
#pragma unroll
                    for (int e = 0; e < 2; ++e) {
                        mx0 = fmaxf(mx0, s[mi][n][e]);
                        mx1 = fmaxf(mx1, s[mi][n][2 + e]);
                    }
                }
            } else {
#pragma unroll
                for (int n = 0; n < NS; ++n) {
#pragma unroll
                    for (int e = 0; e < 2; ++e) {
                        const int cc = n * 8 + 2 * t4 + e;
                        const int ok = co[cc], pos = cp[cc];
                        const int v0 = ok && !(causal && pos > qp[mi][0]);
                        const int v1 = ok && !(causal && pos > qp[mi][1]);
                        vis[mi][0] |= v0;
                        vis[mi][1] |= v1;
                        s[mi][n][e] = v0 ? s[mi][n][e] : NEG_INF;
                        s[mi][n][2 + e] = v1 ? s[mi][n][2 + e] : NEG_INF;
                        mx0 = fmaxf(mx0, s[mi][n][e]);
                        mx1 = fmaxf(mx1, s[mi][n][2 + e]);
                    }
                }
            }
            mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffffu, mx0, 1));
            mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffffu, mx0, 2));
            mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffffu, mx1, 1));
            mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffffu, mx1, 2));
            // The max of the raw scores, scaled, is the max of the scaled scores (scale_log2 > 0 and rounding
            // are monotonic), so the scale folds into the exponent's FFMA below: ex2(s·scale − mu).
            const float mn0 = fmaxf(m[mi][0], mx0 * scale_log2), mn1 = fmaxf(m[mi][1], mx1 * scale_log2);
            // Nothing finite seen yet: subtract 0 so that exp2 of the -inf entries is 0, not NaN.
            const float mu0 = mn0 == NEG_INF ? 0.0f : mn0, mu1 = mn1 == NEG_INF ? 0.0f : mn1;
            const float al0 = fl_ex2(m[mi][0] - mu0), al1 = fl_ex2(m[mi][1] - mu1);
            float rs0 = 0.0f, rs1 = 0.0f;
#pragma unroll
            for (int n = 0; n < NS; ++n) {
                s[mi][n][0] = fl_ex2(fmaf(s[mi][n][0], scale_log2, -mu0));
                s[mi][n][1] = fl_ex2(fmaf(s[mi][n][1], scale_log2, -mu0));
                s[mi][n][2] = fl_ex2(fmaf(s[mi][n][2], scale_log2, -mu1));
                s[mi][n][3] = fl_ex2(fmaf(s[mi][n][3], scale_log2, -mu1));
                rs0 += s[mi][n][0] + s[mi][n][1];
                rs1 += s[mi][n][2] + s[mi][n][3];
            }
            l[mi][0] = l[mi][0] * al0 + rs0;
            l[mi][1] = l[mi][1] * al1 + rs1;
            m[mi][0] = mn0;
            m[mi][1] = mn1;
#pragma unroll
            for (int j = 0; j < NT; ++j) {
                o[mi][j][0] *= al0;
                o[mi][j][1] *= al0;
                o[mi][j][2] *= al1;
                o[mi][j][3] *= al1;
            }
            // P's accumulator layout is the A-fragment layout of the P·V mma (two n-tiles per k-step).
#pragma unroll
            for (int kk = 0; kk < FL_BN / 16; ++kk) {
                pa[mi][kk][0] = fl_pack_bf16(s[mi][2 * kk][0], s[mi][2 * kk][1]);
                pa[mi][kk][1] = fl_pack_bf16(s[mi][2 * kk][2], s[mi][2 * kk][3]);
                pa[mi][kk][2] = fl_pack_bf16(s[mi][2 * kk + 1][0], s[mi][2 * kk + 1][1]);
                pa[mi][kk][3] = fl_pack_bf16(s[mi][2 * kk + 1][2], s[mi][2 * kk + 1][3]);
            }
        }

        if constexpr (WG != 0) {
            // O (64 × DP) += P (64 × 16 keys, registers) · V tile k-step kk (MN-major: dims contiguous).
            float* od = &o[0][0][0];
            constexpr unsigned VL = WG == 2 ? 128u : (unsigned)DP * 16u, VS = WG == 2 ? (unsigned)DP * 16u : 128u;
            fl_reg_fence<NT * 4>(od);
            fl_wg_fence();
#pragma unroll
            for (int kk = 0; kk < FL_BN / 16; ++kk)
                fl_wgmma<DP, 1>(od, pa[0][kk], fl_desc(vb_s + (unsigned)kk * (unsigned)DP * 32u, VL, VS));
            fl_wg_commit();
            fl_wg_wait<0>();  // PIPE: the next tile's S group as well
            fl_reg_fence<NT * 4>(od);
            if constexpr (PIPE) fl_reg_fence<NS * 4>(&sn[0][0][0]);
        } else {
            // O += P·V. Step i = (kk, np), transposed: b0/b1 of dims 16np..+7 (key rows 0-7 / 8-15), then of dims
            // 16np+8..+15.
            constexpr int PV_STEPS = (FL_BN / 16) * (NT / 2);
            auto v_addr = [&](int i) {
                const int kk = i / (NT / 2), np = i - (i / (NT / 2)) * (NT / 2);
                const int row = kk * 16 + mrow + (mat & 1) * 8, col = np * 16 + (mat >> 1) * 8;
                return vb_s + (row * SROW + col) * 2;
            };
            unsigned vf[3][4];  // the same ring for the V fragments
#pragma unroll
            for (int i = 0; i < 2 && i < PV_STEPS; ++i) fl_ldm_x4_t(v_addr(i), vf[i][0], vf[i][1], vf[i][2], vf[i][3]);
#pragma unroll
            for (int i = 0; i < PV_STEPS; ++i) {
                if (i + 2 < PV_STEPS) {
                    unsigned* n = vf[(i + 2) % 3];
                    fl_ldm_x4_t(v_addr(i + 2), n[0], n[1], n[2], n[3]);
                }
                const int kk = i / (NT / 2), np = i - (i / (NT / 2)) * (NT / 2);
                const unsigned* b = vf[i % 3];
#pragma unroll
                for (int mi = 0; mi < MT; ++mi) {
                    const unsigned* a = pa[mi][kk];
                    fl_mma(o[mi][2 * np], a[0], a[1], a[2], a[3], b[0], b[1]);
                    fl_mma(o[mi][2 * np + 1], a[0], a[1], a[2], a[3], b[2], b[3]);
                }
            }
        }
        s_next();
    }
    fl_wait0();  // no copy may still be in flight at exit (an empty range: the Q tile)
    if constexpr (KG > 1) {
        // Groups 1..KG−1 store, lane by lane in the layout they hold them, O's NT·4 accumulators, m (2), this
        // thread's partial l (2) and the visibility flags (2) into their own K/V buffers, [warp][slot][lane]
        // (coalesced, conflict-free); group 0 merges each into its registers as attn_flash_combine merges splits:
        // M = max(m, m'), O = O·ex2(m − M) + O'·ex2(m' − M), l likewise (subtracting 0 when M = −inf, so that
        // groups with nothing finite add 0); then only group 0 goes on to the epilogue.
        constexpr int SLOT = NT * 4 + 6;
        static_assert(NW * 32 * SLOT * 4 <= 2 * NBUF * TILE * 2, "the hand-over fits in a group's K/V buffers");
        if (kg > 0) {
            group_sync();  // every warp of this group is done reading its buffers
            float* x = (float*)Ks0 + warp * SLOT * 32 + lane;
#pragma unroll
            for (int j = 0; j < NT; ++j)
#pragma unroll
                for (int e = 0; e < 4; ++e) x[(4 * j + e) * 32] = o[0][j][e];
#pragma unroll
            for (int hh = 0; hh < 2; ++hh) {
                x[(NT * 4 + hh) * 32] = m[0][hh];
                x[(NT * 4 + 2 + hh) * 32] = l[0][hh];
                x[(NT * 4 + 4 + hh) * 32] = __uint_as_float((unsigned)vis[0][hh]);
            }
        }
        __syncthreads();
        if (kg > 0) return;
#pragma unroll 1
        for (int gsrc = 1; gsrc < KG; ++gsrc) {
            const float* x = (const float*)(fl_smem + gsrc * GROUP_BYTES) + warp * SLOT * 32 + lane;
#pragma unroll
            for (int hh = 0; hh < 2; ++hh) {
                const float m2 = x[(NT * 4 + hh) * 32], l2 = x[(NT * 4 + 2 + hh) * 32];
                const float mn = fmaxf(m[0][hh], m2);
                const float mu = mn == NEG_INF ? 0.0f : mn;
                const float a1 = fl_ex2(m[0][hh] - mu), a2 = fl_ex2(m2 - mu);
                l[0][hh] = l[0][hh] * a1 + l2 * a2;
#pragma unroll
                for (int j = 0; j < NT; ++j) {
                    o[0][j][2 * hh] = o[0][j][2 * hh] * a1 + x[(4 * j + 2 * hh) * 32] * a2;
                    o[0][j][2 * hh + 1] = o[0][j][2 * hh + 1] * a1 + x[(4 * j + 2 * hh + 1) * 32] * a2;
                }
                m[0][hh] = mn;
                vis[0][hh] |= (int)__float_as_uint(x[(NT * 4 + 4 + hh) * 32]);
            }
        }
    }

    const float nan = __uint_as_float(0x7fc00000u);
    float* po = nullptr;
    float* pm = nullptr;
    float* pl = nullptr;
    if (part != nullptr) {  // split-KV: this split's unnormalised O, m and l (−1: no visible column)
        po = part + (long long)sp * nq * qc;
        pm = part + (long long)splits * nq * qc + (long long)sp * nq * heads;
        pl = pm + (long long)splits * nq * heads;
    }
    // The quad's partial sums and visibility, every lane taking part (no lane has left yet).
    float lq[MT][2];
    int vq[MT][2];
#pragma unroll
    for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int hh = 0; hh < 2; ++hh) {
            float lt = l[mi][hh];
            lt += __shfl_xor_sync(0xffffffffu, lt, 1);
            lt += __shfl_xor_sync(0xffffffffu, lt, 2);
            int vt = vis[mi][hh];
            vt |= __shfl_xor_sync(0xffffffffu, vt, 1);
            vt |= __shfl_xor_sync(0xffffffffu, vt, 2);
            lq[mi][hh] = lt;
            vq[mi][hh] = vt;
        }
#pragma unroll
    for (int mi = 0; mi < MT; ++mi) {
#pragma unroll
        for (int hh = 0; hh < 2; ++hh) {
            const float lt = lq[mi][hh];
            const int vt = vq[mi][hh];
            const int i = q0 + tile_row(mi) + g + 8 * hh;
            if (i >= nq) continue;
            const float mt = m[mi][hh];
            if (part != nullptr) {
                float* orow = po + (long long)i * qc + (long long)h * d;
#pragma unroll
                for (int j = 0; j < NT; ++j) {
                    const int col = j * 8 + 2 * t4;
                    if (col >= d) continue;
                    orow[col] = o[mi][j][2 * hh];
                    orow[col + 1] = o[mi][j][2 * hh + 1];
                }
                if (t4 == 0) {
                    pm[(long long)i * heads + h] = mt;
                    pl[(long long)i * heads + h] = vt ? lt : -1.0f;
                }
                continue;
            }
            const float inv = 1.0f / lt;
            bf16* orow = out + (long long)i * qc + (long long)h * d;
#pragma unroll
            for (int j = 0; j < NT; ++j) {
                const int col = j * 8 + 2 * t4;
                if (col >= d) continue;  // d is a multiple of 8: col + 1 < d as well
                float x0, x1;
                if (!vt) {
                    x0 = 0.0f;
                    x1 = 0.0f;
                } else if (mt == NEG_INF) {  // every visible score was -inf
                    x0 = nan;
                    x1 = nan;
                } else {
                    x0 = o[mi][j][2 * hh] * inv;
                    x1 = o[mi][j][2 * hh + 1] * inv;
                }
                const bf16 y0 = from_f32<bf16>(x0), y1 = from_f32<bf16>(x1);
                *(unsigned*)(orow + col) = (unsigned)y0.bits | ((unsigned)y1.bits << 16);
            }
            if (stat_m != nullptr && t4 == 0) {
                stat_m[(long long)i * heads + h] = mt;
                stat_l[(long long)i * heads + h] = vt ? lt : -1.0f;
            }
        }
    }
}

// Batched: blockIdx.z selects one of gridDim.z independent sequences whose q, k and v start zstride_in
// elements apart and whose out starts zstride apart (the ViT's views; 0 and one z-block otherwise); stats
// are then nq·heads apart. q_rs / kv_rs: the row strides of q and of the fresh k/v in elements (heads·d and
// kv_heads·d for separate tensors; 3·heads·d when q, k and v are the column blocks of one fused qkv GEMM
// output, which the ViTs pass without a split kernel). The base k/v rows are always kv_heads·d apart.
// splits > 1: grid x = ⌈nq/BM⌉·splits, the results go to `part` (attn_flash_combine writes out and the stats),
// sequence z's partials splits·nq·heads·(d + 2) floats after z − 1's; splits = 1 and part = null otherwise.
// ATTN_FLASH_KERNEL_XW(name, DP, NW, MT, LEAN, WG, MINB): one entry point (WG: attention_flash_k's wgmma
// switch). ATTN_FLASH_KERNEL_X(name, DP, NW, MT, LEAN, MINB): one mma.sync entry point of NW warps with MT
// m-tiles of 16 query rows each (BM = 16·NW·MT rows per block), the lean tile loader LEAN (0..3, | FL_SYNC_POS); MINB =
// minimum resident blocks per SM asked of the register allocator (__launch_bounds__). ATTN_FLASH_KERNEL_MT(name, DP, NW, MT, MINB): not
// lean; ATTN_FLASH_KERNEL(name, DP, NW, MINB): not lean, MT = 1.
#define ATTN_FLASH_KERNEL_XG(NAME, DP, NW, MT, LEAN, WG, KG, MINB)                                         \
    extern "C" __global__ void __launch_bounds__(32 * (NW) * (KG), MINB) NAME(                                 \
        const bf16* q, const int* q_pos, const bf16* k, const bf16* v, const int* kv_pos, const bf16* bk,       \
        const bf16* bv, const int* b_rows, const int* b_pos, bf16* out, float* stat_m, float* stat_l, int nq,  \
        int nf, int nb, int nb_total, int heads, int kv_heads, int d, int causal, float scale_log2,            \
        long long zstride, long long zstride_in, int q_rs, int kv_rs, int splits, float* part) {               \
        cg_grid_wait();                                                                                       \
        const long long zo = (long long)blockIdx.z * zstride, zi = (long long)blockIdx.z * zstride_in;        \
        const long long zs = (long long)blockIdx.z * nq * heads;                                               \
        const long long zp = (long long)blockIdx.z * splits * nq * heads * (d + 2); /* a sequence's partials */ \
        attention_flash_k<DP, NW, MT, LEAN, WG, KG>(q + zi, q_pos, k + zi, v + zi, kv_pos, bk, bv, b_rows, b_pos, \
                                                out + zo, stat_m != nullptr ? stat_m + zs : nullptr,            \
                                                stat_l != nullptr ? stat_l + zs : nullptr, nq, nf, nb,          \
                                                nb_total, heads, kv_heads, d, causal, scale_log2, q_rs, kv_rs,  \
                                                splits, part != nullptr ? part + zp : nullptr);                 \
    }
#define ATTN_FLASH_KERNEL_XW(NAME, DP, NW, MT, LEAN, WG, MINB) ATTN_FLASH_KERNEL_XG(NAME, DP, NW, MT, LEAN, WG, 1, MINB)
#define ATTN_FLASH_KERNEL_X(NAME, DP, NW, MT, LEAN, MINB) ATTN_FLASH_KERNEL_XW(NAME, DP, NW, MT, LEAN, 0, MINB)
// ATTN_FLASH_KERNEL_KG(name, DP, NW, KG): the key-group kernels (KG groups of NW warps, the lean loader, one
// block per SM asked: 32·NW·KG threads).
#define ATTN_FLASH_KERNEL_KG(NAME, DP, NW, KG) ATTN_FLASH_KERNEL_XG(NAME, DP, NW, 1, 2, 0, KG, 1)
// ATTN_FLASH_KERNEL_WG(name, DP, NW, WG, MINB): the wgmma kernels (attention_flash_hopper.cu, sm_90a only).
#define ATTN_FLASH_KERNEL_WG(NAME, DP, NW, WG, MINB) ATTN_FLASH_KERNEL_XW(NAME, DP, NW, 1, 0, WG, MINB)
#define ATTN_FLASH_KERNEL_MT(NAME, DP, NW, MT, MINB) ATTN_FLASH_KERNEL_X(NAME, DP, NW, MT, 0, MINB)
#define ATTN_FLASH_KERNEL(NAME, DP, NW, MINB) ATTN_FLASH_KERNEL_X(NAME, DP, NW, 1, 0, MINB)
#define ATTN_FLASH(DP) ATTN_FLASH_KERNEL_X(attention_flash_bf16_d##DP, DP, FL_NW, 1, 2, FL_MINB)
ATTN_FLASH(16)
ATTN_FLASH(32)
ATTN_FLASH(64)
ATTN_FLASH(80)
ATTN_FLASH(128)
// 5 warps (80 query rows, 2 blocks per SM: ≤ 204 registers) and 8 warps (128 rows, 1 block per SM): the
// launcher picks among these and the 4-warp kernels by the warps each SM ends up holding
// (attention_flash.rs: flash_kernel_for). 605 dense rows: 8 tiles of 80 → 256 blocks, ≤ 2 per SM (10 warps)
// where tiles of 64 put 3 blocks (12 warps) on some SMs.
ATTN_FLASH_KERNEL_X(attention_flash_w5_bf16_d64, 64, 5, 1, 2, 2)
ATTN_FLASH_KERNEL_X(attention_flash_w5_bf16_d80, 80, 5, 1, 2, 2)
ATTN_FLASH_KERNEL_X(attention_flash_w5_bf16_d128, 128, 5, 1, 2, 2)
ATTN_FLASH_KERNEL_X(attention_flash_w8_bf16_d64, 64, 8, 1, 2, 1)
ATTN_FLASH_KERNEL_X(attention_flash_w8_bf16_d128, 128, 8, 1, 2, 1)
// Two key groups (attention_flash_k's KG) of 4, 5 or 6 warps: 64, 80 or 96 query rows a block, each group half
// the key tiles; the launcher takes them where one block per SM holds the whole launch and there are ≥ 4 key
// tiles (attention_flash.rs: GROUP_CONFIGS; the decoder's sparse launches since session 16, not the ViTs').
// 384 threads (6 warps × 2) leave ≤ 170 registers a thread, the 4-warp kernels' bound; shared memory
// 2 × flash_smem_bytes (DP 128: 141 312 bytes, so one block an SM).
ATTN_FLASH_KERNEL_KG(attention_flash_k2_bf16_d64, 64, 4, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2_bf16_d80, 80, 4, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2_bf16_d128, 128, 4, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2w5_bf16_d64, 64, 5, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2w5_bf16_d80, 80, 5, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2w5_bf16_d128, 128, 5, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2w6_bf16_d64, 64, 6, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2w6_bf16_d80, 80, 6, 2)
ATTN_FLASH_KERNEL_KG(attention_flash_k2w6_bf16_d128, 128, 6, 2)

// attn_flash_combine: merges the splits of a split-KV launch. One warp per (row i, head h), 4 per block; grid y
// = the sequences (the ViTs' views: partials splits·nq·heads·(d + 2) floats apart, out zstride elements apart,
// stats nq·heads apart, as the main kernel's grid z):
//   M = max of m_s over the splits with a visible column (l_s ≥ 0), L = Σ l_s·ex2(m_s − M),
//   out = Σ O_s·ex2(m_s − M) / L in bf16, stat_m = M, stat_l = L (when stats are asked for).
// The unsplit kernel's rules: no visible column anywhere → zeros (l = −1); every visible score −inf → NaN
// (l = 0); a NaN score makes l, and so the row-head, NaN.
extern "C" __global__ void attn_flash_combine(const float* part, int splits, bf16* out, float* stat_m, float* stat_l,
                                              int nq, int heads, int d, long long zstride) {
    cg_grid_wait();
    const long long z = blockIdx.y;
    part += z * splits * nq * heads * (d + 2);
    out += z * zstride;
    if (stat_m != nullptr) {
        stat_m += z * nq * heads;
        stat_l += z * nq * heads;
    }
    const int lane = threadIdx.x & 31;
    const long long w = (long long)blockIdx.x * (blockDim.x >> 5) + (threadIdx.x >> 5);
    if (w >= (long long)nq * heads) return;
    const long long qc = (long long)heads * d;
    const long long i = w / heads, h = w - (w / heads) * heads;
    const float* pm = part + (long long)splits * nq * qc;
    const float* pl = pm + (long long)splits * nq * heads;
    const float NEG_INF = CG_NEG_INF;
    float M = NEG_INF;
    int vis = 0;
    for (int s = 0; s < splits; ++s) {
        const long long at = (long long)s * nq * heads + w;
        if (pl[at] >= 0.0f || pl[at] != pl[at]) {  // visible (a NaN l is visible too)
            vis = 1;
            M = fmaxf(M, pm[at]);
        }
    }
    // M = −inf: every visible score was −inf or NaN; each l_s is then 0 or NaN and L their sum (no rescale).
    float L = 0.0f;
    for (int s = 0; s < splits; ++s) {
        const long long at = (long long)s * nq * heads + w;
        const float ls = pl[at];
        if (ls >= 0.0f || ls != ls) L += M == NEG_INF ? ls : ls * fl_ex2(pm[at] - M);
    }
    const float nan = __uint_as_float(0x7fc00000u);
    const float inv = 1.0f / L;
    bf16* orow = out + i * qc + h * d;
    for (int c = lane; c < d; c += 32) {
        float x = 0.0f;
        if (vis && M == NEG_INF) {
            x = nan;
        } else if (vis) {
            float acc = 0.0f;
            for (int s = 0; s < splits; ++s) {
                const long long at = (long long)s * nq * heads + w;
                const float ls = pl[at];
                if (ls >= 0.0f || ls != ls) acc += part[(long long)s * nq * qc + i * qc + h * d + c] * fl_ex2(pm[at] - M);
            }
            x = acc * inv;
        }
        orow[c] = from_f32<bf16>(x);
    }
    if (stat_m != nullptr && lane == 0) {
        stat_m[w] = M;
        stat_l[w] = vis ? L : -1.0f;
    }
}

// ---------------------------------------------------------------------------------------------------------
// The probe: recomputes the probed rows' scores against the probed columns only (f32 math on the bf16
// inputs) and normalises them with the main kernel's saved (m, l). A block = 8 probe rows × 64 probe columns
// of one head (grid (⌈n_pr/8⌉, heads, ⌈n_pc/64⌉), 256 threads): the 8 query rows and the 64 key rows are
// staged in shared memory as f32 (key rows padded to 129: thread c reads row c, conflict-free), then thread
// (g, c) computes rows 2g, 2g+1 against column c and the 64 threads of a row write 64 consecutive slots.
#define FLP_ROWS 8
#define FLP_COLS 64
#define FLP_DMAX 128
extern "C" __global__ void __launch_bounds__(256) attn_flash_probe_bf16(
    const bf16* q, const int* q_pos, const bf16* k, const int* kv_pos, const bf16* bk, const int* b_rows,
    const int* b_pos, const int* query_rows, const int* probe_cols, const float* stat_m, const float* stat_l,
    float* scratch, int nq, int n_pr, int n_pc, int nf, int nb, int nb_total, int heads, int kv_heads, int d,
    int causal, float scale_log2, int q_rs, int kv_rs) {
    cg_grid_wait();
    __shared__ float qs[FLP_ROWS][FLP_DMAX];
    __shared__ float ks[FLP_COLS][FLP_DMAX + 1];
    __shared__ int qi_s[FLP_ROWS], qp_s[FLP_ROWS];
    __shared__ float m_s[FLP_ROWS], l_s[FLP_ROWS];
    __shared__ long long kr_s[FLP_COLS];  // element offset of the key row in k (src 1) or bk (src 2)
    __shared__ int src_s[FLP_COLS], pos_s[FLP_COLS];  // src: −1 no such column, 0 no row (invalid base), 1, 2
    const int h = blockIdx.y, rbase = blockIdx.x * FLP_ROWS, jbase = blockIdx.z * FLP_COLS;
    const int tid = threadIdx.x;
    const int kh = h / (heads / kv_heads);
    const long long kc = (long long)kv_heads * d;  // base rows
    for (int t = tid; t < FLP_ROWS * FLP_DMAX; t += blockDim.x) {
        const int rr = t / FLP_DMAX, e = t - (t / FLP_DMAX) * FLP_DMAX;
        const int r = rbase + rr;
        const int qi = r < n_pr ? query_rows[r] : -1;
        const bool ok = qi >= 0 && qi < nq && e < d;
        qs[rr][e] = ok ? to_f32(q[(long long)qi * q_rs + (long long)h * d + e]) : 0.0f;
    }
    if (tid < FLP_ROWS) {
        const int r = rbase + tid;
        const int qi = r < n_pr ? query_rows[r] : -1;
        const bool ok = qi >= 0 && qi < nq;
        qi_s[tid] = ok ? qi : -1;
        m_s[tid] = ok ? stat_m[(long long)qi * heads + h] : 0.0f;
        l_s[tid] = ok ? stat_l[(long long)qi * heads + h] : -1.0f;
        qp_s[tid] = ok ? q_pos[qi] : 0;
    } else if (tid >= 32 && tid < 32 + FLP_COLS) {
        const int c = tid - 32, j = jbase + c;
        const int col = j < n_pc ? probe_cols[j] : -1;
        int src = -1, pos = 0;
        long long off = 0;
        if (col >= 0 && col < nf) {
            src = 1;
            off = (long long)col * kv_rs + (long long)kh * d;
            pos = kv_pos[col];
        } else if (col >= nf && col < nf + nb) {
            const int br = b_rows[col - nf];
            src = (br >= 0 && br < nb_total) ? 2 : 0;
            if (src == 2) off = (long long)br * kc + (long long)kh * d;
            pos = b_pos[col - nf];
        }
        src_s[c] = src;
        pos_s[c] = pos;
        kr_s[c] = off;
    }
    __syncthreads();
    for (int t = tid; t < FLP_COLS * d; t += blockDim.x) {
        const int c = t / d, e = t - (t / d) * d;
        const int src = src_s[c];
        ks[c][e] = src == 1 ? to_f32(k[kr_s[c] + e]) : src == 2 ? to_f32(bk[kr_s[c] + e]) : 0.0f;
    }
    __syncthreads();
    const int c = tid & (FLP_COLS - 1), g = tid / FLP_COLS;  // 4 groups of 2 rows
    const int j = jbase + c;
    float dot0 = 0.0f, dot1 = 0.0f;
    for (int e = 0; e < d; ++e) {
        const float kv = ks[c][e];
        dot0 += qs[2 * g][e] * kv;
        dot1 += qs[2 * g + 1][e] * kv;
    }
    const float nan = __uint_as_float(0x7fc00000u);
    const float inf = __uint_as_float(0x7f800000u);
#pragma unroll
    for (int u = 0; u < 2; ++u) {
        const int rr = 2 * g + u, r = rbase + rr;
        if (r >= n_pr || j >= n_pc) continue;
        const int qi = qi_s[rr], src = src_s[c];
        float p = 0.0f;
        if (qi >= 0 && src >= 0) {
            const float m = m_s[rr], l = l_s[rr];
            if (l < 0.0f) p = 0.0f;  // nothing visible
            else if (l != l || m != m || m == inf || m == -inf) p = nan;  // the CPU's z is NaN
            else if (src == 0 || (causal && pos_s[c] > qp_s[rr])) p = 0.0f;
            else p = fl_ex2(fmaf(u == 0 ? dot0 : dot1, scale_log2, -m)) / l;  // the main kernel's FFMA
        }
        scratch[((long long)r * heads + h) * n_pc + j] = p;
    }
}
#undef FLP_ROWS
#undef FLP_COLS
#undef FLP_DMAX
