//! Bi-LAT brain: datasets from the edge's MCAP recordings (with DABI), the language-conditioned
//! ACT policy in candle, text encoders, checkpoints and training.
//!
//! The brain sees the robot only through recorded messages (`bilat-schemas`): shapes come from
//! the robot spec stored in each recording, so a new robot needs no code change here.
#![warn(missing_docs)]

pub mod error;
pub use error::BrainError;

pub mod act;
pub mod bench;
pub mod bench_serve;
pub mod checkpoint;
pub mod closed_loop;
pub mod dataset;
pub mod demo;
pub mod evaluate;
pub mod procs;
pub mod serve;
pub mod text;
pub mod train;
