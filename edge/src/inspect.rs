//! `bilat-edge inspect`: what an episode file holds, read linearly so that a crashed file (no
//! footer) still reports everything up to its last complete chunk.
//!
//! [`read_messages`] is the reusable part: it streams `(topic, schema, log time, CDR bytes)` out
//! of any MCAP file, tolerating a truncated tail, and [`ChannelStats`] turns stamps into counts
//! and rates. [`inspect`] builds an [`InspectReport`] on top: channels with measured rates, the
//! episode metadata and outcome by stage, and the gripper angle and torque percentiles over the
//! grasp phase.
//!
//! ```no_run
//! let report = bilat_edge::inspect::inspect(std::path::Path::new("episode.mcap"))?;
//! println!("{report}");
//! println!("{}", serde_json::to_string_pretty(&report).expect("a report serialises"));
//! # Ok::<(), bilat_edge::EdgeError>(())
//! ```

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

use bilat_schemas::cdr;
use bilat_schemas::keys::Stream;
use bilat_schemas::msg::{EpisodeMeta, JointState};
use bilat_schemas::robot::RobotSpec;
use serde::Serialize;

use crate::EdgeError;
use crate::recorder::EPISODE_METADATA_NAME;

pub use bilat_schemas::episode::{RawMessage, ReadOutcome, read_messages};

/// Per-topic count and stamps, and the measured rate.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelStats {
    /// Topic.
    pub topic: String,
    /// Schema name.
    pub schema_name: String,
    /// Messages.
    pub messages: u64,
    /// First log time [s] (`None` without messages).
    pub first_s: Option<f64>,
    /// Last log time [s].
    pub last_s: Option<f64>,
    /// Measured rate (n − 1) / (last − first) [Hz]; `None` with fewer than two messages or
    /// zero span.
    pub rate_hz: Option<f64>,
    #[serde(skip)]
    first_ns: u64,
    #[serde(skip)]
    last_ns: u64,
}

impl ChannelStats {
    /// An empty channel.
    pub fn new(topic: &str, schema_name: &str) -> Self {
        Self {
            topic: topic.to_owned(),
            schema_name: schema_name.to_owned(),
            messages: 0,
            first_s: None,
            last_s: None,
            rate_hz: None,
            first_ns: u64::MAX,
            last_ns: 0,
        }
    }

    /// Counts one message stamped `log_time_ns` and updates first, last and rate.
    pub fn observe(&mut self, log_time_ns: u64) {
        self.messages += 1;
        self.first_ns = self.first_ns.min(log_time_ns);
        self.last_ns = self.last_ns.max(log_time_ns);
        self.first_s = Some(self.first_ns as f64 * 1e-9);
        self.last_s = Some(self.last_ns as f64 * 1e-9);
        let span_ns = self.last_ns - self.first_ns;
        self.rate_hz = (self.messages >= 2 && span_ns > 0)
            .then(|| (self.messages - 1) as f64 * 1e9 / span_ns as f64);
    }
}

/// p5, median and p95 of a sample, linearly interpolated between order statistics (numpy's
/// default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Percentiles {
    /// 5th percentile.
    pub p5: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
}

impl Percentiles {
    /// `None` for an empty sample; NaNs are ignored.
    pub fn of(values: &[f64]) -> Option<Self> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| {
            let pos = q * (v.len() - 1) as f64;
            let lo = pos.floor() as usize;
            let hi = pos.ceil() as usize;
            v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
        };
        Some(Self {
            p5: at(0.05),
            median: at(0.5),
            p95: at(0.95),
        })
    }
}

/// One task stage.
#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    /// Stage name, e.g. `pick`.
    pub name: String,
    /// Whether it was reached.
    pub reached: bool,
    /// When [s of sim time]; `None` if not reached.
    pub time_s: Option<f64>,
}

