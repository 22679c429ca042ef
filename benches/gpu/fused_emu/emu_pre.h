// Emulator prelude for a host build of common.cuh + fused.cu (see run.sh): vec_emu's CUDA qualifiers and builtins,
// plus prep.py's vector-path probes.
#include "prelude.h"
#include <atomic>
extern std::atomic<int> emu_rope_vec, emu_swiglu_vec;  // prep.py's probes: threads that took the vector path
