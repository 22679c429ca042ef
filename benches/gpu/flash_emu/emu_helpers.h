// host emulation of the PTX helpers (synchronous cp.async; warp collectives through exchange + barriers)
void warp_exchange_begin();
void warp_exchange_end();
struct LaneBox { unsigned u[12]; float f[12]; };
LaneBox* warp_box();  // this warp's 32 boxes
inline unsigned fl_smem_addr(const void* p) { return (unsigned)((const unsigned char*)p - fl_smem); }
struct EmuCp { unsigned dst; const void* src; unsigned n = 16; long grp = 0; };
extern thread_local std::vector<EmuCp> emu_pending;
extern bool emu_lazy;
extern thread_local long emu_groups;  // cp.async groups this thread has committed (lazy mode: a copy's group)
inline void fl_cp16(unsigned dst, const void* src) {
    if (((unsigned long long)src) % 16 || dst % 16) { printf("cp.async misaligned\n"); abort(); }
    if (emu_lazy) emu_pending.push_back({dst, src, 16, emu_groups}); else memcpy(fl_smem + dst, src, 16);
}
inline void fl_cp4(unsigned dst, const void* src) {
    if (((unsigned long long)src) % 4 || dst % 4) { printf("cp.async (4) misaligned\n"); abort(); }
    if (emu_lazy) emu_pending.push_back({dst, src, 4, emu_groups}); else memcpy(fl_smem + dst, src, 4);
}
void fl_bar(int id, int threads);  // a named barrier (emu_main.cpp: one std::barrier per id and launch)
inline void fl_commit() { ++emu_groups; }
// wait_group 1: every committed group but the newest lands (its copies, and any not yet committed, stay pending).
inline void fl_wait1() {
    std::vector<EmuCp> keep;
    for (auto& c : emu_pending) {
        if (c.grp < emu_groups - 1) memcpy(fl_smem + c.dst, c.src, c.n);
        else keep.push_back(c);
    }
    emu_pending.swap(keep);
}
inline void fl_wait0() { for (auto& c : emu_pending) memcpy(fl_smem + c.dst, c.src, c.n); emu_pending.clear(); }
inline unsigned short emu_ld16(unsigned a) { unsigned short v; memcpy(&v, fl_smem + a, 2); return v; }
inline void emu_ldm(unsigned addr, unsigned* r, bool trans) {
    int lane = threadIdx.x & 31, g = lane >> 2, t = lane & 3;
    LaneBox* b = warp_box();
    b[lane].u[0] = addr;
    warp_exchange_begin();
    if (addr % 16 != 0) { printf("ldmatrix misaligned\n"); abort(); }
    for (int i = 0; i < 4; ++i) {
        unsigned lo, hi;
        if (!trans) {
            unsigned ra = b[8 * i + g].u[0];
            lo = emu_ld16(ra + 4 * t); hi = emu_ld16(ra + 4 * t + 2);
        } else {
            lo = emu_ld16(b[8 * i + 2 * t].u[0] + 2 * g);
            hi = emu_ld16(b[8 * i + 2 * t + 1].u[0] + 2 * g);
        }
        r[i] = lo | (hi << 16);
    }
    warp_exchange_end();
}
inline void fl_ldm_x4(unsigned addr, unsigned& r0, unsigned& r1, unsigned& r2, unsigned& r3) {
    unsigned r[4]; emu_ldm(addr, r, false); r0 = r[0]; r1 = r[1]; r2 = r[2]; r3 = r[3];
}
inline void fl_ldm_x4_t(unsigned addr, unsigned& r0, unsigned& r1, unsigned& r2, unsigned& r3) {
    unsigned r[4]; emu_ldm(addr, r, true); r0 = r[0]; r1 = r[1]; r2 = r[2]; r3 = r[3];
}
inline float emu_bf(unsigned v, int hi) { return __uint_as_float((hi ? (v >> 16) : (v & 0xffff)) << 16); }
// The warp's 16 × 16 A operand from each lane's u[0..3] (mma.sync's A-fragment layout; wgmma's per warp too).
inline void emu_a_frag(const LaneBox* bx, float (&A)[16][16]) {
    for (int l = 0; l < 32; ++l) {
        int gg = l >> 2, tt = l & 3;
        const unsigned* w = bx[l].u;
        for (int e = 0; e < 2; ++e) {
            A[gg][2 * tt + e] = emu_bf(w[0], e);
            A[gg + 8][2 * tt + e] = emu_bf(w[1], e);
            A[gg][2 * tt + 8 + e] = emu_bf(w[2], e);
            A[gg + 8][2 * tt + 8 + e] = emu_bf(w[3], e);
        }
    }
}
inline void fl_mma(float* c, unsigned a0, unsigned a1, unsigned a2, unsigned a3, unsigned b0, unsigned b1) {
    int lane = threadIdx.x & 31, g = lane >> 2, t = lane & 3;
    LaneBox* bx = warp_box();
    unsigned* u = bx[lane].u;
    u[0] = a0; u[1] = a1; u[2] = a2; u[3] = a3; u[4] = b0; u[5] = b1;
    warp_exchange_begin();
    float A[16][16], B[16][8];
    emu_a_frag(bx, A);
    for (int l = 0; l < 32; ++l) {
        int gg = l >> 2, tt = l & 3;
        unsigned* w = bx[l].u;
        for (int e = 0; e < 2; ++e) {
            B[2 * tt + e][gg] = emu_bf(w[4], e);
            B[2 * tt + 8 + e][gg] = emu_bf(w[5], e);
        }
    }
    int rows[4] = {g, g, g + 8, g + 8}, cols[4] = {2 * t, 2 * t + 1, 2 * t, 2 * t + 1};
    float out[4];
    for (int q = 0; q < 4; ++q) {
        float acc = c[q];
        for (int k = 0; k < 16; ++k) acc += A[rows[q]][k] * B[k][cols[q]];
        out[q] = acc;
    }
    warp_exchange_end();
    for (int q = 0; q < 4; ++q) c[q] = out[q];
}
unsigned emu_pack(float lo, float hi);
inline unsigned fl_pack_bf16(float lo, float hi) { return emu_pack(lo, hi); }
inline float fl_ex2(float x) { return exp2f(x); }
inline void fl_zero16(void* dst) { memset(dst, 0, 16); }
// wgmma (the hopper kernels): synchronous here. A (64×16 per warpgroup) is this warp's 16 rows, exchanged
// within the warp as for mma; B (16×N) is read from shared memory through the descriptor under the PTX
// ISA's no-swizzle canonical layouts (LBO: next 8 along K, SBO: next 8 along N; TB = 0 K-major, 1 MN-major).
// Each output element sums its 16 products in k order onto d, as fl_mma does: the wgmma kernels must equal the
// mma.sync ones bitwise here (on a GPU they need not).
template <int N, int TB>
inline void fl_wgmma_now(float* d, const unsigned* a, unsigned long long desc) {
    int lane = threadIdx.x & 31, g = lane >> 2, t = lane & 3;
    LaneBox* bx = warp_box();
    for (int i = 0; i < 4; ++i) bx[lane].u[i] = a[i];
    warp_exchange_begin();
    float A[16][16];
    emu_a_frag(bx, A);
    const unsigned start = (unsigned)(desc & 0x3FFFu) << 4, lbo = (unsigned)((desc >> 16) & 0x3FFFu) << 4,
                   sbo = (unsigned)((desc >> 32) & 0x3FFFu) << 4;
    auto B = [&](int k, int n) {
        const unsigned at = TB == 0 ? start + (n / 8) * sbo + (k / 8) * lbo + (n % 8) * 16 + (k % 8) * 2
                                    : start + (n / 8) * sbo + (k / 8) * lbo + (k % 8) * 16 + (n % 8) * 2;
        if (at + 2 > 200000u) { printf("wgmma operand outside shared memory\n"); abort(); }
        return __uint_as_float((unsigned)emu_ld16(at) << 16);
    };
    float out[N / 2];
    for (int j = 0; j < N / 8; ++j)
        for (int q = 0; q < 4; ++q) {
            const int row = q < 2 ? g : g + 8, col = 8 * j + 2 * t + (q & 1);
            float acc = d[4 * j + q];
            for (int k = 0; k < 16; ++k) acc += A[row][k] * B(k, col);
            out[4 * j + q] = acc;
        }
    warp_exchange_end();
    for (int i = 0; i < N / 2; ++i) d[i] = out[i];
}
// EMU_LAZY (as for cp.async): a wgmma is applied at the wgmma.wait_group that covers its commit group, with the
// shared memory and accumulators as they are then, so a read of its accumulators before the wait (or a store into
// its operand tile) shows as a wrong result; eagerly at issue otherwise.
struct EmuWg { std::function<void()> run; long group; };
extern thread_local std::vector<EmuWg> emu_wg_pending;
extern thread_local long emu_wg_groups;
template <int N, int TB>
inline void fl_wgmma(float* d, const unsigned* a, unsigned long long desc) {
    if (!emu_lazy) { fl_wgmma_now<N, TB>(d, a, desc); return; }
    unsigned ac[4] = {a[0], a[1], a[2], a[3]};
    emu_wg_pending.push_back({[d, ac, desc] { fl_wgmma_now<N, TB>(d, ac, desc); }, emu_wg_groups});
}
template <int = 0> inline void fl_wg_fence() {}
template <int = 0> inline void fl_wg_commit() { ++emu_wg_groups; }
// Every op of a group below (committed − N), in issue order; uncommitted ones stay pending.
template <int N> inline void fl_wg_wait() {
    size_t done = 0;
    while (done < emu_wg_pending.size() && emu_wg_pending[done].group < emu_wg_groups - N) emu_wg_pending[done++].run();
    emu_wg_pending.erase(emu_wg_pending.begin(), emu_wg_pending.begin() + done);
}
template <int = 0> inline void fl_fence_async() {}
template <int R> inline void fl_reg_fence(float*) {}