/// Gripper statistics over the grasp phase.
#[derive(Debug, Clone, Serialize)]
pub struct GripperStats {
    /// Joint name, e.g. `joint5`.
    pub joint: String,
    /// Follower samples in the grasp phase.
    pub samples: usize,
    /// Follower angle θ [rad].
    pub angle_rad: Option<Percentiles>,
    /// Follower torque τ [N·m].
    pub torque_nm: Option<Percentiles>,
}

/// The grasp phase: when the gripper held the object.
#[derive(Debug, Clone, Serialize)]
pub struct GraspReport {
    /// Start [s of sim time].
    pub start_s: f64,
    /// End [s of sim time].
    pub end_s: f64,
    /// One entry per gripper joint of the robot (two on a bimanual robot).
    pub joints: Vec<GripperStats>,
}

/// The episode as its last metadata message describes it.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    /// Schema version the file was written with.
    pub schema_version: String,
    /// Task, e.g. `cup-stacking`.
    pub task: String,
    /// Robot model.
    pub robot_model: String,
    /// Robot id.
    pub robot_id: String,
    /// Operator instruction.
    pub instruction: String,
    /// Mode, e.g. `teleop`.
    pub mode: String,
    /// Simulation seed.
    pub seed: u64,
    /// Whether the last metadata is the final one (`false`: the episode did not end normally).
    pub finished: bool,
    /// Whether the task succeeded.
    pub success: bool,
    /// Episode duration from the metadata [s].
    pub duration_s: f64,
    /// Outcome by stage.
    pub stages: Vec<StageReport>,
    /// Grasp-phase gripper statistics; `None` if there was no grasp.
    pub grasp: Option<GraspReport>,
}

/// What `bilat-edge inspect` reports. `Display` is a human table; serialise it for JSON.
#[derive(Debug, Clone, Serialize)]
pub struct InspectReport {
    /// The file.
    pub path: String,
    /// File size [bytes].
    pub file_size_bytes: u64,
    /// Whether the file has a footer (finished by its writer).
    pub finalised: bool,
    /// Why reading stopped early; `None` for an intact file.
    pub truncated: Option<String>,
    /// Messages read.
    pub messages: u64,
    /// Last minus first log time over all messages [s].
    pub duration_s: f64,
    /// Per channel, in order of first appearance.
    pub channels: Vec<ChannelStats>,
    /// Names of the metadata records.
    pub metadata_records: Vec<String>,
    /// The episode, from its last metadata message; `None` if there is none.
    pub episode: Option<EpisodeReport>,
    /// Messages or metadata that could not be understood (the report is partial there).
    pub problems: Vec<String>,
}

impl InspectReport {
    /// The channel with this topic.
    pub fn channel(&self, topic: &str) -> Option<&ChannelStats> {
        self.channels.iter().find(|c| c.topic == topic)
    }
}

/// Follower gripper samples kept while reading (the grasp window is only known at the end).
#[derive(Default)]
struct FollowerSeries {
    /// Names of the kept columns (the gripper joints if the spec was known in time, else all).
    names: Vec<String>,
    /// Their indices in the JointState.
    index: Vec<usize>,
    stamps_ns: Vec<u64>,
    /// Row-major: `names.len()` values per stamp.
    angle: Vec<f64>,
    torque: Vec<f64>,
}

impl FollowerSeries {
    fn push(
        &mut self,
        stamp_ns: u64,
        js: &JointState,
        grippers: Option<&[String]>,
    ) -> Result<(), String> {
        if self.stamps_ns.is_empty() && self.names.is_empty() {
            let keep: Vec<String> = grippers.map_or_else(|| js.name.clone(), <[String]>::to_vec);
            for name in keep {
                let i = js.name.iter().position(|n| *n == name).ok_or_else(|| {
                    format!("gripper joint {name} is not in the follower JointState")
                })?;
                self.names.push(name);
                self.index.push(i);
            }
        }
        self.stamps_ns.push(stamp_ns);
        for &i in &self.index {
            let (Some(a), Some(t)) = (js.position.get(i), js.effort.get(i)) else {
                return Err(format!(
                    "follower JointState at {stamp_ns} ns is missing joint {i}"
                ));
            };
            self.angle.push(*a);
            self.torque.push(*t);
        }
        Ok(())
    }

