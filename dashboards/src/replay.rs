//! MCAP recordings → the same entities and blueprint as the live bridge.
//!
//! Every file is checked (exists, is MCAP, names its robot in an `EpisodeMeta`) before anything
//! is logged, so a bad argument never leaves half a recording. Files are replayed in the order
//! given; each file is one episode of its robot, placed after that robot's previous episode on
//! the `sim_time` timeline.

use std::path::{Path, PathBuf};

use bilat_schemas::SchemaError;
use bilat_schemas::cdr::decode;
use bilat_schemas::episode::read_messages;
use bilat_schemas::keys::{RobotId, Stream};
use bilat_schemas::msg::EpisodeMeta;

use crate::DashError;
use crate::bridge::{Bridge, Counters};

/// Stops a pre-pass early.
enum PrePass {
    Found(Box<EpisodeMeta>),
    Failed(Box<DashError>),
}

impl From<SchemaError> for PrePass {
    fn from(e: SchemaError) -> Self {
        Self::Failed(Box::new(e.into()))
    }
}

/// The robot id of a recording, from its first `EpisodeMeta`.
pub fn robot_of(path: &Path) -> Result<RobotId, DashError> {
    if !path.is_file() {
        return Err(DashError::Io {
            path: path.to_owned(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let topic = Stream::EpisodeMeta.topic();
    let r = read_messages::<PrePass>(path, |m| {
        if m.topic == topic {
            return Err(PrePass::Found(Box::new(decode(m.data)?)));
        }
        Ok(())
    });
    match r {
        Err(PrePass::Found(meta)) => Ok(RobotId::new(&meta.robot_id)?),
        Err(PrePass::Failed(e)) => Err(*e),
        Ok(_) => Err(DashError::NoEpisodeMeta(path.to_owned())),
    }
}

/// Replays `files` into `bridge`; returns the counters.
pub fn replay(bridge: &mut Bridge, files: &[PathBuf]) -> Result<Counters, DashError> {
    let robots = files
        .iter()
        .map(|f| robot_of(f))
        .collect::<Result<Vec<_>, _>>()?;
    for (file, robot) in files.iter().zip(&robots) {
        let outcome = read_messages::<DashError>(file, |m| {
            bridge.handle_topic(robot, m.topic, m.data);
            Ok(())
        })?;
        if let Some(why) = outcome.truncated {
            tracing::warn!(
                "{} ends early ({why}); replayed what it holds",
                file.display()
            );
        }
        bridge.flush();
    }
    bridge.finish(None);
    Ok(bridge.counters().clone())
}
