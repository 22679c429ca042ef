//! Shared by the skipping and refresh tests: the `synthetic:oft-tiny` policy (loaded once per test
//! binary) and moving synthetic frames from the simulated controller.
#![allow(dead_code)] // each test binary uses a subset

use std::sync::{Arc, OnceLock};

use cleangate_client::controller::FrameSource;
use cleangate_service::model::{LoadOptions, ModelSource, OftPolicy, WeightDType};

pub fn tiny() -> Arc<OftPolicy> {
    static P: OnceLock<Arc<OftPolicy>> = OnceLock::new();
    Arc::clone(P.get_or_init(|| {
        let opts = LoadOptions { dtype: WeightDType::F32, ..LoadOptions::default() };
        Arc::new(
            OftPolicy::load(&ModelSource::parse("synthetic:oft-tiny"), &opts, &mut |_| {}).expect("oft-tiny loads"),
        )
    }))
}

/// Frame `t` of episode `ep`: (views as (h, w, bytes), proprio).
pub fn frame(ep: u64, t: u64) -> (Vec<(u32, u32, Vec<u8>)>, Vec<f32>) {
    let s = FrameSource::synthetic(224, 2, 8).snapshot(ep, t);
    (s.views, s.proprio)
}

/// One policy a device-generic test runs on: the CPU reference always; `synthetic:oft-tiny` in bf16 on GPU 0
/// (through the captured CUDA graphs) when `CLEANGATE_CUDA_TESTS=1`.
pub struct TestPolicy {
    pub name: &'static str,
    pub p: Arc<OftPolicy>,
    pub cuda: bool,
}

fn tiny_cuda() -> Arc<OftPolicy> {
    static P: OnceLock<Arc<OftPolicy>> = OnceLock::new();
    Arc::clone(P.get_or_init(|| {
        let dev =
            cleangate_kernels::Device::cuda(0).unwrap_or_else(|e| panic!("CLEANGATE_CUDA_TESTS=1 but no GPU: {e}"));
        let opts = LoadOptions { device: dev, cuda_dtype: cleangate_kernels::DType::Bf16, ..LoadOptions::default() };
        Arc::new(
            OftPolicy::load(&ModelSource::parse("synthetic:oft-tiny"), &opts, &mut |_| {})
                .expect("oft-tiny loads on CUDA"),
        )
    }))
}

/// The policies device-generic tests loop over (see `TestPolicy`).
pub fn policies() -> Vec<TestPolicy> {
    let mut v = vec![TestPolicy { name: "cpu", p: tiny(), cuda: false }];
    if std::env::var("CLEANGATE_CUDA_TESTS").is_ok_and(|x| x == "1") {
        v.push(TestPolicy { name: "cuda bf16", p: tiny_cuda(), cuda: true });
    }
    v
}

pub const INSTRUCTION: &str = "pick up the black bowl next to the plate and place it on the cookie box";
