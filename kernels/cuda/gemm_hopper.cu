// gemm_hopper.cu: the decoder's accumulating projections, y (T × N, bf16, row stride ldy) += x (T × K, bf16,
// row-major) · W (N × K, bf16, row-major)ᵀ, as a kernel of our own (sm_90a: TMA loads, wgmma, a cluster split-K).
// Compiled for `--gpu-architecture=sm_90a` only, as its own optional family (kernels/src/cuda/mod.rs:
// HOPPER_GEMM_FAMILY); launched by kernels/src/cuda/acc_gemm.rs.
//
// Why (benches/gpu/CUDA_NOTES.md, "Why the o and down GEMMs are slow"): at 145–375 rows cuBLASLt runs the o- and
// down-projections (N = 4096) with 96 × 128 tiles, the largest that still make ≈ 132 CTAs, at ≈ 505 TFLOP/s where
// the QKV and gate/up GEMMs reach ≈ 735 with 192 × 192 or 256 × 128 tiles. Bigger tiles read fewer operand bytes
// a FLOP; to keep 132 CTAs with them the K range is split S ways, and the S partial tiles of one output tile are
// summed through distributed shared memory inside their cluster: no f32 partials in global memory, no second
// kernel, and the sum lands in y once, rounded once (y's old value + Σ partials, in f32).
//
// One CTA: a 128 (rows of x) × BN (features) tile over k-tiles [kt0, kt1) of its split (64 columns of K each).
//   grid (S, CN·ceil(ceil(N / BN) / CN), CT·ceil(ceil(T / 128) / CT)), cluster (S, CN, CT). Along x the cluster's
//   CTAs share one output tile and split its k-tiles as evenly as they divide (split q: [q·KT/S, (q+1)·KT/S)).
//   Along y (CN feature tiles, one row tile) they share x's boxes: each CTA loads 128/CN of the rows and the TMA
//   multicasts them to the CN CTAs (so the L2 serves x once for CN tiles); along z (CT row tiles, one feature
//   tile) they share W's boxes the same way, BN/CT rows each. Grid tiles past N or T are loaded as zeros and
//   write nothing (a padded grid lets CN, CT divide it).
//   384 threads: warpgroup 0's thread 0 issues the TMA loads (the rest of warpgroup 0 waits at the end);
//   warpgroups 1 and 2 each own 64 rows of the tile and issue m64nBNk16 wgmma over both operands in shared
//   memory (K-major, 128-byte swizzle, as the TMA writes them).
//   ST stages, each x's 128 × 64 and W's BN × 64 tile (the tensor maps' boxes are 128/CN × 64 and BN/CT × 64;
//   rows past T or N read as zeros, so the edges need no masks). full[s]: the stage's bytes have landed (TMA
//   transaction count: this CTA's own loads and its peers' multicasts). empty[s]: every CTA this one's loads
//   land in has finished reading the stage: one arrival a consumer warp of each (8 · (CN + CT − 1); a remote
//   arrive for the peers).
// The split-K sum: each consumer thread holds BN/2 f32 accumulators, BN/8 slots of 4 (n-tile j's fragment in
// mma.sync's C layout: rows lane/4 and lane/4 + 8 of its warp's 16, columns 8j + 2·(lane%4) + {0, 1}). Rank r
// sums the slots j ≡ r (mod S): its own registers plus the other ranks' copies, which each rank writes into its
// (by then idle) stage memory as 4 f32 at [j][consumer thread], read through DSMEM (ld.shared::cluster).

// Compile-time knobs (kernels/src/cuda/acc_gemm.rs `Knobs`, which writes the #defines before this file):
//   HG_PF   W's boxes are asked of the L2 (cp.async.bulk.prefetch.tensor) this many k-tiles ahead of their load,
//           so the load that follows finds them there; 0 = none. W streams from HBM (every layer's weights are
//           fresh), and with 4–6 stages in shared memory a CTA keeps too few bytes in flight to cover that latency.
//   HG_PFX  1 = prefetch x's boxes too (x is normally in the L2 already: the kernel before wrote it).
//   HG_ST96 / HG_ST128 / HG_ST192 / HG_ST256  the stage counts of the four widths.
#ifndef HG_PF
#define HG_PF 0
#endif
#ifndef HG_PFX
#define HG_PFX 0
#endif
#ifndef HG_ST96
#define HG_ST96 8
#endif
#ifndef HG_ST128
#define HG_ST128 6
#endif
#ifndef HG_ST192
#define HG_ST192 5
#endif
#ifndef HG_ST256
#define HG_ST256 4
#endif

// HgTmaMap, hg_wgmma, the wgmma / mbarrier / TMA helpers: hopper.cuh (prepended to this file's family).

