//! Synthetic defocused dynamic scenes with ground truth — the measuring stick.
//!
//! A scene (textured ground plane, back wall, boxes, spheres, cylinders from the OBJ meshes in
//! `examples/meshes/`, two of them moving rigidly) is ray cast with antialiasing from a left camera
//! following a path with real parallax and from a right camera one stereo baseline to its right.
//! The left view is defocused with an occlusion-aware layered gather renderer (paper eqs. 4–6) with
//! a fixed aperture and a focal distance pulled along the scene's depth over the clip, as the
//! paper's dataset is made. Layout of the output folder (a contract other tools rely on):
//!
//! ```text
//! video.mp4                 defocused left view, H.264 yuv420p crf 12 (the input)
//! frames/000000.png …       the same frames as PNG
//! transforms.json           left (training) cameras, nerfstudio convention; file_path = frames/000000.png
//! test_cameras.json         right cameras; file_path = 000000.png (the name a render of it should have)
//! gt/left_sharp/, gt/right_sharp/   sharp views (PNG)
//! gt/depth/000000.npy       float32 H×W z-depth of the left view
//! gt/flow_fwd/000000.npy    float32 H×W×2 (dx, dy) pixels, frame i → i+1 (none for the last frame)
//! gt/flow_bwd/000001.npy    frame i → i−1 (none for the first frame)
//! gt/masks_left/, gt/masks_right/   PNG, 255 = pixel shows a moving object
//! scene.json                every parameter (options, objects, cameras, aperture, focus per frame)
//! ```
//!
//! Everything is a pure function of [`SynthOptions`]: the same options give byte-identical files
//! (except `video.mp4`, which is as deterministic as the ffmpeg build).

pub mod defocus;
pub mod mesh;
pub mod output;
pub mod photos;
pub mod raster;
pub mod rng;
pub mod scene;
pub mod texture;

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::{Mat4, Vec3};
use ndarray::{Array2, Array3};
use serde::{Deserialize, Serialize};
use serde_json::json;

use raster::{LayerSpec, ViewRender, SKY};
use scene::{Intrinsics, PathParams, Scene};

/// Version of the generator: bumped whenever the same options would give different files.
pub const SYNTH_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("invalid synth option: {0}")]
    InvalidOption(String),
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot write image {}: {source}", path.display())]
    Image { path: PathBuf, source: image::ImageError },
    #[error("cannot write {}: {msg}", path.display())]
    Npy { path: PathBuf, msg: String },
    #[error("mesh {name}: {msg}")]
    Mesh { name: String, msg: String },
    #[error("JSON: {0}")]
    Json(String),
    #[error("{}: {msg}", path.display())]
    Output { path: PathBuf, msg: String },
    #[error("ffmpeg not found: {0}")]
    FfmpegNotFound(String),
    #[error("ffmpeg: {0}")]
    Ffmpeg(String),
    #[error("photo textures: {0}")]
    Photos(String),
}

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

/// What [`generate`] reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SynthSummary {
    pub out: PathBuf,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    /// Wall-clock seconds for the whole generation (video included).
    pub seconds: f64,
    /// PSNR (dB, 8-bit images) of each defocused input frame against the sharp left frame
    /// (infinite where identical, serialised as null).
    pub psnr_defocused_vs_sharp: Vec<f64>,
    pub mean_psnr_defocused_vs_sharp: f64,
    /// The CoC radius range (px) over the clip.
    pub max_coc_px: f32,
    pub video: Option<PathBuf>,
}

/// Everything derived from the options before rendering: the scene, cameras, optics.
#[derive(Debug, Clone)]
pub struct Setup {
    pub options: SynthOptions,
    pub scene: Scene,
    pub path: Option<PathParams>,
    pub intrinsics: Intrinsics,
    pub left_c2w: Vec<Mat4>,
    pub right_c2w: Vec<Mat4>,
    /// (nearest, farthest) z-depth seen by the left camera over the clip.
    pub depth_range: (f32, f32),
    /// Aperture radius a of eq. 4 (world units); 0 when sharp.
    pub aperture: f32,
    /// Focal distance z_f per frame.
    pub focus: Vec<f32>,
    pub layers: LayerSpec,
    /// Depth the sky is placed at (rays that hit nothing).
    pub sky_depth: f32,
}

