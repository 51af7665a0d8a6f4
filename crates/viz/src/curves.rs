//! Line charts: one panel per set (or modality), one line per class — the P_S figure
//! (normalized F1 vs the stale-sample ratio) and F1 vs staleness.

use plotters::prelude::*;

use crate::plot::{PlotError, ensure_font};

/// One line of a panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// `(x, y)` points, drawn in the given order; non-finite points are left out.
    pub points: Vec<(f64, f64)>,
    /// Vertical error bars `(x, y_lo, y_hi)` (e.g. a bootstrap interval) in the line's
    /// colour; non-finite ones are left out.
    pub error_bars: Vec<(f64, f64, f64)>,
}

/// One chart panel.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePanel {
    /// Title above the panel.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// A horizontal reference line (e.g. 1.0 for normalized F1), if any.
    pub reference_y: Option<f64>,
}

/// Colours of successive series (colour-blind friendly: Okabe-Ito).
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
];

fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

fn bounds(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return None;
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    Some((lo - pad, hi + pad))
}

/// The corner of the panel with the fewest points and error-bar ends in its quarter of the
/// axes, where the legend hides the least.
fn legend_corner(panel: &LinePanel, x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let (xm, ym) = ((x.0 + x.1) / 2.0, (y.0 + y.1) / 2.0);
    let mut counts = [0usize; 4]; // upper-left, upper-right, lower-left, lower-right
    let mut add = |px: f64, py: f64| {
        if px.is_finite() && py.is_finite() {
            counts[usize::from(py < ym) * 2 + usize::from(px >= xm)] += 1;
        }
    };
    for s in &panel.series {
        for &(px, py) in &s.points {
            add(px, py);
        }
        for &(bx, lo, hi) in &s.error_bars {
            add(bx, lo);
            add(bx, hi);
        }
    }
    // Ties keep the conventional upper right first.
    let order = [1, 0, 3, 2];
    let best = order.into_iter().min_by_key(|&i| counts[i]).unwrap_or(1);
    match best {
        0 => SeriesLabelPosition::UpperLeft,
        1 => SeriesLabelPosition::UpperRight,
        2 => SeriesLabelPosition::LowerLeft,
        _ => SeriesLabelPosition::LowerRight,
    }
}

/// Draws `panels` side by side into an RGB buffer of `width x height`.
pub fn line_panels_rgb(
    panels: &[LinePanel],
    width: u32,
    height: u32,
) -> Result<Vec<u8>, PlotError> {
    if panels.is_empty() {
        return Err(PlotError::Empty("no panels to draw".into()));
    }
    ensure_font();
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let areas = root.split_evenly((1, panels.len()));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let points = || panel.series.iter().flat_map(|s| s.points.iter());
            let Some(x) = bounds(points().map(|p| p.0)) else {
                return Err(PlotError::Empty(format!(
                    "panel {:?} has no points",
                    panel.title
                )));
            };
            let bars = || {
                panel
                    .series
                    .iter()
                    .flat_map(|s| s.error_bars.iter())
                    .filter(|b| b.0.is_finite() && b.1.is_finite() && b.2.is_finite())
            };
            let y = bounds(
                points()
                    .map(|p| p.1)
                    .chain(bars().flat_map(|b| [b.1, b.2]))
                    .chain(panel.reference_y),
            )
            .unwrap_or((0.0, 1.0));
            // Error-bar caps: 1.2 % of the x range each side.
            let cap = (x.1 - x.0) * 0.012;
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(52)
                .build_cartesian_2d(x.0..x.1, y.0..y.1)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc(panel.x_label.as_str())
                .y_desc(panel.y_label.as_str())
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(draw_err)?;
            if let Some(r) = panel.reference_y {
                chart
                    .draw_series(LineSeries::new([(x.0, r), (x.1, r)], BLACK.mix(0.4)))
                    .map_err(draw_err)?;
            }
            for (i, s) in panel.series.iter().enumerate() {
                let colour = PALETTE[i % PALETTE.len()];
                let pts: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .copied()
                    .filter(|(a, b)| a.is_finite() && b.is_finite())
                    .collect();
                let line = chart
                    .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
                    .map_err(draw_err)?;
                // A series with nothing to show (e.g. a class without objects) stays out of
                // the legend.
                if !pts.is_empty() {
                    line.label(s.name.as_str()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                    });
                }
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                    .map_err(draw_err)?;
                let finite = s
                    .error_bars
                    .iter()
                    .filter(|b| b.0.is_finite() && b.1.is_finite() && b.2.is_finite());
                for &(bx, lo, hi) in finite {
                    let style = colour.stroke_width(1);
                    let lines = [
                        vec![(bx, lo), (bx, hi)],
                        vec![(bx - cap, lo), (bx + cap, lo)],
                        vec![(bx - cap, hi), (bx + cap, hi)],
                    ];
                    chart
                        .draw_series(lines.into_iter().map(|l| PathElement::new(l, style)))
                        .map_err(draw_err)?;
                }
            }
            chart
                .configure_series_labels()
                .position(legend_corner(panel, x, y))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(buf)
}