// Asks the L2 for one 2-D box of `map` (no shared memory written, nothing to wait for).
__device__ __forceinline__ void hg_tma_prefetch2d(const HgTmaMap* map, int c0, int c1) {
    asm volatile("cp.async.bulk.prefetch.tensor.2d.L2.global.tile [%0, {%1, %2}];\n" ::"l"((unsigned long long)map),
                 "r"(c0), "r"(c1)
                 : "memory");
}
// The same box multicast to the CTAs of `mask` (cluster ranks), at the same shared-memory offset in each, counted
// on each one's barrier at `bar`'s offset.
__device__ __forceinline__ void hg_tma2d_mc(unsigned dst, const HgTmaMap* map, int c0, int c1, unsigned bar,
                                            unsigned short mask) {
    asm volatile(
        "cp.async.bulk.tensor.2d.shared::cluster.global.tile.mbarrier::complete_tx::bytes.multicast::cluster [%0], [%1, {%2, %3}], [%4], %5;\n" ::"r"(dst),
        "l"((unsigned long long)map), "r"(c0), "r"(c1), "r"(bar), "h"(mask)
        : "memory");
}
// This CTA's share of a stage's box of `map` (rows r0 + at·rows .., `rows` of them, at `dst` + at·rows·128 bytes):
// all of it with a plain load where the box is not shared (of == 1), else multicast to the CTAs of `mask`.
__device__ __forceinline__ void hg_load_share(unsigned dst, const HgTmaMap* map, int c0, int r0, unsigned rows,
                                              unsigned at, unsigned of, unsigned short mask, unsigned bar) {
    if (of == 1) hg_tma2d(dst, map, c0, r0, bar);
    else hg_tma2d_mc(dst + at * rows * 128u, map, c0, r0 + (int)(at * rows), bar, mask);
}
// One arrival on the barrier at `bar`'s offset in CTA `rank` of the cluster (this CTA included). The default
// (CTA-scope) release: what it orders is this warp's wgmma reads of the stage, which `wait_group` has already seen
// complete. (s28c: `.release.cluster` here made the shared-operand kernels 3.5× slower.)
__device__ __forceinline__ void hg_mb_arrive_cluster(unsigned bar, unsigned rank) {
    unsigned ra;
    asm volatile("mapa.shared::cluster.u32 %0, %1, %2;\n" : "=r"(ra) : "r"(bar), "r"(rank));
    asm volatile("mbarrier.arrive.shared::cluster.b64 _, [%0];\n" ::"r"(ra) : "memory");
}
__device__ __forceinline__ void hg_cluster_sync() {
    asm volatile("barrier.cluster.arrive.release;\nbarrier.cluster.wait.acquire;\n" ::: "memory");
}
// 4 f32 (one fragment slot) to this CTA's shared memory at addr, and from CTA `rank`'s at the same offset.
struct HgF4 {
    float x, y, z, w;
};
__device__ __forceinline__ void hg_st_shared4(unsigned addr, float a, float b, float c, float d) {
    asm volatile("st.shared.v4.f32 [%0], {%1, %2, %3, %4};\n" ::"r"(addr), "f"(a), "f"(b), "f"(c), "f"(d) : "memory");
}
__device__ __forceinline__ HgF4 hg_ld_cluster(unsigned addr, unsigned rank) {
    unsigned ra;
    HgF4 v;
    asm volatile("mapa.shared::cluster.u32 %0, %1, %2;\n" : "=r"(ra) : "r"(addr), "r"(rank));
    asm volatile("ld.shared::cluster.v4.f32 {%0, %1, %2, %3}, [%4];\n"
                 : "=f"(v.x), "=f"(v.y), "=f"(v.z), "=f"(v.w)
                 : "r"(ra)
                 : "memory");
    return v;
}
// y[r, c..c+1] += (a, b), rounded once to bf16 (r < T checked by the caller; c even, so 4-byte aligned).
__device__ __forceinline__ void hg_add2(bf16* y, long long off, float a, float b) {
    unsigned* p = (unsigned*)(y + off);
    const unsigned old = *p;
    bf16 lo, hi;
    lo.bits = (unsigned short)(old & 0xffffu);
    hi.bits = (unsigned short)(old >> 16);
    const bf16 nlo = from_f32<bf16>(to_f32(lo) + a), nhi = from_f32<bf16>(to_f32(hi) + b);
    *p = (unsigned)nlo.bits | ((unsigned)nhi.bits << 16);
}

