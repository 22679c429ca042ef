// attention_flash_variants.cu: other configurations of the flash kernel, for the benchmarks that choose the
// exported one (cuda_check --bench, CLEANGATE_FLASH=<variant>). Compiled appended to attention_flash.cu only
// when asked (kernels/src/cuda/attention_flash.rs: FLASH_VARIANTS; the names and warp counts must match).
//   v0: 4 warps, fragments loaded just before their mma (the session-3 kernel)
//   v1: 4 warps, pipelined fragments (PF)
//   v2: 4 warps, PF, at most 170 registers so that 3 blocks fit on an SM (65536 / (128·3)): the exported
//       configuration since session 4
//   v3: 8 warps (BM = 128: each K/V tile is loaded once for 128 query rows), PF
ATTN_FLASH_KERNEL(attention_flash_v0_bf16_d64, 64, 4, false, 1)
ATTN_FLASH_KERNEL(attention_flash_v0_bf16_d80, 80, 4, false, 1)
ATTN_FLASH_KERNEL(attention_flash_v0_bf16_d128, 128, 4, false, 1)
ATTN_FLASH_KERNEL(attention_flash_v1_bf16_d64, 64, 4, true, 1)
ATTN_FLASH_KERNEL(attention_flash_v1_bf16_d80, 80, 4, true, 1)
ATTN_FLASH_KERNEL(attention_flash_v1_bf16_d128, 128, 4, true, 1)
ATTN_FLASH_KERNEL(attention_flash_v2_bf16_d64, 64, 4, true, 3)
ATTN_FLASH_KERNEL(attention_flash_v2_bf16_d80, 80, 4, true, 3)
ATTN_FLASH_KERNEL(attention_flash_v2_bf16_d128, 128, 4, true, 3)
ATTN_FLASH_KERNEL(attention_flash_v3_bf16_d64, 64, 8, true, 1)
ATTN_FLASH_KERNEL(attention_flash_v3_bf16_d80, 80, 8, true, 1)
ATTN_FLASH_KERNEL(attention_flash_v3_bf16_d128, 128, 8, true, 1)
