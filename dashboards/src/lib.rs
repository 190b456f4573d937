//! Bi-LAT dashboards: Zenoh → Rerun live bridge, Rerun blueprints, MCAP replay, and the
//! paper's force histograms as Rerun bar charts and PNG figures.
//!
//! - [`bridge`]: decodes Bi-LAT messages (through `bilat_schemas`) and logs them under the
//!   entity layout of [`layout`]; shared by live and replay.
//! - [`live`]: the Zenoh subscriber (`bilat/**` + liveliness) feeding a bridge.
//! - [`replay`]: MCAP recordings feeding a bridge.
//! - [`blueprint`]: fleet overview, per-robot tabs, histogram tab.
//! - [`figures`]: grasp-phase histograms and PNG rendering; needs no Rerun.
//! - [`rrd`]: reading an `.rrd` back (entities, timelines, row counts).
//! - [`sink`]: viewer / file / gRPC server / URL.
//! - [`bench`]: bridge throughput and CPU share for fleets of simulated robots.
//!
//! ```no_run
//! use bilat_dashboards::bridge::{Bridge, BridgeOptions};
//! use bilat_dashboards::figures::{ForceHistograms, DEFAULT_ANGLE_BINS, DEFAULT_TORQUE_BINS};
//! use bilat_dashboards::sink::{self, Sink};
//!
//! let rec = sink::open(&Sink::Save("replay.rrd".into()), "example")?;
//! let mut bridge = Bridge::new(rec, BridgeOptions::default(),
//!     ForceHistograms::new(DEFAULT_ANGLE_BINS, DEFAULT_TORQUE_BINS));
//! bilat_dashboards::replay::replay(&mut bridge, &["episode.mcap".into()])?;
//! println!("{:?}", bridge.counters());
//! # Ok::<(), bilat_dashboards::DashError>(())
//! ```
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod bench;
pub mod blueprint;
pub mod bridge;
pub mod error;
pub mod figures;
pub mod layout;
pub mod live;
pub mod replay;
pub mod rrd;
pub mod sink;

pub use error::DashError;
