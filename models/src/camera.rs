//! Camera images: decode (RGB8, JPEG, PNG), bilinear resize, per-channel
//! normalisation, planar layout, in one pass over the output pixels.

use std::io::Cursor;

use image::{ImageFormat, ImageReader, Limits};

use crate::error::InputError;
use crate::manifest::CameraSection;

/// Pixel data of one image as it arrived.
#[derive(Debug, Clone, Copy)]
pub enum ImageData<'a> {
    /// Interleaved RGB8, row-major, `height * width * 3` bytes.
    Rgb8 { width: u32, height: u32, data: &'a [u8] },
    /// A JPEG file.
    Jpeg(&'a [u8]),
    /// A PNG file.
    Png(&'a [u8]),
}

/// Preprocessing of one camera, from the manifest.
#[derive(Debug, Clone)]
pub struct CameraPreprocess {
    /// Camera name on the wire.
    pub name: String,
    /// Size clients send.
    pub height: u32,
    pub width: u32,
    out_h: usize,
    out_w: usize,
    /// Folded normalisation: `x_norm = pixel * scale + offset`.
    scale: [f32; 3],
    offset: [f32; 3],
}

impl CameraPreprocess {
    /// From a checked `[[cameras]]` entry.
    pub fn new(cam: &CameraSection) -> Self {
        let scale = std::array::from_fn(|c| 1.0 / (255.0 * cam.std[c]));
        let offset = std::array::from_fn(|c| -cam.mean[c] / cam.std[c]);
        Self {
            name: cam.name.clone(),
            height: cam.height,
            width: cam.width,
            out_h: cam.resize[0] as usize,
            out_w: cam.resize[1] as usize,
            scale,
            offset,
        }
    }

    /// Number of f32 values written per image (3 x H x W after resize).
    pub fn output_len(&self) -> usize {
        3 * self.out_h * self.out_w
    }

    /// `[3, H, W]` after resize.
    pub fn output_shape(&self) -> [usize; 3] {
        [3, self.out_h, self.out_w]
    }

    /// Decodes `image` (which must be `height x width`), resizes and normalises it
    /// into `out` (planar, [`output_len`](Self::output_len) values). `field` names
    /// the image in errors.
    pub fn process(&self, image: ImageData<'_>, field: &str, out: &mut [f32]) -> Result<(), InputError> {
        let decoded;
        let (w, h, rgb): (u32, u32, &[u8]) = match image {
            ImageData::Rgb8 { width, height, data } => {
                self.check_size(width, height, field)?;
                let want = width as usize * height as usize * 3;
                if data.len() != want {
                    return Err(InputError::new(
                        format!("{field}.data"),
                        format!("RGB8 {width}x{height} needs {want} bytes, got {}", data.len()),
                    ));
                }
                (width, height, data)
            }
            ImageData::Jpeg(bytes) => {
                decoded = self.decode(bytes, ImageFormat::Jpeg, field)?;
                (decoded.width(), decoded.height(), decoded.as_raw())
            }
            ImageData::Png(bytes) => {
                decoded = self.decode(bytes, ImageFormat::Png, field)?;
                (decoded.width(), decoded.height(), decoded.as_raw())
            }
        };
        self.resize_normalise(rgb, w as usize, h as usize, out);
        Ok(())
    }

    fn check_size(&self, width: u32, height: u32, field: &str) -> Result<(), InputError> {
        if width != self.width || height != self.height {
            return Err(InputError::new(
                field,
                format!("camera '{}' expects {}x{} (width x height), got {width}x{height}", self.name, self.width, self.height),
            ));
        }
        Ok(())
    }

    fn decode(&self, bytes: &[u8], format: ImageFormat, field: &str) -> Result<image::RgbImage, InputError> {
        let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
        // A hostile file must not make us allocate more than the declared image needs.
        let mut limits = Limits::default();
        limits.max_image_width = Some(self.width);
        limits.max_image_height = Some(self.height);
        limits.max_alloc = Some(self.width as u64 * self.height as u64 * 8 + (1 << 20));
        reader.limits(limits);
        let name = if format == ImageFormat::Jpeg { "JPEG" } else { "PNG" };
        let img = reader.decode().map_err(|e| match e {
            image::ImageError::Limits(_) => {
                InputError::new(field, format!("{name} is larger than camera '{}' ({}x{})", self.name, self.width, self.height))
            }
            other => InputError::new(format!("{field}.data"), format!("not a valid {name}: {other}")),
        })?;
        self.check_size(img.width(), img.height(), field)?;
        Ok(img.into_rgb8())
    }

    /// Bilinear resampling with half-pixel centres and edge clamping, the same as
    /// `torch.nn.functional.interpolate(mode="bilinear", align_corners=False,
    /// antialias=False)`, so an export matches its training-time preprocessing.
    ///
    /// Separable: each source row the output needs is interpolated across once
    /// (into planar scratch rows, reused by the next output row when it needs
    /// the same source row), then each output row blends two of them and
    /// normalises, plane by plane with contiguous writes. The arithmetic is the
    /// per-pixel formula's, in the same order, so the result is identical.
    fn resize_normalise(&self, rgb: &[u8], w: usize, h: usize, out: &mut [f32]) {
        let (oh, ow) = (self.out_h, self.out_w);
        let plane = oh * ow;
        let sy = h as f32 / oh as f32;
        let sx = w as f32 / ow as f32;
        let coord = |o: usize, s: f32, n: usize| {
            let src = ((o as f32 + 0.5) * s - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, src - i0 as f32)
        };
        let xs: Vec<(usize, usize, f32)> = (0..ow).map(|x| coord(x, sx, w)).collect();
        let across = |row: usize, dst: &mut [f32]| {
            let r = &rgb[row * w * 3..(row + 1) * w * 3];
            for (x, &(x0, x1, fx)) in xs.iter().enumerate() {
                for c in 0..3 {
                    dst[c * ow + x] = r[x0 * 3 + c] as f32 * (1.0 - fx) + r[x1 * 3 + c] as f32 * fx;
                }
            }
        };
        // Source rows held by `top` and `bottom` (none yet).
        let (mut top, mut bottom) = (vec![0.0f32; 3 * ow], vec![0.0f32; 3 * ow]);
        let (mut top_row, mut bottom_row) = (usize::MAX, usize::MAX);
        for y in 0..oh {
            let (y0, y1, fy) = coord(y, sy, h);
            if top_row != y0 {
                if bottom_row == y0 {
                    std::mem::swap(&mut top, &mut bottom);
                    std::mem::swap(&mut top_row, &mut bottom_row);
                } else {
                    across(y0, &mut top);
                    top_row = y0;
                }
            }
            if bottom_row != y1 {
                across(y1, &mut bottom);
                bottom_row = y1;
            }
            for c in 0..3 {
                let (t, b) = (&top[c * ow..(c + 1) * ow], &bottom[c * ow..(c + 1) * ow]);
                let dst = &mut out[c * plane + y * ow..c * plane + (y + 1) * ow];
                let (scale, offset) = (self.scale[c], self.offset[c]);
                for ((d, &t), &b) in dst.iter_mut().zip(t).zip(b) {
                    *d = (t * (1.0 - fy) + b * fy) * scale + offset;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(h: u32, w: u32, resize: [u32; 2], mean: [f32; 3], std: [f32; 3]) -> CameraPreprocess {
        CameraPreprocess::new(&CameraSection { name: "cam".into(), height: h, width: w, input: "image".into(), resize, mean, std })
    }

    #[test]
    fn normalises_per_channel_into_planar_layout() {
        // One pixel, no resize: (255, 0, 51) with mean 0.5, std 0.25 for every channel.
        let cam = camera(1, 1, [1, 1], [0.5; 3], [0.25; 3]);
        let mut out = vec![0.0; 3];
        cam.process(ImageData::Rgb8 { width: 1, height: 1, data: &[255, 0, 51] }, "img", &mut out).unwrap();
        let want = [(1.0 - 0.5) / 0.25, (0.0 - 0.5) / 0.25, (0.2 - 0.5) / 0.25];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-5, "{out:?}");
        }
    }

    #[test]
    fn bilinear_downsample_by_two_averages_pixel_pairs() {
        // 1x4 grey ramp 0, 100, 200, 250 -> 1x2: centres at source x = 0.5 and 2.5.
        let cam = camera(1, 4, [1, 2], [0.0; 3], [1.0 / 255.0; 3]);
        let data: Vec<u8> = [0u8, 100, 200, 250].iter().flat_map(|v| [*v; 3]).collect();
        let mut out = vec![0.0; 6];
        cam.process(ImageData::Rgb8 { width: 4, height: 1, data: &data }, "img", &mut out).unwrap();
        assert!((out[0] - 50.0).abs() < 1e-3 && (out[1] - 225.0).abs() < 1e-3, "{out:?}");
    }

    #[test]
    fn bilinear_upsample_clamps_at_the_edges() {
        // 1x2 (0, 200) -> 1x4: source x = -0.25 (clamped 0), 0.25, 0.75, 1.25 (clamped 1).
        let cam = camera(1, 2, [1, 4], [0.0; 3], [1.0 / 255.0; 3]);
        let data: Vec<u8> = [0u8, 200].iter().flat_map(|v| [*v; 3]).collect();
        let mut out = vec![0.0; 12];
        cam.process(ImageData::Rgb8 { width: 2, height: 1, data: &data }, "img", &mut out).unwrap();
        let want = [0.0, 50.0, 150.0, 200.0];
        for (o, w) in out[..4].iter().zip(want) {
            assert!((o - w).abs() < 1e-3, "{out:?}");
        }
    }

    /// torch's bilinear (half-pixel centres, clamped) for one output value,
    /// evaluated pixel by pixel from its definition.
    fn bilinear_at(rgb: &[u8], (w, h): (usize, usize), (ow, oh): (usize, usize), (x, y, c): (usize, usize, usize)) -> f32 {
        let src = |o: usize, s: f32, n: usize| {
            let v = ((o as f32 + 0.5) * s - 0.5).max(0.0);
            let i0 = (v.floor() as usize).min(n - 1);
            (i0, (i0 + 1).min(n - 1), v - i0 as f32)
        };
        let (x0, x1, fx) = src(x, w as f32 / ow as f32, w);
        let (y0, y1, fy) = src(y, h as f32 / oh as f32, h);
        let p = |yy: usize, xx: usize| rgb[(yy * w + xx) * 3 + c] as f32;
        let top = p(y0, x0) * (1.0 - fx) + p(y0, x1) * fx;
        let bottom = p(y1, x0) * (1.0 - fx) + p(y1, x1) * fx;
        top * (1.0 - fy) + bottom * fy
    }

    #[test]
    fn resizing_at_uneven_ratios_matches_the_per_pixel_definition() {
        // 224 -> 192 as `small` does (rows shared between output rows), an
        // uneven shrink and an uneven stretch; the image is pseudo-random.
        for ((w, h), (ow, oh)) in [((224, 224), (192, 192)), ((7, 5), (4, 3)), ((3, 4), (8, 6))] {
            let rgb: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919 + 13) % 251) as u8).collect();
            let cam = camera(h as u32, w as u32, [oh as u32, ow as u32], [0.0; 3], [1.0 / 255.0; 3]);
            let mut out = vec![0.0; cam.output_len()];
            cam.process(ImageData::Rgb8 { width: w as u32, height: h as u32, data: &rgb }, "img", &mut out).unwrap();
            for c in 0..3 {
                for y in 0..oh {
                    for x in 0..ow {
                        let want = bilinear_at(&rgb, (w, h), (ow, oh), (x, y, c));
                        let got = out[c * oh * ow + y * ow + x];
                        assert!((got - want).abs() <= 1e-3, "{w}x{h} -> {ow}x{oh}, channel {c} ({x}, {y}): {got} vs {want}");
                    }
                }
            }
        }
    }

    #[test]
    fn png_and_jpeg_decode_to_the_same_size() {
        let cam = camera(8, 6, [4, 4], [0.5; 3], [0.25; 3]);
        let img = image::RgbImage::from_fn(6, 8, |x, y| image::Rgb([(x * 40) as u8, (y * 30) as u8, 128]));
        let mut raw_out = vec![0.0; cam.output_len()];
        cam.process(ImageData::Rgb8 { width: 6, height: 8, data: img.as_raw() }, "img", &mut raw_out).unwrap();
        for format in [ImageFormat::Png, ImageFormat::Jpeg] {
            let mut bytes = Vec::new();
            img.write_to(&mut Cursor::new(&mut bytes), format).unwrap();
            let data = if format == ImageFormat::Png { ImageData::Png(&bytes) } else { ImageData::Jpeg(&bytes) };
            let mut out = vec![0.0; cam.output_len()];
            cam.process(data, "img", &mut out).unwrap();
            let tol = if format == ImageFormat::Png { 1e-6 } else { 0.6 }; // JPEG is lossy
            let max = out.iter().zip(&raw_out).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(max <= tol, "{format:?}: max diff {max}");
        }
    }

    #[test]
    fn wrong_size_and_bad_bytes_name_the_field() {
        let cam = camera(8, 6, [4, 4], [0.5; 3], [0.25; 3]);
        let mut out = vec![0.0; cam.output_len()];
        let e = cam.process(ImageData::Rgb8 { width: 6, height: 7, data: &[0; 126] }, "images[0]", &mut out).unwrap_err();
        assert_eq!(e.field, "images[0]");
        assert!(e.message.contains("6x8"), "{e}");
        let e = cam.process(ImageData::Rgb8 { width: 6, height: 8, data: &[0; 10] }, "images[0]", &mut out).unwrap_err();
        assert_eq!(e.field, "images[0].data");
        let e = cam.process(ImageData::Jpeg(b"not a jpeg"), "images[0]", &mut out).unwrap_err();
        assert_eq!(e.field, "images[0].data");
        let big = image::RgbImage::new(12, 16);
        let mut bytes = Vec::new();
        big.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png).unwrap();
        let e = cam.process(ImageData::Png(&bytes), "images[0]", &mut out).unwrap_err();
        assert!(e.message.contains("larger") || e.message.contains("expects"), "{e}");
    }
}
