//! Files of a synthetic scene: PNG, `.npy`, nerfstudio `transforms.json`, and the mp4 via ffmpeg.

use std::path::Path;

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

/// A rigid transform's rows; the last is written as exactly 0 0 0 1 (float32 inversion leaves
/// 0.99999988 there, which readers rightly reject).
pub fn mat4_rows(m: &Mat4) -> Vec<Vec<f32>> {
    (0..4).map(|r| if r == 3 { vec![0.0, 0.0, 0.0, 1.0] } else { m.row(r).to_array().to_vec() }).collect()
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

pub fn vec3_json(v: Vec3) -> serde_json::Value {
    json!([v.x, v.y, v.z])
}
