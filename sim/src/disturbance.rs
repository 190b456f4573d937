//! Random pushes on the follower while demonstrations are collected (DART, Laskey et al.
//! 2017): a policy that imitates clean demonstrations has never seen the states its own small
//! errors lead to. Pushing the follower off the operator's path in free motion records exactly
//! those states, with the operator's corrections (the leader, coupled to the follower by the
//! 4ch law, is dragged along and the hand pulls both back) as their actions.
//!
//! A push is a half-sine torque pulse on one arm joint at a time: random joint, sign, amplitude
//! (50–100 % of the joint's amplitude), duration 0.15–0.35 s, pauses between pushes drawn
//! exponentially around a mean. Deterministic from the seed; no allocation per tick.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Shortest and longest push [s].
pub const PUSH_DURATION_S: (f64, f64) = (0.15, 0.35);

/// One push in progress.
#[derive(Debug, Clone, Copy)]
struct Push {
    joint: usize,
    start_s: f64,
    duration_s: f64,
    torque_nm: f64,
}

/// The push generator for one episode.
#[derive(Debug, Clone)]
pub struct Pushes {
    rng: ChaCha8Rng,
    amplitude_nm: Vec<f64>,
    /// The joints with a non-zero amplitude.
    pushable: Vec<usize>,
    mean_pause_s: f64,
    next_s: f64,
    current: Option<Push>,
}

impl Pushes {
    /// Pushes with a peak torque of `amplitude_nm[j]` on joint `j` (0 for joints never pushed,
    /// such as the gripper) and a mean pause of `mean_pause_s` between pushes.
    pub fn new(seed: u64, amplitude_nm: Vec<f64>, mean_pause_s: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xDA27_0051);
        let first = Self::pause(&mut rng, mean_pause_s);
        let pushable = (0..amplitude_nm.len())
            .filter(|&j| amplitude_nm[j] > 0.0)
            .collect();
        Self {
            rng,
            amplitude_nm,
            pushable,
            mean_pause_s,
            next_s: first,
            current: None,
        }
    }

    fn pause(rng: &mut ChaCha8Rng, mean_s: f64) -> f64 {
        // Exponential, at least 0.2 s: the operator recovers before the next push.
        0.2 + -mean_s * (1.0 - rng.random::<f64>()).ln()
    }

    /// Adds the push torque at time `t_s` to `out` (per joint, [N·m]). While `allowed` is
    /// false (the fingers touch something) no push starts; one in progress still ends.
    pub fn add_torques(&mut self, t_s: f64, allowed: bool, out: &mut [f64]) {
        if let Some(p) = self.current {
            let u = (t_s - p.start_s) / p.duration_s;
            if u >= 1.0 {
                self.current = None;
                self.next_s = t_s + Self::pause(&mut self.rng, self.mean_pause_s);
            } else {
                out[p.joint] += p.torque_nm * (std::f64::consts::PI * u).sin();
                return;
            }
        }
        if !allowed || t_s < self.next_s || self.pushable.is_empty() {
            return;
        }
        let joint = self.pushable[self.rng.random_range(0..self.pushable.len())];
        let sign = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let torque_nm = sign * self.amplitude_nm[joint] * self.rng.random_range(0.5..1.0);
        let duration_s = self.rng.random_range(PUSH_DURATION_S.0..PUSH_DURATION_S.1);
        self.current = Some(Push {
            joint,
            start_s: t_s,
            duration_s,
            torque_nm,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(seed: u64, allowed: impl Fn(f64) -> bool) -> Vec<[f64; 3]> {
        let mut p = Pushes::new(seed, vec![0.5, 1.0, 0.0], 0.5);
        (0..10_000)
            .map(|i| {
                let t = i as f64 * 1e-3;
                let mut out = [0.0; 3];
                p.add_torques(t, allowed(t), &mut out);
                out
            })
            .collect()
    }

    #[test]
    fn pushes_are_bounded_one_joint_at_a_time_and_never_on_an_unpushed_joint() {
        let tr = trace(7, |_| true);
        let mut pushed = [false; 2];
        for out in &tr {
            assert!(out[0].abs() <= 0.5 + 1e-12 && out[1].abs() <= 1.0 + 1e-12);
            assert_eq!(out[2], 0.0, "the gripper is never pushed");
            assert!(
                out[0] == 0.0 || out[1] == 0.0,
                "one joint at a time: {out:?}"
            );
            pushed[0] |= out[0] != 0.0;
            pushed[1] |= out[1] != 0.0;
        }
        assert_eq!(
            pushed,
            [true, true],
            "10 s at a 0.5 s mean pause push both joints"
        );
        // Same seed, same pushes; another seed, others.
        assert_eq!(tr, trace(7, |_| true));
        assert_ne!(tr, trace(8, |_| true));
    }

    #[test]
    fn no_push_starts_while_not_allowed() {
        let tr = trace(3, |t| !(4.0..6.0).contains(&t));
        // A push started before 4 s lasts at most the longest duration.
        let quiet_from = 4.0 + PUSH_DURATION_S.1;
        for (i, out) in tr.iter().enumerate() {
            let t = i as f64 * 1e-3;
            if (quiet_from..6.0).contains(&t) {
                assert_eq!(out, &[0.0; 3], "t = {t}");
            }
        }
        assert!(tr[6000..].iter().any(|o| o != &[0.0; 3]), "pushes resume");
    }
}
