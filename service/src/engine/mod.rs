//! The engine: owns the sessions and calls the policy. The IPC server hands it validated requests with
//! the payload still in shared memory; the engine checks them against the loaded policy, finds the
//! controller's session, and serves. Serve scheduling lives here too (one engine thread per device), so
//! the refresh worker and the active/shadow swap of issue 7 slot in at `serve`.

mod model_slot;
mod session;
mod worker;

use std::sync::Arc;
use std::time::Instant;

use cleangate_schema::{
    Field, HealthState, Mechanism, Provenance, RequestError, Status, ValidatedRequest, MAX_ACTION_VALUES,
};

pub use model_slot::ModelSlot;
pub use session::{ClientKey, Session, SessionTable};
pub use worker::{Done, EngineWorker, PayloadRef};

use crate::model::{PolicyInput, ViewRef};

/// What one serve produced (the IPC layer turns it into a `Response`).
#[derive(Debug, Clone)]
pub struct Served {
    pub actions: Vec<f32>, // (chunk_len, action_dim), un-normalised
    pub chunk_len: u32,
    pub action_dim: u32,
    pub version: u64,
    pub kept_tokens: u32,
    pub skippable_tokens: u32,
    pub mechanism: Mechanism,
    pub provenance: Provenance,
    pub chunk_index: u32,
    pub upload_us: u32,
    pub vision_us: u32,
    pub llm_us: u32,
    pub head_us: u32,
}

/// Why a valid-looking request was not served.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ServeError {
    #[error("the model is {} ({}%)", state.name(), permille / 10)]
    NotReady { state: HealthState, permille: u32 },
    #[error("the model failed to load: {0}")]
    LoadFailed(String),
    /// The request does not fit the loaded policy (view count, proprio length).
    #[error("{0}")]
    Invalid(RequestError),
    #[error("the policy failed: {0}")]
    Internal(String),
}

impl ServeError {
    pub fn status(&self) -> Status {
        match self {
            ServeError::NotReady { .. } => Status::NotReady,
            ServeError::LoadFailed(_) => Status::LoadFailed,
            ServeError::Invalid(e) => e.status(),
            ServeError::Internal(_) => Status::InternalError,
        }
    }
    pub fn field(&self) -> Field {
        match self {
            ServeError::Invalid(e) => e.field(),
            _ => Field::None,
        }
    }
}

pub struct Engine {
    slot: Arc<ModelSlot>,
    sessions: SessionTable,
}

fn us(d: std::time::Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

impl Engine {
    pub fn new(slot: Arc<ModelSlot>) -> Engine {
        Engine { slot, sessions: SessionTable::default() }
    }

    pub fn slot(&self) -> &ModelSlot {
        &self.slot
    }

    pub fn sessions(&self) -> &SessionTable {
        &self.sessions
    }

    /// Drops the sessions of clients for which `alive` is false (disconnected or reaped).
    pub fn reclaim(&mut self, alive: &dyn Fn(ClientKey) -> bool) -> usize {
        self.sessions.retain_clients(alive)
    }

    /// Serves one Infer request of `client`. `payload` is the request's view bytes, read in place.
    pub fn serve(
        &mut self,
        client: ClientKey,
        req: &ValidatedRequest<'_>,
        payload: &[u8],
    ) -> Result<Served, ServeError> {
        let policy = match self.slot.policy() {
            Some(p) => Arc::clone(p),
            None => {
                return Err(match self.slot.state() {
                    HealthState::Failed => ServeError::LoadFailed(self.slot.error().unwrap_or_default()),
                    state => ServeError::NotReady { state, permille: self.slot.permille() },
                })
            }
        };
        let info = policy.info();
        if req.views.len() != info.num_views {
            let n = info.num_views as u32;
            return Err(ServeError::Invalid(RequestError::BadViewCount {
                count: req.views.len() as u32,
                min: n,
                max: n,
            }));
        }
        if req.proprio.len() != info.proprio_dim {
            let n = info.proprio_dim as u32;
            return Err(ServeError::Invalid(RequestError::BadProprioLen {
                len: req.proprio.len() as u32,
                min: n,
                max: n,
            }));
        }
        if info.chunk_len * info.action_dim > MAX_ACTION_VALUES {
            return Err(ServeError::Internal(format!(
                "chunk {}x{} exceeds the wire limit",
                info.chunk_len, info.action_dim
            )));
        }

        // Zero-copy: the views are slices of the shared-memory sample.
        let upload_start = Instant::now();
        let mut views = [ViewRef { height: 0, width: 0, data: &[] }; cleangate_schema::MAX_VIEWS];
        let mut n = 0;
        for (shape, data) in req.split_views(payload) {
            views[n] = ViewRef { height: shape.height as usize, width: shape.width as usize, data };
            n += 1;
        }
        if n != req.views.len() {
            return Err(ServeError::Internal("payload shorter than validated".into()));
        }
        let upload_us = us(upload_start.elapsed()); // CPU: no device copy; the views are read in place

        let session = self.sessions.enter(client, req.episode_id, req.reset);
        let chunk_index = session.chunks.min(u32::MAX as u64) as u32;
        let input = PolicyInput { views: &views[..n], proprio: req.proprio, instruction: req.instruction };
        let out = policy.infer(&input).map_err(|e| ServeError::Internal(e.to_string()))?;
        session.chunks += 1;
        let skippable = info.patches_per_view as u32; // S = the primary camera's patches (`--skip-views primary`)
        Ok(Served {
            actions: out.actions,
            chunk_len: info.chunk_len as u32,
            action_dim: info.action_dim as u32,
            version: session.version,
            kept_tokens: skippable, // dense: every token kept
            skippable_tokens: skippable,
            mechanism: Mechanism::Dense,
            provenance: Provenance::None,
            chunk_index,
            upload_us,
            vision_us: us(out.timings.vision),
            llm_us: us(out.timings.llm),
            head_us: us(out.timings.head),
        })
    }
}
