//! The live bridge: Zenoh `bilat/**` → Rerun.
//!
//! Zenoh's receive threads only copy each sample into a bounded queue ([`LiveConfig::queue`]
//! messages; when it is full the sample is dropped and counted, so a slow viewer never pushes
//! back on the edges); one thread, `bilat-dash-bridge` (the caller's), decodes and logs. Edge
//! liveliness tokens (`bilat/*/@edge`, with history, so edges already running are seen) mark
//! robots online / gone; brain tokens (`bilat/@brain/*`) are shown on the bridge log.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use bilat_schemas::keys::{self, parse_brain_liveliness, parse_edge_liveliness};
use bilat_schemas::net::{NetArgs, open_session};
use zenoh::Wait as _;
use zenoh::sample::{Sample, SampleKind};

use crate::DashError;
use crate::bridge::{Bridge, BridgeOptions, Counters, RobotFilter};
use crate::figures::{
    self, Bins, DEFAULT_ANGLE_BINS, DEFAULT_TORQUE_BINS, ForceHistograms, Series,
};
use crate::sink::{self, Sink};

/// Configuration of [`run`].
#[derive(Debug, Clone)]
pub struct LiveConfig {
    /// Zenoh options (default: the shared meeting point on loopback).
    pub net: NetArgs,
    /// Robot id glob (None: every robot).
    pub robots: Option<String>,
    /// Where the recording goes.
    pub sink: Sink,
    /// Stop after this long \[s\] (None: until `stop` is set, e.g. by ctrl-c).
    pub duration_s: Option<f64>,
    /// Stop once every robot seen went away and none came back for this long \[s\].
    pub exit_when_idle_s: Option<f64>,
    /// Min/max decimation of the 1 kHz series (1 = keep every sample).
    pub decimate: usize,
    /// Training recordings whose grasp distribution is shown beside the live one.
    pub train: Option<PathBuf>,
    /// Capacity of the queue between Zenoh and the bridge thread \[messages\]. Default 65 536.
    pub queue: usize,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            net: NetArgs::default(),
            robots: None,
            sink: Sink::Spawn,
            duration_s: None,
            exit_when_idle_s: None,
            decimate: 1,
            train: None,
            queue: 1 << 16,
            stop: Arc::new(AtomicBool::new(false)),
        }
    }
}

enum Incoming {
    Data(Sample, i64),
    Edge(Sample, i64),
    Brain(Sample, i64),
}

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

