//! `distilbert`: DistilBERT (e.g. `distilbert-base-uncased`) with candle-transformers'
//! `distilbert`; mean pooling over the real tokens, then L2 normalisation. DistilBERT is not
//! trained as a sentence encoder, so its similarities are coarse; it is offered because the
//! Bi-LAT paper compares it. Note candle's mask is 1 = *hidden* (the opposite of Hugging Face's
//! `attention_mask`); this module converts. Loads keys with or without the `distilbert.` prefix.

use candle_core::DType;
use candle_transformers::models::distilbert::{Config, DistilBertModel};
use tokenizers::Tokenizer;

use super::hf::{self, ModelFiles};
use super::{EncoderIdentity, TextEncoder};
use crate::BrainError;

/// A loaded DistilBERT encoder.
pub(crate) struct DistilbertEncoder {
    model: DistilBertModel,
    tokenizer: Tokenizer,
    pad_id: u32,
    identity: EncoderIdentity,
}

impl DistilbertEncoder {
    pub fn load(mut files: ModelFiles, prompt_template: String) -> Result<Self, BrainError> {
        let cfg: Config = files.parse_config(None)?;
        let max_len = hf::cfg_usize(&files, &files.config, "max_position_embeddings")?;
        let vb = files.var_builder()?;
        let vb = if vb.contains_tensor("distilbert.embeddings.word_embeddings.weight") {
            vb.pp("distilbert")
        } else {
            vb
        };
        let model =
            DistilBertModel::load(vb, &cfg).map_err(|e| files.err(format!("weights: {e}")))?;
        let tokenizer = files.take_tokenizer(max_len)?;
        let identity = files.identity(cfg.dim, prompt_template);
        Ok(Self {
            model,
            tokenizer,
            pad_id: cfg.pad_token_id as u32,
            identity,
        })
    }
}

impl TextEncoder for DistilbertEncoder {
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
        let (b, l) = batch.mask.dims2()?;
        // candle: 1 = masked out.
        let hidden_mask = batch
            .mask
            .eq(0u32)?
            .to_dtype(DType::U8)?
            .reshape((b, 1, 1, l))?;
        let hidden = self.model.forward(&batch.ids, &hidden_mask)?;
        hf::l2_rows(&hf::mean_pool(&hidden, &batch.mask)?)
    }
}
