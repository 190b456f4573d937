//! Autonomous execution (DESIGN §5): the follower tracks the policy's predicted leader under
//! the follower half of the 4ch law; action chunks from the brain are checked, aligned to the
//! edge clock, blended and interpolated to 1 kHz; a watchdog holds the arm when no valid chunk
//! covers the present.
//!
//! The edge knows nothing of what an instruction means here: it forwards the text in every
//! observation and executes whatever leader trajectory comes back.
//!
//! Data flow: Zenoh callback thread → [`check_chunk`] → bounded queue (never blocks) → the
//! 1 kHz loop drains it into the [`Blender`] each tick → [`Blender::reference`] → follower
//! torque. Nothing in the loop waits on the network.

use std::collections::VecDeque;

use bilat_schemas::cdr;
use bilat_schemas::keys::RobotId;
use bilat_schemas::msg::ActionChunk;
use bilat_schemas::robot::{JointSpec, RobotSpec};

use crate::controller::{MAX_JOINTS, Reference};

/// How overlapping chunks are combined.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Blend {
    /// ACT's temporal ensembling: every chunk covering now contributes with weight
    /// `w_i = exp(−m·i)`, `i = 0` the oldest.
    Ensemble {
        /// The decay m per chunk (ACT uses 0.01; larger trusts the newest chunks less, negative
        /// more).
        m: f64,
    },
    /// Only the newest chunk covering now.
    NewestWins,
}

impl Default for Blend {
    fn default() -> Self {
        Self::Ensemble { m: 0.01 }
    }
}

/// How far outside a joint's range a predicted angle may be and still be accepted,
/// saturated to the range [rad]. A regression trained on demonstrations that reach a joint's
/// limit overshoots it by a little (measured: up to 0.2 rad on joint4, whose demonstrations
/// touch −1.79); the follower cannot go there anyway, so the reference is saturated. Farther
/// out the chunk is rejected as wrong.
pub const ANGLE_SATURATION_RAD: f64 = 0.3;
/// How far over a joint's torque limit a predicted torque may be (as a multiple of the limit)
/// and still be accepted, saturated to the limit. The torques a policy learns are the
/// operator's force estimates (RFOB) of the demonstrations, which exceed the actuator limit
/// where the operator pushes the follower into something (measured: up to 34 N·m on an
/// ALPHA-α elbow whose limit is 10 N·m, when the operator's script still drove the wrists into
/// their stops and the fingers onto the table; ≤ 4 N·m since); the follower's drive saturates
/// there anyway. Farther out the chunk is rejected as wrong.
pub const TORQUE_SATURATION_FACTOR: f64 = 4.0;
/// Slack factor on the velocity limits when checking a chunk.
pub const VELOCITY_SLACK: f64 = 1.5;
/// Longest chunk accepted [actions].
pub const MAX_STEPS: usize = 4096;

/// A checked action chunk, times on the edge clock.
#[derive(Debug, Clone)]
pub struct Chunk {
    /// Time of action 0 (the observation it answers) [s].
    pub t0_s: f64,
    /// Time between actions [s].
    pub period_s: f64,
    /// Number of actions.
    pub steps: usize,
    /// Joints per action.
    pub dof: usize,
    /// θ, θ̇, τ: steps × dof each.
    pub angle: Vec<f64>,
    /// θ̇ [rad/s].
    pub velocity: Vec<f64>,
    /// τ [N·m].
    pub torque: Vec<f64>,
    /// Why the chunk was cut short, if it was: its actions from the first one beyond the limits
    /// on are dropped (see [`check_chunk`]).
    pub cut: Option<String>,
    /// `observation_sent_wall_ns` echoed by the brain.
    pub observation_sent_wall_ns: u64,
    /// Edge wall clock at receipt [ns].
    pub received_wall_ns: u64,
    /// Brain queue and model time [s].
    pub queue_s: f64,
    /// Forward pass [s].
    pub model_s: f64,
    /// The payload as received, for the recording (taken once recorded).
    pub bytes: Vec<u8>,
}

