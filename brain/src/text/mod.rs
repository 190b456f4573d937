//! Text encoders: one trait, several Hugging Face model families run with candle-transformers,
//! an embedded default that needs no files, and `none` (Bi-ACT, no language).
//!
//! Every pretrained encoder loads a Hugging Face model folder holding `config.json`,
//! `model.safetensors` and `tokenizer.json`, given by [`EncoderConfig::model_dir`] or found in the
//! local Hugging Face cache (`$HF_HUB_CACHE`, else `$HF_HOME/hub`, else
//! `~/.cache/huggingface/hub`, layout `models--ORG--NAME/snapshots/<rev>/`). Nothing is ever
//! downloaded: when the files are missing, [`load`] fails with a [`BrainError::Encoder`] naming the
//! files and folders it looked at, how to get them, and the embedded fallback ([`EncoderKind::Hashed`]).
//!
//! | kind | model (default repo) | pooling | normalised |
//! |---|---|---|---|
//! | `siglip` | `google/siglip-base-patch16-224` text tower | last token after final LN + head, padded to the model length (64) | yes |
//! | `clip` | `openai/clip-vit-base-patch32` text model + `text_projection` | EOS token (last of the unpadded sequence) | yes |
//! | `distilbert` | `distilbert-base-uncased` | mean over real tokens | yes |
//! | `modernbert` | `answerdotai/ModernBERT-base` | mean over real tokens | yes |
//! | `bert` | `sentence-transformers/all-MiniLM-L6-v2` | mean over real tokens (sentence-transformers) | yes |
//! | `hashed` | embedded hashed word + trigram bag, 256 buckets | — | yes |
//! | `none` | nothing (dimension 0) | — | — |

mod bert;
mod cache;
mod clip;
mod distilbert;
mod hashed;
mod hf;
mod modernbert;
mod siglip;

#[cfg(test)]
mod minilm_test;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tiny;

use std::path::{Path, PathBuf};

pub use cache::EmbeddingCache;
pub use hashed::HashedEncoder;

use crate::BrainError;

/// Which encoder.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// SigLIP text tower (`google/siglip-base-patch16-224`).
    Siglip,
    /// CLIP text model with its projection (`openai/clip-vit-base-patch32`).
    Clip,
    /// DistilBERT, mean pooled (`distilbert-base-uncased`).
    Distilbert,
    /// ModernBERT, mean pooled (`answerdotai/ModernBERT-base`).
    Modernbert,
    /// BERT-family sentence encoder, mean pooled (`sentence-transformers/all-MiniLM-L6-v2`).
    Bert,
    /// The embedded default: a hashed bag of word and character n-grams; needs no files.
    Hashed,
    /// No language at all (the Bi-ACT baseline): dimension 0.
    None,
}

impl EncoderKind {
    /// Every kind, in the order `bilat-brain encoders` lists them.
    pub const ALL: [EncoderKind; 7] = [
        EncoderKind::Siglip,
        EncoderKind::Clip,
        EncoderKind::Distilbert,
        EncoderKind::Modernbert,
        EncoderKind::Bert,
        EncoderKind::Hashed,
        EncoderKind::None,
    ];

