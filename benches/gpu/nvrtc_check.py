"""Compiles every kernel family of kernels/src/cuda/mod.rs with NVRTC on a machine without a GPU: the check a card's
first load would make (a family that fails to compile fails every op it holds). NVRTC comes from the PyPI wheel
nvidia-cuda-nvrtc (nvrtc_check.sh fetches it); no driver or card is needed. Exit 1 if any family fails.

    python3 benches/gpu/nvrtc_check.py LIBNVRTC [REPO]
"""
import ctypes
import sys
from pathlib import Path

# NVRTC opens libnvrtc-builtins by its soname at the first compile: load the wheel's copy beside it first.
for b in sorted(Path(sys.argv[1]).parent.glob("libnvrtc-builtins.so*")):
    ctypes.CDLL(str(b), mode=ctypes.RTLD_GLOBAL)
lib = ctypes.CDLL(sys.argv[1])
root = Path(sys.argv[2] if len(sys.argv) > 2 else ".") / "kernels" / "cuda"
# (family, arch, files in order): mod.rs prepends common.cuh to every family's source.
FAMILIES = [(n, "sm_90", [n + ".cu"]) for n in
            ["elementwise", "norm", "rope", "gather", "image", "copy", "attention", "fused", "attention_flash"]]
FAMILIES += [
    ("attention_flash_variants", "sm_90", ["attention_flash.cu", "attention_flash_variants.cu"]),
    ("attention_flash_hopper", "sm_90a", ["attention_flash.cu", "attention_flash_hopper.cu"]),
    ("gemm_hopper", "sm_90a", ["hopper.cuh", "gemm_hopper.cu"]),
    ("attention_flash_tma", "sm_90a", ["hopper.cuh", "attention_flash_tma.cu"]),
]
failed = 0
for name, arch, files in FAMILIES:
    src = b"".join((root / f).read_bytes() + b"\n" for f in ["common.cuh"] + files)
    prog = ctypes.c_void_p()
    assert lib.nvrtcCreateProgram(ctypes.byref(prog), src, (name + ".cu").encode(), 0, None, None) == 0
    opts = [f"--gpu-architecture={arch}".encode(), b"--std=c++17"]
    rc = lib.nvrtcCompileProgram(prog, len(opts), (ctypes.c_char_p * len(opts))(*opts))
    n = ctypes.c_size_t()
    lib.nvrtcGetProgramLogSize(prog, ctypes.byref(n))
    log = ctypes.create_string_buffer(n.value)
    lib.nvrtcGetProgramLog(prog, log)
    lib.nvrtcDestroyProgram(ctypes.byref(prog))
    text = log.value.decode(errors="replace").strip()
    print(f"{name:26} {arch:7} {'ok' if rc == 0 else f'FAILED ({rc})'}")
    if rc != 0 or "warning" in text:
        print("  " + text[:3000].replace("\n", "\n  "))
    failed += rc != 0
sys.exit(1 if failed else 0)
