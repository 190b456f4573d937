//! What the Hugging Face encoders share: reading a model folder, tokenising, pooling.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use sha2::{Digest, Sha256};
use tokenizers::Tokenizer;

use super::{EncoderIdentity, EncoderKind};
use crate::BrainError;

/// Hex SHA-256 of some bytes.
pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    Sha256::digest(bytes)
        .iter()
        .fold(String::with_capacity(64), |mut s, b| {
            let _ = write!(s, "{b:02x}");
            s
        })
}

/// A model folder read into memory: config, weights (hashed), tokenizer.
pub(crate) struct ModelFiles {
    pub kind: EncoderKind,
    pub dir: PathBuf,
    pub config: serde_json::Value,
    pub weights: Vec<u8>,
    pub weights_sha256: String,
    pub tokenizer: Tokenizer,
}

fn read(path: &Path) -> Result<Vec<u8>, BrainError> {
    std::fs::read(path).map_err(|source| BrainError::Io {
        path: path.to_path_buf(),
        error: source,
    })
}

impl ModelFiles {
    /// Reads `dir/{config.json, model.safetensors, tokenizer.json}`.
    pub fn new(kind: EncoderKind, dir: &Path) -> Result<Self, BrainError> {
        let cfg_path = dir.join("config.json");
        let config: serde_json::Value = serde_json::from_slice(&read(&cfg_path)?).map_err(|e| {
            BrainError::Encoder(format!(
                "{kind}: {} is not valid JSON: {e}",
                cfg_path.display()
            ))
        })?;
        let weights = read(&dir.join("model.safetensors"))?;
        let weights_sha256 = sha256_hex(&weights);
        let tok_path = dir.join("tokenizer.json");
        let tokenizer = Tokenizer::from_file(&tok_path).map_err(|e| {
            BrainError::Encoder(format!(
                "{kind}: cannot read tokenizer {}: {e}",
                tok_path.display()
            ))
        })?;
        Ok(Self {
            kind,
            dir: dir.to_path_buf(),
            config,
            weights,
            weights_sha256,
            tokenizer,
        })
    }

    /// The config (or its `sub` object, e.g. `text_config`) as a typed candle config.
    pub fn parse_config<T: serde::de::DeserializeOwned>(
        &self,
        sub: Option<&str>,
    ) -> Result<T, BrainError> {
        let v = match sub {
            Some(k) => self
                .config
                .get(k)
                .cloned()
                .ok_or_else(|| self.err(format!("config.json has no \"{k}\" object")))?,
            None => self.config.clone(),
        };
        serde_json::from_value(v).map_err(|e| self.err(format!("config.json: {e}")))
    }

    /// A var builder over the weights, as f32 on the CPU (takes the bytes: call once).
    pub fn var_builder(&mut self) -> Result<VarBuilder<'static>, BrainError> {
        let bytes = std::mem::take(&mut self.weights);
        VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu)
            .map_err(|e| self.err(format!("model.safetensors: {e}")))
    }

    /// An encoder error naming this folder.
    pub fn err(&self, msg: impl std::fmt::Display) -> BrainError {
        BrainError::Encoder(format!("{} ({}): {msg}", self.kind, self.dir.display()))
    }

    /// The identity of an encoder loaded from this folder.
    pub fn identity(&self, dim: usize, prompt_template: String) -> EncoderIdentity {
        EncoderIdentity {
            name: format!("{}:{}", self.kind, model_name(&self.dir)),
            source: self.dir.display().to_string(),
            weights_sha256: self.weights_sha256.clone(),
            dim,
            prompt_template,
        }
    }

    /// Turns off the tokenizer's own padding (we pad, and pass the mask) and truncates at
    /// `max_len` tokens (or less where the tokenizer file already says so), special tokens kept.
    pub fn take_tokenizer(&mut self, max_len: usize) -> Result<Tokenizer, BrainError> {
        let mut tok = std::mem::replace(&mut self.tokenizer, Tokenizer::new(empty_model()));
        let max_length = tok
            .get_truncation()
            .map_or(max_len, |t| t.max_length.min(max_len));
        tok.with_padding(None);
        tok.with_truncation(Some(tokenizers::TruncationParams {
            max_length,
            ..Default::default()
        }))
        .map_err(|e| self.err(format!("tokenizer truncation: {e}")))?;
        Ok(tok)
    }
}

fn empty_model() -> tokenizers::models::wordlevel::WordLevel {
    tokenizers::models::wordlevel::WordLevel::default()
}

