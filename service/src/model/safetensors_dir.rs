//! A sharded safetensors checkpoint, memory-mapped: `model.safetensors.index.json` (weight_map: tensor key
//! → shard file) plus the shards. Headers are parsed once at open; tensor bytes are read from the maps
//! only when `take` copies one tensor out (so unused tensors never reach compute memory).
//! A directory with a single `model.safetensors` and no index is read the same way.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};

use half::bf16;
use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors};
use serde::Deserialize;

use super::error::LoadError;

#[derive(Deserialize)]
struct IndexFile {
    weight_map: BTreeMap<String, String>,
}

/// One tensor's header entry.
#[derive(Debug, Clone)]
pub struct TensorEntry {
    pub shard: usize,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
}

/// The open checkpoint: maps of every shard and the merged header.
pub struct SafetensorsDir {
    shards: Vec<(PathBuf, Mmap)>,
    entries: HashMap<String, TensorEntry>,
}

fn map_file(path: &Path) -> Result<Mmap, LoadError> {
    let f = File::open(path).map_err(|e| LoadError::Io {
        file: path.to_path_buf(),
        what: "safetensors shard",
        message: e.to_string(),
    })?;
    // SAFETY: the map is read-only; the checkpoint files are not expected to change while the policy loads.
    // A file truncated underneath us would fault, which is the usual caveat of memory-mapped weights.
    unsafe { Mmap::map(&f) }.map_err(|e| LoadError::Io {
        file: path.to_path_buf(),
        what: "safetensors shard (mmap)",
        message: e.to_string(),
    })
}

impl SafetensorsDir {
    /// Opens `dir/model.safetensors.index.json` and its shards, or `dir/model.safetensors` alone.
    pub fn open(dir: &Path) -> Result<SafetensorsDir, LoadError> {
        let index_path = dir.join("model.safetensors.index.json");
        let mut shard_names: Vec<String> = Vec::new();
        let mut key_shard: Vec<(String, usize)> = Vec::new();
        if index_path.exists() {
            let idx: IndexFile = super::config::read_json(&index_path, "safetensors index")?;
            for (key, shard) in &idx.weight_map {
                let i = match shard_names.iter().position(|s| s == shard) {
                    Some(i) => i,
                    None => {
                        let p = dir.join(shard);
                        if !p.is_file() {
                            return Err(LoadError::MissingShard { index: index_path, shard: p, key: key.clone() });
                        }
                        shard_names.push(shard.clone());
                        shard_names.len() - 1
                    }
                };
                key_shard.push((key.clone(), i));
            }
        } else {
            shard_names.push("model.safetensors".into());
        }
        let mut shards = Vec::with_capacity(shard_names.len());
        let mut entries = HashMap::new();
        for (i, name) in shard_names.iter().enumerate() {
            let path = dir.join(name);
            let map = map_file(&path)?;
            let st = SafeTensors::deserialize(&map)
                .map_err(|e| LoadError::Safetensors { file: path.clone(), message: e.to_string() })?;
            for (key, view) in st.iter() {
                entries.insert(
                    key.to_string(),
                    TensorEntry { shard: i, dtype: view.dtype(), shape: view.shape().to_vec() },
                );
            }
            shards.push((path, map));
        }
        // Every key the index promises must be in its shard.
        for (key, i) in key_shard {
            match entries.get(&key) {
                Some(e) if e.shard == i => {}
                _ => return Err(LoadError::MissingTensor { file: shards[i].0.clone(), key }),
            }
        }
        Ok(SafetensorsDir { shards, entries })
    }

    /// All tensor keys and their header entries.
    pub fn entries(&self) -> &HashMap<String, TensorEntry> {
        &self.entries
    }

    /// The file holding `key` (for messages), or the directory's first shard.
    pub fn file_of(&self, key: &str) -> PathBuf {
        let i = self.entries.get(key).map_or(0, |e| e.shard);
        self.shards.get(i).map(|s| s.0.clone()).unwrap_or_default()
    }

    /// Copies tensor `key` out as bf16 after checking its shape. bf16 is copied as is; f32 is rounded to
    /// bf16 (the reference loads with torch_dtype=bfloat16); any other dtype is an error.
    pub fn take(&self, key: &str, shape: &[usize]) -> Result<Vec<bf16>, LoadError> {
        let e = self
            .entries
            .get(key)
            .ok_or_else(|| LoadError::MissingTensor { file: self.file_of(key), key: key.to_string() })?;
        let (path, map) = &self.shards[e.shard];
        if e.shape != shape {
            return Err(LoadError::Shape {
                file: path.clone(),
                key: key.into(),
                expected: shape.to_vec(),
                found: e.shape.clone(),
            });
        }
        let st = SafeTensors::deserialize(map)
            .map_err(|err| LoadError::Safetensors { file: path.clone(), message: err.to_string() })?;
        let view = st
            .tensor(key)
            .map_err(|err| LoadError::Safetensors { file: path.clone(), message: format!("{key}: {err}") })?;
        let bytes = view.data();
        match view.dtype() {
            Dtype::BF16 => {
                Ok(bytes.chunks_exact(2).map(|b| bf16::from_bits(u16::from_le_bytes([b[0], b[1]]))).collect())
            }
            Dtype::F32 => Ok(bytes
                .chunks_exact(4)
                .map(|b| bf16::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                .collect()),
            d => Err(LoadError::DType {
                file: path.clone(),
                key: key.into(),
                expected: "BF16 or F32",
                found: format!("{d:?}"),
            }),
        }
    }

    /// Total bytes of the tensors named.
    pub fn bytes_of<'a>(&self, keys: impl Iterator<Item = &'a str>) -> u64 {
        keys.filter_map(|k| self.entries.get(k))
            .map(|e| (e.shape.iter().product::<usize>() * e.dtype.bitsize() / 8) as u64)
            .sum()
    }
}
