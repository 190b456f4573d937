//! Where a recording goes: a spawned viewer, a `.rrd` file, a gRPC server for remote viewers,
//! or a running viewer's URL.

use std::path::PathBuf;

use rerun::{RecordingStream, RecordingStreamBuilder};

use crate::DashError;

/// Rerun application id of every Bi-LAT recording (blueprints are per application).
pub const APPLICATION_ID: &str = "bilat";

/// Where the logged data goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Sink {
    /// Spawn a Rerun viewer (the `rerun` executable on PATH) and stream to it.
    Spawn,
    /// Write an `.rrd` file.
    Save(PathBuf),
    /// Host a gRPC server on this port; viewers connect with
    /// `rerun --connect rerun+http://<host>:<port>/proxy`.
    Serve(u16),
    /// Stream to a viewer or server at this URL, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
}

/// Opens a recording for `sink` under [`APPLICATION_ID`] named `name`.
///
/// `Spawn` fails with a message that says how to get a viewer when there is none on PATH.
pub fn open(sink: &Sink, name: &str) -> Result<RecordingStream, DashError> {
    let builder = RecordingStreamBuilder::new(APPLICATION_ID).recording_name(name);
    match sink {
        Sink::Spawn => {
            if !on_path("rerun") {
                return Err(DashError::Rerun {
                    what: "cannot spawn a Rerun viewer".to_owned(),
                    reason: "no `rerun` executable on PATH (install the viewer, e.g. \
                             `pip install rerun-sdk==0.36.3`, or record with --save FILE.rrd, \
                             serve with --serve, or stream to a running viewer with --connect URL)"
                        .to_owned(),
                });
            }
            builder
                .spawn()
                .map_err(|e| DashError::rerun("cannot spawn a Rerun viewer", e))
        }
        Sink::Save(path) => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
                && !dir.is_dir()
            {
                return Err(DashError::Io {
                    path: path.clone(),
                    source: std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "its folder does not exist",
                    ),
                });
            }
            builder
                .save(path)
                .map_err(|e| DashError::rerun(format!("cannot write {}", path.display()), e))
        }
        Sink::Serve(port) => builder
            .serve_grpc_opts("0.0.0.0", *port, rerun::ServerOptions::default())
            .map_err(|e| DashError::rerun(format!("cannot serve gRPC on port {port}"), e)),
        Sink::Connect(url) => builder
            .connect_grpc_opts(url.as_str())
            .map_err(|e| DashError::rerun(format!("cannot connect to {url}"), e)),
    }
}

/// Whether an executable named `exe` is on PATH.
fn on_path(exe: &str) -> bool {
    std::env::var_os("PATH").is_some_and(|paths| {
        std::env::split_paths(&paths).any(|dir| {
            let p = dir.join(exe);
            p.is_file()
        })
    })
}
