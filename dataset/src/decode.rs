//! Image decoding as the policy server does it, for training code.
//!
//! The server decodes a camera frame with the `image` crate (`models/src/camera.rs`:
//! `ImageReader::with_format(..).decode()`, then `into_rgb8`). A trainer that decodes the
//! same JPEG with another library (Pillow's libjpeg-turbo) gets pixels that differ by a
//! level here and there, which a trained model turns into 1e-4 rad of train/serve skew.
//! `tacsushi-image-decode` runs this function over a pipe so that training sees the
//! server's pixels exactly; both sides use the workspace's one `image` version.

use std::io::{self, Cursor, Read, Write};

use image::{ImageFormat, ImageReader, RgbImage};

/// Largest encoded frame the pipe accepts (bytes).
pub const MAX_ENCODED_BYTES: u32 = 64 << 20;

/// JPEG or PNG (by its signature) to RGB8, the way the server decodes it.
pub fn decode_rgb8(bytes: &[u8]) -> Result<RgbImage, image::ImageError> {
    let format = if bytes.starts_with(b"\x89PNG") { ImageFormat::Png } else { ImageFormat::Jpeg };
    Ok(ImageReader::with_format(Cursor::new(bytes), format).decode()?.into_rgb8())
}

/// Serves requests on `input` until it ends: each is a little-endian `u32` length and
/// that many encoded bytes; each answer is `u32` width, `u32` height and `width x height
/// x 3` bytes of RGB, row-major. An undecodable frame answers width = height = 0, then a
/// `u32` length and the error text, and the stream goes on.
pub fn serve(mut input: impl Read, mut output: impl Write) -> io::Result<u64> {
    let mut served = 0;
    let mut len = [0u8; 4];
    let mut buf = Vec::new();
    loop {
        match input.read_exact(&mut len) {
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(served),
            other => other?,
        }
        let n = u32::from_le_bytes(len);
        if n > MAX_ENCODED_BYTES {
            return Err(io::Error::new(io::ErrorKind::InvalidData, format!("a frame of {n} bytes (at most {MAX_ENCODED_BYTES})")));
        }
        buf.resize(n as usize, 0);
        input.read_exact(&mut buf)?;
        match decode_rgb8(&buf) {
            Ok(img) => {
                output.write_all(&img.width().to_le_bytes())?;
                output.write_all(&img.height().to_le_bytes())?;
                output.write_all(img.as_raw())?;
            }
            Err(e) => {
                let text = e.to_string();
                output.write_all(&[0u8; 8])?;
                output.write_all(&(text.len() as u32).to_le_bytes())?;
                output.write_all(text.as_bytes())?;
            }
        }
        output.flush()?;
        served += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(bytes: &[u8]) -> Vec<u8> {
        let mut v = (bytes.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(bytes);
        v
    }

    #[test]
    fn answers_each_frame_in_order_and_survives_a_bad_one() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 80, 7]));
        let mut png = Vec::new();
        img.write_to(&mut Cursor::new(&mut png), ImageFormat::Png).unwrap();
        let mut input = frame(&png);
        input.extend(frame(b"not an image"));
        input.extend(frame(&png));
        let mut out = Vec::new();
        assert_eq!(serve(&input[..], &mut out).unwrap(), 3);
        let mut at = 0;
        let u32_at = |at: &mut usize| {
            let v = u32::from_le_bytes(out[*at..*at + 4].try_into().unwrap());
            *at += 4;
            v
        };
        assert_eq!((u32_at(&mut at), u32_at(&mut at)), (5, 3));
        assert_eq!(&out[at..at + 45], img.as_raw().as_slice());
        at += 45;
        assert_eq!((u32_at(&mut at), u32_at(&mut at)), (0, 0));
        let n = u32_at(&mut at) as usize;
        assert!(!String::from_utf8_lossy(&out[at..at + n]).is_empty());
        at += n;
        assert_eq!((u32_at(&mut at), u32_at(&mut at)), (5, 3));
        assert_eq!(out.len(), at + 45);
    }
}
