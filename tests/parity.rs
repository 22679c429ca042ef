//! Parity of the CPU forward against the PyTorch fixture (tests/fixtures/oft_tiny, made by
//! tests/fixtures/make_oft_fixture.py), and the loader's error paths on broken copies of it.
//!
//! Every tap and the actions must match to ≤ 1e-4 relative L2 with f32 weights (the fixture's expected
//! outputs are f32 computations on the bf16-rounded weights). Regenerate the fixture with
//! `python tests/fixtures/make_oft_fixture.py` (see tests/fixtures/README.md).

use std::path::{Path, PathBuf};

use cleangate_service::model::{
    InferError, LlmPlan, LoadError, LoadOptions, ModelSource, OftPolicy, PolicyInput, ViewRef, WeightDType,
};
use safetensors::{Dtype, SafeTensors};

const TOL: f64 = 1e-4;

/// The fixtures folder: `CLEANGATE_FIXTURES` when set (a GPU machine running a binary built elsewhere),
/// else the source tree's.
fn fixtures() -> PathBuf {
    match std::env::var_os("CLEANGATE_FIXTURES") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures"),
    }
}

fn fixture_dir() -> PathBuf {
    fixtures().join("oft_tiny")
}

#[derive(serde::Deserialize)]
struct Case {
    instruction: String,
    input_ids: Vec<i32>,
    prompt_tokens: usize,
    unnorm_key: String,
    view_pngs: Vec<String>,
    proprio: Vec<f32>,
    center_crop: bool,
}

fn cases() -> Vec<Case> {
    let text = std::fs::read_to_string(fixtures().join("oft_tiny_cases.json")).expect("oft_tiny_cases.json");
    serde_json::from_str(&text).expect("cases JSON")
}

struct Expected {
    bytes: Vec<u8>,
}

impl Expected {
    fn open() -> Expected {
        Expected { bytes: std::fs::read(fixtures().join("oft_tiny_expected.safetensors")).expect("expected file") }
    }
    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("expected safetensors")
    }
    fn f32(&self, key: &str) -> (Vec<usize>, Vec<f32>) {
        let st = self.st();
        let v = st.tensor(key).unwrap_or_else(|e| panic!("{key}: {e}"));
        assert_eq!(v.dtype(), Dtype::F32, "{key}");
        let d = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        (v.shape().to_vec(), d)
    }
    fn u8(&self, key: &str) -> (Vec<usize>, Vec<u8>) {
        let st = self.st();
        let v = st.tensor(key).unwrap_or_else(|e| panic!("{key}: {e}"));
        assert_eq!(v.dtype(), Dtype::U8, "{key}");
        (v.shape().to_vec(), v.data().to_vec())
    }
}

fn rel_l2(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "length");
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (g, w) in got.iter().zip(want) {
        num += (*g as f64 - *w as f64).powi(2);
        den += (*w as f64).powi(2);
    }
    num.sqrt() / den.sqrt().max(1e-30)
}

fn load(key: &str, center_crop: bool) -> OftPolicy {
    let opts = LoadOptions {
        dtype: WeightDType::F32,
        center_crop: Some(center_crop),
        unnorm_key: Some(key.into()),
        chunk_len: None,
        ..LoadOptions::default()
    };
    OftPolicy::load(&ModelSource::Dir(fixture_dir()), &opts, &mut |_| {}).expect("load fixture")
}

/// Runs every case through the stages and checks each tap. Prints the max rel L2 per tap.
#[test]
fn parity_all_taps_and_actions_f32() {
    check_all_taps("cpu f32", TOL, &|c| load(&c.unnorm_key, c.center_crop));
}

