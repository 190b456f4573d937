//! Checkpoints: a folder with `model.safetensors` (the weights) and `checkpoint.json` (ACT
//! config, normalisation, text-encoder identity, robot spec, instructions seen in training,
//! training progress). Loading checks every part against the others and refuses a mismatch
//! with a message that says which.
//!
//! Both files are written to temporary names and renamed, so an interrupted save (Ctrl-C, a
//! crash) leaves the previous checkpoint intact.
//!
//! An **ensemble** is a folder with `ensemble.json` naming member checkpoint folders (relative
//! to it; `train --members K` writes `member-0` … `member-{K−1}`, one training seed each).
//! Members must agree in everything but their weights and training progress (same data, config,
//! encoder, robot), and serving averages their predictions. [`read_meta`] and [`load_members`]
//! take either kind of folder.

use std::path::{Path, PathBuf};

use bilat_schemas::robot::RobotSpec;
use candle_core::Device;
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::BrainError;
use crate::act::{Act, ActConfig};
use crate::dataset::{DatasetConfig, Normalization};
use crate::text::EncoderIdentity;

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;
/// Weights file name.
pub const WEIGHTS: &str = "model.safetensors";
/// Metadata file name.
pub const META: &str = "checkpoint.json";
/// The file that makes a folder an ensemble.
pub const ENSEMBLE: &str = "ensemble.json";

/// `ensemble.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct EnsembleFile {
    /// Member checkpoint folders, relative to the ensemble's folder.
    members: Vec<PathBuf>,
}

/// Everything but the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// [`FORMAT_VERSION`] at save time.
    pub format_version: u32,
    /// The model configuration (with data-derived sizes filled in).
    pub act: ActConfig,
    /// Normalisation of state and action.
    pub norm: Normalization,
    /// Text encoder the policy was trained with.
    pub encoder: EncoderIdentity,
    /// Robot the policy drives.
    pub spec: RobotSpec,
    /// Camera names, in input order.
    pub cameras: Vec<String>,
    /// Instructions seen in training.
    pub instructions: Vec<String>,
    /// How samples were cut.
    pub dataset: DatasetConfig,
    /// Optimiser steps taken.
    pub step: u64,
    /// Validation L1 at the last evaluation (normalised units), if any.
    pub val_l1: Option<f32>,
}

impl CheckpointMeta {
    /// Internal consistency: sizes of config, normalisation, spec and encoder agree.
    pub fn validate(&self) -> Result<(), BrainError> {
        let bad = |m: String| Err(BrainError::Checkpoint(m));
        if self.format_version != FORMAT_VERSION {
            return bad(format!(
                "format version {} (this build reads {FORMAT_VERSION})",
                self.format_version
            ));
        }
        self.act.validate()?;
        let d = self.spec.state_dim();
        let input = crate::dataset::input_dim(d, &self.dataset);
        if self.act.state_dim != input || self.act.action_dim != d {
            return bad(format!(
                "the model expects state/action of {}/{} values but the robot spec ({}) has {d} \
                 (state input {input})",
                self.act.state_dim, self.act.action_dim, self.spec.model
            ));
        }
        for (name, v) in [
            ("state_mean", &self.norm.state_mean),
            ("state_std", &self.norm.state_std),
            ("action_mean", &self.norm.action_mean),
            ("action_std", &self.norm.action_std),
        ] {
            if v.len() != d {
                return bad(format!(
                    "normalisation {name} has {} values, the robot has {d}",
                    v.len()
                ));
            }
        }
        if !self.norm.action_relative.is_empty() && self.norm.action_relative.len() != d {
            return bad(format!(
                "normalisation action_relative has {} values, the robot has {d}",
                self.norm.action_relative.len()
            ));
        }
        if !self.norm.language_mean.is_empty()
            && self.norm.language_mean.len() != self.act.language_dim
        {
            return bad(format!(
                "normalisation language_mean has {} values, the language token takes {}",
                self.norm.language_mean.len(),
                self.act.language_dim
            ));
        }
        if self.encoder.dim != self.act.language_dim {
            return bad(format!(
                "encoder {} gives {}-dim embeddings but the model's language token takes {}",
                self.encoder.name, self.encoder.dim, self.act.language_dim
            ));
        }
        if self.cameras.len() != self.act.cameras {
            return bad(format!(
                "{} camera names for a model with {} cameras",
                self.cameras.len(),
                self.act.cameras
            ));
        }
        Ok(())
    }

