// Emulator driver: each memory-bound kernel with an 8-wide vector path (gelu, swiglu_cat, rmsnorm, add_rmsnorm,
// residual_layernorm, qkv_rope_inplace) runs twice on the same values, once
// from 16-byte aligned buffers (vector path) and once from buffers one element off (the scalar loop), and the
// outputs are compared: bit for bit where the two paths do the same operations in the same order, within one
// bf16 ulp where a block reduction sums in another order (the norms), and against a double reference.
#include "host.cpp"
#include <functional>
#include <memory>
#include <random>
thread_local dim3 threadIdx;
dim3 blockIdx, blockDim, gridDim;
static std::barrier<>* bar;
static std::vector<std::barrier<>*> warp_bars;
static float lanes[1024];
void __syncthreads() { bar->arrive_and_wait(); }
float __shfl_xor_sync(unsigned, float v, int o) {
    std::barrier<>* wb = warp_bars[threadIdx.x / 32];  // the warp's 32 lanes exchange
    lanes[threadIdx.x] = v;
    wb->arrive_and_wait();
    float r = lanes[threadIdx.x ^ o];
    wb->arrive_and_wait();
    return r;
}
static void launch(int grid, int threads, const std::function<void()>& body) {
    if (threads % 32 != 0) { printf("threads must be a multiple of 32\n"); abort(); }
    blockDim.x = threads;
    gridDim.x = grid;
    std::barrier<> b(threads);
    bar = &b;
    std::vector<std::unique_ptr<std::barrier<>>> wbs;
    warp_bars.clear();
    for (int w = 0; w < threads / 32; ++w) {
        wbs.push_back(std::make_unique<std::barrier<>>(32));
        warp_bars.push_back(wbs.back().get());
    }
    for (int x = 0; x < grid; ++x) {
        blockIdx.x = x;
        std::vector<std::thread> th;
        for (int t = 0; t < threads; ++t) th.emplace_back([t, &body] { threadIdx.x = t; body(); });
        for (auto& t : th) t.join();
    }
}
// A buffer of n T at a 16-byte aligned address (off = 0) or one element past it (off = 1).
template <typename T> struct Buf {
    std::vector<unsigned char> raw;
    T* p;
    Buf(size_t n, int off) : raw((n + 64) * sizeof(T) + 64) {
        auto a = (reinterpret_cast<unsigned long long>(raw.data()) + 63) & ~63ull;
        p = reinterpret_cast<T*>(a) + off;
    }
};
static std::mt19937 rng(7);
static float rnd() { return std::normal_distribution<float>(0.f, 1.f)(rng); }
template <typename T> static std::vector<T> randv(size_t n, float scale = 1.f) {
    std::vector<T> v(n);
    for (auto& x : v) x = from_f32<T>(rnd() * scale);
    return v;
}
template <typename T> static T* put(Buf<T>& b, const std::vector<T>& v) { memcpy(b.p, v.data(), v.size() * sizeof(T)); return b.p; }
template <typename T> static std::vector<float> get(const T* p, size_t n) {
    std::vector<float> r(n);
    for (size_t i = 0; i < n; ++i) r[i] = to_f32(p[i]);
    return r;
}
static int fails = 0;
// ulps: allowed distance in bf16 ulps (0 = identical bits; NaN must match NaN).
static void cmp(const char* what, const std::vector<float>& a, const std::vector<float>& b, int ulps) {
    int bad = 0, diff = 0;
    for (size_t i = 0; i < a.size(); ++i) {
        if (std::isnan(a[i]) || std::isnan(b[i])) { bad += std::isnan(a[i]) != std::isnan(b[i]); continue; }
        unsigned ua = __float_as_uint(a[i]) >> 16, ub = __float_as_uint(b[i]) >> 16;
        int d = (int)ua - (int)ub;
        if (d != 0) ++diff;
        if (d > ulps || d < -ulps) ++bad;
    }
    printf("  %-48s %s (%d of %zu differ, %d beyond %d ulp)\n", what, bad ? "FAIL" : "ok", diff, a.size(), bad, ulps);
    fails += bad != 0;
}
static void ref(const char* what, const std::vector<float>& got, const std::vector<double>& want, double tol) {
    double e = 0, n = 0;
    for (size_t i = 0; i < got.size(); ++i) { e += (got[i] - want[i]) * (got[i] - want[i]); n += want[i] * want[i]; }
    double r = std::sqrt(e / (n + 1e-30));
    printf("  %-48s %s (rel L2 %.2e vs double)\n", what, r < tol ? "ok" : "FAIL", r);
    fails += !(r < tol);
}

