//! The prompt and its tokenization, as `predict_action` builds them (reference §3.1):
//! `In: What action should the robot take to {instruction.lower()}?\nOut:` with BOS, then the 29871 rule
//! generalised: append the id of the token "▁" if the last id is not it (29871 in Llama's vocab).
//! N = prompt tokens after BOS (including that "▁").

use std::path::Path;
use std::str::FromStr;

use tokenizers::Tokenizer;

use super::error::{InferError, LoadError};

/// The Llama tokenizer plus the ids the layout needs.
pub struct PromptTokenizer {
    tok: Tokenizer,
    pub bos_id: u32,
    pub eos_id: u32,
    /// Id of "▁" (29871 for Llama).
    pub space_id: u32,
    /// The last instruction encoded and its ids: a controller sends the same prompt every chunk of an episode,
    /// and encoding it (≈ 15 µs hot on the build machine, more after a serve's idle window) sits before the
    /// vision stage's launch, with the GPU waiting.
    last: parking_lot::Mutex<Option<(String, Vec<i32>)>>,
}

/// Longest instruction accepted (characters); LIBERO instructions are well under 200.
pub const MAX_INSTRUCTION_CHARS: usize = 1024;

pub fn prompt_text(instruction: &str) -> String {
    format!("In: What action should the robot take to {}?\nOut:", instruction.to_lowercase())
}

impl PromptTokenizer {
    pub fn from_file(path: &Path, bos_id: u32, eos_id: u32) -> Result<PromptTokenizer, LoadError> {
        let tok = Tokenizer::from_file(path)
            .map_err(|e| LoadError::Tokenizer { file: path.to_path_buf(), message: e.to_string() })?;
        PromptTokenizer::new(tok, bos_id, eos_id, path)
    }

    /// From a tokenizer.json text (synthetic presets).
    pub fn from_json(json: &str, bos_id: u32, eos_id: u32) -> Result<PromptTokenizer, LoadError> {
        let tok = Tokenizer::from_str(json)
            .map_err(|e| LoadError::Tokenizer { file: "<synthetic>".into(), message: e.to_string() })?;
        PromptTokenizer::new(tok, bos_id, eos_id, Path::new("<synthetic>"))
    }

    fn new(tok: Tokenizer, bos_id: u32, eos_id: u32, path: &Path) -> Result<PromptTokenizer, LoadError> {
        let space_id = tok.token_to_id("\u{2581}").ok_or_else(|| LoadError::Tokenizer {
            file: path.to_path_buf(),
            message: "the vocabulary has no \"\u{2581}\" token (needed for the 29871 rule)".into(),
        })?;
        let bos_id = tok.token_to_id("<s>").unwrap_or(bos_id);
        let eos_id = tok.token_to_id("</s>").unwrap_or(eos_id);
        Ok(PromptTokenizer { tok, bos_id, eos_id, space_id, last: parking_lot::Mutex::new(None) })
    }

    pub fn vocab_size(&self) -> usize {
        self.tok.get_vocab_size(true)
    }

    /// Token ids of the prompt: BOS first, "▁" last. (1 + N) ids.
    pub fn encode(&self, instruction: &str) -> Result<Vec<i32>, InferError> {
        if let Some((text, ids)) = self.last.lock().as_ref() {
            if text == instruction {
                return Ok(ids.clone());
            }
        }
        let ids = self.encode_uncached(instruction)?;
        *self.last.lock() = Some((instruction.to_string(), ids.clone()));
        Ok(ids)
    }

    fn encode_uncached(&self, instruction: &str) -> Result<Vec<i32>, InferError> {
        if instruction.chars().count() > MAX_INSTRUCTION_CHARS {
            return Err(InferError::Instruction { message: format!("longer than {MAX_INSTRUCTION_CHARS} characters") });
        }
        let enc = self
            .tok
            .encode(prompt_text(instruction), true)
            .map_err(|e| InferError::Instruction { message: format!("tokenizer failed: {e}") })?;
        let mut ids: Vec<u32> = enc.get_ids().to_vec();
        if ids.first() != Some(&self.bos_id) {
            ids.insert(0, self.bos_id);
        }
        if ids.last() != Some(&self.space_id) {
            ids.push(self.space_id);
        }
        ids.into_iter()
            .map(|i| {
                i32::try_from(i).map_err(|_| InferError::Instruction { message: format!("token id {i} overflows i32") })
            })
            .collect()
    }
}

