//! render: sharp images from the trained model (kernel off, as the paper at test time).
//!
//! The stage renders every training camera at its time (`renders/<name>.png`, with depth and the
//! static/dynamic decomposition beside it), a spiral around the mean camera at a fixed time and a
//! time sweep at a fixed camera (MP4 through ffmpeg, or PNG frames when there is none).
//! [`render_cameras`] is the same renderer for `d2rf render --cameras FILE` (cameras in the world
//! frame of the poses, `transforms.json` convention, files named after each `file_path`).

use std::path::{Path, PathBuf};

use d2rf_models::{Camera, TrainedModel};
use d2rf_pipeline::{Progress, Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::common::cameras::Cameras;
use crate::common::params::{resolve_params, PlanFiles, StageParams};

pub struct Render;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderParams {
    /// Rays rendered at once: bounds memory at any resolution.
    pub chunk: usize,
    /// Depth and static/dynamic images beside each render.
    pub decomposition: bool,
    /// Frames of the spiral and of the time sweep (0: no videos).
    pub video_frames: usize,
    pub fps: u32,
    pub device: String,
}

impl Default for RenderParams {
    fn default() -> Self {
        RenderParams { chunk: 4096, decomposition: true, video_frames: 24, fps: 12, device: "cpu".into() }
    }
}

impl StageParams for RenderParams {
    fn validate(&self) -> Result<(), StageError> {
        Ok(())
    }
}

impl Stage for Render {
    fn name(&self) -> &'static str {
        "render"
    }
    fn version(&self) -> u32 {
        2
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["train"]
    }
    fn default_params(&self) -> Value {
        RenderParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<RenderParams>(self.name(), params, files)
    }
    fn about(&self) -> &'static str {
        "sharp renders at the training cameras, a spiral and a time sweep, depth and decomposition"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: RenderParams = ctx.params()?;
        let device = crate::train::device(&p.device)?;
        let model = load_model(ctx.input("train")?, &device)?;
        let n = model.meta.cameras.len();
        let views: Vec<View> = (0..n)
            .map(|i| View { name: format!("{i:06}.png"), camera: model.meta.cameras[i].clone(), time: model.meta.times[i] })
            .collect();
        let t0 = std::time::Instant::now();
        render_views(&model, &views, &ctx.out_dir.join("renders"), p.decomposition.then(|| ctx.out_dir.to_path_buf()), p.chunk, ctx.progress)?;
        let per_frame = t0.elapsed().as_secs_f64() / n.max(1) as f64;
        let mut videos = json!({});
        if p.video_frames > 0 {
            let spiral = spiral_views(&model, p.video_frames);
            let sweep: Vec<View> = (0..p.video_frames)
                .map(|k| View {
                    name: format!("{k:06}.png"),
                    camera: model.meta.cameras[n / 2].clone(),
                    time: if p.video_frames > 1 { k as f32 / (p.video_frames - 1) as f32 } else { 0.5 },
                })
                .collect();
            for (name, views) in [("spiral", spiral), ("time_sweep", sweep)] {
                let dir = ctx.out_dir.join(format!("{name}_frames"));
                render_views(&model, &views, &dir, None, p.chunk, ctx.progress)?;
                let mp4 = ctx.out_dir.join(format!("{name}.mp4"));
                videos[name] = match crate::common::video::find_ffmpeg().and_then(|ff| crate::common::video::encode_mp4(&ff, &dir, p.fps, &mp4)) {
                    Ok(()) => json!(format!("{name}.mp4")),
                    Err(e) => json!(format!("no mp4 ({e}); frames in {name}_frames/")),
                };
            }
        }
        crate::write_run_facts(ctx.out_dir, &json!({"seconds_per_frame": per_frame}))?;
        let summary = json!({"views": n, "width": model.meta.width, "height": model.meta.height, "videos": videos});
        std::fs::write(ctx.out_dir.join("summary.json"), serde_json::to_vec_pretty(&summary).expect("JSON")).map_err(|e| StageError::io("writing summary.json", e))?;
        Ok(())
    }
}

/// One image to render: its file name, camera (user world frame) and time in [0, 1].
#[derive(Debug, Clone)]
pub struct View {
    pub name: String,
    pub camera: Camera,
    pub time: f32,
}

/// Loads the model of a train artifact.
pub fn load_model(train_artifact: &Path, device: &d2rf_models::Device) -> Result<TrainedModel, StageError> {
    TrainedModel::load(&train_artifact.join("model"), device).map_err(|e| StageError::input(train_artifact.join("model"), format!("cannot load the model: {e}")))
}

