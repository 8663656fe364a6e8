//! The options a synthetic scene is made from, with their defaults and their checks.

use serde::{Deserialize, Serialize};

use super::{photos, SynthError};

/// How the two moving objects move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Motion {
    /// A static scene (the objects are there but do not move; masks are empty).
    None,
    /// About 0.03 world units per frame (≈ 1 px/frame at 192 px width).
    #[default]
    Slow,
    /// About 0.09 world units per frame.
    Fast,
    /// Straight towards the camera (and a little sideways), about 0.09 units per frame.
    Towards,
    /// As slow, but each mover stands still every other 4 frames.
    #[serde(rename = "stop-start")]
    StopStart,
}

/// The left camera's path (the right camera follows it, one baseline to its right).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CameraPath {
    Static,
    /// Lateral translation (≈ 1 world unit over the clip) while turning slightly toward the scene.
    #[default]
    Pan,
    /// Smooth random translation and rotation jitter on a slow lateral drift.
    Handheld,
    /// Forward towards the scene (≈ 1.6 units over the clip) with a little sideways drift.
    Dolly,
    /// An arc around the scene's centre, turning with it (≈ 23° over the clip).
    Orbit,
    /// Nearly static: a camera held still by hand (a few centimetres of drift and jitter).
    Still,
}

/// What the surfaces look like (every object's palette laid out in one kind of pattern).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TextureKind {
    /// Multi-scale noise, checkers and blobs.
    #[default]
    Noise,
    /// Photographs (`photos`, from scikit-image's bundled samples), tiled over the surfaces.
    Photo,
    /// Repetitive square tiles.
    Tiles,
    /// Repetitive bricks.
    Bricks,
    /// Repetitive stripes.
    Stripes,
    /// A two-colour checkerboard.
    Checker,
    /// Smooth, nearly untextured surfaces.
    Weak,
    /// Fine, high-frequency detail.
    Fine,
}

/// Options of [`generate`]. Unknown JSON fields are rejected; missing ones take the defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthOptions {
    pub seed: u64,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    /// Largest CoC radius in pixels over the clip (sets the aperture).
    pub blur_px: f32,
    /// Focal distance (z-depth, world units) at the first and last frame; None: pulled from near
    /// (80 % of the scene's disparity range) to far (20 %).
    pub focus_sweep: Option<(f32, f32)>,
    pub motion: Motion,
    pub camera: CameraPath,
    /// No defocus: the input video is the sharp left view.
    pub sharp: bool,
    /// Frame rate written into video.mp4.
    pub fps: u32,
    /// Sub-samples per pixel side (odd; the middle one is the pixel centre the geometric ground
    /// truth is taken at).
    pub supersample: u32,
    /// Stereo baseline (world units) of the right camera.
    pub baseline: f32,
    /// Horizontal field of view in degrees.
    pub hfov_deg: f32,
    /// Encode video.mp4 (needs ffmpeg); the PNG frames are written either way.
    pub video: bool,
    /// The surfaces' pattern.
    #[serde(skip_serializing_if = "is_default")]
    pub texture: TextureKind,
    /// scikit-image sample images the `photo` texture uses (e.g. "astronaut", "coffee"); empty =
    /// [`photos::DEFAULT`].
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub photos: Vec<String>,
    /// Number of moving objects (None = 2).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub movers: Option<usize>,
    /// Mover speed in world units per frame (None = the motion's own).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mover_speed: Option<f32>,
    /// Mover size factor (None = 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mover_size: Option<f32>,
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            seed: 0,
            frames: 24,
            width: 192,
            height: 108,
            blur_px: 5.0,
            focus_sweep: None,
            motion: Motion::Slow,
            camera: CameraPath::Pan,
            sharp: false,
            fps: 24,
            supersample: 3,
            baseline: 0.1,
            hfov_deg: 60.0,
            video: true,
            texture: TextureKind::Noise,
            photos: vec![],
            movers: None,
            mover_speed: None,
            mover_size: None,
        }
    }
}

impl SynthOptions {
    // `is_multiple_of` is newer than the workspace's rust-version (1.85)
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: String| Err(SynthError::InvalidOption(m));
        if self.frames == 0 || self.frames > 100_000 {
            return bad(format!("frames must be in 1..=100000, got {}", self.frames));
        }
        if !(8..=8192).contains(&self.width) || !(8..=8192).contains(&self.height) {
            return bad(format!("width and height must be in 8..=8192, got {}x{}", self.width, self.height));
        }
        if self.video && (self.width % 2 != 0 || self.height % 2 != 0) {
            return bad(format!("H.264 yuv420p needs an even width and height, got {}x{}", self.width, self.height));
        }
        if !self.blur_px.is_finite() || !(0.0..=200.0).contains(&self.blur_px) {
            return bad(format!("blur_px must be in [0, 200], got {}", self.blur_px));
        }
        if let Some((a, b)) = self.focus_sweep {
            if !(a.is_finite() && b.is_finite() && a > 0.0 && b > 0.0) {
                return bad(format!("focus_sweep distances must be positive, got ({a}, {b})"));
            }
        }
        if self.supersample % 2 == 0 || !(1..=9).contains(&self.supersample) {
            return bad(format!("supersample must be odd, 1..=9, got {}", self.supersample));
        }
        if !self.baseline.is_finite() || self.baseline.abs() > 10.0 {
            return bad(format!("baseline must be in [-10, 10], got {}", self.baseline));
        }
        if !self.hfov_deg.is_finite() || !(1.0..=150.0).contains(&self.hfov_deg) {
            return bad(format!("hfov_deg must be in [1, 150], got {}", self.hfov_deg));
        }
        if self.fps == 0 || self.fps > 1000 {
            return bad(format!("fps must be in 1..=1000, got {}", self.fps));
        }
        if self.movers.is_some_and(|n| n > 8) {
            return bad(format!("movers must be in 0..=8, got {}", self.movers.unwrap_or(0)));
        }
        if let Some(v) = self.mover_speed {
            if !v.is_finite() || !(0.0..=1.0).contains(&v) {
                return bad(format!("mover_speed must be in [0, 1] units per frame, got {v}"));
            }
        }
        if let Some(v) = self.mover_size {
            if !v.is_finite() || !(0.1..=5.0).contains(&v) {
                return bad(format!("mover_size must be in [0.1, 5], got {v}"));
            }
        }
        if let Some(bad_name) = self.photos.iter().find(|n| !photos::AVAILABLE.contains(&n.as_str())) {
            return bad(format!("photo {bad_name:?} is not one of {}", photos::AVAILABLE.join(", ")));
        }
        Ok(())
    }
}
