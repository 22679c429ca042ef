// Emulator driver: runs attention_flash_bf16_d* and attn_flash_probe_bf16 on random cases vs a double reference,
// and the benchmark configurations (attention_flash_variants.cu) at d 64/80/128, which must equal the exported
// kernel bitwise (same arithmetic in the same order; only the load schedule and the block size differ).
#include "fl_host.cpp"
#include <random>
#include <cstdlib>
#include <functional>
alignas(16) unsigned char fl_smem[200000];
thread_local dim3 threadIdx;
thread_local std::vector<EmuCp> emu_pending;
thread_local long emu_groups = 0;
thread_local std::vector<EmuWg> emu_wg_pending;
thread_local long emu_wg_groups = 0;
bool emu_lazy = false;
dim3 blockIdx, blockDim, gridDim;
static std::barrier<>* cta_bar;
static std::barrier<>* warp_bar[16];
static LaneBox boxes[16][32];
// Named barriers 1..4 (fl_bar): one per id and launch, of the launch's group size.
static std::barrier<>* group_bar[5];
static int group_size = 0;
void fl_bar(int id, int threads) {
    if (id < 1 || id > 4 || threads != group_size) { printf("fl_bar(%d, %d) with groups of %d\n", id, threads, group_size); abort(); }
    group_bar[id]->arrive_and_wait();
}
LaneBox* warp_box() { return boxes[threadIdx.x >> 5]; }
void warp_exchange_begin() { warp_bar[threadIdx.x >> 5]->arrive_and_wait(); }
void warp_exchange_end() { warp_bar[threadIdx.x >> 5]->arrive_and_wait(); }
void __syncthreads() { cta_bar->arrive_and_wait(); }
float __shfl_xor_sync(unsigned, float v, int o) {
    int lane = threadIdx.x & 31; LaneBox* b = warp_box(); b[lane].f[0] = v; warp_exchange_begin();
    float r = b[lane ^ o].f[0]; warp_exchange_end(); return r;
}
int __shfl_xor_sync(unsigned, int v, int o) {
    int lane = threadIdx.x & 31; LaneBox* b = warp_box(); b[lane].u[0] = (unsigned)v; warp_exchange_begin();
    int r = (int)b[lane ^ o].u[0]; warp_exchange_end(); return r;
}
unsigned __ballot_sync(unsigned, bool p) {
    int lane = threadIdx.x & 31; LaneBox* b = warp_box(); b[lane].u[0] = p ? 1u : 0u; warp_exchange_begin();
    unsigned r = 0; for (int l = 0; l < 32; ++l) r |= b[l].u[0] << l; warp_exchange_end(); return r;
}
unsigned emu_pack(float lo, float hi) { return (unsigned)from_f32<bf16>(lo).bits | ((unsigned)from_f32<bf16>(hi).bits << 16); }

static void launch(int gx, int gy, const std::function<void()>& body, int threads = 128, int gz = 1, int groups = 1) {
    blockDim.x = threads;
    gridDim.x = gx; gridDim.y = gy; gridDim.z = gz;
    cta_bar = new std::barrier<>(threads);
    group_size = threads / groups;
    for (int i = 1; i <= 4; ++i) group_bar[i] = new std::barrier<>(group_size);
    for (int z = 0; z < gz; ++z)
    for (int y = 0; y < gy; ++y)
        for (int x = 0; x < gx; ++x) {
            blockIdx.x = x; blockIdx.y = y; blockIdx.z = z;
            memset(fl_smem, 0xAB, sizeof(fl_smem));  // garbage: unset smem must never be read
            std::vector<std::thread> th;
            for (int t = 0; t < threads; ++t) th.emplace_back([t, &body] { threadIdx.x = t; body(); });
            for (auto& t : th) t.join();
        }
    delete cta_bar;
    for (int i = 1; i <= 4; ++i) delete group_bar[i];
}
static float bfr(float x) { return to_f32(from_f32<bf16>(x)); }

typedef void (*FlashFn)(const bf16*, const int*, const bf16*, const bf16*, const int*, const bf16*, const bf16*,
                        const int*, const int*, bf16*, float*, float*, int, int, int, int, int, int, int, int, float, long long,
                        long long, int, int, int, float*);

