//! Charts written as PNG with an embedded font (no system font libraries).

use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

/// Errors while drawing or saving a picture.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Drawing failed.
    #[error("drawing failed: {0}")]
    Draw(String),
    /// Saving the PNG failed.
    #[error("cannot write {path}: {source}")]
    Save {
        /// The file.
        path: String,
        /// Why.
        source: image::ImageError,
    },
    /// Nothing to draw.
    #[error("{0}")]
    Empty(String),
}

fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

static FONT: Once = Once::new();

/// Registers the embedded font as plotters' "sans-serif" (once per process).
pub fn ensure_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        // The embedded font is known to be valid; a failure would only lose text labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// One histogram panel.
pub struct HistogramPanel<'a> {
    /// Panel title.
    pub title: &'a str,
    /// X axis label.
    pub x_label: &'a str,
    /// Samples.
    pub samples: &'a [f64],
    /// X range shown (samples outside are counted in the edge bins).
    pub range: (f64, f64),
    /// Number of bins.
    pub bins: usize,
}

/// Normalized density histogram: `(bin centres, densities)`; the densities integrate to 1.
pub fn density(samples: &[f64], range: (f64, f64), bins: usize) -> (Vec<f64>, Vec<f64>) {
    let width = (range.1 - range.0) / bins as f64;
    let mut counts = vec![0usize; bins];
    let mut n = 0usize;
    for &s in samples.iter().filter(|s| s.is_finite()) {
        let i = (((s - range.0) / width).floor() as i64).clamp(0, bins as i64 - 1) as usize;
        counts[i] += 1;
        n += 1;
    }
    let centres = (0..bins)
        .map(|i| range.0 + (i as f64 + 0.5) * width)
        .collect();
    let dens = counts
        .iter()
        .map(|&c| {
            if n == 0 {
                0.0
            } else {
                c as f64 / (n as f64 * width)
            }
        })
        .collect();
    (centres, dens)
}

/// Draws histogram panels side by side into an RGB buffer of `width x height`.
pub fn histograms_rgb(
    panels: &[HistogramPanel<'_>],
    width: u32,
    height: u32,
) -> Result<Vec<u8>, PlotError> {
    ensure_font();
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let areas = root.split_evenly((1, panels.len().max(1)));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let (centres, dens) = density(panel.samples, panel.range, panel.bins);
            let ymax = dens.iter().cloned().fold(0.0f64, f64::max).max(1e-9) * 1.1;
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!("{} (n = {})", panel.title, panel.samples.len()),
                    ("sans-serif", 18),
                )
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(52)
                .build_cartesian_2d(panel.range.0..panel.range.1, 0.0..ymax)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc(panel.x_label)
                .y_desc("density")
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(draw_err)?;
            let half = (panel.range.1 - panel.range.0) / panel.bins as f64 / 2.0;
            chart
                .draw_series(centres.iter().zip(dens.iter()).map(|(&c, &d)| {
                    Rectangle::new(
                        [(c - half, 0.0), (c + half, d)],
                        RGBColor(40, 110, 200).filled(),
                    )
                }))
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(buf)
}