/// `CLEANGATE_CUDA_TESTS=1`: the CUDA device, else None (the test is skipped with a note).
fn cuda_device(test: &str) -> Option<cleangate_kernels::Device> {
    if !std::env::var("CLEANGATE_CUDA_TESTS").is_ok_and(|v| v == "1") {
        eprintln!("note: {test} skipped (set CLEANGATE_CUDA_TESTS=1 on a machine with a GPU)");
        return None;
    }
    Some(cleangate_kernels::Device::cuda(0).unwrap_or_else(|e| panic!("CLEANGATE_CUDA_TESTS=1 but no GPU: {e}")))
}

fn load_cuda(c: &Case, dev: &cleangate_kernels::Device, act: cleangate_kernels::DType) -> OftPolicy {
    let opts = LoadOptions {
        dtype: WeightDType::F32,
        center_crop: Some(c.center_crop),
        unnorm_key: Some(c.unnorm_key.clone()),
        device: dev.clone(),
        cuda_dtype: act,
        ..LoadOptions::default()
    };
    let p = OftPolicy::load(&ModelSource::Dir(fixture_dir()), &opts, &mut |_| {}).expect("load fixture on CUDA");
    assert!(p.info().device.starts_with("cuda"), "policy device {}", p.info().device);
    p
}

/// The fixture on CUDA with f32 activations and weights (true f32 GEMMs): ≤ 1e-4 rel L2 at every tap.
#[test]
fn parity_cuda_f32() {
    let Some(dev) = cuda_device("parity_cuda_f32") else { return };
    check_all_taps("cuda f32", TOL, &|c| load_cuda(c, &dev, cleangate_kernels::DType::F32));
}

/// The fixture on CUDA in bf16 (weights and activations): ≤ 3e-2 rel L2 at every tap.
#[test]
fn parity_cuda_bf16() {
    let Some(dev) = cuda_device("parity_cuda_bf16") else { return };
    check_all_taps("cuda bf16", 3e-2, &|c| load_cuda(c, &dev, cleangate_kernels::DType::Bf16));
}

