//! Black-box test of `bilat-brain evaluate --task sponge-twisting` on a reduced run — the
//! bimanual ALPHA-α robot through the same brain paths as the cup, sized from its spec alone:
//! 1 + 1 sponge demonstrations, a model trained for a few steps on them (84-dim joint state, 4
//! cameras), 1 short trial per instruction in closed loop (`serve` + `bilat-edge run --task
//! sponge-twisting` over Zenoh on a private loopback endpoint). Checks the report (Table II,
//! stages grab / lift / twist, the run MCAPs with all 14 joints), that the force figures pool
//! both grippers, and the known answer of the demonstrations rescored as runs (○).
//! Policy quality is not asserted here (the demo measures it).
#![allow(missing_docs)]

use bilat_schemas::episode::read_grasp_grippers;
use bilat_schemas::msg::JointState;
use serde_json::Value;

mod common;
use common::eval::{
    assert_no_children, check_model, evaluate, evaluate_one_trial_each, mcaps, rescore_demos,
    train_briefly,
};
use common::replay::topic;
use common::{bin, text, tmp};

const SOFT: &str = "softly twist the sponge";
const STRONG: &str = "strongly twist the sponge";
const STAGES: [&str; 3] = ["grab", "lift", "twist"];
const TASK: &str = "sponge-twisting";

#[test]
fn evaluate_runs_the_bimanual_robot_and_scores_both_grippers() {
    let brain = bin("bilat-brain");
    let _dash = bin("bilat-dash"); // evaluate finds it next to bilat-brain
    let dir = tmp("closed-loop-sponge-eval");
    let demos = dir.join("demos");
    for (instruction, seed) in [(SOFT, 1), (STRONG, 2)] {
        let o = common::collect(TASK, instruction, 1, seed, &demos);
        assert!(
            text(&o).contains("1/1 episodes twisted the sponge"),
            "{}",
            text(&o)
        );
    }
    // The force samples of a demonstration: both grippers, over the same grasp window.
    let mut demo_samples = 0;
    for f in mcaps(&demos) {
        let (_, per) = read_grasp_grippers(&f)
            .expect("readable")
            .expect("finished");
        let names: Vec<&str> = per.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["left_joint7", "right_joint7"], "{}", f.display());
        assert_eq!(per[0].1.len(), per[1].1.len());
        assert!(per[0].1.len() > 1000, "a grasp window of over 1 s");
        demo_samples += per[0].1.len() + per[1].1.len();
    }

    let model = dir.join("model");
    train_briefly(&brain, &demos, &model);
    let ckpt: Value = serde_json::from_str(
        &std::fs::read_to_string(model.join("checkpoint.json")).expect("checkpoint.json"),
    )
    .expect("checkpoint.json is JSON");
    assert!(
        ckpt.to_string().contains("right_joint7"),
        "the checkpoint carries the bimanual robot spec"
    );

    let out = dir.join("eval");
    let (report, log) = evaluate_one_trial_each(&brain, TASK, &model, &demos, &out, 700, 3.0);
    assert_eq!(report["training_order"], serde_json::json!([SOFT, STRONG]));
    let train_samples: u64 = report["train"]
        .as_array()
        .expect("train")
        .iter()
        .map(|t| t["samples"].as_u64().expect("samples"))
        .sum();
    assert_eq!(train_samples as usize, demo_samples, "both grippers pooled");
    let models = report["models"].as_array().expect("models");
    assert_eq!(models.len(), 1);
    check_model(&models[0], 1, &[SOFT, STRONG], &STAGES);
    let runs = mcaps(&out.join("hashed").join("runs"));
    assert_eq!(runs.len(), 2, "one run MCAP per trial: {runs:?}\n{log}");
    for r in &runs {
        let follower: Vec<JointState> = topic(r, "/follower/joint_state");
        assert!(
            follower.len() > 1000,
            "{}: {} ticks",
            r.display(),
            follower.len()
        );
        assert!(follower.iter().all(|j| j.position.len() == 14));
    }
    assert_no_children(&out, &model);

    // Known answer, and the table names Table II with the sponge's stages.
    let out2 = dir.join("rescore");
    rescore_demos(
        &brain,
        &model,
        &demos,
        &out2,
        TASK,
        &[SOFT, STRONG],
        &STAGES,
    );
    let o = evaluate(&brain, TASK, &model, &demos, &out2, &["--rescore"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("Table II") && t.contains("twist") && t.contains('○') && t.contains(STRONG),
        "{t}"
    );
    // The other robot's task is refused, naming the data's.
    let o = evaluate(&brain, "cup-stacking", &model, &demos, &out2, &[]);
    assert!(!o.status.success());
    assert!(text(&o).contains("--task sponge-twisting"), "{}", text(&o));
}