    fn grasp(&self, grippers: &[String], start_s: f64, end_s: f64) -> Vec<GripperStats> {
        let start_ns = (start_s * 1e9).round();
        let end_ns = (end_s * 1e9).round();
        let width = self.names.len();
        grippers
            .iter()
            .map(|joint| {
                let col = self.names.iter().position(|n| n == joint);
                let (mut angle, mut torque) = (Vec::new(), Vec::new());
                if let Some(c) = col {
                    for (row, &t) in self.stamps_ns.iter().enumerate() {
                        let t = t as f64;
                        if t >= start_ns && t <= end_ns {
                            angle.push(self.angle[row * width + c]);
                            torque.push(self.torque[row * width + c]);
                        }
                    }
                }
                GripperStats {
                    joint: joint.clone(),
                    samples: angle.len(),
                    angle_rad: Percentiles::of(&angle),
                    torque_nm: Percentiles::of(&torque),
                }
            })
            .collect()
    }
}

fn gripper_names(meta: &EpisodeMeta) -> Result<Vec<String>, String> {
    let spec: RobotSpec = serde_json::from_str(&meta.robot_spec_json)
        .map_err(|e| format!("robot_spec_json in the episode metadata is not a robot spec: {e}"))?;
    let names = spec.joint_names();
    Ok(spec
        .gripper_indices()
        .into_iter()
        .map(|i| names[i].clone())
        .collect())
}

/// Reads an episode file and reports what it holds. Works on crashed files (see
/// [`read_messages`]); fails only if the file cannot be read or is not MCAP.
pub fn inspect(path: &Path) -> Result<InspectReport, EdgeError> {
    let follower_topic = Stream::FollowerJointState.topic();
    let meta_topic = Stream::EpisodeMeta.topic();
    let mut channels: Vec<ChannelStats> = Vec::new();
    let mut channel_index: HashMap<String, usize> = HashMap::new();
    let mut problems: Vec<String> = Vec::new();
    let mut last_meta: Option<EpisodeMeta> = None;
    let mut grippers: Option<Vec<String>> = None;
    let mut follower = FollowerSeries::default();
    let mut follower_failed = false;
    let (mut first_ns, mut last_ns) = (u64::MAX, 0u64);

    let outcome = read_messages::<EdgeError>(path, |m| {
        let i = *channel_index.entry(m.topic.to_owned()).or_insert_with(|| {
            channels.push(ChannelStats::new(m.topic, m.schema_name));
            channels.len() - 1
        });
        channels[i].observe(m.log_time_ns);
        first_ns = first_ns.min(m.log_time_ns);
        last_ns = last_ns.max(m.log_time_ns);
        if m.topic == meta_topic {
            match cdr::decode::<EpisodeMeta>(m.data) {
                Ok(meta) => {
                    if grippers.is_none() {
                        match gripper_names(&meta) {
                            Ok(g) => grippers = Some(g),
                            Err(e) => problems.push(e),
                        }
                    }
                    last_meta = Some(meta);
                }
                Err(e) => problems.push(format!("{} at {} ns: {e}", m.topic, m.log_time_ns)),
            }
        } else if m.topic == follower_topic && !follower_failed {
            let pushed = cdr::decode::<JointState>(m.data)
                .map_err(|e| e.to_string())
                .and_then(|js| follower.push(m.log_time_ns, &js, grippers.as_deref()));
            if let Err(e) = pushed {
                problems.push(format!("{}: {e}; grasp statistics left out", m.topic));
                follower_failed = true;
            }
        }
        Ok(())
    })?;

    let episode = last_meta.map(|meta| {
        let stages = meta
            .stage_names
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let reached = meta.stage_reached.get(i).copied().unwrap_or(false);
                let time_s = meta.stage_time_s.get(i).copied().filter(|t| t.is_finite());
                StageReport {
                    name: name.clone(),
                    reached,
                    time_s: if reached { time_s } else { None },
                }
            })
            .collect();
        let grasp =
            (meta.grasp_start_s.is_finite() && meta.grasp_end_s.is_finite() && !follower_failed)
                .then(|| GraspReport {
                    start_s: meta.grasp_start_s,
                    end_s: meta.grasp_end_s,
                    joints: follower.grasp(
                        grippers.as_deref().unwrap_or_default(),
                        meta.grasp_start_s,
                        meta.grasp_end_s,
                    ),
                });
        EpisodeReport {
            schema_version: meta.schema_version,
            task: meta.task,
            robot_model: meta.robot_model,
            robot_id: meta.robot_id,
            instruction: meta.instruction,
            mode: meta.mode,
            seed: meta.seed,
            finished: meta.finished,
            success: meta.success,
            duration_s: meta.duration_s,
            stages,
            grasp,
        }
    });

    Ok(InspectReport {
        path: path.display().to_string(),
        file_size_bytes: outcome.file_size_bytes,
        finalised: outcome.finalised,
        truncated: outcome.truncated,
        messages: outcome.messages,
        duration_s: if outcome.messages > 0 {
            (last_ns - first_ns) as f64 * 1e-9
        } else {
            0.0
        },
        channels,
        metadata_records: outcome.metadata.into_iter().map(|(name, _)| name).collect(),
        episode,
        problems,
    })
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_owned(), |x| format!("{x:.digits$}"))
}

