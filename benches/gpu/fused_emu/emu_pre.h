// Emulator prelude: CUDA qualifiers and builtins for a host build of common.cuh + fused.cu (see run.sh).
#include <atomic>
#include <barrier>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <thread>
#include <vector>
#define __device__
#define __global__
#define __forceinline__ inline
#define __align__(n) __attribute__((aligned(n)))
#define __launch_bounds__(...)
struct dim3 { unsigned x = 0, y = 1, z = 1; };
extern thread_local dim3 threadIdx;
extern dim3 blockIdx, blockDim, gridDim;
inline float __uint_as_float(unsigned u) { float f; memcpy(&f, &u, 4); return f; }
inline unsigned __float_as_uint(float f) { unsigned u; memcpy(&u, &f, 4); return u; }
void __syncthreads();
float __shfl_xor_sync(unsigned, float, int);
extern std::atomic<int> emu_rope_vec, emu_swiglu_vec;  // prep.py's probes: threads that took the vector path
