//! NVRTC compilation of the embedded `kernels/cuda/*.cu` sources for the detected GPU architecture, with an
//! on-disk cache of the compiled image.
//!
//! - Target: `--gpu-architecture=sm_{major}{minor}` (a CUBIN, no driver JIT at load). If this NVRTC does not
//!   list the card's architecture, the newest older one it supports is used as `compute_XY` and the PTX is
//!   cached instead (the driver JIT-compiles it at load).
//! - Include path: the kernels need no CUDA header (`common.cuh` defines bf16 itself), but the toolkit's
//!   include dir is still probed and passed as `-I` so later kernels can include `cuda_bf16.h` etc.:
//!   `$CLEANGATE_CUDA_INCLUDE`, `$CUDA_HOME`, `$CUDA_PATH`, `/usr/local/cuda`, `/opt/cuda`, then the pip
//!   `nvidia/*/include` dirs of the usual Python prefixes. Not finding one is not an error.
//! - Cache: `$CLEANGATE_KERNEL_CACHE` (a directory, or `off`), else `$XDG_CACHE_HOME/cleangate/kernels`, else
//!   `~/.cache/cleangate/kernels`. One file per family, named by the sha256 of (format version, NVRTC version,
//!   options, source). A file starts with a magic number, the format version, the image kind, the payload
//!   length and the payload's sha256; anything that does not check out is recompiled and rewritten, never
//!   fatal. Writes go to a temporary file that is renamed into place.

use std::ffi::{c_char, c_int, CString};
use std::path::{Path, PathBuf};
use std::time::Instant;

use cudarc::nvrtc::{result as nvrtc, sys as nvrtc_sys};
use sha2::{Digest, Sha256};

use crate::error::{KernelError, Result};

const MAGIC: &[u8; 4] = b"CGKC";
const FORMAT_VERSION: u32 = 1;
const HEADER_LEN: usize = 4 + 4 + 4 + 8 + 32;

/// What the cache holds for one family: a CUBIN for the exact arch, or PTX for the driver to JIT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    Cubin = 0,
    Ptx = 1,
}

/// A compiled module image.
#[derive(Debug, Clone)]
pub struct Image {
    pub kind: ImageKind,
    /// CUBIN bytes, or PTX text without its trailing NUL.
    pub bytes: Vec<u8>,
}

/// How one family was obtained, for start-up logs and the check binary.
#[derive(Debug, Clone)]
pub struct CompileStats {
    pub family: &'static str,
    pub from_cache: bool,
    /// Wall time of the cache read or the NVRTC compile (not the module load).
    pub ms: f64,
    pub bytes: usize,
}

/// Compiles the embedded sources for one GPU.
#[derive(Debug, Clone)]
pub struct Compiler {
    /// `--gpu-architecture` value, e.g. `sm_90`.
    pub arch: String,
    pub kind: ImageKind,
    pub include_dir: Option<PathBuf>,
    pub cache_dir: Option<PathBuf>,
    /// NVRTC's (major, minor), part of the cache key.
    pub nvrtc_version: (i32, i32),
    options: Vec<String>,
}

fn nvrtc_err(during: &'static str) -> impl Fn(nvrtc::NvrtcError) -> KernelError {
    move |e| KernelError::Cuda { during, message: format!("{e:?}") }
}

impl Compiler {
    /// Probes NVRTC (never panics when it is missing) and picks the target for compute capability `cc`.
    pub fn new(cc: (i32, i32)) -> Result<Compiler> {
        // SAFETY: is_culib_present only dlopens candidate names and drops the handle.
        if !unsafe { nvrtc_sys::is_culib_present() } {
            return Err(KernelError::CudaUnavailable {
                reason: "libnvrtc.so could not be loaded (install the CUDA toolkit's NVRTC, or add its lib dir to \
                         LD_LIBRARY_PATH)"
                    .into(),
            });
        }
        let (mut major, mut minor): (c_int, c_int) = (0, 0);
        // SAFETY: two valid out-pointers.
        unsafe { nvrtc_sys::nvrtcVersion(&mut major, &mut minor) }.result().map_err(nvrtc_err("nvrtcVersion"))?;
        let want = cc.0 * 10 + cc.1;
        let supported = supported_archs()?;
        let (arch, kind) = if supported.contains(&want) || supported.is_empty() {
            (format!("sm_{want}"), ImageKind::Cubin)
        } else {
            match supported.iter().copied().filter(|&a| a <= want).max() {
                Some(a) => (format!("compute_{a}"), ImageKind::Ptx),
                None => {
                    return Err(KernelError::CudaUnavailable {
                        reason: format!(
                            "NVRTC {major}.{minor} supports none of the architectures up to sm_{want} \
                             (it lists {supported:?})"
                        ),
                    })
                }
            }
        };
        let include_dir = find_cuda_include();
        let mut options = vec![format!("--gpu-architecture={arch}"), "--std=c++17".to_string()];
        if let Some(dir) = &include_dir {
            options.push(format!("--include-path={}", dir.display()));
        }
        Ok(Compiler { arch, kind, include_dir, cache_dir: cache_dir(), nvrtc_version: (major, minor), options })
    }

