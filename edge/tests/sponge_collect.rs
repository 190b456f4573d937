//! Sponge twisting on ALPHA-α, collected through the same teleop path as the cup (library
//! level, no processes): every demonstration succeeds by stage, the grasp-phase gripper angle
//! and torque of both arms sit in the paper's bands for each instruction, and the recording has
//! the bimanual shape (4 arms × 7 joints × (θ, θ̇, τ) at 1000 Hz, 4 cameras at 100 Hz).
#![allow(missing_docs)]

use std::path::{Path, PathBuf};

use bilat_edge::collect::{CollectConfig, EpisodeOutcome, Task, run_episode};
use bilat_edge::inspect::inspect;
use bilat_schemas::SchemaError;
use bilat_schemas::cdr::decode;
use bilat_schemas::episode::{read_grasp_grippers, read_messages};
use bilat_schemas::keys::{RobotId, Stream};
use bilat_schemas::msg::JointState;
use bilat_schemas::robot::RobotSpec;

#[path = "../../tests/tests/common/scratch.rs"]
mod scratch;

/// The paper's grasp-phase bands (Table II setting): (angle [rad], torque [N·m]).
const SOFT: ((f64, f64), (f64, f64)) = ((3.0, 3.25), (0.0, 0.10));
const STRONG: ((f64, f64), (f64, f64)) = ((3.25, 3.5), (0.10, 0.30));

fn collect(
    instruction: &str,
    seeds: std::ops::Range<u64>,
    dir: &Path,
) -> Vec<(EpisodeOutcome, PathBuf)> {
    let mut cfg = CollectConfig::new(
        Task::SpongeTwisting,
        instruction,
        dir.to_owned(),
        RobotId::new("sponge-test").expect("id"),
    );
    cfg.seed = seeds.start;
    cfg.episodes = (seeds.end - seeds.start) as usize;
    cfg.force = true;
    let intent = cfg.validate().expect("valid");
    (0..cfg.episodes)
        .map(|i| {
            let o = run_episode(&cfg, intent, i, None, &|_, _, _| {}).expect("episode runs");
            (o, cfg.episode_path(i))
        })
        .collect()
}

/// Share of grasp-phase samples (both grippers, all episodes) inside the angle and torque
/// bands, their count and their mean angle [rad].
fn in_band(files: &[PathBuf], band: ((f64, f64), (f64, f64))) -> (f64, f64, usize, f64) {
    let (mut a_in, mut t_in, mut n) = (0usize, 0usize, 0usize);
    let (mut a_lo, mut a_hi) = (0usize, 0usize);
    let mut a_sum = 0.0;
    for f in files {
        let (_, grippers) = read_grasp_grippers(f).expect("readable").expect("finished");
        assert_eq!(
            grippers.len(),
            2,
            "two grippers: {:?}",
            grippers.iter().map(|g| &g.0).collect::<Vec<_>>()
        );
        for (_, samples) in grippers {
            assert!(
                samples.len() > 1000,
                "a grasp phase of more than 1 s per episode"
            );
            for (a, t) in samples {
                a_in += usize::from((band.0.0..=band.0.1).contains(&a));
                a_sum += a;
                a_lo += usize::from(a < band.0.0);
                a_hi += usize::from(a > band.0.1);
                t_in += usize::from((band.1.0..=band.1.1).contains(&t));
                n += 1;
            }
        }
    }
    eprintln!(
        "angle below band {:.3}, above {:.3}",
        a_lo as f64 / n as f64,
        a_hi as f64 / n as f64
    );
    let n_f = n as f64;
    (a_in as f64 / n_f, t_in as f64 / n_f, n, a_sum / n_f)
}

#[test]
fn soft_and_strong_demonstrations_succeed_in_the_paper_bands() {
    let dir = scratch::tmp("sponge");
    let mut mean_angle = Vec::new();
    for (instruction, band) in [
        ("softly twist the sponge", SOFT),
        ("strongly twist the sponge", STRONG),
    ] {
        // Seeds 0–3: the demo's demonstrations (0–2) and its validation pair (3).
        let episodes = collect(instruction, 0..4, &dir);
        for (o, path) in &episodes {
            eprintln!(
                "{instruction} seed {}: stages {:?} success {} grasp {:?}",
                o.seed, o.stages, o.success, o.grasp_s
            );
            assert_eq!(o.stage_names, ["grab", "lift", "twist"]);
            assert!(o.success, "{}: {:?}", path.display(), o.stages);
        }
        let files: Vec<PathBuf> = episodes.iter().map(|(_, p)| p.clone()).collect();
        let (angle, torque, n, mean) = in_band(&files, band);
        eprintln!(
            "{instruction}: {n} grasp samples, in band: angle {angle:.3}, torque {torque:.3}; \
             mean angle {mean:.3} rad"
        );
        mean_angle.push(mean);
        // The paper's target, ≥ 0.8 in band, for both. Measured (seeds 0–3) since session 21's
        // sponge friction 0.8: soft angle 1.00, strong 1.00 (0.99 over seeds 0–23), torque
        // 1.00 / 1.00. At friction 1.5 the halves crept round in the fingers and the strong
        // angle was 0.47 (ARCHITECTURE.md, "Sponge cell").
        assert!(
            angle >= 0.8 && torque >= 0.8,
            "{instruction}: angle {angle:.3}, torque {torque:.3} in band"
        );
    }
    // Soft and strong still differ clearly in the grip angle.
    assert!(
        mean_angle[1] - mean_angle[0] > 0.1,
        "mean grasp angle soft {:.3}, strong {:.3} rad",
        mean_angle[0],
        mean_angle[1]
    );
}

#[test]
fn a_sponge_recording_has_the_bimanual_shape_and_inspects() {
    let dir = scratch::tmp("sponge-shape");
    let (o, path) = collect("strongly twist the sponge", 1..2, &dir).remove(0);
    let spec = RobotSpec::alpha_alpha();
    // Every tick of both roles carries the 14 joints of the spec with (θ, θ̇, τ).
    let (mut leader, mut follower) = (0u64, 0u64);
    read_messages::<SchemaError>(&path, |m| {
        if m.topic == Stream::LeaderJointState.topic()
            || m.topic == Stream::FollowerJointState.topic()
        {
            let js: JointState = decode(m.data)?;
            assert_eq!(js.name, spec.joint_names());
            assert!(js.position.len() == 14 && js.velocity.len() == 14 && js.effort.len() == 14);
            if m.topic == Stream::LeaderJointState.topic() {
                leader += 1;
            } else {
                follower += 1;
            }
        }
        Ok(())
    })
    .expect("readable");
    let ticks = (o.duration_s * 1000.0).round() as u64;
    assert_eq!((leader, follower), (ticks, ticks));

    let report = inspect(&path).expect("inspect works on a sponge MCAP");
    for cam in ["overhead", "side", "left_gripper", "right_gripper"] {
        let c = report
            .channel(&format!("/camera/{cam}"))
            .unwrap_or_else(|| panic!("camera {cam} recorded"));
        let expected = ticks / 10;
        assert!(
            c.messages.abs_diff(expected) <= 1,
            "{cam}: {} frames for {ticks} ticks",
            c.messages
        );
    }
    let ep = report.episode.as_ref().expect("episode metadata");
    assert_eq!(ep.robot_model, "alpha-alpha");
    assert!(ep.success);
    let text = report.to_string();
    assert!(
        text.contains("left_joint7") && text.contains("right_joint7"),
        "{text}"
    );
    assert!(
        text.contains("alpha-alpha") && text.contains("twist"),
        "{text}"
    );
}