    /// The lower-case name used on the command line and in checkpoints.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            EncoderKind::Siglip => "siglip",
            EncoderKind::Clip => "clip",
            EncoderKind::Distilbert => "distilbert",
            EncoderKind::Modernbert => "modernbert",
            EncoderKind::Bert => "bert",
            EncoderKind::Hashed => "hashed",
            EncoderKind::None => "none",
        }
    }

    /// The Hugging Face repositories searched in the local cache, in order (`ORG/NAME`).
    /// Empty for the kinds that need no files.
    #[must_use]
    pub fn default_repos(self) -> &'static [&'static str] {
        match self {
            EncoderKind::Siglip => &["google/siglip-base-patch16-224"],
            EncoderKind::Clip => &["openai/clip-vit-base-patch32"],
            EncoderKind::Distilbert => &[
                "distilbert-base-uncased",
                "distilbert/distilbert-base-uncased",
            ],
            EncoderKind::Modernbert => &["answerdotai/ModernBERT-base"],
            EncoderKind::Bert => &["sentence-transformers/all-MiniLM-L6-v2"],
            EncoderKind::Hashed | EncoderKind::None => &[],
        }
    }

    /// The default prompt template: `"{}"` (the instruction itself) except CLIP, which was
    /// trained on captions and gets the CLIP-style prefix `"a photo of {}"`.
    #[must_use]
    pub fn default_prompt_template(self) -> &'static str {
        match self {
            EncoderKind::Clip => "a photo of {}",
            _ => "{}",
        }
    }

    /// The kind an [`EncoderIdentity::name`] was made by (`"bert:…"` → `Bert`,
    /// `"hashed-ngram-256"` → `Hashed`, `"none"` → `None`); `None` for an unknown name.
    #[must_use]
    pub fn from_identity_name(name: &str) -> Option<EncoderKind> {
        if name == "hashed-ngram-256" {
            return Some(EncoderKind::Hashed);
        }
        let head = name.split(':').next().unwrap_or(name);
        EncoderKind::ALL
            .into_iter()
            .find(|k| k.name() == head && (k.needs_files() || name == head))
    }

    /// Whether this kind loads a model folder.
    #[must_use]
    pub fn needs_files(self) -> bool {
        !matches!(self, EncoderKind::Hashed | EncoderKind::None)
    }
}

impl std::fmt::Display for EncoderKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What to load.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncoderConfig {
    /// Which encoder.
    pub kind: EncoderKind,
    /// The model folder; `None` searches the local Hugging Face cache.
    pub model_dir: Option<PathBuf>,
    /// How an instruction becomes the encoded text: `{}` is replaced by the instruction
    /// (`"{}"` = the text itself, `"a photo of {}"` = a CLIP-style prefix).
    pub prompt_template: String,
}

impl EncoderConfig {
    /// The kind with its default template, searched in the Hugging Face cache.
    #[must_use]
    pub fn new(kind: EncoderKind) -> Self {
        Self {
            kind,
            model_dir: None,
            prompt_template: kind.default_prompt_template().to_owned(),
        }
    }

    /// The same, loading from `dir`.
    #[must_use]
    pub fn with_dir(mut self, dir: impl Into<PathBuf>) -> Self {
        self.model_dir = Some(dir.into());
        self
    }
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self::new(EncoderKind::Hashed)
    }
}

/// What an encoder is, recorded in checkpoints so a policy is served with the encoder it was
/// trained with.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncoderIdentity {
    /// e.g. `bert:sentence-transformers/all-MiniLM-L6-v2`, `hashed-ngram-256`, `none`.
    pub name: String,
    /// The model folder, or `embedded`.
    pub source: String,
    /// SHA-256 (hex) of `model.safetensors`; for the embedded encoders a hash of the algorithm
    /// and its parameters.
    pub weights_sha256: String,
    /// Embedding length (0 for `none`).
    pub dim: usize,
    /// The prompt template used.
    pub prompt_template: String,
}

/// A text encoder.
pub trait TextEncoder: Send {
    /// What this encoder is.
    fn identity(&self) -> &EncoderIdentity;
    /// Embedding length.
    fn dim(&self) -> usize;
    /// One f32 vector of length [`dim`](TextEncoder::dim) per text, with the prompt template
    /// applied. All encoders here return L2-normalised vectors (see the module table), except
    /// `none`, which returns empty vectors.
    ///
    /// # Errors
    /// Tokenisation or tensor failures, as [`BrainError::Encoder`] / [`BrainError::Candle`].
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError>;
}

