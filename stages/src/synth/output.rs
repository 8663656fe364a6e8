//! Files of a synthetic scene: PNG, `.npy`, nerfstudio `transforms.json`, and the mp4 via ffmpeg.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::{Mat4, Vec3};
use ndarray::{Array2, Array3};
use serde_json::json;

use super::scene::Intrinsics;
use super::SynthError;

pub fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// The 8-bit RGB bytes of a float image.
pub fn rgb8(img: &[Vec3]) -> Vec<u8> {
    img.iter().flat_map(|c| [to_u8(c.x), to_u8(c.y), to_u8(c.z)]).collect()
}

pub fn write_png_rgb(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<(), SynthError> {
    image::save_buffer(path, rgb, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|source| SynthError::Image { path: path.to_path_buf(), source })
}

pub fn write_png_gray(path: &Path, w: u32, h: u32, gray: &[u8]) -> Result<(), SynthError> {
    image::save_buffer(path, gray, w, h, image::ExtendedColorType::L8)
        .map_err(|source| SynthError::Image { path: path.to_path_buf(), source })
}

pub fn write_npy2(path: &Path, a: &Array2<f32>) -> Result<(), SynthError> {
    ndarray_npy::write_npy(path, a).map_err(|e| SynthError::Npy { path: path.to_path_buf(), msg: e.to_string() })
}

pub fn write_npy3(path: &Path, a: &Array3<f32>) -> Result<(), SynthError> {
    ndarray_npy::write_npy(path, a).map_err(|e| SynthError::Npy { path: path.to_path_buf(), msg: e.to_string() })
}

pub fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), SynthError> {
    let mut text = serde_json::to_string_pretty(v).map_err(|e| SynthError::Json(e.to_string()))?;
    text.push('\n');
    std::fs::write(path, text).map_err(|source| SynthError::Io { path: path.to_path_buf(), source })
}

pub fn mat4_rows(m: &Mat4) -> Vec<Vec<f32>> {
    (0..4).map(|r| m.row(r).to_array().to_vec()).collect()
}

/// A nerfstudio transforms.json (OpenCV camera model without distortion; camera-to-world with
/// OpenGL axes).
pub fn transforms_json(intr: &Intrinsics, frames: &[(String, Mat4, f32)]) -> serde_json::Value {
    json!({
        "camera_model": "OPENCV",
        "fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy,
        "w": intr.width, "h": intr.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": frames.iter().map(|(path, m, t)| json!({
            "file_path": path,
            "transform_matrix": mat4_rows(m),
            "time": t,
        })).collect::<Vec<_>>(),
    })
}

/// The ffmpeg binary: `$D2RF_FFMPEG`, else the one the `imageio_ffmpeg` Python package ships (asked
/// of `$D2RF_PYTHON`, else `python3`).
pub fn find_ffmpeg() -> Result<PathBuf, SynthError> {
    if let Some(p) = std::env::var_os("D2RF_FFMPEG") {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(SynthError::FfmpegNotFound(format!("D2RF_FFMPEG={} is not a file", p.display())))
        };
    }
    let python = std::env::var_os("D2RF_PYTHON").unwrap_or_else(|| "python3".into());
    let out = Command::new(&python)
        .args(["-c", "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())"])
        .output()
        .map_err(|e| {
            SynthError::FfmpegNotFound(format!(
                "could not run {} ({e}); set D2RF_FFMPEG to an ffmpeg binary or D2RF_PYTHON to a Python with imageio-ffmpeg",
                Path::new(&python).display()
            ))
        })?;
    if !out.status.success() {
        return Err(SynthError::FfmpegNotFound(format!(
            "{} has no imageio_ffmpeg ({}); set D2RF_FFMPEG to an ffmpeg binary or install imageio-ffmpeg",
            Path::new(&python).display(),
            String::from_utf8_lossy(&out.stderr).trim().lines().last().unwrap_or("")
        )));
    }
    let p = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    if p.is_file() {
        Ok(p)
    } else {
        Err(SynthError::FfmpegNotFound(format!("imageio_ffmpeg reported {}, which is not a file", p.display())))
    }
}

/// Encodes `frames_dir/%06d.png` as H.264 (yuv420p, crf 12) into `out`.
pub fn encode_mp4(ffmpeg: &Path, frames_dir: &Path, fps: u32, out: &Path) -> Result<(), SynthError> {
    let pattern = frames_dir.join("%06d.png");
    let output = Command::new(ffmpeg)
        .args(["-y", "-hide_banner", "-loglevel", "error", "-framerate"])
        .arg(fps.max(1).to_string())
        .arg("-i")
        .arg(&pattern)
        .args([
            "-c:v", "libx264", "-preset", "slow", "-crf", "12", "-pix_fmt", "yuv420p", "-threads", "1",
            "-map_metadata", "-1", "-fflags", "+bitexact", "-flags:v", "+bitexact", "-movflags", "+faststart",
        ])
        .arg(out)
        .output()
        .map_err(|e| SynthError::Ffmpeg(format!("could not run {}: {e}", ffmpeg.display())))?;
    if !output.status.success() {
        return Err(SynthError::Ffmpeg(format!(
            "{} failed ({}): {}",
            ffmpeg.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        )));
    }
    Ok(())
}

pub fn vec3_json(v: Vec3) -> serde_json::Value {
    json!([v.x, v.y, v.z])
}