int run(const char* name, int nq, int nf, int heads, int kvh, int d, bool causal, int nbt, int nb, int npr, int npc,
        unsigned seed, bool special = false, bool invalid = false) {
    int dp = (d + 15) / 16 * 16;
    FlashFn fn = dp == 16 ? attention_flash_bf16_d16 : dp == 32 ? attention_flash_bf16_d32 : dp == 64 ? attention_flash_bf16_d64
               : dp == 80 ? attention_flash_bf16_d80 : attention_flash_bf16_d128;
    std::mt19937 rng(seed);
    std::normal_distribution<float> nd(0.f, 1.f);
    long long qc = (long long)heads * d, kc = (long long)kvh * d;
    auto mkv = [&](size_t n) { std::vector<bf16> v(n); for (auto& x : v) x = from_f32<bf16>(nd(rng)); return v; };
    auto q = mkv(nq * qc), k = mkv(nf * kc), v = mkv(nf * kc), bk = mkv(std::max(nbt, 1) * kc), bv = mkv(std::max(nbt, 1) * kc);
    std::vector<int> kvp(nf), qpos(nq), brows(std::max(nb, 1)), bpos(std::max(nb, 1));
    for (int i = 0; i < nf; ++i) kvp[i] = 2 * i;
    for (int i = nf - 1; i > 0; --i) std::swap(kvp[i], kvp[rng() % (i + 1)]);
    for (int i = 0; i < nq; ++i) qpos[i] = kvp[i % nf];
    for (int i = 0; i < nb; ++i) { brows[i] = rng() % nbt; bpos[i] = 2 * i + 1; }
    // invalid: some base row indices in the first half out of range (−1, nb_total): never contribute.
    if (invalid)
        for (int i = 0; i < nb / 2; i += 7) brows[i] = (i / 7) % 2 ? nbt : -1;
    if (special && nq > 3) {
        // row 0 sees nothing (position below every column), row 1's query has a NaN
        qpos[0] = -100;
        q[1 * qc + 0] = from_f32<bf16>(NAN);
    }
    int ncols = nf + nb;
    std::vector<bf16> out(nq * qc);
    std::vector<float> sm(nq * heads), sl(nq * heads);
    float sc2 = 1.4426950408889634f / sqrtf((float)d);
    launch((nq + 16 * FL_NW - 1) / (16 * FL_NW), heads, [&] {
        fn(q.data(), qpos.data(), k.data(), v.data(), kvp.data(), bk.data(), bv.data(), brows.data(), bpos.data(),
           out.data(), sm.data(), sl.data(), nq, nf, nb, nbt, heads, kvh, d, causal, sc2, 0LL, 0LL, (int)qc, (int)kc, 1,
           nullptr);
    }, 32 * FL_NW);
    // The benchmark configurations at this d: bitwise equal outputs and statistics.
    struct Var { const char* name; FlashFn f; int nw; int mt = 1; bool differs = false; };
    std::vector<Var> vars;
    if (dp == 64) vars = {{"v1", attention_flash_v1_bf16_d64, 4}, {"v2", attention_flash_v2_bf16_d64, 4},
                          {"v3", attention_flash_v3_bf16_d64, 8}, {"w8", attention_flash_w8_bf16_d64, 8},
                          {"v4", attention_flash_v4_bf16_d64, 5}, {"w5", attention_flash_w5_bf16_d64, 5},
                          {"v5", attention_flash_v5_bf16_d64, 5, 2}, {"v6", attention_flash_v6_bf16_d64, 4, 2},
                          {"v7", attention_flash_v7_bf16_d64, 3, 2}, {"v8", attention_flash_v8_bf16_d64, 5}, {"v8s", attention_flash_v8s_bf16_d64, 5}, {"p8", attention_flash_p8_bf16_d64, 5}, {"p4", attention_flash_p4_bf16_d64, 4},
                          {"v9", attention_flash_v9_bf16_d64, 5},
                          {"g4", attention_flash_g4_bf16_d64, 4}, {"g4b", attention_flash_g4b_bf16_d64, 4},
                          {"g8", attention_flash_g8_bf16_d64, 8}, {"g4p", attention_flash_g4p_bf16_d64, 4}, {"g8p", attention_flash_g8p_bf16_d64, 8}, {"g4s", attention_flash_g4s_bf16_d64, 4, 1, true}};
    if (dp == 80) vars = {{"v1", attention_flash_v1_bf16_d80, 4}, {"v2", attention_flash_v2_bf16_d80, 4},
                          {"v3", attention_flash_v3_bf16_d80, 8},
                          {"v4", attention_flash_v4_bf16_d80, 5}, {"w5", attention_flash_w5_bf16_d80, 5},
                          {"v5", attention_flash_v5_bf16_d80, 5, 2}, {"v6", attention_flash_v6_bf16_d80, 4, 2},
                          {"v7", attention_flash_v7_bf16_d80, 3, 2}, {"v8", attention_flash_v8_bf16_d80, 5}, {"v8s", attention_flash_v8s_bf16_d80, 5}, {"p8", attention_flash_p8_bf16_d80, 5}, {"p4", attention_flash_p4_bf16_d80, 4},
                          {"v9", attention_flash_v9_bf16_d80, 5},
                          {"g4", attention_flash_g4_bf16_d80, 4}, {"g4b", attention_flash_g4b_bf16_d80, 4},
                          {"g8", attention_flash_g8_bf16_d80, 8}, {"g4p", attention_flash_g4p_bf16_d80, 4}, {"g8p", attention_flash_g8p_bf16_d80, 8}, {"g4s", attention_flash_g4s_bf16_d80, 4, 1, true}};
    if (dp == 128) vars = {{"v1", attention_flash_v1_bf16_d128, 4}, {"v2", attention_flash_v2_bf16_d128, 4},
                           {"v3", attention_flash_v3_bf16_d128, 8}, {"w8", attention_flash_w8_bf16_d128, 8},
                           {"v4", attention_flash_v4_bf16_d128, 5}, {"w5", attention_flash_w5_bf16_d128, 5},
                          {"v5", attention_flash_v5_bf16_d128, 5, 2}, {"v6", attention_flash_v6_bf16_d128, 4, 2},
                          {"v7", attention_flash_v7_bf16_d128, 3, 2}, {"v8", attention_flash_v8_bf16_d128, 5}, {"v8s", attention_flash_v8s_bf16_d128, 5}, {"p8", attention_flash_p8_bf16_d128, 5}, {"p4", attention_flash_p4_bf16_d128, 4},
                          {"v9", attention_flash_v9_bf16_d128, 5},
                          {"g4", attention_flash_g4_bf16_d128, 4}, {"g4b", attention_flash_g4b_bf16_d128, 4},
                          {"g8", attention_flash_g8_bf16_d128, 8}, {"g4p", attention_flash_g4p_bf16_d128, 4}, {"g8p", attention_flash_g8p_bf16_d128, 8}, {"g4s", attention_flash_g4s_bf16_d128, 4, 1, true}};
    // Split-KV: the exported kernel with 2 and 3 splits + attn_flash_combine, against the unsplit result
    // (a different summation order: close, not bitwise; NaN / zero rows and the stats' special values exact).
    // Since session 11 a split launch takes the launcher's 5- or 8-warp kernel too (flash_kernel_for_launch).
    // A launch that sums in another order than the exported kernel (split-KV, key groups) against its result:
    // rel L2 of the outputs ≤ 5e-3, NaN and zero rows and the stats' special values exact, l·2^m close. Returns
    // the mismatches, the first few printed under `what`.
    auto vs_unsplit = [&](const char* what, const std::vector<bf16>& o, const std::vector<float>& smx,
                          const std::vector<float>& slx) {
        int bad = 0;
        double n2 = 0, d2 = 0;
        for (size_t x = 0; x < o.size(); ++x) {
            float g = to_f32(o[x]), w = to_f32(out[x]);
            if (std::isnan(g) != std::isnan(w) || ((g == 0) != (w == 0) && fabs(w) > 0.05)) { if (bad++ < 3) printf("  %s [%zu] got %g unsplit %g\n", what, x, g, w); continue; }
            if (std::isnan(g)) continue;
            n2 += (double)(g - w) * (g - w); d2 += (double)w * w;
        }
        for (size_t x = 0; x < smx.size(); ++x) {
            bool same_kind = (slx[x] < 0) == (sl[x] < 0) && std::isnan(slx[x]) == std::isnan(sl[x]) && (smx[x] == -INFINITY) == (sm[x] == -INFINITY);
            bool close = sl[x] < 0 || std::isnan(sl[x]) || sm[x] == -INFINITY ||
                         fabs(slx[x] * exp2f(smx[x] - sm[x]) - sl[x]) <= 1e-3f * fabs(sl[x]) + 1e-6f;
            if (!same_kind || !close) { if (bad++ < 3) printf("  %s stat [%zu] m %g l %g vs %g %g\n", what, x, smx[x], slx[x], sm[x], sl[x]); }
        }
        if (d2 > 0 && sqrt(n2 / d2) > 5e-3) { printf("  %s rel_l2 %.3e vs the exported kernel\n", what, sqrt(n2 / d2)); ++bad; }
        return bad;
    };
    // EMU_VARS=a,b: only those benchmark configurations, and none of the split, strided and key-group checks (a
    // quick run for one kernel under work).
    const char* only = getenv("EMU_VARS");
    if (only) {
        const std::string list = std::string(",") + only + ",";
        std::vector<Var> keep;
        for (auto& v : vars)
            if (list.find(std::string(",") + v.name + ",") != std::string::npos) keep.push_back(v);
        vars = keep;
    }
    int sbad = 0;
    std::vector<std::pair<FlashFn, int>> split_kernels = {{fn, FL_NW}};
    if (only) split_kernels.clear();
    for (auto& sv : vars)
        if (!strcmp(sv.name, "w5") || !strcmp(sv.name, "w8")) split_kernels.push_back({sv.f, sv.nw});
    for (auto [sf, snw] : split_kernels)
    for (int splits : {2, 3, 4}) {
        int qt = (nq + 16 * snw - 1) / (16 * snw);
        std::vector<float> part((size_t)splits * nq * qc + 2 * (size_t)splits * nq * heads, -777.f);
        std::vector<bf16> o3(nq * qc);
        std::vector<float> sm3(nq * heads), sl3(nq * heads);
        launch(qt * splits, heads, [&] {
            sf(q.data(), qpos.data(), k.data(), v.data(), kvp.data(), bk.data(), bv.data(), brows.data(), bpos.data(),
               nullptr, nullptr, nullptr, nq, nf, nb, nbt, heads, kvh, d, causal, sc2, 0LL, 0LL, (int)qc, (int)kc, splits,
               part.data());
        }, 32 * snw);
        launch((nq * heads + 3) / 4, 1, [&] {
            attn_flash_combine(part.data(), splits, o3.data(), sm3.data(), sl3.data(), nq, heads, d, 0LL);
        }, 128);
        char what[48];
        snprintf(what, sizeof what, "split %d (%d warps)", splits, snw);
        sbad += vs_unsplit(what, o3, sm3, sl3);
    }
    // Strided inputs (the ViTs): q, k and v as the column blocks of one (rows, qc + 2kc) buffer, the same
    // sequence twice in grid z (inputs rows·(qc + 2kc) apart, outputs nq·qc apart): bitwise equal to the packed run.
    if (nq == nf && !only) {
        const long long rs = qc + 2 * kc;
        std::vector<bf16> qkv(2 * nq * rs), o4(2 * nq * qc);
        for (int z = 0; z < 2; ++z)
            for (int i = 0; i < nq; ++i) {
                bf16* row = &qkv[(z * nq + i) * rs];
                memcpy(row, &q[i * qc], qc * sizeof(bf16));
                memcpy(row + qc, &k[i * kc], kc * sizeof(bf16));
                memcpy(row + qc + kc, &v[i * kc], kc * sizeof(bf16));
            }
        std::vector<float> sm4(2 * nq * heads), sl4(2 * nq * heads);
        launch((nq + 16 * FL_NW - 1) / (16 * FL_NW), heads, [&] {
            fn(qkv.data(), qpos.data(), qkv.data() + qc, qkv.data() + qc + kc, kvp.data(), bk.data(), bv.data(),
               brows.data(), bpos.data(), o4.data(), sm4.data(), sl4.data(), nq, nf, nb, nbt, heads, kvh, d, causal, sc2,
               (long long)nq * qc, (long long)nq * rs, (int)rs, (int)rs, 1, nullptr);
        }, 32 * FL_NW, 2);
        for (int z = 0; z < 2; ++z)
            if (memcmp(&o4[z * nq * qc], out.data(), nq * qc * sizeof(bf16)) != 0 ||
                memcmp(&sm4[z * nq * heads], sm.data(), nq * heads * 4) != 0 ||
                memcmp(&sl4[z * nq * heads], sl.data(), nq * heads * 4) != 0) {
                printf("  strided qkv (sequence %d) differs from the packed run\n", z);
                ++sbad;
            }
        // The same two sequences split 2 ways (the ViTs' split launch, session 12): each sequence's partials
        // splits·nq·heads·(d + 2) floats after the previous one's, the combine's grid y over the sequences;
        // against the unsplit strided run, per sequence.
        for (auto [sf, snw] : split_kernels) {
            const int splits = 2, qt = (nq + 16 * snw - 1) / (16 * snw);
            const size_t plen = (size_t)splits * nq * heads * (d + 2);
            std::vector<float> part(2 * plen, -777.f);
            std::vector<bf16> o5(2 * nq * qc);
            std::vector<float> sm5(2 * nq * heads), sl5(2 * nq * heads);
            launch(qt * splits, heads, [&] {
                sf(qkv.data(), qpos.data(), qkv.data() + qc, qkv.data() + qc + kc, kvp.data(), bk.data(), bv.data(),
                   brows.data(), bpos.data(), nullptr, nullptr, nullptr, nq, nf, nb, nbt, heads, kvh, d, causal, sc2,
                   (long long)nq * qc, (long long)nq * rs, (int)rs, (int)rs, splits, part.data());
            }, 32 * snw, 2);
            launch((nq * heads + 3) / 4, 2, [&] {
                attn_flash_combine(part.data(), splits, o5.data(), sm5.data(), sl5.data(), nq, heads, d, (long long)nq * qc);
            }, 128);
            for (int z = 0; z < 2; ++z) {
                double n2 = 0, d2 = 0;
                int zbad = 0;
                for (size_t x = 0; x < (size_t)nq * qc; ++x) {
                    float g = to_f32(o5[z * nq * qc + x]), w = to_f32(o4[z * nq * qc + x]);
                    if (std::isnan(g) != std::isnan(w)) { ++zbad; continue; }
                    if (std::isnan(g)) continue;
                    n2 += (double)(g - w) * (g - w); d2 += (double)w * w;
                }
                for (size_t x = 0; x < (size_t)nq * heads; ++x) {
                    const size_t at = z * nq * heads + x;
                    bool same_kind = (sl5[at] < 0) == (sl4[at] < 0) && std::isnan(sl5[at]) == std::isnan(sl4[at]);
                    bool close = sl4[at] <= 0 || std::isnan(sl4[at]) || sm4[at] == -INFINITY ||
                                 fabs(sl5[at] * exp2f(sm5[at] - sm4[at]) - sl4[at]) <= 1e-3f * fabs(sl4[at]) + 1e-6f;
                    if (!same_kind || !close) ++zbad;
                }
                if (zbad || (d2 > 0 && sqrt(n2 / d2) > 5e-3)) {
                    printf("  strided split 2 (%d warps), sequence %d: %d bad, rel_l2 %.3e\n", snw, z, zbad, d2 > 0 ? sqrt(n2 / d2) : 0.0);
                    ++sbad;
                }
            }
        }
    }
    // Key groups (KG = 2 groups of 4, 5 or 6 warps, one launch, the combine in shared memory): against the
    // exported kernel as the split-KV launches are (a different summation order: close, not bitwise; NaN and
    // zero rows and the stats' special values exact).
    struct Grp { const char* name; FlashFn f; int nw; };
    std::vector<Grp> groups;
    if (dp == 64) groups = {{"k2", attention_flash_k2_bf16_d64, 4}, {"k2w5", attention_flash_k2w5_bf16_d64, 5}, {"k2w6", attention_flash_k2w6_bf16_d64, 6}};
    if (dp == 80) groups = {{"k2", attention_flash_k2_bf16_d80, 4}, {"k2w5", attention_flash_k2w5_bf16_d80, 5}, {"k2w6", attention_flash_k2w6_bf16_d80, 6}};
    if (dp == 128) groups = {{"k2", attention_flash_k2_bf16_d128, 4}, {"k2w5", attention_flash_k2w5_bf16_d128, 5}, {"k2w6", attention_flash_k2w6_bf16_d128, 6}};
    if (only) groups.clear();
    for (auto& gk : groups) {
        std::vector<bf16> o6(nq * qc);
        std::vector<float> sm6(nq * heads, -555.f), sl6(nq * heads, -555.f);
        launch((nq + 16 * gk.nw - 1) / (16 * gk.nw), heads, [&] {
            gk.f(q.data(), qpos.data(), k.data(), v.data(), kvp.data(), bk.data(), bv.data(), brows.data(), bpos.data(),
                 o6.data(), sm6.data(), sl6.data(), nq, nf, nb, nbt, heads, kvh, d, causal, sc2, 0LL, 0LL, (int)qc, (int)kc, 1,
                 nullptr);
        }, 2 * 32 * gk.nw, 1, 2);
        sbad += vs_unsplit(gk.name, o6, sm6, sl6);
    }
    int vbad = 0;
    for (auto& var : vars) {
        std::vector<bf16> o2(nq * qc);
        std::vector<float> sm2(nq * heads), sl2(nq * heads);
        launch((nq + 16 * var.nw * var.mt - 1) / (16 * var.nw * var.mt), heads, [&] {
            var.f(q.data(), qpos.data(), k.data(), v.data(), kvp.data(), bk.data(), bv.data(), brows.data(),
                  bpos.data(), o2.data(), sm2.data(), sl2.data(), nq, nf, nb, nbt, heads, kvh, d, causal, sc2, 0LL, 0LL,
                  (int)qc, (int)kc, 1, nullptr);
        }, 32 * var.nw);
        bool same = memcmp(o2.data(), out.data(), o2.size() * sizeof(bf16)) == 0 &&
                    memcmp(sm2.data(), sm.data(), sm.size() * 4) == 0 && memcmp(sl2.data(), sl.data(), sl.size() * 4) == 0;
        // g4s (V's descriptor offsets swapped) is the wrong reading of the layout: it must differ.
        if (same == var.differs) { printf("  variant %s %s the exported kernel\n", var.name, same ? "equals" : "differs from"); ++vbad; }
    }
    // reference (double)
    std::vector<double> ref(nq * qc, 0.0), P((size_t)nq * heads * ncols, 0.0);
    std::vector<int> anyv(nq, 0);
    int grp = heads / kvh;
    for (int i = 0; i < nq; ++i)
        for (int h = 0; h < heads; ++h) {
            int kh = h / grp;
            std::vector<double> s(ncols); std::vector<int> vis(ncols);
            double m = -INFINITY; int any = 0;
            for (int c = 0; c < ncols; ++c) {
                // A base column whose row index is out of range is no column (the launcher's bounds rule).
                const bool okc = c < nf || (brows[c - nf] >= 0 && brows[c - nf] < nbt);
                vis[c] = 0;
                if (!okc) continue;
                const bf16* kr = c < nf ? &k[c * kc] : &bk[brows[c - nf] * kc];
                int pos = c < nf ? kvp[c] : bpos[c - nf];
                vis[c] = !(causal && pos > qpos[i]);
                if (!vis[c]) continue;
                any = 1;
                double dot = 0; for (int e = 0; e < d; ++e) dot += (double)to_f32(q[i * qc + h * d + e]) * to_f32(kr[kh * d + e]);
                s[c] = dot / sqrt((double)d);
                if (std::isnan(s[c]) || s[c] > m) m = std::isnan(m) ? m : s[c];
            }
            anyv[i] = any;
            if (!any) continue;
            double z = 0; for (int c = 0; c < ncols; ++c) if (vis[c]) { s[c] = exp(s[c] - m); z += s[c]; } else s[c] = 0;
            for (int c = 0; c < ncols; ++c) {
                double p = s[c] / z; P[((size_t)i * heads + h) * ncols + c] = p;
                if (!vis[c]) continue;
                const bf16* vr = c < nf ? &v[c * kc] : &bv[brows[c - nf] * kc];
                if (p != 0) for (int e = 0; e < d; ++e) ref[i * qc + h * d + e] += p * to_f32(vr[kh * d + e]);
                else if (std::isnan(p)) for (int e = 0; e < d; ++e) ref[i * qc + h * d + e] = NAN;
            }
        }
    double num = 0, den = 0; int bad = 0, shown = 0;
    for (size_t x = 0; x < out.size(); ++x) {
        double g = to_f32(out[x]), w = ref[x];
        if (std::isnan(w) || std::isnan(g)) { if (std::isnan(w) != std::isnan(g)) { if (shown++ < 5) printf("  nan mismatch [%zu] got %g want %g\n", x, g, w); ++bad; } continue; }
        num += (g - w) * (g - w); den += w * w;
        if (fabs(g - w) > 0.02 + 0.02 * fabs(w)) { if (shown++ < 5) printf("  [%zu] (row %lld col %lld) got %g want %g\n", x, (long long)(x / qc), (long long)(x % qc), g, w); ++bad; }
    }
    double l2 = sqrt(num / std::max(den, 1e-30));
    // probe
    double pl2 = 0; int pbad = 0;
    if (npr > 0) {
        std::vector<int> qr(npr), kp(npc), pcols(npc);
        for (int r = 0; r < npr; ++r) qr[r] = rng() % nq;
        if (npr > 1) qr[npr - 1] = qr[0];
        if (special && npr > 2) { qr[1] = 0; qr[2] = 1; }
        for (int j = 0; j < npc; ++j) kp[j] = rng() % (2 * nf + 8);
        kp[0] = -7;
        for (int j = 0; j < npc; ++j) {
            pcols[j] = -1;
            for (int c = 0; c < nf && pcols[j] < 0; ++c) if (kvp[c] == kp[j]) pcols[j] = c;
            for (int c = 0; c < nb && pcols[j] < 0; ++c) if (bpos[c] == kp[j]) pcols[j] = nf + c;
        }
        // attn_probe_maps against the host's maps (launcher geometry: 256 threads, one warp per column and
        // one thread per query row; also a 1-block grid, which must give the same maps).
        for (int blocks : {std::max((npc + 7) / 8, (nq + 255) / 256), 1}) {
            std::vector<int> row_of(nq, -99), cols(npc, -99);
            launch(blocks, 1, [&] {
                attn_probe_maps(qr.data(), npr, nq, row_of.data(), kp.data(), npc, kvp.data(), nf, bpos.data(), nb, cols.data());
            }, 256);
            for (int j = 0; j < npc; ++j)
                if (cols[j] != pcols[j]) { if (pbad++ < 5) printf("  maps col %d got %d want %d (%d blocks)\n", j, cols[j], pcols[j], blocks); }
            for (int i = 0; i < nq; ++i) {
                int want = -1;
                for (int r = 0; r < npr; ++r) if (qr[r] == i) want = r;
                if (row_of[i] != want) { if (pbad++ < 5) printf("  maps row_of[%d] got %d want %d (%d blocks)\n", i, row_of[i], want, blocks); }
            }
        }
        std::vector<float> scratch((size_t)npr * heads * npc, -123.f);
        launch((npr + 7) / 8, heads, [&] {
            attn_flash_probe_bf16(q.data(), qpos.data(), k.data(), kvp.data(), bk.data(), brows.data(), bpos.data(), qr.data(),
                                  pcols.data(), sm.data(), sl.data(), scratch.data(), nq, npr, npc, nf, nb, nbt, heads, kvh, d,
                                  causal, sc2, (int)qc, (int)kc);
        }, 256, (npc + 63) / 64);
        double pn = 0, pd = 0;
        for (int r = 0; r < npr; ++r)
            for (int j = 0; j < npc; ++j) {
                double g = 0, w = 0; bool gn = false;
                for (int h = 0; h < heads; ++h) {
                    float x = scratch[((size_t)r * heads + h) * npc + j];
                    if (x == -123.f) { printf("  probe slot unwritten r %d h %d j %d\n", r, h, j); ++pbad; }
                    g += x / heads;
                    int c = pcols[j];
                    if (c >= 0 && anyv[qr[r]]) w += P[((size_t)qr[r] * heads + h) * ncols + c] / heads;
                }
                if (std::isnan(g) || std::isnan(w)) { if (std::isnan(g) != std::isnan(w)) { if (pbad++ < 5) printf("  probe nan mismatch r %d j %d got %g want %g\n", r, j, g, w); } continue; }
                pn += (g - w) * (g - w); pd += w * w;
                if (fabs(g - w) > 1e-3 + 0.02 * fabs(w)) { if (pbad++ < 5) printf("  probe r %d j %d got %g want %g\n", r, j, g, w); }
            }
        pl2 = sqrt(pn / std::max(pd, 1e-30));
        // The probe on strided q and k (the LLM's in-place qkv rows): bitwise equal to the packed run.
        if (nq == nf) {
            const long long rs = qc + 2 * kc;
            std::vector<bf16> qkv(nq * rs);
            for (int i = 0; i < nq; ++i) {
                memcpy(&qkv[i * rs], &q[i * qc], qc * sizeof(bf16));
                memcpy(&qkv[i * rs + qc], &k[i * kc], kc * sizeof(bf16));
                memcpy(&qkv[i * rs + qc + kc], &v[i * kc], kc * sizeof(bf16));
            }
            std::vector<float> scratch2((size_t)npr * heads * npc, -123.f);
            launch((npr + 7) / 8, heads, [&] {
                attn_flash_probe_bf16(qkv.data(), qpos.data(), qkv.data() + qc, kvp.data(), bk.data(), brows.data(),
                                      bpos.data(), qr.data(), pcols.data(), sm.data(), sl.data(), scratch2.data(), nq, npr,
                                      npc, nf, nb, nbt, heads, kvh, d, causal, sc2, (int)rs, (int)rs);
            }, 256, (npc + 63) / 64);
            if (memcmp(scratch2.data(), scratch.data(), scratch.size() * sizeof(float)) != 0) {
                printf("  strided probe differs from the packed probe\n");
                ++pbad;
            }
        }
    }
    printf("%-28s rel_l2 %.3e bad %d | probe rel_l2 %.3e bad %d | %zu variants, %d differ | split+groups %d bad  %s\n", name,
           l2, bad, pl2, pbad, vars.size(), vbad, sbad,
           (bad == 0 && l2 < 1e-2 && pbad == 0 && pl2 < 1e-2 && vbad == 0 && sbad == 0) ? "ok" : "MISMATCH");
    return bad + pbad + vbad + sbad + (l2 >= 1e-2) + (pl2 >= 1e-2);
}

