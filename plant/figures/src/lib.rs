//! PNG figures of simulation runs in the paper's layout.
//!
//! Every figure has three stacked panels sharing the time axis:
//!
//! * (a) the applied control torque of every joint, with the torque limits as dashed lines,
//! * (b) desired (dashed) and actual (solid) task velocity per axis,
//! * (c) desired (dashed) and actual (solid) null velocity per component.
//!
//! [`plot_run`] draws one run, [`plot_comparison`] draws several runs side by side with shared
//! y ranges per row. Text is rendered with a TrueType font loaded at run time (see
//! [`FigureError::NoFont`]): the `COSIM_FONT` environment variable, if set, names the font file,
//! otherwise a few common locations of DejaVu Sans, Liberation Sans and FreeSans are tried.
//!
//! [`animate_arm`] writes an animated GIF of the arm moving over its tip paths.
//! [`plot_latency`] draws timing histograms, [`plot_sweep`] a metric of a sweep against its
//! varied parameters, [`plot_traces`] quantities of several runs over time. The crate takes plain data ([`FigureData`], [`HistogramSeries`],
//! [`SweepFigure`]) and knows nothing of how a run produced it.
//!
//! (About 1,260 lines of drawing and 340 of tests in one file on purpose: the run and
//! comparison figures, the replay figure, the latency histograms and the arm animation share
//! the private panel, legend, range, tick and font code. The figures that need only the font
//! and the colours are modules of their own: `sweep` ([`plot_sweep`]) and `traces`
//! ([`plot_traces`]).)
#![warn(missing_docs)]

use std::error::Error;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

mod sweep;
pub use sweep::{plot_sweep, SweepAxis, SweepFigure, SweepPoint};
mod traces;
pub use traces::{plot_traces, TraceFigure, TraceRun};

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// Data of one run's figure (paper layout: panels a/b/c).
///
/// All series are indexed `[component][step]` and are paired with `t` step by step; a series
/// shorter or longer than `t` is drawn up to the shorter of the two. Non-finite samples (NaN,
/// ±inf) leave a gap in the line and are ignored for the axis ranges.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FigureData {
    /// Title drawn above the panels, e.g. `"reconstruct: torque reconstruction (Fig. 3)"`.
    pub title: String,
    /// Time of every control step, s.
    pub t: Vec<f64>,
    /// Applied torque per joint, `tau[j][k]`, N·m.
    pub tau: Vec<Vec<f64>>,
    /// Torque limits `(lower, upper)` per joint, N·m, drawn as dashed lines when `Some` (the
    /// y range of panel (a) always includes them).
    pub tau_limits: Vec<Option<(f64, f64)>>,
    /// Actual task velocity per axis, `v[i][k]`, m/s.
    pub v: Vec<Vec<f64>>,
    /// Desired task velocity per axis, `v_d[i][k]`, m/s.
    pub v_d: Vec<Vec<f64>>,
    /// Actual null velocity per component, `vnull[i][k]`, rad/s (may be empty: r = 0).
    pub vnull: Vec<Vec<f64>>,
    /// Desired null velocity per component, `vnull_d[i][k]`, rad/s.
    pub vnull_d: Vec<Vec<f64>>,
}

/// One histogram of timing figures for [`plot_latency`], e.g. a controller's latency.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistogramSeries<'a> {
    /// Legend name, e.g. `"controller latency"`.
    pub name: &'a str,
    /// Non-empty bins as (lower edge s, width s, count); samples beyond the last bin need not
    /// appear here but count in `count`.
    pub bins: &'a [(f64, f64, u64)],
    /// Number of samples (0: nothing to draw for this series).
    pub count: u64,
    /// Median, s (in the legend).
    pub median: f64,
    /// 99th percentile, s (in the legend).
    pub p99: f64,
    /// Largest sample, s (in the legend).
    pub max: f64,
}

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// No usable TrueType/OpenType font was found for the labels.
    #[error(
        "no usable font for the figures (tried: {}); install fonts-dejavu-core \
         (e.g. `apt-get install fonts-dejavu-core`) or set COSIM_FONT=/path/to/font.ttf",
        .tried.join(", ")
    )]
    NoFont {
        /// Every font path tried, each followed by why it could not be used.
        tried: Vec<String>,
    },
    /// Drawing or writing the image failed.
    #[error("cannot draw figure {path}: {reason}")]
    Draw {
        /// The image file that was being written.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// There is nothing to plot: no run, or a run whose time vector has no finite entry.
    #[error("nothing to plot: no run, or a run without finite time values")]
    Empty,
}

/// Three stacked panels: (a) torques per joint, (b) desired (dashed) vs actual (solid) task
/// velocity per axis, (c) desired vs actual null velocity. PNG at `path`, about 900×1100 px.
///
/// `path` must end in `.png`. Returns [`FigureError::Empty`] when `fig.t` has no finite entry.
pub fn plot_run(path: &Path, fig: &FigureData) -> Result<(), FigureError> {
    plot_comparison_sized(path, &[fig], RUN_SIZE)
}

/// Side-by-side: one column per run (e.g. the paper's three scenarios), the same three rows;
/// shared y ranges per row across columns so the runs compare at a glance. About 1800×1100 px.
///
/// Meant for a few runs (the paper's three); with many runs the columns get cramped and the
/// legends are left out.
///
/// `path` must end in `.png`. Returns [`FigureError::Empty`] when `figs` is empty or any run's
/// time vector has no finite entry.
pub fn plot_comparison(path: &Path, figs: &[&FigureData]) -> Result<(), FigureError> {
    plot_comparison_sized(path, figs, COMPARISON_SIZE)
}

/// Image size of [`plot_run`], px.
const RUN_SIZE: (u32, u32) = (900, 1100);
/// Image size of [`plot_comparison`], px.
const COMPARISON_SIZE: (u32, u32) = (1800, 1100);

/// Family name the loaded font is registered under (plotters' `FontFamily::SansSerif`).
const FONT_FAMILY: &str = "sans-serif";

/// Font files tried, in order, when `COSIM_FONT` is unset or unusable.
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
];

/// Font sizes, px.
const TITLE_SIZE: u32 = 22;
const CAPTION_SIZE: u32 = 17;
const AXIS_DESC_SIZE: u32 = 15;
const TICK_SIZE: u32 = 13;
const LEGEND_SIZE: u32 = 14;
const NOTE_SIZE: u32 = 16;

/// Line colours: matplotlib's "tab10" followed by the light halves of "tab20" (16 distinct).
const PALETTE: [RGBColor; 16] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
    RGBColor(174, 199, 232),
    RGBColor(255, 187, 120),
    RGBColor(152, 223, 138),
    RGBColor(255, 152, 150),
    RGBColor(197, 176, 213),
    RGBColor(196, 156, 148),
];
/// Colour of the neutral legend samples ("desired"/"actual" in the compact legend).
const NEUTRAL: RGBColor = RGBColor(60, 60, 60);
/// Colour of the grid lines.
const GRID: RGBColor = RGBColor(225, 225, 225);

/// Dash length and gap of desired-value lines, px.
const DASH: (u32, u32) = (9, 5);
/// Dash length and gap of torque-limit lines, px.
const LIMIT_DASH: (u32, u32) = (4, 4);