    /// The same compiler for the architecture-specific target `sm_90a` (wgmma), when this one builds CUBINs
    /// for sm_90 (H100 / H200); None on any other card or when NVRTC only gives PTX for an older arch.
    pub fn hopper(&self) -> Option<Compiler> {
        if self.arch != "sm_90" || self.kind != ImageKind::Cubin {
            return None;
        }
        let mut c = self.clone();
        c.arch = "sm_90a".to_string();
        for o in &mut c.options {
            if o.starts_with("--gpu-architecture=") {
                *o = "--gpu-architecture=sm_90a".to_string();
            }
        }
        Some(c)
    }

    /// The architecture number the kernels are built for (`sm_90`, `compute_90`, `sm_90a` → 90).
    pub fn arch_number(&self) -> Option<i32> {
        let digits: String =
            self.arch.chars().skip_while(|c| !c.is_ascii_digit()).take_while(|c| c.is_ascii_digit()).collect();
        digits.parse().ok()
    }

    /// The NVRTC options used for every family (the arch and the include path).
    pub fn options(&self) -> &[String] {
        &self.options
    }

    fn cache_key(&self, src: &str) -> String {
        let mut h = Sha256::new();
        h.update(b"cleangate-kernel-cache\0");
        h.update(FORMAT_VERSION.to_le_bytes());
        h.update(self.nvrtc_version.0.to_le_bytes());
        h.update(self.nvrtc_version.1.to_le_bytes());
        for o in &self.options {
            h.update(o.as_bytes());
            h.update(b"\0");
        }
        h.update(src.as_bytes());
        hex(&h.finalize())
    }

    fn cache_path(&self, family: &str, src: &str) -> Option<PathBuf> {
        self.cache_dir.as_ref().map(|d| d.join(format!("{family}-{}-{}.bin", self.arch, &self.cache_key(src)[..32])))
    }

    /// Returns the image for `src`: from the cache when a valid entry exists (unless `skip_cache`), else
    /// compiled by NVRTC and written to the cache (a failed write is ignored).
    pub fn image(&self, family: &'static str, src: &str, skip_cache: bool) -> Result<(Image, CompileStats)> {
        let path = self.cache_path(family, src);
        let t0 = Instant::now();
        if let (Some(p), false) = (&path, skip_cache) {
            if let Some(img) = read_entry(p) {
                let stats = CompileStats {
                    family,
                    from_cache: true,
                    ms: t0.elapsed().as_secs_f64() * 1e3,
                    bytes: img.bytes.len(),
                };
                return Ok((img, stats));
            }
        }
        let img = self.compile(family, src)?;
        let stats =
            CompileStats { family, from_cache: false, ms: t0.elapsed().as_secs_f64() * 1e3, bytes: img.bytes.len() };
        if let Some(p) = &path {
            let _ = write_entry(p, &img);
        }
        Ok((img, stats))
    }

    /// Compiles with NVRTC; a compile error carries the NVRTC log.
    pub fn compile(&self, family: &str, src: &str) -> Result<Image> {
        let csrc = CString::new(src).map_err(|_| KernelError::Cuda {
            during: "nvrtc compile",
            message: format!("{family}.cu contains a NUL byte"),
        })?;
        let cname = CString::new(format!("{family}.cu")).map_err(|_| KernelError::Cuda {
            during: "nvrtc compile",
            message: "family name contains a NUL byte".into(),
        })?;
        let prog = nvrtc::create_program(&csrc, Some(&cname)).map_err(nvrtc_err("nvrtcCreateProgram"))?;
        // SAFETY: `prog` was just created and is destroyed exactly once below; the options contain no NUL.
        let out = unsafe {
            let compiled = nvrtc::compile_program(prog, &self.options);
            let r = match compiled {
                Err(e) => {
                    let log = nvrtc::get_program_log(prog).map(|l| c_chars_to_string(&l)).unwrap_or_default();
                    Err(KernelError::Cuda {
                        during: "nvrtc compile",
                        message: format!("{family}.cu ({}): {e:?}\n{log}", self.options.join(" ")),
                    })
                }
                Ok(()) => match self.kind {
                    ImageKind::Cubin => get_cubin(prog).map(|bytes| Image { kind: ImageKind::Cubin, bytes }),
                    ImageKind::Ptx => nvrtc::get_ptx(prog)
                        .map_err(nvrtc_err("nvrtcGetPTX"))
                        .map(|p| Image { kind: ImageKind::Ptx, bytes: c_chars_to_string(&p).into_bytes() }),
                },
            };
            let _ = nvrtc::destroy_program(prog);
            r
        }?;
        if out.bytes.is_empty() {
            return Err(KernelError::Cuda { during: "nvrtc compile", message: format!("{family}.cu: empty image") });
        }
        Ok(out)
    }
}