/// `ORG/NAME` for a Hugging Face cache snapshot, else the folder's name.
fn model_name(dir: &Path) -> String {
    for c in dir.components() {
        let s = c.as_os_str().to_string_lossy();
        if let Some(rest) = s.strip_prefix("models--") {
            return rest.replacen("--", "/", 1);
        }
    }
    dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Token ids of a batch, right-padded with `pad_id` to the longest (or to `pad_to` when given),
/// and the mask (1 = real token) as `[B, L]` u32 tensors.
pub(crate) struct Batch {
    pub ids: Tensor,
    pub mask: Tensor,
    /// Number of real tokens per text.
    pub lens: Vec<usize>,
}

/// Applies the encoder's prompt template to each text and tokenises them into one padded
/// batch; `None` when there are no texts.
pub(crate) fn templated_batch(
    tok: &Tokenizer,
    identity: &super::EncoderIdentity,
    texts: &[&str],
    pad_id: u32,
    pad_to: Option<usize>,
) -> Result<Option<Batch>, BrainError> {
    if texts.is_empty() {
        return Ok(None);
    }
    let texts: Vec<String> = texts
        .iter()
        .map(|t| super::apply_template(&identity.prompt_template, t))
        .collect();
    tokenize(tok, &texts, pad_id, pad_to).map(Some)
}

pub(crate) fn tokenize(
    tok: &Tokenizer,
    texts: &[String],
    pad_id: u32,
    pad_to: Option<usize>,
) -> Result<Batch, BrainError> {
    let mut rows = Vec::with_capacity(texts.len());
    for t in texts {
        let enc = tok
            .encode(t.as_str(), true)
            .map_err(|e| BrainError::Encoder(format!("tokenising {t:?}: {e}")))?;
        rows.push(enc.get_ids().to_vec());
    }
    let longest = rows.iter().map(Vec::len).max().unwrap_or(0);
    let len = pad_to.unwrap_or(longest).max(longest).max(1);
    let mut ids = Vec::with_capacity(rows.len() * len);
    let mut mask = Vec::with_capacity(rows.len() * len);
    let mut lens = Vec::with_capacity(rows.len());
    for r in &rows {
        lens.push(r.len());
        ids.extend_from_slice(r);
        ids.extend(std::iter::repeat_n(pad_id, len - r.len()));
        mask.extend(std::iter::repeat_n(1u32, r.len()));
        mask.extend(std::iter::repeat_n(0u32, len - r.len()));
    }
    let b = rows.len();
    Ok(Batch {
        ids: Tensor::from_vec(ids, (b, len), &Device::Cpu)?,
        mask: Tensor::from_vec(mask, (b, len), &Device::Cpu)?,
        lens,
    })
}

/// Mean of `hidden [B, L, H]` over the positions where `mask [B, L]` is 1.
pub(crate) fn mean_pool(hidden: &Tensor, mask: &Tensor) -> Result<Tensor, BrainError> {
    let m = mask.to_dtype(DType::F32)?.unsqueeze(2)?; // [B, L, 1]
    let summed = hidden.broadcast_mul(&m)?.sum(1)?; // [B, H]
    let count = m.sum(1)?.clamp(1e-9f32, f32::MAX)?; // [B, 1]
    Ok(summed.broadcast_div(&count)?)
}

/// `[B, H]` tensor to rows, each L2-normalised (a zero row stays zero).
pub(crate) fn l2_rows(x: &Tensor) -> Result<Vec<Vec<f32>>, BrainError> {
    let rows: Vec<Vec<f32>> = x.to_dtype(DType::F32)?.to_vec2()?;
    Ok(rows.into_iter().map(l2_normalised).collect())
}

/// L2-normalises a vector (a zero vector stays zero).
pub(crate) fn l2_normalised(mut v: Vec<f32>) -> Vec<f32> {
    let n = v
        .iter()
        .map(|x| f64::from(*x) * f64::from(*x))
        .sum::<f64>()
        .sqrt();
    if n > 0.0 {
        for x in &mut v {
            *x = (f64::from(*x) / n) as f32;
        }
    }
    v
}

/// A `usize` from the config (for the few keys read directly).
pub(crate) fn cfg_usize(
    files: &ModelFiles,
    obj: &serde_json::Value,
    key: &str,
) -> Result<usize, BrainError> {
    obj.get(key)
        .and_then(serde_json::Value::as_u64)
        .map(|v| v as usize)
        .ok_or_else(|| files.err(format!("config.json lacks the number \"{key}\"")))
}
