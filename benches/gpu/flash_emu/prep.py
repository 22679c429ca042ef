# Makes a host C++ copy of kernels/cuda/attention_flash.cu (with common.cuh) for the emulator: the PTX helpers
# are replaced by emu_helpers.h, shared memory becomes static storage. Usage: prep.py <repo root> <out.cpp>
import sys
root, out = sys.argv[1], sys.argv[2]
src = (open(f"{root}/kernels/cuda/common.cuh").read() + "\n" + open(f"{root}/kernels/cuda/attention_flash.cu").read()
       + "\n" + open(f"{root}/kernels/cuda/attention_flash_variants.cu").read()
       + "\n" + open(f"{root}/kernels/cuda/attention_flash_hopper.cu").read())
a = src.index("__device__ __forceinline__ unsigned fl_smem_addr")
b = src.index("// Queues the cp.async copies")
src = src[:a] + '#include "emu_helpers.h"\n' + src[b:]
# attn_probe_maps (attention.cu): the probe's row and column maps, emulated too.
att = open(f"{root}/kernels/cuda/attention.cu").read()
m0 = att.index('extern "C" __global__ void attn_probe_maps(')
m1 = att.index("\n}\n", m0) + 3
src += "\n" + att[m0:m1]
src = src.replace("extern __shared__", "extern").replace("__shared__", "static")
open(out, "w").write('#include "emu_pre.h"\n' + src)