/// # Safety
/// `prog` must be a successfully compiled, live program.
unsafe fn get_cubin(prog: nvrtc_sys::nvrtcProgram) -> Result<Vec<u8>> {
    let mut size: usize = 0;
    nvrtc_sys::nvrtcGetCUBINSize(prog, &mut size).result().map_err(nvrtc_err("nvrtcGetCUBINSize"))?;
    let mut buf = vec![0u8; size];
    nvrtc_sys::nvrtcGetCUBIN(prog, buf.as_mut_ptr() as *mut c_char).result().map_err(nvrtc_err("nvrtcGetCUBIN"))?;
    Ok(buf)
}

fn supported_archs() -> Result<Vec<i32>> {
    let mut n: c_int = 0;
    // SAFETY: valid out-pointer; then a buffer of exactly n ints.
    unsafe {
        nvrtc_sys::nvrtcGetNumSupportedArchs(&mut n).result().map_err(nvrtc_err("nvrtcGetNumSupportedArchs"))?;
        let mut v = vec![0 as c_int; n.max(0) as usize];
        if !v.is_empty() {
            nvrtc_sys::nvrtcGetSupportedArchs(v.as_mut_ptr()).result().map_err(nvrtc_err("nvrtcGetSupportedArchs"))?;
        }
        Ok(v)
    }
}

fn c_chars_to_string(v: &[c_char]) -> String {
    let bytes: Vec<u8> = v.iter().map(|&c| c as u8).take_while(|&b| b != 0).collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The cache directory, or None when disabled (`CLEANGATE_KERNEL_CACHE=off`) or no home is known.
pub fn cache_dir() -> Option<PathBuf> {
    match std::env::var_os("CLEANGATE_KERNEL_CACHE") {
        Some(v) if v == "off" || v == "0" || v.is_empty() => return None,
        Some(v) => return Some(PathBuf::from(v)),
        None => {}
    }
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()) {
        return Some(PathBuf::from(x).join("cleangate").join("kernels"));
    }
    std::env::var_os("HOME").filter(|v| !v.is_empty()).map(|h| PathBuf::from(h).join(".cache/cleangate/kernels"))
}

fn has_cuda_headers(dir: &Path) -> bool {
    dir.join("cuda_bf16.h").is_file() || dir.join("cuda_runtime.h").is_file()
}

/// Finds a directory holding the CUDA toolkit headers (see the module doc for the order).
pub fn find_cuda_include() -> Option<PathBuf> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(d) = std::env::var_os("CLEANGATE_CUDA_INCLUDE") {
        candidates.push(PathBuf::from(d));
    }
    for var in ["CUDA_HOME", "CUDA_PATH", "CUDA_ROOT", "CUDA_TOOLKIT_ROOT_DIR"] {
        if let Some(d) = std::env::var_os(var).filter(|v| !v.is_empty()) {
            candidates.push(PathBuf::from(d).join("include"));
        }
    }
    candidates.push(PathBuf::from("/usr/local/cuda/include"));
    candidates.push(PathBuf::from("/opt/cuda/include"));
    if let Some(found) = candidates.into_iter().find(|d| has_cuda_headers(d)) {
        return Some(found);
    }
    // pip wheels: <prefix>/lib/python3.X/{site,dist}-packages/nvidia/<pkg>/include
    let mut lib_roots: Vec<PathBuf> =
        vec!["/usr/local/lib".into(), "/usr/lib".into(), "/opt/torch/.venv/lib".into(), "/opt/conda/lib".into()];
    for var in ["VIRTUAL_ENV", "CONDA_PREFIX"] {
        if let Some(d) = std::env::var_os(var).filter(|v| !v.is_empty()) {
            lib_roots.push(PathBuf::from(d).join("lib"));
        }
    }
    if let Some(h) = std::env::var_os("HOME").filter(|v| !v.is_empty()) {
        lib_roots.push(PathBuf::from(h).join(".local/lib"));
    }
    for root in lib_roots {
        let Ok(entries) = std::fs::read_dir(&root) else {
            continue;
        };
        let mut pys: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("python3")))
            .collect();
        pys.sort();
        for py in pys.iter().rev() {
            for sp in ["site-packages", "dist-packages"] {
                let nvidia = py.join(sp).join("nvidia");
                let Ok(pkgs) = std::fs::read_dir(&nvidia) else {
                    continue;
                };
                let mut dirs: Vec<PathBuf> = pkgs.flatten().map(|e| e.path().join("include")).collect();
                dirs.sort();
                // cu13 (CUDA 13 wheels) and cuda_runtime hold cuda_bf16.h; prefer a dir that has it.
                if let Some(d) = dirs.iter().find(|d| d.join("cuda_bf16.h").is_file()) {
                    return Some(d.clone());
                }
            }
        }
    }
    None
}

