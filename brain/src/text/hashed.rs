//! `hashed`: the embedded default encoder, `hashed-ngram-256`.

use super::{EncoderIdentity, TextEncoder, apply_template, hf};
use crate::BrainError;

/// Number of buckets (the embedding length).
pub const HASHED_DIM: usize = 256;

/// The exact algorithm, hashed into the identity so a change of it is a different encoder.
const ALGORITHM: &str = "hashed-ngram-256 v1: lower-case; words = maximal runs of alphanumeric \
     chars; features \"w:\"+word and \"t:\"+each char trigram of \"^\"+word+\"$\"; FNV-1a 64-bit \
     of the feature's UTF-8; bucket = h % 256; sign = +1 if bit 63 is 0 else -1; weight 1 each; \
     L2-normalised (all-zero for a text without words)";

/// The embedded default: a deterministic hashed bag of lower-cased word unigrams and character
/// trigrams (FNV-1a into 256 signed buckets), L2-normalised. Needs no files and is identical on
/// every machine.
///
/// What it can do: it separates different wordings ("softly grasp the cup" vs "strongly grasp the
/// cup" share most features but not all, so their cosine is clearly below 1), and similar
/// wordings share n-grams ("grasp"/"grasping" are close). What it cannot do: it has no semantics.
/// An unseen synonym does not map near a trained word — "gently" is no closer to "softly" than to
/// "strongly" — so a policy trained with it only follows the instructions (and near-spellings of
/// them) it saw in training. Use a pretrained encoder (`bert`, `siglip`, …) to generalise to new
/// wording.
pub struct HashedEncoder {
    identity: EncoderIdentity,
}

impl HashedEncoder {
    /// With a prompt template (`"{}"` for the text itself).
    #[must_use]
    pub fn new(prompt_template: String) -> Self {
        Self {
            identity: EncoderIdentity {
                name: "hashed-ngram-256".into(),
                source: "embedded".into(),
                weights_sha256: hf::sha256_hex(ALGORITHM.as_bytes()),
                dim: HASHED_DIM,
                prompt_template,
            },
        }
    }

    /// The embedding of one text (no template applied).
    #[must_use]
    pub fn embed_text(text: &str) -> Vec<f32> {
        let mut v = vec![0f32; HASHED_DIM];
        let lower = text.to_lowercase();
        for word in lower
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
        {
            add_feature(&mut v, &format!("w:{word}"));
            let chars: Vec<char> = std::iter::once('^')
                .chain(word.chars())
                .chain(['$'])
                .collect();
            for tri in chars.windows(3) {
                let s: String = tri.iter().collect();
                add_feature(&mut v, &format!("t:{s}"));
            }
        }
        hf::l2_normalised(v)
    }
}

fn add_feature(v: &mut [f32], feature: &str) {
    let h = fnv1a64(feature.as_bytes());
    let bucket = (h % HASHED_DIM as u64) as usize;
    v[bucket] += if h >> 63 == 0 { 1.0 } else { -1.0 };
}

/// FNV-1a, 64 bit.
pub(crate) fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl TextEncoder for HashedEncoder {
    fn identity(&self) -> &EncoderIdentity {
        &self.identity
    }
    fn dim(&self) -> usize {
        HASHED_DIM
    }
    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BrainError> {
        Ok(texts
            .iter()
            .map(|t| Self::embed_text(&apply_template(&self.identity.prompt_template, t)))
            .collect())
    }
}
