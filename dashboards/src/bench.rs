//! `bilat-dash bench`: how many messages per second the live bridge carries from Zenoh into
//! Rerun, and at what CPU cost, for fleets of simulated robots publishing at the edge's rates.
//!
//! Each run starts a separate publisher process (`bilat-dash bench-publish`, the same binary)
//! that plays N robots at the edge's rates — leader and follower `JointState` (5 joints) at
//! 1 kHz each, three 64×64 rgb8 cameras at 100 Hz: 2300 messages/s per robot — on its own Zenoh
//! listener, and runs the real live bridge in this process, connected to it, writing an `.rrd`
//! into the temp folder. The bridge's CPU time comes from `/proc/self/stat` (all its threads:
//! Zenoh receive, decode and log, Rerun's batcher and file writer).

use std::io::Read as _;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use bilat_schemas::cdr::encode_into;
use bilat_schemas::keys::{RobotId, Stream, edge_liveliness};
use bilat_schemas::msg::{Header, Image, JointState, Time};
use bilat_schemas::net::{NetArgs, open_session};
use zenoh::Wait as _;

use crate::live::{self, LiveConfig};
use crate::sink::Sink;

/// Joint messages per robot per second (leader + follower at 1 kHz).
const JOINT_MSGS_PER_S: u64 = 2000;
/// Camera messages per robot per second (3 cameras at 100 Hz).
const CAMERA_MSGS_PER_S: u64 = 300;
/// Seconds the publisher waits for the bridge to connect before it starts.
const WARMUP_S: f64 = 1.5;

/// CPU time of this process so far \[s\] (user + system, all threads).
fn cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    // /proc reports in USER_HZ = 100 on Linux.
    (ticks(11) + ticks(12)) / 100.0
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// One measured configuration.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchResult {
    /// Robots publishing.
    pub robots: usize,
    /// Decimation factor of the bridge.
    pub decimate: usize,
    /// Messages the publisher put per second (what the fleet offered).
    pub offered_msgs_s: f64,
    /// Messages the bridge received and logged per second.
    pub bridged_msgs_s: f64,
    /// Joint samples sent to Rerun per second (after decimation).
    pub samples_s: f64,
    /// Messages dropped on the bridge's queue.
    pub dropped: u64,
    /// Share of offered messages the bridge logged.
    pub delivered: f64,
    /// Bridge CPU time over the publishing time (1.0 = one core busy).
    pub cpu_share: f64,
    /// `.rrd` bytes written per second of data.
    pub rrd_bytes_s: f64,
}

/// Runs every fleet size × decimation and prints a table.
pub fn run(robots: &[usize], seconds: f64, decimate: &[usize]) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("locating bilat-dash")?;
    println!(
        "bilat-dash bench: {seconds} s per run; per robot 2 × JointState (5 joints) at 1 kHz + 3 × \
         64×64 rgb8 images at 100 Hz = {} msg/s; bridge writes an .rrd; {} CPU(s)",
        JOINT_MSGS_PER_S + CAMERA_MSGS_PER_S,
        std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
    );
    println!(
        "{:>6} {:>8} {:>12} {:>12} {:>9} {:>12} {:>8} {:>9} {:>10}",
        "robots",
        "decimate",
        "offered/s",
        "bridged/s",
        "delivered",
        "samples/s",
        "dropped",
        "CPU",
        "rrd MB/s"
    );
    let mut results = Vec::new();
    for &d in decimate {
        for &n in robots {
            let r = one(&exe, n, seconds, d)?;
            println!(
                "{:>6} {:>8} {:>12.0} {:>12.0} {:>8.1}% {:>12.0} {:>8} {:>8.1}% {:>10.2}",
                r.robots,
                r.decimate,
                r.offered_msgs_s,
                r.bridged_msgs_s,
                100.0 * r.delivered,
                r.samples_s,
                r.dropped,
                100.0 * r.cpu_share,
                r.rrd_bytes_s / 1e6
            );
            results.push(r);
        }
    }
    println!(
        "CPU = bridge process CPU time / publishing time (100% = one core). The publisher is a \
         separate process on the same machine."
    );
    Ok(())
}

