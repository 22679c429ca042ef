//! `OftPolicy`: the loaded OpenVLA-OFT policy (immutable, `Send + Sync`) and its forward in stages:
//! `embed` (views → preprocessing → DINOv2 ⊕ SigLIP → projector; proprio → projector; prompt → embeddings;
//! the (L, H) input embeddings E) → `llm` (the decoder over a plan of rows) → `head` (MLPResNet) →
//! un-normalisation. `infer` = embed → llm(dense) → head rows → head → un-normalise.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cleangate_kernels::algo_search::{coordinate_descent, TuneReport};
use cleangate_kernels::copy::{cast, copy_block};
use cleangate_kernels::cuda_backend::StreamMark;
use cleangate_kernels::{DType, Device, StreamRole, Tensor};

use super::arch::{count_params, manifest, Arch, ParamCounts};
use super::checkpoint::CheckpointDir;
use super::config::{choose_unnorm_key, chunk_len_for_key, ImageNorm, StatsFile};
use super::error::{InferError, LoadError};
use super::gpu_head::{head_graph_enabled, HeadGraphs};
use super::gpu_vision::{gpu_resize, EmbedGraphs, EmbedInput, EmbedParts, ViewBytes};
use super::head::ActionHead;
use super::kv_base::KvBase;
use super::layout::TokenLayout;
use super::llama::{Llama, LlmOutput, LlmPlan};
use super::normalize::Normalizer;
use super::ops::{concat_cols, concat_rows};
use super::preprocess::{check_view, prepare_image, prepare_view_on, resize_on, PreparedView};
use super::projector::{ProprioProjector, VisionProjector};
use super::synthetic::{preset, SyntheticSource};
use super::tokenizer::{synthetic_tokenizer_json, PromptTokenizer};
use super::vit::Vit;
use super::weights::{LoadPhase, LoadProgress, Loader, WeightDType, WeightSource};
use super::{LoadOptions, ModelSource, PolicyInput, PolicyOutput, StageTimings};

/// What a loaded policy is (for `inspect`, the server's handshake and logs).
#[derive(Debug, Clone)]
pub struct PolicyInfo {
    pub name: String,
    pub chunk_len: usize,        // 8 (LIBERO)
    pub action_dim: usize,       // 7
    pub proprio_dim: usize,      // 8
    pub num_views: usize,        // 2
    pub image_size: usize,       // 224
    pub patches_per_view: usize, // 256
    pub hidden: usize,           // 4096
    pub layers: usize,           // 32
    pub heads: usize,            // 32
    pub vocab: usize,            // 32064
    pub unnorm_key: String,
    pub center_crop: bool,
    pub dtype: WeightDType,
    /// Where the forward runs: `cpu` or `cuda:0 (NVIDIA H100 80GB HBM3, sm_90)`.
    pub device: String,
    /// The activation dtype (f32 on the CPU; bf16 or f32 on CUDA).
    pub activations: DType,
    pub arch: Arch,
    pub params: ParamCounts,
}

impl PolicyInfo {
    /// Action slots in the sequence = chunk · action_dim (56).
    pub fn action_slots(&self) -> usize {
        self.chunk_len * self.action_dim
    }
}

/// The embedding stage's result: E plus the taps the gates and tests read.
pub struct Embeddings {
    pub e: Tensor, // (L, H) input embeddings
    pub layout: TokenLayout,
    pub input_ids: Vec<i32>,          // (1 + N): BOS, prompt, "▁"
    pub views: Vec<PreparedView>,     // per view: 224 u8 image and both pixel tensors
    pub dino_features: Vec<Tensor>,   // per view (256, Dd)
    pub siglip_features: Vec<Tensor>, // per view (256, Ds)
    pub projector_out: Tensor,        // (views·256, H)
    pub proprio_token: Tensor,        // (1, H)
    /// Per view, through the CUDA embedding graph: the host's resize to the model's size (u8 (S, S, 3)) of a
    /// view that came in another size (LIBERO's 256 × 256 frames, say), None for a view sent at the model's size
    /// (it went as it was). Empty on the op-by-op path, whose `views` hold the cropped images. VLA-Cache's pixel
    /// term crops these instead of resizing the view again (`skip::serve::pixel_views`).
    pub host_resized: Vec<Option<Tensor>>,
    /// `served(t)` (DESIGN §6): set by the serve that produced these embeddings once its work is queued
    /// (`None` on the CPU and before that). A refresh pass over them waits on this mark, not on the serve
    /// stream's tail, so it never waits for another session's serve queued after it.
    pub served: Option<StreamMark>,
}