/// One rendered frame.
pub struct FrameRender {
    pub left: ViewRender,
    pub right: ViewRender,
    /// The defocused left view (equal to `left.color` when sharp).
    pub defocused: Vec<Vec3>,
}

fn tau(i: usize, n: usize) -> f32 {
    if n <= 1 {
        0.0
    } else {
        i as f32 / (n - 1) as f32
    }
}

/// The scene and cameras for the options (the random scene of the seed).
pub fn setup(opts: &SynthOptions) -> Result<Setup, SynthError> {
    opts.validate()?;
    let photos = match opts.texture {
        TextureKind::Photo if opts.photos.is_empty() => photos::load(&photos::DEFAULT)?,
        TextureKind::Photo => photos::load(&opts.photos)?,
        _ => vec![],
    };
    let scene = scene::build_scene(opts, photos);
    let path = PathParams::random(opts.camera, opts.seed);
    let c2w: Vec<Mat4> = (0..opts.frames).map(|i| path.c2w(tau(i, opts.frames))).collect();
    setup_with(opts, scene, Some(path), c2w)
}

/// The setup for a given scene and left camera path (one camera-to-world per frame) — for tests and
/// hand-built scenes.
pub fn setup_with(
    opts: &SynthOptions,
    scene: Scene,
    path: Option<PathParams>,
    left_c2w: Vec<Mat4>,
) -> Result<Setup, SynthError> {
    opts.validate()?;
    if left_c2w.len() != opts.frames {
        return Err(SynthError::InvalidOption(format!(
            "{} camera poses given for {} frames",
            left_c2w.len(),
            opts.frames
        )));
    }
    if scene.objects.len() >= SKY as usize {
        return Err(SynthError::InvalidOption("too many objects".into()));
    }
    let intrinsics = Intrinsics::from_hfov(opts.width, opts.height, opts.hfov_deg);
    let right_c2w: Vec<Mat4> =
        left_c2w.iter().map(|m| *m * Mat4::from_translation(Vec3::new(opts.baseline, 0.0, 0.0))).collect();

    // Depth range over the clip from a quick low-resolution pass (centre rays only).
    let sky_depth = 1000.0;
    let mut lo = f32::INFINITY;
    let mut hi = 0.0f32;
    let small = Intrinsics {
        width: (opts.width / 4).max(8),
        height: (opts.height / 4).max(8),
        ..Intrinsics::from_hfov((opts.width / 4).max(8), (opts.height / 4).max(8), opts.hfov_deg)
    };
    let small = Intrinsics { fy: small.fx * intrinsics.fy / intrinsics.fx, ..small };
    let mut any_sky = false;
    for (i, c2w) in left_c2w.iter().enumerate() {
        let inst = scene.instance(i as f32)?;
        let v = raster::render_view(&inst, &small, *c2w, 1, None, sky_depth);
        for c in &v.center {
            if c.object == SKY {
                any_sky = true;
            } else if c.depth.is_finite() {
                lo = lo.min(c.depth);
                hi = hi.max(c.depth);
            }
        }
    }
    if !lo.is_finite() {
        // nothing but sky
        lo = sky_depth;
        hi = sky_depth;
    }
    if any_sky {
        hi = hi.max(sky_depth.min(hi * 4.0));
    }
    let (z_near, z_far) = (lo * 0.97, hi * 1.03);
    let (d_max, d_min) = (1.0 / z_near, 1.0 / z_far);
    let span = d_max - d_min;

    let (d0, d1) = match opts.focus_sweep {
        Some((a, b)) => (1.0 / a, 1.0 / b),
        None => (d_min + 0.8 * span, d_min + 0.2 * span),
    };
    let focus: Vec<f32> = (0..opts.frames)
        .map(|i| {
            let t = tau(i, opts.frames);
            let e = t * t * (3.0 - 2.0 * t);
            1.0 / (d0 + (d1 - d0) * e)
        })
        .collect();
    // The largest |d − d_f| over the clip is reached at an end of the sweep and of the range.
    let max_dd = [d0, d1].iter().map(|&df| (d_max - df).abs().max((d_min - df).abs())).fold(0.0f32, f32::max);
    let aperture = if opts.sharp || max_dd <= 0.0 { 0.0 } else { opts.blur_px / (intrinsics.fx * max_dd) };
    let coc_span = aperture * intrinsics.fx * span;
    let count = ((coc_span / 0.5).ceil() as usize).clamp(1, raster::MAX_LAYERS);
    let layers = LayerSpec { disp_min: d_min, disp_max: d_max, count };
    Ok(Setup {
        options: opts.clone(),
        scene,
        path,
        intrinsics,
        left_c2w,
        right_c2w,
        depth_range: (z_near, z_far),
        aperture,
        focus,
        layers,
        sky_depth,
    })
}