fn one(
    exe: &std::path::Path,
    n: usize,
    seconds: f64,
    decimate: usize,
) -> anyhow::Result<BenchResult> {
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut child = Command::new(exe)
        .args([
            "bench-publish",
            "--robots",
            &n.to_string(),
            "--seconds",
            &seconds.to_string(),
            "--listen",
            &endpoint,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting the bench publisher")?;
    let rrd = std::env::temp_dir().join(format!("bilat-dash-bench-{}-{n}.rrd", std::process::id()));
    let cfg = LiveConfig {
        net: NetArgs {
            connect: vec![endpoint],
            listen: vec!["tcp/127.0.0.1:0".to_owned()],
            ..NetArgs::default()
        },
        sink: Sink::Save(rrd.clone()),
        duration_s: Some(WARMUP_S + seconds + 1.0),
        decimate,
        stop: Arc::new(AtomicBool::new(false)),
        ..LiveConfig::default()
    };
    let cpu0 = cpu_s();
    let t0 = Instant::now();
    let (c, _) = live::run(&cfg)?;
    let cpu = cpu_s() - cpu0;
    let _wall = t0.elapsed();
    let mut out = String::new();
    if let Some(mut s) = child.stdout.take() {
        s.read_to_string(&mut out).ok();
    }
    child.wait().ok();
    let sent: u64 = out
        .split_whitespace()
        .find_map(|w| w.strip_prefix("sent="))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let pub_s: f64 = out
        .split_whitespace()
        .find_map(|w| w.strip_prefix("elapsed_s="))
        .and_then(|v| v.parse().ok())
        .unwrap_or(seconds);
    let rrd_bytes = std::fs::metadata(&rrd).map_or(0, |m| m.len());
    std::fs::remove_file(&rrd).ok();
    let bridged = c.logged;
    Ok(BenchResult {
        robots: n,
        decimate,
        offered_msgs_s: sent as f64 / pub_s,
        bridged_msgs_s: bridged as f64 / pub_s,
        samples_s: c.samples_logged as f64 / pub_s,
        dropped: c.dropped,
        delivered: if sent > 0 {
            bridged as f64 / sent as f64
        } else {
            0.0
        },
        cpu_share: cpu / pub_s,
        rrd_bytes_s: rrd_bytes as f64 / pub_s,
    })
}

/// The publisher process: `robots` simulated edges at the edge's rates for `seconds`, listening
/// on `listen`; prints `sent=<n> elapsed_s=<s>`.
pub fn publish(robots: usize, seconds: f64, listen: &str) -> anyhow::Result<()> {
    let session = open_session(&NetArgs {
        listen: vec![listen.to_owned()],
        ..NetArgs::default()
    })?;
    let ids: Vec<RobotId> = (0..robots)
        .map(|i| RobotId::new(&format!("bench-{i}")))
        .collect::<Result<_, _>>()?;
    let zerr = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
    let mut tokens = Vec::new();
    let mut pubs = Vec::new();
    for id in &ids {
        tokens.push(
            session
                .liveliness()
                .declare_token(edge_liveliness(id))
                .wait()
                .map_err(zerr)?,
        );
        let mut streams = vec![Stream::LeaderJointState, Stream::FollowerJointState];
        for c in ["overhead", "side", "gripper"] {
            streams.push(Stream::camera(c)?);
        }
        let p: Vec<_> = streams
            .iter()
            .map(|s| {
                session
                    .declare_publisher(s.key(id))
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .wait()
                    .map_err(zerr)
            })
            .collect::<Result<_, _>>()?;
        pubs.push(p);
    }
    std::thread::sleep(Duration::from_secs_f64(WARMUP_S));
    let names: Vec<String> = (1..=5).map(|i| format!("joint{i}")).collect();
    let mut js = JointState {
        header: Header::default(),
        name: names,
        position: vec![0.0; 5],
        velocity: vec![0.0; 5],
        effort: vec![0.0; 5],
    };
    let mut image = Image {
        header: Header::default(),
        height: 64,
        width: 64,
        encoding: "rgb8".to_owned(),
        is_bigendian: 0,
        step: 64 * 3,
        data: vec![128; 64 * 64 * 3],
    };
    let mut buf = Vec::with_capacity(16 * 1024);
    let start = Instant::now();
    let ticks = (seconds * 1000.0) as u64;
    let mut sent = 0_u64;
    for k in 0..ticks {
        let target = start + Duration::from_millis(k);
        let now = Instant::now();
        if target > now {
            std::thread::sleep(target - now);
        }
        let t = k as f64 * 1e-3;
        let stamp = Time::from_secs_f64(t);
        for p in &pubs {
            for (role, publisher) in p.iter().take(2).enumerate() {
                js.header.stamp = stamp;
                for j in 0..5 {
                    let phase = t * (1.0 + j as f64) + role as f64 * 0.01;
                    js.position[j] = phase.sin();
                    js.velocity[j] = phase.cos();
                    js.effort[j] = 0.1 * (3.0 * phase).sin();
                }
                buf.clear();
                encode_into(&js, &mut buf)?;
                publisher.put(buf.as_slice()).wait().map_err(zerr)?;
                sent += 1;
            }
            if k % 10 == 0 {
                image.header.stamp = stamp;
                image.data[0] = (k / 10) as u8;
                for publisher in &p[2..] {
                    buf.clear();
                    encode_into(&image, &mut buf)?;
                    publisher.put(buf.as_slice()).wait().map_err(zerr)?;
                    sent += 1;
                }
            }
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    println!("sent={sent} elapsed_s={elapsed:.3}");
    drop(tokens);
    std::thread::sleep(Duration::from_millis(200));
    Ok(())
}
