//! The Rerun blueprints: a fleet overview, one tab per robot, and the force histograms.
//!
//! ```text
//! Tabs ─ fleet       : gripper angle per robot | gripper torque per robot
//!      │               events of all robots | bridge counters and robots online
//!      ├ <robot> …   : cameras side by side + events/instruction
//!      │               tabs angle | torque | velocity (one plot per joint: leader, follower,
//!      │               predicted) | brain (chunk timing, watchdog) when a brain serves it
//!      └ histograms  : per instruction, grasp-phase gripper angle and torque, train | runs
//! ```
//!
//! Built from what the bridge has seen ([`RobotView`]); the bridge sends it again when a robot,
//! camera, joint or instruction appears, so a saved `.rrd` opens with the final layout.

use rerun::blueprint::{
    BarChartView, Blueprint, ContainerLike, Grid, Horizontal, Spatial2DView, Tabs, TextLogView,
    TimeSeriesView, Vertical,
};

use crate::layout;

/// What the blueprint shows of one robot.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RobotView {
    /// Robot id.
    pub id: String,
    /// Joint names in stream order.
    pub joints: Vec<String>,
    /// Indices of the gripper joints in `joints` (one per arm, spec order).
    pub grippers: Vec<usize>,
    /// Camera names.
    pub cameras: Vec<String>,
    /// Whether action chunks arrived (show the brain tab).
    pub brain: bool,
    /// Whether edge status arrived (show the watchdog plot).
    pub status: bool,
}

fn joint_grid(r: &RobotView, quantity: &str) -> ContainerLike {
    let views: Vec<ContainerLike> = r
        .joints
        .iter()
        .map(|j| {
            TimeSeriesView::new(format!("{j} {quantity}"))
                .with_origin(layout::joint_plot(&r.id, j, quantity))
                .into()
        })
        .collect();
    Grid::new(views).with_name(quantity).into()
}

/// The tab of one robot.
pub fn robot_tab(r: &RobotView) -> ContainerLike {
    let mut top: Vec<ContainerLike> = r
        .cameras
        .iter()
        .map(|c| {
            Spatial2DView::new(c.as_str())
                .with_origin(layout::camera(&r.id, c))
                .into()
        })
        .collect();
    top.push(
        TextLogView::new("events")
            .with_contents([
                format!("+ {}", layout::events(&r.id)),
                format!("+ {}", layout::instruction(&r.id)),
            ])
            .into(),
    );
    let mut plots = vec![
        joint_grid(r, "angle"),
        joint_grid(r, "torque"),
        joint_grid(r, "velocity"),
    ];
    if r.brain || r.status {
        let mut views: Vec<ContainerLike> = Vec::new();
        if r.brain {
            views.push(
                TimeSeriesView::new("chunk timing [s]")
                    .with_origin(format!("{}/brain", layout::robot(&r.id)))
                    .with_contents([
                        "+ $origin/queue_s",
                        "+ $origin/model_s",
                        "+ $origin/obs_to_chunk_s",
                    ])
                    .into(),
            );
            views.push(
                TimeSeriesView::new("chunks, batch size")
                    .with_origin(format!("{}/brain", layout::robot(&r.id)))
                    .with_contents(["+ $origin/chunks", "+ $origin/batch_size"])
                    .into(),
            );
        }
        if r.status {
            views.push(
                TimeSeriesView::new("watchdog (0 teleop, 1 autonomous, 2 hold)")
                    .with_origin(format!("{}/status", layout::robot(&r.id)))
                    .into(),
            );
        }
        plots.push(Grid::new(views).with_name("brain").into());
    }
    Vertical::new([Horizontal::new(top).into(), Tabs::new(plots).into()])
        .with_row_shares([1.0, 2.0])
        .with_name(r.id.as_str())
        .into()
}

/// The fleet overview tab.
pub fn fleet_tab(robots: &[RobotView]) -> ContainerLike {
    let gripper_views = |quantity: &str| -> ContainerLike {
        let views: Vec<ContainerLike> = robots
            .iter()
            .flat_map(|r| {
                r.grippers.iter().filter_map(|&i| {
                    let g = r.joints.get(i)?;
                    let title = if r.grippers.len() == 1 {
                        format!("{} gripper {quantity}", r.id)
                    } else {
                        format!("{} {g} {quantity}", r.id)
                    };
                    Some(
                        TimeSeriesView::new(title)
                            .with_origin(layout::joint_plot(&r.id, g, quantity))
                            .into(),
                    )
                })
            })
            .collect();
        Grid::new(views).into()
    };
    let events: Vec<String> = robots
        .iter()
        .map(|r| format!("+ {}", layout::events(&r.id)))
        .chain(std::iter::once(format!("+ {}", layout::BRIDGE_LOG)))
        .collect();
    Vertical::new([
        Horizontal::new([gripper_views("angle"), gripper_views("torque")]).into(),
        Horizontal::new([
            TextLogView::new("fleet events")
                .with_contents(events)
                .into(),
            TimeSeriesView::new("bridge counters")
                .with_origin("bridge")
                .into(),
            TimeSeriesView::new("robots online")
                .with_contents(["+ fleet/**", "+ robots/*/online"])
                .into(),
        ])
        .into(),
    ])
    .with_name("fleet")
    .into()
}

/// The force-histogram tab: per instruction, angle and torque, training beside runs.
pub fn histogram_tab(instructions: &[String]) -> ContainerLike {
    let rows: Vec<ContainerLike> = instructions
        .iter()
        .map(|i| {
            let views: Vec<ContainerLike> = ["angle", "torque"]
                .into_iter()
                .flat_map(|q| {
                    ["train", "runs"].into_iter().map(move |s| {
                        BarChartView::new(format!("{i}: gripper {q}, {s}"))
                            .with_origin(layout::histogram(i, q, s))
                            .into()
                    })
                })
                .collect();
            Horizontal::new(views).with_name(i.as_str()).into()
        })
        .collect();
    Vertical::new(rows).with_name("histograms").into()
}

/// The whole blueprint.
pub fn build(robots: &[RobotView], instructions: &[String]) -> Blueprint {
    let mut tabs = vec![fleet_tab(robots)];
    tabs.extend(robots.iter().map(robot_tab));
    if !instructions.is_empty() {
        tabs.push(histogram_tab(instructions));
    }
    Blueprint::new(Tabs::new(tabs)).with_auto_views(false)
}
