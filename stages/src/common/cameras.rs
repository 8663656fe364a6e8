//! Camera sets and their file formats: nerfstudio `transforms.json` and LLFF `poses_bounds.npy`.
//!
//! [`Cameras`] is the one internal form: one shared pinhole camera (+ optional first radial
//! coefficient `k1`, COLMAP's SIMPLE_RADIAL), and per frame a camera-to-world matrix with **OpenGL
//! camera axes** (x right, y up, z back — nerfstudio's convention) in the world frame of the source
//! (nothing is normalised here), a time in [0, 1], and optionally near/far depth bounds.
//!
//! * `transforms.json` (nerfstudio): `camera_model`, `fl_x fl_y cx cy w h` (+ `k1`), `frames` with
//!   `file_path`, `transform_matrix` (4×4, camera-to-world, OpenGL axes), `time`. Our own files add a
//!   per-frame `bounds: [near, far]` (ignored by nerfstudio) so that bounds survive a round trip.
//! * `poses_bounds.npy` (LLFF, as NSFF's `save_poses_nerf.py` writes it): N×17 float64; each row is a
//!   3×5 matrix `[down, right, back, t, hwf]` (camera-to-world columns in LLFF's axis order, then
//!   `[H, W, focal]`) flattened row-major, then `near, far`. LLFF has one focal and a centred
//!   principal point: writing one drops `fy`, `cx`, `cy` (and `k1`); reading one gives `fx = fy = f`,
//!   `cx = W/2`, `cy = H/2`, frames named `frames/000000.png…` and times `i/(N-1)`.
//!
//! Both conversions are sign flips and column swaps, so round trips are bit-exact:
//! transforms.json → [`Cameras`] → transforms.json and poses_bounds.npy → [`Cameras`] →
//! poses_bounds.npy.
#![allow(clippy::needless_range_loop)] // small fixed-size matrix code reads best with indices

use std::path::{Path, PathBuf};

use ndarray::Array2;
use serde_json::{json, Map, Value};

/// One frame's camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Image path relative to the artifact (e.g. `frames/000000.png`).
    pub file_path: String,
    /// Camera-to-world, OpenGL camera axes, row-major (`c2w[row][col]`).
    pub c2w: [[f64; 4]; 4],
    /// Normalised time in [0, 1].
    pub time: f64,
}

/// A set of cameras sharing one intrinsic calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Cameras {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// First radial distortion coefficient (COLMAP SIMPLE_RADIAL / OpenCV k1), if any.
    pub k1: Option<f64>,
    pub frames: Vec<CameraFrame>,
    /// Per-frame `[near, far]` camera-space depth bounds (same order as `frames`).
    pub bounds: Option<Vec<[f64; 2]>>,
}

/// A camera file that cannot be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct CamerasError {
    pub path: PathBuf,
    pub message: String,
}

fn err(path: &Path, message: impl std::fmt::Display) -> CamerasError {
    CamerasError { path: path.to_path_buf(), message: message.to_string() }
}

impl From<CamerasError> for d2rf_pipeline::StageError {
    fn from(e: CamerasError) -> Self {
        d2rf_pipeline::StageError::Input { message: e.to_string(), file: Some(e.path) }
    }
}

/// Tolerance of the rotation check (‖RᵀR − I‖∞ and |det R − 1|); float32-stored files pass.
const ROTATION_TOL: f64 = 1e-3;

