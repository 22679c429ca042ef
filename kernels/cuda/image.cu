// image.cu: im2col for the 14×14 patch embedding, and u8 HWC → CHW per-channel normalisation.
// Spec: kernels/src/patch.rs (im2col) and kernels/src/image.rs (normalisation).

// img (C, H, W) → cols (np, C·p·p), np = (H/p)·(W/p) in raster order; each row ordered (c, ky, kx).
template <typename T>
__device__ void im2col_k(const T* img, T* out, int C, int H, int W, int p) {
    const int gw = W / p;
    const long long rowlen = (long long)C * p * p;
    const long long n = (long long)(H / p) * gw * rowlen;
    CG_GRID_STRIDE(idx, n) {
        const long long row = idx / rowlen;
        const int j = (int)(idx % rowlen);
        const int ch = j / (p * p), ky = (j / p) % p, kx = j % p;
        const int py = (int)(row / gw), px = (int)(row % gw);
        out[idx] = img[(long long)ch * H * W + (long long)(py * p + ky) * W + px * p + kx];
    }
}

// out[c, y, x] = (img[y, x, c] / 255 - mean[c]) / std[c]; img (H, W, C) u8.
template <typename T>
__device__ void normalize_hwc_u8_k(const unsigned char* img, const float* mean, const float* stdv, T* out, int C, int H, int W) {
    const long long n = (long long)C * H * W;
    CG_GRID_STRIDE(idx, n) {
        const int c = (int)(idx / ((long long)H * W));
        const long long yx = idx % ((long long)H * W);
        const float v = (float)img[yx * C + c] / 255.0f;
        out[idx] = from_f32<T>((v - mean[c]) / stdv[c]);
    }
}

extern "C" __global__ void im2col_f32(const float* img, float* out, int C, int H, int W, int p) { im2col_k<float>(img, out, C, H, W, p); }
extern "C" __global__ void im2col_bf16(const bf16* img, bf16* out, int C, int H, int W, int p) { im2col_k<bf16>(img, out, C, H, W, p); }
extern "C" __global__ void normalize_hwc_u8_f32(const unsigned char* img, const float* mean, const float* stdv, float* out, int C, int H, int W) {
    normalize_hwc_u8_k<float>(img, mean, stdv, out, C, H, W);
}
extern "C" __global__ void normalize_hwc_u8_bf16(const unsigned char* img, const float* mean, const float* stdv, bf16* out, int C, int H, int W) {
    normalize_hwc_u8_k<bf16>(img, mean, stdv, out, C, H, W);
}