impl Setup {
    /// Largest CoC radius (px) over the clip.
    pub fn max_coc_px(&self) -> f32 {
        let (d_max, d_min) = (1.0 / self.depth_range.0, 1.0 / self.depth_range.1);
        self.focus
            .iter()
            .map(|z| {
                let df = 1.0 / z;
                self.aperture * self.intrinsics.fx * (d_max - df).abs().max((d_min - df).abs())
            })
            .fold(0.0, f32::max)
    }

    /// Renders frame i: left (with its layer stack when defocused), right, and the defocused left.
    pub fn render_frame(&self, i: usize) -> Result<FrameRender, SynthError> {
        let (Some(&lc2w), Some(&rc2w), Some(&zf)) = (self.left_c2w.get(i), self.right_c2w.get(i), self.focus.get(i))
        else {
            return Err(SynthError::InvalidOption(format!("frame {i} of {}", self.options.frames)));
        };
        let inst = self.scene.instance(i as f32)?;
        let ss = self.options.supersample;
        let blur = self.aperture > 0.0;
        let left = raster::render_view(
            &inst,
            &self.intrinsics,
            lc2w,
            ss,
            if blur { Some(&self.layers) } else { None },
            self.sky_depth,
        );
        let right = raster::render_view(&inst, &self.intrinsics, rc2w, ss, None, self.sky_depth);
        let defocused = match &left.layers {
            Some(stack) => {
                let radii = defocus::layer_radii(stack, self.aperture, self.intrinsics.fx, 1.0 / zf);
                defocus::layered_defocus(stack, left.width, left.height, &radii)
            }
            None => left.color.clone(),
        };
        Ok(FrameRender { left, right, defocused })
    }

    /// Ground-truth optical flow of a view of frame `from` to frame `to` (H×W×2, pixels): each
    /// pixel's surface point moved with its object to time `to` and projected with the camera of
    /// frame `to` (`left` picks the camera path). NaN where the point is behind that camera.
    pub fn flow(&self, view: &ViewRender, to: usize, left: bool) -> Result<Array3<f32>, SynthError> {
        let cams = if left { &self.left_c2w } else { &self.right_c2w };
        let c2w = cams
            .get(to)
            .ok_or_else(|| SynthError::InvalidOption(format!("flow to frame {to} of {}", cams.len())))?;
        let w2c = c2w.inverse();
        let xf: Vec<Mat4> = self.scene.objects.iter().map(|o| o.transform(to as f32)).collect();
        let (w, h) = (view.width, view.height);
        let mut out = Array3::<f32>::zeros((h, w, 2));
        for y in 0..h {
            for x in 0..w {
                let c = &view.center[y * w + x];
                let pw = match xf.get(c.object as usize) {
                    Some(m) => m.transform_point3(c.local),
                    None => c.local, // the sky (world frame, static)
                };
                let (fx, fy) = match self.intrinsics.project(w2c.transform_point3(pw)) {
                    Some((u, v, _)) => (u - (x as f32 + 0.5), v - (y as f32 + 0.5)),
                    None => (f32::NAN, f32::NAN),
                };
                out[[y, x, 0]] = fx;
                out[[y, x, 1]] = fy;
            }
        }
        Ok(out)
    }

    /// Motion mask of a view: 255 where the centre ray hits a moving object.
    pub fn mask(&self, view: &ViewRender) -> Vec<u8> {
        view.center
            .iter()
            .map(|c| {
                let moving = self.scene.objects.get(c.object as usize).map(|o| o.is_moving()).unwrap_or(false);
                if moving {
                    255
                } else {
                    0
                }
            })
            .collect()
    }

    /// z-depth of a view (H×W).
    pub fn depth(&self, view: &ViewRender) -> Array2<f32> {
        Array2::from_shape_fn((view.height, view.width), |(y, x)| view.center[y * view.width + x].depth)
    }