    /// Refuses an encoder other than the one the policy was trained with.
    pub fn check_encoder(&self, other: &EncoderIdentity) -> Result<(), BrainError> {
        if self.encoder.name != other.name
            || self.encoder.weights_sha256 != other.weights_sha256
            || self.encoder.prompt_template != other.prompt_template
        {
            return Err(BrainError::Checkpoint(format!(
                "the policy was trained with encoder {} ({}, weights {}, template {:?}); got {} ({}, weights {}, template {:?})",
                self.encoder.name,
                self.encoder.source,
                short(&self.encoder.weights_sha256),
                self.encoder.prompt_template,
                other.name,
                other.source,
                short(&other.weights_sha256),
                other.prompt_template
            )));
        }
        Ok(())
    }
}

fn short(h: &str) -> &str {
    &h[..h.len().min(12)]
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> BrainError + '_ {
    move |source| BrainError::Io {
        path: path.to_owned(),
        error: source,
    }
}

/// Saves weights and metadata into `dir` (created if needed), atomically per file.
pub fn save(dir: &Path, varmap: &VarMap, meta: &CheckpointMeta) -> Result<(), BrainError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let weights = dir.join(WEIGHTS);
    let tmp_w = dir.join(format!("{WEIGHTS}.tmp"));
    varmap.save(&tmp_w)?;
    let json =
        serde_json::to_string_pretty(meta).map_err(|e| BrainError::Checkpoint(e.to_string()))?;
    let meta_path = dir.join(META);
    let tmp_m = dir.join(format!("{META}.tmp"));
    std::fs::write(&tmp_m, json).map_err(io(&tmp_m))?;
    std::fs::rename(&tmp_w, &weights).map_err(io(&weights))?;
    std::fs::rename(&tmp_m, &meta_path).map_err(io(&meta_path))?;
    Ok(())
}

/// The checkpoint folders `dir` stands for: the members its `ensemble.json` lists, or `dir`
/// itself.
pub fn member_dirs(dir: &Path) -> Result<Vec<PathBuf>, BrainError> {
    let path = dir.join(ENSEMBLE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![dir.to_owned()]),
        Err(e) => return Err(io(&path)(e)),
    };
    let file: EnsembleFile = serde_json::from_str(&text).map_err(|e| {
        BrainError::Checkpoint(format!(
            "{}: not a valid ensemble list: {e}",
            path.display()
        ))
    })?;
    if file.members.is_empty() {
        return Err(BrainError::Checkpoint(format!(
            "{}: an ensemble needs at least one member",
            path.display()
        )));
    }
    Ok(file.members.iter().map(|m| dir.join(m)).collect())
}

/// Writes `dir/ensemble.json` naming `members` (folders inside `dir`, given relative to it).
pub fn write_ensemble(dir: &Path, members: &[PathBuf]) -> Result<(), BrainError> {
    let json = serde_json::to_string_pretty(&EnsembleFile {
        members: members.to_vec(),
    })
    .map_err(|e| BrainError::Checkpoint(e.to_string()))?;
    let path = dir.join(ENSEMBLE);
    let tmp = dir.join(format!("{ENSEMBLE}.tmp"));
    std::fs::write(&tmp, json).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io(&path))
}

/// Which part of two members' metadata differs, if any (weights and training progress may).
pub(crate) fn member_difference(a: &CheckpointMeta, b: &CheckpointMeta) -> Option<&'static str> {
    [
        (a.act != b.act, "model configuration"),
        (a.norm != b.norm, "normalisation (trained on other data?)"),
        (a.encoder != b.encoder, "text encoder"),
        (a.spec != b.spec, "robot"),
        (a.cameras != b.cameras, "cameras"),
        (a.instructions != b.instructions, "instructions"),
        (a.dataset != b.dataset, "dataset settings"),
    ]
    .into_iter()
    .find_map(|(differs, what)| differs.then_some(what))
}

/// Reads and validates the metadata of a checkpoint folder; for an ensemble, of its members,
/// which must agree (the first member's is returned).
pub fn read_meta(dir: &Path) -> Result<CheckpointMeta, BrainError> {
    let dirs = member_dirs(dir)?;
    let first = read_single_meta(&dirs[0])?;
    for d in &dirs[1..] {
        let m = read_single_meta(d)?;
        if let Some(what) = member_difference(&first, &m) {
            return Err(BrainError::Checkpoint(format!(
                "ensemble {}: member {} differs from {} in its {what}; an ensemble averages \
                 models trained on the same data with the same settings (`bilat-brain train \
                 --members K` trains one)",
                dir.display(),
                d.display(),
                dirs[0].display()
            )));
        }
    }
    Ok(first)
}

