// Emulator driver for kernels/cuda/fused.cu: qkv_rope_inplace_{bf16,f32} and swiglu_rms_cat_{bf16,f32} run as
// host C++ (one std::thread per CUDA thread, __syncthreads a block barrier, shuffles through per-warp boxes)
// on deterministic cases, against a double-precision reference from the same rounded inputs. Exit 1 on any
// mismatch. Geometry as kernels/src/cuda/launch.rs (rope_grid_rows, swiglu_grid_rows) unless a case forces it.
#include "fu_host.cpp"
#include <cstdint>
#include <cstdlib>
#include <functional>
#include <algorithm>
#include <string>
thread_local dim3 threadIdx;
dim3 blockIdx, blockDim, gridDim;
std::atomic<int> emu_rope_vec{0}, emu_swiglu_vec{0};
static std::barrier<>* cta_bar;
static std::barrier<>* warp_bar[32];
static float boxes[32][32];
void __syncthreads() { cta_bar->arrive_and_wait(); }
float __shfl_xor_sync(unsigned, float v, int o) {
    const int w = threadIdx.x >> 5, lane = threadIdx.x & 31;
    boxes[w][lane] = v;
    warp_bar[w]->arrive_and_wait();
    const float r = boxes[w][lane ^ o];
    warp_bar[w]->arrive_and_wait();
    return r;
}
static void launch(int blocks, int threads, const std::function<void()>& body) {
    if (threads % 32 || threads < 32 || threads > 1024) { printf("bad block %d\n", threads); exit(2); }
    blockDim.x = threads; gridDim.x = blocks;
    cta_bar = new std::barrier<>(threads);
    for (int b = 0; b < blocks; ++b) {
        blockIdx.x = b;
        std::vector<std::thread> th;
        for (int t = 0; t < threads; ++t) th.emplace_back([t, &body] { threadIdx.x = t; body(); });
        for (auto& t : th) t.join();
    }
    delete cta_bar;
}
// launch.rs: grid_rows(rows, cols) threads = clamp(round_up(ceil(cols / 4), 32), 32, 1024).
static int grid_threads(int cols) { return std::clamp((cols + 3) / 4 + 31 - ((cols + 3) / 4 + 31) % 32, 32, 1024); }
static int rope_threads(int hq, int hkv, int d) { return grid_threads(((hq + hkv) * d + 7) / 8); }
static int swiglu_threads(int inter) { return grid_threads((inter + 7) / 8); }

static uint32_t rs = 12345;
static float urand(float lo, float hi) { rs = rs * 1664525u + 1013904223u; return lo + (hi - lo) * ((rs >> 8) / 16777216.0f); }
// A T buffer whose data starts `off` elements after a 16-byte boundary (off = 1: the kernels' scalar path).
template <typename T> struct Buf {
    std::vector<cg_v16> s; T* p; size_t n;
    Buf(size_t n_, int off = 0) : s((n_ + off) * sizeof(T) / 16 + 2), p((T*)s.data() + off), n(n_) {}
    T& operator[](size_t i) { return p[i]; }
    float f(size_t i) const { return to_f32(p[i]); }
};
template <typename T> static void fill(Buf<T>& b, float lo, float hi) { for (size_t i = 0; i < b.n; ++i) b[i] = from_f32<T>(urand(lo, hi)); }
template <typename T> static unsigned bits(T v) { unsigned u = 0; memcpy(&u, &v, sizeof(T)); return u; }

// Per-tensor comparison: rel L2 and an elementwise bound |got − want| ≤ rtol·|want| + atol.
struct Cmp {
    double n2 = 0, d2 = 0, maxerr = 0; long bad = 0; std::string first;
    void add(double g, double w, double rtol, double atol, const char* what, size_t at) {
        const double e = std::isnan(g) ? INFINITY : fabs(g - w);
        n2 += e * e; d2 += w * w; maxerr = std::max(maxerr, e);
        if (!(e <= rtol * fabs(w) + atol) && bad++ == 0) {
            char s[160]; snprintf(s, sizeof s, " first bad %s[%zu] got %g want %g;", what, at, g, w); first = s;
        }
    }
    double l2() const { return d2 > 0 ? sqrt(n2 / d2) : sqrt(n2); }
};
template <typename T> struct Tol { static constexpr double l2 = 2e-3, rtol = 1.0 / 128, atol = 1e-6; };
template <> struct Tol<float> { static constexpr double l2 = 1e-5, rtol = 1e-5, atol = 1e-5; };