impl Cameras {
    /// Checks what every consumer relies on: positive size and focal, finite numbers, each matrix a
    /// rigid transform (rotation block orthonormal with det +1, last row 0 0 0 1), times in [0, 1],
    /// bounds positive and ordered. `what` names the source in messages.
    pub fn validate(&self, path: &Path) -> Result<(), CamerasError> {
        if self.width == 0 || self.height == 0 {
            return Err(err(path, format!("image size {}x{} is empty", self.width, self.height)));
        }
        for (name, v) in [("fl_x", self.fx), ("fl_y", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(path, format!("{name} = {v} is not a positive number")));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy), ("k1", self.k1.unwrap_or(0.0))] {
            if !v.is_finite() {
                return Err(err(path, format!("{name} = {v} is not finite")));
            }
        }
        if self.frames.is_empty() {
            return Err(err(path, "no frames"));
        }
        for (i, f) in self.frames.iter().enumerate() {
            let m = &f.c2w;
            if m.iter().flatten().any(|v| !v.is_finite()) {
                return Err(err(path, format!("frame {i} ({}): the matrix has a non-finite entry", f.file_path)));
            }
            if m[3].iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > ROTATION_TOL) {
                return Err(err(path, format!("frame {i} ({}): the last row is {:?}, not [0, 0, 0, 1]", f.file_path, m[3])));
            }
            let mut worst = 0.0f64;
            for a in 0..3 {
                for b in 0..3 {
                    let dot: f64 = (0..3).map(|r| m[r][a] * m[r][b]).sum();
                    worst = worst.max((dot - if a == b { 1.0 } else { 0.0 }).abs());
                }
            }
            let det = det3(m);
            if worst > ROTATION_TOL || (det - 1.0).abs() > ROTATION_TOL {
                return Err(err(
                    path,
                    format!(
                        "frame {i} ({}): the rotation part is not a rotation (orthonormality error {worst:.2e}, determinant {det:.4})",
                        f.file_path
                    ),
                ));
            }
            if !(f.time.is_finite() && (0.0..=1.0).contains(&f.time)) {
                return Err(err(path, format!("frame {i} ({}): time {} is outside [0, 1]", f.file_path, f.time)));
            }
        }
        if let Some(b) = &self.bounds {
            if b.len() != self.frames.len() {
                return Err(err(path, format!("{} bounds for {} frames", b.len(), self.frames.len())));
            }
            for (i, [n, f]) in b.iter().enumerate() {
                if !(n.is_finite() && f.is_finite() && *n > 0.0 && f >= n) {
                    return Err(err(path, format!("frame {i}: bounds [{n}, {f}] are not 0 < near <= far")));
                }
            }
        }
        Ok(())
    }

    /// Reads a nerfstudio `transforms.json` (and the per-frame `bounds` our files add).
    pub fn read_transforms(path: &Path) -> Result<Cameras, CamerasError> {
        let text = std::fs::read_to_string(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| err(path, format!("not JSON: {e}")))?;
        let cams = Self::from_transforms_value(&v).map_err(|m| err(path, m))?;
        cams.validate(path)?;
        Ok(cams)
    }

    /// Parses the JSON of a `transforms.json` (messages without the path).
    pub fn from_transforms_value(v: &Value) -> Result<Cameras, String> {
        let obj = v.as_object().ok_or("not a JSON object")?;
        if let Some(model) = obj.get("camera_model").and_then(Value::as_str) {
            if !matches!(model, "PINHOLE" | "SIMPLE_PINHOLE" | "OPENCV" | "SIMPLE_RADIAL" | "RADIAL") {
                return Err(format!("camera_model {model} is not supported (a perspective camera is needed)"));
            }
        }
        for k in ["k2", "k3", "k4", "p1", "p2"] {
            if let Some(x) = obj.get(k) {
                let x = x.as_f64().ok_or(format!("{k} is not a number"))?;
                if x != 0.0 {
                    return Err(format!("distortion {k} = {x} is not supported (only k1); undistort the images first"));
                }
            }
        }
        let num = |o: &Map<String, Value>, k: &str| -> Result<Option<f64>, String> {
            match o.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(x) => x.as_f64().map(Some).ok_or(format!("{k} is not a number")),
            }
        };
        let size = |k: &str| -> Result<u32, String> {
            let x = num(obj, k)?.ok_or(format!("no image size `{k}`"))?;
            if x.fract() != 0.0 || x < 1.0 || x > u32::MAX as f64 {
                return Err(format!("{k} = {x} is not a positive whole number of pixels"));
            }
            Ok(x as u32)
        };
        let (width, height) = (size("w")?, size("h")?);
        let fx = match (num(obj, "fl_x")?, num(obj, "camera_angle_x")?) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * width as f64 / (0.5 * a).tan(),
            (None, None) => return Err("no focal length (fl_x or camera_angle_x)".into()),
        };
        let fy = match (num(obj, "fl_y")?, num(obj, "camera_angle_y")?) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * height as f64 / (0.5 * a).tan(),
            (None, None) => fx,
        };
        let cx = num(obj, "cx")?.unwrap_or(width as f64 / 2.0);
        let cy = num(obj, "cy")?.unwrap_or(height as f64 / 2.0);
        let k1 = num(obj, "k1")?;
        let frames_v = obj.get("frames").and_then(Value::as_array).ok_or("no `frames` list")?;
        if frames_v.is_empty() {
            return Err("the `frames` list is empty".into());
        }
        let n = frames_v.len();
        let mut frames = Vec::with_capacity(n);
        let mut bounds = Vec::new();
        let mut times_given = 0usize;
        for (i, f) in frames_v.iter().enumerate() {
            let fo = f.as_object().ok_or(format!("frame {i} is not an object"))?;
            for (k, global) in [("fl_x", fx), ("fl_y", fy), ("cx", cx), ("cy", cy)] {
                if let Some(x) = num(fo, k)? {
                    if x != global {
                        return Err(format!(
                            "frame {i} has its own {k} = {x} (the file's is {global}); one shared camera is needed"
                        ));
                    }
                }
            }
            let file_path = match fo.get("file_path") {
                Some(Value::String(s)) => s.clone(),
                None => format!("frames/{i:06}.png"),
                Some(_) => return Err(format!("frame {i}: file_path is not a string")),
            };
            let m = fo.get("transform_matrix").ok_or(format!("frame {i} has no transform_matrix"))?;
            let rows = m.as_array().ok_or(format!("frame {i}: transform_matrix is not a list"))?;
            if rows.len() != 4 && rows.len() != 3 {
                return Err(format!("frame {i}: transform_matrix has {} rows (need 4)", rows.len()));
            }
            let mut c2w = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
            for (r, row) in rows.iter().enumerate() {
                let row = row.as_array().filter(|a| a.len() == 4).ok_or(format!("frame {i}: transform_matrix row {r} is not 4 numbers"))?;
                for (c, x) in row.iter().enumerate() {
                    c2w[r][c] = x.as_f64().ok_or(format!("frame {i}: transform_matrix[{r}][{c}] is not a number"))?;
                }
            }
            let time = num(fo, "time")?;
            if time.is_some() {
                times_given += 1;
            }
            if let Some(b) = fo.get("bounds") {
                let b = b.as_array().filter(|a| a.len() == 2).ok_or(format!("frame {i}: bounds is not [near, far]"))?;
                let near = b[0].as_f64().ok_or(format!("frame {i}: bounds are not numbers"))?;
                let far = b[1].as_f64().ok_or(format!("frame {i}: bounds are not numbers"))?;
                bounds.push([near, far]);
            }
            frames.push(CameraFrame { file_path, c2w, time: time.unwrap_or(f64::NAN) });
        }
        if times_given == 0 {
            for (i, f) in frames.iter_mut().enumerate() {
                f.time = default_time(i, n);
            }
        } else if times_given != n {
            return Err(format!("only {times_given} of {n} frames have a time"));
        }
        let bounds = match bounds.len() {
            0 => None,
            b if b == n => Some(bounds),
            b => return Err(format!("only {b} of {n} frames have bounds")),
        };
        Ok(Cameras { width, height, fx, fy, cx, cy, k1, frames, bounds })
    }

    /// The `transforms.json` content (key order fixed, numbers in shortest round-trip form).
    pub fn to_transforms_value(&self) -> Value {
        let mut o = Map::new();
        o.insert("camera_model".into(), json!(if self.k1.is_some() { "OPENCV" } else { "PINHOLE" }));
        o.insert("fl_x".into(), json!(self.fx));
        o.insert("fl_y".into(), json!(self.fy));
        o.insert("cx".into(), json!(self.cx));
        o.insert("cy".into(), json!(self.cy));
        o.insert("w".into(), json!(self.width));
        o.insert("h".into(), json!(self.height));
        if let Some(k1) = self.k1 {
            o.insert("k1".into(), json!(k1));
        }
        let frames: Vec<Value> = self
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let mut fo = Map::new();
                fo.insert("file_path".into(), json!(f.file_path));
                fo.insert("transform_matrix".into(), json!(f.c2w));
                fo.insert("time".into(), json!(f.time));
                if let Some(b) = &self.bounds {
                    fo.insert("bounds".into(), json!(b[i]));
                }
                Value::Object(fo)
            })
            .collect();
        o.insert("frames".into(), Value::Array(frames));
        Value::Object(o)
    }

    /// Writes a nerfstudio `transforms.json`.
    pub fn write_transforms(&self, path: &Path) -> Result<(), CamerasError> {
        self.validate(path)?;
        let mut text = serde_json::to_string_pretty(&self.to_transforms_value()).expect("JSON serialises");
        text.push('\n');
        std::fs::write(path, text).map_err(|e| err(path, format!("cannot write: {e}")))
    }

    /// Reads an LLFF `poses_bounds.npy` (N×17, float64 or float32).
    pub fn read_poses_bounds(path: &Path) -> Result<Cameras, CamerasError> {
        let a: Array2<f64> = match ndarray_npy::read_npy::<_, Array2<f64>>(path) {
            Ok(a) => a,
            Err(e64) => match ndarray_npy::read_npy::<_, Array2<f32>>(path) {
                Ok(a) => a.mapv(f64::from),
                Err(_) => return Err(err(path, format!("not an N×17 float array: {e64}"))),
            },
        };
        let cams = Self::from_poses_bounds_array(&a).map_err(|m| err(path, m))?;
        cams.validate(path)?;
        Ok(cams)
    }

    /// Converts an N×17 LLFF array.
    pub fn from_poses_bounds_array(a: &Array2<f64>) -> Result<Cameras, String> {
        let (n, cols) = a.dim();
        if cols != 17 {
            return Err(format!("has {cols} columns; poses_bounds.npy has 17 (3×5 pose + near, far)"));
        }
        if n == 0 {
            return Err("has no rows".into());
        }
        let hwf = |r: usize| [a[[r, 4]], a[[r, 9]], a[[r, 14]]];
        let [h, w, f] = hwf(0);
        for r in 1..n {
            let [h2, w2, f2] = hwf(r);
            if h2 != h || w2 != w || (f2 - f).abs() > 1e-9 * f.abs() {
                return Err(format!("row {r} has height/width/focal {h2}/{w2}/{f2}, row 0 {h}/{w}/{f}: one shared camera is needed"));
            }
        }
        let px = |x: f64, what: &str| -> Result<u32, String> {
            if x.fract() != 0.0 || !(1.0..=u32::MAX as f64).contains(&x) {
                return Err(format!("image {what} {x} (column hwf) is not a positive whole number"));
            }
            Ok(x as u32)
        };
        let (height, width) = (px(h, "height")?, px(w, "width")?);
        let mut frames = Vec::with_capacity(n);
        let mut bounds = Vec::with_capacity(n);
        for r in 0..n {
            let m = |row: usize, col: usize| a[[r, row * 5 + col]];
            let mut c2w = [[0.0; 4]; 4];
            for row in 0..3 {
                // LLFF columns [down, right, back] -> OpenGL [right, up, back].
                c2w[row] = [m(row, 1), -m(row, 0), m(row, 2), m(row, 3)];
            }
            c2w[3] = [0.0, 0.0, 0.0, 1.0];
            frames.push(CameraFrame { file_path: format!("frames/{r:06}.png"), c2w, time: default_time(r, n) });
            bounds.push([a[[r, 15]], a[[r, 16]]]);
        }
        Ok(Cameras {
            width,
            height,
            fx: f,
            fy: f,
            cx: w / 2.0,
            cy: h / 2.0,
            k1: None,
            frames,
            bounds: Some(bounds),
        })
    }

    /// The N×17 LLFF array; needs bounds. Uses `fx` as LLFF's single focal.
    pub fn to_poses_bounds_array(&self) -> Result<Array2<f64>, String> {
        let bounds = self.bounds.as_ref().ok_or("poses_bounds.npy needs near/far bounds per frame, and these cameras have none")?;
        let n = self.frames.len();
        let mut a = Array2::<f64>::zeros((n, 17));
        for (r, f) in self.frames.iter().enumerate() {
            let m = &f.c2w;
            for row in 0..3 {
                // OpenGL [right, up, back] -> LLFF [down, right, back].
                let vals = [-m[row][1], m[row][0], m[row][2], m[row][3]];
                for (c, v) in vals.into_iter().enumerate() {
                    a[[r, row * 5 + c]] = v;
                }
            }
            a[[r, 4]] = self.height as f64;
            a[[r, 9]] = self.width as f64;
            a[[r, 14]] = self.fx;
            a[[r, 15]] = bounds[r][0];
            a[[r, 16]] = bounds[r][1];
        }
        Ok(a)
    }

    /// Writes an LLFF `poses_bounds.npy` (float64).
    pub fn write_poses_bounds(&self, path: &Path) -> Result<(), CamerasError> {
        self.validate(path)?;
        let a = self.to_poses_bounds_array().map_err(|m| err(path, m))?;
        ndarray_npy::write_npy(path, &a).map_err(|e| err(path, format!("cannot write: {e}")))
    }

    /// Reads either format, by extension (`.npy` = poses_bounds, else transforms.json).
    pub fn read_any(path: &Path) -> Result<Cameras, CamerasError> {
        if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy")) {
            Self::read_poses_bounds(path)
        } else {
            Self::read_transforms(path)
        }
    }

    /// The same cameras for images of `width`×`height`: intrinsics scaled when the size differs by
    /// one factor (per-axis rounding to whole pixels allowed); an error otherwise.
    pub fn rescaled(&self, width: u32, height: u32) -> Result<Cameras, String> {
        if (width, height) == (self.width, self.height) {
            return Ok(self.clone());
        }
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        let s = sx.min(sy);
        let fits = |src: u32, dst: u32| (src as f64 * s - dst as f64).abs() <= 1.0 + 1e-9;
        if !(fits(self.width, width) && fits(self.height, height)) {
            return Err(format!(
                "the cameras are for {}x{} images and the frames are {width}x{height}: not the same shape (scale {sx:.4} vs {sy:.4})",
                self.width, self.height
            ));
        }
        let mut c = self.clone();
        c.width = width;
        c.height = height;
        c.fx *= sx;
        c.fy *= sy;
        c.cx *= sx;
        c.cy *= sy;
        Ok(c)
    }

    /// Camera centres (world).
    pub fn centres(&self) -> Vec<[f64; 3]> {
        self.frames.iter().map(|f| [f.c2w[0][3], f.c2w[1][3], f.c2w[2][3]]).collect()
    }

    /// Total length of the camera path (sum of distances between consecutive centres).
    pub fn path_length(&self) -> f64 {
        let c = self.centres();
        c.windows(2).map(|w| dist(&w[0], &w[1])).sum()
    }
}

/// `i/(n-1)` (0 for a single frame): evenly spaced normalised times.
pub fn default_time(i: usize, n: usize) -> f64 {
    if n <= 1 {
        0.0
    } else {
        i as f64 / (n - 1) as f64
    }
}

fn det3(m: &[[f64; 4]; 4]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
