//! The engine: owns the sessions and calls the policy. The IPC server hands it validated requests with
//! the payload still in shared memory; the engine checks them against the loaded policy, finds the
//! controller's session, and serves. Serve scheduling lives here too (one engine thread per device), so
//! the refresh worker and the active/shadow swap of issue 7 slot in at `serve`.

pub mod arrival;
pub mod decoder_tune;
mod model_slot;
pub mod refresh;
mod session;
mod warm_skip;
mod worker;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use cleangate_schema::{
    Field, HealthState, Mechanism, Provenance, RequestError, Status, ValidatedRequest, MAX_ACTION_VALUES,
};

pub use model_slot::{vision_tune_at_warm_up, warm_up, warm_up_for, ModelSlot, WarmUpPlan, DEFAULT_WARM_INSTRUCTION};
pub use refresh::{LateRefresh, RefreshOptions, RefreshStats, RefreshWorker};
pub use session::{ClientKey, Session, SessionTable};
pub use warm_skip::{warm_up_skip, SkipWarmUp};
pub use worker::{Done, EngineWorker, PayloadRef};

use crate::model::{PolicyInput, ViewRef};
use crate::skip::serve::{install_refresh, refresh_products, serve_chunk};
use crate::skip::SkipConfig;

/// Where the dense refresh pass runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefreshMode {
    /// On the refresh worker, while the robot executes the chunk (the actuation-slack refresh; default).
    OffPath,
    /// Right after the serve, on the serve path (a baseline: the refresh's cost lands in serve latency).
    OnPath,
}

impl std::str::FromStr for RefreshMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off-path" => Ok(RefreshMode::OffPath),
            "on-path" => Ok(RefreshMode::OnPath),
            o => Err(format!("unknown refresh mode `{o}`: use off-path or on-path")),
        }
    }
}

/// How the engine serves: the skipping configuration and the refresh scheduling.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub skip: SkipConfig,
    pub late: LateRefresh,
    pub refresh: RefreshMode,
    pub refresh_options: RefreshOptions,
    /// Actuation window when a request carries 0.
    pub default_window: Duration,
    /// Longest a `--late-refresh wait` serve waits before it serves stale (and counts a late refresh).
    pub wait_timeout: Duration,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            skip: SkipConfig::default(),
            late: LateRefresh::Stale,
            refresh: RefreshMode::OffPath,
            refresh_options: RefreshOptions::default(),
            default_window: Duration::from_millis(400),
            wait_timeout: Duration::from_secs(10),
        }
    }
}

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
    /// Host time of the gate selection (inside the vision / LLM stages; 0 when dense): what a gate family costs
    /// on the critical path when it waits for this frame's embeddings (VLA-Pruner).
    pub gate_us: u32,
    /// GPU time the decoder waited for the host, within `llm_us` (0 where not measured: the CPU, op by op).
    pub decoder_wait_us: u32,
    /// Time this serve waited for the previous chunk's refresh (`--late-refresh wait`).
    pub swap_wait_us: u32,
    /// The previous chunk's refresh had not finished at this chunk boundary.
    pub late_refresh: bool,
    /// Version of the KV base this serve read (reuse only; equals `version` unless `--kv accumulated`).
    pub kv_version: Option<u64>,
    /// Chunk index within the episode (0 = the dense first chunk).
    pub episode_chunk: u64,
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
    cfg: EngineConfig,
    refresh: Option<RefreshWorker>,
    refresh_stats: Arc<Mutex<RefreshStats>>,
    /// The skip config checked against the loaded decoder (once).
    checked: Option<Result<(), String>>,
}