int failures = 0;
static void report(const std::string& name, const char* path, bool path_ok, std::vector<std::pair<const char*, Cmp*>> cs,
                   double l2tol, long exact_bad = -1) {
    bool ok = path_ok;
    std::string s;
    char b[200];
    for (auto& [n, c] : cs) {
        snprintf(b, sizeof b, " %s l2 %.2e max %.1e bad %ld;", n, c->l2(), c->maxerr, c->bad);
        s += b;
        if (c->bad || c->l2() >= l2tol) { ok = false; s += c->first; }
    }
    if (exact_bad >= 0) { snprintf(b, sizeof b, " f32-formula diffs %ld;", exact_bad); s += b; ok = ok && exact_bad == 0; }
    printf("%-44s %-6s%s %s\n", name.c_str(), path, s.c_str(), ok ? "ok" : "MISMATCH");
    failures += !ok;
}

template <typename T> using RopeFn = void (*)(T*, const int*, const float*, int, int, int, const int*, T*, T*, const T*, int, float);
// One qkv_rope_inplace case. off_qkv / off_kc: element offsets (1 = misaligned); threads 0 = the launcher's.
template <typename T>
static void rope_case(const char* tname, RopeFn<T> fn, const char* geo, int rows, int hq, int hkv, int d, int hidden,
                      bool with_xs, bool with_kv, int off_qkv = 0, int off_kc = 0, int threads = 0) {
    const int qd = hq * d, kd = hkv * d, rl = qd + 2 * kd, half = d / 2, ncache = rows + 3;
    const float eps = 1e-5f;
    if (!threads) threads = rope_threads(hq, hkv, d);
    Buf<T> qkv(rows * rl, off_qkv), xs(rows * hidden), kc(ncache * kd, off_kc), vc(ncache * kd, off_kc);
    fill(qkv, -3, 3); fill(xs, -3, 3);
    const T sentinel = from_f32<T>(-777.f);
    for (size_t i = 0; i < kc.n; ++i) kc[i] = vc[i] = sentinel;
    std::vector<int> pos(rows), dst(rows);
    std::vector<float> inv(half);
    for (int i = 0; i < half; ++i) inv[i] = powf(10000.f, -2.f * i / d);
    for (int r = 0; r < rows; ++r) { pos[r] = (int)urand(0, 2048); dst[r] = r % 3 == 1 ? -1 : ncache - 1 - r; }
    std::vector<T> in(qkv.p, qkv.p + qkv.n);
    emu_rope_vec = 0;
    launch(rows, threads, [&] {
        fn(qkv.p, pos.data(), inv.data(), hq, hkv, d, with_kv ? dst.data() : nullptr, kc.p, vc.p,
           with_xs ? xs.p : nullptr, hidden, eps);
    });
    const int vec_rows = emu_rope_vec.load() / threads;
    int want_vec_rows = 0;  // the documented path rule, per row (kv_dst −1 rows ignore kc / vc's alignment)
    for (int r = 0; r < rows; ++r)
        want_vec_rows += d % 16 == 0 && half <= 128 && !off_qkv && (!with_kv || dst[r] < 0 || !off_kc) && (!with_xs || hidden % 8 == 0);
    char path[16];
    snprintf(path, sizeof path, vec_rows == rows ? "vec" : vec_rows ? "vec%d/%d" : "scalar", vec_rows, rows);
    Cmp cq, ck, cv, ckc, cvc, cun;
    long exact = 0;
    const double rt = Tol<T>::rtol, at = Tol<T>::atol;
    std::vector<char> collected(ncache, 0);
    for (int r = 0; r < rows; ++r) {
        double sc = 1;
        if (with_xs) {
            double ss = 0;
            for (int c = 0; c < hidden; ++c) ss += (double)xs.f(r * hidden + c) * xs.f(r * hidden + c);
            sc = 1 / sqrt(ss / hidden + eps);
        }
        const int kr = with_kv ? dst[r] : -1;
        if (kr >= 0) collected[kr] = 1;
        auto X = [&](int c) { return (double)to_f32(in[r * rl + c]); };
        for (int h = 0; h < hq + hkv; ++h)
            for (int i = 0; i < half; ++i) {
                const float angf = (float)pos[r] * inv[i];  // the kernel's f32 angle
                const double ang = angf, a = X(h * d + i) * sc, b = X(h * d + i + half) * sc;
                const double lo = a * cos(ang) - b * sin(ang), hi = b * cos(ang) + a * sin(ang);
                const size_t il = r * rl + h * d + i, ih = il + half;
                Cmp& c = h < hq ? cq : ck;
                c.add(qkv.f(il), lo, rt, at, h < hq ? "q" : "k", il);
                c.add(qkv.f(ih), hi, rt, at, h < hq ? "q" : "k", ih);
                if (h >= hq && kr >= 0) {
                    const size_t jl = (size_t)kr * kd + (h - hq) * d + i;
                    ckc.add(kc.f(jl), lo, rt, at, "kc", jl);
                    ckc.add(kc.f(jl + half), hi, rt, at, "kc", jl + half);
                }
                if (!with_xs) {  // the pre-existing formula in f32: bitwise
                    float s, cs;
                    sincosf(angf, &s, &cs);
                    const float af = to_f32(in[il]), bf = to_f32(in[ih]);
                    exact += bits(qkv[il]) != bits(from_f32<T>(af * cs - bf * s));
                    exact += bits(qkv[ih]) != bits(from_f32<T>(bf * cs + af * s));
                    if (h >= hq && kr >= 0) exact += bits(kc[(size_t)kr * kd + (h - hq) * d + i]) != bits(qkv[il]) ||
                                                      bits(kc[(size_t)kr * kd + (h - hq) * d + i + half]) != bits(qkv[ih]);
                }
            }
        for (int c = 0; c < kd; ++c) {
            const size_t iv = r * rl + qd + kd + c;
            cv.add(qkv.f(iv), X(qd + kd + c) * sc, with_xs ? rt : 0, with_xs ? at : 0, "v", iv);
            if (kr >= 0) {
                cvc.add(vc.f((size_t)kr * kd + c), X(qd + kd + c) * sc, with_xs ? rt : 0, with_xs ? at : 0, "vc", (size_t)kr * kd + c);
                exact += bits(vc[(size_t)kr * kd + c]) != bits(qkv[iv]);
            }
        }
    }
    for (int j = 0; j < ncache; ++j)  // rows not collected stay untouched
        if (!collected[j])
            for (int c = 0; c < kd; ++c) {
                cun.add(kc.f((size_t)j * kd + c), to_f32(sentinel), 0, 0, "kc(untouched)", (size_t)j * kd + c);
                cun.add(vc.f((size_t)j * kd + c), to_f32(sentinel), 0, 0, "vc(untouched)", (size_t)j * kd + c);
            }
    char name[160];
    snprintf(name, sizeof name, "rope %s %s%s%s t%d", tname, geo, with_xs ? " +xs" : "", with_kv ? " +kv" : "", threads);
    report(name, path, vec_rows == want_vec_rows,
           {{"q", &cq}, {"k", &ck}, {"v", &cv}, {"kc", &ckc}, {"vc", &cvc}, {"kc/vc untouched", &cun}}, Tol<T>::l2, with_xs ? -1 : exact);
}

