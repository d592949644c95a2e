//! The figure of a sweep: one metric against each varied parameter.

use std::path::Path;

use plotters::prelude::*;

use super::{color, font, FigureError, FONT_FAMILY};

/// One varied parameter: its name and its values as the table writes them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SweepAxis {
    /// The column's name, e.g. `kp`.
    pub name: String,
    /// Its values, in the sweep's order.
    pub values: Vec<String>,
}

/// One run's value of the metric.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SweepPoint {
    /// The series it belongs to (the controller): one colour each.
    pub group: String,
    /// Per axis, the index of its value.
    pub coords: Vec<usize>,
    /// The metric (NaN for a run that failed or has none).
    pub value: f64,
}

/// What [`plot_sweep`] draws.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SweepFigure {
    /// Title above the panels.
    pub title: String,
    /// The metric's name (the y axis).
    pub metric: String,
    /// The varied parameters: one panel each.
    pub axes: Vec<SweepAxis>,
    /// Every run.
    pub points: Vec<SweepPoint>,
}

/// Panel size, pixels.
const PANEL: (u32, u32) = (460, 400);

/// Draws one panel per axis: the metric against that axis' values, one line for every group
/// and combination of the other axes' values, coloured by group, to the PNG at `path`. A
/// metric that spans more than two decades of positive values gets a logarithmic axis.
pub fn plot_sweep(path: &Path, fig: &SweepFigure) -> Result<(), FigureError> {
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    let finite: Vec<f64> = fig
        .points
        .iter()
        .map(|p| p.value)
        .filter(|v| v.is_finite())
        .collect();
    if fig.axes.is_empty() || finite.is_empty() {
        return Err(FigureError::Empty);
    }
    font()?;
    let (lo, hi) = finite
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let log = lo > 0.0 && hi / lo > 100.0;
    let (ylo, yhi) = if log {
        (lo / 1.5, hi * 1.5)
    } else {
        let pad = ((hi - lo) * 0.08).max(hi.abs().max(1e-12) * 0.02);
        (lo - pad, hi + pad)
    };
    let mut groups: Vec<&str> = Vec::new();
    for p in &fig.points {
        if !groups.contains(&p.group.as_str()) {
            groups.push(&p.group);
        }
    }
    let width = PANEL.0 * fig.axes.len() as u32;
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        // The legend goes in rows of its own under the title, each entry as wide as its text
        // measures in the font, so that neither the title nor another entry is drawn over.
        let entry_font = (FONT_FAMILY, 15).into_font();
        let mut rows: Vec<Vec<(usize, i32)>> = vec![Vec::new()];
        let mut x = 14;
        for (g, name) in groups.iter().enumerate() {
            let (tw, _) = entry_font.box_size(name)?;
            let w = 30 + tw as i32 + 18;
            if x + w > width as i32 - 14 && !rows.last().is_some_and(Vec::is_empty) {
                rows.push(Vec::new());
                x = 14;
            }
            if let Some(row) = rows.last_mut() {
                row.push((g, x));
            }
            x += w;
        }
        let strip = 36 + 22 * rows.len() as u32;
        let root = BitMapBackend::new(path, (width, PANEL.1 + strip)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, body) = root.split_vertically(strip);
        top.draw(&Text::new(
            fig.title.clone(),
            (14, 8),
            (FONT_FAMILY, 20).into_font(),
        ))?;
        for (r, row) in rows.iter().enumerate() {
            let y = 36 + 22 * r as i32;
            for &(g, x) in row {
                top.draw(&PathElement::new(
                    vec![(x, y + 8), (x + 24, y + 8)],
                    color(g).stroke_width(3),
                ))?;
                top.draw(&Text::new(
                    groups[g].to_string(),
                    (x + 30, y),
                    entry_font.clone(),
                ))?;
            }
        }
        let panels = body.split_evenly((1, fig.axes.len()));
        for (ai, (axis, area)) in fig.axes.iter().zip(&panels).enumerate() {
            let k = axis.values.len();
            let mut builder = ChartBuilder::on(area);
            builder
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(if ai == 0 { 70 } else { 50 });
            // Segments 0..=k-1: one per value, its label at its centre.
            let x = (0..k.max(1) - 1).into_segmented();
            let labels = |v: &SegmentValue<usize>| match v {
                SegmentValue::CenterOf(i) => axis.values.get(*i).cloned().unwrap_or_default(),
                _ => String::new(),
            };
            macro_rules! panel {
                ($chart:expr) => {{
                    let mut chart = $chart;
                    let mut mesh = chart.configure_mesh();
                    mesh.x_desc(axis.name.as_str())
                        .x_label_formatter(&labels)
                        .x_labels(k)
                        .label_style((FONT_FAMILY, 12).into_font())
                        .axis_desc_style((FONT_FAMILY, 14).into_font())
                        .light_line_style(RGBColor(235, 235, 235));
                    if ai == 0 {
                        mesh.y_desc(fig.metric.as_str());
                    }
                    mesh.draw()?;
                    // One line per group and combination of the other axes.
                    let mut lines: Vec<(usize, Vec<usize>, Vec<(usize, f64)>)> = Vec::new();
                    for p in &fig.points {
                        let g = groups.iter().position(|g| *g == p.group).unwrap_or(0);
                        let mut rest = p.coords.clone();
                        let at = rest.get(ai).copied().unwrap_or(0);
                        if ai < rest.len() {
                            rest.remove(ai);
                        }
                        match lines.iter_mut().find(|(lg, lr, _)| *lg == g && *lr == rest) {
                            Some((_, _, pts)) => pts.push((at, p.value)),
                            None => lines.push((g, rest, vec![(at, p.value)])),
                        }
                    }
                    for (g, _, mut pts) in lines {
                        pts.sort_by_key(|(i, _)| *i);
                        let c = color(g);
                        let finite: Vec<(SegmentValue<usize>, f64)> = pts
                            .iter()
                            .filter(|(_, v)| v.is_finite())
                            .map(|&(i, v)| (SegmentValue::CenterOf(i), v))
                            .collect();
                        chart.draw_series(LineSeries::new(
                            finite.clone(),
                            c.mix(0.75).stroke_width(2),
                        ))?;
                        chart.draw_series(
                            finite.into_iter().map(|p| Circle::new(p, 4, c.filled())),
                        )?;
                    }
                }};
            }
            if log {
                panel!(builder.build_cartesian_2d(x, (ylo..yhi).log_scale())?);
            } else {
                panel!(builder.build_cartesian_2d(x, ylo..yhi)?);
            }
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| draw_error(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure(values: &[f64]) -> SweepFigure {
        let axes = vec![
            SweepAxis {
                name: "kp".into(),
                values: vec!["400".into(), "1000".into(), "2500".into()],
            },
            SweepAxis {
                name: "limit".into(),
                values: vec!["150".into(), "200".into()],
            },
        ];
        let mut points = Vec::new();
        let mut it = values.iter().cycle();
        for group in ["clip", "reconstruct"] {
            for a in 0..3 {
                for b in 0..2 {
                    points.push(SweepPoint {
                        group: group.into(),
                        coords: vec![a, b],
                        value: *it.next().unwrap(),
                    });
                }
            }
        }
        SweepFigure {
            title: "sweep".into(),
            metric: "velocity_error.rms".into(),
            axes,
            points,
        }
    }

    /// A sweep figure is a PNG as wide as its panels; failed runs (NaN) are left out, and a
    /// figure with nothing finite to draw is refused.
    #[test]
    fn a_sweep_figure_has_a_panel_per_axis_and_refuses_to_draw_nothing() {
        let dir = std::env::temp_dir().join(format!("cosim-sweep-fig-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("m.png");
        plot_sweep(&p, &figure(&[1e-3, 2e-3, f64::NAN, 5e-2, 1e-1, 3.0])).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // IHDR: width and height, big-endian, at bytes 16..24.
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        // The title, then one row of legend entries under it.
        assert_eq!((w, h), (2 * PANEL.0, PANEL.1 + 36 + 22));
        assert!(matches!(
            plot_sweep(&dir.join("n.png"), &figure(&[f64::NAN])),
            Err(FigureError::Empty)
        ));
        // Entries that do not fit beside each other go on further rows, never over each
        // other or over the title.
        let mut many = figure(&[1.0, 2.0]);
        let base = many.points.clone();
        for k in 0..8 {
            for p in &base {
                many.points.push(SweepPoint {
                    group: format!("a controller of my own, number {k}"),
                    ..p.clone()
                });
            }
        }
        plot_sweep(&p, &many).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert!(h >= PANEL.1 + 36 + 3 * 22, "10 long entries in 920 px: {h}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