int main() {
    for (int w = 0; w < 16; ++w) warp_bar[w] = new std::barrier<>(32);
    emu_lazy = getenv("EMU_LAZY") != nullptr;
    int f = 0;
    f += run("L1 d128", 1, 1, 2, 2, 128, false, 0, 0, 1, 5, 1);
    f += run("L17 d128 probe", 17, 17, 2, 2, 128, false, 0, 0, 5, 20, 2);
    f += run("L70 causal gqa d64", 70, 70, 4, 2, 64, true, 0, 0, 9, 50, 3);
    f += run("d16 base probe", 37, 37, 2, 2, 16, false, 20, 9, 7, 40, 4);
    f += run("d24 causal base", 37, 37, 3, 3, 24, true, 20, 9, 7, 40, 5);
    f += run("d72 130 rows", 130, 130, 2, 2, 72, false, 0, 0, 3, 17, 6);
    f += run("d128 subset+base", 70, 80, 2, 2, 128, false, 100, 60, 10, 60, 7);
    f += run("d128 130x200+base 4 tiles", 130, 200, 2, 1, 128, true, 90, 77, 12, 90, 9);
    f += run("d64 special bidir", 70, 70, 2, 2, 64, false, 0, 0, 6, 30, 10, true);
    f += run("d32 special", 20, 23, 2, 2, 32, true, 10, 5, 6, 30, 8, true);
    f += run("d128 200 rows 3 q-tiles of 128", 200, 150, 2, 2, 128, false, 40, 30, 4, 20, 11);
    f += run("d72 causal 140+base", 140, 140, 2, 2, 72, true, 50, 20, 4, 20, 12);
    f += run("probe 3 column blocks d128", 90, 90, 2, 2, 128, false, 40, 30, 9, 150, 13);
    f += run("maps 300 rows 300 probed", 300, 300, 1, 1, 16, false, 0, 0, 300, 40, 14);
    // Whole base tiles (FL_BASE_TILES: the lean base loader and the voted unmasked softmax), bidirectional as the
    // OFT decoder: 150 fresh + 200 base columns (tiles 3 and 4 all base, 2 mixed, 5 partial), all valid, then with
    // invalid rows (a tile with one invalid column keeps the mask), GQA at d 64, and d 80 with every dim real.
    f += run("d128 150+200 base bidir", 150, 150, 2, 2, 128, false, 260, 200, 6, 40, 15);
    f += run("d128 150+200 base invalid", 150, 150, 2, 2, 128, false, 260, 200, 6, 40, 16, false, true);
    f += run("d64 gqa 100+150 base invalid", 100, 100, 4, 2, 64, false, 200, 150, 5, 30, 17, true, true);
    f += run("d80 90+140 base invalid", 90, 90, 2, 2, 80, false, 150, 140, 5, 30, 18, false, true);
    f += run("d128 causal 130+200 base", 130, 130, 2, 1, 128, true, 220, 200, 6, 40, 19, false, true);
    printf("%s\n", f ? "FAILURES" : "ALL OK");
    return f != 0;
}
