//! Grasp-phase force statistics and the paper's histogram figures as PNG — no Rerun needed.
//!
//! For every instruction, the grasp-phase follower gripper samples (angle θ \[rad\], torque
//! τ \[N·m\]) of the *training* recordings and of the *runs* (trials, or live data) are binned on
//! one shared axis per quantity; a figure shows, per instruction, the training histogram beside
//! the runs' histogram (density: counts divided by that series' sample count, so series of
//! different sizes compare).
//!
//! The grasp window of an episode is `[grasp_start_s, grasp_end_s]` of its final
//! [`bilat_schemas::msg::EpisodeMeta`]; the gripper joints are those of kind `gripper` in its robot spec.
//!
//! ```
//! use bilat_dashboards::figures::{Bins, ForceHistograms, Series};
//!
//! let mut h = ForceHistograms::new(Bins::new(2.3, 2.9, 30), Bins::new(-0.05, 0.25, 30));
//! h.add("softly grasp the cup", Series::Train, &[(2.52, 0.03), (2.53, 0.02)]);
//! h.add("softly grasp the cup", Series::Runs, &[(2.55, 0.04)]);
//! let soft = &h.instructions["softly grasp the cup"];
//! assert_eq!(soft.train.angle.total(), 2);
//! assert_eq!(soft.runs.torque.total(), 1);
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::DashError;

/// Equal-width bins over `[lo, hi)`; samples outside are counted as below / above.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bins {
    /// Left edge of the first bin (unit of the quantity).
    pub lo: f64,
    /// Right edge of the last bin.
    pub hi: f64,
    /// Number of bins.
    pub n: usize,
}

impl Bins {
    /// `n` bins over `[lo, hi)`; `n` is at least 1 and `hi > lo` (swapped/widened otherwise).
    pub fn new(lo: f64, hi: f64, n: usize) -> Self {
        let (lo, hi) = if hi > lo { (lo, hi) } else { (hi, lo + 1e-9) };
        Self {
            lo,
            hi,
            n: n.max(1),
        }
    }

    /// Bins that cover `values` with a 5 % margin (`default` when there are none).
    pub fn covering(values: impl Iterator<Item = f64>, n: usize, default: Self) -> Self {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values.filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if !lo.is_finite() {
            return default;
        }
        let margin = ((hi - lo) * 0.05).max(1e-3);
        Self::new(lo - margin, hi + margin, n)
    }

    /// Width of one bin.
    pub fn width(&self) -> f64 {
        (self.hi - self.lo) / self.n as f64
    }

    /// Centre of bin `i`.
    pub fn centre(&self, i: usize) -> f64 {
        self.lo + (i as f64 + 0.5) * self.width()
    }

    /// The bin of `v`: `Err(false)` below, `Err(true)` above (or NaN).
    pub fn index(&self, v: f64) -> Result<usize, bool> {
        if v < self.lo {
            return Err(false);
        }
        let i = ((v - self.lo) / self.width()).floor();
        if i.is_nan() || i >= self.n as f64 {
            return Err(true);
        }
        Ok(i as usize)
    }
}

/// Counts of one quantity of one series.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Histogram {
    /// The bins.
    pub bins: Bins,
    /// Count per bin.
    pub counts: Vec<u64>,
    /// Samples below the first bin.
    pub below: u64,
    /// Samples above the last bin (or NaN).
    pub above: u64,
}

impl Histogram {
    /// Empty histogram over `bins`.
    pub fn new(bins: Bins) -> Self {
        Self {
            bins,
            counts: vec![0; bins.n],
            below: 0,
            above: 0,
        }
    }

    /// Adds one sample.
    pub fn add(&mut self, v: f64) {
        match self.bins.index(v) {
            Ok(i) => self.counts[i] += 1,
            Err(false) => self.below += 1,
            Err(true) => self.above += 1,
        }
    }

