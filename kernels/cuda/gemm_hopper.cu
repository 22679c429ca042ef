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

struct __align__(64) HgTmaMap {
    unsigned long long v[16];
};

// d (64 × N f32 per warpgroup) += A (64 × 16, shared memory, descriptor da) · B (16 × N, shared memory, db), both
// K-major.
template <int N> __device__ __forceinline__ void hg_wgmma(float* d, unsigned long long da, unsigned long long db);
template <> __device__ __forceinline__ void hg_wgmma<96>(float* d, unsigned long long da, unsigned long long db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, %50, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n96k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47}, "
        "%48, %49, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47])
        : "l"(da), "l"(db), "r"(1));
}
template <> __device__ __forceinline__ void hg_wgmma<128>(float* d, unsigned long long da, unsigned long long db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, %66, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n128k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63}, "
        "%64, %65, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63])
        : "l"(da), "l"(db), "r"(1));
}
template <> __device__ __forceinline__ void hg_wgmma<192>(float* d, unsigned long long da, unsigned long long db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, %98, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n192k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63, %64, %65, %66, %67, %68, %69, %70, %71, %72, %73, %74, %75, %76, %77, %78, %79, %80, %81, %82, %83, %84, %85, %86, %87, %88, %89, %90, %91, %92, %93, %94, %95}, "
        "%96, %97, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63]), "+f"(d[64]), "+f"(d[65]), "+f"(d[66]), "+f"(d[67]), "+f"(d[68]), "+f"(d[69]), "+f"(d[70]), "+f"(d[71]), "+f"(d[72]), "+f"(d[73]), "+f"(d[74]), "+f"(d[75]), "+f"(d[76]), "+f"(d[77]), "+f"(d[78]), "+f"(d[79]), "+f"(d[80]), "+f"(d[81]), "+f"(d[82]), "+f"(d[83]), "+f"(d[84]), "+f"(d[85]), "+f"(d[86]), "+f"(d[87]), "+f"(d[88]), "+f"(d[89]), "+f"(d[90]), "+f"(d[91]), "+f"(d[92]), "+f"(d[93]), "+f"(d[94]), "+f"(d[95])
        : "l"(da), "l"(db), "r"(1));
}
template <> __device__ __forceinline__ void hg_wgmma<256>(float* d, unsigned long long da, unsigned long long db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, %130, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n256k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63, %64, %65, %66, %67, %68, %69, %70, %71, %72, %73, %74, %75, %76, %77, %78, %79, %80, %81, %82, %83, %84, %85, %86, %87, %88, %89, %90, %91, %92, %93, %94, %95, %96, %97, %98, %99, %100, %101, %102, %103, %104, %105, %106, %107, %108, %109, %110, %111, %112, %113, %114, %115, %116, %117, %118, %119, %120, %121, %122, %123, %124, %125, %126, %127}, "
        "%128, %129, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63]), "+f"(d[64]), "+f"(d[65]), "+f"(d[66]), "+f"(d[67]), "+f"(d[68]), "+f"(d[69]), "+f"(d[70]), "+f"(d[71]), "+f"(d[72]), "+f"(d[73]), "+f"(d[74]), "+f"(d[75]), "+f"(d[76]), "+f"(d[77]), "+f"(d[78]), "+f"(d[79]), "+f"(d[80]), "+f"(d[81]), "+f"(d[82]), "+f"(d[83]), "+f"(d[84]), "+f"(d[85]), "+f"(d[86]), "+f"(d[87]), "+f"(d[88]), "+f"(d[89]), "+f"(d[90]), "+f"(d[91]), "+f"(d[92]), "+f"(d[93]), "+f"(d[94]), "+f"(d[95]), "+f"(d[96]), "+f"(d[97]), "+f"(d[98]), "+f"(d[99]), "+f"(d[100]), "+f"(d[101]), "+f"(d[102]), "+f"(d[103]), "+f"(d[104]), "+f"(d[105]), "+f"(d[106]), "+f"(d[107]), "+f"(d[108]), "+f"(d[109]), "+f"(d[110]), "+f"(d[111]), "+f"(d[112]), "+f"(d[113]), "+f"(d[114]), "+f"(d[115]), "+f"(d[116]), "+f"(d[117]), "+f"(d[118]), "+f"(d[119]), "+f"(d[120]), "+f"(d[121]), "+f"(d[122]), "+f"(d[123]), "+f"(d[124]), "+f"(d[125]), "+f"(d[126]), "+f"(d[127])
        : "l"(da), "l"(db), "r"(1));
}