/// Reads and validates the metadata of one checkpoint folder.
fn read_single_meta(dir: &Path) -> Result<CheckpointMeta, BrainError> {
    let path = dir.join(META);
    let text = std::fs::read_to_string(&path).map_err(|e| {
        BrainError::Checkpoint(format!(
            "{}: {e} (is {} a checkpoint folder written by `bilat-brain train`?)",
            path.display(),
            dir.display()
        ))
    })?;
    let meta: CheckpointMeta = serde_json::from_str(&text).map_err(|e| {
        BrainError::Checkpoint(format!(
            "{}: not a valid checkpoint description: {e}",
            path.display()
        ))
    })?;
    meta.validate()?;
    Ok(meta)
}

/// A loaded policy.
pub struct Policy {
    /// Its metadata.
    pub meta: CheckpointMeta,
    /// The model.
    pub model: Act,
    /// Its variables (for further training).
    pub varmap: VarMap,
    /// Where it came from.
    pub dir: PathBuf,
}

/// Loads every member of a model folder (one for a plain checkpoint), after checking that
/// the members agree ([`read_meta`]).
pub fn load_members(dir: &Path, device: &Device) -> Result<Vec<Policy>, BrainError> {
    read_meta(dir)?;
    member_dirs(dir)?.iter().map(|d| load(d, device)).collect()
}