pub struct OftPolicy {
    info: PolicyInfo,
    device: Device,
    act: DType,
    image_norm: ImageNorm,
    tokenizer: PromptTokenizer,
    normalizer: Normalizer,
    dino: Vit,
    siglip: Vit,
    projector: VisionProjector,
    proprio: ProprioProjector,
    llm: Llama,
    action_head: ActionHead,
    /// The graph-captured embedding stage (bf16 on CUDA), `None` on the CPU.
    embed_graphs: Option<EmbedGraphs>,
    /// The graph-captured action head (bf16 on CUDA), `None` on the CPU.
    head_graphs: Option<HeadGraphs>,
    /// Set when the warm-up check (`check_head_graph`) found the head graph disagreeing with the op-by-op head:
    /// the serves then run the head op by op.
    head_graph_off: AtomicBool,
}

struct Parts {
    dino: Vit,
    siglip: Vit,
    projector: VisionProjector,
    llm: Llama,
    action_head: ActionHead,
    proprio: ProprioProjector,
}

fn load_parts(
    src: &mut dyn WeightSource,
    arch: &Arch,
    dtype: WeightDType,
    device: &Device,
    act: DType,
    progress: &mut dyn FnMut(LoadProgress),
) -> Result<Parts, LoadError> {
    let mut l = Loader::new(src, dtype, manifest(arch), progress).on_device(device, act);
    let parts = Parts {
        dino: Vit::load(&mut l, &arch.dino)?,
        siglip: Vit::load(&mut l, &arch.siglip)?,
        projector: VisionProjector::load(&mut l)?,
        llm: Llama::load(&mut l, &arch.llm)?,
        action_head: ActionHead::load(&mut l, &arch.head)?,
        proprio: ProprioProjector::load(&mut l)?,
    };
    l.finish();
    Ok(parts)
}

fn normalizer(stats: &StatsFile, key: &str, arch: &Arch, file: &std::path::Path) -> Result<Normalizer, LoadError> {
    let s = stats.get(key).ok_or_else(|| LoadError::UnknownStatsKey {
        file: file.to_path_buf(),
        key: key.to_string(),
        available: stats.keys().cloned().collect(),
    })?;
    Normalizer::new(key, &s.action, s.proprio.as_ref(), arch.head.action_dim, arch.proprio_dim)
        .map_err(|message| LoadError::Config { file: file.to_path_buf(), message })
}

