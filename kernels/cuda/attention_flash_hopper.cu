// attention_flash_hopper.cu: the flash kernel with S = Q·Kᵀ and O += P·V as wgmma (sm_90a: H100 / H200), the
// rest (loads through cp.async, masking, online softmax, statistics, output) the mma.sync kernel's code
// (attention_flash.cu: attention_flash_k with WG ≠ 0). Compiled appended to attention_flash.cu, for
// `--gpu-architecture=sm_90a` only, as its own optional family (kernels/src/cuda/mod.rs: HOPPER_FLASH_FAMILY).
// One warpgroup (4 warps) issues each wgmma for its 64 query rows: per key tile and warpgroup DP/16
// m64n64k16 for S and 4 m64n{DP}k16 for P·V, where the mma.sync kernel's warps issue 8·DP/16 + 4·DP/8 mma and
// their ldmatrix each (≈ 570 instructions a tile and warp at DP 128, 128 of them mma: CUDA_NOTES, session 7).
// The accumulators land in mma.sync's C layout (d[4j + e] = n-tile j), so the softmax code is shared; Q and P
// are register operands in mma.sync's A layout; K and V come from shared memory through descriptors, in the
// canonical no-swizzle layout of fl_load_tile (CM = 1).
//   g4:  4 warps (64 rows), ≤ 2 blocks per SM asked of the register allocator
//   g4b: 4 warps, 3 blocks per SM (≤ 170 registers: 605 rows × 32 heads = 320 blocks in one wave of 396)
//   g8:  8 warps (2 warpgroups, 128 rows share each K/V tile), 1 block per SM
//   g4p: g4 with the pipelined key loop (FL_PIPE: S of tile j + 1 in flight through tile j's softmax, three K/V
//        buffers), 2 blocks per SM; g8p: the same with 2 warpgroups, 1 block per SM (session 29; benchmark only)
//   g4s: g4 with V's two descriptor offsets swapped — the flash emulator's diagnostic of the layout reading
//        (must differ from v1 there); never launched on a GPU, where it reads past the tile (illegal address)
ATTN_FLASH_KERNEL_WG(attention_flash_g4_bf16_d64, 64, 4, 1, 2)
ATTN_FLASH_KERNEL_WG(attention_flash_g4_bf16_d80, 80, 4, 1, 2)
ATTN_FLASH_KERNEL_WG(attention_flash_g4_bf16_d128, 128, 4, 1, 2)
ATTN_FLASH_KERNEL_WG(attention_flash_g4b_bf16_d64, 64, 4, 1, 3)
ATTN_FLASH_KERNEL_WG(attention_flash_g4b_bf16_d80, 80, 4, 1, 3)
ATTN_FLASH_KERNEL_WG(attention_flash_g4b_bf16_d128, 128, 4, 1, 3)
ATTN_FLASH_KERNEL_WG(attention_flash_g8_bf16_d64, 64, 8, 1, 1)
ATTN_FLASH_KERNEL_WG(attention_flash_g8_bf16_d80, 80, 8, 1, 1)
ATTN_FLASH_KERNEL_WG(attention_flash_g8_bf16_d128, 128, 8, 1, 1)
ATTN_FLASH_KERNEL_WG(attention_flash_g4s_bf16_d64, 64, 4, 2, 2)
ATTN_FLASH_KERNEL_WG(attention_flash_g4s_bf16_d80, 80, 4, 2, 2)
ATTN_FLASH_KERNEL_WG(attention_flash_g4s_bf16_d128, 128, 4, 2, 2)
ATTN_FLASH_KERNEL_XW(attention_flash_g4p_bf16_d64, 64, 4, 1, FL_PIPE, 1, 2)
ATTN_FLASH_KERNEL_XW(attention_flash_g4p_bf16_d80, 80, 4, 1, FL_PIPE, 1, 2)
ATTN_FLASH_KERNEL_XW(attention_flash_g4p_bf16_d128, 128, 4, 1, FL_PIPE, 1, 2)
ATTN_FLASH_KERNEL_XW(attention_flash_g8p_bf16_d64, 64, 8, 1, FL_PIPE, 1, 1)
ATTN_FLASH_KERNEL_XW(attention_flash_g8p_bf16_d80, 80, 8, 1, FL_PIPE, 1, 1)
ATTN_FLASH_KERNEL_XW(attention_flash_g8p_bf16_d128, 128, 8, 1, FL_PIPE, 1, 1)
