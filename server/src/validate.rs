//! Wire-level checks of every input field, before any compute. A violation
//! becomes INVALID_ARGUMENT naming the field (see [`crate::status`]); the
//! numeric preprocessing in `tacsushi-model` repeats none of this.

use tacsushi_model::{ImageData, InputError, ModelPackage};
use tacsushi_proto::v1::{Image, ImageEncoding};

use crate::status;

/// Largest encoded (JPEG/PNG) image accepted, relative to the raw RGB8 size.
/// Encoded images are smaller than raw in practice; this bounds abuse.
const ENCODED_SLACK: usize = 2;
const ENCODED_MIN_LIMIT: usize = 256 * 1024;

/// Checks `values` has `want` finite entries.
pub fn finite_vector(field: &str, values: &[f32], want: usize, what: &str) -> Result<(), InputError> {
    if values.len() != want {
        return Err(InputError::new(field, format!("expected {want} values ({what}), got {}", values.len())));
    }
    finite(field, values)
}

/// Checks every value is finite.
pub fn finite(field: &str, values: &[f32]) -> Result<(), InputError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(InputError::new(format!("{field}[{i}]"), format!("{} is not a finite number", values[i]))),
        None => Ok(()),
    }
}

/// Checks a flat tactile field of 1..=window samples; returns the sample count.
pub fn tactile_samples(field: &str, values: &[f32], channels: usize, window: usize) -> Result<usize, InputError> {
    if values.is_empty() || !values.len().is_multiple_of(channels) || values.len() / channels > window {
        return Err(InputError::new(
            field,
            format!(
                "expected 1..={window} samples of {channels} channels (a multiple of {channels}, at most {}), got {} values",
                channels * window,
                values.len()
            ),
        ));
    }
    finite(field, values)?;
    Ok(values.len() / channels)
}

/// Checks the instruction's size (the tokenizer re-checks it is non-empty).
pub fn instruction(field: &str, text: &str, max_bytes: usize) -> Result<(), InputError> {
    if text.trim().is_empty() {
        return Err(InputError::new(field, "instruction is empty"));
    }
    if text.len() > max_bytes {
        return Err(InputError::new(field, format!("instruction is {} bytes, at most {max_bytes} allowed", text.len())));
    }
    Ok(())
}

/// The wire images in the package's camera order, and for each the index it
/// had on the wire (clients may send cameras in any order).
pub struct CameraImages<'a> {
    pub images: Vec<ImageData<'a>>,
    pub wire_index: Vec<usize>,
}

impl CameraImages<'_> {
    /// Renames a preprocessing error about `images[slot]` (the package's
    /// camera order) to the wire index the client sent that image at.
    pub fn wire_field(&self, e: InputError) -> InputError {
        let Some(rest) = e.field.strip_prefix("images[") else { return e };
        let Some((slot, tail)) = rest.split_once(']') else { return e };
        match slot.parse::<usize>().ok().and_then(|s| self.wire_index.get(s)) {
            Some(wire) => InputError { field: format!("images[{wire}]{tail}"), message: e.message },
            None => e,
        }
    }
}

/// Maps the wire images onto the package's cameras, in manifest order.
/// `prefix` is the path of the repeated field, e.g. `observation.images`.
pub fn images<'a>(prefix: &str, images: &'a [Image], package: &ModelPackage) -> Result<CameraImages<'a>, InputError> {
    let cameras = package.cameras();
    if images.len() != cameras.len() {
        let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
        return Err(InputError::new(
            prefix,
            format!("expected {} image(s), one per camera ({}), got {}", cameras.len(), names.join(", "), images.len()),
        ));
    }
    let mut slots: Vec<Option<(usize, ImageData<'a>)>> = vec![None; cameras.len()];
    for (i, img) in images.iter().enumerate() {
        let field = format!("{prefix}[{i}]");
        let Some(slot) = cameras.iter().position(|c| c.name == img.camera) else {
            let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
            return Err(InputError::new(
                format!("{field}.camera"),
                format!("unknown camera '{}', expected one of: {}", status::echo(&img.camera), names.join(", ")),
            ));
        };
        if slots[slot].is_some() {
            return Err(InputError::new(format!("{field}.camera"), format!("camera '{}' sent twice", status::echo(&img.camera))));
        }
        let cam = &cameras[slot];
        let raw_len = cam.width as usize * cam.height as usize * 3;
        let data = match ImageEncoding::try_from(img.encoding) {
            Ok(ImageEncoding::Rgb8) => {
                declared_size(&field, img, cam, true)?;
                ImageData::Rgb8 { width: img.width, height: img.height, data: &img.data }
            }
            Ok(enc @ (ImageEncoding::Jpeg | ImageEncoding::Png)) => {
                // Optional for encoded images; when given, they must be the
                // camera's size (the decoder checks the file against it too).
                declared_size(&field, img, cam, false)?;
                let limit = (raw_len * ENCODED_SLACK).max(ENCODED_MIN_LIMIT);
                if img.data.len() > limit {
                    return Err(InputError::new(
                        format!("{field}.data"),
                        format!("{} bytes is over the {limit}-byte limit for camera '{}'", img.data.len(), cam.name),
                    ));
                }
                if enc == ImageEncoding::Jpeg { ImageData::Jpeg(&img.data) } else { ImageData::Png(&img.data) }
            }
            _ => {
                return Err(InputError::new(
                    format!("{field}.encoding"),
                    format!("expected IMAGE_ENCODING_RGB8, _JPEG or _PNG, got {}", img.encoding),
                ));
            }
        };
        slots[slot] = Some((i, data));
    }
    // Every slot is filled: as many images as cameras, none twice.
    let (wire_index, images) = slots.into_iter().flatten().unzip();
    Ok(CameraImages { images, wire_index })
}

/// Checks `img.width` and `img.height` against the camera, naming the one at
/// fault. `required`: zero is an error (RGB8); otherwise zero means "not given".
fn declared_size(field: &str, img: &Image, cam: &tacsushi_model::camera::CameraPreprocess, required: bool) -> Result<(), InputError> {
    for (name, got, want) in [("width", img.width, cam.width), ("height", img.height, cam.height)] {
        if got != want && (required || got != 0) {
            return Err(InputError::new(
                format!("{field}.{name}"),
                format!("camera '{}' expects {}x{} (width x height), got {}x{}", cam.name, cam.width, cam.height, img.width, img.height),
            ));
        }
    }
    Ok(())
}

/// Prefixes an error's field with `prefix.` (for errors raised on a sub-message).
pub fn within(prefix: &str, e: InputError) -> InputError {
    InputError { field: format!("{prefix}.{}", e.field), message: e.message }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preprocessing_errors_name_the_wire_index_of_the_image() {
        // Cameras [front, wrist]; the client sent [wrist, front].
        let sent = CameraImages { images: Vec::new(), wire_index: vec![1, 0] };
        let cases = [
            ("images[0].data", "images[1].data"),
            ("images[1]", "images[0]"),
            ("images[7].data", "images[7].data"),
            ("tactile", "tactile"),
            ("images[x]", "images[x]"),
        ];
        for (model_field, want) in cases {
            let e = sent.wire_field(InputError::new(model_field, "m"));
            assert_eq!(e.field, want, "{model_field}");
            assert_eq!(e.message, "m");
        }
    }
}
