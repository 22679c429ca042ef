//! Programmatic dependent launch (PDL, sm_90+) for the graph-captured forwards: a kernel launched with the
//! programmatic stream-serialization attribute may be scheduled as soon as every block of the kernel ahead of it
//! on the stream has exited, before that kernel's completion has gone through the front end; captured in a graph
//! the edge between the two becomes a programmatic one. Every kernel of ours starts with `cg_grid_wait()`
//! (common.cuh: `griddepcontrol.wait`, which returns once the previous grid has completed and its writes are
//! visible), so the overlap is only launch latency and the results are the same bits.
//!
//! Why it was tried: a dense serve is ≈ 660 kernels in three graphs, and ≈ 250 of the boundaries have one of our
//! kernels after a kernel (the decoder's RMSNorms, RoPE, attention and SwiGLU; the ViT blocks' attention and
//! residual LayerNorms; the head's norms and activations). cuBLASLt's GEMMs launch themselves the ordinary way.
//! Measured (H200, session 14, benches/RESULTS.md): dense serve −0.06 ms, the sparse rows within ±0.07 ms. With
//! no early trigger (`griddepcontrol.launch_dependents`: cuBLASLt's kernels never call it, ours do not) the next
//! kernel is let go only once every block of the one before has exited, so only a completion-to-launch step is
//! hidden, and graph replay already keeps that short. So it is chosen per stage (`PdlStage`, `CLEANGATE_PDL`):
//! on by default in the vision and head graphs, off in the decoder's. H100, session 21 (s20b.sh, two alternated
//! rounds of issue 6's sweep in one call): vision + head against none, serve p50 −0.03 to −0.08 ms on each of the
//! seven target rows in both rounds; everywhere (the decoder too) no better than none, the sparse decoder's
//! stage +0.05 ms. On another H100 (s21a, the default against `CLEANGATE_PDL=0` in one call) −0.13 to −0.17 ms,
//! and in rollout (s21b) −0.05 to −0.07.
//!
//! Where: a launcher passes `pdl` only when the operation queued just before it on that stream is a kernel (a
//! programmatic edge joins two kernel nodes; after a copy, an event wait or at the start of a capture the
//! attribute is left off).

use std::ffi::c_void;
use std::sync::OnceLock;

use cudarc::driver::{sys, CudaFunction, CudaStream, DriverError, LaunchConfig};

/// A graph-captured stage whose launches may be programmatic dependent ones, chosen apart because PDL moves them
/// differently (H100, session 20, s20a.sh: with it on everywhere the vision stage was −0.12 to −0.17 ms and the
/// sparse decoder up to +0.1 ms).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PdlStage {
    /// The embedding graph (both ViTs, the projector).
    Vision,
    /// The decoder graphs (serve and refresh).
    Decoder,
    /// The action head's graph.
    Head,
}

impl PdlStage {
    /// In declaration order, so that a stage's discriminant is its index in the switch's array.
    pub const ALL: [PdlStage; 3] = [PdlStage::Vision, PdlStage::Decoder, PdlStage::Head];

    pub fn name(self) -> &'static str {
        match self {
            PdlStage::Vision => "vision",
            PdlStage::Decoder => "decoder",
            PdlStage::Head => "head",
        }
    }
}

/// The stages with PDL when `CLEANGATE_PDL` is unset (in `PdlStage::ALL`'s order): vision and head.
pub const DEFAULT_PDL: [bool; 3] = [true, false, true];

/// `CLEANGATE_PDL`'s value → per stage of `PdlStage::ALL`, whether PDL is asked for: unset the default, `0` none,
/// `1` all, else a comma-separated list of stage names (`vision,head`). An unknown name is an error naming it.
pub fn parse_pdl(value: Option<&str>) -> Result<[bool; 3], String> {
    let Some(v) = value.map(str::trim) else { return Ok(DEFAULT_PDL) };
    match v {
        "0" | "" => return Ok([false; 3]),
        "1" => return Ok([true; 3]),
        _ => {}
    }
    let mut on = [false; 3];
    for name in v.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        let i = PdlStage::ALL.iter().position(|s| s.name() == name).ok_or_else(|| {
            format!("CLEANGATE_PDL={v:?}: {name:?} is not a stage (0, 1, or a list of vision, decoder, head)")
        })?;
        on[i] = true;
    }
    Ok(on)
}

/// Whether `CLEANGATE_PDL` asks for programmatic dependent launch in `stage` (read once; a bad value warns and
/// leaves the default).
pub fn pdl_requested(stage: PdlStage) -> bool {
    static ON: OnceLock<[bool; 3]> = OnceLock::new();
    let on = ON.get_or_init(|| {
        parse_pdl(std::env::var("CLEANGATE_PDL").ok().as_deref()).unwrap_or_else(|e| {
            eprintln!("cleangate: {e}; using the default");
            DEFAULT_PDL
        })
    });
    on[stage as usize]
}

