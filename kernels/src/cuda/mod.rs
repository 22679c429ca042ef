//! The CUDA side of the op set: the embedded kernel sources, their NVRTC build and module load
//! (`nvrtc_cache`), cuBLASLt GEMMs (`blas`), the per-op launchers (`launch`, `attention`) and the tensor-level
//! entry points that the op functions dispatch to (`ops`).
//!
//! Nothing here is reached without a `Device::Cuda`, which only exists after the probe in `cuda_backend`
//! succeeded; CPU-only builds and tests never call into cudarc from this module.
//!
//! Dtypes: activations are f32 or bf16 (`<op>_f32`, `<op>_bf16` kernels); small per-channel parameters
//! (norm weights, biases, LayerScale gammas) are f32 or the activation dtype (`<op>_bf16_wf32` for bf16
//! activations with f32 weights). Math is f32; a bf16 result is rounded once, when stored.
//!
//! Top-k stays on the CPU: `ops::topk` copies the scores back, runs `topk::topk_cpu` and uploads the kept
//! positions (k ≤ 512 of 512 scores; the copy is a few µs and happens once per chunk).

pub mod acc_gemm;
pub mod attention;
pub mod attention_flash;
pub mod attention_flash_tma;
pub mod attention_flash_tmav;
pub mod blas;
pub mod fused;
pub mod gemm_candidates;
pub mod graph_time;
pub mod launch;
pub mod nvrtc_cache;
pub mod ops;
pub mod pdl;
pub mod raw;
pub mod tensor_map;

use std::collections::HashMap;
use std::sync::Arc;

use cudarc::driver::{CudaContext, CudaFunction};
use cudarc::nvrtc::Ptx;

use crate::error::{KernelError, Result};
use nvrtc_cache::{CompileStats, Compiler, ImageKind};

pub use blas::{Blas, Epilogue};
pub use fused::add_rmsnorm;

const COMMON: &str = include_str!("../../cuda/common.cuh");

/// One kernel family: a `.cu` file and the `extern "C"` functions it must export.
pub struct Family {
    pub name: &'static str,
    pub src: &'static str,
    pub functions: &'static [&'static str],
}

/// Every family, embedded in the binary.
pub const FAMILIES: &[Family] = &[
    Family {
        name: "elementwise",
        src: include_str!("../../cuda/elementwise.cu"),
        functions: &[
            "gelu_f32",
            "gelu_bf16",
            "relu_f32",
            "relu_bf16",
            "swiglu_f32",
            "swiglu_bf16",
            "add_f32",
            "add_bf16",
            "layerscale_f32",
            "layerscale_bf16",
            "layerscale_bf16_wf32",
            "cast_f32_bf16",
            "cast_bf16_f32",
        ],
    },
    Family {
        name: "norm",
        src: include_str!("../../cuda/norm.cu"),
        functions: &[
            "rmsnorm_f32",
            "rmsnorm_bf16",
            "rmsnorm_bf16_wf32",
            "add_rmsnorm_f32",
            "add_rmsnorm_bf16",
            "add_rmsnorm_bf16_wf32",
            "layernorm_f32",
            "layernorm_bf16",
            "layernorm_bf16_wf32",
        ],
    },
    Family {
        name: "rope",
        src: include_str!("../../cuda/rope.cu"),
        functions: &["rope_f32", "rope_bf16", "rope_table_f32"],
    },
    Family {
        name: "gather",
        src: include_str!("../../cuda/gather.cu"),
        functions: &[
            "gather_rows_f32_f32",
            "gather_rows_bf16_bf16",
            "gather_rows_bf16_f32",
            "gather_rows_f32_bf16",
            "scatter_rows_f32",
            "scatter_rows_bf16",
        ],
    },
    Family {
        name: "image",
        src: include_str!("../../cuda/image.cu"),
        functions: &[
            "im2col_f32",
            "im2col_bf16",
            "normalize_hwc_u8_f32",
            "normalize_hwc_u8_bf16",
            "crop_normalize2_u8_f32",
            "crop_normalize2_u8_bf16",
            "resize_axis_u8",
        ],
    },
    Family {
        name: "copy",
        src: include_str!("../../cuda/copy.cu"),
        functions: &["copy2d_f32", "copy2d_bf16", "copy2d_i32", "copy2d_u8"],
    },
    Family {
        name: "attention",
        src: include_str!("../../cuda/attention.cu"),
        functions: &[
            "attention_simple_f32",
            "attention_simple_bf16",
            "attention_tiled_f32",
            "attention_tiled_bf16",
            "attn_probe_maps",
            "attn_probe_reduce",
        ],
    },
    Family {
        name: "fused",
        src: include_str!("../../cuda/fused.cu"),
        functions: &[
            "qkv_rope_inplace_f32",
            "qkv_rope_inplace_bf16",
            "swiglu_cat_f32",
            "swiglu_cat_bf16",
            "residual_layernorm_f32",
            "residual_layernorm_bf16",
            "vit_assemble_f32",
            "vit_assemble_bf16",
        ],
    },
    Family { name: "attention_flash", src: include_str!("../../cuda/attention_flash.cu"), functions: FLASH_FUNCTIONS },
];

