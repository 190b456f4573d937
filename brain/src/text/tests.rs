//! Unit tests: each loader on a tiny checkpoint with the real tensor names, the embedded
//! encoders, the cache, and the error texts.

use std::path::Path;

use super::tiny::{self, TempDir};
use super::*;

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn norm(a: &[f32]) -> f32 {
    a.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// Loads `dir` as `kind` and checks shapes, finiteness, normalisation, different texts →
/// different vectors, same text → identical, and batch (padded) = alone (unpadded).
fn check_tiny(kind: EncoderKind, dir: &Path, dim: usize) {
    let mut enc = load(&EncoderConfig::new(kind).with_dir(dir)).expect("load tiny checkpoint");
    assert_eq!(enc.dim(), dim);
    let id = enc.identity().clone();
    assert_eq!(id.dim, dim);
    assert!(id.name.starts_with(&format!("{kind}:")), "{}", id.name);
    assert_eq!(id.source, dir.display().to_string());
    let bytes = std::fs::read(dir.join("model.safetensors")).expect("read weights");
    assert_eq!(id.weights_sha256, hf::sha256_hex(&bytes));
    assert_eq!(id.weights_sha256.len(), 64);
    assert_eq!(id.prompt_template, kind.default_prompt_template());

    let texts = [
        "softly grasp the cup",
        "strongly grasp the cup",
        "softly grasp the cup",
        "grasp",
    ];
    let e = enc.embed(&texts).expect("embed");
    assert_eq!(e.len(), texts.len());
    for v in &e {
        assert_eq!(v.len(), dim);
        assert!(v.iter().all(|x| x.is_finite()), "non-finite: {v:?}");
        assert!((norm(v) - 1.0).abs() < 1e-5, "not unit: {}", norm(v));
    }
    assert!(
        max_abs_diff(&e[0], &e[1]) > 1e-3,
        "{kind}: softly and strongly embed the same"
    );
    assert!(cosine(&e[0], &e[1]) < 0.99999);
    assert_eq!(
        e[0], e[2],
        "{kind}: same text, same batch, different vectors"
    );
    // A second call, and the short text alone (no padding), agree with the padded batch.
    let again = enc.embed(&["softly grasp the cup"]).expect("embed again");
    assert!(
        max_abs_diff(&again[0], &e[0]) < 1e-5,
        "{kind}: batch vs alone differ"
    );
    let alone = enc.embed(&["grasp"]).expect("embed short");
    assert!(
        max_abs_diff(&alone[0], &e[3]) < 1e-5,
        "{kind}: padding changed the result"
    );
    assert!(enc.embed(&[]).expect("embed nothing").is_empty());
}

#[test]
fn text_tiny_bert_minilm_layout() {
    let d = TempDir::new("bert");
    tiny::write_bert(&d.0, "");
    check_tiny(EncoderKind::Bert, &d.0, 32);
}

#[test]
fn text_tiny_bert_prefixed_layout() {
    let d = TempDir::new("bertp");
    tiny::write_bert(&d.0, "bert.");
    check_tiny(EncoderKind::Bert, &d.0, 32);
}

#[test]
fn text_tiny_distilbert() {
    let d = TempDir::new("distilbert");
    tiny::write_distilbert(&d.0);
    check_tiny(EncoderKind::Distilbert, &d.0, 32);
}

#[test]
fn text_tiny_modernbert() {
    let d = TempDir::new("modernbert");
    tiny::write_modernbert(&d.0);
    check_tiny(EncoderKind::Modernbert, &d.0, 32);
}

#[test]
fn text_tiny_clip() {
    let d = TempDir::new("clip");
    tiny::write_clip(&d.0);
    check_tiny(EncoderKind::Clip, &d.0, tiny::CLIP_PROJ);
    // The template is applied: "{}" and the CLIP-style prefix give different vectors.
    let plain = EncoderConfig {
        prompt_template: "{}".into(),
        ..EncoderConfig::new(EncoderKind::Clip).with_dir(&d.0)
    };
    let a = load(&plain)
        .expect("load")
        .embed(&["the cup"])
        .expect("embed");
    let b = load(&EncoderConfig::new(EncoderKind::Clip).with_dir(&d.0))
        .expect("load")
        .embed(&["the cup"])
        .expect("embed");
    assert!(max_abs_diff(&a[0], &b[0]) > 1e-3);
}

#[test]
fn text_tiny_siglip() {
    let d = TempDir::new("siglip");
    tiny::write_siglip(&d.0);
    check_tiny(EncoderKind::Siglip, &d.0, 32);
}

#[test]
fn text_tiny_wrong_layout_is_an_encoder_error() {
    // A DistilBERT folder is not a ModernBERT one: clear error naming the folder.
    let d = TempDir::new("wrong");
    tiny::write_distilbert(&d.0);
    let err = load(&EncoderConfig::new(EncoderKind::Modernbert).with_dir(&d.0))
        .err()
        .expect("must fail");
    let msg = err.to_string();
    assert!(matches!(err, BrainError::Encoder(_)), "{msg}");
    assert!(msg.contains(&d.0.display().to_string()), "{msg}");
}

#[test]
fn text_missing_folder_names_path_and_fallback() {
    let dir = std::env::temp_dir().join("bilat-text-does-not-exist-xyz");
    let err = load(&EncoderConfig::new(EncoderKind::Siglip).with_dir(&dir))
        .err()
        .expect("fails");
    let msg = err.to_string();
    assert!(matches!(err, BrainError::Encoder(_)), "{msg}");
    assert!(msg.contains(&dir.display().to_string()), "{msg}");
    assert!(
        msg.contains("model.safetensors") && msg.contains("tokenizer.json"),
        "{msg}"
    );
    assert!(msg.contains("hashed"), "{msg}");
    assert!(
        msg.contains("huggingface-cli download google/siglip-base-patch16-224"),
        "{msg}"
    );
    assert!(msg.contains("--encoder-dir"), "{msg}");
}

#[test]
fn text_partial_folder_names_missing_file() {
    let d = TempDir::new("partial");
    tiny::write_bert(&d.0, "");
    std::fs::remove_file(d.0.join("tokenizer.json")).expect("rm");
    let msg = load(&EncoderConfig::new(EncoderKind::Bert).with_dir(&d.0))
        .err()
        .expect("fails")
        .to_string();
    assert!(msg.contains("lacks tokenizer.json"), "{msg}");
    assert!(msg.contains("hashed"), "{msg}");
}

#[test]
fn text_hf_cache_search() {
    let hub = TempDir::new("hub");
    // Empty cache: the error names where it looked.
    let msg = locate_in(EncoderKind::Bert, None, Some(&hub.0))
        .expect_err("fails")
        .to_string();
    let expect = hub
        .0
        .join("models--sentence-transformers--all-MiniLM-L6-v2")
        .join("snapshots");
    assert!(msg.contains(&expect.display().to_string()), "{msg}");
    assert!(
        msg.contains("hashed") && msg.contains("huggingface-cli download"),
        "{msg}"
    );
    // An incomplete older snapshot and a complete one named by refs/main.
    let base = hub
        .0
        .join("models--sentence-transformers--all-MiniLM-L6-v2");
    let old = base.join("snapshots").join("aaaa");
    let good = base.join("snapshots").join("bbbb");
    std::fs::create_dir_all(&old).expect("mkdir");
    std::fs::write(old.join("config.json"), "{}").expect("write");
    std::fs::create_dir_all(&good).expect("mkdir");
    tiny::write_bert(&good, "");
    std::fs::create_dir_all(base.join("refs")).expect("mkdir");
    std::fs::write(base.join("refs").join("main"), "bbbb\n").expect("write");
    let found = locate_in(EncoderKind::Bert, None, Some(&hub.0)).expect("found");
    assert_eq!(found, good);
    let files = hf::ModelFiles::new(EncoderKind::Bert, &found).expect("files");
    let enc = bert::BertEncoder::load(files, "{}".into()).expect("load");
    assert_eq!(
        enc.identity().name,
        "bert:sentence-transformers/all-MiniLM-L6-v2"
    );
    // DistilBERT is looked up under both of its repo names.
    let looked = candidate_dirs_in(&hub.0, EncoderKind::Distilbert);
    assert_eq!(looked.len(), 2, "{looked:?}");
}

#[test]
fn text_available_lists_every_kind() {
    let a = available();
    assert_eq!(a.len(), EncoderKind::ALL.len());
    for (x, k) in a.iter().zip(EncoderKind::ALL) {
        assert_eq!(x.kind, k);
        assert!(!x.note.is_empty());
        if k.needs_files() {
            assert!(!x.looked.is_empty() || hf_hub_cache().is_none());
            if x.found.is_none() {
                assert!(x.note.contains("hashed"), "{}", x.note);
            }
        } else {
            assert!(x.found.is_none() && x.looked.is_empty());
        }
    }
}

#[test]
fn text_hashed_separates_wordings_and_is_deterministic() {
    let mut enc = load(&EncoderConfig::default()).expect("hashed needs no files");
    assert_eq!(enc.dim(), 256);
    let id = enc.identity().clone();
    assert_eq!(id.name, "hashed-ngram-256");
    assert_eq!(id.source, "embedded");
    assert_eq!(id.weights_sha256.len(), 64);
    let e = enc
        .embed(&[
            "softly grasp the cup",
            "strongly grasp the cup",
            "softly grasp the cup",
            "Softly  grasp the cup!",
        ])
        .expect("embed");
    let c = cosine(&e[0], &e[1]);
    assert!(c < 0.9 && c > 0.2, "softly vs strongly cosine {c}");
    assert!((cosine(&e[0], &e[2]) - 1.0).abs() < 1e-6);
    assert_eq!(e[0], e[2]);
    assert_eq!(e[0], e[3], "lower-cased, punctuation and spacing ignored");
    for v in &e {
        assert!((norm(v) - 1.0).abs() < 1e-5);
    }
    // Hand-computed (FNV-1a 64): "w:a" -> bucket 31, sign +; "t:^a$" -> bucket 26, sign -.
    let a = HashedEncoder::embed_text("a");
    let s = std::f32::consts::FRAC_1_SQRT_2;
    for (i, x) in a.iter().enumerate() {
        let want = match i {
            31 => s,
            26 => -s,
            _ => 0.0,
        };
        assert!((x - want).abs() < 1e-6, "bucket {i}: {x} != {want}");
    }
    assert_eq!(hashed::fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(hashed::fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    // No text, no words: the zero vector (cosine 0 by definition).
    assert!(HashedEncoder::embed_text(" !? ").iter().all(|x| *x == 0.0));
}

#[test]
fn text_none_has_dimension_zero() {
    let mut enc = load(&EncoderConfig::new(EncoderKind::None)).expect("none");
    assert_eq!(enc.dim(), 0);
    assert_eq!(enc.identity().dim, 0);
    assert_eq!(enc.identity().name, "none");
    let e = enc.embed(&["a", "b"]).expect("embed");
    assert_eq!(e, vec![Vec::<f32>::new(), Vec::new()]);
}

#[test]
fn text_bad_template_rejected() {
    for t in ["no slot", "{} and {}"] {
        let cfg = EncoderConfig {
            prompt_template: t.into(),
            ..EncoderConfig::default()
        };
        assert!(
            matches!(load(&cfg).err(), Some(BrainError::Config(_))),
            "{t}"
        );
    }
    let cfg = EncoderConfig {
        prompt_template: "robot: {}".into(),
        ..EncoderConfig::default()
    };
    let v = load(&cfg).expect("ok").embed(&["cup"]).expect("embed");
    assert_eq!(v[0], HashedEncoder::embed_text("robot: cup"));
}

/// Counts calls.
struct Counting {
    id: EncoderIdentity,
    calls: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl TextEncoder for Counting {
    fn identity(&self) -> &EncoderIdentity {
        &self.id
    }
    fn dim(&self) -> usize {
        2
    }
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError> {
        self.calls
            .fetch_add(texts.len(), std::sync::atomic::Ordering::SeqCst);
        Ok(texts.iter().map(|t| vec![t.len() as f32, 1.0]).collect())
    }
}

#[test]
fn text_cache_embeds_each_distinct_text_once() {
    let calls = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let id = EncoderIdentity {
        name: "counting".into(),
        source: "test".into(),
        weights_sha256: String::new(),
        dim: 2,
        prompt_template: "{}".into(),
    };
    let mut cache = EmbeddingCache::new(Box::new(Counting {
        id: id.clone(),
        calls: calls.clone(),
    }));
    assert_eq!(cache.identity(), &id);
    assert_eq!(cache.dim(), 2);
    for t in [
        "softly", "strongly", "softly", "softly", "strongly", "gently",
    ] {
        let v = cache.get(t).expect("get").to_vec();
        assert_eq!(v, vec![t.len() as f32, 1.0]);
    }
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 3);
    cache
        .prefetch(&["gently", "new", "new", "other"])
        .expect("prefetch");
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 5);
    assert_eq!(cache.len(), 5);
    cache.get("other").expect("get");
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 5);
}

#[test]
fn text_cosine_basics() {
    assert!((cosine(&[1.0, 0.0], &[2.0, 0.0]) - 1.0).abs() < 1e-7);
    assert!(cosine(&[1.0, 0.0], &[0.0, 3.0]).abs() < 1e-7);
    assert!((cosine(&[1.0, 1.0], &[-1.0, -1.0]) + 1.0).abs() < 1e-7);
    assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
    assert_eq!(cosine(&[], &[]), 0.0);
}

#[test]
fn text_kind_names_round_trip() {
    for k in EncoderKind::ALL {
        let s = serde_json::to_string(&k).expect("json");
        assert_eq!(s, format!("\"{}\"", k.name()));
        let back: EncoderKind = serde_json::from_str(&s).expect("json");
        assert_eq!(back, k);
        let v = <EncoderKind as clap::ValueEnum>::from_str(k.name(), false).expect("clap");
        assert_eq!(v, k);
    }
    assert_eq!(
        EncoderKind::from_identity_name("hashed-ngram-256"),
        Some(EncoderKind::Hashed)
    );
    assert_eq!(
        EncoderKind::from_identity_name("none"),
        Some(EncoderKind::None)
    );
    assert_eq!(
        EncoderKind::from_identity_name("bert:sentence-transformers/all-MiniLM-L6-v2"),
        Some(EncoderKind::Bert)
    );
    assert_eq!(
        EncoderKind::from_identity_name("siglip:x"),
        Some(EncoderKind::Siglip)
    );
    assert_eq!(
        EncoderKind::from_identity_name("hashed"),
        Some(EncoderKind::Hashed)
    );
    assert_eq!(EncoderKind::from_identity_name("gpt"), None);
}

#[test]
fn a_centred_cache_returns_embeddings_minus_the_center() {
    let mut raw = EmbeddingCache::new(load(&EncoderConfig::default()).expect("hashed"));
    let (a, b) = ("softly grasp the cup", "strongly grasp the cup");
    let ea = raw.get(a).expect("embed").to_vec();
    let eb = raw.get(b).expect("embed").to_vec();
    let mean: Vec<f32> = ea.iter().zip(&eb).map(|(x, y)| (x + y) / 2.0).collect();
    let mut c = EmbeddingCache::new(load(&EncoderConfig::default()).expect("hashed"));
    c.get(a).expect("embed"); // stored before the center is set: must not survive it
    c.set_center(mean.clone()).expect("right length");
    assert_eq!(c.center(), &mean[..]);
    let ca = c.get(a).expect("embed").to_vec();
    c.prefetch(&[b]).expect("prefetch");
    let cb = c.get(b).expect("embed").to_vec();
    for i in 0..ca.len() {
        assert!((ca[i] - (ea[i] - mean[i])).abs() < 1e-7);
        // Two instructions: centred, they point in opposite directions.
        assert!((ca[i] + cb[i]).abs() < 1e-6);
    }
    assert!(c.set_center(vec![0.0; 3]).is_err(), "wrong length refused");
    c.set_center(Vec::new()).expect("none");
    assert_eq!(c.get(a).expect("embed"), &ea[..]);
}
