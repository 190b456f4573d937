//! Messages → Rerun: the part shared by the live bridge and replay.
//!
//! [`Bridge::handle`] takes one message as it travels (key expression + CDR bytes), decodes it
//! through `bilat_schemas` and logs it under the [`crate::layout`] entities. Nothing a message
//! carries can make it panic: unknown keys and undecodable payloads are counted
//! ([`Counters`]), shown on `bridge/log` and `bridge/*`, and dropped.
//!
//! Joint states (1 kHz) are buffered per series and sent as columns
//! ([`rerun::RecordingStream::send_columns`]), [`BridgeOptions::flush_samples`] samples at a time.
//! With [`BridgeOptions::decimate`] = N > 1 every N consecutive samples of a series become two —
//! their minimum and their maximum, at their own times — so peaks survive decimation exactly.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;

use bilat_schemas::cdr::decode;
use bilat_schemas::keys::{RobotId, Stream};
use bilat_schemas::msg::{ActionChunk, EdgeStatus, EpisodeMeta, Image, JointState, StringMsg};
use bilat_schemas::robot::RobotSpec;
use rerun::RecordingStream;
use rerun::log::TimeColumn;
use serde::Serialize;

use crate::DashError;
use crate::blueprint::{self, RobotView};
use crate::figures::{self, ForceHistograms, Series};
use crate::layout::{self, EPISODE, SIM_TIME, WALL_TIME};

/// Options of a [`Bridge`].
#[derive(Debug, Clone)]
pub struct BridgeOptions {
    /// Keep every sample (1) or the min and max of every N samples of a 1 kHz series (N > 1).
    /// Default 1.
    pub decimate: usize,
    /// Samples of a series buffered before they are sent as one column batch. Default 100.
    pub flush_samples: usize,
    /// Live mode: messages carry an arrival time, logged on [`WALL_TIME`]. Default false.
    pub live: bool,
    /// Only robots whose id matches (None: all).
    pub robots: Option<RobotFilter>,
}

impl Default for BridgeOptions {
    fn default() -> Self {
        Self {
            decimate: 1,
            flush_samples: 100,
            live: false,
            robots: None,
        }
    }
}

/// A robot id filter, a glob such as `cell-*` or `{cell-1,cell-2}`.
#[derive(Debug, Clone)]
pub struct RobotFilter {
    pattern: String,
    matcher: globset::GlobMatcher,
}

impl RobotFilter {
    /// Compiles `pattern`; an invalid glob is an error that says why.
    pub fn new(pattern: &str) -> Result<Self, DashError> {
        let glob = globset::Glob::new(pattern).map_err(|e| DashError::Glob {
            pattern: pattern.to_owned(),
            reason: e.kind().to_string(),
        })?;
        Ok(Self {
            pattern: pattern.to_owned(),
            matcher: glob.compile_matcher(),
        })
    }

    /// Whether `robot` passes.
    pub fn matches(&self, robot: &str) -> bool {
        self.matcher.is_match(robot)
    }

    /// The pattern given.
    pub fn pattern(&self) -> &str {
        &self.pattern
    }
}

/// What the bridge saw and did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Counters {
    /// Messages handed to the bridge.
    pub received: u64,
    /// Messages logged to Rerun.
    pub logged: u64,
    /// Payloads that did not decode as their stream's type (or carried unusable data).
    pub decode_errors: u64,
    /// Keys / topics that are not Bi-LAT streams.
    pub unknown_keys: u64,
    /// Messages of robots outside the `--robots` filter.
    pub filtered: u64,
    /// Messages lost before the bridge (live: its queue was full).
    pub dropped: u64,
    /// Known streams not shown (observations: their images are the camera streams).
    pub not_shown: u64,
    /// Joint samples sent to Rerun (after decimation).
    pub samples_logged: u64,
}

/// One sample of a series: (time \[s\], wall time \[ns\], value).
type Sample = (f64, i64, f64);

/// One 1 kHz series being buffered.
struct Column {
    entity: String,
    times: Vec<f64>,
    episodes: Vec<i64>,
    walls: Vec<i64>,
    values: Vec<f64>,
    /// Min/max decimation: (t, wall, value) of the minimum and maximum, samples so far.
    bucket: Option<(Sample, Sample, usize)>,
    bucket_episode: i64,
}