/// The flash kernel's benchmark configurations (`attention_flash::FLASH_VARIANTS`): compiled, as an optional
/// family, only when `attention_flash::flash_variants_wanted()` (an environment variable asks for them).
pub const FLASH_VARIANTS_FAMILY: Family = Family {
    name: "attention_flash_variants",
    src: concat!(include_str!("../../cuda/attention_flash.cu"), include_str!("../../cuda/attention_flash_variants.cu")),
    functions: &[
        "attention_flash_v1_bf16_d64",
        "attention_flash_v1_bf16_d80",
        "attention_flash_v1_bf16_d128",
        "attention_flash_v2_bf16_d64",
        "attention_flash_v2_bf16_d80",
        "attention_flash_v2_bf16_d128",
        "attention_flash_v3_bf16_d64",
        "attention_flash_v3_bf16_d80",
        "attention_flash_v3_bf16_d128",
        "attention_flash_v4_bf16_d64",
        "attention_flash_v4_bf16_d80",
        "attention_flash_v4_bf16_d128",
        "attention_flash_v5_bf16_d64",
        "attention_flash_v5_bf16_d80",
        "attention_flash_v5_bf16_d128",
        "attention_flash_v6_bf16_d64",
        "attention_flash_v6_bf16_d80",
        "attention_flash_v6_bf16_d128",
        "attention_flash_v7_bf16_d64",
        "attention_flash_v7_bf16_d80",
        "attention_flash_v7_bf16_d128",
        "attention_flash_v8_bf16_d64",
        "attention_flash_v8_bf16_d80",
        "attention_flash_v8_bf16_d128",
        "attention_flash_v9_bf16_d64",
        "attention_flash_v9_bf16_d80",
        "attention_flash_v9_bf16_d128",
        "attention_flash_v8s_bf16_d64",
        "attention_flash_v8s_bf16_d80",
        "attention_flash_v8s_bf16_d128",
        "attention_flash_p8_bf16_d64",
        "attention_flash_p8_bf16_d80",
        "attention_flash_p8_bf16_d128",
        "attention_flash_p4_bf16_d64",
        "attention_flash_p4_bf16_d80",
        "attention_flash_p4_bf16_d128",
    ],
};

