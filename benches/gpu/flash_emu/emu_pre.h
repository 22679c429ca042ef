// Emulator prelude: CUDA qualifiers and builtins for a host build of attention_flash.cu (see run.sh).
#include <cstdio>
#include <cstring>
#include <cmath>
#include <barrier>
#include <thread>
#include <vector>
#include <functional>
#include <string>
#define __device__
#define __global__
#define __forceinline__ inline
#define __align__(n) __attribute__((aligned(n)))
#define __launch_bounds__(...)
struct dim3 { int x = 0, y = 0, z = 0; };
extern thread_local dim3 threadIdx;
extern dim3 blockIdx, blockDim, gridDim;
unsigned __ballot_sync(unsigned, bool);
inline int __ffs(unsigned x) { return __builtin_ffs(x); }
inline float __uint_as_float(unsigned u) { float f; memcpy(&f, &u, 4); return f; }
inline unsigned __float_as_uint(float f) { unsigned u; memcpy(&u, &f, 4); return u; }
void __syncthreads();
float __shfl_xor_sync(unsigned, float, int);
int __shfl_xor_sync(unsigned, int, int);
extern unsigned char fl_smem[];
