// copy.cu: strided 2-D block copies, the device side of concat/split/slice of rows and columns and of
// device-to-device clones. Spec: kernels/src/copy.rs (`copy_block_cpu`).
//
//   dst[dst_off + r * dst_stride + c] = src[src_off + r * src_stride + c]   for r < rows, c < cols
//
// Offsets and strides are in elements. The launcher checks that the block lies inside both buffers and
// that src and dst are distinct allocations. Grid-stride loop over rows·cols.

template <typename T>
__device__ void copy2d_k(const T* src, T* dst, long long rows, long long cols, long long src_stride,
                         long long src_off, long long dst_stride, long long dst_off) {
    const long long n = rows * cols;
    const long long step = (long long)gridDim.x * blockDim.x;
    for (long long i = (long long)blockIdx.x * blockDim.x + threadIdx.x; i < n; i += step) {
        const long long r = i / cols;
        const long long c = i - r * cols;
        dst[dst_off + r * dst_stride + c] = src[src_off + r * src_stride + c];
    }
}

#define COPY2D(T, suffix)                                                                                      \
    extern "C" __global__ void copy2d_##suffix(const T* src, T* dst, long long rows, long long cols,           \
                                               long long src_stride, long long src_off, long long dst_stride, \
                                               long long dst_off) {                                           \
        cg_grid_wait();                                                                                        \
        copy2d_k<T>(src, dst, rows, cols, src_stride, src_off, dst_stride, dst_off);                           \
    }

COPY2D(float, f32)
COPY2D(bf16, bf16)
COPY2D(int, i32)
COPY2D(unsigned char, u8)