/// The wgmma flash kernels (`attention_flash::WGMMA_CONFIGS` g4b and g8, the benchmark configurations g4, g4s and
/// the pipelined g4p / g8p): compiled for sm_90a (`Compiler::hopper`), as an optional family, on an sm_90 card when they are
/// wanted (`attention_flash::wgmma_wanted`) or the flash configurations are asked for.
pub const HOPPER_FLASH_FAMILY: Family = Family {
    name: "attention_flash_hopper",
    src: concat!(include_str!("../../cuda/attention_flash.cu"), include_str!("../../cuda/attention_flash_hopper.cu")),
    functions: &[
        "attention_flash_g4_bf16_d64",
        "attention_flash_g4_bf16_d80",
        "attention_flash_g4_bf16_d128",
        "attention_flash_g4b_bf16_d64",
        "attention_flash_g4b_bf16_d80",
        "attention_flash_g4b_bf16_d128",
        "attention_flash_g8_bf16_d64",
        "attention_flash_g8_bf16_d80",
        "attention_flash_g8_bf16_d128",
        "attention_flash_g4s_bf16_d64",
        "attention_flash_g4s_bf16_d80",
        "attention_flash_g4s_bf16_d128",
        "attention_flash_g4p_bf16_d64",
        "attention_flash_g4p_bf16_d80",
        "attention_flash_g4p_bf16_d128",
        "attention_flash_g8p_bf16_d64",
        "attention_flash_g8p_bf16_d80",
        "attention_flash_g8p_bf16_d128",
    ],
};

/// Our accumulating GEMM (`acc_gemm`: TMA, wgmma, cluster split-K): compiled for sm_90a (`Compiler::hopper`), as an
/// optional family, on an sm_90 card with `CLEANGATE_OWN_GEMM=1`.
pub const HOPPER_GEMM_FAMILY: Family = Family {
    name: "gemm_hopper",
    src: concat!(include_str!("../../cuda/hopper.cuh"), include_str!("../../cuda/gemm_hopper.cu")),
    functions: &["gemm_acc_hopper_n96", "gemm_acc_hopper_n128", "gemm_acc_hopper_n192", "gemm_acc_hopper_n256"],
};

/// The TMA flash kernels (`attention_flash_tma`: the decoder's fresh-row attention at d 128, TMA loads and wgmma):
/// compiled for sm_90a (`Compiler::hopper`), as an optional family, on every sm_90 card (the launches use them unless
/// `CLEANGATE_FLASH_TMA=0`, `Kernels::tma_flash`; the tests and the flash table run them whenever they are there).
pub const TMA_FLASH_FAMILY: Family = Family {
    name: "attention_flash_tma",
    src: concat!(include_str!("../../cuda/hopper.cuh"), include_str!("../../cuda/attention_flash_tma.cu")),
    functions: &TMA_FAMILY_FUNCTIONS,
};

const TMA_FAMILY_LEN: usize = attention_flash_tma::TMA_FLASH_FUNCTIONS.len() + attention_flash_tmav::FUNCTIONS.len();
/// The TMA flash family's entry points: the decoder's (`attention_flash_tma`), then the ViTs' (`attention_flash_tmav`).
const TMA_FAMILY_FUNCTIONS: [&str; TMA_FAMILY_LEN] = {
    let (d, v) = (attention_flash_tma::TMA_FLASH_FUNCTIONS, attention_flash_tmav::FUNCTIONS);
    let mut all = [""; TMA_FAMILY_LEN];
    let mut i = 0;
    while i < d.len() {
        all[i] = d[i];
        i += 1;
    }
    while i < d.len() + v.len() {
        all[i] = v[i - d.len()];
        i += 1;
    }
    all
};

/// The entry points of attention_flash.cu (one per padded head dim, see `attention_flash::FLASH_HEAD_DIMS`).
pub(crate) const FLASH_FUNCTIONS: &[&str] = &[
    "attention_flash_bf16_d16",
    "attention_flash_bf16_d32",
    "attention_flash_bf16_d64",
    "attention_flash_bf16_d80",
    "attention_flash_bf16_d128",
    "attention_flash_w5_bf16_d64",
    "attention_flash_w5_bf16_d80",
    "attention_flash_w5_bf16_d128",
    "attention_flash_w8_bf16_d64",
    "attention_flash_w8_bf16_d128",
    "attention_flash_k2_bf16_d64",
    "attention_flash_k2_bf16_d80",
    "attention_flash_k2_bf16_d128",
    "attention_flash_k2w5_bf16_d64",
    "attention_flash_k2w5_bf16_d80",
    "attention_flash_k2w5_bf16_d128",
    "attention_flash_k2w6_bf16_d64",
    "attention_flash_k2w6_bf16_d80",
    "attention_flash_k2w6_bf16_d128",
    "attn_flash_probe_bf16",
    "attn_flash_combine",
];

