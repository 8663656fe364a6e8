//! What the options become before rendering (the scene, the cameras, the aperture and the focus
//! per frame), and each frame's render and ground truth.

use glam::{Mat4, Vec3};
use ndarray::{Array2, Array3};
use serde_json::json;

use super::raster::{self, LayerSpec, ViewRender, SKY};
use super::scene::{self, Intrinsics, PathParams, Scene};
use super::{defocus, photos, SynthError, SynthOptions, TextureKind, SYNTH_VERSION};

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

pub(super) fn tau(i: usize, n: usize) -> f32 {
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

pub(super) fn mean_finite(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.iter().sum::<f64>() / v.len() as f64
}