template <typename T> using SwFn = void (*)(const T*, T*, int, const T*, int, float);
template <typename T>
static void swiglu_case(const char* tname, SwFn<T> fn, const char* geo, int rows, int inter, int hidden, bool want_vec,
                        int off_y = 0, int threads = 0) {
    const float eps = 1e-6f;
    if (!threads) threads = swiglu_threads(inter);
    Buf<T> gu(rows * 2 * inter), xs(rows * hidden), y(rows * inter, off_y);
    fill(gu, -3, 3); fill(xs, -3, 3);
    for (size_t i = 0; i < y.n; ++i) y[i] = from_f32<T>(NAN);
    emu_swiglu_vec = 0;
    launch(rows, threads, [&] { fn(gu.p, y.p, inter, xs.p, hidden, eps); });
    const int vec_rows = emu_swiglu_vec.load() / threads;
    Cmp cy;
    for (int r = 0; r < rows; ++r) {
        double ss = 0;
        for (int c = 0; c < hidden; ++c) ss += (double)xs.f(r * hidden + c) * xs.f(r * hidden + c);
        const double sc = 1 / sqrt(ss / hidden + eps);
        for (int c = 0; c < inter; ++c) {
            const double g = gu.f(r * 2 * inter + c) * sc, u = gu.f(r * 2 * inter + inter + c) * sc;
            cy.add(y.f(r * inter + c), g / (1 + exp(-g)) * u, Tol<T>::rtol, Tol<T>::atol, "y", r * inter + c);
        }
    }
    char name[160];
    snprintf(name, sizeof name, "swiglu_rms %s %s t%d", tname, geo, threads);
    report(name, vec_rows == rows ? "vec" : vec_rows ? "mixed" : "scalar", vec_rows == (want_vec ? rows : 0), {{"y", &cy}}, Tol<T>::l2);
}