type DrawResult<T = ()> = Result<T, Box<dyn Error>>;
type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Axis descriptions, with or without non-ASCII glyphs depending on the loaded font.
struct AxisLabels {
    tau: &'static str,
    task: &'static str,
    null: &'static str,
}

/// The font registration result, computed once per process.
static FONT: OnceLock<Result<AxisLabels, Vec<String>>> = OnceLock::new();

/// Registers the font on first use and returns the axis descriptions it can render.
fn font() -> Result<&'static AxisLabels, FigureError> {
    match FONT.get_or_init(load_font) {
        Ok(labels) => Ok(labels),
        Err(tried) => Err(FigureError::NoFont {
            tried: tried.clone(),
        }),
    }
}

/// Loads the first usable font (`COSIM_FONT`, then [`FONT_PATHS`]) and registers it.
fn load_font() -> Result<AxisLabels, Vec<String>> {
    let mut candidates = Vec::new();
    if let Some(path) = std::env::var_os("COSIM_FONT") {
        candidates.push((PathBuf::from(path), "COSIM_FONT="));
    }
    candidates.extend(FONT_PATHS.iter().map(|p| (PathBuf::from(p), "")));
    register_first_font(&candidates)?;
    Ok(axis_labels())
}

/// Registers the first readable, valid font file of `candidates` (path, note for the error
/// message); on failure returns each path with the reason it was rejected.
fn register_first_font(candidates: &[(PathBuf, &str)]) -> Result<(), Vec<String>> {
    let mut tried = Vec::new();
    for (path, note) in candidates {
        match std::fs::read(path) {
            Ok(bytes) => {
                // plotters keeps a reference to the font for the rest of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if register_font(FONT_FAMILY, FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
                tried.push(format!(
                    "{note}{} (not a TrueType/OpenType font)",
                    path.display()
                ));
            }
            Err(e) => tried.push(format!("{note}{} ({e})", path.display())),
        }
    }
    Err(tried)
}

/// Axis descriptions using τ, · and ṗ when the registered font has those glyphs.
fn axis_labels() -> AxisLabels {
    let tau = if renders('τ') && renders('·') {
        "τ [N·m]"
    } else {
        "tau [N m]"
    };
    let task = if renders('ṗ') {
        "ṗ [m/s]"
    } else {
        "dp/dt [m/s]"
    };
    // No precomposed "q with dot above" exists and plotters does not position combining marks:
    // the null panel says what it shows in words.
    AxisLabels {
        tau,
        task,
        null: "null velocity [rad/s]",
    }
}

/// Whether the registered font draws `c` as something other than its "missing glyph" box.
fn renders(c: char) -> bool {
    let raster = |c: char| -> Option<Vec<u8>> {
        const SIDE: u32 = 48;
        let mut buf = vec![0u8; (SIDE * SIDE * 3) as usize];
        {
            let area = BitMapBackend::with_buffer(&mut buf, (SIDE, SIDE)).into_drawing_area();
            area.fill(&WHITE).ok()?;
            let style = TextStyle::from((FONT_FAMILY, 32).into_font()).color(&BLACK);
            area.draw_text(&c.to_string(), &style, (8, 8)).ok()?;
            area.present().ok()?;
        }
        Some(buf)
    };
    match (raster(c), raster('\u{10FFFD}')) {
        (Some(glyph), Some(missing)) => glyph != missing && glyph.iter().any(|&p| p != 255),
        _ => false,
    }
}

/// One line of a panel.
struct Trace<'a> {
    ys: &'a [f64],
    color: RGBColor,
    width: u32,
    /// `Some((dash, gap))` for a dashed line.
    dash: Option<(u32, u32)>,
}

/// One legend row: a line sample and its label.
#[derive(Clone)]
struct LegendEntry {
    label: String,
    color: RGBColor,
    width: u32,
    dash: Option<(u32, u32)>,
}

/// Everything drawn in one panel.
struct Panel<'a> {
    caption: &'static str,
    y_desc: &'static str,
    traces: Vec<Trace<'a>>,
    /// Horizontal dashed lines (value, colour): the torque limits.
    hlines: Vec<(f64, RGBColor)>,
    legend: Vec<LegendEntry>,
    /// Shorter legend (one row per colour plus one per line style) used when `legend` does
    /// not fit; empty if there is none.
    compact_legend: Vec<LegendEntry>,
    /// Shown instead of a chart when there are no traces.
    note: &'static str,
}

impl<'a> Panel<'a> {
    /// A panel with nothing drawn in it yet.
    fn empty(caption: &'static str, y_desc: &'static str, note: &'static str) -> Self {
        Self {
            caption,
            y_desc,
            traces: Vec::new(),
            hlines: Vec::new(),
            legend: Vec::new(),
            compact_legend: Vec::new(),
            note,
        }
    }
}

/// Colour of joint / axis / component `i`.
fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// `c` blended towards white by `amount` (0 = unchanged, 1 = white).
fn lighter(c: RGBColor, amount: f64) -> RGBColor {
    let mix = |v: u8| (f64::from(v) + (255.0 - f64::from(v)) * amount).round() as u8;
    RGBColor(mix(c.0), mix(c.1), mix(c.2))
}

/// Name of task axis `i`.
fn axis_name(i: usize) -> String {
    match i {
        0 => "x".to_string(),
        1 => "y".to_string(),
        2 => "z".to_string(),
        3 => "ωx".to_string(),
        4 => "ωy".to_string(),
        5 => "ωz".to_string(),
        _ => format!("axis {}", i + 1),
    }
}

/// The three panels of one run.
fn panels<'a>(fig: &'a FigureData, labels: &AxisLabels) -> [Panel<'a>; 3] {
    // (a) torque per joint and its limits.
    let mut torque = joint_panel("(a) control torque", labels.tau, &fig.tau, "no torque data");
    // Limit lines in the joint's colour; a value shared by several joints once, in grey.
    let limits = fig
        .tau_limits
        .iter()
        .take(fig.tau.len())
        .enumerate()
        .filter_map(|(j, l)| l.map(|(lower, upper)| (j, [lower, upper])));
    for (j, values) in limits {
        for value in values.into_iter().filter(|v| v.is_finite()) {
            match torque.hlines.iter_mut().find(|h| h.0 == value) {
                Some(shared) => shared.1 = NEUTRAL,
                None => torque.hlines.push((value, color(j))),
            }
        }
    }
    if !torque.hlines.is_empty() {
        torque.legend.push(LegendEntry {
            label: "limits".to_string(),
            color: NEUTRAL,
            width: 1,
            dash: Some(LIMIT_DASH),
        });
    }

    let task = tracking_panel(
        "(b) desired and actual output velocity",
        labels.task,
        (&fig.v_d, &fig.v),
        ("desired", "actual"),
        axis_name,
        "no task velocity data",
    );
    let null = tracking_panel(
        "(c) desired and actual null velocity",
        labels.null,
        (&fig.vnull_d, &fig.vnull),
        ("desired", "actual"),
        |i| format!("null {}", i + 1),
        "no null space (r = 0)",
    );
    [torque, task, null]
}

