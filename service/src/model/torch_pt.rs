//! PyTorch `torch.save` files (zip format): `<archive>/data.pkl` is a pickled state dict whose tensors point
//! (by persistent id) at raw little-endian storages `<archive>/data/<key>`. We unpickle with our own small
//! interpreter (`pickle.rs`), strip the DDP `module.` prefix, and read storages on demand, honouring the
//! storage offset, size and stride (non-contiguous tensors are rejected).

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use half::{bf16, f16};

use super::error::LoadError;
use super::pickle::{unpickle, TensorRef, Value};

/// An open `.pt` file: tensor name → tensor reference, plus the zip to read storages from.
pub struct TorchPt {
    path: PathBuf,
    archive: String, // zip folder holding data.pkl, e.g. "action_head--100_checkpoint"
    tensors: HashMap<String, TensorRef>,
    zip: zip::ZipArchive<File>,
}

fn elem_size(storage: &str) -> Option<usize> {
    match storage {
        "FloatStorage" | "IntStorage" => Some(4),
        "BFloat16Storage" | "HalfStorage" => Some(2),
        "DoubleStorage" | "LongStorage" => Some(8),
        "ByteStorage" | "CharStorage" | "BoolStorage" => Some(1),
        _ => None,
    }
}

fn dtype_name(storage: &str) -> String {
    storage.trim_end_matches("Storage").to_string()
}

impl TorchPt {
    /// Opens and unpickles `path`. A truncated or corrupt file is a `TorchPt` error naming it.
    pub fn open(path: &Path) -> Result<TorchPt, LoadError> {
        let err = |m: String| LoadError::TorchPt { file: path.to_path_buf(), message: m };
        let f = File::open(path).map_err(|e| LoadError::Io {
            file: path.to_path_buf(),
            what: "PyTorch checkpoint",
            message: e.to_string(),
        })?;
        let mut zip =
            zip::ZipArchive::new(f).map_err(|e| err(format!("not a readable zip ({e}); is the file truncated?")))?;
        let pkl_name = (0..zip.len())
            .filter_map(|i| zip.name_for_index(i).map(str::to_string))
            .find(|n| n.ends_with("/data.pkl") || n == "data.pkl")
            .ok_or_else(|| {
                err("no data.pkl in the archive (legacy non-zip torch.save files are not supported)".into())
            })?;
        let archive = pkl_name.trim_end_matches("data.pkl").trim_end_matches('/').to_string();
        if let Ok(mut bo) = zip.by_name(&format!("{archive}/byteorder")) {
            let mut s = String::new();
            bo.read_to_string(&mut s).map_err(|e| err(format!("byteorder: {e}")))?;
            if s.trim() != "little" {
                return Err(err(format!("byte order `{}` is not supported", s.trim())));
            }
        }
        let mut pkl = Vec::new();
        zip.by_name(&pkl_name)
            .map_err(|e| err(format!("{pkl_name}: {e}")))?
            .read_to_end(&mut pkl)
            .map_err(|e| err(format!("{pkl_name}: {e}")))?;
        let root = unpickle(&pkl).map_err(|m| err(format!("{pkl_name}: {m}")))?;
        let items = match root {
            Value::Dict(items) => items,
            other => return Err(err(format!("top-level object is not a state dict: {:.80}", format!("{other:?}")))),
        };
        let mut tensors = HashMap::new();
        for (k, v) in items {
            let (Value::Str(k), Value::Tensor(t)) = (k, v) else {
                continue; // non-tensor entries (e.g. integers) are not weights
            };
            let name = k.strip_prefix("module.").unwrap_or(&k).to_string();
            tensors.insert(name, t);
        }
        Ok(TorchPt { path: path.to_path_buf(), archive, tensors, zip })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Tensor names (prefix stripped) and shapes.
    pub fn shapes(&self) -> impl Iterator<Item = (&str, &[usize])> {
        self.tensors.iter().map(|(k, t)| (k.as_str(), t.size.as_slice()))
    }

    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.tensors.get(key).map(|t| t.size.as_slice())
    }

    /// Bytes of the named tensors' data.
    pub fn bytes_of(&self, key: &str) -> u64 {
        self.tensors
            .get(key)
            .map_or(0, |t| (t.size.iter().product::<usize>() * elem_size(&t.storage.dtype).unwrap_or(0)) as u64)
    }

    /// Reads tensor `key` as bf16 (bf16 copied; f32/f16/f64 rounded to bf16, as the eval casts the module),
    /// after checking its shape and contiguity.
    pub fn take(&mut self, key: &str, shape: &[usize]) -> Result<Vec<bf16>, LoadError> {
        let file = self.path.clone();
        let t = self
            .tensors
            .get(key)
            .cloned()
            .ok_or_else(|| LoadError::MissingTensor { file: file.clone(), key: key.to_string() })?;
        if t.size != shape {
            return Err(LoadError::Shape { file, key: key.into(), expected: shape.to_vec(), found: t.size });
        }
        let sd = t.storage.dtype.as_str();
        let esz = match (sd, elem_size(sd)) {
            ("FloatStorage" | "BFloat16Storage" | "HalfStorage" | "DoubleStorage", Some(s)) => s,
            _ => {
                return Err(LoadError::DType {
                    file,
                    key: key.into(),
                    expected: "Float, BFloat16, Half or Double",
                    found: dtype_name(sd),
                })
            }
        };
        let err = |m: String| LoadError::TorchPt { file: file.clone(), message: format!("tensor `{key}`: {m}") };
        // Contiguity: stride must be the row-major stride (dims of size 1 may carry any stride).
        let mut want = 1usize;
        for (d, (&n, &s)) in t.size.iter().zip(&t.stride).enumerate().rev() {
            if n != 1 && s != want {
                return Err(err(format!(
                    "non-contiguous (size {:?}, stride {:?}, dim {d}); save it with .contiguous()",
                    t.size, t.stride
                )));
            }
            want *= n;
        }
        let numel: usize = t.size.iter().product();
        if t.offset + numel > t.storage.numel {
            return Err(err(format!(
                "offset {} + {numel} elements exceed the storage of {}",
                t.offset, t.storage.numel
            )));
        }
        let entry = format!("{}/data/{}", self.archive, t.storage.key);
        let mut raw = Vec::new();
        self.zip
            .by_name(&entry)
            .map_err(|e| err(format!("storage {entry}: {e}")))?
            .read_to_end(&mut raw)
            .map_err(|e| err(format!("storage {entry}: {e} (truncated file?)")))?;
        let (a, b) = (t.offset * esz, (t.offset + numel) * esz);
        if raw.len() < b {
            return Err(err(format!("storage {entry} has {} bytes, needs {b}", raw.len())));
        }
        let bytes = &raw[a..b];
        Ok(match sd {
            "BFloat16Storage" => {
                bytes.chunks_exact(2).map(|c| bf16::from_bits(u16::from_le_bytes([c[0], c[1]]))).collect()
            }
            "HalfStorage" => bytes
                .chunks_exact(2)
                .map(|c| bf16::from_f32(f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32()))
                .collect(),
            "FloatStorage" => {
                bytes.chunks_exact(4).map(|c| bf16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect()
            }
            _ => bytes
                .chunks_exact(8)
                .map(|c| {
                    let mut a8 = [0u8; 8];
                    a8.copy_from_slice(c);
                    bf16::from_f64(f64::from_le_bytes(a8))
                })
                .collect(),
        })
    }
}
