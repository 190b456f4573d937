//! `siglip`: the SigLIP text tower (e.g. `google/siglip-base-patch16-224`) with
//! candle-transformers' `siglip::TextModel`: it pools the last token after the final layer norm
//! and applies the head. It takes no attention mask, so every text is padded with the pad token
//! to the model's fixed length (`text_config.max_position_embeddings`, 64), as SigLIP was
//! trained; the output is L2 normalised (as SigLIP compares texts and images). Needs a
//! `tokenizer.json` in the folder (the Hugging Face repo's SentencePiece model alone is not read).

use candle_nn::Module;
use candle_transformers::models::siglip::{TextConfig, TextModel};
use tokenizers::Tokenizer;

use super::hf::{self, ModelFiles};
use super::{EncoderIdentity, TextEncoder};
use crate::BrainError;

/// A loaded SigLIP text encoder.
pub(crate) struct SiglipEncoder {
    model: TextModel,
    tokenizer: Tokenizer,
    pad_id: u32,
    max_len: usize,
    identity: EncoderIdentity,
}

impl SiglipEncoder {
    pub fn load(mut files: ModelFiles, prompt_template: String) -> Result<Self, BrainError> {
        let cfg: TextConfig = files.parse_config(Some("text_config"))?;
        let vb = files.var_builder()?;
        let model = TextModel::new(&cfg, vb.pp("text_model"))
            .map_err(|e| files.err(format!("weights: {e}")))?;
        let tokenizer = files.take_tokenizer(cfg.max_position_embeddings)?;
        let identity = files.identity(cfg.hidden_size, prompt_template);
        Ok(Self {
            model,
            tokenizer,
            pad_id: cfg.pad_token_id,
            max_len: cfg.max_position_embeddings,
            identity,
        })
    }
}

impl TextEncoder for SiglipEncoder {
    fn identity(&self) -> &EncoderIdentity {
        &self.identity
    }
    fn dim(&self) -> usize {
        self.identity.dim
    }
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError> {
        let Some(batch) = hf::templated_batch(
            &self.tokenizer,
            &self.identity,
            texts,
            self.pad_id,
            Some(self.max_len),
        )?
        else {
            return Ok(Vec::new());
        };
        let pooled = self.model.forward(&batch.ids)?;
        hf::l2_rows(&pooled)
    }
}