fn fmt_percentiles(p: Option<Percentiles>) -> String {
    p.map_or_else(
        || "-".to_owned(),
        |p| format!("{:.3} / {:.3} / {:.3}", p.p5, p.median, p.p95),
    )
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file        {}", self.path)?;
        writeln!(
            f,
            "size        {:.2} MiB ({} bytes), {}",
            self.file_size_bytes as f64 / f64::from(1u32 << 20),
            self.file_size_bytes,
            if self.finalised {
                "finalised"
            } else {
                "NOT finalised"
            }
        )?;
        if let Some(why) = &self.truncated {
            writeln!(f, "TRUNCATED   {why}")?;
        }
        writeln!(
            f,
            "messages    {} over {:.3} s",
            self.messages, self.duration_s
        )?;
        if !self.metadata_records.is_empty() {
            writeln!(f, "metadata    {}", self.metadata_records.join(", "))?;
        }
        writeln!(f)?;
        let w = self
            .channels
            .iter()
            .map(|c| c.topic.len())
            .max()
            .unwrap_or(5)
            .max(5);
        let s = self
            .channels
            .iter()
            .map(|c| c.schema_name.len())
            .max()
            .unwrap_or(6)
            .max(6);
        writeln!(
            f,
            "{:<w$}  {:<s$}  {:>9}  {:>10}",
            "topic", "schema", "messages", "rate [Hz]"
        )?;
        for c in &self.channels {
            writeln!(
                f,
                "{:<w$}  {:<s$}  {:>9}  {:>10}",
                c.topic,
                c.schema_name,
                c.messages,
                fmt_opt(c.rate_hz, 2)
            )?;
        }
        if let Some(e) = &self.episode {
            writeln!(f)?;
            writeln!(
                f,
                "episode     task {}, robot {} ({}), mode {}, seed {}, schema {}",
                e.task, e.robot_model, e.robot_id, e.mode, e.seed, e.schema_version
            )?;
            writeln!(f, "instruction {:?}", e.instruction)?;
            writeln!(
                f,
                "outcome     {}{} after {:.3} s",
                if e.success { "SUCCESS" } else { "FAILURE" },
                if e.finished {
                    ""
                } else {
                    " (episode did not finish)"
                },
                e.duration_s
            )?;
            if !e.stages.is_empty() {
                let n = e
                    .stages
                    .iter()
                    .map(|st| st.name.len())
                    .max()
                    .unwrap_or(5)
                    .max(5);
                writeln!(f, "  {:<n$}  {:<7}  {:>8}", "stage", "reached", "time [s]")?;
                for st in &e.stages {
                    writeln!(
                        f,
                        "  {:<n$}  {:<7}  {:>8}",
                        st.name,
                        if st.reached { "yes" } else { "no" },
                        fmt_opt(st.time_s, 3)
                    )?;
                }
            }
            match &e.grasp {
                None => writeln!(f, "grasp       none")?,
                Some(g) => {
                    writeln!(
                        f,
                        "grasp       {:.3} – {:.3} s (follower)",
                        g.start_s, g.end_s
                    )?;
                    let n = g
                        .joints
                        .iter()
                        .map(|j| j.joint.len())
                        .max()
                        .unwrap_or(5)
                        .max(5);
                    writeln!(
                        f,
                        "  {:<n$}  {:>7}  {:<29}  torque p5/median/p95 [N·m]",
                        "joint", "samples", "angle p5/median/p95 [rad]",
                    )?;
                    for j in &g.joints {
                        writeln!(
                            f,
                            "  {:<n$}  {:>7}  {:<29}  {}",
                            j.joint,
                            j.samples,
                            fmt_percentiles(j.angle_rad),
                            fmt_percentiles(j.torque_nm)
                        )?;
                    }
                }
            }
        }
        for p in &self.problems {
            writeln!(f, "problem     {p}")?;
        }
        Ok(())
    }
}