fn check_all_taps(label: &str, tol: f64, load: &dyn Fn(&Case) -> OftPolicy) {
    let exp = Expected::open();
    let cases = cases();
    assert!(cases.len() >= 3);
    let mut worst: Vec<(&str, f64)> = Vec::new();
    let mut note = |name: &'static str, e: f64| match worst.iter_mut().find(|w| w.0 == name) {
        Some(w) => w.1 = w.1.max(e),
        None => worst.push((name, e)),
    };
    for (i, c) in cases.iter().enumerate() {
        let policy = load(c);
        let on_cpu = policy.info().device == "cpu";
        let (vshape, views) = exp.u8(&format!("case{i}.views"));
        let (h, w) = (vshape[1], vshape[2]);
        let n = h * w * 3;
        let refs: Vec<ViewRef<'_>> =
            (0..vshape[0]).map(|v| ViewRef { height: h, width: w, data: &views[v * n..(v + 1) * n] }).collect();
        let (_, proprio) = exp.f32(&format!("case{i}.proprio"));
        assert_eq!(proprio, c.proprio, "case{i}: proprio in JSON and safetensors");
        let input = PolicyInput { views: &refs, proprio: &proprio, instruction: &c.instruction };

        let emb = policy.embed_with_taps(&input).expect("embed");
        assert_eq!(emb.input_ids, c.input_ids, "case{i}: input_ids");
        assert_eq!(emb.layout.prompt_tokens(), c.prompt_tokens, "case{i}: N");

        let (_, cropped) = exp.u8(&format!("case{i}.views_cropped"));
        for (v, pv) in emb.views.iter().enumerate() {
            // On CUDA the embedding graph crops on the GPU: compare its bytes, copied back.
            let got = pv.image.to_vec_u8().expect("view image to host");
            let want = &cropped[v * n..(v + 1) * n];
            let diff = got.iter().zip(want).filter(|(a, b)| a != b).count();
            assert_eq!(diff, 0, "case{i} view {v}: {diff} cropped bytes differ");
        }
        let per_view = |name: &str, f: &dyn Fn(usize) -> Vec<f32>| {
            let (_, want) = exp.f32(&format!("case{i}.{name}"));
            let got: Vec<f32> = (0..emb.views.len()).flat_map(f).collect();
            rel_l2(&got, &want)
        };
        let tv = |t: &cleangate_kernels::Tensor| t.to_vec_f32().expect("host");
        note("pixels_dino", per_view("pixels_dino", &|v| tv(&emb.views[v].pixels_dino)));
        note("pixels_siglip", per_view("pixels_siglip", &|v| tv(&emb.views[v].pixels_siglip)));
        note("dino_features", per_view("dino_features", &|v| tv(&emb.dino_features[v])));
        note("siglip_features", per_view("siglip_features", &|v| tv(&emb.siglip_features[v])));
        let whole = |name: &str, got: &[f32]| {
            let (shape, want) = exp.f32(&format!("case{i}.{name}"));
            assert_eq!(shape.iter().product::<usize>(), got.len(), "case{i}.{name}: size");
            rel_l2(got, &want)
        };
        note("projector_out", whole("projector_out", &tv(&emb.projector_out)));
        note("proprio_token", whole("proprio_token", &tv(&emb.proprio_token)));
        note("input_embeddings", whole("input_embeddings", &tv(&emb.e)));

        // The serve's plan: past the last layer's attention only the head rows (`LlmPlan::outputs`).
        let out = policy.llm(&emb, &LlmPlan::for_head(&emb.layout), None).expect("llm");
        let rows = out.rows_at(emb.layout.head_rows.clone()).expect("head rows");
        note("final_hidden", whole("final_hidden", &tv(&rows)));
        let na = policy.head(&rows).expect("head");
        note("normalized_actions", whole("normalized_actions", &na));
        note("actions", whole("actions", &policy.unnormalize(&na)));

        // The one-call API gives the same numbers as the stages.
        let full = policy.infer(&input).expect("infer");
        if on_cpu {
            assert_eq!(full.normalized_actions, na, "case{i}: infer vs stages");
        } else {
            let d = rel_l2(&full.normalized_actions, &na);
            assert!(d <= 1e-5, "case{i}: infer vs stages differ by rel L2 {d:.3e}");
        }
        assert_eq!(full.input_ids, c.input_ids);
        assert_eq!(full.prompt_tokens, c.prompt_tokens);
    }
    for (name, e) in &worst {
        println!("parity [{label}] max rel L2 {name:<20} {e:.3e}");
    }
    for (name, e) in &worst {
        assert!(*e <= tol, "[{label}] {name}: rel L2 {e:.3e} > {tol:e}");
    }
}

/// bf16 weights give the same numbers as f32 weights (both widen the same bf16 values).
#[test]
fn parity_bf16_weights_match_f32() {
    let c = &cases()[0];
    let exp = Expected::open();
    let (vshape, views) = exp.u8("case0.views");
    let n = vshape[1] * vshape[2] * 3;
    let refs: Vec<ViewRef<'_>> =
        (0..2).map(|v| ViewRef { height: vshape[1], width: vshape[2], data: &views[v * n..(v + 1) * n] }).collect();
    let input = PolicyInput { views: &refs, proprio: &c.proprio, instruction: &c.instruction };
    let f = load(&c.unnorm_key, c.center_crop).infer(&input).expect("f32");
    let opts = LoadOptions {
        dtype: WeightDType::Bf16,
        center_crop: Some(c.center_crop),
        unnorm_key: Some(c.unnorm_key.clone()),
        chunk_len: None,
        ..LoadOptions::default()
    };
    let b = OftPolicy::load(&ModelSource::Dir(fixture_dir()), &opts, &mut |_| {})
        .expect("bf16")
        .infer(&input)
        .expect("bf16");
    assert!(rel_l2(&b.actions, &f.actions) <= 1e-6);
}