/// Saves an RGB buffer as PNG.
pub fn save_rgb_png(buf: Vec<u8>, width: u32, height: u32, path: &Path) -> Result<(), PlotError> {
    let img = image::RgbImage::from_raw(width, height, buf)
        .ok_or_else(|| PlotError::Draw("buffer size does not match the image size".into()))?;
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| PlotError::Save {
            path: path.display().to_string(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn density_integrates_to_one_and_bins_correctly() {
        let samples = [-0.05, -0.05, -0.15, 0.05, 10.0];
        let (c, d) = density(&samples, (-0.2, 0.1), 3);
        assert_eq!(c.len(), 3);
        let integral: f64 = d.iter().map(|x| x * 0.1).sum();
        assert!((integral - 1.0).abs() < 1e-9);
        // Bins: [-0.2,-0.1): 1, [-0.1,0): 2, [0,0.1]: 2 (0.05 and the clamped 10.0).
        assert!((d[0] - 1.0 / 0.5).abs() < 1e-9);
        assert!((d[1] - 2.0 / 0.5).abs() < 1e-9);
    }

    #[test]
    fn histogram_png_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let s: Vec<f64> = (0..100).map(|i| -0.1 + i as f64 * 0.001).collect();
        let panel = HistogramPanel {
            title: "T_C - T_L",
            x_label: "s",
            samples: &s,
            range: (-0.3, 0.2),
            bins: 50,
        };
        let buf = histograms_rgb(&[panel], 400, 300).unwrap();
        // Bars are drawn: some pixels of the bar colour exist.
        assert!(buf.chunks(3).any(|p| p == [40, 110, 200]));
        let path = dir.path().join("h.png");
        save_rgb_png(buf, 400, 300, &path).unwrap();
        assert!(image::open(&path).unwrap().width() == 400);
    }
}

/// Images side by side on a white canvas, each under its caption (one line of text); images
/// of different heights are top-aligned.
pub fn captioned_row(panels: &[(&str, &image::RgbImage)]) -> Result<image::RgbImage, PlotError> {
    if panels.is_empty() {
        return Err(PlotError::Empty("no images to put side by side".into()));
    }
    ensure_font();
    const CAPTION: u32 = 28;
    const GAP: u32 = 8;
    let width =
        panels.iter().map(|(_, i)| i.width()).sum::<u32>() + GAP * (panels.len() as u32 - 1);
    let height = CAPTION + panels.iter().map(|(_, i)| i.height()).max().unwrap_or(0);
    let mut canvas = image::RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let mut x = 0;
    for (_, img) in panels {
        image::imageops::replace(&mut canvas, *img, x as i64, CAPTION as i64);
        x += img.width() + GAP;
    }
    {
        let root = BitMapBackend::with_buffer(&mut canvas, (width, height)).into_drawing_area();
        let mut x = 0;
        for (caption, img) in panels {
            // About 0.55 em per character: shrink a long caption to its panel's width.
            let chars = caption.chars().count().max(1) as f64;
            let size = ((img.width() as f64 - 12.0) / (0.55 * chars)).clamp(9.0, 18.0);
            root.draw(&Text::new(
                caption.to_string(),
                (x as i32 + 6, 5),
                ("sans-serif", size).into_font().color(&BLACK),
            ))
            .map_err(draw_err)?;
            x += img.width() + GAP;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(canvas)
}

#[cfg(test)]
mod row_tests {
    use super::*;

    #[test]
    fn captioned_row_places_each_image_under_its_caption() {
        let a = image::RgbImage::from_pixel(40, 30, image::Rgb([255, 0, 0]));
        let b = image::RgbImage::from_pixel(50, 20, image::Rgb([0, 0, 255]));
        let row = captioned_row(&[("on-time", &a), ("capture", &b)]).expect("row");
        assert_eq!((row.width(), row.height()), (40 + 8 + 50, 28 + 30));
        assert_eq!(row.get_pixel(10, 28 + 15).0, [255, 0, 0]);
        assert_eq!(row.get_pixel(48 + 10, 28 + 10).0, [0, 0, 255]);
        // Below the shorter image and in the gap: the white canvas.
        assert_eq!(row.get_pixel(48 + 10, 28 + 25).0, [255, 255, 255]);
        assert_eq!(row.get_pixel(44, 40).0, [255, 255, 255]);
        // The captions left ink in the strip above.
        let ink = (0..row.width())
            .flat_map(|x| (0..28).map(move |y| (x, y)))
            .filter(|&(x, y)| row.get_pixel(x, y).0 != [255, 255, 255])
            .count();
        assert!(ink > 50, "{ink} caption pixels");
        assert!(captioned_row(&[]).is_err());
    }
}