/// Renders `views` into `out/<name>`, side by side on the thread pool (one view per thread);
/// with `extras`, also `depth/`, `static/`, `dynamic/` there.
pub fn render_views(model: &TrainedModel, views: &[View], out: &Path, extras: Option<PathBuf>, chunk: usize, progress: &Progress) -> Result<(), StageError> {
    use rayon::prelude::*;
    std::fs::create_dir_all(out).map_err(|e| StageError::io(format!("creating {}", out.display()), e))?;
    progress.set_length(views.len() as u64);
    progress.set_position(0);
    let done = std::sync::atomic::AtomicU64::new(0);
    views.par_iter().try_for_each(|v| {
        let r = model.render(&v.camera, v.time, chunk).map_err(|e| StageError::Internal(format!("rendering {}: {e}", v.name)))?;
        save_rgb(&out.join(&v.name), r.width, r.height, &r.rgb)?;
        if let Some(x) = &extras {
            let finite: Vec<f32> = r.depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
            let (lo, hi) = finite.iter().fold((f32::INFINITY, 0f32), |(a, b), d| (a.min(*d), b.max(*d)));
            let grey: Vec<f32> = r.depth.iter().map(|d| if hi > lo { 1.0 - ((d - lo) / (hi - lo)).clamp(0.0, 1.0) } else { 0.0 }).flat_map(|g| [g, g, g]).collect();
            save_rgb(&x.join("depth").join(&v.name), r.width, r.height, &grey)?;
            save_rgb(&x.join("static").join(&v.name), r.width, r.height, &r.rgb_static)?;
            save_rgb(&x.join("dynamic").join(&v.name), r.width, r.height, &r.rgb_dynamic)?;
        }
        progress.set_position(done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1);
        Ok(())
    })
}

fn save_rgb(path: &Path, w: usize, h: usize, rgb: &[f32]) -> Result<(), StageError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| StageError::io(format!("creating {}", d.display()), e))?;
    }
    let bytes: Vec<u8> = rgb.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    // Encoded in memory, then written and flushed here: `image::save_buffer` flushes its
    // buffered writer on drop, where a failed write (disk full, file-size limit) goes unseen.
    let format = image::ImageFormat::from_path(path).map_err(|e| StageError::Internal(format!("writing {}: {e}", path.display())))?;
    let mut encoded = std::io::Cursor::new(Vec::new());
    image::write_buffer_with_format(&mut encoded, &bytes, w as u32, h as u32, image::ColorType::Rgb8, format)
        .map_err(|e| StageError::Internal(format!("encoding {}: {e}", path.display())))?;
    std::fs::write(path, encoded.into_inner()).map_err(|e| {
        let _ = std::fs::remove_file(path); // no truncated image left behind
        StageError::io(format!("writing {}", path.display()), e)
    })
}

/// A spiral around the mean training camera, at the middle time, keeping its orientation
/// (forward-facing scenes): radius from the spread of the camera centres.
fn spiral_views(model: &TrainedModel, n: usize) -> Vec<View> {
    let cams = &model.meta.cameras;
    let k = cams.len() as f32;
    let mean = |r: usize| cams.iter().map(|c| c.c2w[r][3]).sum::<f32>() / k;
    let centre = [mean(0), mean(1), mean(2)];
    let spread = cams.iter().map(|c| (0..3).map(|r| (c.c2w[r][3] - centre[r]).powi(2)).sum::<f32>().sqrt()).fold(0f32, f32::max);
    let base = cams[cams.len() / 2].clone();
    let radius = spread.max(1e-3);
    (0..n)
        .map(|i| {
            let th = i as f32 / n as f32 * std::f32::consts::TAU;
            let (dx, dy) = (radius * th.cos(), 0.5 * radius * th.sin());
            let mut cam = base.clone();
            for r in 0..3 {
                cam.c2w[r][3] = centre[r] + dx * base.c2w[r][0] + dy * base.c2w[r][1];
            }
            View { name: format!("{i:06}.png"), camera: cam, time: 0.5 }
        })
        .collect()
}

/// Views for the cameras of a `transforms.json` (cameras in the poses' world frame); each image is
/// named after its frame's `file_path` (its file name).
pub fn views_from_cameras(cams: &Cameras) -> Vec<View> {
    cams.frames
        .iter()
        .map(|f| View {
            name: Path::new(&f.file_path).file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| f.file_path.clone()),
            camera: Camera {
                width: cams.width as usize,
                height: cams.height as usize,
                fx: cams.fx as f32,
                fy: cams.fy as f32,
                cx: cams.cx as f32,
                cy: cams.cy as f32,
                c2w: f.c2w.map(|r| r.map(|v| v as f32)),
            },
            time: f.time as f32,
        })
        .collect()
}

/// `d2rf render`: the cameras of `cameras_file` through the model of `train_artifact`, into `out`.
pub fn render_cameras(train_artifact: &Path, cameras_file: &Path, out: &Path, chunk: usize, device: &str, progress: &Progress) -> Result<usize, StageError> {
    let device = crate::train::device(device)?;
    let model = load_model(train_artifact, &device)?;
    let cams = Cameras::read_transforms(cameras_file).map_err(|e| StageError::input(&e.path, &e.message))?;
    let views = views_from_cameras(&cams);
    render_views(&model, &views, out, None, chunk, progress)?;
    Ok(views.len())
}
