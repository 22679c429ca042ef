//! Shared by the skipping and refresh tests: the `synthetic:oft-tiny` policy (loaded once per test
//! binary) and moving synthetic frames from the simulated controller.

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

pub const INSTRUCTION: &str = "pick up the black bowl next to the plate and place it on the cookie box";
