//! Black-box test of `bilat-dash histograms`: the paper's figures from real recordings — PNGs
//! of the expected size with one bar per non-empty bin and series, counts that match the
//! grasp-phase samples of the recordings, and the same histograms in a Rerun recording.
#![allow(missing_docs)]

use std::path::Path;

use bilat_dashboards::rrd::summarize;
use bilat_schemas::cdr::decode;
use bilat_schemas::episode::read_messages;
use bilat_schemas::msg::{EpisodeMeta, JointState};

mod common;
mod dash;
use common::{text, tmp};
use dash::{collect, rows, run_dash};

/// Grasp-phase follower Joint5 samples of one episode, computed independently of the dashboards.
fn grasp_samples(path: &Path) -> (String, usize) {
    let mut metas = Vec::new();
    let mut joints = Vec::new();
    read_messages::<bilat_schemas::SchemaError>(path, |m| {
        match m.topic {
            "/episode/meta" => metas.push(decode::<EpisodeMeta>(m.data)?),
            "/follower/joint_state" => joints.push(decode::<JointState>(m.data)?),
            _ => {}
        }
        Ok(())
    })
    .expect("readable");
    let meta = metas.last().expect("meta");
    let n = joints
        .iter()
        .filter(|j| {
            let t = j.header.stamp.as_secs_f64();
            t >= meta.grasp_start_s && t <= meta.grasp_end_s
        })
        .count();
    (meta.instruction.clone(), n)
}

/// Runs of `colour` along row `y` of an RGB8 image.
fn colour_runs(rgb: &[u8], width: u32, y: u32, colour: [u8; 3]) -> usize {
    let row = &rgb[(y * width * 3) as usize..((y + 1) * width * 3) as usize];
    let mut n = 0;
    let mut inside = false;
    for px in row.chunks(3) {
        let hit = px == colour;
        if hit && !inside {
            n += 1;
        }
        inside = hit;
    }
    n
}

#[test]
fn histogram_figures_are_real_images_with_one_bar_per_bin_and_series() {
    let dir = tmp("dash-hist");
    let (train, runs, out) = (dir.join("train"), dir.join("runs"), dir.join("report"));
    collect(&train, "softly grasp the cup", 2, 1);
    collect(&train, "strongly grasp the cup", 2, 11);
    collect(&runs, "softly grasp the cup", 1, 21);
    let o = run_dash(&[
        "histograms",
        "--train",
        train.to_str().expect("utf8"),
        "--runs",
        runs.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--bins",
        "24",
    ]);
    assert!(o.status.success(), "{}", text(&o));

    // Independent sample counts per instruction and series.
    let mut expected = std::collections::BTreeMap::<(String, &str), u64>::new();
    for (series, d) in [("train", &train), ("runs", &runs)] {
        for f in dash::mcaps(d) {
            let (instr, n) = grasp_samples(&f);
            *expected.entry((instr, series)).or_insert(0) += n as u64;
        }
    }
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("histograms.json")).expect("histograms.json"),
    )
    .expect("json");
    let instructions = report["histograms"]["instructions"]
        .as_object()
        .expect("instructions");
    assert_eq!(instructions.len(), 2);
    for ((instr, series), n) in &expected {
        let h = &instructions[instr][series];
        for q in ["angle", "torque"] {
            let counts: u64 = h[q]["counts"]
                .as_array()
                .expect("counts")
                .iter()
                .map(|c| c.as_u64().expect("u64"))
                .sum();
            let total = counts
                + h[q]["below"].as_u64().expect("below")
                + h[q]["above"].as_u64().expect("above");
            assert_eq!(total, *n, "{instr} {series} {q}");
            assert!(
                *n > 1000 || *series == "runs" && instr.starts_with("strongly"),
                "{instr} {series}: {n}"
            );
            assert_eq!(h[q]["counts"].as_array().expect("counts").len(), 24);
        }
    }

    for fig in report["figures"].as_array().expect("figures") {
        let path = fig["path"].as_str().expect("path");
        let quantity = fig["quantity"].as_str().expect("quantity");
        let decoder = png::Decoder::new(std::io::BufReader::new(
            std::fs::File::open(path).expect("png"),
        ));
        let mut reader = decoder.read_info().expect("a real PNG");
        let mut buf = vec![0; reader.output_buffer_size().expect("size")];
        let info = reader.next_frame(&mut buf).expect("decodes");
        assert_eq!((info.width, info.height), (800, 2 * 220), "{path}");
        assert_eq!(info.color_type, png::ColorType::Rgb);
        for panel in fig["panels"].as_array().expect("panels") {
            let instr = panel["instruction"].as_str().expect("instruction");
            let y = panel["baseline_y"].as_u64().expect("y") as u32 - 1;
            for (series, colour) in [("train", [70, 130, 180]), ("runs", [255, 140, 0])] {
                let non_empty = instructions[instr][series][quantity]["counts"]
                    .as_array()
                    .expect("counts")
                    .iter()
                    .filter(|c| c.as_u64() > Some(0))
                    .count();
                let bars = colour_runs(&buf, info.width, y, colour);
                assert_eq!(
                    bars, non_empty,
                    "{path} {instr} {series}: bars vs non-empty bins"
                );
                if series == "train" {
                    assert!(bars >= 1, "{path} {instr}: no training bars");
                }
            }
        }
    }

    // The same histograms in Rerun.
    let s = summarize(&out.join("histograms.rrd")).expect("histograms.rrd");
    assert!(s.blueprints >= 1);
    for i in ["softly_grasp_the_cup", "strongly_grasp_the_cup"] {
        for q in ["angle", "torque"] {
            let e = format!("histograms/{i}/{q}/train");
            assert_eq!(s.entities.get(&e).map_or(0, |e| e.static_rows), 1, "{e}");
            assert_eq!(rows(&s, &format!("histograms/{i}/{q}/runs")), 1);
        }
    }
}