/// A panel of one solid line per joint, in the joint's colour.
fn joint_panel<'a>(
    caption: &'static str,
    y_desc: &'static str,
    series: &'a [Vec<f64>],
    note: &'static str,
) -> Panel<'a> {
    let mut panel = Panel::empty(caption, y_desc, note);
    for (j, ys) in series.iter().enumerate() {
        panel.traces.push(Trace {
            ys,
            color: color(j),
            width: 2,
            dash: None,
        });
        panel.legend.push(LegendEntry {
            label: format!("joint {}", j + 1),
            color: color(j),
            width: 2,
            dash: None,
        });
    }
    panel
}

/// A desired-versus-actual panel: per component a light solid actual line under a dashed
/// desired line of the same hue.
fn tracking_panel<'a>(
    caption: &'static str,
    y_desc: &'static str,
    (desired, actual): (&'a [Vec<f64>], &'a [Vec<f64>]),
    (desired_name, actual_name): (&str, &str),
    name: impl Fn(usize) -> String,
    note: &'static str,
) -> Panel<'a> {
    let mut panel = Panel::empty(caption, y_desc, note);
    for i in 0..desired.len().max(actual.len()) {
        let (light, dark) = (lighter(color(i), 0.35), color(i));
        // Actual first so that the dashes of the desired value stay visible on top.
        if let Some(ys) = actual.get(i) {
            panel.traces.push(Trace {
                ys,
                color: light,
                width: 3,
                dash: None,
            });
        }
        if let Some(ys) = desired.get(i) {
            panel.traces.push(Trace {
                ys,
                color: dark,
                width: 2,
                dash: Some(DASH),
            });
            panel.legend.push(LegendEntry {
                label: format!("{} {desired_name}", name(i)),
                color: dark,
                width: 2,
                dash: Some(DASH),
            });
        }
        if actual.get(i).is_some() {
            panel.legend.push(LegendEntry {
                label: format!("{} {actual_name}", name(i)),
                color: light,
                width: 3,
                dash: None,
            });
        }
        panel.compact_legend.push(LegendEntry {
            label: name(i),
            color: dark,
            width: 3,
            dash: None,
        });
    }
    panel.compact_legend.push(LegendEntry {
        label: desired_name.to_string(),
        color: NEUTRAL,
        width: 2,
        dash: Some(DASH),
    });
    panel.compact_legend.push(LegendEntry {
        label: actual_name.to_string(),
        color: lighter(NEUTRAL, 0.35),
        width: 3,
        dash: None,
    });
    panel
}

/// The samples of `ys` drawn against `t`: the finite `(t, y)` pairs, split at non-finite ones.
fn finite_runs(t: &[f64], ys: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut current = Vec::new();
    for (&x, &y) in t.iter().zip(ys) {
        if x.is_finite() && y.is_finite() {
            current.push((x, y));
        } else if !current.is_empty() {
            runs.push(std::mem::take(&mut current));
        }
    }
    if !current.is_empty() {
        runs.push(current);
    }
    runs
}

/// Smallest and largest of the finite values, if any.
fn bounds(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// Union of two optional bounds.
fn union(a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (a, b) {
        (Some((a0, a1)), Some((b0, b1))) => Some((a0.min(b0), a1.max(b1))),
        (a, None) => a,
        (None, b) => b,
    }
}

/// Bounds of the values drawn in `panel` against `t` (traces and limit lines).
fn panel_bounds(panel: &Panel, t: &[f64]) -> Option<(f64, f64)> {
    let traces = panel.traces.iter().flat_map(|trace| {
        t.iter()
            .zip(trace.ys)
            .filter(|(x, _)| x.is_finite())
            .map(|(_, &y)| y)
    });
    union(bounds(traces), bounds(panel.hlines.iter().map(|h| h.0)))
}

/// Axis range of a panel: the bounds plus 5 % padding on each side, ±1 around a flat series,
/// −1..1 without data.
fn padded_range(b: Option<(f64, f64)>) -> DrawResult<Range<f64>> {
    let Some((lo, hi)) = b else {
        return Ok(-1.0..1.0);
    };
    let span = hi - lo;
    let range = if span <= 1e-12 * lo.abs().max(hi.abs()) || span == 0.0 {
        // Flat: ±1, widened where 1 is below the resolution of the value.
        let half = f64::max(1.0, lo.abs().max(hi.abs()) * 1e-9);
        (lo - half)..(hi + half)
    } else {
        (lo - 0.05 * span)..(hi + 0.05 * span)
    };
    if (range.end - range.start).is_finite() && range.end > range.start {
        Ok(range)
    } else {
        Err(format!("values too large to plot (range {lo:e} .. {hi:e})").into())
    }
}

/// Time axis range: the finite extent of `t` (±1 around a single instant), or `None` if `t`
/// has no finite entry. Evenly spaced samples (a log's rows) reach one spacing past the last:
/// the last row's torque is held until then, and a run of 2 s ends its axis at the tick 2.
fn time_range(t: &[f64]) -> Option<DrawResult<Range<f64>>> {
    let (lo, hi) = bounds(t.iter().copied())?;
    if hi > lo && (hi - lo).is_finite() {
        let spacing = (hi - lo) / (t.len() - 1) as f64;
        let end = t.len() > 2
            && t.windows(2)
                .all(|w| ((w[1] - w[0]) - spacing).abs() <= 1e-6 * spacing);
        // Rounded to the nanosecond the clock counts in, so that 1.999 + 0.001 is 2.
        let hi = if end {
            ((hi + spacing) * 1e9).round() / 1e9
        } else {
            hi
        };
        Some(Ok(lo..hi))
    } else {
        Some(padded_range(Some((lo, hi))))
    }
}

/// Tick label formatter for an axis spanning `range`: plain decimals with as many digits as
/// the tick spacing needs, scientific notation for very large or very small magnitudes.
fn tick_formatter(range: &Range<f64>) -> impl Fn(&f64) -> String {
    let magnitude = range.start.abs().max(range.end.abs());
    let step = (range.end - range.start) / 8.0;
    let decimals = (-step.log10().floor()).clamp(0.0, 8.0) as usize + 1;
    move |&v: &f64| {
        // Rounding noise of the tick positions, e.g. -3.4e-21 for the zero tick.
        if v.abs() < step * 1e-6 {
            return "0".to_string();
        }
        if !(1e-3..1e5).contains(&magnitude) {
            return format!("{v:.1e}").replace(".0e", "e");
        }
        let s = format!("{v:.decimals$}");
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            &s
        };
        s.to_string()
    }
}

/// Supersampling factor: everything is drawn at this multiple of the output size and then
/// averaged down, which anti-aliases lines and evens out the glyph placement of plotters'
/// text renderer.
const SUPERSAMPLE: u32 = 3;

/// `n` output pixels in drawing pixels.
fn px(n: u32) -> u32 {
    n * SUPERSAMPLE
}

/// Text style of the registered font at `size` output pixels.
fn text(size: u32) -> TextStyle<'static> {
    TextStyle::from((FONT_FAMILY, px(size)).into_font()).color(&BLACK)
}

/// Shape style of colour `c` with a stroke `width` output pixels wide.
fn stroke(c: RGBColor, width: u32) -> ShapeStyle {
    c.stroke_width(px(width))
}

