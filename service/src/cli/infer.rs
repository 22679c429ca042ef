//! `cleangate infer`: one query from PNG files on the CPU reference or a GPU (`--device`); prints JSON with `actions`
//! (chunk × dim, un-normalised), `normalized_actions`, `input_ids` and `prompt_tokens`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use cleangate_kernels::{DType, Device, DeviceRequest};
use cleangate_service::model::{LoadOptions, LoadPhase, ModelSource, OftPolicy, PolicyInput, ViewRef, WeightDType};

#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint directory or `synthetic:NAME`.
    #[arg(long)]
    pub model: String,
    /// PNG views (RGB8 or RGBA8), primary first, then wrist.
    #[arg(long = "view", required = true)]
    pub views: Vec<PathBuf>,
    /// Raw proprio, comma separated.
    #[arg(long, allow_hyphen_values = true)]
    pub proprio: String,
    #[arg(long)]
    pub instruction: String,
    /// Apply the 0.9-area centre crop (default for OFT checkpoints).
    #[arg(long, conflicts_with = "no_center_crop")]
    pub center_crop: bool,
    /// Skip the centre crop.
    #[arg(long)]
    pub no_center_crop: bool,
    /// Precision: on the CPU how weights are kept (f32 or bf16; activations are f32); on CUDA the weight and
    /// activation dtype (bf16: bf16 GEMMs with f32 accumulation; f32: true f32 GEMMs).
    #[arg(long, default_value = "bf16")]
    pub dtype: WeightDType,
    /// auto, cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceRequest,
    /// Dataset statistics key for un-normalisation.
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// Chunk length override.
    #[arg(long)]
    pub chunk_len: Option<usize>,
}

/// Reads a PNG as (height, width, RGB bytes); RGBA drops alpha; anything else is an error.
pub fn read_png_rgb(path: &Path) -> anyhow::Result<(usize, usize, Vec<u8>)> {
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(f));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec.read_info().with_context(|| format!("{}: not a readable PNG", path.display()))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).with_context(|| format!("{}: decoding", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let data = &buf[..info.buffer_size()];
    let rgb = match (info.color_type, info.bit_depth) {
        (png::ColorType::Rgb, png::BitDepth::Eight) => data.to_vec(),
        (png::ColorType::Rgba, png::BitDepth::Eight) => data.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        (c, d) => bail!("{}: PNG is {c:?} {d:?}; only 8-bit RGB or RGBA is supported", path.display()),
    };
    Ok((h, w, rgb))
}

fn parse_proprio(s: &str) -> anyhow::Result<Vec<f32>> {
    s.split(',').map(|x| x.trim().parse::<f32>().with_context(|| format!("--proprio: `{x}` is not a number"))).collect()
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let device = match args.device {
        DeviceRequest::Cpu => Device::Cpu,
        req => match Device::open(req) {
            Err(e) => bail!("--device cuda: {e}"),
            Ok(o) => {
                if let Some(reason) = o.fallback_reason {
                    eprintln!("note: CUDA unavailable ({reason}); running on the CPU reference");
                }
                o.device
            }
        },
    };
    let proprio = parse_proprio(&args.proprio)?;
    let views: Vec<(usize, usize, Vec<u8>)> =
        args.views.iter().map(|p| read_png_rgb(p)).collect::<anyhow::Result<_>>()?;
    let opts = LoadOptions {
        dtype: args.dtype,
        center_crop: if args.center_crop {
            Some(true)
        } else if args.no_center_crop {
            Some(false)
        } else {
            None
        },
        unnorm_key: args.unnorm_key.clone(),
        chunk_len: args.chunk_len,
        cuda_dtype: cuda_dtype(args.dtype),
        device,
    };
    let src = ModelSource::parse(&args.model);
    let mut last_pct = u64::MAX;
    let policy = OftPolicy::load(&src, &opts, &mut |p| {
        // Progress only for loads worth watching (the 7B checkpoint is ~15 GB).
        if p.phase == LoadPhase::Tensors && p.total >= 100_000_000 {
            let pct = p.done * 100 / p.total;
            if pct / 10 != last_pct / 10 {
                eprintln!("loading {src}: {pct:>3}% of {:.2} GB", p.total as f64 / 1e9);
                last_pct = pct;
            }
        }
    })
    .with_context(|| format!("loading {src}"))?;
    let refs: Vec<ViewRef<'_>> = views.iter().map(|(h, w, d)| ViewRef { height: *h, width: *w, data: d }).collect();
    let out = policy.infer(&PolicyInput { views: &refs, proprio: &proprio, instruction: &args.instruction })?;
    let info = policy.info();
    let chunked = |v: &[f32]| -> Vec<Vec<f32>> { v.chunks(info.action_dim).map(|c| c.to_vec()).collect() };
    let json = serde_json::json!({
        "model": info.name,
        "device": info.device,
        "activations": info.activations.name(),
        "unnorm_key": info.unnorm_key,
        "center_crop": info.center_crop,
        "actions": chunked(&out.actions),
        "normalized_actions": chunked(&out.normalized_actions),
        "input_ids": out.input_ids,
        "prompt_tokens": out.prompt_tokens,
        "timings_ms": {
            "vision": out.timings.vision.as_secs_f64() * 1e3,
            "llm": out.timings.llm.as_secs_f64() * 1e3,
            "head": out.timings.head.as_secs_f64() * 1e3,
        },
    });
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(())
}

/// The CUDA activation dtype `--dtype` stands for.
pub fn cuda_dtype(d: WeightDType) -> DType {
    match d {
        WeightDType::F32 => DType::F32,
        WeightDType::Bf16 => DType::Bf16,
    }
}