    /// Samples in bins plus outside.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum::<u64>() + self.below + self.above
    }

    /// Count per bin divided by [`Histogram::total`] (zeros when empty).
    pub fn density(&self) -> Vec<f64> {
        let n = self.total().max(1) as f64;
        self.counts.iter().map(|&c| c as f64 / n).collect()
    }

    /// Bins with at least one sample.
    pub fn non_empty_bins(&self) -> usize {
        self.counts.iter().filter(|&&c| c > 0).count()
    }
}

/// Which data a sample belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Series {
    /// Training demonstrations.
    Train,
    /// Trials / live data.
    Runs,
}

/// Angle and torque histograms of one series.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pair {
    /// Gripper angle θ \[rad\].
    pub angle: Histogram,
    /// Gripper torque τ \[N·m\].
    pub torque: Histogram,
    /// Episodes that contributed.
    pub episodes: u64,
}

/// Train and runs of one instruction.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InstructionHistograms {
    /// Training distribution.
    pub train: Pair,
    /// Trials or live data.
    pub runs: Pair,
}

impl InstructionHistograms {
    /// The pair of `series`.
    pub fn series(&self, s: Series) -> &Pair {
        match s {
            Series::Train => &self.train,
            Series::Runs => &self.runs,
        }
    }
}

/// Per instruction: training and runs histograms of grasp-phase gripper angle and torque.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ForceHistograms {
    /// Angle bins \[rad\], shared by all instructions.
    pub angle_bins: Bins,
    /// Torque bins \[N·m\], shared by all instructions.
    pub torque_bins: Bins,
    /// By instruction text.
    pub instructions: BTreeMap<String, InstructionHistograms>,
}

/// Default bins for the OpenManipulator-X cup task: angle 2.3–2.9 rad, torque −0.05–0.25 N·m.
pub const DEFAULT_ANGLE_BINS: Bins = Bins {
    lo: 2.3,
    hi: 2.9,
    n: 30,
};
/// See [`DEFAULT_ANGLE_BINS`].
pub const DEFAULT_TORQUE_BINS: Bins = Bins {
    lo: -0.05,
    hi: 0.25,
    n: 30,
};

impl ForceHistograms {
    /// No data yet, with these bins.
    pub fn new(angle_bins: Bins, torque_bins: Bins) -> Self {
        Self {
            angle_bins,
            torque_bins,
            instructions: BTreeMap::new(),
        }
    }

    /// Adds one episode's grasp samples `(angle, torque)` of `instruction` to `series`.
    pub fn add(&mut self, instruction: &str, series: Series, samples: &[(f64, f64)]) {
        let (ab, tb) = (self.angle_bins, self.torque_bins);
        let pair = || Pair {
            angle: Histogram::new(ab),
            torque: Histogram::new(tb),
            episodes: 0,
        };
        let entry = self
            .instructions
            .entry(instruction.to_owned())
            .or_insert_with(|| InstructionHistograms {
                train: pair(),
                runs: pair(),
            });
        let p = match series {
            Series::Train => &mut entry.train,
            Series::Runs => &mut entry.runs,
        };
        p.episodes += 1;
        for &(a, t) in samples {
            p.angle.add(a);
            p.torque.add(t);
        }
    }
}

/// One episode's grasp-phase gripper samples.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeGrasp {
    /// The file.
    pub path: PathBuf,
    /// Its instruction.
    pub instruction: String,
    /// Robot id.
    pub robot_id: String,
    /// `(angle [rad], torque [N·m])` of the follower's first gripper joint inside the grasp
    /// window; empty when the episode had no grasp.
    pub samples: Vec<(f64, f64)>,
}

pub use bilat_schemas::episode::in_grasp_window;