/// Draws every run in its own column and writes the PNG.
fn plot_comparison_sized(
    path: &Path,
    figs: &[&FigureData],
    size: (u32, u32),
) -> Result<(), FigureError> {
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    if figs.is_empty() {
        return Err(FigureError::Empty);
    }
    let mut x_ranges = Vec::new();
    for fig in figs {
        match time_range(&fig.t) {
            None => return Err(FigureError::Empty),
            Some(range) => x_ranges.push(range.map_err(|e| draw_error(e.to_string()))?),
        }
    }
    let labels = font()?;
    let columns: Vec<Vec<Panel>> = figs.iter().map(|fig| panels(fig, labels).into()).collect();
    let titles: Vec<&str> = figs.iter().map(|f| f.title.as_str()).collect();
    let ts: Vec<&[f64]> = figs.iter().map(|f| f.t.as_slice()).collect();
    draw_columns(path, size, &titles, &ts, &x_ranges, &columns)
}

/// Draws one column per run, each a title above its panels (every column the same number of
/// rows), with shared y ranges per row, to the PNG at `path`.
fn draw_columns(
    path: &Path,
    size: (u32, u32),
    titles: &[&str],
    ts: &[&[f64]],
    x_ranges: &[Range<f64>],
    columns: &[Vec<Panel>],
) -> Result<(), FigureError> {
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    let is_png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !is_png {
        return Err(draw_error("the file name must end in .png".to_string()));
    }
    let rows = columns.first().map_or(0, Vec::len);
    let mut y_ranges = Vec::new();
    for row in 0..rows {
        let b = columns.iter().zip(ts).fold(None, |acc, (panels, t)| {
            union(acc, panel_bounds(&panels[row], t))
        });
        let range = padded_range(b).map_err(|e| draw_error(format!("panel {row}: {e}")))?;
        y_ranges.push(range);
    }

    let draw = || -> DrawResult {
        let (width, height) = (px(size.0), px(size.1));
        let mut pixels = vec![255u8; 3 * width as usize * height as usize];
        {
            let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
            root.fill(&WHITE)?;
            let margin = px(8);
            let cells = root
                .margin(margin, margin, margin, margin)
                .split_evenly((1, columns.len()));
            // Panel areas per column, below the column's title.
            let mut areas = Vec::new();
            for (cell, title) in cells.iter().zip(titles) {
                areas.push(draw_title(cell, title)?.split_evenly((rows, 1)));
            }
            // One legend width for all panels, so that the plots line up.
            let mut legends = Vec::new();
            for (column, panels) in areas.iter().zip(columns) {
                let mut row = Vec::new();
                for (area, panel) in column.iter().zip(panels) {
                    row.push(fit_legend(area, panel)?);
                }
                legends.push(row);
            }
            let legend_width = legends.iter().flatten().map(|l| l.width).max();
            for (i, t) in ts.iter().enumerate() {
                for row in 0..rows {
                    draw_panel(
                        &areas[i][row],
                        &columns[i][row],
                        &legends[i][row],
                        legend_width.unwrap_or(0),
                        t,
                        &x_ranges[i],
                        &y_ranges[row],
                    )?;
                }
            }
            root.present()?;
        }
        let pixels = downsample(&pixels, size, SUPERSAMPLE);
        let mut image = BitMapBackend::new(path, size);
        image.blit_bitmap((0, 0), size, &pixels)?;
        image.present()?;
        Ok(())
    };
    draw().map_err(|e| draw_error(e.to_string()))
}

/// What a replay compares: one quantity per joint, recorded and replayed, at the same steps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayFigure {
    /// Title drawn above the panels.
    pub title: String,
    /// Time of every step, s.
    pub t: Vec<f64>,
    /// `true`: the commanded torques (N·m) of an open-loop replay; `false`: the joint angles
    /// (rad) of a closed-loop one.
    pub torque: bool,
    /// Per joint, the recorded values.
    pub recorded: Vec<Vec<f64>>,
    /// Per joint, the replayed values.
    pub replayed: Vec<Vec<f64>>,
}

/// Two stacked panels: (a) recorded (dashed) and replayed (solid) values per joint, (b) their
/// difference, replayed − recorded. PNG at `path`, about 900×800 px.
pub fn plot_replay(path: &Path, fig: &ReplayFigure) -> Result<(), FigureError> {
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    let x = match time_range(&fig.t) {
        None => return Err(FigureError::Empty),
        Some(range) => range.map_err(|e| draw_error(e.to_string()))?,
    };
    let labels = font()?;
    let (y_desc, diff_desc) = match (fig.torque, labels.tau.starts_with('τ')) {
        (true, true) => (labels.tau, "Δτ [N·m]"),
        (true, false) => (labels.tau, "difference [N m]"),
        (false, _) => ("q [rad]", "difference [rad]"),
    };
    let both = tracking_panel(
        "(a) recorded (dashed) and replayed",
        y_desc,
        (&fig.recorded, &fig.replayed),
        ("recorded", "replayed"),
        |i| format!("joint {}", i + 1),
        "no data",
    );
    let diffs: Vec<Vec<f64>> = fig
        .recorded
        .iter()
        .zip(&fig.replayed)
        .map(|(a, b)| a.iter().zip(b).map(|(a, b)| b - a).collect())
        .collect();
    let mut diff = joint_panel("(b) replayed − recorded", diff_desc, &diffs, "no data");
    diff.hlines.push((0.0, NEUTRAL));
    draw_columns(
        path,
        REPLAY_SIZE,
        &[fig.title.as_str()],
        &[fig.t.as_slice()],
        &[x],
        &[vec![both, diff]],
    )
}

/// Image size of [`plot_replay`], px.
const REPLAY_SIZE: (u32, u32) = (900, 800);

/// Averages each `factor`×`factor` block of the RGB image `big` into one pixel of an image of
/// `size` (the big image is `factor` times as wide and high).
fn downsample(big: &[u8], size: (u32, u32), factor: u32) -> Vec<u8> {
    let (w, h, k) = (size.0 as usize, size.1 as usize, factor as usize);
    let big_row = 3 * w * k;
    let mut small = vec![0u8; 3 * w * h];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut sum = 0usize;
                for dy in 0..k {
                    let row = (y * k + dy) * big_row;
                    for dx in 0..k {
                        sum += usize::from(big[row + 3 * (x * k + dx) + c]);
                    }
                }
                small[3 * (y * w + x) + c] = ((sum + k * k / 2) / (k * k)) as u8;
            }
        }
    }
    small
}

/// Draws `title` centred at the top of `area`, shrunk to fit its width, and returns the rest.
fn draw_title<'a>(area: &Area<'a>, title: &str) -> DrawResult<Area<'a>> {
    let (width, _) = area.dim_in_pixel();
    let mut size = TITLE_SIZE;
    while size > 10 && area.estimate_text_size(title, &text(size))?.0 + px(20) > width {
        size -= 1;
    }
    let style = text(size).pos(Pos::new(HPos::Center, VPos::Top));
    area.draw_text(title, &style, (width as i32 / 2, px(4) as i32))?;
    let (_, body) = area.split_vertically(px(TITLE_SIZE + 16));
    Ok(body)
}

