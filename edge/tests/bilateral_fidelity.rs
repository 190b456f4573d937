//! Bilateral fidelity over whole teleoperated episodes (library-level, no processes): free
//! motion tracking, force reflection in the grasp, stability.
#![allow(missing_docs)]

use bilat_edge::collect::{CollectConfig, Task, run_episode};
use bilat_schemas::keys::RobotId;

#[path = "../../tests/tests/common/scratch.rs"]
mod scratch;

fn episode(instruction: &str, seed: u64) -> bilat_edge::collect::EpisodeOutcome {
    let dir = scratch::tmp(&format!("fidelity-{seed}"));
    let mut cfg = CollectConfig::new(
        Task::CupStacking,
        instruction,
        dir.to_path_buf(),
        RobotId::new("fid").expect("id"),
    );
    cfg.seed = seed;
    cfg.force = true;
    let intent = cfg.validate().expect("valid");
    run_episode(&cfg, intent, 0, None, &|_, _, _| {}).expect("episode runs")
}

#[test]
fn leader_and_follower_track_and_reflect_force_for_both_grips() {
    for (instruction, seed) in [("softly grasp the cup", 21), ("strongly grasp the cup", 22)] {
        let o = episode(instruction, seed);
        let f = o.fidelity;
        eprintln!("{instruction}: {f:?}");
        assert!(o.success, "{instruction}: every stage succeeds");
        assert!(
            f.free_motion_rms_rad < 0.01,
            "free-motion RMS |θl−θf| = {} rad",
            f.free_motion_rms_rad
        );
        assert!(
            f.max_position_error_rad < 0.1,
            "stable: max |θl−θf| = {} rad",
            f.max_position_error_rad
        );
        assert!(f.grasp_torque_nm > 0.01, "a grip torque is measured");
        assert!(
            f.grasp_force_error_nm < 0.2 * f.grasp_torque_nm,
            "force reflection: mean |τl+τf| = {} vs grip {}",
            f.grasp_force_error_nm,
            f.grasp_torque_nm
        );
    }
}