impl Chunk {
    /// Time of the last action [s].
    pub fn end_s(&self) -> f64 {
        self.t0_s + (self.steps - 1) as f64 * self.period_s
    }

    /// Whether `t` lies within the chunk.
    pub fn covers(&self, t: f64) -> bool {
        t >= self.t0_s - 1e-9 && t <= self.end_s() + 1e-9
    }

    /// Observation put → chunk received, edge wall clock [s].
    pub fn round_trip_s(&self) -> f64 {
        self.received_wall_ns
            .saturating_sub(self.observation_sent_wall_ns) as f64
            * 1e-9
    }

    /// Linear interpolation at `t` (clamped to the chunk) added with weight `w` into `out`.
    fn accumulate(&self, t: f64, w: f64, out: &mut Reference) {
        let u = ((t - self.t0_s) / self.period_s).clamp(0.0, (self.steps - 1) as f64);
        let i = (u.floor() as usize).min(self.steps - 1);
        let j = (i + 1).min(self.steps - 1);
        let frac = u - i as f64;
        let d = self.dof;
        for k in 0..d {
            let lerp = |v: &[f64]| v[i * d + k] * (1.0 - frac) + v[j * d + k] * frac;
            out.angle[k] += w * lerp(&self.angle);
            out.velocity[k] += w * lerp(&self.velocity);
            out.torque[k] += w * lerp(&self.torque);
        }
    }
}

/// Decodes and checks a chunk payload for `robot`: it must name this robot, carry the spec's
/// joints in order, be non-empty with a positive period, every value must be finite, and its
/// first action within the joint limits (angles up to [`ANGLE_SATURATION_RAD`] outside, which
/// are saturated to the range; velocities ×[`VELOCITY_SLACK`]; torques up to
/// [`TORQUE_SATURATION_FACTOR`]× the limit, saturated to it). Returns the reason otherwise.
///
/// A later action beyond those limits cuts the chunk short there ([`Chunk::cut`] says why):
/// the actions before it are kept. A regression's error grows along the chunk, and with long
/// chunks (100 actions, 1 s) a prediction that runs past a joint's stop near its end made the
/// whole chunk unusable (session 19: 668–1708 of 2000 chunks rejected, the arm held for
/// 8–15 s); what the chunk says about the next few hundred milliseconds is still in range.
pub fn check_chunk(
    bytes: &[u8],
    robot: &RobotId,
    spec: &RobotSpec,
    received_wall_ns: u64,
) -> Result<Chunk, String> {
    let mut m: ActionChunk = cdr::decode(bytes).map_err(|e| format!("undecodable: {e}"))?;
    if m.header.frame_id != robot.as_str() {
        return Err(format!(
            "chunk for robot {:?}, this is {robot}",
            m.header.frame_id
        ));
    }
    let names = spec.joint_names();
    if m.joint_names != names {
        return Err(format!(
            "joints {:?} do not match the robot spec {:?}",
            m.joint_names, names
        ));
    }
    let steps = m.steps as usize;
    if steps == 0 || steps > MAX_STEPS {
        return Err(format!("{steps} steps (1 to {MAX_STEPS} accepted)"));
    }
    if !(m.period_s.is_finite() && m.period_s > 0.0 && m.period_s <= 1.0) {
        return Err(format!("period {} s (0 to 1 s accepted)", m.period_s));
    }
    let dof = names.len();
    for (what, v) in [
        ("angle", &m.angle),
        ("velocity", &m.velocity),
        ("torque", &m.torque),
    ] {
        if v.len() != steps * dof {
            return Err(format!(
                "{what} has {} values, {steps} steps × {dof} joints need {}",
                v.len(),
                steps * dof
            ));
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "non-finite {what} at step {} joint {}",
                i / dof,
                i % dof
            ));
        }
    }
    let mut kept = steps;
    let mut cut = None;
    'steps: for s in 0..steps {
        for (k, j) in spec.joints().enumerate() {
            let i = s * dof + k;
            if let Some(why) = out_of_limits(j, m.angle[i], m.velocity[i], m.torque[i]) {
                if s == 0 {
                    return Err(format!("{why} at step 0"));
                }
                kept = s;
                cut = Some(format!("{why} at step {s}"));
                break 'steps;
            }
            m.angle[i] = m.angle[i].clamp(j.lower_rad, j.upper_rad);
            m.torque[i] = m.torque[i].clamp(-j.max_torque_nm, j.max_torque_nm);
        }
    }
    for v in [&mut m.angle, &mut m.velocity, &mut m.torque] {
        v.truncate(kept * dof);
    }
    Ok(Chunk {
        t0_s: m.header.stamp.as_secs_f64(),
        period_s: m.period_s,
        steps: kept,
        dof,
        cut,
        angle: m.angle,
        velocity: m.velocity,
        torque: m.torque,
        observation_sent_wall_ns: m.observation_sent_wall_ns,
        received_wall_ns,
        queue_s: m.queue_s,
        model_s: m.model_s,
        bytes: bytes.to_vec(),
    })
}

