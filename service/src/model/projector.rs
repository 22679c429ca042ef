//! The two projectors into the LLM width (reference §2):
//! - vision: `PrismaticProjector(fused)`: fc1 (2176→8704) GELU fc2 (8704→4096) GELU fc3 (4096→4096), per patch;
//! - proprio: `ProprioProjector`: fc1 (8→4096) GELU fc2 (4096→4096) → one token.
//!
//! GELU is exact (erf).

use cleangate_kernels::activation::gelu_inplace;
use cleangate_kernels::{KernelError, Tensor};

use super::error::LoadError;
use super::weights::{Linear, Loader};

pub struct VisionProjector {
    pub(super) fc1: Linear, // (mid, Dd+Ds)
    pub(super) fc2: Linear, // (H, mid)
    pub(super) fc3: Linear, // (H, H)
}

impl VisionProjector {
    pub fn load(l: &mut Loader<'_>) -> Result<VisionProjector, LoadError> {
        Ok(VisionProjector {
            fc1: l.linear("projector.fc1", true)?,
            fc2: l.linear("projector.fc2", true)?,
            fc3: l.linear("projector.fc3", true)?,
        })
    }

    /// features (n, Dd+Ds) → (n, H)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, KernelError> {
        let mut h = self.fc1.forward(x)?;
        gelu_inplace(&mut h)?;
        let mut h = self.fc2.forward(&h)?;
        gelu_inplace(&mut h)?;
        self.fc3.forward(&h)
    }
}

pub struct ProprioProjector {
    pub(super) fc1: Linear, // (H, P)
    pub(super) fc2: Linear, // (H, H)
}

impl ProprioProjector {
    pub fn load(l: &mut Loader<'_>) -> Result<ProprioProjector, LoadError> {
        Ok(ProprioProjector { fc1: l.linear("fc1", true)?, fc2: l.linear("fc2", true)? })
    }

    /// normalised proprio (1, P) → token (1, H)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, KernelError> {
        let mut h = self.fc1.forward(x)?;
        gelu_inplace(&mut h)?;
        self.fc2.forward(&h)
    }
}