/// Loads the configured encoder.
///
/// # Errors
/// [`BrainError::Encoder`] when the model files are missing (saying where it looked, how to get
/// them, and naming the `hashed` fallback) or unusable; [`BrainError::Config`] for a prompt
/// template without exactly one `{}`.
pub fn load(cfg: &EncoderConfig) -> Result<Box<dyn TextEncoder>, BrainError> {
    check_template(&cfg.prompt_template)?;
    let template = cfg.prompt_template.clone();
    match cfg.kind {
        EncoderKind::Hashed => Ok(Box::new(HashedEncoder::new(template))),
        EncoderKind::None => Ok(Box::new(NoneEncoder::new(template))),
        kind => {
            let dir = locate(kind, cfg.model_dir.as_deref())?;
            let files = hf::ModelFiles::new(kind, &dir)?;
            Ok(match kind {
                EncoderKind::Siglip => Box::new(siglip::SiglipEncoder::load(files, template)?),
                EncoderKind::Clip => Box::new(clip::ClipEncoder::load(files, template)?),
                EncoderKind::Distilbert => {
                    Box::new(distilbert::DistilbertEncoder::load(files, template)?)
                }
                EncoderKind::Modernbert => {
                    Box::new(modernbert::ModernbertEncoder::load(files, template)?)
                }
                EncoderKind::Bert => Box::new(bert::BertEncoder::load(files, template)?),
                EncoderKind::Hashed | EncoderKind::None => unreachable!("handled above"),
            })
        }
    }
}

/// Where `bilat-brain encoders` looked for one kind and what it found.
#[derive(Debug, Clone, PartialEq)]
pub struct Availability {
    /// The encoder.
    pub kind: EncoderKind,
    /// The complete model folder found, if any (`None` also for the embedded kinds).
    pub found: Option<PathBuf>,
    /// The folders searched.
    pub looked: Vec<PathBuf>,
    /// One line for people: what is usable and how to get what is not.
    pub note: String,
}

/// For `bilat-brain encoders`: each kind, where it looked, what it found. Only looks at files.
#[must_use]
pub fn available() -> Vec<Availability> {
    EncoderKind::ALL
        .iter()
        .map(|&kind| {
            if !kind.needs_files() {
                let note = match kind {
                    EncoderKind::Hashed => {
                        "embedded default (hashed-ngram-256): always available; separates \
                         wordings, no semantics"
                    }
                    _ => "no language input (Bi-ACT baseline): always available",
                };
                return Availability {
                    kind,
                    found: None,
                    looked: Vec::new(),
                    note: note.into(),
                };
            }
            let looked = candidate_dirs(kind);
            let found = looked.iter().find(|d| missing_files(d).is_empty()).cloned();
            let note = match &found {
                Some(d) => format!("available: {}", d.display()),
                None => format!("not found; {}", how_to_get(kind)),
            };
            Availability {
                kind,
                found,
                looked,
                note,
            }
        })
        .collect()
}

/// Cosine similarity; 0 when either vector is all zeros or empty.
#[must_use]
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut dot, mut na, mut nb) = (0f64, 0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        dot += f64::from(x) * f64::from(y);
        na += f64::from(x) * f64::from(x);
        nb += f64::from(y) * f64::from(y);
    }
    if na == 0.0 || nb == 0.0 {
        return 0.0;
    }
    (dot / (na.sqrt() * nb.sqrt())) as f32
}

/// The three files every model folder must hold.
pub const MODEL_FILES: [&str; 3] = ["config.json", "model.safetensors", "tokenizer.json"];

/// The `none` encoder: dimension 0.
struct NoneEncoder {
    identity: EncoderIdentity,
}

impl NoneEncoder {
    fn new(prompt_template: String) -> Self {
        Self {
            identity: EncoderIdentity {
                name: "none".into(),
                source: "embedded".into(),
                weights_sha256: hf::sha256_hex(b"none"),
                dim: 0,
                prompt_template,
            },
        }
    }
}

impl TextEncoder for NoneEncoder {
    fn identity(&self) -> &EncoderIdentity {
        &self.identity
    }
    fn dim(&self) -> usize {
        0
    }
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError> {
        Ok(vec![Vec::new(); texts.len()])
    }
}

fn check_template(t: &str) -> Result<(), BrainError> {
    if t.matches("{}").count() == 1 {
        Ok(())
    } else {
        Err(BrainError::Config(format!(
            "prompt template {t:?} must contain exactly one {{}} (where the instruction goes), \
             e.g. \"{{}}\" or \"a photo of {{}}\""
        )))
    }
}

