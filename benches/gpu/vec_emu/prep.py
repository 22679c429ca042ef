# Host copy of the memory-bound kernel families for the emulator: shared memory becomes static storage (one
# block runs at a time). Usage: prep.py <repo root> <out.cpp>
import sys
root, out = sys.argv[1], sys.argv[2]
src = "".join(open(f"{root}/kernels/cuda/{f}").read() + "\n" for f in ["common.cuh", "elementwise.cu", "norm.cu", "fused.cu"])
src = src.replace("__shared__", "static")
open(out, "w").write('#include "prelude.h"\n' + src)