/// The `bilat.episode` metadata record of a file, if it has one (the last one wins).
pub fn episode_metadata(outcome: &ReadOutcome) -> Option<&BTreeMap<String, String>> {
    outcome
        .metadata
        .iter()
        .rev()
        .find(|(name, _)| name == EPISODE_METADATA_NAME)
        .map(|(_, kv)| kv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recorder::testing::{self, FRAMES, LEADER, TOTAL};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let p = Percentiles::of(&[4.0, 1.0, 3.0, 2.0, 5.0]).expect("non-empty");
        // positions 0.2, 2, 3.8 in the sorted [1, 2, 3, 4, 5]
        assert!(
            close(p.p5, 1.2) && close(p.median, 3.0) && close(p.p95, 4.8),
            "{p:?}"
        );
        let one = Percentiles::of(&[2.5]).expect("non-empty");
        assert_eq!((one.p5, one.median, one.p95), (2.5, 2.5, 2.5));
        assert!(Percentiles::of(&[]).is_none());
        assert!(Percentiles::of(&[f64::NAN]).is_none());
    }

    #[test]
    fn channel_stats_measure_the_rate_from_first_to_last_stamp() {
        let mut c = ChannelStats::new("/x", "s");
        assert_eq!(c.rate_hz, None);
        c.observe(0);
        assert_eq!(c.rate_hz, None);
        for k in 1..=100u64 {
            c.observe(k * 10_000_000);
        }
        assert_eq!(c.messages, 101);
        assert!(close(c.rate_hz.expect("rate"), 100.0));
        assert!(close(c.last_s.expect("last"), 1.0));
    }

    #[test]
    fn inspect_reports_counts_rates_stages_and_grasp_percentiles() {
        let dir = testing::tmp_dir("inspect-full");
        let path = dir.join("ep.mcap");
        testing::record(&path);
        let r = inspect(&path).expect("inspect");
        assert!(r.finalised && r.truncated.is_none(), "{r}");
        assert!(r.problems.is_empty(), "{:?}", r.problems);
        assert_eq!(r.messages, TOTAL);
        assert!(close(r.duration_s, 2.0), "{}", r.duration_s);
        assert_eq!(
            r.file_size_bytes,
            std::fs::metadata(&path).expect("stat").len()
        );
        assert_eq!(r.channels.len(), 7);
        for topic in ["/leader/joint_state", "/follower/joint_state"] {
            let c = r.channel(topic).expect(topic);
            assert_eq!(c.messages, LEADER);
            assert_eq!(c.schema_name, "sensor_msgs/msg/JointState");
            let rate = c.rate_hz.expect("rate");
            assert!((rate - 1000.0).abs() < 10.0, "{topic}: {rate} Hz");
            assert!(close(rate, 1000.0), "1999 intervals over 1.999 s: {rate}");
        }
        for camera in ["overhead", "side", "gripper"] {
            let c = r.channel(&format!("/camera/{camera}")).expect(camera);
            assert_eq!(c.messages, FRAMES);
            assert_eq!(c.schema_name, "sensor_msgs/msg/Image");
            assert!(close(c.rate_hz.expect("rate"), 100.0));
        }
        assert_eq!(r.metadata_records, [crate::recorder::EPISODE_METADATA_NAME]);

        let e = r.episode.as_ref().expect("episode");
        assert_eq!(
            (e.task.as_str(), e.mode.as_str(), e.seed),
            ("cup-stacking", "teleop", 7)
        );
        assert_eq!(e.instruction, "softly grasp the cup");
        assert_eq!(e.robot_model, "open-manipulator-x");
        assert!(e.finished && !e.success);
        let stages: Vec<(&str, bool, Option<f64>)> = e
            .stages
            .iter()
            .map(|s| (s.name.as_str(), s.reached, s.time_s))
            .collect();
        assert_eq!(
            stages,
            [
                ("pick", true, Some(0.6)),
                ("move", true, Some(1.2)),
                ("place", true, Some(1.7)),
                ("success", false, None)
            ]
        );

        // Joint5 angle = t over ticks 500..=1500: 1001 samples, p5 at index 50 → 0.55 rad.
        let g = e.grasp.as_ref().expect("grasp");
        assert_eq!(g.joints.len(), 1);
        let j5 = &g.joints[0];
        assert_eq!(j5.joint, "joint5");
        assert_eq!(j5.samples, 1001);
        let a = j5.angle_rad.expect("angle");
        assert!(
            close(a.p5, 0.55) && close(a.median, 1.0) && close(a.p95, 1.45),
            "{a:?}"
        );
        let t = j5.torque_nm.expect("torque");
        assert!(
            close(t.p5, -1.45) && close(t.median, -1.0) && close(t.p95, -0.55),
            "{t:?}"
        );

        let text = r.to_string();
        for needle in [
            "/follower/joint_state",
            "1000.00",
            "100.00",
            "joint5",
            "0.550 / 1.000 / 1.450",
            "place",
            "finalised",
        ] {
            assert!(text.contains(needle), "{needle} missing from\n{text}");
        }
        if let Some(keep) = std::env::var_os("BILAT_KEEP_MCAP") {
            // For trying tests/python/check_mcap.py --expect-json by hand.
            let mut json_path = std::path::PathBuf::from(keep);
            json_path.set_extension("json");
            let text = serde_json::to_string_pretty(&r).expect("json");
            std::fs::write(&json_path, text).expect("write inspect json");
            json_path.set_extension("txt");
            std::fs::write(&json_path, r.to_string()).expect("write inspect table");
        }
        let json: serde_json::Value = serde_json::to_value(&r).expect("json");
        assert_eq!(json["episode"]["grasp"]["joints"][0]["samples"], 1001);
        assert!(json["channels"][0]["messages"].as_u64().is_some());
        assert!(json["truncated"].is_null());
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn a_truncated_file_reports_what_it_holds() {
        let dir = testing::tmp_dir("inspect-cut");
        let path = dir.join("ep.mcap");
        testing::record(&path);
        let full = inspect(&path).expect("inspect");
        let bytes = std::fs::read(&path).expect("read");
        let cut_path = dir.join("cut.mcap");
        let mut previous = 0;
        for fraction in [0.25, 0.5, 0.75, 0.9, 0.999] {
            let cut = (bytes.len() as f64 * fraction) as usize;
            std::fs::write(&cut_path, &bytes[..cut]).expect("write");
            let r = inspect(&cut_path).expect("a truncated file is still inspected");
            let why = r.truncated.as_deref().expect("truncated is reported");
            assert!(why.contains("no footer"), "{why}");
            assert!(!r.finalised);
            assert!(
                r.messages > 0 && r.messages <= full.messages,
                "{} at {cut}",
                r.messages
            );
            assert!(
                r.messages >= previous,
                "more bytes never give fewer messages"
            );
            previous = r.messages;
            for c in &r.channels {
                let f = full.channel(&c.topic).expect("known topic");
                assert!(c.messages <= f.messages, "{}", c.topic);
            }
            assert!(r.to_string().contains("TRUNCATED"));
        }
        // Cutting only the end magic keeps every message.
        std::fs::write(&cut_path, &bytes[..bytes.len() - 1]).expect("write");
        let r = inspect(&cut_path).expect("inspect");
        assert_eq!(r.messages, full.messages);
        assert!(r.truncated.is_some());
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn the_loss_from_a_cut_is_bounded_by_the_flush_interval() {
        let dir = testing::tmp_dir("inspect-bound");
        let path = dir.join("ep.mcap");
        testing::record(&path);
        let bytes = std::fs::read(&path).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("summary")
            .expect("has one");
        // Cut a few bytes past the end of each chunk (inside whatever follows it): exactly the
        // messages of the complete chunks must be readable.
        let cut_path = dir.join("cut.mcap");
        let mut chunks: Vec<_> = summary.chunk_indexes.iter().collect();
        chunks.sort_by_key(|c| c.chunk_start_offset);
        let mut complete = 0u64;
        let mut last = 0;
        for chunk in chunks {
            complete += summary.stream_chunk(&bytes, chunk).expect("chunk").count() as u64;
            let end = (chunk.chunk_start_offset + chunk.chunk_length) as usize;
            let cut = (end + 7).min(bytes.len() - 1);
            std::fs::write(&cut_path, &bytes[..cut]).expect("write");
            let r = inspect(&cut_path).expect("inspect");
            assert_eq!(r.messages, complete, "cut at {cut}");
            last = r.messages;
        }
        assert!(
            last >= TOTAL - crate::recorder::DEFAULT_FLUSH_EVERY_MESSAGES as u64,
            "{last}"
        );
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn files_that_are_not_mcap_are_errors_and_missing_files_name_the_path() {
        let dir = testing::tmp_dir("inspect-bad");
        let junk = dir.join("junk.mcap");
        std::fs::write(&junk, b"this is not an mcap file at all").expect("write");
        let err = inspect(&junk).expect_err("not mcap");
        assert!(
            matches!(err, EdgeError::Schema(bilat_schemas::SchemaError::Mcap(_))),
            "{err:?}"
        );
        assert!(err.to_string().contains("junk.mcap"), "{err}");
        let missing = dir.join("missing.mcap");
        let err = inspect(&missing).expect_err("missing");
        assert!(
            matches!(
                err,
                EdgeError::Schema(bilat_schemas::SchemaError::Read { .. })
            ),
            "{err:?}"
        );
        assert!(err.to_string().contains("missing.mcap"), "{err}");
        let empty = dir.join("empty.mcap");
        std::fs::write(&empty, b"").expect("write");
        assert!(inspect(&empty).is_err());
        std::fs::remove_dir_all(dir).expect("clean up");
    }

    #[test]
    fn a_recording_without_joints_has_no_grasp_statistics_but_no_error() {
        let dir = testing::tmp_dir("inspect-empty");
        let path = dir.join("ep.mcap");
        let recorder =
            crate::recorder::Recorder::start(testing::config(&path), None).expect("start");
        recorder
            .tap()
            .send(crate::recorder::TapMsg::Meta {
                stamp_ns: 0,
                meta: Box::new(testing::meta(true)),
            })
            .expect("send");
        recorder.finish().expect("finish");
        let r = inspect(&path).expect("inspect");
        assert_eq!(r.messages, 1);
        assert_eq!(r.duration_s, 0.0);
        let g = r.episode.expect("episode").grasp.expect("grasp window");
        assert_eq!(g.joints[0].samples, 0);
        assert!(g.joints[0].angle_rad.is_none());
        std::fs::remove_dir_all(dir).expect("clean up");
    }
}
