//! Task stages, detected from the physics state, and the grasp window used for force
//! statistics. Cup stacking: pick (cup lifted in the grip), move (cup held above the two base
//! cups), place (cup released, resting on both base cups, still). Sponge twisting
//! ([`SpongeStages`]): grab, lift, twist.

use crate::sponge::{SPONGE_REST_Z_M, SpongeTwistingCell};
use crate::world::{BASE_CUP_HEIGHT_M, CUP_HEIGHT_M, CupStackingCell};

/// Stage names in order.
pub const STAGE_NAMES: [&str; 3] = ["pick", "move", "place"];

/// Horizontal distance from the place centre that counts as "above the base cups" [m].
pub const ABOVE_TOLERANCE_M: f64 = 0.015;
/// A grip counts as settled this long after both fingers first touch [s]; the grasp window
/// starts there.
pub const GRASP_SETTLE_S: f64 = 0.25;

/// Height of the held cup's bottom above the table that counts as picked [m]. It was 1 cm
/// until session 20, and most policy "picks" were then the cup clamped and tipped up a
/// centimetre by the wrist while the shoulder never lifted; the demonstrations lift it ~10 cm.
pub const PICK_HEIGHT_M: f64 = 0.03;

/// Normal force per finger above which the cup counts as gripped [N].
pub const GRIP_FORCE_N: f64 = 0.5;

/// Stage tracker, updated every step.
#[derive(Debug, Clone, Default)]
pub struct CupStages {
    /// Sim time each stage was reached [s].
    pub reached_s: [Option<f64>; 3],
    /// Start of the grasp window [s].
    pub grasp_start_s: Option<f64>,
    /// End of the grasp window (first loss of grip after it started) [s].
    pub grasp_end_s: Option<f64>,
    grip_since_s: Option<f64>,
    resting_since_s: Option<f64>,
}

impl CupStages {
    /// Updates from the current physics state.
    pub fn update(&mut self, cell: &CupStackingCell) {
        let t = cell.time_s();
        let fingers = cell.fingers_on_cup();
        let gripped = cell.cup_gripped();
        let cup = cell.cup_centre_m();
        let bottom_z = cup.z - CUP_HEIGHT_M / 2.0;
        let place = cell.layout().place_m;
        let off_place = (cup.x - place[0]).hypot(cup.y - place[1]);

        if gripped {
            let since = *self.grip_since_s.get_or_insert(t);
            if self.grasp_start_s.is_none() && t - since >= GRASP_SETTLE_S {
                self.grasp_start_s = Some(t);
            }
        } else {
            self.grip_since_s = None;
            if self.grasp_start_s.is_some() && self.grasp_end_s.is_none() {
                self.grasp_end_s = Some(t);
            }
        }
        if self.reached_s[0].is_none() && gripped && bottom_z > PICK_HEIGHT_M {
            self.reached_s[0] = Some(t);
        }
        if self.reached_s[0].is_some()
            && self.reached_s[1].is_none()
            && gripped
            && off_place < ABOVE_TOLERANCE_M
            && bottom_z > BASE_CUP_HEIGHT_M - 0.005
        {
            self.reached_s[1] = Some(t);
        }
        let on_both = cell.cup_on_base_cups();
        let resting = !fingers[0]
            && !fingers[1]
            && on_both[0]
            && on_both[1]
            && cell.cup_speed_m_s() < 0.02
            && off_place < 0.025
            && (bottom_z - BASE_CUP_HEIGHT_M).abs() < 0.006;
        if resting && self.reached_s[1].is_some() {
            let since = *self.resting_since_s.get_or_insert(t);
            if self.reached_s[2].is_none() && t - since >= 0.2 {
                self.reached_s[2] = Some(t);
            }
        } else {
            self.resting_since_s = None;
        }
    }

    /// Every stage reached.
    pub fn success(&self) -> bool {
        self.reached_s.iter().all(Option::is_some)
    }

    /// Whether the cup currently rests on both base cups (the place condition holds now).
    pub fn resting(&self) -> bool {
        self.resting_since_s.is_some()
    }
}

impl crate::cell::StageTracker<CupStackingCell> for CupStages {
    fn update(&mut self, cell: &CupStackingCell) {
        CupStages::update(self, cell);
    }
    fn names(&self) -> &'static [&'static str] {
        &STAGE_NAMES
    }
    fn reached_s(&self) -> Vec<Option<f64>> {
        self.reached_s.to_vec()
    }
    fn grasp_window_s(&self) -> (Option<f64>, Option<f64>) {
        (self.grasp_start_s, self.grasp_end_s)
    }
    fn all_reached(&self) -> bool {
        self.reached_s.iter().all(Option::is_some)
    }
}

