//! Opening a Zenoh session the same way in every binary (feature `net`).
//!
//! With no arguments ([`NetArgs::default`]) a session needs no configuration and works in any
//! start order on one machine (DESIGN.md §2):
//!
//! - peer mode, multicast scouting off (often unavailable), gossip scouting on;
//! - the first process listens on the well-known [`DEFAULT_ENDPOINT`] (`tcp/127.0.0.1:7447`);
//! - when that port is taken, the process connects to it instead (in the background, retrying
//!   if it is not up yet) and listens on a loopback port of its own
//!   ([`FALLBACK_LISTEN_ENDPOINT`]), which gossip tells the other peers about, so all peers end
//!   up connected to each other and survive the first one leaving.
//!
//! With `--zenoh-config FILE` the file is Zenoh's own JSON5 config, passed through untouched
//! except that `--connect`/`--listen` endpoints are appended to its `connect/endpoints` and
//! `listen/endpoints`. With only `--connect`/`--listen`, the defaults above apply with those
//! endpoints instead of the meeting point (and Zenoh's default listener when only `--connect` is
//! given, so that peers across machines can reach this one).
//!
//! ```no_run
//! use clap::Parser;
//! use bilat_schemas::net::{NetArgs, open_session};
//!
//! #[derive(Parser)]
//! struct Cli {
//!     #[command(flatten)]
//!     net: NetArgs,
//! }
//!
//! let cli = Cli::parse();
//! let session = open_session(&cli.net)?;
//! # Ok::<(), bilat_schemas::SchemaError>(())
//! ```

use std::net::{SocketAddr, TcpListener};
use std::path::PathBuf;

use zenoh::Wait;
use zenoh::config::{Config, EndPoint};

use crate::SchemaError;

/// The well-known local meeting point of all Bi-LAT processes on one machine.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Where a process that found the meeting point taken listens: loopback, a port the OS picks.
pub const FALLBACK_LISTEN_ENDPOINT: &str = "tcp/127.0.0.1:0";

/// Zenoh options of every Bi-LAT binary; `#[command(flatten)]` it into the binary's arguments.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct NetArgs {
    /// Zenoh JSON5 config file (passed through to Zenoh; --connect/--listen are added to it)
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh endpoints to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (repeatable)
    #[arg(long)]
    pub listen: Vec<String>,
}

impl NetArgs {
    /// Whether no option was given (the zero-configuration meeting-point behaviour applies).
    pub fn is_default(&self) -> bool {
        self.zenoh_config.is_none() && self.connect.is_empty() && self.listen.is_empty()
    }
}

/// Opens a Zenoh session as the module docs describe, meeting at [`DEFAULT_ENDPOINT`] when
/// `args` is empty. Synchronous (uses [`zenoh::Wait`]).
pub fn open_session(args: &NetArgs) -> Result<zenoh::Session, SchemaError> {
    open_session_at(args, DEFAULT_ENDPOINT)
}

/// [`open_session`] with another meeting point than [`DEFAULT_ENDPOINT`], e.g. a random
/// loopback port so that tests do not meet the processes of other tests on 7447.
/// `meeting_endpoint` is only used when `args` is empty.
pub fn open_session_at(
    args: &NetArgs,
    meeting_endpoint: &str,
) -> Result<zenoh::Session, SchemaError> {
    if !args.is_default() {
        return open(config_from_args(args)?);
    }
    check_endpoint("meeting", meeting_endpoint)?;
    let mut listen_error = None;
    if endpoint_may_be_free(meeting_endpoint) {
        let mut config = zero_config()?;
        set_endpoints(&mut config, "listen", &[meeting_endpoint])?;
        match zenoh::open(config).wait() {
            Ok(session) => {
                tracing::info!("zenoh: listening on {meeting_endpoint} (peer)");
                return Ok(session);
            }
            // Lost a race for the port (or another listen error): fall back to connecting.
            Err(e) => listen_error = Some(e.to_string()),
        }
    }
    tracing::info!(
        "zenoh: {meeting_endpoint} is taken, connecting to it and listening on {FALLBACK_LISTEN_ENDPOINT} (peer)"
    );
    let mut config = zero_config()?;
    set_endpoints(&mut config, "connect", &[meeting_endpoint])?;
    set_endpoints(&mut config, "listen", &[FALLBACK_LISTEN_ENDPOINT])?;
    zenoh::open(config)
        .wait()
        .map_err(|e| SchemaError::ZenohOpen {
            reason: match listen_error {
                Some(l) => {
                    format!("could not listen on {meeting_endpoint} ({l}) nor connect to it ({e})")
                }
                None => format!("could not connect to {meeting_endpoint} ({e})"),
            },
        })
}