fn read_entry(path: &Path) -> Option<Image> {
    let data = std::fs::read(path).ok()?;
    if data.len() < HEADER_LEN || &data[0..4] != MAGIC {
        return None;
    }
    let version = u32::from_le_bytes(data[4..8].try_into().ok()?);
    let kind = match u32::from_le_bytes(data[8..12].try_into().ok()?) {
        0 => ImageKind::Cubin,
        1 => ImageKind::Ptx,
        _ => return None,
    };
    let len = u64::from_le_bytes(data[12..20].try_into().ok()?) as usize;
    let payload = &data[HEADER_LEN..];
    if version != FORMAT_VERSION || payload.len() != len || len == 0 {
        return None;
    }
    if Sha256::digest(payload).as_slice() != &data[20..52] {
        return None;
    }
    Some(Image { kind, bytes: payload.to_vec() })
}

fn write_entry(path: &Path, img: &Image) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut data = Vec::with_capacity(HEADER_LEN + img.bytes.len());
    data.extend_from_slice(MAGIC);
    data.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    data.extend_from_slice(&(img.kind as u32).to_le_bytes());
    data.extend_from_slice(&(img.bytes.len() as u64).to_le_bytes());
    data.extend_from_slice(&Sha256::digest(&img.bytes));
    data.extend_from_slice(&img.bytes);
    let tmp = path.with_extension(format!("tmp.{}", std::process::id()));
    std::fs::write(&tmp, &data)?;
    std::fs::rename(&tmp, path)
}

/// Drops a cache entry (after a module load of it failed).
pub fn evict(compiler: &Compiler, family: &str, src: &str) {
    if let Some(p) = compiler.cache_path(family, src) {
        let _ = std::fs::remove_file(p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cleangate-cache-test-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn arch_numbers_of_every_target_form() {
        let with = |arch: &str| Compiler {
            arch: arch.to_string(),
            kind: ImageKind::Cubin,
            include_dir: None,
            cache_dir: None,
            nvrtc_version: (13, 0),
            options: Vec::new(),
        };
        assert_eq!(with("sm_90").arch_number(), Some(90));
        assert_eq!(with("sm_90a").arch_number(), Some(90));
        assert_eq!(with("compute_80").arch_number(), Some(80));
        assert_eq!(with("sm_120").arch_number(), Some(120));
        assert_eq!(with("bogus").arch_number(), None);
    }

    #[test]
    fn cache_entry_round_trips() {
        let d = tmpdir("roundtrip");
        let p = d.join("x.bin");
        let img = Image { kind: ImageKind::Cubin, bytes: vec![1, 2, 3, 4, 5] };
        write_entry(&p, &img).expect("write");
        let back = read_entry(&p).expect("read back");
        assert_eq!(back.bytes, img.bytes);
        assert_eq!(back.kind, ImageKind::Cubin);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn corrupt_or_truncated_entries_are_misses() {
        let d = tmpdir("corrupt");
        let p = d.join("x.bin");
        write_entry(&p, &Image { kind: ImageKind::Ptx, bytes: b"ptx text".to_vec() }).expect("write");
        let mut data = std::fs::read(&p).expect("read");
        let last = data.len() - 1;
        data[last] ^= 0xff; // flip a payload byte: the hash no longer matches
        std::fs::write(&p, &data).expect("write");
        assert!(read_entry(&p).is_none());
        std::fs::write(&p, &data[..10]).expect("write");
        assert!(read_entry(&p).is_none());
        std::fs::write(&p, b"not a cache file at all, but long enough to hold a header.....").expect("write");
        assert!(read_entry(&p).is_none());
        assert!(read_entry(&d.join("missing.bin")).is_none());
        let _ = std::fs::remove_dir_all(&d);
    }
}
