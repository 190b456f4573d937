//! Embeddings computed once per distinct instruction.

use std::collections::HashMap;

use super::{EncoderIdentity, TextEncoder};
use crate::BrainError;

/// Wraps an encoder so each distinct text is embedded once; later calls return the stored
/// vector.
pub struct EmbeddingCache {
    encoder: Box<dyn TextEncoder>,
    cache: HashMap<String, Vec<f32>>,
}

impl EmbeddingCache {
    /// An empty cache over `enc`.
    #[must_use]
    pub fn new(enc: Box<dyn TextEncoder>) -> Self {
        Self {
            encoder: enc,
            cache: HashMap::new(),
        }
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