fn forward(
    tx: SyncSender<Incoming>,
    dropped: Arc<AtomicU64>,
    wrap: fn(Sample, i64) -> Incoming,
) -> impl Fn(Sample) + Send + Sync + 'static {
    move |s: Sample| match tx.try_send(wrap(s, now_ns())) {
        Ok(()) | Err(TrySendError::Disconnected(_)) => {}
        Err(TrySendError::Full(_)) => {
            dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The training histograms of `train`, or empty ones with the default bins.
pub fn training_histograms(train: Option<&std::path::Path>) -> Result<ForceHistograms, DashError> {
    let Some(dir) = train else {
        return Ok(ForceHistograms::new(
            DEFAULT_ANGLE_BINS,
            DEFAULT_TORQUE_BINS,
        ));
    };
    let episodes = figures::mcap_files(dir)?
        .iter()
        .map(|f| figures::read_episode_grasp(f))
        .collect::<Result<Vec<_>, _>>()?;
    let all = || episodes.iter().flat_map(|e| e.samples.iter());
    // Bins over the training data, widened so live data off the training range still shows.
    let widen = |b: Bins| {
        let m = (b.hi - b.lo) * 0.25;
        Bins::new(b.lo - m, b.hi + m, b.n + b.n / 2)
    };
    let mut h = ForceHistograms::new(
        widen(Bins::covering(all().map(|s| s.0), 30, DEFAULT_ANGLE_BINS)),
        widen(Bins::covering(all().map(|s| s.1), 30, DEFAULT_TORQUE_BINS)),
    );
    for e in &episodes {
        h.add(&e.instruction, Series::Train, &e.samples);
    }
    Ok(h)
}

/// Runs the live bridge until the duration is over or `stop` is set; returns the counters and
/// the robots seen.
pub fn run(cfg: &LiveConfig) -> Result<(Counters, Vec<String>), DashError> {
    let filter = cfg.robots.as_deref().map(RobotFilter::new).transpose()?;
    let histograms = training_histograms(cfg.train.as_deref())?;
    let rec = sink::open(&cfg.sink, "bilat-dash live")?;
    let session = open_session(&cfg.net)?;
    let opts = BridgeOptions {
        decimate: cfg.decimate.max(1),
        live: true,
        robots: filter,
        ..BridgeOptions::default()
    };
    let mut bridge = Bridge::new(rec, opts, histograms);
    bridge.send_blueprint_if_changed();

    let (tx, rx) = sync_channel::<Incoming>(cfg.queue.max(16));
    let dropped = Arc::new(AtomicU64::new(0));
    let zerr = |e: zenoh::Error| DashError::Zenoh(e.to_string());
    let data_sub = session
        .declare_subscriber(keys::ALL)
        .callback(forward(tx.clone(), dropped.clone(), Incoming::Data))
        .wait()
        .map_err(zerr)?;
    let edge_sub = session
        .liveliness()
        .declare_subscriber(keys::ANY_EDGE_LIVELINESS)
        .history(true)
        .callback(forward(tx.clone(), dropped.clone(), Incoming::Edge))
        .wait()
        .map_err(zerr)?;
    let brain_sub = session
        .liveliness()
        .declare_subscriber(keys::ANY_BRAIN_LIVELINESS)
        .history(true)
        .callback(forward(tx, dropped.clone(), Incoming::Brain))
        .wait()
        .map_err(zerr)?;
    eprintln!(
        "bilat-dash live: subscribed to {} and the edge/brain liveliness tokens",
        keys::ALL
    );

    let counters = pump(&mut bridge, &rx, &dropped, cfg);
    drop((data_sub, edge_sub, brain_sub));
    session.close().wait().ok();
    Ok((counters?, bridge.robots().map(str::to_owned).collect()))
}

fn pump(
    bridge: &mut Bridge,
    rx: &Receiver<Incoming>,
    dropped: &AtomicU64,
    cfg: &LiveConfig,
) -> Result<Counters, DashError> {
    let start = Instant::now();
    let deadline = cfg
        .duration_s
        .map(|s| start + Duration::from_secs_f64(s.max(0.0)));
    let (mut last_flush, mut last_stats) = (Instant::now(), Instant::now());
    let mut seen_edge = false;
    let mut idle_since: Option<Instant> = None;
    let mut dropped_seen = 0;
    loop {
        if cfg.stop.load(Ordering::Relaxed) || deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        if let (Some(idle), Some(since)) = (cfg.exit_when_idle_s, idle_since)
            && since.elapsed().as_secs_f64() >= idle
        {
            break;
        }
        match rx.recv_timeout(Duration::from_millis(20)) {
            Ok(Incoming::Data(s, wall)) => {
                let payload = s.payload().to_bytes();
                bridge.handle(s.key_expr().as_str(), &payload, Some(wall));
            }
            Ok(Incoming::Edge(s, wall)) => {
                if let Some(robot) = parse_edge_liveliness(s.key_expr().as_str()) {
                    bridge.presence(&robot, s.kind() == SampleKind::Put, Some(wall));
                    let online = bridge.online_count();
                    seen_edge |= online > 0;
                    idle_since = (seen_edge && online == 0).then(Instant::now);
                }
            }
            Ok(Incoming::Brain(s, wall)) => {
                if let Some(id) = parse_brain_liveliness(s.key_expr().as_str()) {
                    bridge.brain_presence(&id, s.kind() == SampleKind::Put, Some(wall));
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if last_flush.elapsed() >= Duration::from_millis(100) {
            last_flush = Instant::now();
            let d = dropped.load(Ordering::Relaxed);
            bridge.add_dropped(d - dropped_seen);
            dropped_seen = d;
            bridge.flush();
        }
        if last_stats.elapsed() >= Duration::from_secs(1) {
            last_stats = Instant::now();
            bridge.log_counters(Some(now_ns()));
            bridge.send_blueprint_if_changed();
        }
    }
    // Drain what already arrived, then finish.
    while let Ok(m) = rx.try_recv() {
        if let Incoming::Data(s, wall) = m {
            let payload = s.payload().to_bytes();
            bridge.handle(s.key_expr().as_str(), &payload, Some(wall));
        }
    }
    let d = dropped.load(Ordering::Relaxed);
    bridge.add_dropped(d - dropped_seen);
    bridge.finish(Some(now_ns()));
    bridge
        .recording()
        .flush_with_timeout(Duration::from_secs(10))
        .map_err(|e| DashError::rerun("flushing the recording", e))?;
    Ok(bridge.counters().clone())
}
