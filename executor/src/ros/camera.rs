//! A stand-in camera for bring-up on the real hand before ROS cameras are
//! wired: uniform mid-grey frames. It is never chosen silently (the CLI asks
//! for `--camera-placeholder`), and its name is in the recording.

use std::time::Instant;

use crate::driver::{Camera, CameraFrame, DriverError};

/// Uniform grey RGB8 frames at any requested size.
#[derive(Debug, Clone, Default)]
pub struct PlaceholderCamera;

impl Camera for PlaceholderCamera {
    fn capture(&mut self, width: u32, height: u32) -> Result<CameraFrame, DriverError> {
        let bytes = (width as usize).checked_mul(height as usize).and_then(|n| n.checked_mul(3));
        match bytes {
            Some(n) if n > 0 && n <= 64 << 20 => Ok(CameraFrame { timestamp: Instant::now(), width, height, rgb: vec![128; n] }),
            _ => Err(DriverError::InvalidFrameSize { camera: self.name().into(), width, height, reason: "empty or larger than 64 MiB" }),
        }
    }

    fn name(&self) -> &str {
        "placeholder-grey"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_frames_of_the_requested_size() {
        let f = PlaceholderCamera.capture(4, 2).unwrap();
        assert_eq!((f.width, f.height, f.rgb.len()), (4, 2, 24));
        assert_eq!(f.pixel(3, 1), Some([128, 128, 128]));
        assert!(PlaceholderCamera.capture(0, 2).is_err());
    }
}