/// Output pixels below a panel's top edge reserved for its caption.
const CAPTION_AREA: u32 = CAPTION_SIZE + 14;
/// Output pixels below the plot for the time axis (ticks and description).
const X_LABEL_AREA: u32 = 44;
/// Output pixels left of the plot for the y axis (ticks and description).
const Y_LABEL_AREA: u32 = 76;
/// Margin around each panel's chart, output pixels.
const PANEL_MARGIN: u32 = 6;

/// Draws one panel into `area`: the chart, and `legend` in a column `legend_width` wide to
/// its right.
fn draw_panel(
    area: &Area,
    panel: &Panel,
    legend: &Legend,
    legend_width: u32,
    t: &[f64],
    x_range: &Range<f64>,
    y_range: &Range<f64>,
) -> DrawResult {
    let (width, _) = area.dim_in_pixel();
    // In a cramped column the chart matters more than its legend.
    let legend_width = if 5 * legend_width > 2 * width {
        0
    } else {
        legend_width
    };
    let (chart_area, legend_area) = area.split_horizontally(width - legend_width);

    let mut chart = ChartBuilder::on(&chart_area)
        .margin(px(PANEL_MARGIN))
        .caption(panel.caption, text(CAPTION_SIZE))
        .x_label_area_size(px(X_LABEL_AREA))
        .y_label_area_size(px(Y_LABEL_AREA))
        .build_cartesian_2d(x_range.clone(), y_range.clone())?;
    let frame = [(x_range.start, y_range.start), (x_range.end, y_range.end)];

    if panel.traces.is_empty() {
        let plot = chart.plotting_area();
        plot.draw(&Rectangle::new(frame, stroke(GRID, 1)))?;
        let (xs, ys) = plot.get_pixel_range();
        let center = ((xs.end - xs.start) / 2, (ys.end - ys.start) / 2);
        let style = text(NOTE_SIZE)
            .color(&NEUTRAL)
            .pos(Pos::new(HPos::Center, VPos::Center));
        plot.strip_coord_spec()
            .draw_text(panel.note, &style, center)?;
        return Ok(());
    }

    let x_fmt = tick_formatter(x_range);
    let y_fmt = tick_formatter(y_range);
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(panel.y_desc)
        .x_labels(8)
        .y_labels(6)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style(text(TICK_SIZE))
        .axis_desc_style(text(AXIS_DESC_SIZE))
        .set_all_tick_mark_size(px(4))
        .bold_line_style(stroke(GRID, 1))
        .light_line_style(TRANSPARENT)
        .axis_style(stroke(BLACK, 1))
        .draw()?;

    for &(value, color) in &panel.hlines {
        let line = [(x_range.start, value), (x_range.end, value)];
        let (dash, gap) = LIMIT_DASH;
        chart.draw_series(DashedLineSeries::new(
            line,
            px(dash),
            px(gap),
            stroke(color, 1),
        ))?;
    }
    for trace in &panel.traces {
        let style = stroke(trace.color, trace.width);
        for run in finite_runs(t, trace.ys) {
            if let [point] = run[..] {
                // A lone sample would be an invisible zero-length line.
                let dot = Circle::new(point, px(trace.width + 1), style.filled());
                chart.draw_series(std::iter::once(dot))?;
                continue;
            }
            match trace.dash {
                None => chart.draw_series(LineSeries::new(run, style))?,
                Some((dash, gap)) => {
                    chart.draw_series(DashedLineSeries::new(run, px(dash), px(gap), style))?
                }
            };
        }
    }
    // Close the frame at the top and right, publication style.
    let top_right = vec![
        (x_range.start, y_range.end),
        (x_range.end, y_range.end),
        (x_range.end, y_range.start),
    ];
    chart
        .plotting_area()
        .draw(&PathElement::new(top_right, stroke(BLACK, 1)))?;

    if legend_width > 0 {
        draw_legend(&legend_area, legend, px(CAPTION_AREA + PANEL_MARGIN) as i32)?;
    }
    Ok(())
}

/// A legend laid out for a panel.
struct Legend {
    rows: Vec<LegendEntry>,
    /// Font size, output pixels.
    font_size: u32,
    /// Row pitch, output pixels.
    row_height: u32,
    /// Width needed to the right of the chart, drawing pixels.
    width: u32,
}

/// Length of a legend line sample, output pixels.
const SAMPLE_LENGTH: u32 = 30;

/// Chooses the legend rows (full or compact) and a font size so that they fit beside the plot
/// of a panel drawn in `area`.
fn fit_legend(area: &Area, panel: &Panel) -> DrawResult<Legend> {
    let (_, height) = area.dim_in_pixel();
    let max_height =
        (height / SUPERSAMPLE).saturating_sub(CAPTION_AREA + X_LABEL_AREA + 2 * PANEL_MARGIN);
    let full_row = LEGEND_SIZE + 6;
    let too_tall = panel.legend.len() as u32 * full_row > max_height;
    let rows = if too_tall && !panel.compact_legend.is_empty() {
        panel.compact_legend.clone()
    } else {
        panel.legend.clone()
    };
    let count = (rows.len() as u32).max(1);
    let row_height = (max_height / count).clamp(10, full_row);
    let font_size = row_height.saturating_sub(4).clamp(9, LEGEND_SIZE);
    let mut text_width = 0;
    for row in &rows {
        text_width = text_width.max(area.estimate_text_size(&row.label, &text(font_size))?.0);
    }
    let width = if rows.is_empty() {
        0
    } else {
        px(SAMPLE_LENGTH + 24) + text_width
    };
    Ok(Legend {
        rows,
        font_size,
        row_height,
        width,
    })
}

/// Draws the legend rows into `area`, starting `top` drawing pixels below its top edge.
fn draw_legend(area: &Area, legend: &Legend, top: i32) -> DrawResult {
    let style = text(legend.font_size).pos(Pos::new(HPos::Left, VPos::Center));
    let pitch = px(legend.row_height) as i32;
    for (i, row) in legend.rows.iter().enumerate() {
        let y = top + pitch * i as i32 + pitch / 2;
        let x0 = px(10) as i32;
        let x1 = x0 + px(SAMPLE_LENGTH) as i32;
        let line = vec![(x0, y), (x1, y)];
        let line_style = stroke(row.color, row.width);
        match row.dash {
            None => area.draw(&PathElement::new(line, line_style))?,
            Some((dash, gap)) => {
                area.draw(&DashedPathElement::new(line, px(dash), px(gap), line_style))?
            }
        }
        area.draw_text(&row.label, &style, (x1 + px(8) as i32, y))?;
    }
    Ok(())
}