impl Column {
    fn new(entity: String) -> Self {
        Self {
            entity,
            times: Vec::new(),
            episodes: Vec::new(),
            walls: Vec::new(),
            values: Vec::new(),
            bucket: None,
            bucket_episode: 0,
        }
    }

    fn emit(&mut self, t: f64, ep: i64, wall: i64, v: f64) {
        self.times.push(t);
        self.episodes.push(ep);
        self.walls.push(wall);
        self.values.push(v);
    }

    fn push(&mut self, t: f64, ep: i64, wall: i64, v: f64, decimate: usize) {
        if decimate <= 1 {
            self.emit(t, ep, wall, v);
            return;
        }
        if self.bucket.is_some() && self.bucket_episode != ep {
            self.close_bucket();
        }
        self.bucket_episode = ep;
        let s = (t, wall, v);
        let b = self.bucket.get_or_insert((s, s, 0));
        if v < b.0.2 {
            b.0 = s;
        }
        if v > b.1.2 {
            b.1 = s;
        }
        b.2 += 1;
        if b.2 >= decimate {
            self.close_bucket();
        }
    }

    fn close_bucket(&mut self) {
        let Some((lo, hi, _)) = self.bucket.take() else {
            return;
        };
        let ep = self.bucket_episode;
        let (a, b) = if lo.0 <= hi.0 { (lo, hi) } else { (hi, lo) };
        self.emit(a.0, ep, a.1, a.2);
        if b.0 != a.0 {
            self.emit(b.0, ep, b.1, b.2);
        }
    }

    /// Sends what is buffered; returns the number of samples sent.
    fn flush(&mut self, rec: &RecordingStream, live: bool) -> Result<usize, DashError> {
        if self.times.is_empty() {
            return Ok(0);
        }
        let n = self.times.len();
        let mut indexes = vec![
            TimeColumn::new_duration_secs(SIM_TIME, self.times.drain(..)),
            TimeColumn::new_sequence(EPISODE, self.episodes.drain(..)),
        ];
        if live {
            indexes.push(TimeColumn::new_timestamp_nanos_since_epoch(
                WALL_TIME,
                self.walls.drain(..),
            ));
        } else {
            self.walls.clear();
        }
        let columns = rerun::Scalars::new(self.values.drain(..))
            .columns_of_unit_batches()
            .map_err(|e| DashError::rerun("serialising scalars", e))?;
        rec.send_columns(self.entity.as_str(), indexes, columns)
            .map_err(|e| DashError::rerun(format!("logging {}", self.entity), e))?;
        Ok(n)
    }
}

const LEADER: usize = 0;
const FOLLOWER: usize = 1;
const PREDICTED: usize = 2;

/// Colours of leader, follower, predicted series.
const ROLE_COLOURS: [[u8; 3]; 3] = [[31, 119, 180], [255, 127, 14], [44, 160, 44]];

#[derive(Default)]
struct RobotState {
    joint_names: Vec<String>,
    /// Index `(joint * 3 + quantity) * 3 + role`.
    columns: Vec<Option<Column>>,
    cameras: BTreeSet<String>,
    /// Follower gripper joints (indices), from the robot spec; empty until it arrives.
    grippers: Vec<usize>,
    episode: i64,
    offset_s: f64,
    max_t: f64,
    has_data: bool,
    last_follower_t: f64,
    instruction: String,
    grasp: Vec<(f64, f64, f64)>,
    brain: bool,
    status: bool,
    mode: String,
    reason: String,
    chunks: u64,
    online: Option<bool>,
}

/// Cap on buffered grasp samples per episode (about 17 min at 1 kHz).
const MAX_GRASP_SAMPLES: usize = 1 << 20;

/// Decode errors / unknown keys shown individually per key before only every 1000th is.
const SHOWN_PER_KEY: u64 = 5;

/// Decodes Bi-LAT messages and logs them to a Rerun recording; see the module docs.
pub struct Bridge {
    rec: RecordingStream,
    opts: BridgeOptions,
    robots: BTreeMap<String, RobotState>,
    brains: BTreeSet<String>,
    histograms: ForceHistograms,
    counters: Counters,
    problems: HashMap<String, u64>,
    blueprint_dirty: bool,
}