fn us(d: std::time::Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

impl Engine {
    /// A dense engine with the default configuration.
    pub fn new(slot: Arc<ModelSlot>) -> Engine {
        Engine::with_config(slot, EngineConfig::default())
    }

    /// An engine with `cfg`; starts the refresh worker when the configuration can ask for refreshes.
    pub fn with_config(slot: Arc<ModelSlot>, cfg: EngineConfig) -> Engine {
        let needs_worker = cfg.skip.mechanism != crate::skip::Mechanism::Dense && cfg.refresh == RefreshMode::OffPath;
        let refresh = if needs_worker {
            match RefreshWorker::spawn(cfg.skip.clone(), cfg.refresh_options) {
                Ok(w) => Some(w),
                Err(e) => {
                    eprintln!("cleangate: cannot start the refresh worker ({e}); refreshing on the serve path");
                    None
                }
            }
        } else {
            None
        };
        let refresh_stats = refresh.as_ref().map(|w| w.stats()).unwrap_or_default();
        Engine { slot, sessions: SessionTable::default(), cfg, refresh, refresh_stats, checked: None }
    }

    pub fn config(&self) -> &EngineConfig {
        &self.cfg
    }

    /// The version and gate signals a session's next serve would read (introspection for tests and tools).
    pub fn active_signals(&self, client: ClientKey) -> Option<(u64, crate::skip::GateSignals)> {
        let a = self.sessions.get(client)?.skip.active.as_ref()?;
        Some((a.version, a.signals.clone()))
    }

    /// Refresh latency and deadline counters (shared with the metrics).
    pub fn refresh_stats(&self) -> Arc<Mutex<RefreshStats>> {
        Arc::clone(&self.refresh_stats)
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
        // Splitting the payload into views; the device copy is the policy's upload stage (0 on the CPU, where
        // the views are read in place), added below.
        let split = upload_start.elapsed();

        if self.checked.is_none() {
            self.checked = Some(self.cfg.skip.validate(info.layers));
            if let Some(Err(e)) = &self.checked {
                eprintln!("cleangate: the skip configuration does not fit this model: {e}");
            }
        }
        if let Some(Err(e)) = &self.checked {
            return Err(ServeError::LoadFailed(format!("skip configuration: {e}")));
        }
        let window = match req.actuation_window_us {
            0 => self.cfg.default_window,
            us => Duration::from_micros(us as u64),
        };
        let cfg = &self.cfg;
        let session = self.sessions.enter(client, req.episode_id, req.reset);
        let chunk_index = session.chunks.min(u32::MAX as u64) as u32;

        // Chunk boundary (DESIGN §6 step 3): swap in the refresh of the previous chunk if it has finished.
        let mut swap_wait = Duration::ZERO;
        let mut late = false;
        if let Some(v) = session.pending_refresh {
            let mut finished = session.shadow.is_finished(v);
            if !finished && cfg.late == LateRefresh::Wait {
                let t = Instant::now();
                finished = session.shadow.wait_finished(v, cfg.wait_timeout);
                swap_wait = t.elapsed();
                if let Some(w) = &self.refresh {
                    w.record_wait(swap_wait);
                }
            }
            if !finished {
                late = true;
                if let Some(w) = &self.refresh {
                    w.count_late();
                }
            } else {
                session.pending_refresh = None;
            }
            if let Some(p) = session.shadow.take() {
                let retired = install_refresh(&cfg.skip, &mut session.skip, p);
                // Freed on the refresh worker: its buffers' frees would delay this serve's first launch.
                if let (Some(base), Some(w)) = (retired, &self.refresh) {
                    w.retire(base);
                }
            }
        }

        let input = PolicyInput { views: &views[..n], proprio: req.proprio, instruction: req.instruction };
        let t = session.skip.chunk_index;
        let out = serve_chunk(&policy, &cfg.skip, &mut session.skip, &input)
            .map_err(|e| ServeError::Internal(e.to_string()))?;
        session.chunks += 1;
        session.version = out.version;
        let (kept, span, version, kv_version) =
            (out.kept_tokens as u32, out.span_len as u32, out.version, out.kv_version);
        let timings = out.output.timings;
        let gate_time = out.gate_time;
        let decoder_wait = out.decoder_wait.unwrap_or_default();
        if out.wants_refresh {
            let queued = match &self.refresh {
                Some(w) => w.enqueue(&session.shadow, t, out.embeddings, Arc::clone(&policy), window),
                None => {
                    let p =
                        refresh_products(&policy, &cfg.skip, &out.embeddings, t, cleangate_kernels::StreamRole::Serve)
                            .map_err(|e| ServeError::Internal(e.to_string()))?;
                    // On the serve path by choice (no worker): the retired base is dropped here too.
                    drop(install_refresh(&cfg.skip, &mut session.skip, p));
                    false
                }
            };
            if queued {
                session.pending_refresh = Some(t);
            }
        }
        Ok(Served {
            actions: out.output.actions,
            chunk_len: info.chunk_len as u32,
            action_dim: info.action_dim as u32,
            version,
            kept_tokens: kept,
            skippable_tokens: span,
            mechanism: wire_mechanism(cfg.skip.mechanism),
            provenance: wire_provenance(&cfg.skip),
            chunk_index,
            upload_us: us(split + timings.upload),
            vision_us: us(timings.vision),
            llm_us: us(timings.llm),
            head_us: us(timings.head),
            gate_us: us(gate_time),
            decoder_wait_us: us(decoder_wait),
            swap_wait_us: us(swap_wait),
            late_refresh: late,
            kv_version,
            episode_chunk: t,
        })
    }
}

fn wire_mechanism(m: crate::skip::Mechanism) -> Mechanism {
    match m {
        crate::skip::Mechanism::Dense => Mechanism::Dense,
        crate::skip::Mechanism::Reuse => Mechanism::Reuse,
        crate::skip::Mechanism::Delete => Mechanism::Delete,
    }
}

fn wire_provenance(c: &SkipConfig) -> Provenance {
    use crate::skip::Provenance as P;
    match (c.mechanism, c.provenance) {
        (crate::skip::Mechanism::Dense, _) => Provenance::None,
        (_, P::Clean) => Provenance::Clean,
        (_, P::SelfHarvested) => Provenance::SelfHarvested,
        (_, P::Anchor(_)) => Provenance::Anchor,
        (_, P::Trigger(_)) => Provenance::Trigger,
    }
}