/// Why one action's (θ, θ̇, τ) of joint `j` is beyond what [`check_chunk`] accepts, if it is.
fn out_of_limits(j: &JointSpec, a: f64, v: f64, t: f64) -> Option<String> {
    if a < j.lower_rad - ANGLE_SATURATION_RAD || a > j.upper_rad + ANGLE_SATURATION_RAD {
        return Some(format!(
            "{} angle {a:.3} rad outside its limits [{:.3}, {:.3}]",
            j.name, j.lower_rad, j.upper_rad
        ));
    }
    if v.abs() > j.max_velocity_rad_s * VELOCITY_SLACK {
        return Some(format!(
            "{} velocity {v:.3} rad/s over its limit {:.3}",
            j.name, j.max_velocity_rad_s
        ));
    }
    if t.abs() > j.max_torque_nm * TORQUE_SATURATION_FACTOR {
        return Some(format!(
            "{} torque {t:.3} N·m over {TORQUE_SATURATION_FACTOR}× its limit {:.3}",
            j.name, j.max_torque_nm
        ));
    }
    None
}

/// The chunks that may still cover the present, oldest first, and the blend over them.
#[derive(Debug)]
pub struct Blender {
    chunks: VecDeque<Chunk>,
    capacity: usize,
    blend: Blend,
    dof: usize,
    window_s: Option<f64>,
}

impl Blender {
    /// Keeps at most `capacity` chunks (the oldest go first).
    pub fn new(blend: Blend, dof: usize, capacity: usize) -> Self {
        assert!(dof <= MAX_JOINTS, "at most {MAX_JOINTS} joints");
        Self {
            chunks: VecDeque::with_capacity(capacity.max(1)),
            capacity: capacity.max(1),
            blend,
            dof,
            window_s: None,
        }
    }

    /// Blends only the chunks answering observations at most `window_s` before now (and the
    /// newest covering chunk, however old): the same span of predictions whatever the rate
    /// the chunks come at, where the capacity alone spans more time when fewer arrive.
    #[must_use]
    pub fn with_window(mut self, window_s: Option<f64>) -> Self {
        self.window_s = window_s;
        self
    }

    /// The chunks blended at `t`, oldest first: those covering `t`, within the window.
    fn blended(&self, t: f64) -> impl Iterator<Item = &Chunk> {
        let newest = self.chunks.iter().rposition(|c| c.covers(t));
        let oldest_t0 = self.window_s.map_or(f64::NEG_INFINITY, |w| t - w - 1e-9);
        self.chunks
            .iter()
            .enumerate()
            .filter(move |(i, c)| c.covers(t) && (c.t0_s >= oldest_t0 || Some(*i) == newest))
            .map(|(_, c)| c)
    }