/// Stage names of sponge twisting, in order.
pub const SPONGE_STAGE_NAMES: [&str; 3] = ["grab", "lift", "twist"];
/// Relative twist of the sponge's halves that counts as twisted [rad].
pub const TWIST_ANGLE_RAD: f64 = 0.6;
/// How long the twist must be held to count [s].
pub const TWIST_HOLD_S: f64 = 0.3;
/// Height of the sponge's axis above its resting height that counts as lifted [m].
pub const LIFT_HEIGHT_M: f64 = 0.03;
/// The sponge grasp window starts this long after both grips close [s] (the operator builds
/// the squeeze up over 0.3 s).
pub const SPONGE_GRASP_SETTLE_S: f64 = 0.5;
/// A grip counts as lost after this long without both fingers of an arm pressing [s] (contact
/// impulses of a light sponge flicker for single steps).
pub const GRIP_LOST_AFTER_S: f64 = 0.1;

/// Stage tracker of sponge twisting, updated every step: grab (both grippers holding), lift
/// (sponge off the table while held), twist (relative rotation of its halves ≥
/// [`TWIST_ANGLE_RAD`] while held and lifted, for [`TWIST_HOLD_S`]); the grasp window runs from
/// [`SPONGE_GRASP_SETTLE_S`] after both grips close to the first loss of either (held is
/// debounced by [`GRIP_LOST_AFTER_S`]).
#[derive(Debug, Clone, Default)]
pub struct SpongeStages {
    /// Sim time each stage was reached [s].
    pub reached_s: [Option<f64>; 3],
    /// Start of the grasp window [s].
    pub grasp_start_s: Option<f64>,
    /// End of the grasp window [s].
    pub grasp_end_s: Option<f64>,
    /// Largest relative twist seen while held [rad].
    pub max_twist_rad: f64,
    grip_since_s: Option<f64>,
    twist_since_s: Option<f64>,
    last_held_s: Option<f64>,
}

impl SpongeStages {
    /// Whether each follower arm grips the sponge now (both fingers pressing).
    pub fn grips(cell: &SpongeTwistingCell) -> [bool; 2] {
        let on = cell.fingers_on_sponge();
        let f = cell.finger_forces_n();
        std::array::from_fn(|a| {
            on[a][0] && on[a][1] && f[a][0] > GRIP_FORCE_N && f[a][1] > GRIP_FORCE_N
        })
    }
}

impl crate::cell::StageTracker<SpongeTwistingCell> for SpongeStages {
    fn update(&mut self, cell: &SpongeTwistingCell) {
        let t = cell.time_s();
        let grips = Self::grips(cell);
        let pressing = grips[0] && grips[1];
        if pressing {
            self.last_held_s = Some(t);
        }
        let held = self
            .last_held_s
            .is_some_and(|last| t - last < GRIP_LOST_AFTER_S);
        if held {
            let since = *self.grip_since_s.get_or_insert(t);
            if self.grasp_start_s.is_none() && t - since >= SPONGE_GRASP_SETTLE_S {
                self.grasp_start_s = Some(t);
            }
        } else {
            self.grip_since_s = None;
            if self.grasp_start_s.is_some() && self.grasp_end_s.is_none() {
                self.grasp_end_s = Some(t);
            }
        }
        if self.reached_s[0].is_none() && held {
            self.reached_s[0] = Some(t);
        }
        let lifted =
            !cell.sponge_on_table() && cell.sponge_centre_m().z > SPONGE_REST_Z_M + LIFT_HEIGHT_M;
        if self.reached_s[0].is_some() && self.reached_s[1].is_none() && held && lifted {
            self.reached_s[1] = Some(t);
        }
        let twist = cell.sponge_twist_rad().abs();
        if held {
            self.max_twist_rad = self.max_twist_rad.max(twist);
        }
        if self.reached_s[1].is_some() && held && lifted && twist >= TWIST_ANGLE_RAD {
            let since = *self.twist_since_s.get_or_insert(t);
            if self.reached_s[2].is_none() && t - since >= TWIST_HOLD_S {
                self.reached_s[2] = Some(t);
            }
        } else {
            self.twist_since_s = None;
        }
    }
    fn names(&self) -> &'static [&'static str] {
        &SPONGE_STAGE_NAMES
    }
    fn reached_s(&self) -> Vec<Option<f64>> {
        self.reached_s.to_vec()
    }
    fn grasp_window_s(&self) -> (Option<f64>, Option<f64>) {
        (self.grasp_start_s, self.grasp_end_s)
    }
    fn all_reached(&self) -> bool {
        self.reached_s.iter().all(Option::is_some)
    }
}
