//! `bert`: BERT-family sentence encoders (e.g. sentence-transformers all-MiniLM-L6-v2) with
//! candle-transformers' `bert`: mean pooling over the real tokens (attention mask), then L2
//! normalisation — the sentence-transformers recipe. Loads checkpoints with and without the
//! `bert.` key prefix.

use candle_transformers::models::bert::{BertModel, Config};
use tokenizers::Tokenizer;

use super::hf::{self, ModelFiles};
use super::{EncoderIdentity, TextEncoder};
use crate::BrainError;

/// A loaded BERT sentence encoder.
pub(crate) struct BertEncoder {
    model: BertModel,
    tokenizer: Tokenizer,
    pad_id: u32,
    identity: EncoderIdentity,
}

impl BertEncoder {
    pub fn load(mut files: ModelFiles, prompt_template: String) -> Result<Self, BrainError> {
        let cfg: Config = files.parse_config(None)?;
        let vb = files.var_builder()?;
        let vb = if vb.contains_tensor("bert.embeddings.word_embeddings.weight") {
            vb.pp("bert")
        } else {
            vb
        };
        let model = BertModel::load(vb, &cfg).map_err(|e| files.err(format!("weights: {e}")))?;
        let tokenizer = files.take_tokenizer(cfg.max_position_embeddings)?;
        let identity = files.identity(cfg.hidden_size, prompt_template);
        Ok(Self {
            model,
            tokenizer,
            pad_id: cfg.pad_token_id as u32,
            identity,
        })
    }
}

impl TextEncoder for BertEncoder {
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
        let type_ids = batch.ids.zeros_like()?;
        let hidden = self
            .model
            .forward(&batch.ids, &type_ids, Some(&batch.mask))?;
        hf::l2_rows(&hf::mean_pool(&hidden, &batch.mask)?)
    }
}