/// Histograms of real-time timing figures on logarithmic axes (time 1 µs … 1 s, count),
/// one outlined series per entry, median and p99 marked in the legend. PNG at `path`,
/// 900×500 px.
///
/// Returns [`FigureError::Empty`] when no series holds a sample.
pub fn plot_latency(
    path: &Path,
    title: &str,
    series: &[HistogramSeries<'_>],
) -> Result<(), FigureError> {
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    if series.iter().all(|h| h.count == 0) {
        return Err(FigureError::Empty);
    }
    font()?;
    // Rebin onto 10 logarithmic bins per decade from 1 µs (coarser than the 0.1 µs source
    // bins, so no empty gaps); anything faster counts in the first bin.
    let (lo, hi, per_decade) = (1e-6f64, 1.0f64, 10.0f64);
    let nbins = ((hi / lo).log10() * per_decade) as usize;
    let edge = |i: usize| lo * 10f64.powf(i as f64 / per_decade);
    let rebinned: Vec<Vec<u64>> = series
        .iter()
        .map(|h| {
            let mut out = vec![0u64; nbins];
            for &(x, w, c) in h.bins {
                let mid = (x + 0.5 * w).max(lo);
                let i = (((mid / lo).log10() * per_decade) as usize).min(nbins - 1);
                out[i] += c;
            }
            out
        })
        .collect();
    let ymax = rebinned.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 2.0;
    let draw = || -> DrawResult {
        let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT_FAMILY, 18).into_font())
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d((lo..hi).log_scale(), (0.5f64..ymax).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("time [s]")
            .y_desc("steps")
            .label_style((FONT_FAMILY, 13).into_font())
            .axis_desc_style((FONT_FAMILY, 14).into_font())
            .x_label_formatter(&|x| format!("{x:.0e}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        for (si, (h, bins)) in series.iter().zip(&rebinned).enumerate() {
            let c = color(si);
            let mut points = Vec::new();
            for (i, &count) in bins.iter().enumerate() {
                let y = (count as f64).max(0.5);
                points.push((edge(i), y));
                points.push((edge(i + 1), y));
            }
            let label = format!(
                "{}: median {:.1} µs, p99 {:.1} µs, max {:.1} µs",
                h.name,
                h.median * 1e6,
                h.p99 * 1e6,
                h.max * 1e6
            );
            chart
                .draw_series(LineSeries::new(points, c.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .label_font((FONT_FAMILY, 13).into_font())
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| draw_error(e.to_string()))
}

/// One frame of an arm animation: where the joints and the tip are at time `t`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ArmFrame {
    /// Time of the frame, s.
    pub t: f64,
    /// Where the arm is fixed to the world (drawn as a grey post to the first joint), m.
    pub base: [f64; 3],
    /// Joint origins from the base out, then the tip, world frame, m.
    pub points: Vec<[f64; 3]>,
    /// Joints at their torque limit, bit i = joint i + 1.
    pub saturated: u32,
}

/// What [`animate_arm`] draws: the arm moving over its desired and actual tip paths.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ArmAnimation {
    /// Title drawn above the views.
    pub title: String,
    /// A planar arm (motion in the x–y plane): one top view; otherwise a top view (x–y) and
    /// a side view (x–z).
    pub planar: bool,
    /// The frames, in time order.
    pub frames: Vec<ArmFrame>,
    /// The desired tip path over the whole run, m.
    pub desired: Vec<[f64; 3]>,
    /// The actual tip path, paired with `desired` sample by sample: drawn up to the frame's
    /// time, using `path_t`.
    pub actual: Vec<[f64; 3]>,
    /// Time of every path sample, s.
    pub path_t: Vec<f64>,
    /// Delay between frames, ms.
    pub frame_ms: u32,
}

/// Image size of [`animate_arm`] per view, px.
const ARM_VIEW_SIZE: (u32, u32) = (560, 560);

/// An animated GIF at `path` (which must end in `.gif`): per frame, the arm's links as thick
/// lines from joint to joint (a grey post from the base to the first), each joint a circle (filled red while at its torque limit),
/// the desired tip path dashed grey, the actual path so far solid blue, in one top view for a
/// planar arm and a top and a side view otherwise, all with the same fixed, equal-aspect
/// ranges. Returns [`FigureError::Empty`] without frames.
pub fn animate_arm(path: &Path, anim: &ArmAnimation) -> Result<(), FigureError> {
    font()?;
    if anim.frames.is_empty() {
        return Err(FigureError::Empty);
    }
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    // Views as pairs of coordinate indices: (x, y) from above, (x, z) from the side.
    let views: &[(usize, usize, &str)] = if anim.planar {
        &[(0, 1, "top view (x, y)")]
    } else {
        &[(0, 1, "top view (x, y)"), (0, 2, "side view (x, z)")]
    };
    let finite = |p: &&[f64; 3]| p.iter().all(|c| c.is_finite());
    let all: Vec<[f64; 3]> = anim
        .frames
        .iter()
        .flat_map(|f| f.points.iter().copied().chain(std::iter::once(f.base)))
        .chain(anim.desired.iter().copied())
        .chain(anim.actual.iter().copied())
        .filter(|p| finite(&p))
        .collect();
    if all.is_empty() {
        return Err(FigureError::Empty);
    }
    // One equal-aspect square range per view, 8 % margin.
    let square = |a: usize, b: usize| {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in &all {
            for (k, c) in [a, b].into_iter().enumerate() {
                lo[k] = lo[k].min(p[c]);
                hi[k] = hi[k].max(p[c]);
            }
        }
        let half = 0.5 * (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3) * 1.08;
        let mid = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
        (mid[0] - half..mid[0] + half, mid[1] - half..mid[1] + half)
    };
    let size = (ARM_VIEW_SIZE.0 * views.len() as u32, ARM_VIEW_SIZE.1 + 56);
    let draw = || -> Result<(), Box<dyn Error>> {
        let root = BitMapBackend::gif(path, size, anim.frame_ms.max(10))?.into_drawing_area();
        for frame in &anim.frames {
            root.fill(&WHITE)?;
            let (head, body) = root.split_vertically(56);
            head.draw(&Text::new(
                format!("{}   t = {:.2} s", anim.title, frame.t),
                (10, 8),
                (FONT_FAMILY, 18).into_font(),
            ))?;
            head.draw(&Text::new(
                "tip path: desired dashed grey, actual blue; a joint at its torque limit red",
                (10, 32),
                (FONT_FAMILY, 13).into_font(),
            ))?;
            let panes = body.split_evenly((1, views.len()));
            for (pane, &(a, b, name)) in panes.iter().zip(views) {
                let (xr, yr) = square(a, b);
                let mut chart = ChartBuilder::on(pane)
                    .caption(name, (FONT_FAMILY, 14))
                    .margin(8)
                    .x_label_area_size(30)
                    .y_label_area_size(45)
                    .build_cartesian_2d(xr, yr)?;
                chart
                    .configure_mesh()
                    .x_desc("m")
                    .y_desc("m")
                    .label_style((FONT_FAMILY, 12))
                    .light_line_style(WHITE.mix(0.0))
                    .draw()?;
                let xy = |p: &[f64; 3]| (p[a], p[b]);
                chart.draw_series(std::iter::once(DashedPathElement::new(
                    anim.desired.iter().filter(finite).map(xy),
                    6,
                    4,
                    RGBColor(150, 150, 150).stroke_width(2),
                )))?;
                let upto = anim.path_t.partition_point(|&t| t <= frame.t);
                chart.draw_series(LineSeries::new(
                    anim.actual[..upto.min(anim.actual.len())]
                        .iter()
                        .filter(finite)
                        .map(xy),
                    BLUE.stroke_width(2),
                ))?;
                let pts: Vec<(f64, f64)> = frame.points.iter().map(xy).collect();
                if let Some(&first) = pts.first() {
                    let base = xy(&frame.base);
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![base, first],
                        RGBColor(120, 120, 120).stroke_width(5),
                    )))?;
                }
                chart.draw_series(std::iter::once(PathElement::new(
                    pts.clone(),
                    BLACK.stroke_width(5),
                )))?;
                let joints = pts.len().saturating_sub(1);
                for (j, &p) in pts.iter().enumerate().take(joints) {
                    if frame.saturated & (1 << j) != 0 {
                        // Large enough to keep its colour through the GIF's palette.
                        chart.draw_series(std::iter::once(Circle::new(p, 12, RED.filled())))?;
                    } else {
                        chart.draw_series(std::iter::once(Circle::new(p, 7, WHITE.filled())))?;
                        chart.draw_series(std::iter::once(Circle::new(
                            p,
                            7,
                            BLACK.stroke_width(2),
                        )))?;
                    }
                }
                if let Some(&tip) = pts.last() {
                    chart.draw_series(std::iter::once(Circle::new(tip, 4, BLUE.filled())))?;
                }
            }
            root.present()?;
        }
        Ok(())
    };
    draw().map_err(|e| draw_error(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-link arm swinging through a quarter turn, joint 1 at its limit in the second
    /// half.
    fn swing(frames: usize) -> ArmAnimation {
        let frames: Vec<ArmFrame> = (0..frames)
            .map(|i| {
                let a = std::f64::consts::FRAC_PI_2 * i as f64 / (frames - 1).max(1) as f64;
                let elbow = [0.3 * a.cos(), 0.3 * a.sin(), 0.0];
                let tip = [
                    elbow[0] + 0.2 * (2.0 * a).cos(),
                    elbow[1] + 0.2 * (2.0 * a).sin(),
                    0.0,
                ];
                ArmFrame {
                    t: i as f64 * 0.04,
                    base: [0.0; 3],
                    points: vec![[0.0; 3], elbow, tip],
                    saturated: u32::from(2 * i >= frames),
                }
            })
            .collect();
        let path: Vec<[f64; 3]> = frames.iter().map(|f| f.points[2]).collect();
        ArmAnimation {
            title: "swing".into(),
            planar: true,
            path_t: frames.iter().map(|f| f.t).collect(),
            desired: path.clone(),
            actual: path,
            frames,
            frame_ms: 40,
        }
    }

    /// Frames of the GIF at `path`, as RGBA images.
    fn gif_frames(path: &Path) -> Vec<(u16, u16, Vec<u8>)> {
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut d = opts.read_info(std::fs::File::open(path).unwrap()).unwrap();
        let mut out = Vec::new();
        while let Some(f) = d.read_next_frame().unwrap() {
            out.push((f.width, f.height, f.buffer.to_vec()));
        }
        out
    }

    fn reddish_pixels(rgba: &[u8]) -> usize {
        rgba.chunks(4)
            .filter(|p| p[0] > 200 && p[1] < 60 && p[2] < 60)
            .count()
    }

    #[test]
    fn an_arm_animation_has_a_frame_each_and_shows_a_saturated_joint_red() {
        if font().is_err() {
            eprintln!("skipped: no font for the figures");
            return;
        }
        let dir = std::env::temp_dir().join(format!("cosim-anim-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("arm.gif");
        animate_arm(&path, &swing(12)).unwrap();
        let frames = gif_frames(&path);
        assert_eq!(frames.len(), 12);
        // Joint 1 is at its limit from frame 6 on: red appears then, and not before.
        assert_eq!(reddish_pixels(&frames[2].2), 0);
        assert!(
            reddish_pixels(&frames[9].2) > 20,
            "{}",
            reddish_pixels(&frames[9].2)
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_arm_animation_without_frames_is_refused() {
        let path = std::env::temp_dir().join("cosim-anim-empty.gif");
        let mut a = swing(3);
        a.frames.clear();
        assert!(matches!(
            animate_arm(&path, &a),
            Err(FigureError::Empty | FigureError::NoFont { .. })
        ));
    }

    /// A fresh directory under the system temp dir for this test's images (removed when the
    /// test passes; set COSIM_FIG_SAMPLES=<dir> to keep copies of the two sample figures).
    fn out_dir(name: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!(
            "cosim-figures-{}-{nanos}-{name}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).expect("create temp dir");
        dir
    }

    /// Width and height from the IHDR chunk, after checking the PNG signature.
    fn png_size(path: &Path) -> (u32, u32) {
        let bytes = std::fs::read(path).expect("read png");
        assert!(bytes.len() > 24, "{} too short", path.display());
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        (be(&bytes[16..20]), be(&bytes[20..24]))
    }

    /// Synthetic run: 2000 samples, `joints` joints, `axes` task axes, `null` null components.
    fn synthetic(title: &str, joints: usize, axes: usize, null: usize, gain: f64) -> FigureData {
        let n = 2000;
        let dt = 0.005;
        let t: Vec<f64> = (0..n).map(|k| k as f64 * dt).collect();
        let wave = |amp: f64, w: f64, phase: f64| -> Vec<f64> {
            t.iter().map(|&s| amp * (w * s + phase).sin()).collect()
        };
        let lag = |ys: &[f64], e: f64| -> Vec<f64> {
            ys.iter()
                .enumerate()
                .map(|(k, &y)| y * (1.0 - e * (-(k as f64) * dt).exp()))
                .collect()
        };
        let tau: Vec<Vec<f64>> = (0..joints)
            .map(|j| {
                wave(gain * 10.0 / (j + 1) as f64, 1.0 + j as f64, j as f64)
                    .into_iter()
                    .map(|x| x.clamp(-8.0, 8.0))
                    .collect()
            })
            .collect();
        let v_d: Vec<Vec<f64>> = (0..axes).map(|i| wave(0.2, 0.8, i as f64)).collect();
        let v = v_d.iter().map(|y| lag(y, 0.8 * gain)).collect();
        let vnull_d: Vec<Vec<f64>> = (0..null).map(|i| wave(0.5, 0.5, 2.0 + i as f64)).collect();
        let vnull = vnull_d.iter().map(|y| lag(y, 1.0)).collect();
        FigureData {
            title: title.to_string(),
            t,
            tau,
            tau_limits: (0..joints).map(|_| Some((-8.0, 8.0))).collect(),
            v,
            v_d,
            vnull,
            vnull_d,
        }
    }

    #[test]
    fn run_figure_is_a_png_of_the_expected_size() {
        let dir = out_dir("run");
        let fig = synthetic("reconstruct: torque reconstruction (Fig. 3)", 3, 2, 1, 1.0);
        let path = dir.join("run.png");
        plot_run(&path, &fig).expect("plot_run");
        assert_eq!(png_size(&path), RUN_SIZE);
        if let Ok(samples) = std::env::var("COSIM_FIG_SAMPLES") {
            std::fs::copy(&path, Path::new(&samples).join("run.png")).expect("copy sample");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn comparison_figure_is_a_png_of_the_expected_size() {
        let dir = out_dir("comparison");
        let a = synthetic("nominal: no limits (Fig. 2)", 3, 2, 1, 1.0);
        let b = synthetic("clamp: torque clamping (Fig. 3)", 3, 2, 1, 1.5);
        let mut c = synthetic("reconstruct: torque reconstruction (Fig. 4)", 3, 2, 1, 0.6);
        c.tau_limits[2] = None;
        let path = dir.join("comparison.png");
        plot_comparison(&path, &[&a, &b, &c]).expect("plot_comparison");
        assert_eq!(png_size(&path), COMPARISON_SIZE);
        if let Ok(samples) = std::env::var("COSIM_FIG_SAMPLES") {
            std::fs::copy(&path, Path::new(&samples).join("comparison.png")).expect("copy sample");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn empty_time_is_an_error() {
        let dir = out_dir("empty");
        let fig = FigureData::default();
        let path = dir.join("empty.png");
        assert!(matches!(plot_run(&path, &fig), Err(FigureError::Empty)));
        assert!(matches!(
            plot_comparison(&path, &[&fig]),
            Err(FigureError::Empty)
        ));
        assert!(matches!(
            plot_comparison(&path, &[]),
            Err(FigureError::Empty)
        ));
        let nan = FigureData {
            t: vec![f64::NAN; 3],
            ..FigureData::default()
        };
        assert!(matches!(plot_run(&path, &nan), Err(FigureError::Empty)));
        assert!(!path.exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_data_does_not_panic() {
        let dir = out_dir("bad");
        // Flat, NaN/inf-laden, mismatched lengths, no null space, 16 joints.
        let mut fig = synthetic("bad data", 16, 6, 0, 1.0);
        fig.tau[0] = vec![2.5; 2000];
        fig.tau[1][100] = f64::NAN;
        fig.tau[1][200] = f64::INFINITY;
        fig.tau[2].truncate(10);
        fig.tau_limits = vec![Some((f64::NEG_INFINITY, 5.0)), None];
        fig.v[0] = vec![f64::NAN; 2000];
        fig.v_d.pop();
        fig.t[5] = f64::NAN;
        let path = dir.join("bad.png");
        plot_run(&path, &fig).expect("plot_run with bad data");
        assert_eq!(png_size(&path), RUN_SIZE);

        // Single sample, tiny and empty series, many null components.
        let tiny = FigureData {
            title: "tiny".to_string(),
            t: vec![1.0],
            tau: vec![vec![1e-12], vec![]],
            tau_limits: vec![],
            v: vec![vec![3.0e-9]],
            v_d: vec![vec![-3.0e-9]],
            vnull: vec![vec![0.0]; 14],
            vnull_d: vec![vec![0.0]; 14],
        };
        let path = dir.join("tiny.png");
        plot_comparison(&path, &[&tiny, &fig]).expect("comparison with bad data");
        assert_eq!(png_size(&path), COMPARISON_SIZE);

        // Very small and very large magnitudes: scientific tick labels.
        let mut scaled = synthetic("scaled", 3, 2, 2, 1.0);
        scaled.tau.iter_mut().flatten().for_each(|x| *x *= 1e5);
        scaled.tau_limits.clear();
        scaled.v.iter_mut().flatten().for_each(|x| *x *= 1e-4);
        scaled.v_d.iter_mut().flatten().for_each(|x| *x *= 1e-4);
        let path = dir.join("scaled.png");
        plot_run(&path, &scaled).expect("plot_run with scaled data");
        assert_eq!(png_size(&path), RUN_SIZE);

        // Far too many columns for the width: cramped, but no panic.
        let many = vec![&scaled; 12];
        let path = dir.join("many.png");
        plot_comparison(&path, &many).expect("comparison of 12 runs");
        assert_eq!(png_size(&path), COMPARISON_SIZE);

        // Values whose range overflows: an error, not a panic.
        let mut huge = synthetic("huge", 2, 2, 1, 1.0);
        huge.tau[0][0] = f64::MAX;
        huge.tau[1][0] = -f64::MAX;
        let err = plot_run(&dir.join("huge.png"), &huge).expect_err("overflowing range");
        assert!(matches!(err, FigureError::Draw { .. }), "{err}");

        // Wrong extension.
        let err = plot_run(&dir.join("fig.jpg"), &tiny).expect_err("not png");
        assert!(matches!(err, FigureError::Draw { .. }), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn font_is_found_and_failures_are_explained() {
        font().expect("a font (install fonts-dejavu-core or set COSIM_FONT)");
        assert!(renders('0'));
        assert!(
            !renders('\u{0378}'),
            "unassigned code point must not render"
        );

        let dir = out_dir("font");
        let junk = dir.join("junk.ttf");
        std::fs::write(&junk, b"not a font").expect("write junk");
        let candidates = [
            (junk.clone(), "COSIM_FONT="),
            (PathBuf::from("/nonexistent/font.ttf"), ""),
        ];
        let tried = register_first_font(&candidates).expect_err("no usable font");
        assert_eq!(tried.len(), 2);
        assert!(tried[0].starts_with("COSIM_FONT=") && tried[0].contains("not a TrueType"));
        let message = FigureError::NoFont { tried }.to_string();
        assert!(message.contains("/nonexistent/font.ttf"), "{message}");
        assert!(message.contains("fonts-dejavu-core") && message.contains("COSIM_FONT"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn latency_figure_is_a_png_and_an_empty_one_is_an_error() {
        let dir = out_dir("latency");
        let bins = [(1e-5, 1e-7, 40), (2e-4, 1e-7, 5), (2e-2, 1e-5, 1)];
        let series = |name, bins, count| HistogramSeries {
            name,
            bins,
            count,
            median: 1e-5,
            p99: 2e-4,
            max: 2e-2,
        };
        let path = dir.join("latency.png");
        plot_latency(
            &path,
            "run: controller latency and step lateness",
            &[
                series("controller latency", &bins, 46),
                series("step lateness", &[], 0),
            ],
        )
        .expect("plot_latency");
        assert_eq!(png_size(&path), (900, 500));
        let empty = dir.join("empty.png");
        let err = plot_latency(&empty, "nothing", &[series("latency", &[], 0)]).unwrap_err();
        assert!(matches!(err, FigureError::Empty), "{err}");
        assert!(!empty.exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn ranges_are_padded_and_never_degenerate() {
        let r = padded_range(bounds([0.0, 10.0])).unwrap();
        assert!((r.start + 0.5).abs() < 1e-12 && (r.end - 10.5).abs() < 1e-12);
        assert_eq!(padded_range(bounds([3.0, 3.0])).unwrap(), 2.0..4.0);
        assert_eq!(padded_range(bounds([f64::NAN])).unwrap(), -1.0..1.0);
        assert_eq!(
            bounds([f64::NAN, 1.0, f64::INFINITY, -2.0]),
            Some((-2.0, 1.0))
        );
        let fmt = tick_formatter(&(-1.0..1.0));
        assert_eq!(fmt(&0.5), "0.5");
        assert_eq!(fmt(&-0.0), "0");
        assert_eq!(fmt(&-1e-19), "0");
        let fmt = tick_formatter(&(-2e-5..2e-5));
        assert_eq!(fmt(&1e-5), "1e-5");
        assert_eq!(fmt(&-1.5e-5), "-1.5e-5");
    }
}