/// `cleangate infer` on the PNGs prints the fixture's actions.
#[test]
fn parity_cli_infer_prints_expected_actions() {
    let exp = Expected::open();
    for (i, c) in cases().iter().enumerate() {
        let proprio = c.proprio.iter().map(|p| format!("{p:e}")).collect::<Vec<_>>().join(",");
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_cleangate"));
        cmd.arg("infer").arg("--model").arg(fixture_dir());
        for p in &c.view_pngs {
            cmd.arg("--view").arg(fixtures().join(p));
        }
        cmd.args([
            "--proprio",
            &proprio,
            "--instruction",
            &c.instruction,
            "--unnorm-key",
            &c.unnorm_key,
            "--dtype",
            "f32",
        ]);
        cmd.arg(if c.center_crop { "--center-crop" } else { "--no-center-crop" });
        let out = cmd.output().expect("run cleangate");
        assert!(out.status.success(), "case{i}: {}", String::from_utf8_lossy(&out.stderr));
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
        let got: Vec<f32> = j["actions"]
            .as_array()
            .expect("actions")
            .iter()
            .flat_map(|r| {
                r.as_array().expect("row").iter().map(|x| x.as_f64().expect("num") as f32).collect::<Vec<_>>()
            })
            .collect();
        let (_, want) = exp.f32(&format!("case{i}.actions"));
        let e = rel_l2(&got, &want);
        assert!(e <= TOL, "case{i}: cli actions rel L2 {e:.3e}");
        assert_eq!(j["prompt_tokens"].as_u64(), Some(c.prompt_tokens as u64));
    }
}

// ---------------------------------------------------------------- loader errors on broken copies

struct TempCopy(PathBuf);

impl TempCopy {
    fn new(tag: &str) -> TempCopy {
        let dst = std::env::temp_dir().join(format!("cleangate-parity-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dst);
        std::fs::create_dir_all(&dst).expect("mkdir");
        for e in std::fs::read_dir(fixture_dir()).expect("fixture dir") {
            let e = e.expect("entry");
            std::fs::copy(e.path(), dst.join(e.file_name())).expect("copy");
        }
        TempCopy(dst)
    }
    fn load(&self, key: Option<&str>) -> Result<OftPolicy, LoadError> {
        let opts = LoadOptions {
            dtype: WeightDType::F32,
            center_crop: None,
            unnorm_key: key.map(String::from),
            chunk_len: None,
            ..LoadOptions::default()
        };
        OftPolicy::load(&ModelSource::Dir(self.0.clone()), &opts, &mut |_| {})
    }
}

impl Drop for TempCopy {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Rewrites one tensor's header entry in a safetensors file (data untouched).
fn edit_header(file: &Path, key: &str, edit: impl Fn(&mut serde_json::Value)) {
    let bytes = std::fs::read(file).expect("read shard");
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("header");
    edit(header.get_mut(key).unwrap_or_else(|| panic!("{key} not in {}", file.display())));
    let mut h = serde_json::to_vec(&header).expect("json");
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + n..]);
    std::fs::write(file, out).expect("write shard");
}

const KEY: &str = "libero_spatial_no_noops";
const GATE: &str = "language_model.model.layers.0.mlp.gate_proj.weight";
const SHARD1: &str = "model-00001-of-00002.safetensors";

#[test]
fn parity_loader_error_missing_shard() {
    let t = TempCopy::new("shard");
    std::fs::remove_file(t.0.join("model-00002-of-00002.safetensors")).expect("rm");
    match t.load(Some(KEY)) {
        Err(LoadError::MissingShard { shard, .. }) => {
            assert!(shard.ends_with("model-00002-of-00002.safetensors"))
        }
        other => panic!("expected MissingShard, got {:?}", other.err()),
    }
}

#[test]
fn parity_loader_error_wrong_shape() {
    let t = TempCopy::new("shape");
    edit_header(&t.0.join(SHARD1), GATE, |v| v["shape"] = serde_json::json!([64, 128]));
    match t.load(Some(KEY)) {
        Err(e @ LoadError::Shape { .. }) => {
            let LoadError::Shape { ref file, ref key, ref expected, ref found } = e else { unreachable!() };
            assert_eq!(key, GATE);
            assert!(file.ends_with(SHARD1));
            assert_eq!((expected.as_slice(), found.as_slice()), (&[128usize, 64][..], &[64usize, 128][..]));
            let msg = e.to_string();
            assert!(msg.contains(GATE) && msg.contains("[64, 128]") && msg.contains("[128, 64]"), "{msg}");
        }
        other => panic!("expected Shape, got {:?}", other.err()),
    }
}

#[test]
fn parity_loader_error_wrong_dtype() {
    let t = TempCopy::new("dtype");
    edit_header(&t.0.join(SHARD1), GATE, |v| v["dtype"] = serde_json::json!("F16"));
    match t.load(Some(KEY)) {
        Err(LoadError::DType { key, found, file, .. }) => {
            assert_eq!(key, GATE);
            assert_eq!(found, "F16");
            assert!(file.ends_with(SHARD1));
        }
        other => panic!("expected DType, got {:?}", other.err()),
    }
}

#[test]
fn parity_loader_error_truncated_pt() {
    let t = TempCopy::new("pt");
    let p = t.0.join("action_head--100_checkpoint.pt");
    let bytes = std::fs::read(&p).expect("read");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).expect("truncate");
    match t.load(Some(KEY)) {
        Err(LoadError::TorchPt { file, .. }) => {
            assert!(file.ends_with("action_head--100_checkpoint.pt"))
        }
        other => panic!("expected TorchPt, got {:?}", other.err()),
    }
}