/// The full source NVRTC compiles for a family: the common helpers, then the family file.
pub fn family_source(f: &Family) -> String {
    format!("// ---- common.cuh ----\n{COMMON}\n// ---- {}.cu ----\n{}", f.name, f.src)
}

/// All kernels, loaded into one context.
pub struct Kernels {
    funcs: HashMap<&'static str, CudaFunction>,
    /// One entry per loaded family, in `FAMILIES` order (a failed optional family has none).
    pub stats: Vec<CompileStats>,
    pub compiler: Compiler,
    /// Families of `OPTIONAL_FAMILIES` that failed to build or load (name, error); their ops fall back.
    pub optional_errors: Vec<(&'static str, String)>,
    /// The wgmma flash kernels are loaded and wanted (`attention_flash::wgmma_wanted`): the flash launches
    /// at head dims 64 / 80 / 128 use them.
    pub wgmma_flash: bool,
    /// Our accumulating GEMM's kernels are loaded (`acc_gemm`; sm_90a, `acc_gemm::wanted`).
    pub acc_gemm: bool,
    /// The TMA flash kernels are loaded and wanted (`attention_flash_tma::wanted`): the launches they accept
    /// (`attention_flash_tma::choice`) use them.
    pub tma_flash: bool,
    /// The ViTs' TMA flash kernels are loaded and wanted (both switches: `attention_flash_tma::wanted`,
    /// `attention_flash_tmav::wanted`): the launches `attention_flash_tmav::kernel_for` accepts use them.
    pub tma_vision: bool,
}

/// Families whose build or load failure is not fatal: their functions are missing and their users fall back
/// to other kernels (the flash attention falls back to the SIMT attention kernels).
pub const OPTIONAL_FAMILIES: &[&str] =
    &["attention_flash", "attention_flash_variants", "attention_flash_hopper", "gemm_hopper", "attention_flash_tma"];

type FamilyImage = Result<(nvrtc_cache::Image, CompileStats)>;

/// Loads one compiled family into `ctx`: its functions and how it was obtained.
fn load_family(
    ctx: &Arc<CudaContext>,
    compiler: &Compiler,
    family: &Family,
    src: &str,
    image: FamilyImage,
) -> Result<(Vec<(&'static str, CudaFunction)>, CompileStats)> {
    let (img, st) = image?;
    let module = match ctx.load_module(to_ptx(img)) {
        Ok(m) => m,
        Err(_) if st.from_cache => {
            // A stale or damaged entry that passed the header check: rebuild it, never fatal.
            nvrtc_cache::evict(compiler, family.name, src);
            let (img, _) = compiler.image(family.name, src, true)?;
            ctx.load_module(to_ptx(img)).map_err(drv("cuModuleLoadData"))?
        }
        Err(e) => return Err(drv("cuModuleLoadData")(e)),
    };
    let mut funcs = Vec::new();
    for &name in family.functions {
        let f = module.load_function(name).map_err(|e| KernelError::Cuda {
            during: "cuModuleGetFunction",
            message: format!("{name} in {}.cu: {e}", family.name),
        })?;
        funcs.push((name, f));
    }
    Ok((funcs, st))
}

fn drv(during: &'static str) -> impl Fn(cudarc::driver::DriverError) -> KernelError {
    move |e| KernelError::Cuda { during, message: e.to_string() }
}

impl Kernels {
    /// Compiles (or reads from the disk cache) and loads every family for compute capability `cc`.
    /// Families compile in parallel; a cache entry whose module fails to load is recompiled.
    pub fn load(ctx: &Arc<CudaContext>, cc: (i32, i32)) -> Result<Kernels> {
        let compiler = Compiler::new(cc)?;
        let variants = attention_flash::flash_variants_wanted();
        let hopper = compiler.hopper().filter(|_| variants || attention_flash::wgmma_wanted());
        // Each family with the compiler it needs (the wgmma kernels: sm_90a).
        let mut families: Vec<(&Family, &Compiler)> = FAMILIES.iter().map(|f| (f, &compiler)).collect();
        if variants {
            families.push((&FLASH_VARIANTS_FAMILY, &compiler));
        }
        if let Some(h) = &hopper {
            families.push((&HOPPER_FLASH_FAMILY, h));
        }
        let hopper_tma = compiler.hopper();
        if let Some(h) = &hopper_tma {
            families.push((&TMA_FLASH_FAMILY, h));
        }
        let hopper_gemm = compiler.hopper().filter(|_| acc_gemm::wanted());
        if let Some(h) = &hopper_gemm {
            families.push((&HOPPER_GEMM_FAMILY, h));
        }
        // Our GEMM's compile-time knobs (benchmark variants, `acc_gemm::knobs`) go before its source.
        let sources: Vec<String> = families
            .iter()
            .map(|(f, _)| match f.name {
                n if n == HOPPER_GEMM_FAMILY.name => format!("{}{}", acc_gemm::knobs().defines(), family_source(f)),
                _ => family_source(f),
            })
            .collect();
        let images = std::thread::scope(|s| {
            let handles: Vec<_> = families
                .iter()
                .zip(&sources)
                .map(|(&(f, c), src)| s.spawn(move || c.image(f.name, src, false)))
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(KernelError::Cuda { during: "nvrtc compile", message: "compile thread panicked".into() })
                    })
                })
                .collect::<Vec<_>>()
        });
        let mut funcs = HashMap::new();
        let mut stats = Vec::new();
        let mut optional_errors = Vec::new();
        for ((&(family, fc), src), image) in families.iter().zip(&sources).zip(images) {
            match load_family(ctx, fc, family, src, image) {
                Ok((fs, st)) => {
                    funcs.extend(fs);
                    stats.push(st);
                }
                Err(e) if OPTIONAL_FAMILIES.contains(&family.name) => {
                    // Said once, at load: the launches that would use the family fall back to other kernels (slower,
                    // the same results), which nothing else would show. `optional_errors` keeps the whole message.
                    let msg = e.to_string();
                    eprintln!(
                        "cleangate: warning: the {} kernels did not build or load; their launches fall back to the other \
                         kernels: {}",
                        family.name,
                        msg.lines().next().unwrap_or("")
                    );
                    optional_errors.push((family.name, msg))
                }
                Err(e) => return Err(e),
            }
        }
        let wgmma_flash =
            attention_flash::wgmma_wanted() && HOPPER_FLASH_FAMILY.functions.iter().all(|f| funcs.contains_key(f));
        let acc_gemm = HOPPER_GEMM_FAMILY.functions.iter().all(|f| funcs.contains_key(f));
        let tma_flash = attention_flash_tma::wanted()
            && attention_flash_tma::TMA_FLASH_FUNCTIONS.iter().all(|f| funcs.contains_key(f));
        let tma_vision = attention_flash_tma::wanted()
            && attention_flash_tmav::wanted()
            && attention_flash_tmav::FUNCTIONS.iter().all(|f| funcs.contains_key(f));
        Ok(Kernels { funcs, stats, compiler, optional_errors, wgmma_flash, acc_gemm, tma_flash, tma_vision })
    }

    /// The loaded function `name` (`<op>_<dtype>`).
    pub fn func(&self, name: &str) -> Result<&CudaFunction> {
        self.funcs
            .get(name)
            .ok_or_else(|| KernelError::Cuda { during: "kernel lookup", message: format!("no kernel named {name}") })
    }
}

fn to_ptx(img: nvrtc_cache::Image) -> Ptx {
    match img.kind {
        ImageKind::Cubin => Ptx::from_binary(img.bytes),
        ImageKind::Ptx => Ptx::from_src(String::from_utf8_lossy(&img.bytes).into_owned()),
    }
}
