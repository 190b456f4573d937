//! Reading an `.rrd` file back: which entities, timelines and how many rows it holds.
//!
//! Used by `bilat-dash summary` and by the tests to check what the bridge wrote.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use rerun::log::{Chunk, LogMsg};
use serde::Serialize;

use crate::DashError;

/// What one entity of the recording holds.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct EntitySummary {
    /// Temporal rows (one per logged message / sample).
    pub rows: u64,
    /// Static rows.
    pub static_rows: u64,
    /// Timelines its temporal rows are on.
    pub timelines: BTreeSet<String>,
    /// Archetypes logged, e.g. `rerun.archetypes.Scalars`.
    pub archetypes: BTreeSet<String>,
}

/// What an `.rrd` file holds.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct RrdSummary {
    /// Application ids of the recordings.
    pub applications: BTreeSet<String>,
    /// Recording stores.
    pub recordings: usize,
    /// Blueprint stores.
    pub blueprints: usize,
    /// Blueprint activation commands.
    pub blueprint_activations: usize,
    /// Entities of the recording stores (paths without the leading `/`).
    pub entities: BTreeMap<String, EntitySummary>,
    /// Every timeline of the recording stores.
    pub timelines: BTreeSet<String>,
}

/// Reads `path` completely.
pub fn summarize(path: &Path) -> Result<RrdSummary, DashError> {
    let file = std::fs::File::open(path).map_err(|source| DashError::Io {
        path: path.to_owned(),
        source,
    })?;
    let rrd_err = |e: &dyn std::fmt::Display| DashError::Rrd {
        path: path.to_owned(),
        reason: e.to_string(),
    };
    let decoder = re_log_encoding::DecoderApp::decode_eager(std::io::BufReader::new(file))
        .map_err(|e| rrd_err(&e))?;
    let mut s = RrdSummary::default();
    let mut stores = BTreeSet::new();
    for msg in decoder {
        match msg.map_err(|e| rrd_err(&e))? {
            LogMsg::SetStoreInfo(info) => {
                let id = info.info.store_id.clone();
                if stores.insert(format!("{id:?}")) {
                    if id.is_recording() {
                        s.recordings += 1;
                        s.applications.insert(id.application_id().to_string());
                    } else {
                        s.blueprints += 1;
                    }
                }
            }
            LogMsg::BlueprintActivationCommand(_) => s.blueprint_activations += 1,
            LogMsg::ArrowMsg(store, arrow) => {
                if !store.is_recording() {
                    continue;
                }
                let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| rrd_err(&e))?;
                let path = chunk.entity_path().to_string();
                let path = path.trim_start_matches('/').to_owned();
                let e = s.entities.entry(path).or_default();
                let rows = chunk.num_rows() as u64;
                if chunk.is_static() {
                    e.static_rows += rows;
                } else {
                    e.rows += rows;
                    for t in chunk.timelines().keys() {
                        e.timelines.insert(t.to_string());
                        s.timelines.insert(t.to_string());
                    }
                }
                for d in chunk.component_descriptors() {
                    if let Some(a) = d.archetype {
                        e.archetypes.insert(a.to_string());
                    }
                }
            }
        }
    }
    Ok(s)
}