/// Loads a checkpoint: metadata, then a model of that config, then the weights into it. Missing
/// or mis-shaped tensors are refused with the tensor's name. An ensemble's folder is refused
/// ([`load_members`] loads it).
pub fn load(dir: &Path, device: &Device) -> Result<Policy, BrainError> {
    let members = member_dirs(dir)?;
    if members.len() != 1 || members[0] != dir {
        return Err(BrainError::Checkpoint(format!(
            "{} is an ensemble of {} members ({ENSEMBLE}), not one checkpoint: give one of its \
             member folders",
            dir.display(),
            members.len()
        )));
    }
    let meta = read_single_meta(dir)?;
    let mut varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
    let model = Act::new(&meta.act, vb)?;
    let weights = dir.join(WEIGHTS);
    varmap.load(&weights).map_err(|e| {
        BrainError::Checkpoint(format!(
            "{}: the weights do not match the model described in {META}: {e}",
            weights.display()
        ))
    })?;
    Ok(Policy {
        meta,
        model,
        varmap,
        dir: dir.to_owned(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::act::Backbone;
    use crate::text::{EncoderConfig, EncoderKind, load as load_encoder};

    fn meta() -> CheckpointMeta {
        let spec = RobotSpec::open_manipulator_x();
        let d = spec.state_dim();
        let encoder = load_encoder(&EncoderConfig::new(EncoderKind::Hashed))
            .expect("hashed")
            .identity()
            .clone();
        CheckpointMeta {
            format_version: FORMAT_VERSION,
            act: ActConfig {
                hidden: 16,
                heads: 2,
                encoder_layers: 1,
                decoder_layers: 1,
                cvae_layers: 1,
                feedforward: 32,
                chunk: 4,
                latent: 4,
                backbone: Backbone::Narrow {
                    channels: vec![4, 8],
                },
                image_height: 16,
                image_width: 16,
                cameras: 1,
                state_dim: d,
                action_dim: d,
                language_dim: encoder.dim,
                ..ActConfig::cpu()
            },
            norm: Normalization::identity(d),
            encoder,
            spec,
            cameras: vec!["overhead".into()],
            instructions: vec!["softly grasp the cup".into()],
            dataset: DatasetConfig::default(),
            step: 7,
            val_l1: Some(0.5),
        }
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("bilat-ckpt-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        d
    }

    #[test]
    fn a_saved_checkpoint_loads_with_identical_predictions() {
        let dir = tmp("roundtrip");
        let m = meta();
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
        let model = Act::new(&m.act, vb).expect("model");
        save(&dir, &varmap, &m).expect("save");
        let p = load(&dir, &Device::Cpu).expect("load");
        assert_eq!(p.meta, m);
        let d = m.spec.state_dim();
        let state =
            candle_core::Tensor::ones((1, d), candle_core::DType::F32, &Device::Cpu).expect("t");
        let images =
            candle_core::Tensor::full(0.5_f32, (1, 1, 3, 16, 16), &Device::Cpu).expect("t");
        let lang = candle_core::Tensor::full(0.1_f32, (1, m.encoder.dim), &Device::Cpu).expect("t");
        let a: Vec<f32> = model
            .predict(&state, &images, Some(&lang))
            .expect("p")
            .flatten_all()
            .expect("f")
            .to_vec1()
            .expect("v");
        let b: Vec<f32> = p
            .model
            .predict(&state, &images, Some(&lang))
            .expect("p")
            .flatten_all()
            .expect("f")
            .to_vec1()
            .expect("v");
        assert_eq!(a, b);
        std::fs::remove_dir_all(&dir).ok();
    }

    fn save_random(dir: &Path, m: &CheckpointMeta) {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
        Act::new(&m.act, vb).expect("model");
        save(dir, &varmap, m).expect("save");
    }

    #[test]
    fn an_ensemble_folder_names_members_that_must_agree() {
        let dir = tmp("ensemble");
        let m = meta();
        save_random(&dir.join("member-0"), &m);
        // Training progress may differ between members.
        let later = CheckpointMeta {
            step: 9,
            val_l1: None,
            ..m.clone()
        };
        save_random(&dir.join("member-1"), &later);
        let plain = dir.join("member-0");
        assert_eq!(member_dirs(&plain).expect("plain"), vec![plain.clone()]);
        write_ensemble(&dir, &["member-0".into(), "member-1".into()]).expect("write");
        assert_eq!(member_dirs(&dir).expect("members").len(), 2);
        assert_eq!(read_meta(&dir).expect("agree"), m);
        assert_eq!(load_members(&dir, &Device::Cpu).expect("load").len(), 2);
        let e = load(&dir, &Device::Cpu)
            .err()
            .expect("one checkpoint only")
            .to_string();
        assert!(e.contains("ensemble of 2 members"), "{e}");
        // A member trained on other data.
        let mut other = m.clone();
        other.norm.state_mean[0] = 1.0;
        save_random(&dir.join("member-1"), &other);
        let e = read_meta(&dir).expect_err("differs").to_string();
        assert!(e.contains("member-1") && e.contains("normalisation"), "{e}");
        // No members, a missing member.
        write_ensemble(&dir, &[]).expect("write");
        let e = read_meta(&dir).expect_err("empty").to_string();
        assert!(e.contains("at least one member"), "{e}");
        write_ensemble(&dir, &["member-0".into(), "member-9".into()]).expect("write");
        let e = read_meta(&dir).expect_err("missing").to_string();
        assert!(e.contains("member-9"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn mismatches_are_refused_with_a_message_that_says_which() {
        let dir = tmp("mismatch");
        let m = meta();
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
        let _model = Act::new(&m.act, vb).expect("model");
        save(&dir, &varmap, &m).expect("save");
        // Weights of another architecture.
        let mut other = m.clone();
        other.act.hidden = 32;
        std::fs::write(dir.join(META), serde_json::to_string(&other).expect("json"))
            .expect("write");
        let e = load(&dir, &Device::Cpu).err().expect("refused").to_string();
        assert!(e.contains("do not match"), "{e}");
        // Normalisation for another robot.
        let mut other = m.clone();
        other.norm.state_mean.pop();
        let e = other.validate().expect_err("refused").to_string();
        assert!(e.contains("state_mean"), "{e}");
        // Encoder dimension vs language token.
        let mut other = m.clone();
        other.act.language_dim = 8;
        assert!(
            other
                .validate()
                .expect_err("refused")
                .to_string()
                .contains("language")
        );
        // Another encoder than the one it was trained with.
        let none = load_encoder(&EncoderConfig::new(EncoderKind::None))
            .expect("none")
            .identity()
            .clone();
        let e = m.check_encoder(&none).expect_err("refused").to_string();
        assert!(e.contains("hashed") && e.contains("none"), "{e}");
        // Not a checkpoint at all.
        let e = read_meta(Path::new("/nonexistent/ckpt"))
            .expect_err("missing")
            .to_string();
        assert!(e.contains("/nonexistent/ckpt"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
