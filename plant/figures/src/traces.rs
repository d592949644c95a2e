//! Time traces of several runs overlaid: one panel per quantity, one colour per run.

use std::path::Path;

use plotters::prelude::*;

use super::{color, font, FigureError, FONT_FAMILY};

/// One run's traces for [`plot_traces`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceRun {
    /// Legend name, e.g. the controller.
    pub name: String,
    /// Time of every sample, s.
    pub t: Vec<f64>,
    /// One series per panel, samples paired with `t`; non-finite samples leave a gap.
    pub values: Vec<Vec<f64>>,
}

/// What [`plot_traces`] draws.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceFigure {
    /// Title above the panels.
    pub title: String,
    /// The y-axis label of every panel, top to bottom.
    pub panels: Vec<String>,
    /// The runs: one line each in every panel.
    pub runs: Vec<TraceRun>,
}

/// Image width and panel height, pixels.
const WIDTH: u32 = 1100;
const PANEL_HEIGHT: u32 = 300;

/// Stacked panels sharing the time axis, every run a line of its own colour in each (legend
/// in the title strip), to the PNG at `path`. Returns [`FigureError::Empty`] when there are no
/// panels or no finite time value.
pub fn plot_traces(path: &Path, fig: &TraceFigure) -> Result<(), FigureError> {
    let draw_error = |reason: String| FigureError::Draw {
        path: path.display().to_string(),
        reason,
    };
    let range = |xs: &mut dyn Iterator<Item = f64>| {
        xs.filter(|x| x.is_finite())
            .fold(None, |r: Option<(f64, f64)>, x| {
                Some(r.map_or((x, x), |(a, b)| (a.min(x), b.max(x))))
            })
    };
    let Some((t0, t1)) = range(&mut fig.runs.iter().flat_map(|r| r.t.iter().copied())) else {
        return Err(FigureError::Empty);
    };
    if fig.panels.is_empty() {
        return Err(FigureError::Empty);
    }
    font()?;
    let t1 = if t1 > t0 { t1 } else { t0 + 1.0 };
    let height = 40 + PANEL_HEIGHT * fig.panels.len() as u32;
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(path, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, body) = root.split_vertically(40);
        top.draw(&Text::new(
            fig.title.clone(),
            (14, 10),
            (FONT_FAMILY, 20).into_font(),
        ))?;
        let mut x = WIDTH as i32 - 14;
        for (g, run) in fig.runs.iter().enumerate().rev() {
            x -= 40 + 8 * run.name.chars().count() as i32;
            top.draw(&PathElement::new(
                vec![(x, 20), (x + 24, 20)],
                color(g).stroke_width(3),
            ))?;
            top.draw(&Text::new(
                run.name.clone(),
                (x + 30, 12),
                (FONT_FAMILY, 15).into_font(),
            ))?;
        }
        let areas = body.split_evenly((fig.panels.len(), 1));
        for (p, (label, area)) in fig.panels.iter().zip(&areas).enumerate() {
            let (lo, hi) = range(
                &mut fig
                    .runs
                    .iter()
                    .flat_map(|r| r.values.get(p).into_iter().flatten().copied()),
            )
            .unwrap_or((0.0, 1.0));
            let pad = ((hi - lo) * 0.08).max(hi.abs().max(1e-12) * 0.02);
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(80)
                .build_cartesian_2d(t0..t1, (lo - pad)..(hi + pad))?;
            let mut mesh = chart.configure_mesh();
            mesh.y_desc(label.as_str())
                .label_style((FONT_FAMILY, 12).into_font())
                .axis_desc_style((FONT_FAMILY, 14).into_font())
                .light_line_style(RGBColor(235, 235, 235));
            if p + 1 == fig.panels.len() {
                mesh.x_desc("t, s");
            }
            mesh.draw()?;
            for (g, run) in fig.runs.iter().enumerate() {
                let Some(values) = run.values.get(p) else {
                    continue;
                };
                // One line per stretch of finite samples.
                let mut piece: Vec<(f64, f64)> = Vec::new();
                let c = color(g).mix(0.8).stroke_width(2);
                for (&t, &v) in run.t.iter().zip(values) {
                    if t.is_finite() && v.is_finite() {
                        piece.push((t, v));
                    } else if !piece.is_empty() {
                        chart.draw_series(LineSeries::new(std::mem::take(&mut piece), c))?;
                    }
                }
                if !piece.is_empty() {
                    chart.draw_series(LineSeries::new(piece, c))?;
                }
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

    fn figure() -> TraceFigure {
        let t: Vec<f64> = (0..500).map(|k| k as f64 * 1e-3).collect();
        let runs = ["sns", "qp"]
            .iter()
            .enumerate()
            .map(|(i, name)| TraceRun {
                name: name.to_string(),
                t: t.clone(),
                values: vec![
                    t.iter().map(|t| 1.0 - (i as f64 + 1.0) * t).collect(),
                    t.iter()
                        .map(|t| {
                            if *t > 0.2 && *t < 0.3 {
                                f64::NAN
                            } else {
                                (i as f64 + 1.0) * t * t
                            }
                        })
                        .collect(),
                ],
            })
            .collect();
        TraceFigure {
            title: "allocation".into(),
            panels: vec!["task scale s".into(), "residual".into()],
            runs,
        }
    }

    #[test]
    fn traces_are_drawn_one_colour_per_run_and_gaps_stay_gaps() {
        let dir = std::env::temp_dir().join(format!("cosim-traces-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("traces.png");
        plot_traces(&path, &figure()).unwrap();
        let (w, h, rgb) = decode(&path);
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!((w, h), (WIDTH, 40 + 2 * PANEL_HEIGHT));
        // Pixels of run g's line colour (80 % over white) in columns xs of panel p.
        let count = |g: usize, p: u32, xs: std::ops::Range<u32>| {
            let c = color(g);
            let want = [c.0, c.1, c.2].map(|v| 0.8 * f64::from(v) + 0.2 * 255.0);
            let mut n = 0;
            for y in 40 + p * PANEL_HEIGHT..40 + (p + 1) * PANEL_HEIGHT {
                for x in xs.clone() {
                    let i = 3 * (y * w + x) as usize;
                    if (0..3).all(|k| (f64::from(rgb[i + k]) - want[k]).abs() < 20.0) {
                        n += 1;
                    }
                }
            }
            n
        };
        // The plot area spans about x = 92..1088 for t = 0..0.499 s.
        let at = |t: f64| 92 + (t / 0.499 * 996.0) as u32;
        for g in 0..2 {
            for p in 0..2 {
                assert!(count(g, p, at(0.05)..at(0.15)) > 20, "run {g}, panel {p}");
            }
            assert_eq!(
                count(g, 1, at(0.22)..at(0.28)),
                0,
                "run {g}: the gap is drawn"
            );
        }
    }

    #[test]
    fn nothing_to_draw_is_an_error_not_an_empty_image() {
        let mut f = figure();
        f.panels.clear();
        assert!(matches!(
            plot_traces(Path::new("/nonexistent/x.png"), &f),
            Err(FigureError::Empty)
        ));
        let mut f = figure();
        for r in &mut f.runs {
            r.t.iter_mut().for_each(|t| *t = f64::NAN);
        }
        assert!(matches!(
            plot_traces(Path::new("/nonexistent/x.png"), &f),
            Err(FigureError::Empty)
        ));
    }

    /// Width, height and RGB bytes of a PNG.
    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }
}