int main() {
    setvbuf(stdout, nullptr, _IONBF, 0);
    const int rows = 3;
    // gelu (in place) and swiglu_cat, 8-wide vs scalar.
    {
        const int n = rows * 1032;
        auto x = randv<bf16>(n, 2.f);
        std::vector<float> out[2];
        for (int off = 0; off < 2; ++off) {
            Buf<bf16> b(n, off);
            bf16* p = put(b, x);
            launch(5, 64, [&] { gelu_bf16(p, p, n); });
            out[off] = get(p, n);
        }
        cmp("gelu_bf16 vector vs scalar", out[0], out[1], 0);
        std::vector<double> w(n);
        for (int i = 0; i < n; ++i) { double v = to_f32(x[i]); w[i] = 0.5 * v * (1 + std::erf(v / std::sqrt(2.0))); }
        ref("gelu_bf16 vs double", out[0], w, 1e-2);
    }
    {
        const int inter = 1104;
        auto gu = randv<bf16>(rows * 2 * inter, 2.f);
        std::vector<float> out[2];
        for (int off = 0; off < 2; ++off) {
            Buf<bf16> b(gu.size(), off), y(rows * inter, off);
            bf16* p = put(b, gu);
            launch(7, 64, [&] { swiglu_cat_bf16(p, y.p, rows, inter); });
            out[off] = get(y.p, rows * inter);
        }
        cmp("swiglu_cat_bf16 vector vs scalar", out[0], out[1], 0);
        std::vector<double> w(rows * inter);
        for (int r = 0; r < rows; ++r)
            for (int c = 0; c < inter; ++c) {
                double g = to_f32(gu[r * 2 * inter + c]), u = to_f32(gu[r * 2 * inter + inter + c]);
                w[r * inter + c] = g / (1 + std::exp(-g)) * u;
            }
        ref("swiglu_cat_bf16 vs double", out[0], w, 1e-2);
    }
    // rmsnorm (f32 weights, the LLM's): threads as the launcher (cols / 32: four chunks each, all kept in
    // registers), half of that (eight chunks: four re-read), in place, and cols / 8 (one chunk each).
    for (int mode = 0; mode < 4; ++mode) {
        const int cols = 4096, threads = mode == 1 ? 64 : mode == 3 ? 512 : 128;
        auto x = randv<bf16>(rows * cols);
        auto wf = randv<float>(cols);
        std::vector<float> oy[2];
        for (int off = 0; off < 2; ++off) {
            Buf<bf16> bx(x.size(), off), by(x.size(), off);
            Buf<float> bwf(cols, off);
            bf16* px = put(bx, x);
            float* pw = put(bwf, wf);
            bf16* py = mode == 2 ? px : by.p;
            launch(rows, threads, [&] { rmsnorm_bf16_wf32(px, pw, py, cols, 1e-5f); });
            oy[off] = get(py, x.size());
        }
        const char* names[4][2] = {{"rmsnorm_bf16_wf32 (4 chunks a thread) y vector vs scalar", "rmsnorm_bf16_wf32 (4 chunks) y vs double"},
                                    {"rmsnorm_bf16_wf32 (8 chunks a thread) y vector vs scalar", "rmsnorm_bf16_wf32 (8 chunks) y vs double"},
                                    {"rmsnorm_bf16_wf32 in place y vector vs scalar", "rmsnorm_bf16_wf32 in place y vs double"},
                                    {"rmsnorm_bf16_wf32 (1 chunk a thread) y vector vs scalar", "rmsnorm_bf16_wf32 (1 chunk) y vs double"}};
        const char* name = names[mode][0];
        cmp(name, oy[0], oy[1], 1);
        std::vector<double> want(x.size());
        for (int i = 0; i < rows; ++i) {
            double ss = 0;
            for (int c = 0; c < cols; ++c) { double h = to_f32(x[i * cols + c]); ss += h * h; }
            double inv = 1 / std::sqrt(ss / cols + 1e-5);
            for (int c = 0; c < cols; ++c) want[i * cols + c] = wf[c] * to_f32(x[i * cols + c]) * inv;
        }
        ref(names[mode][1], oy[0], want, 1e-2);
    }
    // add_rmsnorm (f32 and bf16 weights): threads as the launcher (cols / 32: four chunks each, kept in
    // registers), half of that (eight: four re-read) and cols / 8 (one each).
    for (int threads : {128, 64, 512})
    for (int wbf = 0; wbf < 2; ++wbf) {
        if (wbf == 0) printf(" add_rmsnorm, %d threads:\n", threads);
        const int cols = 4096;
        auto x = randv<bf16>(rows * cols), r = randv<bf16>(rows * cols);
        auto wf = randv<float>(cols);
        auto wb = randv<bf16>(cols);
        std::vector<float> ox[2], oy[2];
        for (int off = 0; off < 2; ++off) {
            Buf<bf16> bx(x.size(), off), br(r.size(), off), by(x.size(), off), bwb(cols, off);
            Buf<float> bwf(cols, off);
            bf16 *px = put(bx, x), *pr = put(br, r);
            if (wbf) {
                bf16* pw = put(bwb, wb);
                launch(rows, threads, [&] { add_rmsnorm_bf16(px, pr, pw, by.p, cols, 1e-5f); });
            } else {
                float* pw = put(bwf, wf);
                launch(rows, threads, [&] { add_rmsnorm_bf16_wf32(px, pr, pw, by.p, cols, 1e-5f); });
            }
            ox[off] = get(px, x.size());
            oy[off] = get(by.p, x.size());
        }
        cmp(wbf ? "add_rmsnorm_bf16 x (sum) vector vs scalar" : "add_rmsnorm_bf16_wf32 x (sum) vector vs scalar", ox[0], ox[1], 0);
        cmp(wbf ? "add_rmsnorm_bf16 y vector vs scalar" : "add_rmsnorm_bf16_wf32 y vector vs scalar", oy[0], oy[1], 1);
        std::vector<double> want(x.size());
        for (int i = 0; i < rows; ++i) {
            double ss = 0;
            for (int c = 0; c < cols; ++c) { double h = ox[0][i * cols + c]; ss += h * h; }
            double inv = 1 / std::sqrt(ss / cols + 1e-5);
            for (int c = 0; c < cols; ++c) want[i * cols + c] = (wbf ? to_f32(wb[c]) : wf[c]) * ox[0][i * cols + c] * inv;
        }
        ref(wbf ? "add_rmsnorm_bf16 y vs double" : "add_rmsnorm_bf16_wf32 y vs double", oy[0], want, 1e-2);
    }
    // residual_layernorm: with / without LayerScale, with / without the norm output (160 threads: at most one
    // chunk each, kept in registers); mode 3: LayerScale and norm with 64 threads (three chunks: the re-reads);
    // mode 4: LayerScale and norm on 1024 of 1152 columns (rows ld = 1152 apart: DINOv2's rows in the padded
    // batch of both ViTs), the columns past 1024 of x and y left as they were.
    for (int mode = 0; mode < 5; ++mode) {
        const int cols = mode == 4 ? 1024 : 1152, ld = 1152;
        auto x = randv<bf16>(rows * ld), r = randv<bf16>(rows * ld), y0 = randv<bf16>(rows * ld);
        auto g = randv<float>(cols, 0.1f);
        auto w = randv<float>(cols), bb = randv<float>(cols);
        std::vector<float> ox[2], oy[2];
        for (int off = 0; off < 2; ++off) {
            Buf<bf16> bx(x.size(), off), br(r.size(), off), by(x.size(), off);
            Buf<float> bg(cols, off), bw(cols, off), bbb(cols, off);
            bf16 *px = put(bx, x), *pr = put(br, r), *py0 = put(by, y0);
            float *pg = mode == 1 ? nullptr : put(bg, g), *pw = put(bw, w), *pb = put(bbb, bb);
            bf16* py = mode == 2 ? nullptr : py0;
            launch(rows, mode == 3 ? 64 : 160, [&] { residual_layernorm_bf16(px, pr, pg, mode == 2 ? nullptr : pw, mode == 2 ? nullptr : pb, py, cols, ld, 1e-6f); });
            ox[off] = get(px, x.size());
            oy[off] = mode == 2 ? std::vector<float>() : get(py, x.size());
        }
        const char* names[5][2] = {{"residual_layernorm (ls) x", "residual_layernorm (ls) y"},
                                    {"residual_layernorm (no ls) x", "residual_layernorm (no ls) y"},
                                    {"residual_layernorm (no norm) x", ""},
                                    {"residual_layernorm (ls, 3 chunks/thread) x", "residual_layernorm (ls, 3 chunks/thread) y"},
                                    {"residual_layernorm (ls, 1024 of 1152 columns) x", "residual_layernorm (ls, 1024 of 1152 columns) y"}};
        cmp(names[mode][0], ox[0], ox[1], 0);
        if (cols < ld) {
            // The columns past `cols` are not the kernel's: both outputs keep the values they had.
            std::vector<float> px, wx, py, wy;
            for (int i = 0; i < rows; ++i)
                for (int c = cols; c < ld; ++c) {
                    px.push_back(ox[0][i * ld + c]);
                    wx.push_back(to_f32(x[i * ld + c]));
                    py.push_back(oy[0][i * ld + c]);
                    wy.push_back(to_f32(y0[i * ld + c]));
                }
            cmp("residual_layernorm x columns past cols untouched", px, wx, 0);
            cmp("residual_layernorm y columns past cols untouched", py, wy, 0);
        }
        if (mode != 2) {
            cmp(names[mode][1], oy[0], oy[1], 1);
            std::vector<float> got;
            std::vector<double> want;
            for (int i = 0; i < rows; ++i) {
                double m = 0, v = 0;
                for (int c = 0; c < cols; ++c) m += ox[0][i * ld + c];
                m /= cols;
                for (int c = 0; c < cols; ++c) v += (ox[0][i * ld + c] - m) * (ox[0][i * ld + c] - m);
                double inv = 1 / std::sqrt(v / cols + 1e-6);
                for (int c = 0; c < cols; ++c) {
                    want.push_back((ox[0][i * ld + c] - m) * inv * w[c] + bb[c]);
                    got.push_back(oy[0][i * ld + c]);
                }
            }
            ref("residual_layernorm y vs double", got, want, 1e-2);
        }
    }
    // qkv_rope_inplace: GQA heads, RoPE in place in the qkv rows, K/V collection with a skipped row; 48 tasks
    // on 32 threads (the launcher's block, ⌈(hq + hkv)·d / 32⌉ rounded to a warp: two tasks for some, both
    // loaded up front), on 64 (one task each), and 96 tasks (8 + 4 heads) on 32 (three each: the third
    // loaded in the loop).
    for (auto [threads, hq, hkv] : {std::array<int, 3>{32, 4, 2}, {64, 4, 2}, {32, 8, 4}}) {
        const int d = 128, qd = hq * d, kd = hkv * d, w3 = qd + 2 * kd;
        auto qkv = randv<bf16>(rows * w3);
        std::vector<int> pos = {3, 17, 600}, dst = {1, -1, 0};
        std::vector<float> invf(d / 2);
        for (int i = 0; i < d / 2; ++i) invf[i] = std::pow(10000.f, -2.f * i / d);
        std::vector<float> oqkv[2], okc[2], ovc[2];
        for (int off = 0; off < 2; ++off) {
            Buf<bf16> b(qkv.size(), off), kc(2 * kd, off), vc(2 * kd, off);
            memset(kc.p, 0, 2 * kd * 2);
            memset(vc.p, 0, 2 * kd * 2);
            bf16* p = put(b, qkv);
            launch(rows, threads, [&] { qkv_rope_inplace_bf16(p, pos.data(), invf.data(), hq, hkv, d, dst.data(), kc.p, vc.p); });
            oqkv[off] = get(p, qkv.size());
            okc[off] = get(kc.p, 2 * kd);
            ovc[off] = get(vc.p, 2 * kd);
        }
        printf(" qkv_rope_inplace_bf16, %d + %d heads, %d threads:\n", hq, hkv, threads);
        cmp("  qkv", oqkv[0], oqkv[1], 0);
        cmp("  collected k", okc[0], okc[1], 0);
        cmp("  collected v", ovc[0], ovc[1], 0);
        // q and k heads rotated, v untouched; the collected rows equal the row's rotated k and its v.
        std::vector<double> want(rows * w3);
        for (int r = 0; r < rows; ++r)
            for (int h = 0; h < hq + 2 * hkv; ++h)
                for (int i = 0; i < d; ++i) {
                    const int c = r * w3 + h * d + i;
                    if (h >= hq + hkv) { want[c] = to_f32(qkv[c]); continue; }
                    const int j = i < d / 2 ? i : i - d / 2;
                    double a = to_f32(qkv[r * w3 + h * d + j]), bq = to_f32(qkv[r * w3 + h * d + j + d / 2]);
                    double th = (double)pos[r] * invf[j];
                    want[c] = i < d / 2 ? a * std::cos(th) - bq * std::sin(th) : bq * std::cos(th) + a * std::sin(th);
                }
        ref("  qkv vs double", oqkv[0], want, 1e-2);
        std::vector<float> wk(2 * kd), wv(2 * kd);
        for (int r = 0; r < rows; ++r) {
            if (dst[r] < 0) continue;
            for (int c = 0; c < kd; ++c) {
                wk[dst[r] * kd + c] = oqkv[0][r * w3 + qd + c];
                wv[dst[r] * kd + c] = oqkv[0][r * w3 + qd + kd + c];
            }
        }
        cmp("  collected k = the rotated k rows", okc[0], wk, 0);
        cmp("  collected v = the v rows", ovc[0], wv, 0);
    }
    printf(fails ? "SOME FAILED\n" : "ALL OK\n");
    return fails != 0;
}
