//! Test helper: writes tiny Hugging Face model folders (real config keys, real tensor names,
//! random small weights, a real `tokenizer.json`) so each loader is exercised on the same layout
//! as the published checkpoints.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, tensor::TensorView};
use serde_json::json;
use tokenizers::Tokenizer;
use tokenizers::models::wordlevel::WordLevel;
use tokenizers::normalizers::Lowercase;
use tokenizers::pre_tokenizers::whitespace::Whitespace;
use tokenizers::processors::bert::BertProcessing;

/// The tiny vocabulary (ids are positions).
pub const VOCAB: [&str; 16] = [
    "[PAD]", "[UNK]", "[CLS]", "[SEP]", "softly", "strongly", "gently", "grasp", "the", "cup", "a",
    "photo", "of", "pick", "up", "place",
];
pub const V: usize = VOCAB.len();

/// A fresh temp folder (removed on drop).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("bilat-text-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("create temp dir");
        Self(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Named tensors with deterministic pseudo-random values.
struct Weights {
    tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    state: u64,
}

impl Weights {
    fn new(seed: u64) -> Self {
        Self {
            tensors: Vec::new(),
            state: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1,
        }
    }
    fn rand(&mut self) -> f32 {
        self.state ^= self.state << 13;
        self.state ^= self.state >> 7;
        self.state ^= self.state << 17;
        ((self.state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    /// Random in [-0.3, 0.3].
    fn w(&mut self, name: &str, shape: &[usize]) {
        let n = shape.iter().product();
        let v = (0..n).map(|_| 0.3 * self.rand()).collect();
        self.tensors.push((name.to_owned(), shape.to_vec(), v));
    }
    /// Layer-norm gain: 1 ± 0.1.
    fn ln_w(&mut self, name: &str, h: usize) {
        let v = (0..h).map(|_| 1.0 + 0.1 * self.rand()).collect();
        self.tensors.push((name.to_owned(), vec![h], v));
    }
    fn linear(&mut self, p: &str, out: usize, inp: usize, bias: bool) {
        self.w(&format!("{p}.weight"), &[out, inp]);
        if bias {
            self.w(&format!("{p}.bias"), &[out]);
        }
    }
    fn layer_norm(&mut self, p: &str, h: usize, bias: bool) {
        self.ln_w(&format!("{p}.weight"), h);
        if bias {
            self.w(&format!("{p}.bias"), &[h]);
        }
    }
    fn save(&self, path: &Path) {
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(n, s, v)| {
                (
                    n.clone(),
                    s.clone(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            })
            .collect();
        let views: Vec<(String, TensorView<'_>)> = bytes
            .iter()
            .map(|(n, s, b)| {
                (
                    n.clone(),
                    TensorView::new(Dtype::F32, s.clone(), b).expect("view"),
                )
            })
            .collect();
        safetensors::serialize_to_file(views, None, path).expect("write safetensors");
    }
}

/// A WordLevel tokenizer over [`VOCAB`], lower-casing, whitespace split, `[CLS] … [SEP]`.
fn write_tokenizer(dir: &Path) {
    let vocab: HashMap<&str, u32> = VOCAB
        .iter()
        .enumerate()
        .map(|(i, w)| (*w, i as u32))
        .collect();
    let vocab_path = dir.join("vocab-wordlevel.json");
    std::fs::write(&vocab_path, serde_json::to_vec(&vocab).expect("json")).expect("write vocab");
    let model = WordLevel::from_file(vocab_path.to_str().expect("utf-8 path"), "[UNK]".into())
        .expect("wordlevel");
    let mut tok = Tokenizer::new(model);
    tok.with_normalizer(Some(Lowercase)).expect("normalizer");
    tok.with_pre_tokenizer(Some(Whitespace));
    tok.with_post_processor(Some(BertProcessing::new(
        ("[SEP]".into(), 3),
        ("[CLS]".into(), 2),
    )));
    tok.save(dir.join("tokenizer.json"), false)
        .expect("save tokenizer");
    std::fs::remove_file(vocab_path).expect("rm vocab");
}

fn write_config(dir: &Path, v: &serde_json::Value) {
    std::fs::write(
        dir.join("config.json"),
        serde_json::to_vec_pretty(v).expect("json"),
    )
    .expect("write config");
}

const H: usize = 32;
const I: usize = 64;
const HEADS: usize = 2;
const LAYERS: usize = 2;

/// BERT (MiniLM layout when `prefix` is empty, `bert-base-uncased` layout with `"bert."`).
pub fn write_bert(dir: &Path, prefix: &str) {
    let p = 32;
    write_config(
        dir,
        &json!({
            "architectures": ["BertModel"], "attention_probs_dropout_prob": 0.1,
            "gradient_checkpointing": false, "hidden_act": "gelu", "hidden_dropout_prob": 0.1,
            "hidden_size": H, "initializer_range": 0.02, "intermediate_size": I,
            "layer_norm_eps": 1e-12, "max_position_embeddings": p, "model_type": "bert",
            "num_attention_heads": HEADS, "num_hidden_layers": LAYERS, "pad_token_id": 0,
            "position_embedding_type": "absolute", "transformers_version": "4.8.2",
            "type_vocab_size": 2, "use_cache": true, "vocab_size": V
        }),
    );
    let mut w = Weights::new(1);
    w.w(
        &format!("{prefix}embeddings.word_embeddings.weight"),
        &[V, H],
    );
    w.w(
        &format!("{prefix}embeddings.position_embeddings.weight"),
        &[p, H],
    );
    w.w(
        &format!("{prefix}embeddings.token_type_embeddings.weight"),
        &[2, H],
    );
    w.layer_norm(&format!("{prefix}embeddings.LayerNorm"), H, true);
    for l in 0..LAYERS {
        let b = format!("{prefix}encoder.layer.{l}");
        for n in ["query", "key", "value"] {
            w.linear(&format!("{b}.attention.self.{n}"), H, H, true);
        }
        w.linear(&format!("{b}.attention.output.dense"), H, H, true);
        w.layer_norm(&format!("{b}.attention.output.LayerNorm"), H, true);
        w.linear(&format!("{b}.intermediate.dense"), I, H, true);
        w.linear(&format!("{b}.output.dense"), H, I, true);
        w.layer_norm(&format!("{b}.output.LayerNorm"), H, true);
    }
    w.linear(&format!("{prefix}pooler.dense"), H, H, true);
    w.save(&dir.join("model.safetensors"));
    write_tokenizer(dir);
}

/// DistilBERT in the `distilbert-base-uncased` (DistilBertForMaskedLM) layout.
pub fn write_distilbert(dir: &Path) {
    let p = 32;
    write_config(
        dir,
        &json!({
            "activation": "gelu", "architectures": ["DistilBertForMaskedLM"],
            "attention_dropout": 0.1, "dim": H, "dropout": 0.1, "hidden_dim": I,
            "initializer_range": 0.02, "max_position_embeddings": p, "model_type": "distilbert",
            "n_heads": HEADS, "n_layers": LAYERS, "pad_token_id": 0, "qa_dropout": 0.1,
            "seq_classif_dropout": 0.2, "sinusoidal_pos_embds": false, "tie_weights_": true,
            "transformers_version": "4.10.0.dev0", "vocab_size": V
        }),
    );
    let mut w = Weights::new(2);
    w.w("distilbert.embeddings.word_embeddings.weight", &[V, H]);
    w.w("distilbert.embeddings.position_embeddings.weight", &[p, H]);
    w.layer_norm("distilbert.embeddings.LayerNorm", H, true);
    for l in 0..LAYERS {
        let b = format!("distilbert.transformer.layer.{l}");
        for n in ["q_lin", "k_lin", "v_lin", "out_lin"] {
            w.linear(&format!("{b}.attention.{n}"), H, H, true);
        }
        w.layer_norm(&format!("{b}.sa_layer_norm"), H, true);
        w.linear(&format!("{b}.ffn.lin1"), I, H, true);
        w.linear(&format!("{b}.ffn.lin2"), H, I, true);
        w.layer_norm(&format!("{b}.output_layer_norm"), H, true);
    }
    w.linear("vocab_transform", H, H, true);
    w.layer_norm("vocab_layer_norm", H, true);
    w.w("vocab_projector.bias", &[V]);
    w.save(&dir.join("model.safetensors"));
    write_tokenizer(dir);
}

/// ModernBERT in the `answerdotai/ModernBERT-base` (ModernBertForMaskedLM) layout: layer 0 is
/// global attention without `attn_norm`, layer 1 local (sliding window).
pub fn write_modernbert(dir: &Path) {
    let (p, i) = (64, 48);
    write_config(
        dir,
        &json!({
            "architectures": ["ModernBertForMaskedLM"], "attention_bias": false,
            "attention_dropout": 0.0, "bos_token_id": 2, "classifier_activation": "gelu",
            "classifier_bias": false, "classifier_dropout": 0.0, "classifier_pooling": "mean",
            "cls_token_id": 2, "decoder_bias": true, "deterministic_flash_attn": false,
            "embedding_dropout": 0.0, "eos_token_id": 3, "global_attn_every_n_layers": 3,
            "global_rope_theta": 160_000.0, "gradient_checkpointing": false,
            "hidden_activation": "gelu", "hidden_size": H, "initializer_cutoff_factor": 2.0,
            "initializer_range": 0.02, "intermediate_size": i, "layer_norm_eps": 1e-05,
            "local_attention": 8, "local_rope_theta": 10_000.0, "max_position_embeddings": p,
            "mlp_bias": false, "mlp_dropout": 0.0, "model_type": "modernbert", "norm_bias": false,
            "norm_eps": 1e-05, "num_attention_heads": HEADS, "num_hidden_layers": LAYERS,
            "pad_token_id": 0, "position_embedding_type": "absolute", "sep_token_id": 3,
            "tie_word_embeddings": true, "torch_dtype": "float32",
            "transformers_version": "4.47.0.dev0", "vocab_size": V
        }),
    );
    let mut w = Weights::new(3);
    w.w("model.embeddings.tok_embeddings.weight", &[V, H]);
    w.layer_norm("model.embeddings.norm", H, false);
    for l in 0..LAYERS {
        let b = format!("model.layers.{l}");
        if l > 0 {
            w.layer_norm(&format!("{b}.attn_norm"), H, false);
        }
        w.linear(&format!("{b}.attn.Wqkv"), 3 * H, H, false);
        w.linear(&format!("{b}.attn.Wo"), H, H, false);
        w.layer_norm(&format!("{b}.mlp_norm"), H, false);
        w.linear(&format!("{b}.mlp.Wi"), 2 * i, H, false);
        w.linear(&format!("{b}.mlp.Wo"), H, i, false);
    }
    w.layer_norm("model.final_norm", H, false);
    w.linear("head.dense", H, H, false);
    w.layer_norm("head.norm", H, false);
    w.w("decoder.bias", &[V]);
    w.save(&dir.join("model.safetensors"));
    write_tokenizer(dir);
}

/// The CLIP/SigLIP text-encoder layers (`text_model.encoder.layers.N…`).
fn clip_like_layers(w: &mut Weights) {
    for l in 0..LAYERS {
        let b = format!("text_model.encoder.layers.{l}");
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            w.linear(&format!("{b}.self_attn.{n}"), H, H, true);
        }
        w.layer_norm(&format!("{b}.layer_norm1"), H, true);
        w.linear(&format!("{b}.mlp.fc1"), I, H, true);
        w.linear(&format!("{b}.mlp.fc2"), H, I, true);
        w.layer_norm(&format!("{b}.layer_norm2"), H, true);
    }
}

/// Projection width of the tiny CLIP.
pub const CLIP_PROJ: usize = 24;

/// CLIP in the `openai/clip-vit-base-patch32` (CLIPModel) layout; text tower only plus
/// `logit_scale` (vision weights are not read by the text encoder).
pub fn write_clip(dir: &Path) {
    let p = 16;
    write_config(
        dir,
        &json!({
            "architectures": ["CLIPModel"], "initializer_factor": 1.0,
            "logit_scale_init_value": 2.6592, "model_type": "clip", "projection_dim": CLIP_PROJ,
            "text_config": {
                "attention_dropout": 0.0, "bos_token_id": 2, "eos_token_id": 3,
                "hidden_act": "quick_gelu", "hidden_size": H, "initializer_factor": 1.0,
                "initializer_range": 0.02, "intermediate_size": I, "layer_norm_eps": 1e-05,
                "max_position_embeddings": p, "model_type": "clip_text_model",
                "num_attention_heads": HEADS, "num_hidden_layers": LAYERS, "pad_token_id": 0,
                "projection_dim": CLIP_PROJ, "vocab_size": V
            },
            "vision_config": {
                "hidden_act": "quick_gelu", "hidden_size": H, "image_size": 32,
                "intermediate_size": I, "model_type": "clip_vision_model",
                "num_attention_heads": HEADS, "num_hidden_layers": 1, "patch_size": 16,
                "projection_dim": CLIP_PROJ
            }
        }),
    );
    let mut w = Weights::new(4);
    w.w("text_model.embeddings.token_embedding.weight", &[V, H]);
    w.w("text_model.embeddings.position_embedding.weight", &[p, H]);
    clip_like_layers(&mut w);
    w.layer_norm("text_model.final_layer_norm", H, true);
    w.linear("text_projection", CLIP_PROJ, H, false);
    w.w("logit_scale", &[]);
    w.save(&dir.join("model.safetensors"));
    write_tokenizer(dir);
}

/// SigLIP in the `google/siglip-base-patch16-224` (SiglipModel) layout; text tower plus
/// `logit_scale`/`logit_bias`.
pub fn write_siglip(dir: &Path) {
    let p = 16;
    write_config(
        dir,
        &json!({
            "architectures": ["SiglipModel"], "initializer_factor": 1.0, "model_type": "siglip",
            "text_config": {
                "hidden_act": "gelu_pytorch_tanh", "hidden_size": H, "intermediate_size": I,
                "layer_norm_eps": 1e-06, "max_position_embeddings": p,
                "model_type": "siglip_text_model", "num_attention_heads": HEADS,
                "num_hidden_layers": LAYERS, "pad_token_id": 0, "vocab_size": V
            },
            "vision_config": {
                "hidden_size": H, "image_size": 32, "intermediate_size": I,
                "model_type": "siglip_vision_model", "num_attention_heads": HEADS,
                "num_hidden_layers": 1, "patch_size": 16
            }
        }),
    );
    let mut w = Weights::new(5);
    w.w("text_model.embeddings.token_embedding.weight", &[V, H]);
    w.w("text_model.embeddings.position_embedding.weight", &[p, H]);
    clip_like_layers(&mut w);
    w.layer_norm("text_model.final_layer_norm", H, true);
    w.linear("text_model.head", H, H, true);
    w.w("logit_scale", &[1]);
    w.w("logit_bias", &[1]);
    w.save(&dir.join("model.safetensors"));
    write_tokenizer(dir);
}