// The shared-memory (state space) address of a generic pointer into it.
__device__ __forceinline__ unsigned hg_smem_addr(const void* p) {
    unsigned r;
    asm("{\n\t.reg .u64 hg_t;\n\tcvta.to.shared.u64 hg_t, %1;\n\tcvt.u32.u64 %0, hg_t;\n\t}\n" : "=r"(r) : "l"(p));
    return r;
}
// wgmma's synchronisation: fence orders the accumulators' register writes before the wgmma that follow; commit
// closes a group of wgmma; wait<N> blocks until at most N groups are pending; reg_fence pins the accumulators
// at this point of the program (none read before the wait).
__device__ __forceinline__ void hg_wg_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
__device__ __forceinline__ void hg_wg_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
template <int N> __device__ __forceinline__ void hg_wg_wait() {
    asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(N) : "memory");
}
template <int R> __device__ __forceinline__ void hg_reg_fence(float* x) {
#pragma unroll
    for (int i = 0; i < R; ++i) asm volatile("" : "+f"(x[i])::"memory");
}

// A shared-memory matrix descriptor for a K-major operand in the 128-byte swizzle the TMA writes: rows of 64 bf16
// (128 bytes), 8-row groups 1024 bytes apart (the stride byte offset); the leading byte offset is unused with
// this swizzle (1 by convention). `addr` steps by 32 bytes per k16 slice inside the 1024-aligned tile.
__device__ __forceinline__ unsigned long long hg_desc(unsigned addr) {
    return (unsigned long long)((addr & 0x3FFFFu) >> 4) | (1ull << 16) | (64ull << 32) | (1ull << 62);
}

__device__ __forceinline__ void hg_mb_init(unsigned bar, unsigned count) {
    asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;\n" ::"r"(bar), "r"(count) : "memory");
}
__device__ __forceinline__ void hg_mb_expect_tx(unsigned bar, unsigned bytes) {
    asm volatile("mbarrier.arrive.expect_tx.shared::cta.b64 _, [%0], %1;\n" ::"r"(bar), "r"(bytes) : "memory");
}
__device__ __forceinline__ void hg_mb_arrive(unsigned bar) {
    asm volatile("mbarrier.arrive.shared::cta.b64 _, [%0];\n" ::"r"(bar) : "memory");
}
// Blocks until the barrier's phase of parity `parity` has completed.
__device__ __forceinline__ void hg_mb_wait(unsigned bar, unsigned parity) {
    unsigned done;
    do {
        asm volatile(
            "{\n.reg .pred p;\nmbarrier.try_wait.parity.shared::cta.b64 p, [%1], %2;\nselp.u32 %0, 1, 0, p;\n}\n"
            : "=r"(done)
            : "r"(bar), "r"(parity)
            : "memory");
    } while (!done);
}
// One 2-D TMA box (columns c0.., rows c1..) of `map` into shared memory at dst, counted on `bar`.
__device__ __forceinline__ void hg_tma2d(unsigned dst, const HgTmaMap* map, int c0, int c1, unsigned bar) {
    asm volatile(
        "cp.async.bulk.tensor.2d.shared::cluster.global.tile.mbarrier::complete_tx::bytes [%0], [%1, {%2, %3}], [%4];\n" ::"r"(dst),
        "l"((unsigned long long)map), "r"(c0), "r"(c1), "r"(bar)
        : "memory");
}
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