/// Words of LIBERO-style prompts that the synthetic tokenizer knows as whole pieces.
const SYNTHETIC_WORDS: &[&str] = &[
    "In",
    "What",
    "Out",
    "action",
    "should",
    "the",
    "robot",
    "take",
    "to",
    "pick",
    "up",
    "black",
    "bowl",
    "between",
    "plate",
    "and",
    "ramekin",
    "place",
    "it",
    "on",
    "put",
    "open",
    "close",
    "top",
    "drawer",
    "of",
    "cabinet",
    "turn",
    "stove",
    "wine",
    "bottle",
    "rack",
    "cream",
    "cheese",
    "in",
    "basket",
    "ketchup",
    "tomato",
    "sauce",
    "alphabet",
    "soup",
    "butter",
    "milk",
    "orange",
    "juice",
    "salad",
    "dressing",
    "bbq",
    "next",
    "cookie",
    "box",
    "wooden",
    "middle",
    "bottom",
    "both",
    "moka",
    "pots",
    "frying",
    "pan",
    "mug",
    "microwave",
    "book",
    "caddy",
    "back",
    "compartment",
    "left",
    "right",
    "red",
    "white",
    "yellow",
    "green",
    "chocolate",
    "pudding",
    "tray",
    "flat",
    "front",
];

/// A tokenizer.json for synthetic presets, in the Llama layout: BPE over characters with merge chains that
/// build the LIBERO words above (so N ≈ 30 for a LIBERO instruction, like the real tokenizer), normaliser
/// `Prepend("▁")` + `Replace(" ", "▁")`, BOS template, `<unk>` for unknown characters.
/// Ids: 0 `<unk>`, 1 `<s>`, 2 `</s>`, 3 "▁", then characters, then merged pieces.
pub fn synthetic_tokenizer_json() -> String {
    let mut tokens: Vec<String> = ["<unk>", "<s>", "</s>", "\u{2581}"].iter().map(|t| t.to_string()).collect();
    tokens.extend((0x21u8..0x7f).map(|b| char::from(b).to_string()));
    tokens.push("\n".into());
    let mut merges: Vec<String> = Vec::new();
    for w in SYNTHETIC_WORDS {
        let mut piece = "\u{2581}".to_string();
        for c in w.chars() {
            let m = format!("{piece} {c}");
            piece.push(c);
            if !merges.contains(&m) {
                merges.push(m);
            }
            if !tokens.contains(&piece) {
                tokens.push(piece.clone());
            }
        }
    }
    let vocab: serde_json::Map<String, serde_json::Value> =
        tokens.iter().enumerate().map(|(i, t)| (t.clone(), serde_json::json!(i))).collect();
    serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [
            {"id": 0, "content": "<unk>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
            {"id": 1, "content": "<s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
            {"id": 2, "content": "</s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}
        ],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "Prepend", "prepend": "\u{2581}"},
            {"type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"}
        ]},
        "pre_tokenizer": null,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<s>": {"id": "<s>", "ids": [1], "tokens": ["<s>"]}}
        },
        "decoder": null,
        "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
                  "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": false, "vocab": vocab, "merges": merges}
    })
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_tokenizer_gives_a_libero_like_n() {
        let t = PromptTokenizer::from_json(&synthetic_tokenizer_json(), 1, 2).expect("tokenizer");
        assert!(t.vocab_size() <= 1024, "{}", t.vocab_size());
        let ids = t
            .encode("pick up the black bowl between the plate and the ramekin and place it on the plate")
            .expect("ids");
        assert_eq!(ids[0], 1);
        assert_eq!(*ids.last().expect("last") as u32, t.space_id);
        let n = ids.len() - 1;
        assert!((25..=40).contains(&n), "N = {n}");
        // Unknown characters do not fail.
        assert!(t.encode("put the crème brûlée away").is_ok());
    }

    #[test]
    fn the_cached_prompt_is_the_encoded_one() {
        // Alternating prompts: each answer is the uncached encoding of that prompt, never the previous one's.
        let t = PromptTokenizer::from_json(&synthetic_tokenizer_json(), 1, 2).expect("tokenizer");
        let (a, b) = ("put the red cube in the basket", "open the top drawer of the cabinet");
        let (ia, ib) = (t.encode_uncached(a).unwrap(), t.encode_uncached(b).unwrap());
        assert_ne!(ia, ib);
        for _ in 0..2 {
            assert_eq!(t.encode(a).unwrap(), ia);
            assert_eq!(t.encode(a).unwrap(), ia);
            assert_eq!(t.encode(b).unwrap(), ib);
        }
        // A rejected prompt is rejected every time, and leaves the cache as it was.
        let long = "x".repeat(MAX_INSTRUCTION_CHARS + 1);
        assert!(t.encode(&long).is_err() && t.encode(&long).is_err());
        assert_eq!(t.encode(b).unwrap(), ib);
    }

    #[test]
    fn prompt_lowercases_the_instruction() {
        assert_eq!(prompt_text("Pick Up"), "In: What action should the robot take to pick up?\nOut:");
    }
}