/// Reads one recording's grasp samples. A file with no finished `EpisodeMeta` is an error.
pub fn read_episode_grasp(path: &Path) -> Result<EpisodeGrasp, DashError> {
    let (meta, samples) = bilat_schemas::episode::read_grasp(path)?
        .ok_or_else(|| DashError::NoEpisodeMeta(path.to_owned()))?;
    Ok(EpisodeGrasp {
        path: path.to_owned(),
        instruction: meta.instruction,
        robot_id: meta.robot_id,
        samples,
    })
}

/// The `*.mcap` files of `dir` (sorted), or `dir` itself when it is a file; an error when
/// there are none.
pub fn mcap_files(dir: &Path) -> Result<Vec<PathBuf>, DashError> {
    let files = bilat_schemas::episode::mcap_files(dir).map_err(|source| DashError::Io {
        path: dir.to_owned(),
        source,
    })?;
    if files.is_empty() {
        return Err(DashError::NoRecordings(dir.to_owned()));
    }
    Ok(files)
}

/// Histograms of the training recordings in `train` and the runs in `runs` (folders of `*.mcap`
/// or single files). Bins cover the union of all samples in `n_bins` bins.
pub fn histograms_from_dirs(
    train: &Path,
    runs: Option<&Path>,
    n_bins: usize,
) -> Result<ForceHistograms, DashError> {
    let mut episodes = Vec::new();
    for f in mcap_files(train)? {
        episodes.push((Series::Train, read_episode_grasp(&f)?));
    }
    if let Some(runs) = runs {
        for f in mcap_files(runs)? {
            episodes.push((Series::Runs, read_episode_grasp(&f)?));
        }
    }
    let all = || episodes.iter().flat_map(|(_, e)| e.samples.iter());
    let angle_bins = Bins::covering(all().map(|s| s.0), n_bins, DEFAULT_ANGLE_BINS);
    let torque_bins = Bins::covering(all().map(|s| s.1), n_bins, DEFAULT_TORQUE_BINS);
    let mut h = ForceHistograms::new(angle_bins, torque_bins);
    for (series, e) in &episodes {
        h.add(&e.instruction, *series, &e.samples);
    }
    Ok(h)
}

// ---------------------------------------------------------------------------------------------
// PNG figures

/// Colour of the training bars (steel blue).
pub const TRAIN_RGB: [u8; 3] = [70, 130, 180];
/// Colour of the runs' bars (dark orange).
pub const RUNS_RGB: [u8; 3] = [255, 140, 0];
const BACKGROUND: [u8; 3] = [255, 255, 255];
const AXIS: [u8; 3] = [0, 0, 0];
const TEXT: [u8; 3] = [40, 40, 40];

/// Which quantity a figure shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    /// Gripper angle θ \[rad\].
    Angle,
    /// Gripper torque τ \[N·m\].
    Torque,
}

impl Quantity {
    /// `angle` / `torque`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Angle => "angle",
            Self::Torque => "torque",
        }
    }

    /// Axis label with unit.
    pub fn label(self) -> &'static str {
        match self {
            Self::Angle => "GRIPPER ANGLE [RAD]",
            Self::Torque => "GRIPPER TORQUE [N M]",
        }
    }

    fn of(self, p: &Pair) -> &Histogram {
        match self {
            Self::Angle => &p.angle,
            Self::Torque => &p.torque,
        }
    }
}

/// Where a panel of a figure is, so that a reader (or a test) can find its bars.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PanelGeometry {
    /// Instruction shown.
    pub instruction: String,
    /// Left edge of the plot area \[px\].
    pub x0: u32,
    /// Width of the plot area \[px\].
    pub width: u32,
    /// Top of the plot area \[px\].
    pub y0: u32,
    /// The x axis row \[px\]: bars stand on the row above it.
    pub baseline_y: u32,
    /// Bars drawn per series (= non-empty bins).
    pub bars_train: usize,
    /// See `bars_train`.
    pub bars_runs: usize,
}