template <int BN, int ST>
__device__ __forceinline__ void gemm_acc_k(const HgTmaMap* ta, const HgTmaMap* tb, bf16* y, int T, int N, int K,
                                           int ldy) {
    constexpr int BM = 128;
    constexpr unsigned A_BYTES = BM * 64 * 2, B_BYTES = BN * 64 * 2;
    constexpr int NJ = BN / 8;  // fragment slots (n-tiles of 8 columns) per consumer thread
    static_assert(NJ * 256 * 16 <= ST * (A_BYTES + B_BYTES), "the split-K partials must fit the stage memory");
    extern __shared__ unsigned char hg_raw[];
    const unsigned raw = hg_smem_addr(hg_raw);
    const unsigned base = (raw + 1023u) & ~1023u;  // the 128-byte swizzle's pattern repeats every 1024 bytes
    const unsigned sa = base, sb = base + ST * A_BYTES, bars = sb + ST * B_BYTES;  // full[ST], then empty[ST]
    const int tid = threadIdx.x, wg = tid >> 7;
    // This CTA's place in its cluster: split `rank` of `splits`, feature tile cy of cn, row tile cz of ct.
    unsigned rank, splits, cy, cn, cz, ct;
    asm("mov.u32 %0, %%cluster_ctaid.x;\n" : "=r"(rank));
    asm("mov.u32 %0, %%cluster_nctaid.x;\n" : "=r"(splits));
    asm("mov.u32 %0, %%cluster_ctaid.y;\n" : "=r"(cy));
    asm("mov.u32 %0, %%cluster_nctaid.y;\n" : "=r"(cn));
    asm("mov.u32 %0, %%cluster_ctaid.z;\n" : "=r"(cz));
    asm("mov.u32 %0, %%cluster_nctaid.z;\n" : "=r"(ct));
    // Cluster rank of the CTA at (x, y, z) of this cluster.
    auto crank = [&](unsigned x, unsigned y, unsigned z) { return x + splits * (y + cn * z); };
    const bool clustered = splits * cn * ct > 1;
    const int n0 = blockIdx.y * BN, m0 = blockIdx.z * BM;
    const int kts = (K + 63) / 64;
    const int kt0 = (int)(rank * kts / splits), kt1 = (int)((rank + 1) * kts / splits);
    if (tid == 0) {
        for (int s = 0; s < ST; ++s) {
            hg_mb_init(bars + 8 * s, 1);
            hg_mb_init(bars + 8 * (ST + s), 8 * (cn + ct - 1));
        }
        asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
    }
    // The peers' multicasts and arrivals need this CTA's barriers initialised.
    if (cn * ct > 1) hg_cluster_sync();
    else __syncthreads();
    // The CTAs this one's x boxes land in (same split and row tile, every feature tile of the cluster) and its W
    // boxes (same split and feature tile, every row tile).
    unsigned short x_mask = 0, w_mask = 0;
    for (unsigned q = 0; q < cn; ++q) x_mask |= (unsigned short)(1u << crank(rank, q, cz));
    for (unsigned q = 0; q < ct; ++q) w_mask |= (unsigned short)(1u << crank(rank, cy, q));
    float acc[BN / 2];
    if (wg == 0) {
        if (tid == 0) {
            // The first ST loads go out at once; the boxes after them up to HG_PF ahead are asked of the L2 now,
            // and each load below asks for the box HG_PF after it, so each box in [kt0 + ST, kt1) is asked once.
            if (HG_PF > ST) {
                for (int kt = kt0 + ST; kt < kt0 + HG_PF && kt < kt1; ++kt) {
                    hg_tma_prefetch2d(tb, kt * 64, n0);
                    if (HG_PFX) hg_tma_prefetch2d(ta, kt * 64, m0);
                }
            }
            for (int kt = kt0, i = 0; kt < kt1; ++kt, ++i) {
                const int s = i % ST;
                if (HG_PF > ST && kt + HG_PF < kt1) {
                    hg_tma_prefetch2d(tb, (kt + HG_PF) * 64, n0);
                    if (HG_PFX) hg_tma_prefetch2d(ta, (kt + HG_PF) * 64, m0);
                }
                hg_mb_wait(bars + 8 * (ST + s), ((i / ST) & 1) ^ 1);
                hg_mb_expect_tx(bars + 8 * s, A_BYTES + B_BYTES);
                // x's rows cy·128/cn.. of the row tile to the cn CTAs of this row tile; W's rows cz·BN/ct.. to the
                // ct CTAs of this feature tile (a plain load where the operand is not shared).
                hg_load_share(sa + s * A_BYTES, ta, kt * 64, m0, BM / cn, cy, cn, x_mask, bars + 8 * s);
                hg_load_share(sb + s * B_BYTES, tb, kt * 64, n0, BN / ct, cz, ct, w_mask, bars + 8 * s);
            }
        }
    } else {
#pragma unroll
        for (int i = 0; i < BN / 2; ++i) acc[i] = 0.0f;
        const unsigned arow = (unsigned)(wg - 1) * 64u * 128u;
        int prev = -1;
        for (int kt = kt0, i = 0; kt < kt1; ++kt, ++i) {
            const int s = i % ST;
            hg_mb_wait(bars + 8 * s, (i / ST) & 1);
            hg_wg_fence();
#pragma unroll
            for (int kk = 0; kk < 4; ++kk)
                hg_wgmma<BN>(acc, hg_desc(sa + s * A_BYTES + arow + 32u * kk), hg_desc(sb + s * B_BYTES + 32u * kk));
            hg_wg_commit();
            // One group in flight: the previous stage's wgmma have read their operands, so it is free. One arrival
            // a warp (the wait is warp-synchronous): 256 arrivals on one barrier word cost ≈ as much as the stage's
            // wgmma (H100, s27c: the first version, with one a thread, ran at half the tensor cores' rate).
            hg_wg_wait<1>();
            if (prev >= 0 && (tid & 31) == 0) {
                // Free the stage in every CTA whose loads land here: the row tile's x senders (cn) and the
                // feature tile's W senders (ct); this CTA is both.
                if (cn * ct == 1) {
                    hg_mb_arrive(bars + 8 * (ST + prev));
                } else {
                    for (unsigned q = 0; q < cn; ++q) hg_mb_arrive_cluster(bars + 8 * (ST + prev), crank(rank, q, cz));
                    for (unsigned q = 0; q < ct; ++q)
                        if (q != cz) hg_mb_arrive_cluster(bars + 8 * (ST + prev), crank(rank, cy, q));
                }
            }
            prev = s;
        }
        hg_wg_wait<0>();
        hg_reg_fence<BN / 2>(acc);
    }
    const int ctid = tid - 128;  // consumer thread 0..255
    if (splits > 1) {
        // Both consumer warpgroups are past their last wgmma before either overwrites the stages.
        if (wg != 0) {
            asm volatile("bar.sync 1, 256;\n" ::: "memory");
#pragma unroll
            for (int j = 0; j < NJ; ++j)
                if ((unsigned)j % splits != rank)
                    hg_st_shared4(base + (unsigned)(j * 256 + ctid) * 16u, acc[4 * j], acc[4 * j + 1], acc[4 * j + 2],
                                  acc[4 * j + 3]);
        }
        hg_cluster_sync();
    }
    if (wg != 0) {
        const int lane = tid & 31, w = (tid >> 5) & 3;
        const int r0 = m0 + (wg - 1) * 64 + w * 16 + (lane >> 2);
#pragma unroll
        for (int j = 0; j < NJ; ++j) {
            if ((unsigned)j % splits != rank) continue;
            float v0 = acc[4 * j], v1 = acc[4 * j + 1], v2 = acc[4 * j + 2], v3 = acc[4 * j + 3];
            // Every remote load issued before the first add, so their DSMEM round trips overlap.
            HgF4 p[8];
#pragma unroll
            for (unsigned q = 0; q < 8; ++q)
                if (q < splits && q != rank) p[q] = hg_ld_cluster(base + (unsigned)(j * 256 + ctid) * 16u, crank(q, cy, cz));
#pragma unroll
            for (unsigned q = 0; q < 8; ++q) {
                if (q < splits && q != rank) {
                    v0 += p[q].x;
                    v1 += p[q].y;
                    v2 += p[q].z;
                    v3 += p[q].w;
                }
            }
            const int c = n0 + 8 * j + 2 * (lane & 3);
            if (c < N) {
                if (r0 < T) hg_add2(y, (long long)r0 * ldy + c, v0, v1);
                if (r0 + 8 < T) hg_add2(y, (long long)(r0 + 8) * ldy + c, v2, v3);
            }
        }
    }
    // No CTA leaves while another still reads its partials or arrives on its barriers.
    if (clustered) hg_cluster_sync();
}

// HG_ACC_KERNEL(name, BN, ST): one entry point (kernels/src/cuda/acc_gemm.rs: `AccGemm`'s widths).
#define HG_ACC_KERNEL(name, BN, ST)                                                                                  \
    extern "C" __global__ void __launch_bounds__(384, 1)                                                             \
        name(const __grid_constant__ HgTmaMap ta, const __grid_constant__ HgTmaMap tb, bf16* y, int T, int N, int K, \
             int ldy) {                                                                                              \
        cg_grid_wait();                                                                                              \
        gemm_acc_k<BN, ST>(&ta, &tb, y, T, N, K, ldy);                                                               \
    }

HG_ACC_KERNEL(gemm_acc_hopper_n96, 96, HG_ST96)
HG_ACC_KERNEL(gemm_acc_hopper_n128, 128, HG_ST128)
HG_ACC_KERNEL(gemm_acc_hopper_n192, 192, HG_ST192)
HG_ACC_KERNEL(gemm_acc_hopper_n256, 256, HG_ST256)