    /// scene.json: every parameter.
    pub fn scene_json(&self, psnr: &[f64]) -> serde_json::Value {
        let mean = mean_finite(psnr);
        json!({
            "format": "d2rf-synth",
            "version": SYNTH_VERSION,
            "options": self.options,
            "intrinsics": self.intrinsics,
            "baseline": self.options.baseline,
            "depth_range": [self.depth_range.0, self.depth_range.1],
            "sky_depth": self.sky_depth,
            "aperture": self.aperture,
            "focal_px": self.intrinsics.fx,
            "coc": "gamma = aperture * focal_px * |1/z - 1/z_f| (pixels, paper eq. 4)",
            "max_coc_px": self.max_coc_px(),
            "focus_distance": self.focus,
            "layers": self.layers,
            "camera_path": self.path,
            "scene": self.scene,
            "stats": {
                "psnr_defocused_vs_sharp": psnr.iter().map(|p| if p.is_finite() { json!(p) } else { json!("inf") }).collect::<Vec<_>>(),
                "mean_psnr_defocused_vs_sharp": if mean.is_finite() { json!(mean) } else { json!("inf") },
            },
        })
    }
}

fn mean_finite(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.iter().sum::<f64>() / v.len() as f64
}

const OUTPUTS: [&str; 6] = ["video.mp4", "frames", "gt", "transforms.json", "test_cameras.json", "scene.json"];

/// Makes `out` ready: creates it, or clears the files of an earlier synth run there. Refuses to
/// touch a folder that holds files of these names but is not a synth output.
fn prepare_out(out: &Path) -> Result<(), SynthError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SynthError::Io { path, source }
    };
    if out.exists() {
        if !out.is_dir() {
            return Err(SynthError::Output { path: out.into(), msg: "exists and is not a directory".into() });
        }
        let present: Vec<&str> = OUTPUTS.iter().copied().filter(|n| out.join(n).exists()).collect();
        if !present.is_empty() {
            let scene = out.join("scene.json");
            let ours = std::fs::read_to_string(&scene)
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .map(|v| v.get("format").and_then(|f| f.as_str()) == Some("d2rf-synth"))
                .unwrap_or(false);
            if !ours {
                return Err(SynthError::Output {
                    path: out.into(),
                    msg: format!(
                        "holds {} but no d2rf synth scene.json; refusing to overwrite (choose an empty folder)",
                        present.join(", ")
                    ),
                });
            }
            for n in present {
                let p = out.join(n);
                if p.is_dir() {
                    std::fs::remove_dir_all(&p).map_err(io(&p))?;
                } else {
                    std::fs::remove_file(&p).map_err(io(&p))?;
                }
            }
        }
    }
    for d in ["frames", "gt/left_sharp", "gt/right_sharp", "gt/depth", "gt/flow_fwd", "gt/flow_bwd", "gt/masks_left", "gt/masks_right"] {
        let p = out.join(d);
        std::fs::create_dir_all(&p).map_err(io(&p))?;
    }
    Ok(())
}

/// PSNR of two 8-bit images (as /255 floats), infinite when identical.
fn psnr_u8(a: &[u8], b: &[u8]) -> f64 {
    let n = a.len().max(1) as f64;
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = x as f64 / 255.0 - y as f64 / 255.0;
            d * d
        })
        .sum::<f64>()
        / n;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// Generates the scene of `opts` into `out` (layout in the module docs). `progress(done, total)`
/// is called after each frame.
pub fn generate(opts: &SynthOptions, out: &Path, progress: &dyn Fn(usize, usize)) -> Result<SynthSummary, SynthError> {
    let start = Instant::now();
    let s = setup(opts)?;
    generate_from(&s, out, progress, start)
}