/// The Zenoh config `args` describe when it is not empty (see the module docs); exposed for
/// binaries that need to adjust it before [`zenoh::open`].
pub fn config_from_args(args: &NetArgs) -> Result<Config, SchemaError> {
    for e in &args.connect {
        check_endpoint("connect", e)?;
    }
    for e in &args.listen {
        check_endpoint("listen", e)?;
    }
    let connect: Vec<&str> = args.connect.iter().map(String::as_str).collect();
    let listen: Vec<&str> = args.listen.iter().map(String::as_str).collect();
    if let Some(path) = &args.zenoh_config {
        let mut config = Config::from_file(path).map_err(|e| SchemaError::ZenohConfig {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        append_endpoints(&mut config, "connect", &connect)?;
        append_endpoints(&mut config, "listen", &listen)?;
        return Ok(config);
    }
    let mut config = zero_config()?;
    if !connect.is_empty() {
        set_endpoints(&mut config, "connect", &connect)?;
    }
    if !listen.is_empty() {
        set_endpoints(&mut config, "listen", &listen)?;
    }
    Ok(config)
}

fn open(config: Config) -> Result<zenoh::Session, SchemaError> {
    zenoh::open(config)
        .wait()
        .map_err(|e| SchemaError::ZenohOpen {
            reason: e.to_string(),
        })
}

/// Peer, no multicast, gossip on, and connects that retry in the background instead of failing
/// when the other side is not up yet (Zenoh 1.10's peer defaults, set explicitly).
fn zero_config() -> Result<Config, SchemaError> {
    let mut config = Config::default();
    for (key, value) in [
        ("mode", r#""peer""#),
        ("scouting/multicast/enabled", "false"),
        ("scouting/gossip/enabled", "true"),
        ("connect/timeout_ms", "-1"),
        ("connect/exit_on_failure", "false"),
        ("listen/exit_on_failure", "true"),
    ] {
        insert(&mut config, key, value)?;
    }
    Ok(config)
}

fn insert(config: &mut Config, key: &str, value: &str) -> Result<(), SchemaError> {
    config
        .insert_json5(key, value)
        .map_err(|e| SchemaError::ZenohOpen {
            reason: format!("cannot set Zenoh config {key} = {value}: {e}"),
        })
}

fn endpoints_json(endpoints: &[&str]) -> serde_json::Value {
    serde_json::Value::Array(
        endpoints
            .iter()
            .map(|e| serde_json::Value::String((*e).to_owned()))
            .collect(),
    )
}

/// Replaces `<what>/endpoints`.
fn set_endpoints(config: &mut Config, what: &str, endpoints: &[&str]) -> Result<(), SchemaError> {
    insert(
        config,
        &format!("{what}/endpoints"),
        &endpoints_json(endpoints).to_string(),
    )
}

/// Appends to `<what>/endpoints`, which may be a list or a per-mode object.
fn append_endpoints(
    config: &mut Config,
    what: &str,
    endpoints: &[&str],
) -> Result<(), SchemaError> {
    use serde_json::Value;
    if endpoints.is_empty() {
        return Ok(());
    }
    let key = format!("{what}/endpoints");
    let current = config
        .get_json(&key)
        .ok()
        .and_then(|s| serde_json::from_str::<Value>(&s).ok())
        .unwrap_or(Value::Null);
    let extra = || endpoints.iter().map(|e| Value::String((*e).to_owned()));
    let updated = match current {
        Value::Array(mut list) => {
            list.extend(extra());
            Value::Array(list)
        }
        Value::Object(mut modes) => {
            for mode in ["router", "peer", "client"] {
                let entry = modes.entry(mode).or_insert(Value::Null);
                match entry {
                    Value::Array(list) => list.extend(extra()),
                    other => *other = Value::Array(extra().collect()),
                }
            }
            Value::Object(modes)
        }
        _ => endpoints_json(endpoints),
    };
    insert(config, &key, &updated.to_string())
}

fn check_endpoint(what: &'static str, endpoint: &str) -> Result<(), SchemaError> {
    endpoint
        .parse::<EndPoint>()
        .map(|_| ())
        .map_err(|e| SchemaError::ZenohEndpoint {
            what,
            endpoint: endpoint.to_owned(),
            reason: e.to_string(),
        })
}

/// False when `endpoint` is a `tcp/<ip>:<port>` that something already listens on; true
/// otherwise (including when it cannot tell). Probing first keeps Zenoh from logging a
/// listener failure in the normal "second process" case; a race is still handled by the caller.
fn endpoint_may_be_free(endpoint: &str) -> bool {
    let Some(address) = endpoint.strip_prefix("tcp/") else {
        return true;
    };
    let address = address.split(['?', '#']).next().unwrap_or_default();
    let Ok(address) = address.parse::<SocketAddr>() else {
        return true;
    };
    match TcpListener::bind(address) {
        Ok(_probe) => true,
        Err(e) => e.kind() != std::io::ErrorKind::AddrInUse,
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::*;
    use crate::keys::{RobotId, Stream};

    fn free_port() -> u16 {
        TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    }

    /// Whether something listens on 127.0.0.1:`port`.
    fn is_listening(port: u16) -> bool {
        !endpoint_may_be_free(&format!("tcp/127.0.0.1:{port}"))
    }

    /// Puts on `from` every 50 ms until `to` receives it; false after 5 s.
    fn delivers(from: &zenoh::Session, to: &zenoh::Session, key: &str, payload: &str) -> bool {
        let sub = to.declare_subscriber(key).wait().unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            from.put(key, payload).wait().unwrap();
            if let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(50))
                && sample.payload().to_bytes().as_ref() == payload.as_bytes()
            {
                return true;
            }
        }
        false
    }

    #[test]
    fn sessions_meet_at_the_meeting_point_in_any_order() {
        let port = free_port();
        let meeting = format!("tcp/127.0.0.1:{port}");
        let args = NetArgs::default();
        let first = open_session_at(&args, &meeting).unwrap();
        assert!(is_listening(port));
        // Port taken: these connect to it (they would fail if they tried to listen there).
        let second = open_session_at(&args, &meeting).unwrap();
        let third = open_session_at(&args, &meeting).unwrap();
        let first_zid = first.info().zid().wait();
        let deadline = Instant::now() + Duration::from_secs(5);
        while !second.info().peers_zid().wait().any(|z| z == first_zid) {
            assert!(Instant::now() < deadline, "second never connected to first");
            std::thread::sleep(Duration::from_millis(20));
        }

        let robot = RobotId::new("net-test").unwrap();
        let key = Stream::Instruction.key(&robot);
        assert!(delivers(&first, &second, &key, "first to second"));
        assert!(delivers(&second, &first, &key, "second to first"));

        // The later peers found each other by gossip: they keep talking without the first.
        first.close().wait().unwrap();
        assert!(delivers(&third, &second, &key, "third to second"));
    }

    #[test]
    fn connect_to_an_absent_peer_does_not_fail() {
        let port = free_port();
        let args = NetArgs {
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            listen: vec!["tcp/127.0.0.1:0".to_owned()],
            ..NetArgs::default()
        };
        let session = open_session(&args).unwrap();
        // It comes up, and a peer that starts later at that port is reached.
        let later = open_session(&NetArgs {
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            ..NetArgs::default()
        })
        .unwrap();
        let key = Stream::Instruction.key(&RobotId::new("late").unwrap());
        assert!(delivers(&later, &session, &key, "late"));
    }

    #[test]
    fn config_file_gets_the_extra_endpoints() {
        let (p1, p2) = (free_port(), free_port());
        let path = std::env::temp_dir().join(format!(
            "bilat-schemas-zenoh-{}-{p1}.json5",
            std::process::id()
        ));
        std::fs::write(
            &path,
            format!(
                "{{ mode: \"peer\", scouting: {{ multicast: {{ enabled: false }} }},\n\
                 // a JSON5 comment\n\
                 listen: {{ endpoints: [\"tcp/127.0.0.1:{p1}\"] }} }}\n"
            ),
        )
        .unwrap();
        let args = NetArgs {
            zenoh_config: Some(path.clone()),
            listen: vec![format!("tcp/127.0.0.1:{p2}")],
            ..NetArgs::default()
        };
        let session = open_session(&args).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert!(is_listening(p1), "the file's listener");
        assert!(is_listening(p2), "the --listen endpoint");
        drop(session);
    }

    #[test]
    fn per_mode_endpoints_are_appended_to() {
        let mut config = Config::default(); // listen/endpoints is per mode by default
        append_endpoints(&mut config, "listen", &["tcp/127.0.0.1:1"]).unwrap();
        let json: serde_json::Value =
            serde_json::from_str(&config.get_json("listen/endpoints").unwrap()).unwrap();
        for mode in ["router", "peer", "client"] {
            let list = json[mode].as_array().unwrap();
            assert!(list.contains(&"tcp/127.0.0.1:1".into()), "{json}");
        }
    }

    #[test]
    fn errors_say_what_to_fix() {
        let args = NetArgs {
            zenoh_config: Some(PathBuf::from("/nonexistent/zenoh.json5")),
            ..NetArgs::default()
        };
        let e = open_session(&args).unwrap_err().to_string();
        assert!(
            e.starts_with("cannot load Zenoh config file /nonexistent/zenoh.json5"),
            "{e}"
        );

        let args = NetArgs {
            connect: vec!["localhost-7447".to_owned()],
            ..NetArgs::default()
        };
        let e = open_session(&args).unwrap_err().to_string();
        assert!(
            e.starts_with("invalid Zenoh connect endpoint \"localhost-7447\""),
            "{e}"
        );
        assert!(e.contains("tcp/10.0.0.2:7447"), "{e}");

        // A listen endpoint that cannot be bound fails the open with the actionable hint.
        let port = free_port();
        let _taken = TcpListener::bind(("127.0.0.1", port)).unwrap();
        let args = NetArgs {
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            ..NetArgs::default()
        };
        let e = open_session(&args).unwrap_err().to_string();
        assert!(e.starts_with("cannot open Zenoh session:"), "{e}");
        assert!(
            e.ends_with("check --connect/--listen or the config file"),
            "{e}"
        );
    }

    #[test]
    fn probe_sees_a_taken_port() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        assert!(!endpoint_may_be_free(&format!("tcp/127.0.0.1:{port}")));
        drop(listener);
        assert!(endpoint_may_be_free(&format!("tcp/127.0.0.1:{port}")));
        assert!(endpoint_may_be_free("udp/127.0.0.1:1"));
    }

    #[test]
    fn cli_flags_parse() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            net: NetArgs,
        }
        let cli = Cli::parse_from([
            "bin",
            "--connect",
            "tcp/10.0.0.2:7447",
            "--connect",
            "tcp/10.0.0.3:7447",
            "--listen",
            "tcp/0.0.0.0:7448",
            "--zenoh-config",
            "z.json5",
        ]);
        assert_eq!(cli.net.connect.len(), 2);
        assert_eq!(cli.net.listen, ["tcp/0.0.0.0:7448"]);
        assert_eq!(cli.net.zenoh_config, Some(PathBuf::from("z.json5")));
        assert!(Cli::parse_from(["bin"]).net.is_default());
    }
}