impl Bridge {
    /// A bridge logging to `rec`; `histograms` may hold a training distribution already (its
    /// bins are kept for the live data).
    pub fn new(rec: RecordingStream, opts: BridgeOptions, histograms: ForceHistograms) -> Self {
        let mut b = Self {
            rec,
            opts,
            robots: BTreeMap::new(),
            brains: BTreeSet::new(),
            histograms,
            counters: Counters::default(),
            problems: HashMap::new(),
            blueprint_dirty: true,
        };
        let instructions: Vec<String> = b.histograms.instructions.keys().cloned().collect();
        for i in &instructions {
            b.log_histograms(i, Series::Train);
        }
        b
    }

    /// The recording.
    pub fn recording(&self) -> &RecordingStream {
        &self.rec
    }

    /// What happened so far.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Counts messages lost before the bridge (e.g. a full queue).
    pub fn add_dropped(&mut self, n: u64) {
        self.counters.dropped += n;
    }

    /// The force histograms (training + what the bridge saw).
    pub fn histograms(&self) -> &ForceHistograms {
        &self.histograms
    }

    /// Robot ids seen.
    pub fn robots(&self) -> impl Iterator<Item = &str> {
        self.robots.keys().map(String::as_str)
    }

    /// One message as it travels on Zenoh: key `bilat/<robot>/<stream>`, CDR bytes, and (live)
    /// its arrival time \[ns since the Unix epoch\].
    pub fn handle(&mut self, key: &str, payload: &[u8], wall_ns: Option<i64>) {
        self.counters.received += 1;
        let Some((robot, stream)) = Stream::parse_key(key) else {
            self.counters.unknown_keys += 1;
            self.problem(key, "not a Bi-LAT stream key", wall_ns);
            return;
        };
        self.dispatch(&robot, &stream, key, payload, wall_ns);
    }

    /// One message of `robot` as stored in MCAP: topic `/<stream>`.
    pub fn handle_topic(&mut self, robot: &RobotId, topic: &str, payload: &[u8]) {
        self.counters.received += 1;
        let Some(stream) = Stream::parse_topic(topic) else {
            self.counters.unknown_keys += 1;
            self.problem(topic, "not a Bi-LAT topic", None);
            return;
        };
        self.dispatch(robot, &stream, topic, payload, None);
    }

    fn dispatch(
        &mut self,
        robot: &RobotId,
        stream: &Stream,
        key: &str,
        payload: &[u8],
        wall_ns: Option<i64>,
    ) {
        if let Some(f) = &self.opts.robots
            && !f.matches(robot.as_str())
        {
            self.counters.filtered += 1;
            return;
        }
        let wall = wall_ns.unwrap_or(0);
        let r = robot.as_str();
        let result = match stream {
            Stream::LeaderJointState => decode::<JointState>(payload)
                .map_err(DashError::from)
                .and_then(|js| self.joint_state(r, LEADER, &js, wall)),
            Stream::FollowerJointState => decode::<JointState>(payload)
                .map_err(DashError::from)
                .and_then(|js| self.joint_state(r, FOLLOWER, &js, wall)),
            Stream::Camera(name) => decode::<Image>(payload)
                .map_err(DashError::from)
                .and_then(|im| self.image(r, name, &im, wall)),
            Stream::Instruction => decode::<StringMsg>(payload)
                .map_err(DashError::from)
                .and_then(|s| self.instruction(r, &s.data, wall)),
            Stream::EpisodeMeta => decode::<EpisodeMeta>(payload)
                .map_err(DashError::from)
                .and_then(|m| self.episode_meta(r, &m, wall)),
            Stream::ActionChunk => decode::<ActionChunk>(payload)
                .map_err(DashError::from)
                .and_then(|c| self.action_chunk(r, &c, wall)),
            Stream::Status => decode::<EdgeStatus>(payload)
                .map_err(DashError::from)
                .and_then(|s| self.edge_status(r, &s, wall)),
            Stream::Observation => {
                self.counters.not_shown += 1;
                return;
            }
        };
        match result {
            Ok(()) => self.counters.logged += 1,
            Err(DashError::Rerun { what, reason }) => {
                // The sink refused: count it as not logged, say so once per kind.
                self.problem(&what, &reason, wall_ns);
            }
            Err(e) => {
                self.counters.decode_errors += 1;
                self.problem(key, &e.to_string(), wall_ns);
            }
        }
    }

