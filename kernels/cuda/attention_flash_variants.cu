// attention_flash_variants.cu: other configurations of the flash kernel, for the benchmarks that choose the
// exported one (cuda_check --flash-variants, CLEANGATE_FLASH=<variant>). Compiled appended to attention_flash.cu only
// when asked (kernels/src/cuda/attention_flash.rs: FLASH_VARIANTS; the names, warp and m-tile counts must match).
//   v1: 4 warps, no register limit (209 registers on sm_90, 2 blocks per SM: the session-3 kernel's occupancy)
//   v2: 4 warps, at most 170 registers so that 3 blocks fit on an SM (65536 / (128·3)): what the exported
//       kernels use since session 4
//   v3: 8 warps (BM = 128: each K/V tile is loaded once for 128 query rows), 1 block per SM
//   v4: 5 warps (BM = 80), at most 204 registers so that 2 blocks fit (65536 / (160·2)): the exported w5
//   v5: 5 warps of 2 m-tiles (BM = 160: each K/V fragment feeds two mma, each K/V tile 160 rows), 1 block per
//       SM (its shared memory, 114 KB at DP 128, leaves room for one)
//   v6: 4 warps of 2 m-tiles (BM = 128), 2 blocks per SM
//   v7: 3 warps of 2 m-tiles (BM = 96), 2 blocks per SM
//   (v5–v7 measured 10–30 % slower than v2–v4 on the H100, session 6: 255 registers and a spill at d 128.)
//   v8: v4 with the first lean tile loader (fl_load_tile's LEAN = 1; the exported kernels use LEAN = 2)
//   v9: v4 with LEAN = 3 (the lean loader's passes as pointer steps, only the last one guarded; not yet
//       measured)
//   v8s: v8 with the lean paths' positions loaded and stored by the threads (FL_SYNC_POS), as every kernel
//       did before session 9: the comparison for the cp.async position load
//   p8: v8 with the pipelined key loop (FL_PIPE: S of tile j + 1 issued before tile j's softmax, three K/V
//       buffers, 106 KB of shared memory at DP 128, so 2 blocks per SM); p4: the same with 4 warps (no
//       register bound below 255 for the 32 more accumulators)
// (Session 4 also measured v0, the session-3 kernel with each fragment loaded just before its mma: no
// different from v1, so it was dropped.)
ATTN_FLASH_KERNEL(attention_flash_v1_bf16_d64, 64, 4, 1)
ATTN_FLASH_KERNEL(attention_flash_v1_bf16_d80, 80, 4, 1)
ATTN_FLASH_KERNEL(attention_flash_v1_bf16_d128, 128, 4, 1)
ATTN_FLASH_KERNEL(attention_flash_v2_bf16_d64, 64, 4, 3)
ATTN_FLASH_KERNEL(attention_flash_v2_bf16_d80, 80, 4, 3)
ATTN_FLASH_KERNEL(attention_flash_v2_bf16_d128, 128, 4, 3)
ATTN_FLASH_KERNEL(attention_flash_v3_bf16_d64, 64, 8, 1)
ATTN_FLASH_KERNEL(attention_flash_v3_bf16_d80, 80, 8, 1)
ATTN_FLASH_KERNEL(attention_flash_v3_bf16_d128, 128, 8, 1)
ATTN_FLASH_KERNEL(attention_flash_v4_bf16_d64, 64, 5, 2)
ATTN_FLASH_KERNEL(attention_flash_v4_bf16_d80, 80, 5, 2)
ATTN_FLASH_KERNEL(attention_flash_v4_bf16_d128, 128, 5, 2)
ATTN_FLASH_KERNEL_MT(attention_flash_v5_bf16_d64, 64, 5, 2, 1)
ATTN_FLASH_KERNEL_MT(attention_flash_v5_bf16_d80, 80, 5, 2, 1)
ATTN_FLASH_KERNEL_MT(attention_flash_v5_bf16_d128, 128, 5, 2, 1)
ATTN_FLASH_KERNEL_MT(attention_flash_v6_bf16_d64, 64, 4, 2, 2)
ATTN_FLASH_KERNEL_MT(attention_flash_v6_bf16_d80, 80, 4, 2, 2)
ATTN_FLASH_KERNEL_MT(attention_flash_v6_bf16_d128, 128, 4, 2, 2)
ATTN_FLASH_KERNEL_MT(attention_flash_v7_bf16_d64, 64, 3, 2, 2)
ATTN_FLASH_KERNEL_MT(attention_flash_v7_bf16_d80, 80, 3, 2, 2)
ATTN_FLASH_KERNEL_MT(attention_flash_v7_bf16_d128, 128, 3, 2, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v8_bf16_d64, 64, 5, 1, 1, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v8_bf16_d80, 80, 5, 1, 1, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v8_bf16_d128, 128, 5, 1, 1, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v8s_bf16_d64, 64, 5, 1, 1 | FL_SYNC_POS, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v8s_bf16_d80, 80, 5, 1, 1 | FL_SYNC_POS, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v8s_bf16_d128, 128, 5, 1, 1 | FL_SYNC_POS, 2)
ATTN_FLASH_KERNEL_X(attention_flash_p8_bf16_d64, 64, 5, 1, 1 | FL_PIPE, 2)
ATTN_FLASH_KERNEL_X(attention_flash_p8_bf16_d80, 80, 5, 1, 1 | FL_PIPE, 2)
ATTN_FLASH_KERNEL_X(attention_flash_p8_bf16_d128, 128, 5, 1, 1 | FL_PIPE, 2)
ATTN_FLASH_KERNEL_X(attention_flash_p4_bf16_d64, 64, 4, 1, 1 | FL_PIPE, 2)
ATTN_FLASH_KERNEL_X(attention_flash_p4_bf16_d80, 80, 4, 1, 1 | FL_PIPE, 2)
ATTN_FLASH_KERNEL_X(attention_flash_p4_bf16_d128, 128, 4, 1, 1 | FL_PIPE, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v9_bf16_d64, 64, 5, 1, 3, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v9_bf16_d80, 80, 5, 1, 3, 2)
ATTN_FLASH_KERNEL_X(attention_flash_v9_bf16_d128, 128, 5, 1, 3, 2)