/// Applies a template checked by `check_template`.
pub(crate) fn apply_template(template: &str, text: &str) -> String {
    template.replacen("{}", text, 1)
}

/// The Hugging Face hub cache folder: `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else
/// `~/.cache/huggingface/hub`.
#[must_use]
pub fn hf_hub_cache() -> Option<PathBuf> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    var("HF_HUB_CACHE")
        .or_else(|| var("HF_HOME").map(|h| h.join("hub")))
        .or_else(|| var("HOME").map(|h| h.join(".cache").join("huggingface").join("hub")))
}

/// The snapshot folders of `kind`'s default repos in the local cache (`refs/main` first).
fn candidate_dirs(kind: EncoderKind) -> Vec<PathBuf> {
    hf_hub_cache().map_or_else(Vec::new, |hub| candidate_dirs_in(&hub, kind))
}

fn candidate_dirs_in(hub: &Path, kind: EncoderKind) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for repo in kind.default_repos() {
        let base = hub.join(format!("models--{}", repo.replace('/', "--")));
        let snaps = base.join("snapshots");
        let main = std::fs::read_to_string(base.join("refs").join("main"))
            .ok()
            .map(|r| snaps.join(r.trim()));
        let mut revs: Vec<PathBuf> = std::fs::read_dir(&snaps)
            .map(|rd| {
                rd.filter_map(Result::ok)
                    .map(|e| e.path())
                    .filter(|p| p.is_dir())
                    .collect()
            })
            .unwrap_or_default();
        revs.sort();
        if let Some(m) = main {
            revs.retain(|p| p != &m);
            revs.insert(0, m);
        }
        if revs.is_empty() {
            revs.push(snaps.join("<rev>"));
        }
        out.extend(revs);
    }
    out
}

fn missing_files(dir: &Path) -> Vec<&'static str> {
    MODEL_FILES
        .iter()
        .copied()
        .filter(|f| !dir.join(f).is_file())
        .collect()
}

fn how_to_get(kind: EncoderKind) -> String {
    let repo = kind.default_repos().first().copied().unwrap_or("");
    format!(
        "get them with `huggingface-cli download {repo}` on a machine with internet (then copy \
         its Hugging Face cache, or the snapshot folder, here) or pass --encoder-dir DIR with {}; \
         or use `--encoder hashed`, the embedded default that needs no files",
        MODEL_FILES.join(", ")
    )
}

/// Finds the model folder for `kind`, or says where it looked.
fn locate(kind: EncoderKind, dir: Option<&Path>) -> Result<PathBuf, BrainError> {
    locate_in(kind, dir, hf_hub_cache().as_deref())
}

fn locate_in(
    kind: EncoderKind,
    dir: Option<&Path>,
    hub: Option<&Path>,
) -> Result<PathBuf, BrainError> {
    if let Some(d) = dir {
        let missing = missing_files(d);
        if missing.is_empty() {
            return Ok(d.to_path_buf());
        }
        return Err(BrainError::Encoder(format!(
            "{kind}: {} lacks {} (needs {}); {}",
            d.display(),
            missing.join(", "),
            MODEL_FILES.join(", "),
            how_to_get(kind)
        )));
    }
    let looked = hub.map_or_else(Vec::new, |h| candidate_dirs_in(h, kind));
    if let Some(d) = looked.iter().find(|d| missing_files(d).is_empty()) {
        return Ok(d.clone());
    }
    let hub = hub.map_or_else(|| "(no HOME)".to_owned(), |h| h.display().to_string());
    let list: Vec<String> = looked.iter().map(|p| p.display().to_string()).collect();
    Err(BrainError::Encoder(format!(
        "{kind}: no model folder with {} found in the Hugging Face cache {hub} (looked in: {}); \
         nothing is downloaded; {}",
        MODEL_FILES.join(", "),
        if list.is_empty() {
            "nothing".to_owned()
        } else {
            list.join(", ")
        },
        how_to_get(kind)
    )))
}
