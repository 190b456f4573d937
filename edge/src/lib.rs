//! Bi-LAT edge: 4-channel bilateral control at 1 kHz over the simulated robots, teleoperated
//! demonstration collection, and MCAP recording (with the same bytes published on Zenoh).
#![warn(missing_docs)]

pub mod error;
pub use error::EdgeError;

pub mod autonomous;
pub mod bench;
pub mod collect;
pub mod controller;
pub mod inspect;
pub mod recorder;
pub mod run;
pub mod takeover;
