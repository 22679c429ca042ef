// image.cu: im2col for the 14×14 patch embedding, and u8 HWC → CHW per-channel normalisation.
// Spec: kernels/src/patch.rs (im2col) and kernels/src/image.rs (normalisation).

// img (C, H, W) → cols (np, C·p·p), np = (H/p)·(W/p) in raster order; each row ordered (c, ky, kx) and `ld` ≥ C·p·p
// elements long, the columns past C·p·p zero (the embedding graph pads OFT's 588 to 592: rows a multiple of 16 bytes,
// which cuBLASLt's sm_90 kernels need; at 1176-byte rows it took an sm_80 kernel, ≈ 16 µs a backbone on the H100).
template <typename T>
__device__ void im2col_k(const T* img, T* out, int C, int H, int W, int p, int ld) {
    const int gw = W / p;
    const long long rowlen = (long long)C * p * p;
    const long long n = (long long)(H / p) * gw * ld;
    CG_GRID_STRIDE(idx, n) {
        const long long row = idx / ld;
        const int j = (int)(idx % ld);
        if (j >= rowlen) {
            out[idx] = from_f32<T>(0.0f);
            continue;
        }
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

extern "C" __global__ void im2col_f32(const float* img, float* out, int C, int H, int W, int p, int ld) { cg_grid_wait(); im2col_k<float>(img, out, C, H, W, p, ld); }
extern "C" __global__ void im2col_bf16(const bf16* img, bf16* out, int C, int H, int W, int p, int ld) { cg_grid_wait(); im2col_k<bf16>(img, out, C, H, W, p, ld); }
extern "C" __global__ void normalize_hwc_u8_f32(const unsigned char* img, const float* mean, const float* stdv, float* out, int C, int H, int W) {
    cg_grid_wait();
    normalize_hwc_u8_k<float>(img, mean, stdv, out, C, H, W);
}
extern "C" __global__ void normalize_hwc_u8_bf16(const unsigned char* img, const float* mean, const float* stdv, bf16* out, int C, int H, int W) {
    cg_grid_wait();
    normalize_hwc_u8_k<bf16>(img, mean, stdv, out, C, H, W);
}

// The TF centre crop (kernels/src/image.rs center_crop_tf) of `views` u8 (H, W, 3) images fused with the
// normalisation of both backbones (normalize_hwc_u8's formula), one thread per output pixel:
//   crop[v] (H, W, 3) u8 = the crop of img[v], or a copy when itab is null;
//   out_a[v] (3, H, W) = (crop/255 − mean_a[c]) / std_a[c] and out_b likewise (each skipped when null).
// Taps from the host (image::center_crop_taps): itab = [t (H), b (H), l (W), r (W)] (t or l < 0: the sample is
// outside the image, TF's extrapolation value 0), ftab = [ly (H), lx (W)]; inv255 = (f32)(1/255 in f64).
// f32 with _rn intrinsics (no FMA contraction), so the crop equals the CPU op bit for bit.
template <typename T>
__device__ void crop_normalize2_k(const unsigned char* img, unsigned char* crop, const int* itab, const float* ftab,
                                  float inv255, const float* mean_a, const float* std_a, T* out_a,
                                  const float* mean_b, const float* std_b, T* out_b, int H, int W, int views) {
    const long long plane = (long long)H * W;
    const long long n = (long long)views * plane;
    CG_GRID_STRIDE(idx, n) {
        const int v = (int)(idx / plane);
        const long long yx = idx - (long long)v * plane;
        const int y = (int)(yx / W), x = (int)(yx - (long long)(yx / W) * W);
        const unsigned char* im = img + (long long)v * plane * 3;
        unsigned char px[3];
        if (itab == nullptr) {
            for (int c = 0; c < 3; ++c) px[c] = im[yx * 3 + c];
        } else {
            const int t = itab[y], b = itab[H + y], l = itab[2 * H + x], r = itab[2 * H + W + x];
            const float ly = ftab[y], lx = ftab[H + x];
            for (int c = 0; c < 3; ++c) {
                float val = 0.0f;
                if (t >= 0 && l >= 0) {
                    const float tl = __fmul_rn((float)im[((long long)t * W + l) * 3 + c], inv255);
                    const float tr = __fmul_rn((float)im[((long long)t * W + r) * 3 + c], inv255);
                    const float bl = __fmul_rn((float)im[((long long)b * W + l) * 3 + c], inv255);
                    const float br = __fmul_rn((float)im[((long long)b * W + r) * 3 + c], inv255);
                    const float top = __fadd_rn(tl, __fmul_rn(__fsub_rn(tr, tl), lx));
                    const float bot = __fadd_rn(bl, __fmul_rn(__fsub_rn(br, bl), lx));
                    val = __fadd_rn(top, __fmul_rn(__fsub_rn(bot, top), ly));
                }
                val = fminf(fmaxf(val, 0.0f), 1.0f);
                const float q = fminf(fmaxf(__fmul_rn(val, 255.5f), 0.0f), 255.0f);
                px[c] = (unsigned char)(int)q;  // truncation, as Rust's `as u8`
            }
        }
        unsigned char* co = crop + (long long)v * plane * 3 + yx * 3;
        for (int c = 0; c < 3; ++c) {
            co[c] = px[c];
            const float u = (float)px[c] / 255.0f;
            const long long o = ((long long)v * 3 + c) * plane + yx;
            if (out_a != nullptr) out_a[o] = from_f32<T>((u - mean_a[c]) / std_a[c]);
            if (out_b != nullptr) out_b[o] = from_f32<T>((u - mean_b[c]) / std_b[c]);
        }
    }
}

#define CROP_NORMALIZE2(SFX, T)                                                                                  \
    extern "C" __global__ void crop_normalize2_u8_##SFX(const unsigned char* img, unsigned char* crop,           \
                                                        const int* itab, const float* ftab, float inv255,       \
                                                        const float* mean_a, const float* std_a, T* out_a,      \
                                                        const float* mean_b, const float* std_b, T* out_b, int H, \
                                                        int W, int views) {                                      \
        cg_grid_wait();                                                                                         \
        crop_normalize2_k<T>(img, crop, itab, ftab, inv255, mean_a, std_a, out_a, mean_b, std_b, out_b, H, W,   \
                             views);                                                                             \
    }
CROP_NORMALIZE2(f32, float)
CROP_NORMALIZE2(bf16, bf16)

// One pass of Pillow's 8-bit resample (kernels/src/image.rs resize_u8) along the middle axis of a u8 image viewed as
// (outer, n_in, inner): out (outer, n_out, inner)[o, x, i] = clip8(2²¹ + Σ_j in[o, start[x] + j, i] · k[at[x] + j]),
// j < at[x + 1] − at[x]; clip8(a) = clamp(a, 0, 2³⁰ − 1) >> 22. The taps are image::resize_taps' (weights ≥ 0 with 22
// fractional bits, so the i32 sums are exact and equal the CPU's bit for bit). Horizontal: (h, w → ow, 3); vertical:
// (1, h → oh, ow·3). One thread an output byte.
extern "C" __global__ void resize_axis_u8(const unsigned char* in, unsigned char* out, const int* start,
                                          const int* at, const int* k, int outer, int n_in, int n_out, int inner) {
    cg_grid_wait();
    const long long n = (long long)outer * n_out * inner;
    CG_GRID_STRIDE(idx, n) {
        const int i = (int)(idx % inner);
        const long long ox = idx / inner;
        const int x = (int)(ox % n_out);
        const long long o = ox / n_out;
        const unsigned char* src = in + (o * n_in + start[x]) * inner + i;
        const int a = at[x], b = at[x + 1];
        int acc = 1 << 21;
        for (int j = a; j < b; ++j) acc += (int)src[(long long)(j - a) * inner] * k[j];
        out[idx] = (unsigned char)(min(max(acc, 0), (1 << 30) - 1) >> 22);
    }
}