impl OftPolicy {
    pub fn load(
        src: &ModelSource,
        opts: &LoadOptions,
        progress: &mut dyn FnMut(LoadProgress),
    ) -> Result<OftPolicy, LoadError> {
        progress(LoadProgress { phase: LoadPhase::Metadata, done: 0, total: 0, tensor: String::new() });
        let device = opts.device.clone();
        let act = match (&device, opts.cuda_dtype) {
            (Device::Cpu, _) => DType::F32,
            (Device::Cuda(_), d @ (DType::F32 | DType::Bf16)) => d,
            (Device::Cuda(_), d) => {
                return Err(LoadError::Inconsistent {
                    message: format!("activation dtype {d} on CUDA: use bf16 or f32"),
                })
            }
        };
        if let Device::Cuda(b) = &device {
            // Compile/load the kernels and create the BLAS handles before reading gigabytes.
            b.warm_up()?;
        }
        let (name, arch, image_norm, stats, stats_file, tokenizer, parts) = match src {
            ModelSource::Dir(dir) => {
                let mut ck = CheckpointDir::open(dir)?;
                let arch = ck.arch.clone();
                // Choose the key before reading gigabytes, so a bad key fails fast.
                choose_unnorm_key(&ck.stats, opts.unnorm_key.as_deref(), &ck.stats_file)?;
                let parts = load_parts(&mut ck, &arch, opts.dtype, &device, act, progress)?;
                (dir.display().to_string(), arch, ck.image_norm, ck.stats, ck.stats_file, ck.tokenizer, parts)
            }
            ModelSource::Synthetic(p) => {
                let pr = preset(p)?;
                let tok =
                    PromptTokenizer::from_json(&synthetic_tokenizer_json(), pr.arch.llm.bos_id, pr.arch.llm.eos_id)?;
                choose_unnorm_key(&pr.stats, opts.unnorm_key.as_deref(), "<synthetic>".as_ref())?;
                let parts =
                    load_parts(&mut SyntheticSource { seed: pr.seed }, &pr.arch, opts.dtype, &device, act, progress)?;
                (format!("synthetic:{}", pr.name), pr.arch, pr.image_norm, pr.stats, "<synthetic>".into(), tok, parts)
            }
        };
        let key = choose_unnorm_key(&stats, opts.unnorm_key.as_deref(), &stats_file)?;
        let chunk_len = match opts.chunk_len {
            Some(c) => c,
            None => chunk_len_for_key(&key).ok_or_else(|| LoadError::ChunkLen { key: key.clone() })?,
        };
        let normalizer = normalizer(&stats, &key, &arch, &stats_file)?;
        if arch.dino.patches() != arch.siglip.patches() || arch.dino.spec.img_size != arch.siglip.spec.img_size {
            return Err(LoadError::Inconsistent { message: "the two backbones see different patch grids".into() });
        }
        let hidden = arch.llm.hidden;
        let info = PolicyInfo {
            name,
            chunk_len,
            action_dim: arch.head.action_dim,
            proprio_dim: arch.proprio_dim,
            num_views: 2,
            image_size: arch.dino.spec.img_size,
            patches_per_view: arch.dino.patches(),
            hidden: arch.llm.hidden,
            layers: arch.llm.layers,
            heads: arch.llm.heads,
            vocab: arch.llm.vocab,
            unnorm_key: key,
            center_crop: opts.center_crop.unwrap_or(true),
            dtype: opts.dtype,
            device: device.name(),
            activations: act,
            params: count_params(&arch),
            arch,
        };
        // The head graph only where it covers this head (its dtypes and shapes are fixed at load).
        let head_graphs = match (&device, act) {
            (Device::Cuda(b), DType::Bf16) if HeadGraphs::supports(&parts.action_head, hidden) => {
                Some(HeadGraphs::new(b.clone()))
            }
            _ => None,
        };
        Ok(OftPolicy {
            info,
            device: device.clone(),
            act,
            image_norm,
            tokenizer,
            normalizer,
            dino: parts.dino,
            siglip: parts.siglip,
            projector: parts.projector,
            proprio: parts.proprio,
            llm: parts.llm,
            action_head: parts.action_head,
            embed_graphs: match (&device, act) {
                (Device::Cuda(b), DType::Bf16) => Some(EmbedGraphs::new(b.clone(), hidden)),
                _ => None,
            },
            head_graphs,
            head_graph_off: AtomicBool::new(false),
        })
    }

    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }

    /// The token layout for an instruction (no forward).
    pub fn layout_for(&self, instruction: &str) -> Result<(Vec<i32>, TokenLayout), InferError> {
        let ids = self.tokenizer.encode(instruction)?;
        let layout =
            TokenLayout::new(self.info.num_views, self.info.patches_per_view, ids.len() - 1, self.info.action_slots());
        Ok((ids, layout))
    }

    fn check_input(&self, input: &PolicyInput<'_>) -> Result<(), InferError> {
        if input.views.len() != self.info.num_views {
            return Err(InferError::ViewCount { expected: self.info.num_views, found: input.views.len() });
        }
        for (i, v) in input.views.iter().enumerate() {
            check_view(i, v)?;
        }
        if input.proprio.len() != self.info.proprio_dim {
            return Err(InferError::ProprioLen { expected: self.info.proprio_dim, found: input.proprio.len() });
        }
        if let Some((index, &value)) = input.proprio.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(InferError::ProprioNonFinite { index, value });
        }
        Ok(())
    }

    /// The device the forward runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The activation dtype (f32 on the CPU).
    pub fn activations(&self) -> DType {
        self.act
    }

    /// Stage 1: everything before the decoder. Vision encoders always run dense. Every tensor of the result
    /// lives on the policy's device (except the u8 view images, kept on the host for the pixel gates).
    ///
    /// What a serve needs: E, the projector and proprio rows. Through the CUDA embedding graph the per-view taps
    /// (`views`, `dino_features`, `siglip_features`) are left empty, since copying them out costs the serve; the
    /// op-by-op path (the CPU) computes them on the way and keeps them. `embed_with_taps` always has them.
    pub fn embed(&self, input: &PolicyInput<'_>) -> Result<Embeddings, InferError> {
        self.embed_marked(input, &mut || {})
    }

    /// `embed`, calling `uploaded` once the views' copy to the device is queued and before the vision stage is
    /// (the serve's stage clock marks the upload stage there). Where nothing is copied (the CPU, the op-by-op
    /// path, which reads the views in place) it is called first.
    pub fn embed_marked(&self, input: &PolicyInput<'_>, uploaded: &mut dyn FnMut()) -> Result<Embeddings, InferError> {
        self.embed_inner(input, uploaded, false)
    }

    /// `embed` with every per-view tap on every path: the cropped u8 images, both backbones' pixels and
    /// features (the tests compare them across paths).
    pub fn embed_with_taps(&self, input: &PolicyInput<'_>) -> Result<Embeddings, InferError> {
        self.embed_inner(input, &mut || {}, true)
    }

    fn embed_inner(
        &self,
        input: &PolicyInput<'_>,
        uploaded: &mut dyn FnMut(),
        taps: bool,
    ) -> Result<Embeddings, InferError> {
        self.check_input(input)?;
        super::upload_trace::mark("check_input");
        if let Some(g) = self.embed_graphs.as_ref().filter(|_| self.has_embed_graph()) {
            return self.embed_graph(g, &self.embed_parts(), input, uploaded, taps);
        }
        uploaded();
        self.embed_eager(input)
    }

    fn embed_parts(&self) -> EmbedParts<'_> {
        EmbedParts {
            dino: &self.dino,
            siglip: &self.siglip,
            projector: &self.projector,
            proprio: &self.proprio,
            table: &self.llm.embed,
            image_norm: &self.image_norm,
            center_crop: self.info.center_crop.then_some(super::preprocess::CENTER_CROP_AREA),
        }
    }

    /// `embed` through the captured embedding graph (views checked, and resized when another size, on the host;
    /// the crop and everything after it in one replay).
    fn embed_graph(
        &self,
        g: &EmbedGraphs,
        parts: &EmbedParts<'_>,
        input: &PolicyInput<'_>,
        uploaded: &mut dyn FnMut(),
        taps: bool,
    ) -> Result<Embeddings, InferError> {
        let (input_ids, layout) = self.layout_for(input.instruction)?;
        super::upload_trace::mark("tokenize");
        let size = self.info.image_size;
        // Views of another size are resized here (check_input has checked them), on the host or with
        // CLEANGATE_GPU_RESIZE=1 on the GPU (uploaded as they came); the rest go as they are.
        let on_gpu = gpu_resize();
        let resized: Vec<Option<Tensor>> = (input.views.iter().enumerate())
            .map(|(i, v)| {
                (v.height != size || v.width != size)
                    .then(
                        || if on_gpu { resize_on(i, v, size, &self.device) } else { prepare_image(i, v, size, false) },
                    )
                    .transpose()
            })
            .collect::<Result<_, _>>()?;
        let bytes: Vec<ViewBytes<'_>> = (input.views.iter().zip(&resized))
            .map(|(v, r)| match r {
                None => Ok(ViewBytes::Host(v.data)),
                Some(t) if t.device().is_cuda() => Ok(ViewBytes::Device(t)),
                Some(t) => t.u8s("embed", "image").map(ViewBytes::Host),
            })
            .collect::<Result<_, _>>()?;
        let proprio = self.normalizer.proprio(input.proprio);
        super::upload_trace::mark("views+proprio");
        let stop = self.tokenizer.eos_id as i32;
        let host = EmbedInput { images: &bytes, proprio: &proprio, ids: &input_ids, stop };
        let out = g.embed(parts, &host, &layout, uploaded, taps)?;
        let views = out
            .images
            .into_iter()
            .zip(out.pixels)
            .map(|(image, (pixels_dino, pixels_siglip))| PreparedView { image, pixels_dino, pixels_siglip })
            .collect();
        Ok(Embeddings {
            e: out.e,
            layout,
            input_ids,
            views,
            dino_features: out.dino,
            siglip_features: out.siglip,
            projector_out: out.projector_out,
            proprio_token: out.proprio_token,
            // Kept for the pixel term where the resize ran on the host; a GPU resize stays on the GPU.
            host_resized: resized.into_iter().map(|r| r.filter(|t| t.device().is_cpu())).collect(),
            served: None,
        })
    }

    /// `embed` op by op through the tensor API (the CPU reference; f32 on CUDA; `CLEANGATE_EAGER=1`).
    pub fn embed_eager(&self, input: &PolicyInput<'_>) -> Result<Embeddings, InferError> {
        self.check_input(input)?;
        let (input_ids, layout) = self.layout_for(input.instruction)?;
        let size = self.info.image_size;
        let dev = &self.device;
        let mut views = Vec::with_capacity(input.views.len());
        let (mut dino_features, mut siglip_features, mut fused) = (Vec::new(), Vec::new(), Vec::new());
        for (i, v) in input.views.iter().enumerate() {
            let pv = prepare_view_on(i, v, size, self.info.center_crop, &self.image_norm, dev, self.act)?;
            let d = self.dino.forward(&pv.pixels_dino)?; // (256, Dd)
            let s = self.siglip.forward(&pv.pixels_siglip)?; // (256, Ds)
            fused.push(concat_cols(&[&d, &s])?); // (256, Dd+Ds): DINOv2 channels first
            dino_features.push(d);
            siglip_features.push(s);
            views.push(pv);
        }
        let fused = concat_rows(&fused.iter().collect::<Vec<_>>())?; // (512, Dd+Ds): primary first
        let projector_out = self.projector.forward(&fused)?; // (512, H)
        let p = self.normalizer.proprio(input.proprio);
        let p = Tensor::from_f32(&[1, p.len()], p)?;
        let p = if dev.is_cpu() { p } else { cast(&p.to_device(dev)?, self.act)? };
        let proprio_token = self.proprio.forward(&p)?; // (1, H)

        let text = self.llm.embed_ids_as(&input_ids, self.act)?; // (1+N, H)
        let stop = self.llm.embed_ids_as(&[self.tokenizer.eos_id as i32], self.act)?; // (1, H)
        let h = self.info.hidden;
        let n_text = text.dims()[0];
        let n_vis = projector_out.dims()[0];
        // E: zero rows (the action slots stay zero), then each block copied into place.
        let mut e = Tensor::zeros(&[layout.len, h], self.act, dev)?;
        let mut r = 0;
        copy_block(&mut e, (r, 0), &text, (0, 0), (1, h))?; // BOS
        r += 1;
        copy_block(&mut e, (r, 0), &projector_out, (0, 0), (n_vis, h))?;
        r += n_vis;
        copy_block(&mut e, (r, 0), &proprio_token, (0, 0), (1, h))?;
        r += 1;
        copy_block(&mut e, (r, 0), &text, (1, 0), (n_text - 1, h))?; // prompt tokens (N)
        r += n_text - 1 + layout.action_slots.len(); // zero-embedded action slots
        if r + 1 != layout.len {
            return Err(InferError::Plan {
                message: format!("embedding rows {} do not fill the layout's {}", r + 1, layout.len),
            });
        }
        copy_block(&mut e, (r, 0), &stop, (0, 0), (1, h))?;
        Ok(Embeddings {
            e,
            layout,
            input_ids,
            views,
            dino_features,
            siglip_features,
            projector_out,
            proprio_token,
            host_resized: Vec::new(),
            served: None,
        })
    }

    /// For a reuse serve whose vision stage is queued: the copy of its KV base into the decoder's staging
    /// buffer, queued now to run beside it after `before`, a serve-stream mark taken before the vision stage
    /// (`Llama::prestage`; on CUDA unless `CLEANGATE_PRESTAGE=0`). Whether it was queued.
    pub fn prestage_kv(&self, base: &KvBase, before: &StreamMark) -> Result<bool, InferError> {
        self.llm.prestage(base, before)
    }

    /// The last serve's decoder launch marks (`LlmGraphs::take_launch_waits`): for `StageClock::decoder_wait`.
    pub fn take_decoder_launch_waits(&self) -> Vec<super::gpu_llm::LaunchWait> {
        self.llm.take_launch_waits()
    }

    /// Stage 2: the decoder over the rows of `plan` (dense = `LlmPlan::dense(L)`).
    pub fn llm(&self, emb: &Embeddings, plan: &LlmPlan, base: Option<&KvBase>) -> Result<LlmOutput, InferError> {
        self.llm.forward(&emb.e, plan, base)
    }

    /// Stage 2 with the deletion's skipped set chosen while the layers before the skip layer run
    /// (`Llama::forward_deferred`): `plan` has the final shape with placeholder positions, `skipped()` the real
    /// ones.
    pub fn llm_deferred(
        &self,
        emb: &Embeddings,
        plan: &LlmPlan,
        skipped: impl FnOnce() -> Result<Vec<i32>, InferError>,
    ) -> Result<LlmOutput, InferError> {
        self.llm.forward_deferred(&emb.e, plan, skipped)
    }

    /// Stage 2 on the stream of `role` (the refresh pass runs on `StreamRole::Refresh`, after `emb.served`, or
    /// when that is unset after the serve stream's work so far: it reads embeddings the serve stream wrote; on
    /// the CPU the role changes nothing).
    pub fn llm_on(
        &self,
        emb: &Embeddings,
        plan: &LlmPlan,
        base: Option<&KvBase>,
        role: StreamRole,
    ) -> Result<LlmOutput, InferError> {
        self.llm.forward_on(&emb.e, plan, base, role, emb.served.as_ref())
    }

    /// The op-by-op decoder (the tensor API), for comparisons against the graph-captured CUDA decoder.
    pub fn llm_eager(&self, emb: &Embeddings, plan: &LlmPlan, base: Option<&KvBase>) -> Result<LlmOutput, InferError> {
        self.llm.forward_eager(&emb.e, plan, base)
    }

    /// The embedding graph's two ViTs as one padded pair (`on`; `gpu_vit_pair`) or as two forked branches,
    /// from the next serve on (an A/B switch for benchmarks and tests; the default is `CLEANGATE_VISION_PAIRED`).
    /// False where this policy has no embedding graph (the CPU, f32).
    pub fn set_paired_vision(&self, on: bool) -> bool {
        self.embed_graphs.as_ref().map(|g| g.set_paired(on)).is_some()
    }

    /// Whether the last embedding replay ran the padded pair (false where it could not be made: stderr says why).
    pub fn paired_vision_in_use(&self) -> bool {
        self.embed_graphs.as_ref().is_some_and(|g| g.pair_in_use())
    }

    /// Whether embeddings come from the captured CUDA graph (bf16 on CUDA, unless `CLEANGATE_EAGER=1`).
    pub fn has_embed_graph(&self) -> bool {
        self.embed_graphs.as_ref().is_some_and(|g| g.supports(&self.embed_parts())) && !super::llama::eager_forced()
    }

    /// Chooses the ViT branches' cuBLASLt algorithms by timing the whole embedding stage on `input`
    /// (`cleangate_kernels::algo_search`: one GEMM shape at a time, each candidate the median vision stage of `runs`
    /// synchronised embeds, by the serve's stage clock, after one untimed embed that captures the graph; a pick must
    /// beat the current one by 0.5 %). Leaves the picks in place; after an error, the heuristic's. None where this policy has no embedding
    /// graph. Seconds of work.
    pub fn tune_vision_gemms(
        &self,
        input: &PolicyInput<'_>,
        runs: usize,
    ) -> Result<Option<(Vec<super::gpu_vision::VisionGemm>, TuneReport)>, InferError> {
        let Some(g) = self.embed_graphs.as_ref().filter(|_| self.has_embed_graph()) else { return Ok(None) };
        self.embed(input)?; // plans every shape
        let gemms = g.vision_gemms(&self.embed_parts(), input.views.len());
        let counts = gemms.iter().map(|v| g.candidates(v)).collect::<Result<Vec<_>, _>>()?;
        let mut measure = || -> Result<f64, InferError> {
            self.embed(input)?; // captures with the current picks
            let mut t = Vec::with_capacity(runs.max(1));
            for _ in 0..runs.max(1) {
                self.device.synchronize()?;
                // The serve's own vision stage (GPU time from the views' copy queued to the embeddings done), not the
                // host's wall time around `embed`: that also held the host's checks and the pageable copy of the
                // views (0.05–0.2 ms that vary from run to run on these hosts, against the 0.5 % margin's ≈ 12 µs),
                // and in session 33 two processes of one binary left with vision stages 0.1 ms apart (s33c).
                let mut clock = super::stage_clock::StageClock::start(&self.device);
                self.embed_marked(input, &mut || clock.uploaded())?;
                clock.embedded();
                clock.decoded(); // no decoder here: the last two marks only close the clock, which reads all four
                self.device.synchronize()?;
                t.push(clock.finish().vision.as_secs_f64() * 1e3);
            }
            t.sort_by(|a, b| a.total_cmp(b));
            Ok(t[t.len() / 2])
        };
        let mut set = |i: usize, r: usize| -> Result<(), InferError> { Ok(g.choose(&gemms[i], r)?) };
        match coordinate_descent(&counts, 0.005, 1, &mut set, &mut measure) {
            Ok(report) => Ok(Some((gemms, report))),
            Err(e) => {
                // A search cut short leaves no half-chosen set behind: the heuristic's picks again.
                for v in &gemms {
                    let _ = g.choose(v, 0);
                }
                Err(e)
            }
        }
    }

    /// Sets the ViT branches' GEMMs of `gemms` to candidate `picks[i]` (0: the heuristic's first), as
    /// `tune_vision_gemms` found; the embedding graph is captured again at the next serve.
    pub fn set_vision_gemm_picks(
        &self,
        gemms: &[super::gpu_vision::VisionGemm],
        picks: &[usize],
    ) -> Result<(), InferError> {
        if let Some(g) = &self.embed_graphs {
            for (v, &r) in gemms.iter().zip(picks) {
                g.choose(v, r)?;
            }
        }
        Ok(())
    }

    /// The captured CUDA decoder the serves run on (bf16 on a GPU), for the in-graph choice of its GEMM algorithms
    /// (`engine::decoder_tune`); None on the CPU, in f32, or with `CLEANGATE_EAGER=1`.
    pub fn decoder_graphs(&self) -> Option<&super::gpu_llm::LlmGraphs> {
        self.llm.graphs().filter(|_| self.act == DType::Bf16)
    }

    /// CUDA graphs captured so far (decoder and embedding stage; 0 on the CPU).
    pub fn graph_captures(&self) -> usize {
        self.llm.graph_captures()
            + self.embed_graphs.as_ref().map_or(0, |g| g.captures())
            + self.head_graphs.as_ref().map_or(0, |g| g.captures())
    }

    /// Stage 3: the action head on the head rows (chunk·A, H) → normalised actions (chunk·A), chunk-major.
    pub fn head(&self, rows: &Tensor) -> Result<Vec<f32>, InferError> {
        Ok(self.action_head.forward(rows)?.to_vec_f32()?)
    }

    /// Stage 3 on the decoder output's rows at positions `range` (the layout's head rows): on CUDA in bf16 the
    /// captured head graph (`gpu_head`; the same bits as `head`), else `head(out.rows_at(range))`.
    pub fn head_of(&self, out: &LlmOutput, range: std::ops::Range<usize>) -> Result<Vec<f32>, InferError> {
        if let Some(g) = self.head_graph_for(out) {
            return g.forward(&self.action_head, &out.hidden, &out.row_indices(range)?);
        }
        self.head(&out.rows_at(range)?)
    }

    /// The head graph, where it serves `out` (bf16 rows, not switched off by the environment or the warm-up check).
    fn head_graph_for(&self, out: &LlmOutput) -> Option<&HeadGraphs> {
        self.head_graph_on().filter(|_| out.hidden.dtype() == DType::Bf16)
    }

    /// The head graph unless there is none (CPU, f32) or it is switched off (environment, warm-up check).
    fn head_graph_on(&self) -> Option<&HeadGraphs> {
        let on = head_graph_enabled() && !super::llama::eager_forced() && !self.head_graph_off.load(Ordering::Relaxed);
        self.head_graphs.as_ref().filter(|_| on)
    }

    /// The warm-up check of the captured head: one dense forward of `input`, then its head rows through the graph
    /// and op by op (the same kernels and GEMM plans: the same bits by construction, held to a bf16 rounding
    /// here). Where they disagree the graph is switched off for this policy and the message says so; the serves
    /// go on op by op (≈ 0.4 ms slower a dense serve on an H200). `None`: nothing to check (CPU, f32) or they agree.
    pub fn check_head_graph(&self, input: &PolicyInput<'_>) -> Result<Option<String>, InferError> {
        if self.head_graph_on().is_none() {
            return Ok(None); // no forward where there is no graph to check (the CPU's warm-up stays one forward)
        }
        let emb = self.embed(input)?;
        // The serve's plan (head rows only past the last attention), so the check captures no graph of its own.
        let out = self.llm(&emb, &LlmPlan::for_head(&emb.layout), None)?;
        let Some(g) = self.head_graph_for(&out) else { return Ok(None) };
        let range = emb.layout.head_rows.clone();
        let fast = g.forward(&self.action_head, &out.hidden, &out.row_indices(range.clone())?)?;
        let slow = self.head(&out.rows_at(range)?)?;
        let Some(why) = head_disagreement(&fast, &slow) else { return Ok(None) };
        self.head_graph_off.store(true, Ordering::Relaxed);
        Ok(Some(format!(
            "the captured action head disagrees with the op-by-op head on the warm-up forward ({why}); \
             serving with the op-by-op head (about 0.4 ms slower a serve). Please report this with the GPU, \
             driver and CUDA versions"
        )))
    }

    /// Un-normalises actions with the policy's statistics (gripper passes through).
    pub fn unnormalize(&self, normalized: &[f32]) -> Vec<f32> {
        self.normalizer.unnormalize_actions(normalized)
    }

    /// One dense query.
    pub fn infer(&self, input: &PolicyInput<'_>) -> Result<PolicyOutput, InferError> {
        let t0 = Instant::now();
        let emb = self.embed(input)?;
        self.device.synchronize()?; // the stage clocks read finished work (no-op on the CPU)
        let t1 = Instant::now();
        let out = self.llm(&emb, &LlmPlan::for_head(&emb.layout), None)?;
        self.device.synchronize()?;
        let t2 = Instant::now();
        let normalized_actions = self.head_of(&out, emb.layout.head_rows.clone())?;
        let actions = self.unnormalize(&normalized_actions);
        let t3 = Instant::now();
        Ok(PolicyOutput {
            actions,
            normalized_actions,
            prompt_tokens: emb.layout.prompt_tokens(),
            input_ids: emb.input_ids,
            timings: StageTimings { upload: Duration::ZERO, vision: t1 - t0, llm: t2 - t1, head: t3 - t2 },
        })
    }
}

