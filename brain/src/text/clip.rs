//! `clip`: the CLIP text model (e.g. `openai/clip-vit-base-patch32`) with candle-transformers'
//! `clip::text_model`, pooled at the EOS token and passed through `text_projection`, then L2
//! normalised (as CLIP compares texts and images). Each text runs unpadded, one at a time, so the
//! EOS token is the last one (what Hugging Face's pooling picks for its tokenizer's output); the
//! default prompt template is the CLIP-style `"a photo of {}"`.

use candle_core::{IndexOp, Tensor};
use candle_nn::{Linear, Module};
use candle_transformers::models::clip::text_model::{
    Activation, ClipTextConfig, ClipTextTransformer,
};
use tokenizers::Tokenizer;

use super::hf::{self, ModelFiles};
use super::{EncoderIdentity, TextEncoder, apply_template};
use crate::BrainError;

/// A loaded CLIP text encoder.
pub(crate) struct ClipEncoder {
    text: ClipTextTransformer,
    projection: Linear,
    tokenizer: Tokenizer,
    identity: EncoderIdentity,
}

impl ClipEncoder {
    pub fn load(mut files: ModelFiles, prompt_template: String) -> Result<Self, BrainError> {
        let tc = files
            .config
            .get("text_config")
            .cloned()
            .ok_or_else(|| files.err("config.json has no \"text_config\" object"))?;
        let act = tc
            .get("hidden_act")
            .and_then(serde_json::Value::as_str)
            .unwrap_or("quick_gelu");
        if act != "quick_gelu" {
            return Err(files.err(format!(
                "text_config.hidden_act {act:?}: candle's CLIP supports only quick_gelu"
            )));
        }
        let hidden = hf::cfg_usize(&files, &tc, "hidden_size")?;
        let projection_dim = hf::cfg_usize(&files, &tc, "projection_dim")
            .or_else(|_| hf::cfg_usize(&files, &files.config, "projection_dim"))?;
        let cfg = ClipTextConfig {
            vocab_size: hf::cfg_usize(&files, &tc, "vocab_size")?,
            embed_dim: hidden,
            activation: Activation::QuickGelu,
            intermediate_size: hf::cfg_usize(&files, &tc, "intermediate_size")?,
            max_position_embeddings: hf::cfg_usize(&files, &tc, "max_position_embeddings")?,
            pad_with: None,
            num_hidden_layers: hf::cfg_usize(&files, &tc, "num_hidden_layers")?,
            num_attention_heads: hf::cfg_usize(&files, &tc, "num_attention_heads")?,
            projection_dim,
        };
        let vb = files.var_builder()?;
        let text = ClipTextTransformer::new(vb.pp("text_model"), &cfg)
            .map_err(|e| files.err(format!("weights: {e}")))?;
        let projection =
            candle_nn::linear_no_bias(hidden, projection_dim, vb.pp("text_projection"))
                .map_err(|e| files.err(format!("weights: {e}")))?;
        let tokenizer = files.take_tokenizer(cfg.max_position_embeddings)?;
        let identity = files.identity(projection_dim, prompt_template);
        Ok(Self {
            text,
            projection,
            tokenizer,
            identity,
        })
    }

    fn embed_one(&self, text: &str) -> Result<Tensor, BrainError> {
        let batch = hf::tokenize(&self.tokenizer, &[text.to_owned()], 0, None)?;
        let n = batch.lens[0];
        if n == 0 {
            return Err(BrainError::Encoder(format!(
                "clip: {text:?} gave no tokens"
            )));
        }
        let seq = self.text.forward_with_mask(&batch.ids, usize::MAX)?; // [1, L, H]
        let eos = seq.i((.., n - 1, ..))?; // [1, H]
        Ok(self.projection.forward(&eos)?)
    }
}

impl TextEncoder for ClipEncoder {
    fn identity(&self) -> &EncoderIdentity {
        &self.identity
    }
    fn dim(&self) -> usize {
        self.identity.dim
    }
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError> {
        let mut out = Vec::with_capacity(texts.len());
        for t in texts {
            let t = apply_template(&self.identity.prompt_template, t);
            out.extend(hf::l2_rows(&self.embed_one(&t)?)?);
        }
        Ok(out)
    }
}