    /// Adds a chunk, keeping them ordered by observation time. Returns the chunk pushed out to
    /// make room, if any (so the caller decides where it is freed).
    pub fn push(&mut self, chunk: Chunk) -> Option<Chunk> {
        let out = if self.chunks.len() == self.capacity {
            self.chunks.pop_front()
        } else {
            None
        };
        let at = self
            .chunks
            .iter()
            .rposition(|c| c.t0_s <= chunk.t0_s)
            .map_or(0, |i| i + 1);
        self.chunks.insert(at, chunk);
        out
    }

    /// Drops the chunks that end before `t` (one per call, so freeing stays bounded per tick).
    pub fn prune(&mut self, t: f64) -> Option<Chunk> {
        let i = self.chunks.iter().position(|c| c.end_s() < t - 1e-9)?;
        self.chunks.remove(i)
    }

    /// Forgets every chunk (e.g. the brain is gone).
    pub fn clear(&mut self) {
        self.chunks.clear();
    }

    /// Latest end time of the chunks held [s].
    pub fn horizon_s(&self) -> Option<f64> {
        self.chunks.iter().map(Chunk::end_s).reduce(f64::max)
    }

    /// The blended reference at `t`, or `None` when no chunk covers `t`.
    pub fn reference(&self, t: f64, out: &mut Reference) -> bool {
        *out = Reference::zeros(self.dof);
        match self.blend {
            Blend::NewestWins => {
                // The newest covering chunk: always among the blended, whatever the window.
                let Some(c) = self.chunks.iter().rev().find(|c| c.covers(t)) else {
                    return false;
                };
                c.accumulate(t, 1.0, out);
                true
            }
            Blend::Ensemble { m } => {
                let mut total = 0.0;
                // Weights relative to the largest (the oldest chunk's for m ≥ 0, the newest's
                // for m < 0), so that no weight overflows.
                let n = self.blended(t).count();
                let top = (-m * n.saturating_sub(1) as f64).max(0.0);
                for (i, c) in self.blended(t).enumerate() {
                    let w = (-m * i as f64 - top).exp();
                    c.accumulate(t, w, out);
                    total += w;
                }
                if total == 0.0 {
                    return false;
                }
                for k in 0..self.dof {
                    out.angle[k] /= total;
                    out.velocity[k] /= total;
                    out.torque[k] /= total;
                }
                true
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use bilat_schemas::msg::{Header, Time};

    fn spec() -> RobotSpec {
        RobotSpec::open_manipulator_x()
    }

    fn chunk_msg(robot: &str, t0: f64, steps: usize, value: f64) -> ActionChunk {
        let s = spec();
        let dof = s.dof();
        ActionChunk {
            header: Header {
                stamp: Time::from_secs_f64(t0),
                frame_id: robot.into(),
            },
            model_id: "m@0".into(),
            period_s: 0.01,
            steps: steps as u32,
            joint_names: s.joint_names(),
            angle: (0..steps)
                .flat_map(|_| {
                    s.joints()
                        .map(|j| 0.5 * (j.lower_rad + j.upper_rad) + value)
                })
                .collect(),
            velocity: vec![0.0; steps * dof],
            torque: vec![0.01; steps * dof],
            ..ActionChunk::default()
        }
    }

    fn check(m: &ActionChunk) -> Result<Chunk, String> {
        let bytes = cdr::encode(m).unwrap();
        check_chunk(&bytes, &RobotId::new("cell-1").unwrap(), &spec(), 0)
    }

    #[test]
    fn a_good_chunk_passes() {
        let c = check(&chunk_msg("cell-1", 1.0, 20, 0.1)).unwrap();
        assert_eq!(c.steps, 20);
        assert!((c.end_s() - 1.19).abs() < 1e-9);
        assert!(c.covers(1.05) && !c.covers(1.2));
    }

    #[test]
    fn bad_chunks_are_rejected_with_a_reason() {
        assert!(
            check(&chunk_msg("cell-2", 1.0, 20, 0.1))
                .unwrap_err()
                .contains("cell-2")
        );
        let mut m = chunk_msg("cell-1", 1.0, 20, 0.1);
        m.torque[7] = f64::NAN;
        assert!(check(&m).unwrap_err().contains("non-finite torque"));
        let mut m = chunk_msg("cell-1", 1.0, 20, 0.1);
        m.angle.pop();
        assert!(check(&m).unwrap_err().contains("angle has"));
        let mut m = chunk_msg("cell-1", 1.0, 20, 0.1);
        m.joint_names.reverse();
        assert!(check(&m).unwrap_err().contains("robot spec"));
        assert!(
            check(&chunk_msg("cell-1", 1.0, 20, 50.0))
                .unwrap_err()
                .contains("limits")
        );
        let mut m = chunk_msg("cell-1", 1.0, 20, 0.1);
        m.torque[0] = 1e3;
        assert!(check(&m).unwrap_err().contains("torque"));
        let mut m = chunk_msg("cell-1", 1.0, 0, 0.1);
        m.angle.clear();
        assert!(check(&m).unwrap_err().contains("steps"));
        let err = check_chunk(b"garbage", &RobotId::new("cell-1").unwrap(), &spec(), 0);
        assert!(err.unwrap_err().contains("undecodable"));
    }

    #[test]
    fn slight_overshoot_of_a_joint_limit_is_saturated_and_more_is_rejected() {
        let s = spec();
        let j4 = s.joints().nth(3).unwrap().clone();
        let mut m = chunk_msg("cell-1", 1.0, 20, 0.1);
        m.angle[3] = j4.lower_rad - 0.2;
        m.angle[5 + 3] = j4.upper_rad + 0.1;
        let c = check(&m).unwrap();
        assert_eq!(c.angle[3], j4.lower_rad);
        assert_eq!(c.angle[5 + 3], j4.upper_rad);
        assert_eq!(
            c.angle[10 + 3],
            m.angle[10 + 3],
            "in-range values are untouched"
        );
        m.angle[3] = j4.lower_rad - ANGLE_SATURATION_RAD - 0.01;
        let e = check(&m).unwrap_err();
        assert!(e.contains("limits") && e.contains("step 0"), "{e}");
    }

    #[test]
    fn a_chunk_beyond_the_limits_later_on_is_cut_short_there() {
        let s = spec();
        let dof = s.dof();
        let j4 = s.joints().nth(3).unwrap().clone();
        let j2 = s.joints().nth(1).unwrap().clone();
        let m = chunk_msg("cell-1", 1.0, 20, 0.1);
        assert!(check(&m).unwrap().cut.is_none());
        // An angle past the saturation margin at step 7: steps 0..7 are kept, unchanged.
        let mut past = m.clone();
        past.angle[7 * dof + 3] = j4.lower_rad - ANGLE_SATURATION_RAD - 0.01;
        let c = check(&past).unwrap();
        assert_eq!(c.steps, 7);
        assert_eq!(c.angle.len(), 7 * dof);
        assert_eq!(c.velocity.len(), 7 * dof);
        assert_eq!(c.torque.len(), 7 * dof);
        assert_eq!(c.angle[..], m.angle[..7 * dof]);
        let why = c.cut.as_deref().unwrap();
        assert!(why.contains(&j4.name) && why.contains("step 7"), "{why}");
        assert!((c.end_s() - 1.06).abs() < 1e-9);
        // Torque and velocity too; the earliest offending step decides.
        let mut far = m.clone();
        far.torque[12 * dof + 1] = (TORQUE_SATURATION_FACTOR + 0.1) * j2.max_torque_nm;
        far.velocity[4 * dof] = 10.0 * s.joints().next().unwrap().max_velocity_rad_s;
        let c = check(&far).unwrap();
        assert_eq!(c.steps, 4);
        assert!(c.cut.unwrap().contains("velocity"));
        // A non-finite value anywhere still rejects the whole chunk.
        let mut nan = past;
        nan.torque[19 * dof] = f64::NAN;
        assert!(check(&nan).unwrap_err().contains("non-finite"));
    }

    #[test]
    fn torque_over_the_limit_is_saturated_and_far_over_is_rejected() {
        let s = spec();
        let j2 = s.joints().nth(1).unwrap().clone();
        let mut m = chunk_msg("cell-1", 1.0, 20, 0.1);
        m.torque[1] = 2.0 * j2.max_torque_nm;
        m.torque[5 + 1] = -1.5 * j2.max_torque_nm;
        let c = check(&m).unwrap();
        assert_eq!(c.torque[1], j2.max_torque_nm);
        assert_eq!(c.torque[5 + 1], -j2.max_torque_nm);
        assert_eq!(
            c.torque[10 + 1],
            m.torque[10 + 1],
            "in-range values are untouched"
        );
        m.torque[1] = (TORQUE_SATURATION_FACTOR + 0.1) * j2.max_torque_nm;
        let e = check(&m).unwrap_err();
        assert!(e.contains("torque") && e.contains(&j2.name), "{e}");
    }

    #[test]
    fn interpolates_between_actions() {
        let mut m = chunk_msg("cell-1", 0.0, 3, 0.0);
        let dof = spec().dof();
        let mid = m.angle[0];
        for s in 0..3 {
            for k in 0..dof {
                m.angle[s * dof + k] += s as f64 * 0.1;
            }
        }
        let mut b = Blender::new(Blend::NewestWins, dof, 8);
        b.push(check(&m).unwrap());
        let mut r = Reference::zeros(dof);
        assert!(b.reference(0.015, &mut r));
        assert!((r.angle[0] - mid - 0.15).abs() < 1e-9, "{}", r.angle[0]);
        assert!(b.reference(0.02, &mut r));
        assert!((r.angle[0] - mid - 0.2).abs() < 1e-9);
        assert!(!b.reference(0.0201, &mut r));
    }

    #[test]
    fn ensembling_weights_the_oldest_most_and_newest_wins_takes_the_newest() {
        let dof = spec().dof();
        let old = check(&chunk_msg("cell-1", 0.0, 20, 0.0)).unwrap();
        let new = check(&chunk_msg("cell-1", 0.05, 20, 1.0)).unwrap();
        let m = 0.5;
        let mut b = Blender::new(Blend::Ensemble { m }, dof, 8);
        b.push(new.clone());
        b.push(old.clone()); // out of order: still sorted by time
        let mut r = Reference::zeros(dof);
        assert!(b.reference(0.1, &mut r));
        let w1 = (-m).exp();
        assert!(
            (r.angle[0] - w1 / (1.0 + w1)).abs() < 1e-9,
            "{}",
            r.angle[0]
        );
        // Only the newer covers 0.2 s.
        assert!(b.reference(0.2, &mut r));
        assert!((r.angle[0] - 1.0).abs() < 1e-12);
        // A negative m favours the newest, and a large one neither overflows nor NaNs.
        for m in [-0.5, -2000.0] {
            let mut b = Blender::new(Blend::Ensemble { m }, dof, 8);
            b.push(old.clone());
            b.push(new.clone());
            assert!(b.reference(0.1, &mut r));
            // The newer's share: e^(−m) / (1 + e^(−m)).
            let expect = 1.0 / (1.0 + m.exp());
            assert!((r.angle[0] - expect).abs() < 1e-9, "m {m}: {}", r.angle[0]);
        }
        let mut n = Blender::new(Blend::NewestWins, dof, 8);
        n.push(old);
        n.push(new);
        assert!(n.reference(0.1, &mut r));
        assert!((r.angle[0] - 1.0).abs() < 1e-12);
    }

    /// The checks are sized from the spec: the 14-joint ALPHA-α robot accepts its own chunks,
    /// blends all 14 joints, and rejects a cup-sized (5-joint) chunk.
    #[test]
    fn bimanual_chunks_are_checked_against_their_own_spec() {
        let alpha = RobotSpec::alpha_alpha();
        let robot = RobotId::new("cell-1").unwrap();
        let dof = alpha.dof();
        assert_eq!(dof, 14);
        let steps = 10;
        let mid: Vec<f64> = alpha
            .joints()
            .map(|j| 0.5 * (j.lower_rad + j.upper_rad))
            .collect();
        let m = ActionChunk {
            joint_names: alpha.joint_names(),
            angle: (0..steps).flat_map(|_| mid.iter().copied()).collect(),
            velocity: vec![0.0; steps * dof],
            torque: vec![0.01; steps * dof],
            steps: steps as u32,
            ..chunk_msg("cell-1", 0.0, steps, 0.0)
        };
        let c = check_chunk(&cdr::encode(&m).unwrap(), &robot, &alpha, 0).unwrap();
        assert_eq!(c.dof, 14);
        let mut b = Blender::new(Blend::default(), dof, 4);
        b.push(c);
        let mut r = Reference::zeros(dof);
        assert!(b.reference(0.05, &mut r));
        assert_eq!(&r.angle[..dof], &mid[..]);
        assert!((r.torque[13] - 0.01).abs() < 1e-12);
        let cup = cdr::encode(&chunk_msg("cell-1", 0.0, steps, 0.0)).unwrap();
        let err = check_chunk(&cup, &robot, &alpha, 0).unwrap_err();
        assert!(err.contains("robot spec"), "{err}");
    }

    /// A window blends the chunks of the last `window` seconds, however many arrived in
    /// them; the newest covering chunk counts even when it is older than the window.
    #[test]
    fn a_window_blends_the_recent_chunks_and_always_the_newest() {
        let dof = spec().dof();
        let mut b = Blender::new(Blend::Ensemble { m: 0.0 }, dof, 32).with_window(Some(0.1));
        // Chunks at 0.00 … 0.15 s with values 0, 0.1, 0.2, 0.3.
        for k in 0..4 {
            let t0 = f64::from(k) * 0.05;
            b.push(check(&chunk_msg("cell-1", t0, 50, 0.1 * f64::from(k))).unwrap());
        }
        let base = check(&chunk_msg("cell-1", 0.0, 50, 0.0)).unwrap().angle[0];
        let mut r = Reference::zeros(dof);
        // At 0.2 s the window holds the chunks of 0.10 and 0.15 s: the mean of 0.2 and 0.3.
        assert!(b.reference(0.2, &mut r));
        assert!(
            (r.angle[0] - base - 0.25).abs() < 1e-9,
            "{}",
            r.angle[0] - base
        );
        // At 0.4 s none is that recent: the newest (0.15 s, value 0.3) alone.
        assert!(b.reference(0.4, &mut r));
        assert!(
            (r.angle[0] - base - 0.3).abs() < 1e-9,
            "{}",
            r.angle[0] - base
        );
        // Without the window all four blend at 0.2 s: mean 0.15.
        let mut all = Blender::new(Blend::Ensemble { m: 0.0 }, dof, 32);
        for k in 0..4 {
            let t0 = f64::from(k) * 0.05;
            all.push(check(&chunk_msg("cell-1", t0, 50, 0.1 * f64::from(k))).unwrap());
        }
        assert!(all.reference(0.2, &mut r));
        assert!((r.angle[0] - base - 0.15).abs() < 1e-9);
        // Newest-wins is unchanged by a window.
        let mut n = Blender::new(Blend::NewestWins, dof, 32).with_window(Some(0.01));
        n.push(check(&chunk_msg("cell-1", 0.0, 50, 0.1)).unwrap());
        assert!(n.reference(0.3, &mut r));
        assert!((r.angle[0] - base - 0.1).abs() < 1e-9);
    }

    #[test]
    fn capacity_and_pruning() {
        let dof = spec().dof();
        let mut b = Blender::new(Blend::NewestWins, dof, 2);
        for k in 0..3 {
            b.push(check(&chunk_msg("cell-1", f64::from(k) * 0.01, 20, 0.0)).unwrap());
        }
        assert_eq!(b.chunks.len(), 2);
        assert!(b.prune(0.5).is_some());
        assert!(b.prune(0.5).is_some());
        assert!(b.prune(0.5).is_none());
        assert!(b.horizon_s().is_none());
    }
}