/// Why two head outputs (normalised actions) are not the same computation, or `None`: a length or non-finite
/// pattern mismatch, or a relative L2 distance above 1e-2 (a few bf16 roundings of the head's f32 outputs;
/// a broken capture or stale workspace is off by O(1)).
fn head_disagreement(fast: &[f32], slow: &[f32]) -> Option<String> {
    if fast.len() != slow.len() {
        return Some(format!("{} actions against {}", fast.len(), slow.len()));
    }
    if let Some(i) = (0..fast.len()).find(|&i| fast[i].is_finite() != slow[i].is_finite()) {
        return Some(format!("action {i} is {} against {}", fast[i], slow[i]));
    }
    let (mut d2, mut r2) = (0.0f64, 0.0f64);
    for (&a, &b) in fast.iter().zip(slow).filter(|(a, _)| a.is_finite()) {
        d2 += f64::from(a - b).powi(2);
        r2 += f64::from(b).powi(2);
    }
    let rel = (d2 / r2.max(1e-30)).sqrt();
    (rel > 1e-2 && d2 > 1e-12).then(|| format!("relative L2 distance {rel:.3e}"))
}

#[cfg(test)]
mod head_check_tests {
    use super::head_disagreement;

    #[test]
    fn equal_and_rounded_heads_agree_and_broken_ones_do_not() {
        let slow = [0.5f32, -0.25, 1.0, 0.0];
        assert_eq!(head_disagreement(&slow, &slow), None);
        let rounded = [0.5f32 * (1.0 + 2e-3), -0.25, 1.0 - 4e-3, 0.0];
        assert_eq!(head_disagreement(&rounded, &slow), None);
        assert!(head_disagreement(&[0.5, -0.25, 1.0], &slow).unwrap().contains("3 actions against 4"));
        assert!(head_disagreement(&[0.5, f32::NAN, 1.0, 0.0], &slow).unwrap().contains("action 1"));
        assert!(head_disagreement(&[0.0, 0.0, 0.0, 0.0], &slow).unwrap().contains("relative L2"));
        assert_eq!(head_disagreement(&[0.0; 4], &[0.0; 4]), None, "all-zero outputs agree");
    }
}