    fn problem(&mut self, key: &str, what: &str, wall_ns: Option<i64>) {
        let n = self.problems.entry(key.to_owned()).or_insert(0);
        *n += 1;
        let n = *n;
        if n <= SHOWN_PER_KEY || n.is_multiple_of(1000) {
            tracing::warn!("{key}: {what} ({n} so far)");
            self.rec.reset_time();
            if let Some(w) = wall_ns {
                self.rec.set_timestamp_nanos_since_epoch(WALL_TIME, w);
            }
            let text = format!("{key}: {what} ({n} so far)");
            self.rec
                .log(
                    layout::BRIDGE_LOG,
                    &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::WARN),
                )
                .ok();
            self.log_counters(wall_ns);
        }
    }

    /// Sets the per-thread time of a robot message.
    fn set_time(&self, t: f64, episode: i64, wall: i64) {
        self.rec.reset_time();
        self.rec.set_duration_secs(SIM_TIME, t);
        self.rec.set_time_sequence(EPISODE, episode);
        if self.opts.live {
            self.rec.set_timestamp_nanos_since_epoch(WALL_TIME, wall);
        }
    }

    fn robot(&mut self, r: &str) -> &mut RobotState {
        if !self.robots.contains_key(r) {
            self.blueprint_dirty = true;
        }
        self.robots.entry(r.to_owned()).or_default()
    }

    /// Starts a new episode of `r` if data was logged since the last start.
    fn begin_episode(&mut self, r: &str) -> Result<(), DashError> {
        let st = self.robot(r);
        if st.has_data {
            st.episode += 1;
            st.offset_s = st.max_t + 1.0;
            st.max_t = st.offset_s;
            st.last_follower_t = st.offset_s;
            st.has_data = false;
            st.grasp.clear();
        }
        self.flush_robot(r)
    }

    /// Continuous time of an episode-relative stamp; starts a new episode when the follower's
    /// time jumps back (an episode start that was missed).
    fn time_of(&mut self, r: &str, t_ep: f64, follower: bool) -> Result<(f64, i64), DashError> {
        let st = self.robot(r);
        let mut t = st.offset_s + t_ep;
        if follower && st.has_data && t < st.last_follower_t - 0.5 {
            self.begin_episode(r)?;
            let st = self.robot(r);
            t = st.offset_s + t_ep;
        }
        let st = self.robot(r);
        st.has_data = true;
        st.max_t = st.max_t.max(t);
        if follower {
            st.last_follower_t = t;
        }
        Ok((t, st.episode))
    }

    fn column_index(st: &mut RobotState, name: &str) -> (usize, bool) {
        if let Some(i) = st.joint_names.iter().position(|n| n == name) {
            return (i, false);
        }
        st.joint_names.push(name.to_owned());
        st.columns.resize_with(st.joint_names.len() * 9, || None);
        (st.joint_names.len() - 1, true)
    }

    #[allow(clippy::too_many_arguments)]
    fn push_joint(
        &mut self,
        r: &str,
        role: usize,
        names: &[String],
        values: [&[f64]; 3],
        t: f64,
        ep: i64,
        wall: i64,
    ) -> Result<(), DashError> {
        let decimate = self.opts.decimate;
        let flush_at = self.opts.flush_samples.max(1);
        let n = values.iter().map(|v| v.len()).max().unwrap_or(0);
        let mut full = false;
        let mut new_entities = Vec::new();
        {
            let st = self.robots.entry(r.to_owned()).or_default();
            for j in 0..n {
                let name = names
                    .get(j)
                    .cloned()
                    .unwrap_or_else(|| format!("joint{}", j + 1));
                let (ji, added) = Self::column_index(st, &name);
                if added {
                    self.blueprint_dirty = true;
                }
                for (q, vals) in values.iter().enumerate() {
                    let Some(&v) = vals.get(j) else { continue };
                    let slot = &mut st.columns[(ji * 3 + q) * 3 + role];
                    let col = slot.get_or_insert_with(|| {
                        let e = layout::joint(r, &name, layout::QUANTITIES[q], layout::ROLES[role]);
                        new_entities.push(e.clone());
                        Column::new(e)
                    });
                    col.push(t, ep, wall, v, decimate);
                    full |= col.times.len() >= flush_at;
                }
            }
        }
        for e in new_entities {
            self.rec
                .log_static(
                    e.as_str(),
                    &rerun::SeriesLines::new()
                        .with_names([layout::ROLES[role]])
                        .with_colors([ROLE_COLOURS[role]]),
                )
                .map_err(|e| DashError::rerun("logging series style", e))?;
        }
        if full {
            self.flush_robot(r)?;
        }
        Ok(())
    }

    fn joint_state(
        &mut self,
        r: &str,
        role: usize,
        js: &JointState,
        wall: i64,
    ) -> Result<(), DashError> {
        let t_ep = js.header.stamp.as_secs_f64();
        let (t, ep) = self.time_of(r, t_ep, role == FOLLOWER)?;
        if role == FOLLOWER {
            let st = self.robot(r);
            // Every gripper's samples, pooled (the last joint until the spec arrives).
            let last = [js.position.len().saturating_sub(1)];
            let grippers = if st.grippers.is_empty() {
                &last[..]
            } else {
                &st.grippers[..]
            };
            for &g in grippers {
                if let (Some(a), Some(tq)) = (js.position.get(g), js.effort.get(g))
                    && st.grasp.len() < MAX_GRASP_SAMPLES
                {
                    st.grasp.push((t_ep, *a, *tq));
                }
            }
        }
        self.push_joint(
            r,
            role,
            &js.name,
            [&js.position, &js.velocity, &js.effort],
            t,
            ep,
            wall,
        )
    }

    fn image(&mut self, r: &str, name: &str, im: &Image, wall: i64) -> Result<(), DashError> {
        let (w, h, step) = (im.width as usize, im.height as usize, im.step as usize);
        let channels = match im.encoding.as_str() {
            "rgb8" | "bgr8" => 3,
            "mono8" => 1,
            other => {
                return Err(DashError::BadData(format!(
                    "camera {name}: unsupported image encoding {other:?} (rgb8, bgr8, mono8)"
                )));
            }
        };
        if w == 0 || h == 0 || step < w * channels || im.data.len() < step * h {
            return Err(DashError::BadData(format!(
                "camera {name}: image {w}×{h} {} with step {step} needs {} bytes, has {}",
                im.encoding,
                step * h,
                im.data.len()
            )));
        }
        let mut px = Vec::with_capacity(w * h * channels);
        for row in 0..h {
            px.extend_from_slice(&im.data[row * step..row * step + w * channels]);
        }
        if im.encoding == "bgr8" {
            for p in px.chunks_exact_mut(3) {
                p.swap(0, 2);
            }
        }
        let (t, ep) = self.time_of(r, im.header.stamp.as_secs_f64(), false)?;
        if self.robot(r).cameras.insert(name.to_owned()) {
            self.blueprint_dirty = true;
        }
        self.set_time(t, ep, wall);
        let image = if channels == 3 {
            rerun::Image::from_rgb24(px, [w as u32, h as u32])
        } else {
            rerun::Image::from_l8(px, [w as u32, h as u32])
        };
        self.rec
            .log(layout::camera(r, name), &image)
            .map_err(|e| DashError::rerun("logging an image", e))
    }

    fn event(&self, r: &str, text: &str, warn: bool) -> Result<(), DashError> {
        let level = if warn {
            rerun::TextLogLevel::WARN
        } else {
            rerun::TextLogLevel::INFO
        };
        self.rec
            .log(
                layout::events(r),
                &rerun::TextLog::new(text).with_level(level),
            )
            .map_err(|e| DashError::rerun("logging an event", e))
    }

    fn now(&self, r: &str) -> (f64, i64) {
        self.robots
            .get(r)
            .map_or((0.0, 0), |s| (s.max_t, s.episode))
    }

    fn instruction(&mut self, r: &str, text: &str, wall: i64) -> Result<(), DashError> {
        let (t, ep) = self.now(r);
        text.clone_into(&mut self.robot(r).instruction);
        self.set_time(t, ep, wall);
        self.rec
            .log(layout::instruction(r), &rerun::TextLog::new(text))
            .map_err(|e| DashError::rerun("logging the instruction", e))
    }

    fn episode_meta(&mut self, r: &str, m: &EpisodeMeta, wall: i64) -> Result<(), DashError> {
        if !m.finished {
            self.begin_episode(r)?;
        }
        let spec: Option<RobotSpec> = serde_json::from_str(&m.robot_spec_json).ok();
        {
            let st = self.robot(r);
            st.instruction.clone_from(&m.instruction);
            if let Some(spec) = &spec {
                st.grippers = spec.gripper_indices();
            }
        }
        if let Some(spec) = &spec {
            let st = self.robots.entry(r.to_owned()).or_default();
            for n in spec.joint_names() {
                if Self::column_index(st, &n).1 {
                    self.blueprint_dirty = true;
                }
            }
        }
        for c in &m.camera_names {
            if self.robot(r).cameras.insert(c.clone()) {
                self.blueprint_dirty = true;
            }
        }
        let (offset, ep) = {
            let st = self.robot(r);
            (st.offset_s, st.episode)
        };
        if !m.finished {
            self.set_time(offset, ep, wall);
            return self.event(
                r,
                &format!(
                    "episode {ep} started: {} on {} ({}), instruction {:?}, seed {}",
                    m.task, m.robot_model, m.mode, m.instruction, m.seed
                ),
                false,
            );
        }
        for ((name, reached), t) in m
            .stage_names
            .iter()
            .zip(&m.stage_reached)
            .zip(&m.stage_time_s)
        {
            if *reached && t.is_finite() {
                self.set_time(offset + t, ep, wall);
                self.event(r, &format!("stage {name} reached at {t:.2} s"), false)?;
            }
        }
        if m.grasp_start_s.is_finite() {
            self.set_time(offset + m.grasp_start_s, ep, wall);
            self.event(r, "grasp window starts", false)?;
        }
        if m.grasp_end_s.is_finite() {
            self.set_time(offset + m.grasp_end_s, ep, wall);
            self.event(r, "grasp window ends", false)?;
        }
        self.set_time(offset + m.duration_s.max(0.0), ep, wall);
        let stages: Vec<String> = m
            .stage_names
            .iter()
            .zip(&m.stage_reached)
            .map(|(n, ok)| format!("{n} {}", if *ok { "✓" } else { "✗" }))
            .collect();
        self.event(
            r,
            &format!(
                "episode {ep} finished: {} in {:.2} s ({})",
                if m.success { "SUCCESS" } else { "FAILED" },
                m.duration_s,
                stages.join(", ")
            ),
            !m.success,
        )?;
        let samples = {
            let st = self.robot(r);
            let s = figures::in_grasp_window(m, &st.grasp);
            st.grasp.clear();
            s
        };
        if !samples.is_empty() {
            let new = !self.histograms.instructions.contains_key(&m.instruction);
            self.histograms.add(&m.instruction, Series::Runs, &samples);
            self.blueprint_dirty |= new;
            self.log_histograms(&m.instruction, Series::Runs);
        }
        Ok(())
    }

    /// Logs the runs' bar charts of every instruction (at the current time).
    pub fn log_runs_histograms(&mut self) {
        let instructions: Vec<String> = self.histograms.instructions.keys().cloned().collect();
        for i in &instructions {
            self.log_histograms(i, Series::Runs);
        }
    }

    /// Logs the bar charts of one instruction and series at the current time.
    fn log_histograms(&mut self, instruction: &str, series: Series) {
        let Some(ih) = self.histograms.instructions.get(instruction) else {
            return;
        };
        let pair = ih.series(series);
        let (name, colour) = match series {
            Series::Train => ("train", figures::TRAIN_RGB),
            Series::Runs => ("runs", figures::RUNS_RGB),
        };
        for (q, h) in [("angle", &pair.angle), ("torque", &pair.torque)] {
            let centres: Vec<f64> = (0..h.bins.n).map(|i| h.bins.centre(i)).collect();
            let chart = rerun::BarChart::new(h.density())
                .with_abscissa(centres)
                .with_color(colour);
            let entity = layout::histogram(instruction, q, name);
            let r = if series == Series::Train {
                self.rec.log_static(entity.as_str(), &chart)
            } else {
                self.rec.log(entity.as_str(), &chart)
            };
            if let Err(e) = r {
                tracing::warn!("cannot log {entity}: {e}");
            }
        }
    }

    fn action_chunk(&mut self, r: &str, c: &ActionChunk, wall: i64) -> Result<(), DashError> {
        let (t, ep) = self.time_of(r, c.header.stamp.as_secs_f64(), false)?;
        let first_brain = {
            let st = self.robot(r);
            st.chunks += 1;
            !std::mem::replace(&mut st.brain, true)
        };
        self.blueprint_dirty |= first_brain;
        self.set_time(t, ep, wall);
        let chunks = self.robot(r).chunks;
        let mut scalars = vec![
            ("queue_s", c.queue_s),
            ("model_s", c.model_s),
            ("batch_size", f64::from(c.batch_size)),
            ("chunks", chunks as f64),
        ];
        if self.opts.live && c.observation_sent_wall_ns > 0 && wall > 0 {
            scalars.push((
                "obs_to_chunk_s",
                (wall - c.observation_sent_wall_ns as i64) as f64 * 1e-9,
            ));
        }
        for (what, v) in scalars {
            self.rec
                .log(layout::brain(r, what), &rerun::Scalars::new([v]))
                .map_err(|e| DashError::rerun("logging chunk timing", e))?;
        }
        // The chunk's first action: predicted leader beside the measured leader.
        let joints = c.joint_names.len();
        if joints > 0 && c.steps > 0 {
            let first = |v: &[f64]| v.get(..joints).map(<[f64]>::to_vec).unwrap_or_default();
            let (a, v, tq) = (first(&c.angle), first(&c.velocity), first(&c.torque));
            let period = if c.period_s.is_finite() {
                c.period_s
            } else {
                0.0
            };
            self.push_joint(
                r,
                PREDICTED,
                &c.joint_names,
                [&a, &v, &tq],
                t + period,
                ep,
                wall,
            )?;
        }
        Ok(())
    }

    fn edge_status(&mut self, r: &str, s: &EdgeStatus, wall: i64) -> Result<(), DashError> {
        let (t, ep) = self.time_of(r, s.header.stamp.as_secs_f64(), false)?;
        let (changed, first) = {
            let st = self.robot(r);
            let changed = st.mode != s.mode || st.reason != s.reason;
            st.mode.clone_from(&s.mode);
            st.reason.clone_from(&s.reason);
            (changed, !std::mem::replace(&mut st.status, true))
        };
        self.blueprint_dirty |= first;
        self.set_time(t, ep, wall);
        let mode = match s.mode.as_str() {
            "teleop" => 0.0,
            "autonomous" => 1.0,
            "hold" => 2.0,
            _ => -1.0,
        };
        for (what, v) in [
            ("mode", mode),
            ("chunks_accepted", s.chunks_accepted as f64),
            ("chunks_rejected", s.chunks_rejected as f64),
            ("round_trip_s", s.last_round_trip_s),
            ("hold_s", s.hold_s),
        ] {
            if v.is_finite() {
                self.rec
                    .log(layout::status(r, what), &rerun::Scalars::new([v]))
                    .map_err(|e| DashError::rerun("logging edge status", e))?;
            }
        }
        if changed {
            let mut text = format!("watchdog: {}", s.mode);
            if !s.reason.is_empty() {
                let _ = write!(text, " ({})", s.reason);
            }
            if !s.last_rejection.is_empty() {
                let _ = write!(text, "; last rejected chunk: {}", s.last_rejection);
            }
            self.event(r, &text, s.mode == "hold")?;
        }
        Ok(())
    }

    /// An edge's liveliness token appeared (`alive`) or went away.
    pub fn presence(&mut self, robot: &RobotId, alive: bool, wall_ns: Option<i64>) {
        let r = robot.as_str();
        if let Some(f) = &self.opts.robots
            && !f.matches(r)
        {
            return;
        }
        let (t, ep) = self.now(r);
        let before = self.robot(r).online.replace(alive);
        if before == Some(alive) {
            return;
        }
        self.set_time(t, ep, wall_ns.unwrap_or(0));
        let ok = self
            .rec
            .log(
                layout::online(r),
                &rerun::Scalars::new([f64::from(u8::from(alive))]),
            )
            .is_ok()
            && self
                .event(r, if alive { "edge online" } else { "edge gone" }, !alive)
                .is_ok();
        if !ok {
            tracing::warn!("cannot log the presence of {r}");
        }
        let online = self.online_count();
        self.rec.reset_time();
        if let Some(w) = wall_ns {
            self.rec.set_timestamp_nanos_since_epoch(WALL_TIME, w);
        }
        self.rec
            .log(layout::FLEET_ONLINE, &rerun::Scalars::new([online as f64]))
            .ok();
    }

    /// Robots (passing the filter) whose edge is online.
    pub fn online_count(&self) -> usize {
        self.robots
            .values()
            .filter(|s| s.online == Some(true))
            .count()
    }

    /// A brain's liveliness token appeared or went away.
    pub fn brain_presence(&mut self, brain_id: &str, alive: bool, wall_ns: Option<i64>) {
        let changed = if alive {
            self.brains.insert(brain_id.to_owned())
        } else {
            self.brains.remove(brain_id)
        };
        if !changed {
            return;
        }
        self.rec.reset_time();
        if let Some(w) = wall_ns {
            self.rec.set_timestamp_nanos_since_epoch(WALL_TIME, w);
        }
        let text = format!("brain {brain_id} {}", if alive { "online" } else { "gone" });
        self.rec
            .log(layout::BRIDGE_LOG, &rerun::TextLog::new(text))
            .ok();
        self.rec
            .log(
                layout::bridge("brains_online"),
                &rerun::Scalars::new([self.brains.len() as f64]),
            )
            .ok();
    }

    fn flush_robot(&mut self, r: &str) -> Result<(), DashError> {
        let live = self.opts.live;
        let Some(st) = self.robots.get_mut(r) else {
            return Ok(());
        };
        let mut sent = 0;
        for col in st.columns.iter_mut().flatten() {
            sent += col.flush(&self.rec, live)?;
        }
        self.counters.samples_logged += sent as u64;
        Ok(())
    }

    /// Sends every buffered sample (call on a timer in live mode, and at the end).
    pub fn flush(&mut self) {
        let robots: Vec<String> = self.robots.keys().cloned().collect();
        for r in robots {
            if let Err(e) = self.flush_robot(&r) {
                self.problem("flush", &e.to_string(), None);
            }
        }
    }

    /// Logs the counters on `bridge/*` (live: at `wall_ns`).
    pub fn log_counters(&self, wall_ns: Option<i64>) {
        self.rec.reset_time();
        if let Some(w) = wall_ns {
            self.rec.set_timestamp_nanos_since_epoch(WALL_TIME, w);
        }
        let c = &self.counters;
        for (what, v) in [
            ("received", c.received),
            ("logged", c.logged),
            ("decode_errors", c.decode_errors),
            ("unknown_keys", c.unknown_keys),
            ("dropped", c.dropped),
        ] {
            self.rec
                .log(layout::bridge(what), &rerun::Scalars::new([v as f64]))
                .ok();
        }
    }

    /// The robots as the blueprint needs them.
    pub fn robot_views(&self) -> Vec<RobotView> {
        self.robots
            .iter()
            .map(|(id, st)| RobotView {
                id: id.clone(),
                joints: st.joint_names.clone(),
                grippers: if st.grippers.is_empty() {
                    st.joint_names.len().checked_sub(1).into_iter().collect()
                } else {
                    st.grippers.clone()
                },
                cameras: st.cameras.iter().cloned().collect(),
                brain: st.brain,
                status: st.status,
            })
            .collect()
    }

    /// Sends the blueprint if robots, joints, cameras or instructions changed since the last one.
    pub fn send_blueprint_if_changed(&mut self) {
        if !self.blueprint_dirty {
            return;
        }
        self.blueprint_dirty = false;
        let instructions: Vec<String> = self.histograms.instructions.keys().cloned().collect();
        let bp = blueprint::build(&self.robot_views(), &instructions);
        if let Err(e) = bp.send(&self.rec, rerun::blueprint::BlueprintActivation::default()) {
            tracing::warn!("cannot send the blueprint: {e}");
        }
    }

    /// Flushes the buffers, logs the counters and the final blueprint.
    pub fn finish(&mut self, wall_ns: Option<i64>) {
        self.flush();
        self.log_counters(wall_ns);
        self.blueprint_dirty = true;
        self.send_blueprint_if_changed();
    }
}
