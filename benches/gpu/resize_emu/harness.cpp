// Runs kernels/cuda/image.cu's resize_axis_u8 (its text, appended below by run.sh) serially on the host, as
// cuda::ops::resize_u8 chains its passes, and compares with the CPU op's bytes (kernels/examples/resize_cases.rs).
#include <algorithm>
#include <cstdio>
#include <fstream>
#include <vector>
using std::max;
using std::min;
struct Dim { long long x; };
static Dim blockIdx{0}, blockDim{1}, gridDim{1}, threadIdx{0};
#define CG_GRID_STRIDE(i, n) for (long long i = 0; i < (n); ++i)
static void cg_grid_wait() {}
void resize_axis_u8(const unsigned char* in, unsigned char* out, const int* start, const int* at, const int* k,
                    int outer, int n_in, int n_out, int inner);

int main(int argc, char** argv) {
    std::ifstream f(argv[1]);
    int cases = 0, bad = 0;
    f >> cases;
    for (int c = 0; c < cases; ++c) {
        int h, w, oh, ow;
        f >> h >> w >> oh >> ow;
        const int n_out[2] = {ow, oh};
        std::vector<int> st[2], at[2], k[2];
        for (int a = 0; a < 2; ++a) {
            int nk;
            f >> nk;
            st[a].resize(n_out[a]);
            at[a].resize(n_out[a] + 1);
            k[a].resize(nk);
            for (auto& v : st[a]) f >> v;
            for (auto& v : at[a]) f >> v;
            for (auto& v : k[a]) f >> v;
        }
        std::vector<unsigned char> in(h * w * 3), want(oh * ow * 3), mid, out;
        for (auto& v : in) { int x; f >> x; v = (unsigned char)x; }
        for (auto& v : want) { int x; f >> x; v = (unsigned char)x; }
        mid = in;
        if (w != ow) {
            mid.assign(h * ow * 3, 0);
            resize_axis_u8(in.data(), mid.data(), st[0].data(), at[0].data(), k[0].data(), h, w, ow, 3);
        }
        out = mid;
        if (h != oh) {
            out.assign(oh * ow * 3, 0);
            resize_axis_u8(mid.data(), out.data(), st[1].data(), at[1].data(), k[1].data(), 1, h, oh, ow * 3);
        }
        int diff = 0;
        for (size_t i = 0; i < want.size(); ++i) diff += out.size() != want.size() || out[i] != want[i];
        printf("%4dx%-4d -> %4dx%-4d %6d of %zu bytes differ\n", h, w, oh, ow, diff, want.size());
        bad += diff;
    }
    return cases > 0 && bad == 0 ? 0 : 1;
}
