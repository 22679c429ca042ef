//! `cleangate inspect <dir|synthetic:NAME>`: the architecture, parameter counts per part and the token
//! layout for a sample instruction. Reads metadata and shapes only: no weights are loaded or allocated.

use anyhow::Context;
use cleangate_service::model::arch::{count_params, Arch, VitArch};
use cleangate_service::model::checkpoint::CheckpointDir;
use cleangate_service::model::config::{choose_unnorm_key, chunk_len_for_key};
use cleangate_service::model::synthetic::preset;
use cleangate_service::model::tokenizer::{synthetic_tokenizer_json, PromptTokenizer};
use cleangate_service::model::{ModelSource, TokenLayout};

#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint directory or `synthetic:NAME` (oft-7b, oft-tiny).
    pub model: String,
    /// Instruction used to show the token layout.
    #[arg(long, default_value = "pick up the black bowl between the plate and the ramekin and place it on the plate")]
    pub instruction: String,
    /// Dataset statistics key (for the chunk length); default: the only one, else the first.
    #[arg(long)]
    pub unnorm_key: Option<String>,
}

fn millions(n: usize) -> String {
    if n >= 1_000_000_000 {
        format!("{:>10.3} B", n as f64 / 1e9)
    } else if n >= 1_000_000 {
        format!("{:>10.1} M", n as f64 / 1e6)
    } else {
        format!("{:>10.1} K", n as f64 / 1e3)
    }
}

fn vit_line(v: &VitArch) -> String {
    let s = &v.spec;
    format!(
        "{:?}: embed {} heads {} mlp {} depth {} (runs blocks 0..={}, tap after block {}), prefix {}, layerscale {}, patch {}, img {}, {} patches{}",
        s.name,
        s.embed_dim,
        s.num_heads,
        s.mlp_hidden,
        v.depth,
        v.depth.saturating_sub(2),
        v.depth.saturating_sub(2),
        s.num_prefix_tokens,
        s.layerscale,
        s.patch_size,
        s.img_size,
        v.patches(),
        if v.has_attn_pool { ", MAP head (unused)" } else { "" }
    )
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let src = ModelSource::parse(&args.model);
    let (arch, tok, keys): (Arch, PromptTokenizer, Vec<String>) = match &src {
        ModelSource::Dir(dir) => {
            let ck = CheckpointDir::open(dir).with_context(|| format!("reading {}", dir.display()))?;
            let key = choose_unnorm_key(&ck.stats, args.unnorm_key.as_deref(), &ck.stats_file)
                .or_else(|_| ck.stats.keys().next().cloned().context("dataset_statistics.json is empty"))?;
            let mut keys: Vec<String> = ck.stats.keys().filter(|k| **k != key).cloned().collect();
            keys.insert(0, key);
            (ck.arch.clone(), ck.tokenizer, keys)
        }
        ModelSource::Synthetic(name) => {
            let p = preset(name)?;
            let tok = PromptTokenizer::from_json(&synthetic_tokenizer_json(), p.arch.llm.bos_id, p.arch.llm.eos_id)?;
            (p.arch, tok, p.stats.keys().cloned().collect())
        }
    };
    let c = count_params(&arch);
    let l = &arch.llm;
    println!("model: {src}");
    println!("architecture: OpenVLA-OFT (DINOv2 ⊕ SigLIP → fused GELU MLP projector → Llama, bidirectional) + MLPResNet L1 head");
    println!("  {}", vit_line(&arch.dino));
    println!("  {}", vit_line(&arch.siglip));
    println!("  projector: {} → {} GELU → {} GELU → {}", arch.vision_dim(), arch.projector_mid, l.hidden, l.hidden);
    println!(
        "  llm: hidden {} layers {} heads {} kv_heads {} head_dim {} intermediate {} vocab {} rms_eps {:e} rope_theta {}{}",
        l.hidden,
        l.layers,
        l.heads,
        l.kv_heads,
        l.head_dim(),
        l.intermediate,
        l.vocab,
        l.rms_eps,
        l.rope_theta,
        if l.has_lm_head { ", lm_head (unused)" } else { "" }
    );
    println!(
        "  action head: MLPResNet in {}·{} = {} → {} ({} blocks) → {}",
        arch.head.input_rows,
        l.hidden,
        arch.head.input_rows * l.hidden,
        arch.head.hidden,
        arch.head.blocks,
        arch.head.action_dim
    );
    println!("  proprio projector: {} → {} GELU → {}", arch.proprio_dim, l.hidden, l.hidden);
    println!("parameters:");
    println!("  DINOv2              {}", millions(c.dino));
    println!("  SigLIP              {}", millions(c.siglip));
    println!("  projector           {}", millions(c.projector));
    println!("  LLM                 {}", millions(c.llm));
    println!("  VLA total           {}   ({:.1} GB in bf16)", millions(c.vla()), c.vla() as f64 * 2.0 / 1e9);
    println!("  action head         {}", millions(c.action_head));
    println!("  proprio projector   {}", millions(c.proprio));
    println!("  all                 {}   (kept by the forward: {})", millions(c.total()), millions(c.used).trim());
    let key = keys.first().cloned().unwrap_or_default();
    let chunk = chunk_len_for_key(&key).unwrap_or(8);
    println!("statistics: {keys:?} (chunk length {chunk} from `{key}`)");
    let ids = tok.encode(&args.instruction)?;
    let layout = TokenLayout::new(2, arch.dino.patches(), ids.len() - 1, chunk * arch.head.action_dim);
    println!("token layout for {:?} (N = {}):", args.instruction, layout.prompt_tokens());
    print!("{}", layout.describe());
    println!("  input_ids {ids:?}");
    Ok(())
}
