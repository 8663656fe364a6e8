//! Writing a scene's folder: the input frames and video, the cameras, the ground truth.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Mat4;
use serde::{Deserialize, Serialize};

use super::setup::{mean_finite, tau};
use super::{output, setup, Setup, SynthError, SynthOptions};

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