/// [`generate`] for a prepared setup (e.g. from [`setup_with`]).
pub fn generate_from(
    s: &Setup,
    out: &Path,
    progress: &dyn Fn(usize, usize),
    start: Instant,
) -> Result<SynthSummary, SynthError> {
    let opts = &s.options;
    // Find ffmpeg first, so a missing one fails before minutes of rendering.
    let ffmpeg = if opts.video { Some(d2rf_stages::common::video::find_ffmpeg().map_err(SynthError::FfmpegNotFound)?) } else { None };
    prepare_out(out)?;
    let (w, h) = (opts.width, opts.height);
    let n = opts.frames;
    let mut psnr = Vec::with_capacity(n);
    for i in 0..n {
        let f = s.render_frame(i)?;
        let name = format!("{i:06}");
        let input = output::rgb8(&f.defocused);
        let sharp = output::rgb8(&f.left.color);
        psnr.push(psnr_u8(&input, &sharp));
        output::write_png_rgb(&out.join(format!("frames/{name}.png")), w, h, &input)?;
        output::write_png_rgb(&out.join(format!("gt/left_sharp/{name}.png")), w, h, &sharp)?;
        output::write_png_rgb(&out.join(format!("gt/right_sharp/{name}.png")), w, h, &output::rgb8(&f.right.color))?;
        output::write_npy2(&out.join(format!("gt/depth/{name}.npy")), &s.depth(&f.left))?;
        if i + 1 < n {
            output::write_npy3(&out.join(format!("gt/flow_fwd/{name}.npy")), &s.flow(&f.left, i + 1, true)?)?;
        }
        if i > 0 {
            output::write_npy3(&out.join(format!("gt/flow_bwd/{name}.npy")), &s.flow(&f.left, i - 1, true)?)?;
        }
        output::write_png_gray(&out.join(format!("gt/masks_left/{name}.png")), w, h, &s.mask(&f.left))?;
        output::write_png_gray(&out.join(format!("gt/masks_right/{name}.png")), w, h, &s.mask(&f.right))?;
        progress(i + 1, n);
    }
    let left: Vec<(String, Mat4, f32)> =
        (0..n).map(|i| (format!("frames/{i:06}.png"), s.left_c2w[i], tau(i, n))).collect();
    let right: Vec<(String, Mat4, f32)> = (0..n).map(|i| (format!("{i:06}.png"), s.right_c2w[i], tau(i, n))).collect();
    output::write_json(&out.join("transforms.json"), &output::transforms_json(&s.intrinsics, &left))?;
    output::write_json(&out.join("test_cameras.json"), &output::transforms_json(&s.intrinsics, &right))?;
    output::write_json(&out.join("scene.json"), &s.scene_json(&psnr))?;
    let video = match ffmpeg {
        Some(ff) => {
            let path = out.join("video.mp4");
            d2rf_stages::common::video::encode_mp4(&ff, &out.join("frames"), opts.fps, &path).map_err(SynthError::Ffmpeg)?;
            Some(path)
        }
        None => None,
    };
    Ok(SynthSummary {
        out: out.to_path_buf(),
        frames: n,
        width: w,
        height: h,
        seconds: start.elapsed().as_secs_f64(),
        mean_psnr_defocused_vs_sharp: mean_finite(&psnr),
        psnr_defocused_vs_sharp: psnr,
        max_coc_px: s.max_coc_px(),
        video,
    })
}

/// A benchmark suite (`examples/bench/suite.json`): named scenes, each a set of [`SynthOptions`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchSuite {
    pub version: u32,
    #[serde(default)]
    pub description: String,
    pub scenes: Vec<BenchScene>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchScene {
    pub name: String,
    /// Which half of the suite: defaults are chosen on `tuning` and reported on both.
    pub half: SuiteHalf,
    #[serde(default)]
    pub description: String,
    pub options: SynthOptions,
}

/// The suite's halves: `tuning` scenes choose the defaults, `check` scenes (other seeds, other
/// photographs) report them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SuiteHalf {
    Tuning,
    Check,
}

/// Reads and validates a suite file.
pub fn load_suite(path: &Path) -> Result<BenchSuite, SynthError> {
    let text = std::fs::read_to_string(path).map_err(|source| SynthError::Io { path: path.into(), source })?;
    let suite: BenchSuite = serde_json::from_str(&text)
        .map_err(|e| SynthError::Output { path: path.into(), msg: format!("not a valid suite: {e}") })?;
    let mut names = std::collections::BTreeSet::new();
    for sc in &suite.scenes {
        if !names.insert(sc.name.as_str()) {
            return Err(SynthError::Output { path: path.into(), msg: format!("scene name {} twice", sc.name) });
        }
        if sc.name.is_empty() || !sc.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(SynthError::Output {
                path: path.into(),
                msg: format!("scene name {:?} must be non-empty [A-Za-z0-9_-]", sc.name),
            });
        }
        sc.options.validate().map_err(|e| SynthError::Output { path: path.into(), msg: format!("scene {}: {e}", sc.name) })?;
    }
    Ok(suite)
}