/// A written figure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Figure {
    /// The PNG file.
    pub path: PathBuf,
    /// Quantity shown.
    pub quantity: Quantity,
    /// Image width \[px\].
    pub width: u32,
    /// Image height \[px\].
    pub height: u32,
    /// One panel per instruction, top to bottom.
    pub panels: Vec<PanelGeometry>,
}

/// Figure width \[px\].
pub const FIGURE_WIDTH: u32 = 800;
/// Height of one instruction's panel \[px\].
pub const PANEL_HEIGHT: u32 = 220;
const MARGIN_LEFT: u32 = 60;
const MARGIN_RIGHT: u32 = 20;
const PANEL_TOP: u32 = 28;
const PANEL_BOTTOM: u32 = 36;

struct Canvas {
    w: u32,
    h: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Self {
        let mut rgb = Vec::with_capacity((w * h * 3) as usize);
        for _ in 0..w * h {
            rgb.extend_from_slice(&BACKGROUND);
        }
        Self { w, h, rgb }
    }

    fn set(&mut self, x: u32, y: u32, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = ((y * self.w + x) * 3) as usize;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x0: u32, y0: u32, x1: u32, y1: u32, c: [u8; 3]) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.set(x, y, c);
            }
        }
    }

    /// Text in the built-in 5×7 font, scale 1, top-left at (x, y); lower case is drawn upper.
    fn text(&mut self, x: u32, y: u32, s: &str, c: [u8; 3]) {
        let mut cx = x;
        for ch in s.chars() {
            let rows = glyph(ch.to_ascii_uppercase());
            for (dy, row) in rows.iter().enumerate() {
                for dx in 0..5 {
                    if row & (0x10 >> dx) != 0 {
                        self.set(cx + dx, y + dy as u32, c);
                    }
                }
            }
            cx += 6;
        }
    }

    fn write_png(&self, path: &Path) -> Result<(), DashError> {
        let io = |source| DashError::Io {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.w, self.h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let png_err = |e: png::EncodingError| DashError::Png {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        let mut writer = enc.write_header().map_err(png_err)?;
        writer.write_image_data(&self.rgb).map_err(png_err)?;
        writer.finish().map_err(png_err)
    }
}

/// Draws the figure of `quantity`: one panel per instruction, training bars (blue, left half
/// of each bin) beside the runs' bars (orange, right half), heights as density with one scale
/// per panel; every non-empty bin gets a bar of at least 2 px.
pub fn render(h: &ForceHistograms, quantity: Quantity, path: &Path) -> Result<Figure, DashError> {
    let n_panels = h.instructions.len().max(1) as u32;
    let (w, height) = (FIGURE_WIDTH, PANEL_HEIGHT * n_panels);
    let mut c = Canvas::new(w, height);
    let plot_w = w - MARGIN_LEFT - MARGIN_RIGHT;
    let bins = match quantity {
        Quantity::Angle => h.angle_bins,
        Quantity::Torque => h.torque_bins,
    };
    let mut panels = Vec::new();
    for (k, (instruction, ih)) in h.instructions.iter().enumerate() {
        let top = k as u32 * PANEL_HEIGHT;
        let y0 = top + PANEL_TOP;
        let baseline = top + PANEL_HEIGHT - PANEL_BOTTOM;
        let plot_h = baseline - y0;
        let (train, runs) = (quantity.of(&ih.train), quantity.of(&ih.runs));
        let (dt, dr) = (train.density(), runs.density());
        let max = dt.iter().chain(&dr).copied().fold(0.0_f64, f64::max);
        let bin_px = plot_w as f64 / bins.n as f64;
        for i in 0..bins.n {
            let bx = MARGIN_LEFT as f64 + i as f64 * bin_px;
            let half = (bin_px / 2.0).floor().max(2.0);
            for (series, d, counts, colour) in [
                (0.0, dt[i], train.counts[i], TRAIN_RGB),
                (1.0, dr[i], runs.counts[i], RUNS_RGB),
            ] {
                if counts == 0 {
                    continue;
                }
                let bar_h = ((d / max.max(1e-12)) * plot_h as f64).round().max(2.0) as u32;
                let x0 = (bx + series * half).round() as u32 + 1;
                let x1 = (bx + series * half + half).round() as u32;
                c.rect(
                    x0,
                    baseline - bar_h.min(plot_h),
                    x1.max(x0 + 1),
                    baseline,
                    colour,
                );
            }
        }
        // Axes, ticks and labels.
        c.rect(
            MARGIN_LEFT,
            baseline,
            MARGIN_LEFT + plot_w,
            baseline + 1,
            AXIS,
        );
        c.rect(MARGIN_LEFT - 1, y0, MARGIN_LEFT, baseline + 1, AXIS);
        for t in 0..=4 {
            let x = MARGIN_LEFT + plot_w * t / 4;
            c.rect(x, baseline + 1, x + 1, baseline + 5, AXIS);
            let v = bins.lo + (bins.hi - bins.lo) * f64::from(t) / 4.0;
            let label = format!("{v:.3}");
            let lx = x.saturating_sub(label.len() as u32 * 3);
            c.text(lx, baseline + 8, &label, TEXT);
        }
        c.text(
            MARGIN_LEFT + plot_w - 6 * 20,
            baseline + 20,
            quantity.label(),
            TEXT,
        );
        let title: String = instruction.chars().take(60).collect();
        c.text(MARGIN_LEFT, top + 6, &title, TEXT);
        // Legend with sample counts.
        let lx = MARGIN_LEFT + plot_w - 200;
        for (j, (name, hist, colour)) in [("TRAIN", train, TRAIN_RGB), ("RUNS", runs, RUNS_RGB)]
            .into_iter()
            .enumerate()
        {
            let ly = top + 6 + j as u32 * 10;
            c.rect(lx, ly, lx + 8, ly + 7, colour);
            c.text(lx + 12, ly, &format!("{name} N={}", hist.total()), TEXT);
        }
        c.text(4, y0, "DENSITY", TEXT);
        panels.push(PanelGeometry {
            instruction: instruction.clone(),
            x0: MARGIN_LEFT,
            width: plot_w,
            y0,
            baseline_y: baseline,
            bars_train: train.non_empty_bins(),
            bars_runs: runs.non_empty_bins(),
        });
    }
    c.write_png(path)?;
    Ok(Figure {
        path: path.to_owned(),
        quantity,
        width: w,
        height,
        panels,
    })
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The histograms.
    pub histograms: ForceHistograms,
    /// `gripper_angle.png` and `gripper_torque.png`.
    pub figures: Vec<Figure>,
}

/// Writes `gripper_angle.png`, `gripper_torque.png` and `histograms.json` (counts, bins and
/// figure geometry) into `out` (created if missing).
pub fn write_report(h: &ForceHistograms, out: &Path) -> Result<Report, DashError> {
    std::fs::create_dir_all(out).map_err(|source| DashError::Io {
        path: out.to_owned(),
        source,
    })?;
    let figures = vec![
        render(h, Quantity::Angle, &out.join("gripper_angle.png"))?,
        render(h, Quantity::Torque, &out.join("gripper_torque.png"))?,
    ];
    let report = Report {
        histograms: h.clone(),
        figures,
    };
    let json_path = out.join("histograms.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| DashError::Png {
        path: json_path.clone(),
        reason: e.to_string(),
    })?;
    std::fs::write(&json_path, text).map_err(|source| DashError::Io {
        path: json_path,
        source,
    })?;
    Ok(report)
}