template <typename T>
static void rope_all(const char* tn, RopeFn<T> fn) {
    for (int m = 0; m < 4; ++m) {
        const bool xs = m & 2, kv = m & 1;
        rope_case<T>(tn, fn, "d128 4+4 h256", 5, 4, 4, 128, 256, xs, kv);
        rope_case<T>(tn, fn, "d128 gqa 8+2 h256", 5, 8, 2, 128, 256, xs, kv);
        rope_case<T>(tn, fn, "d64 6+3 h512", 4, 6, 3, 64, 512, xs, kv);
        rope_case<T>(tn, fn, "d128 8+8 tails", 4, 8, 8, 128, 256, xs, kv, 0, 0, 32);
        rope_case<T>(tn, fn, "d12 3+1 h40", 5, 3, 1, 12, 40, xs, kv);
        rope_case<T>(tn, fn, "d288 2+1 h256", 3, 2, 1, 288, 256, xs, kv);
        rope_case<T>(tn, fn, "d128 4+2 misaligned qkv", 4, 4, 2, 128, 256, xs, kv, 1, 0);
        if (kv) rope_case<T>(tn, fn, "d128 4+2 misaligned kc", 4, 4, 2, 128, 256, xs, kv, 0, 1);
        if (xs) rope_case<T>(tn, fn, "d128 4+4 h260", 4, 4, 4, 128, 260, xs, kv);
    }
}
template <typename T>
static void swiglu_all(const char* tn, SwFn<T> fn) {
    swiglu_case<T>(tn, fn, "i352 h256", 5, 352, 256, true);
    swiglu_case<T>(tn, fn, "i1376 h256", 4, 1376, 256, true);
    swiglu_case<T>(tn, fn, "i1376 h256 tail", 4, 1376, 256, true, 0, 32);
    swiglu_case<T>(tn, fn, "i11008 h4096", 2, 11008, 4096, true);
    swiglu_case<T>(tn, fn, "i350 h256", 4, 350, 256, false);
    swiglu_case<T>(tn, fn, "i352 h260", 4, 352, 260, false);
    swiglu_case<T>(tn, fn, "i352 h256 misaligned y", 4, 352, 256, false, 1);
    swiglu_case<T>(tn, fn, "i1001 h333", 3, 1001, 333, false, 0, 64);
}

int main() {
    for (auto& b : warp_bar) b = new std::barrier<>(32);
    rope_all<bf16>("bf16", qkv_rope_inplace_bf16);
    rope_all<float>("f32", qkv_rope_inplace_f32);
    swiglu_all<bf16>("bf16", swiglu_rms_cat_bf16);
    swiglu_all<float>("f32", swiglu_rms_cat_f32);
    printf("%s (%d failing)\n", failures ? "FAILURES" : "ALL OK", failures);
    return failures != 0;
}
