//! Camera images: JPEG decode to a normalized `[3, H, W]` float array.

use crate::config::Normalization;

/// A normalized RGB image, channel-major `[3, height, width]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageArray {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// `(x / 255 - mean[c]) / std[c]`, channel-major.
    pub data: Vec<f32>,
}

impl ImageArray {
    /// The value of channel `c` at pixel `(col, row)`.
    pub fn at(&self, c: usize, row: u32, col: u32) -> f32 {
        let (w, h) = (self.width as usize, self.height as usize);
        self.data[c * w * h + row as usize * w + col as usize]
    }
}

/// Decodes JPEG bytes and normalizes them. Fails with the decoder's message when the bytes are
/// not a JPEG.
pub fn decode_jpeg(jpeg: &[u8], norm: &Normalization) -> Result<ImageArray, String> {
    decode_jpeg_resized(jpeg, norm, None)
}

/// [`decode_jpeg`], resampled (bilinear) to `size = (width, height)` where given and
/// different from the JPEG's own size.
pub fn decode_jpeg_resized(
    jpeg: &[u8],
    norm: &Normalization,
    size: Option<(u32, u32)>,
) -> Result<ImageArray, String> {
    let mut img = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .map_err(|e| format!("JPEG decode failed: {e}"))?
        .into_rgb8();
    if let Some((w, h)) = size
        && img.dimensions() != (w, h)
    {
        img = image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle);
    }
    let (width, height) = img.dimensions();
    let plane = width as usize * height as usize;
    let mut data = vec![0.0f32; 3 * plane];
    // One lookup table per channel: 256 values, so the per-pixel work is a load.
    let lut: [[f32; 256]; 3] = std::array::from_fn(|c| {
        std::array::from_fn(|x| (x as f32 / 255.0 - norm.mean[c]) / norm.std[c])
    });
    let (r, rest) = data.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
        r[i] = lut[0][px[0] as usize];
        g[i] = lut[1][px[1] as usize];
        b[i] = lut[2][px[2] as usize];
    }
    Ok(ImageArray {
        width,
        height,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_and_normalizes_channel_major() {
        let mut rgb = image::RgbImage::new(16, 8);
        for (x, _, p) in rgb.enumerate_pixels_mut() {
            *p = image::Rgb([if x < 8 { 0 } else { 255 }, 128, 64]);
        }
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 100)
            .encode_image(&rgb)
            .unwrap();
        let norm = Normalization::default();
        let a = decode_jpeg(&jpeg, &norm).unwrap();
        assert_eq!((a.width, a.height, a.data.len()), (16, 8, 3 * 16 * 8));
        let expect = |c: usize, x: f32| (x / 255.0 - norm.mean[c]) / norm.std[c];
        assert!((a.at(0, 4, 2) - expect(0, 0.0)).abs() < 0.05);
        assert!((a.at(0, 4, 13) - expect(0, 255.0)).abs() < 0.05);
        assert!((a.at(1, 4, 13) - expect(1, 128.0)).abs() < 0.05);
        assert!((a.at(2, 0, 0) - expect(2, 64.0)).abs() < 0.05);
        assert!(decode_jpeg(&[0xFF, 0xD8, 1, 2, 3], &norm).is_err());
    }
}