/// 5×7 glyphs (each row's low 5 bits, MSB left) for A–Z, 0–9 and a little punctuation;
/// anything else is a blank.
fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '/' => [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '"' | '\'' => [0x0A, 0x0A, 0x00, 0x00, 0x00, 0x00, 0x00],
        _ => [0; 7],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bilat_schemas::msg::EpisodeMeta;

    #[test]
    fn bins_put_edges_where_they_belong() {
        let b = Bins::new(0.0, 1.0, 4);
        assert_eq!(b.index(0.0), Ok(0));
        assert_eq!(b.index(0.2499), Ok(0));
        assert_eq!(b.index(0.25), Ok(1));
        assert_eq!(b.index(0.9999), Ok(3));
        assert_eq!(b.index(1.0), Err(true));
        assert_eq!(b.index(-0.1), Err(false));
        assert_eq!(b.index(f64::NAN), Err(true));
        assert!((b.centre(1) - 0.375).abs() < 1e-12);
        let c = Bins::covering([1.0, 2.0].into_iter(), 10, b);
        assert!(c.lo < 1.0 && c.hi > 2.0);
        assert_eq!(Bins::covering(std::iter::empty(), 10, b), b);
    }

    #[test]
    fn histogram_counts_and_density() {
        let mut h = Histogram::new(Bins::new(0.0, 1.0, 2));
        for v in [0.1, 0.2, 0.7, 5.0, -1.0] {
            h.add(v);
        }
        assert_eq!(h.counts, vec![2, 1]);
        assert_eq!((h.below, h.above, h.total()), (1, 1, 5));
        assert_eq!(h.density(), vec![0.4, 0.2]);
        assert_eq!(h.non_empty_bins(), 2);
    }

    #[test]
    fn grasp_window_selects_samples() {
        let meta = EpisodeMeta {
            grasp_start_s: 1.0,
            grasp_end_s: 2.0,
            ..EpisodeMeta::default()
        };
        let s = [
            (0.5, 1.0, 0.0),
            (1.0, 2.0, 0.1),
            (2.0, 3.0, 0.2),
            (2.5, 4.0, 0.3),
        ];
        assert_eq!(in_grasp_window(&meta, &s), vec![(2.0, 0.1), (3.0, 0.2)]);
        let none = EpisodeMeta {
            grasp_start_s: f64::NAN,
            ..meta
        };
        assert!(in_grasp_window(&none, &s).is_empty());
    }

    #[test]
    fn figure_has_one_bar_per_non_empty_bin_and_series() {
        let mut h = ForceHistograms::new(Bins::new(0.0, 1.0, 10), Bins::new(0.0, 1.0, 10));
        h.add("a", Series::Train, &[(0.05, 0.5), (0.15, 0.5), (0.15, 0.5)]);
        h.add("a", Series::Runs, &[(0.95, 0.5)]);
        h.add("b", Series::Train, &[(0.55, 0.1)]);
        let dir = std::env::temp_dir().join(format!("bilat-fig-{}", std::process::id()));
        let report = write_report(&h, &dir).unwrap();
        let fig = &report.figures[0];
        assert_eq!((fig.width, fig.height), (FIGURE_WIDTH, 2 * PANEL_HEIGHT));
        assert_eq!(fig.panels[0].bars_train, 2);
        assert_eq!(fig.panels[0].bars_runs, 1);
        assert_eq!(fig.panels[1].bars_runs, 0);
        let decoder = png::Decoder::new(std::io::BufReader::new(
            std::fs::File::open(&fig.path).unwrap(),
        ));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (fig.width, fig.height));
        // Count bars on the row above panel 0's axis.
        let y = fig.panels[0].baseline_y - 1;
        let row = &buf[(y * info.width * 3) as usize..((y + 1) * info.width * 3) as usize];
        let runs = |c: [u8; 3]| {
            let mut n = 0;
            let mut inside = false;
            for px in row.chunks(3) {
                let hit = px == c;
                if hit && !inside {
                    n += 1;
                }
                inside = hit;
            }
            n
        };
        assert_eq!(runs(TRAIN_RGB), 2);
        assert_eq!(runs(RUNS_RGB), 1);
        std::fs::remove_dir_all(&dir).ok();
    }
}
