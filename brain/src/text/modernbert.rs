//! `modernbert`: ModernBERT (e.g. `answerdotai/ModernBERT-base`) with candle-transformers'
//! `modernbert` (weights under `model.`, no pooler); mean pooling over the real tokens, then L2
//! normalisation. Not trained as a sentence encoder: similarities are coarse.

use candle_transformers::models::modernbert::{Config, ModernBert};
use tokenizers::Tokenizer;

use super::hf::{self, ModelFiles};
use super::{EncoderIdentity, TextEncoder};
use crate::BrainError;

/// A loaded ModernBERT encoder.
pub(crate) struct ModernbertEncoder {
    model: ModernBert,
    tokenizer: Tokenizer,
    pad_id: u32,
    identity: EncoderIdentity,
}

impl ModernbertEncoder {
    pub fn load(mut files: ModelFiles, prompt_template: String) -> Result<Self, BrainError> {
        let cfg: Config = files.parse_config(None)?;
        let vb = files.var_builder()?;
        if !vb.contains_tensor("model.embeddings.tok_embeddings.weight") {
            return Err(files.err(
                "model.safetensors has no model.embeddings.tok_embeddings.weight \
                 (ModernBERT keys live under `model.`)",
            ));
        }
        let model = ModernBert::load(vb, &cfg).map_err(|e| files.err(format!("weights: {e}")))?;
        let tokenizer = files.take_tokenizer(cfg.max_position_embeddings)?;
        let identity = files.identity(cfg.hidden_size, prompt_template);
        Ok(Self {
            model,
            tokenizer,
            pad_id: cfg.pad_token_id,
            identity,
        })
    }
}

impl TextEncoder for ModernbertEncoder {
    fn identity(&self) -> &EncoderIdentity {
        &self.identity
    }
    fn dim(&self) -> usize {
        self.identity.dim
    }
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError> {
        let Some(batch) =
            hf::templated_batch(&self.tokenizer, &self.identity, texts, self.pad_id, None)?
        else {
            return Ok(Vec::new());
        };
        let hidden = self.model.forward(&batch.ids, &batch.mask)?;
        hf::l2_rows(&hf::mean_pool(&hidden, &batch.mask)?)
    }
}
