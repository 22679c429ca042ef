// Host prelude for the vector-path emulator (run.sh): CUDA qualifiers and builtins for a host build of
// common.cuh + elementwise.cu + norm.cu + fused.cu. One block at a time, its threads as host threads.
#include <barrier>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <thread>
#include <vector>
#define __device__
#define __global__
#define __forceinline__ inline
#define __align__(n) alignas(n)
struct dim3 { int x = 0, y = 0, z = 0; };
extern thread_local dim3 threadIdx;
extern dim3 blockIdx, blockDim, gridDim;
inline float __uint_as_float(unsigned u) { float f; memcpy(&f, &u, 4); return f; }
inline unsigned __float_as_uint(float f) { unsigned u; memcpy(&u, &f, 4); return u; }
void __syncthreads();
float __shfl_xor_sync(unsigned, float, int);
