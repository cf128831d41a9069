//! Heatmaps drawn over images, for people to look at (`predict --overlay`, `eval --worst`).

use image::{Rgb, RgbImage};

/// `heat` (row-major, the image's size, values in [0, 1]) blended over `img` in `colour`
/// with alpha = heat · 0.6.
pub fn blend(img: &RgbImage, heat: &[f32], colour: [u8; 3]) -> RgbImage {
    let mut out = img.clone();
    for (px, &v) in out.pixels_mut().zip(heat) {
        let a = v.clamp(0.0, 1.0) * 0.6;
        let Rgb(c) = *px;
        let mix = |c: u8, t: u8| ((1.0 - a) * c as f32 + a * t as f32).round() as u8;
        *px = Rgb([
            mix(c[0], colour[0]),
            mix(c[1], colour[1]),
            mix(c[2], colour[2]),
        ]);
    }
    out
}

/// Pictures side by side, left to right (heights must match).
pub fn side_by_side(images: &[RgbImage]) -> RgbImage {
    let w = images.iter().map(|i| i.width()).sum();
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbImage::new(w, h);
    let mut x = 0;
    for img in images {
        image::imageops::replace(&mut out, img, x, 0);
        x += i64::from(img.width());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blend_keeps_cold_pixels_and_tints_hot_ones() {
        let img = RgbImage::from_pixel(2, 1, Rgb([100, 100, 100]));
        let out = blend(&img, &[0.0, 1.0], [255, 0, 0]);
        assert_eq!(out.get_pixel(0, 0).0, [100, 100, 100]);
        assert_eq!(out.get_pixel(1, 0).0, [193, 40, 40]);
        assert_eq!(side_by_side(&[img.clone(), out]).dimensions(), (4, 1));
    }
}
