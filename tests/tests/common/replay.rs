//! A perfect policy for the closed-loop tests: a stand-in brain on Zenoh that answers every
//! observation with a recorded demonstration's own leader trajectory from the observation's
//! time on (what an ideal ACT would predict), for any robot spec.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use bilat_schemas::cdr::{RosMessage, decode, encode};
use bilat_schemas::episode::{RawMessage, mcap_files, read_messages};
use bilat_schemas::keys::{Stream, brain_liveliness};
use bilat_schemas::msg::{ActionChunk, EpisodeMeta, Header, JointState, Observation};
use zenoh::Wait as _;

/// Every message of one topic of a recording, decoded.
pub fn topic<T: RosMessage>(path: &Path, name: &str) -> Vec<T> {
    let mut out = Vec::new();
    read_messages::<bilat_schemas::SchemaError>(path, |m: RawMessage| {
        if m.topic == name {
            out.push(decode(m.data).expect("decodable"));
        }
        Ok(())
    })
    .expect("readable recording");
    out
}

/// The one MCAP file in `dir`.
pub fn only_mcap(dir: &Path) -> PathBuf {
    let files = mcap_files(dir).expect("out dir");
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

/// Records one demonstration of `task` (seed `seed`) with `bilat-edge collect` into `dir`,
/// which must succeed: returns its MCAP and its leader stream (what the perfect policy serves).
pub fn demonstration(
    task: &str,
    instruction: &str,
    seed: u64,
    dir: &Path,
) -> (PathBuf, Vec<JointState>) {
    let log = super::text(&super::collect(task, instruction, 1, seed, dir));
    assert!(
        log.contains("1/1 episodes "),
        "the demonstration itself failed:\n{log}"
    );
    let demo = only_mcap(dir);
    let leader: Vec<JointState> = topic(&demo, "/leader/joint_state");
    assert!(leader.len() > 5000, "{} leader samples", leader.len());
    (demo, leader)
}

/// Mean follower torque of the joints `grippers` (stream indices) in a recording's grasp
/// window, from 0.3 s after its start (the squeeze has built up) to its end [N·m].
pub fn grasp_torque_nm(path: &Path, grippers: &[usize]) -> f64 {
    let meta: Vec<EpisodeMeta> = topic(path, "/episode/meta");
    let m = meta.last().expect("final meta");
    let follower: Vec<JointState> = topic(path, "/follower/joint_state");
    let inside: Vec<f64> = follower
        .iter()
        .filter(|js| {
            let t = js.header.stamp.as_secs_f64();
            t >= m.grasp_start_s + 0.3 && t <= m.grasp_end_s
        })
        .flat_map(|js| grippers.iter().map(|&g| js.effort[g]))
        .collect();
    assert!(!inside.is_empty(), "no grasp window in {}", path.display());
    inside.iter().sum::<f64>() / inside.len() as f64
}

/// The demonstration's leader at `t + i·period` for `i < steps` (1 kHz stream, nearest tick,
/// the last sample after the end), every joint of the observation's robot.
pub fn replay_chunk(obs: &Observation, leader: &[JointState], robot: &str) -> ActionChunk {
    let steps = 20usize;
    let period = 0.01;
    let t = obs.header.stamp.as_secs_f64();
    let n = obs.follower.position.len();
    let (mut angle, mut velocity, mut torque) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..steps {
        let tick = (((t + i as f64 * period) * 1000.0).round() as usize).min(leader.len() - 1);
        let js = &leader[tick];
        angle.extend_from_slice(&js.position);
        velocity.extend_from_slice(&js.velocity);
        torque.extend_from_slice(&js.effort);
    }
    assert_eq!(angle.len(), steps * n);
    ActionChunk {
        header: Header {
            stamp: obs.header.stamp,
            frame_id: robot.into(),
        },
        observation_seq: obs.seq,
        observation_sent_wall_ns: obs.sent_wall_ns,
        model_id: "replay@00000000".into(),
        period_s: period,
        steps: steps as u32,
        joint_names: obs.follower.name.clone(),
        angle,
        velocity,
        torque,
        queue_s: 0.0,
        model_s: 0.0,
        batch_size: 1,
    }
}

/// How long the edge must stay silent before a replay brain takes the trial as over. A
/// lockstep edge waits for every answer, so a busy machine can stall it between two
/// observations; at 0.5 s a loaded CI stopped answering mid-trial, and the edge then waited
/// out `LOCKSTEP_WAIT_S` at every observation.
pub const TRIAL_OVER_SILENCE: Duration = Duration::from_secs(5);

/// The stand-in brain: a listening Zenoh peer with a brain liveliness token, subscribed to
/// every robot's observations and publishing on one robot's action key.
pub struct ReplayBrain {
    /// Endpoint for the edge's `--connect`.
    pub endpoint: String,
    robot: String,
    observations:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    chunks: zenoh::pubsub::Publisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    _session: zenoh::Session,
}

impl ReplayBrain {
    /// Listens on a loopback port derived from `port_base` (see
    /// [`super::listening_session`]) and serves `robot`.
    pub fn start(port_base: u16, robot: &str) -> Self {
        let (session, endpoint) = super::listening_session(port_base);
        let observations = session
            .declare_subscriber(Stream::Observation.any_robot())
            .wait()
            .expect("subscriber");
        let chunks = session
            .declare_publisher(format!("bilat/{robot}/action_chunk"))
            .wait()
            .expect("publisher");
        let token = session
            .liveliness()
            .declare_token(brain_liveliness("replay"))
            .wait()
            .expect("token");
        Self {
            endpoint,
            robot: robot.to_owned(),
            observations,
            chunks,
            _token: token,
            _session: session,
        }
    }

    /// Answers every observation (which must carry `instruction`) with the demonstration's
    /// leader until the trial is over (no observation for [`TRIAL_OVER_SILENCE`] after the
    /// first) or `timeout`. Returns the number of observations answered.
    pub fn serve(&self, leader: &[JointState], instruction: &str, timeout: Duration) -> u32 {
        let deadline = Instant::now() + timeout;
        let mut answered = 0u32;
        let mut last = Instant::now();
        while Instant::now() < deadline {
            let Ok(Some(sample)) = self.observations.recv_timeout(Duration::from_millis(100))
            else {
                if answered > 0 && last.elapsed() > TRIAL_OVER_SILENCE {
                    break; // the trial is over
                }
                continue;
            };
            last = Instant::now();
            let obs: Observation = decode(&sample.payload().to_bytes()).expect("Observation");
            assert_eq!(obs.instruction, instruction);
            let chunk = replay_chunk(&obs, leader, &self.robot);
            self.chunks
                .put(encode(&chunk).expect("encode"))
                .wait()
                .expect("put");
            answered += 1;
        }
        answered
    }
}
