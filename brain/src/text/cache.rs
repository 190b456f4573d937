//! Embeddings computed once per distinct instruction.

use std::collections::HashMap;

use super::{EncoderIdentity, TextEncoder};
use crate::BrainError;

/// Wraps an encoder so each distinct text is embedded once; later calls return the stored
/// vector — minus the *center* when one is set (the mean embedding of the instructions a
/// policy was trained on, see [`EmbeddingCache::set_center`]).
pub struct EmbeddingCache {
    encoder: Box<dyn TextEncoder>,
    cache: HashMap<String, Vec<f32>>,
    center: Vec<f32>,
}

impl EmbeddingCache {
    /// An empty cache over `enc`.
    #[must_use]
    pub fn new(enc: Box<dyn TextEncoder>) -> Self {
        Self {
            encoder: enc,
            cache: HashMap::new(),
            center: Vec::new(),
        }
    }

    /// From now on every embedding is returned minus `center` (empty: unchanged). Sentence
    /// encoders put instructions that differ in one word close together (MiniLM: cosine 0.88
    /// for "softly" vs "strongly grasp the cup"), so most of the language token would be the
    /// part they share; centred on the training instructions' mean, what is left is what
    /// tells them apart. Clears the stored embeddings.
    ///
    /// # Errors
    /// A center whose length is not the encoder's dimension.
    pub fn set_center(&mut self, center: Vec<f32>) -> Result<(), BrainError> {
        if !center.is_empty() && center.len() != self.dim() {
            return Err(BrainError::Encoder(format!(
                "language center has {} values, {} embeds into {}",
                center.len(),
                self.encoder.identity().name,
                self.dim()
            )));
        }
        self.center = center;
        self.cache.clear();
        Ok(())
    }

    /// The center subtracted from every embedding (empty: none).
    pub fn center(&self) -> &[f32] {
        &self.center
    }

    fn centred(&self, mut v: Vec<f32>) -> Vec<f32> {
        for (x, c) in v.iter_mut().zip(&self.center) {
            *x -= c;
        }
        v
    }

    /// The embedding of `text` (computed on first use).
    ///
    /// # Errors
    /// What the encoder's `embed` returns; nothing is stored then.
    pub fn get(&mut self, text: &str) -> Result<&[f32], BrainError> {
        if !self.cache.contains_key(text) {
            let mut v = self.encoder.embed(&[text])?;
            let e = v.pop().ok_or_else(|| {
                BrainError::Encoder(format!(
                    "{} returned no embedding",
                    self.encoder.identity().name
                ))
            })?;
            let e = self.centred(e);
            self.cache.insert(text.to_owned(), e);
        }
        Ok(self.cache.get(text).map_or(&[][..], Vec::as_slice))
    }

    /// Embeds every not-yet-seen text in `texts` in one batch.
    ///
    /// # Errors
    /// What the encoder's `embed` returns.
    pub fn prefetch(&mut self, texts: &[&str]) -> Result<(), BrainError> {
        let mut todo: Vec<&str> = texts
            .iter()
            .copied()
            .filter(|t| !self.cache.contains_key(*t))
            .collect();
        todo.sort_unstable();
        todo.dedup();
        if todo.is_empty() {
            return Ok(());
        }
        let vs = self.encoder.embed(&todo)?;
        if vs.len() != todo.len() {
            return Err(BrainError::Encoder(format!(
                "{} returned {} embeddings for {} texts",
                self.encoder.identity().name,
                vs.len(),
                todo.len()
            )));
        }
        for (t, v) in todo.into_iter().zip(vs) {
            let v = self.centred(v);
            self.cache.insert(t.to_owned(), v);
        }
        Ok(())
    }

    /// The encoder's identity.
    pub fn identity(&self) -> &EncoderIdentity {
        self.encoder.identity()
    }

    /// The embedding length.
    pub fn dim(&self) -> usize {
        self.encoder.dim()
    }

    /// How many distinct texts are stored.
    pub fn len(&self) -> usize {
        self.cache.len()
    }

    /// Whether nothing is stored yet.
    pub fn is_empty(&self) -> bool {
        self.cache.is_empty()
    }
}
