//! The entity layout: every Rerun entity path and timeline the dashboards log to is built here.
//!
//! ```text
//! robots/<robot>/joints/<joint>/<angle|velocity|torque>/<leader|follower>   Scalars, 1 kHz
//! robots/<robot>/joints/<joint>/<angle|velocity|torque>/predicted           Scalars, first action of each chunk
//! robots/<robot>/camera/<name>                                              Image (rgb8), 100 Hz
//! robots/<robot>/instruction                                                TextLog
//! robots/<robot>/events                                                     TextLog: episodes, stages, grasp, presence, watchdog
//! robots/<robot>/online                                                     Scalars 1 / 0 (edge liveliness)
//! robots/<robot>/brain/<queue_s|model_s|obs_to_chunk_s|batch_size|chunks>   Scalars per chunk arrival
//! robots/<robot>/status/<mode|chunks_accepted|chunks_rejected|round_trip_s|hold_s>  Scalars (mode: 0 teleop, 1 autonomous, 2 hold)
//! histograms/<instruction slug>/<angle|torque>/<train|runs>                 BarChart, grasp-phase gripper
//! fleet/robots_online                                                       Scalars
//! bridge/<received|logged|decode_errors|unknown_keys|dropped>               Scalars (live: wall_time)
//! bridge/log                                                                TextLog (decode errors, unknown keys)
//! ```
//!
//! Timelines: [`SIM_TIME`] (duration: the episode's own time plus an offset per episode so a
//! robot's episodes follow each other), [`EPISODE`] (sequence: episode number per robot, from 0),
//! and, live only, [`WALL_TIME`] (timestamp of arrival at the bridge).
//!
//! ```
//! use bilat_dashboards::layout;
//! assert_eq!(layout::joint("cell-1", "joint5", "angle", "leader"), "robots/cell-1/joints/joint5/angle/leader");
//! assert_eq!(layout::slug("Softly grasp the cup!"), "softly_grasp_the_cup");
//! ```

/// Duration timeline: episode time plus a per-episode offset \[s\].
pub const SIM_TIME: &str = "sim_time";
/// Sequence timeline: episode number of the robot, from 0.
pub const EPISODE: &str = "episode";
/// Timestamp timeline (live only): when the bridge received the message.
pub const WALL_TIME: &str = "wall_time";

/// Quantities of a joint, in the order of `JointState` fields.
pub const QUANTITIES: [&str; 3] = ["angle", "velocity", "torque"];
/// Roles of a joint series.
pub const ROLES: [&str; 3] = ["leader", "follower", "predicted"];

/// `robots/<robot>`.
pub fn robot(robot: &str) -> String {
    format!("robots/{robot}")
}

/// `robots/<robot>/joints/<joint>/<quantity>` — one plot (leader, follower, predicted).
pub fn joint_plot(robot: &str, joint: &str, quantity: &str) -> String {
    format!("robots/{robot}/joints/{joint}/{quantity}")
}

/// `robots/<robot>/joints/<joint>/<quantity>/<role>`.
pub fn joint(robot: &str, joint: &str, quantity: &str, role: &str) -> String {
    format!("robots/{robot}/joints/{joint}/{quantity}/{role}")
}

/// `robots/<robot>/camera/<name>`.
pub fn camera(robot: &str, name: &str) -> String {
    format!("robots/{robot}/camera/{name}")
}

/// `robots/<robot>/instruction`.
pub fn instruction(robot: &str) -> String {
    format!("robots/{robot}/instruction")
}

/// `robots/<robot>/events`.
pub fn events(robot: &str) -> String {
    format!("robots/{robot}/events")
}

/// `robots/<robot>/online`.
pub fn online(robot: &str) -> String {
    format!("robots/{robot}/online")
}

/// `robots/<robot>/brain/<what>`.
pub fn brain(robot: &str, what: &str) -> String {
    format!("robots/{robot}/brain/{what}")
}

/// `robots/<robot>/status/<what>`.
pub fn status(robot: &str, what: &str) -> String {
    format!("robots/{robot}/status/{what}")
}

/// `histograms/<slug>/<quantity>/<series>`.
pub fn histogram(instruction: &str, quantity: &str, series: &str) -> String {
    format!("histograms/{}/{quantity}/{series}", slug(instruction))
}

/// `fleet/robots_online`.
pub const FLEET_ONLINE: &str = "fleet/robots_online";

/// `bridge/<counter>`.
pub fn bridge(counter: &str) -> String {
    format!("bridge/{counter}")
}

/// `bridge/log`.
pub const BRIDGE_LOG: &str = "bridge/log";

/// An instruction as one entity-path part: lower-case ASCII letters and digits, runs of other
/// characters become one `_`, no leading or trailing `_` (`"instruction"` when nothing is left).
pub fn slug(text: &str) -> String {
    let mut s = String::new();
    for c in text.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.ends_with('_') && !s.is_empty() {
            s.push('_');
        }
    }
    while s.ends_with('_') {
        s.pop();
    }
    if s.is_empty() {
        "instruction".to_owned()
    } else {
        s
    }
}