#[test]
fn parity_loader_error_unknown_stats_key() {
    let t = TempCopy::new("key");
    match t.load(Some("libero_90")) {
        Err(LoadError::UnknownStatsKey { key, available, .. }) => {
            assert_eq!(key, "libero_90");
            assert!(available.contains(&KEY.to_string()));
        }
        other => panic!("expected UnknownStatsKey, got {:?}", other.err()),
    }
    // Two datasets and no key: the reference refuses to guess.
    assert!(matches!(t.load(None), Err(LoadError::AmbiguousStatsKey { .. })));
    // `libero_spatial` resolves to `libero_spatial_no_noops`, as in the eval.
    let p = t.load(Some("libero_spatial")).expect("suffix rule");
    assert_eq!(p.info().unnorm_key, KEY);
}

// ---------------------------------------------------------------- bad input never panics

#[test]
fn parity_bad_input_is_a_typed_error() {
    let policy = load(KEY, true);
    let img = vec![0u8; 224 * 224 * 3];
    let v = ViewRef { height: 224, width: 224, data: &img };
    let p = [0.0f32; 8];
    let run = |views: &[ViewRef<'_>], proprio: &[f32]| policy.infer(&PolicyInput { views, proprio, instruction: "go" });
    assert!(matches!(run(&[v], &p), Err(InferError::ViewCount { expected: 2, found: 1 })));
    let short = ViewRef { height: 224, width: 224, data: &img[..100] };
    assert!(matches!(run(&[v, short], &p), Err(InferError::View { index: 1, .. })));
    assert!(matches!(run(&[v, v], &p[..7]), Err(InferError::ProprioLen { expected: 8, found: 7 })));
    let mut nan = p;
    nan[3] = f32::NAN;
    assert!(matches!(run(&[v, v], &nan), Err(InferError::ProprioNonFinite { index: 3, .. })));
    // Any view size is resized to 224.
    let big = vec![7u8; 256 * 300 * 3];
    let b = ViewRef { height: 256, width: 300, data: &big };
    assert!(run(&[b, v], &p).is_ok());
}
