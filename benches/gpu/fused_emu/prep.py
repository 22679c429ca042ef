# Makes a host C++ copy of kernels/cuda/fused.cu (with common.cuh prepended, as the real build does) for the
# emulator: __shared__ becomes static storage (blocks run one after another), and two probes (emulator only)
# count the threads that took the vector path of qkv_rope_inplace_k and swiglu_rms_cat_k took. Usage: prep.py <root> <out.cpp>
import sys
root, out = sys.argv[1], sys.argv[2]
src = open(f"{root}/kernels/cuda/common.cuh").read() + "\n" + open(f"{root}/kernels/cuda/fused.cu").read()
def probe(src, anchor, cond, flag):
    a = src.index(anchor)
    b = src.index(cond, a)
    return src[:b] + cond + f" {flag}.fetch_add(1, std::memory_order_relaxed);" + src[b + len(cond):]
src = probe(src, "__device__ void qkv_rope_inplace_k(", "if (vec) {", "emu_rope_vec")
src = probe(src, "__device__ void swiglu_rms_cat_k(",
            "if ((inter & 7) == 0 && (hidden & 7) == 0 && cg_al16(gu) && cg_al16(y) && cg_al16(xs)) {", "emu_swiglu_vec")
assert "extern __shared__" not in src
src = src.replace("__shared__", "static")
open(out, "w").write('#include "emu_pre.h"\n' + src)