/// [`line_panels_rgb`] saved as a PNG at `path`, 420 pixels wide per panel.
pub fn save_line_panels(panels: &[LinePanel], path: &std::path::Path) -> Result<(), PlotError> {
    let (w, h) = (420 * panels.len().max(1) as u32, 340);
    let buf = line_panels_rgb(panels, w, h)?;
    crate::plot::save_rgb_png(buf, w, h, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn panel(title: &str) -> LinePanel {
        LinePanel {
            title: title.into(),
            x_label: "P_S".into(),
            y_label: "F1 / F1(P_S = 0)".into(),
            series: vec![
                Series {
                    name: "Car".into(),
                    points: vec![(0.0, 1.0), (0.1, 1.05), (0.5, 1.2)],
                    error_bars: Vec::new(),
                },
                Series {
                    name: "Ped".into(),
                    points: vec![(0.0, 1.0), (0.1, f64::NAN), (0.5, 0.9)],
                    error_bars: Vec::new(),
                },
            ],
            reference_y: Some(1.0),
        }
    }

    #[test]
    fn legend_goes_to_the_emptiest_corner() {
        let pos = |points: Vec<(f64, f64)>, error_bars: Vec<(f64, f64, f64)>| {
            let p = LinePanel {
                series: vec![Series {
                    name: "Car".into(),
                    points,
                    error_bars,
                }],
                ..panel("p")
            };
            // The axes span -0.08..1.08 both ways: the middle is 0.5.
            format!("{:?}", legend_corner(&p, (-0.08, 1.08), (-0.08, 1.08)))
        };
        let l = vec![(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)];
        assert_eq!(pos(l.clone(), vec![]), "UpperLeft");
        assert_eq!(
            pos(vec![(0.0, 1.0), (1.0, 1.0), (0.0, 0.0)], vec![]),
            "LowerRight"
        );
        // A full corner each: the conventional upper right.
        let all = vec![(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)];
        assert_eq!(pos(all, vec![]), "UpperRight");
        // Error-bar ends count too: a bar in the upper left fills it.
        assert_eq!(pos(l, vec![(0.0, 0.9, 1.0)]), "UpperRight");
    }

    #[test]
    fn error_bars_widen_the_axis_and_are_drawn() {
        let plain = panel("p");
        let mut with_bars = plain.clone();
        with_bars.series[0].error_bars = vec![(0.1, 0.5, 1.6), (0.5, f64::NAN, 1.0)];
        let count = |p: &LinePanel| {
            let buf = line_panels_rgb(std::slice::from_ref(p), 420, 340).expect("draw");
            // Pixels in the first series' colour: its line, markers and bars.
            let c = PALETTE[0];
            buf.chunks(3).filter(|px| *px == [c.0, c.1, c.2]).count()
        };
        // One finite bar from 0.5 to 1.6 with its caps: over a hundred pixels more, although
        // the wider axis squeezes the line a little.
        let (without, with) = (count(&plain), count(&with_bars));
        assert!(with > without + 100, "{with} vs {without}");
    }

    #[test]
    fn lines_in_both_colours_are_drawn_and_saved() {
        let buf = line_panels_rgb(&[panel("synchronized"), panel("camera stale")], 840, 340)
            .expect("draw");
        for colour in &PALETTE[..2] {
            let c = [colour.0, colour.1, colour.2];
            assert!(buf.chunks(3).any(|p| p == c), "colour {c:?} drawn");
        }
        // The third colour is not used by two series.
        let c = [PALETTE[2].0, PALETTE[2].1, PALETTE[2].2];
        assert!(!buf.chunks(3).any(|p| p == c));
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("ps.png");
        save_line_panels(&[panel("a")], &path).expect("save");
        assert_eq!(image::open(&path).expect("png").width(), 420);
    }

    #[test]
    fn a_panel_without_points_is_an_error() {
        let empty = LinePanel {
            series: vec![],
            ..panel("empty")
        };
        assert!(matches!(
            line_panels_rgb(&[empty], 400, 300),
            Err(PlotError::Empty(_))
        ));
    }
}