/// Whether a card of compute capability `cc` launches `stage` with PDL: asked for, and sm_90 or newer (below that
/// the attribute does nothing and `griddepcontrol` does not exist).
pub fn pdl_enabled(cc: (i32, i32), stage: PdlStage) -> bool {
    cc.0 >= 9 && pdl_requested(stage)
}

/// A kernel argument for `launch`: the address of the value, which must live until `launch` returns.
pub fn arg<T>(v: &T) -> *mut c_void {
    v as *const T as *mut c_void
}

/// Launches `f` on `s` with `args` (the argument values' addresses, in the kernel's parameter order): with the
/// programmatic stream-serialization attribute when `pdl`, else the ordinary way (`cuLaunchKernel`, what
/// cudarc's launch builder calls; its event bookkeeping is off in this backend).
///
/// # Safety
/// `args` must match the kernel's parameters in number, order and types, and every device address among them
/// must stay valid until the kernel has run; with `pdl` the kernel must wait (`cg_grid_wait`) before it reads or
/// writes memory the previous kernel on `s` uses.
pub unsafe fn launch(
    s: &CudaStream,
    f: &CudaFunction,
    cfg: LaunchConfig,
    args: &mut [*mut c_void],
    pdl: bool,
) -> Result<(), DriverError> {
    s.context().bind_to_thread()?;
    if !pdl {
        return cudarc::driver::result::launch_kernel(
            f.cu_function(),
            cfg.grid_dim,
            cfg.block_dim,
            cfg.shared_mem_bytes,
            s.cu_stream(),
            args,
        );
    }
    // SAFETY: a zeroed attribute is a valid value of the C struct (id 0, an all-zero union); both fields are
    // set before use.
    let mut attr: sys::CUlaunchAttribute = std::mem::zeroed();
    attr.id = sys::CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_PROGRAMMATIC_STREAM_SERIALIZATION;
    attr.value.programmaticStreamSerializationAllowed = 1;
    let c = sys::CUlaunchConfig {
        gridDimX: cfg.grid_dim.0,
        gridDimY: cfg.grid_dim.1,
        gridDimZ: cfg.grid_dim.2,
        blockDimX: cfg.block_dim.0,
        blockDimY: cfg.block_dim.1,
        blockDimZ: cfg.block_dim.2,
        sharedMemBytes: cfg.shared_mem_bytes,
        hStream: s.cu_stream(),
        attrs: &mut attr,
        numAttrs: 1,
    };
    sys::cuLaunchKernelEx(&c, f.cu_function(), args.as_mut_ptr(), std::ptr::null_mut()).result()
}

#[cfg(test)]
mod tests {
    use super::{parse_pdl, PdlStage, DEFAULT_PDL};

    #[test]
    fn the_switch_names_stages() {
        for (i, s) in PdlStage::ALL.iter().enumerate() {
            assert_eq!(*s as usize, i, "{}: pdl_requested indexes by discriminant", s.name());
        }
        assert_eq!(parse_pdl(None), Ok(DEFAULT_PDL));
        assert_eq!(parse_pdl(Some("0")), Ok([false; 3]));
        assert_eq!(parse_pdl(Some("1")), Ok([true; 3]));
        assert_eq!(parse_pdl(Some("vision")), Ok([true, false, false]));
        assert_eq!(parse_pdl(Some("head, decoder")), Ok([false, true, true]));
        let e = parse_pdl(Some("vision,llm")).unwrap_err();
        assert!(e.contains("\"llm\"") && e.contains("vision, decoder, head"), "{e}");
    }

    /// Every kernel in kernels/cuda waits for the grid ahead of it before anything else (a PDL launch of a kernel
    /// that did not would race the kernel it follows): the first statement of each `__global__` body is
    /// `cg_grid_wait();`.
    #[test]
    fn every_kernel_waits_first() {
        let mut count = 0;
        for fam in super::super::FAMILIES {
            let src = fam.src;
            let mut at = 0;
            while let Some(i) = src[at..].find("__global__") {
                let start = at + i;
                // The body opens at the first '{' after the parameter list's closing ')' at depth 0.
                let bytes = src.as_bytes();
                let mut j = start;
                let mut depth = 0i32;
                let mut seen_params = false;
                while j < bytes.len() {
                    match bytes[j] {
                        b'(' => depth += 1,
                        b')' => {
                            depth -= 1;
                            if depth == 0 {
                                seen_params = true;
                            }
                        }
                        b'{' if depth == 0 && seen_params => break,
                        _ => {}
                    }
                    j += 1;
                }
                let body = src[j + 1..].trim_start_matches(|c: char| c.is_whitespace() || c == '\\');
                let name: String = src[start..j].chars().take(120).collect();
                assert!(body.starts_with("cg_grid_wait();"), "{}: kernel does not wait first: {name}", fam.name);
                count += 1;
                at = j + 1;
            }
        }
        assert!(count >= 30, "found only {count} kernels");
    }
}
