//! Evaluation: metrics (PSNR, SSIM, ATE, depth AbsRel, flow EPE, mask IoU) and the scoring of a
//! folder of renders against ground truth, as D²RF's `eval.py` does it (reference/method-notes.md §5).
//!
//! LPIPS is not computed: it needs AlexNet weights, which are not available offline here. Reports
//! carry `lpips: null` and say so in their notes.

pub mod align;
pub mod metrics;
pub mod run;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};
use serde::{Deserialize, Serialize, Serializer};

pub use metrics::{ate_sim3, depth_absrel_scale_shift, flow_epe, mask_iou, mse, psnr, ssim, ssim_map, umeyama_sim3, Sim3};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error("the mask selects no pixel")]
    EmptyMask,
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot read image {}: {msg}", path.display())]
    Image { path: PathBuf, msg: String },
    #[error("cannot read {}: {msg}", path.display())]
    Npy { path: PathBuf, msg: String },
    #[error("{}: {msg}", path.display())]
    Input { path: PathBuf, msg: String },
}

pub type Result<T, E = EvalError> = std::result::Result<T, E>;

/// The note every report carries about LPIPS.
pub const LPIPS_NOTE: &str =
    "LPIPS not computed: its AlexNet weights are not available offline (lpips is null)";

/// Serialises a float as a JSON number, and ±infinity / NaN as the strings "inf", "-inf", "nan"
/// (JSON has no such numbers; PSNR of identical images is infinite).
fn ser_f64<S: Serializer>(v: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
    if v.is_finite() {
        s.serialize_f64(*v)
    } else if v.is_nan() {
        s.serialize_str("nan")
    } else if *v > 0.0 {
        s.serialize_str("inf")
    } else {
        s.serialize_str("-inf")
    }
}

fn ser_opt_f64<S: Serializer>(v: &Option<f64>, s: S) -> std::result::Result<S::Ok, S::Error> {
    match v {
        Some(x) => ser_f64(x, s),
        None => s.serialize_none(),
    }
}

fn de_f64<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum N {
        F(f64),
        S(String),
    }
    match N::deserialize(d)? {
        N::F(x) => Ok(x),
        N::S(s) => match s.as_str() {
            "inf" => Ok(f64::INFINITY),
            "-inf" => Ok(f64::NEG_INFINITY),
            "nan" => Ok(f64::NAN),
            _ => Err(serde::de::Error::custom(format!("not a number: {s}"))),
        },
    }
}

fn de_opt_f64<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Option<f64>, D::Error> {
    #[derive(Deserialize)]
    struct W(#[serde(deserialize_with = "de_f64")] f64);
    Ok(Option::<W>::deserialize(d)?.map(|w| w.0))
}

/// Scores of one frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FrameScore {
    pub name: String,
    #[serde(serialize_with = "ser_f64", deserialize_with = "de_f64")]
    pub psnr: f64,
    #[serde(serialize_with = "ser_f64", deserialize_with = "de_f64")]
    pub ssim: f64,
    /// Over the moving region (mask > 0); None without masks or where the mask is empty.
    #[serde(serialize_with = "ser_opt_f64", deserialize_with = "de_opt_f64", default)]
    pub psnr_dynamic: Option<f64>,
    #[serde(serialize_with = "ser_opt_f64", deserialize_with = "de_opt_f64", default)]
    pub ssim_dynamic: Option<f64>,
    /// Always None (see [`LPIPS_NOTE`]).
    pub lpips: Option<f64>,
}

/// Means over frames (dynamic means over the frames that have a non-empty mask).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MeanScore {
    pub frames: usize,
    #[serde(serialize_with = "ser_f64", deserialize_with = "de_f64")]
    pub psnr: f64,
    #[serde(serialize_with = "ser_f64", deserialize_with = "de_f64")]
    pub ssim: f64,
    pub dynamic_frames: usize,
    #[serde(serialize_with = "ser_opt_f64", deserialize_with = "de_opt_f64", default)]
    pub psnr_dynamic: Option<f64>,
    #[serde(serialize_with = "ser_opt_f64", deserialize_with = "de_opt_f64", default)]
    pub ssim_dynamic: Option<f64>,
    pub lpips: Option<f64>,
}

/// The result of [`evaluate_renders`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    pub renders: PathBuf,
    pub gt: PathBuf,
    pub masks: Option<PathBuf>,
    pub frames: Vec<FrameScore>,
    pub mean: MeanScore,
    /// Always None (see [`LPIPS_NOTE`]).
    pub lpips: Option<f64>,
    /// Ground-truth frames without a render (not scored).
    pub missing_renders: Vec<String>,
    pub notes: Vec<String>,
}

fn fmt_db(v: f64) -> String {
    if v.is_infinite() {
        "inf".into()
    } else {
        format!("{v:.2}")
    }
}

fn fmt_opt(v: Option<f64>, f: impl Fn(f64) -> String) -> String {
    v.map(f).unwrap_or_else(|| "-".into())
}

impl EvalReport {
    /// A readable table: one row per frame and the mean.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{:<16} {:>8} {:>7} {:>10} {:>9} {:>6}", "frame", "PSNR", "SSIM", "PSNR(dyn)", "SSIM(dyn)", "LPIPS");
        let row = |s: &mut String, name: &str, p: f64, ss: f64, pd: Option<f64>, sd: Option<f64>| {
            let _ = writeln!(
                s,
                "{:<16} {:>8} {:>7.4} {:>10} {:>9} {:>6}",
                name,
                fmt_db(p),
                ss,
                fmt_opt(pd, fmt_db),
                fmt_opt(sd, |v| format!("{v:.4}")),
                "-"
            );
        };
        for f in &self.frames {
            row(&mut s, &f.name, f.psnr, f.ssim, f.psnr_dynamic, f.ssim_dynamic);
        }
        let m = &self.mean;
        let _ = writeln!(s, "{}", "-".repeat(61));
        row(&mut s, &format!("mean ({})", m.frames), m.psnr, m.ssim, m.psnr_dynamic, m.ssim_dynamic);
        if !self.missing_renders.is_empty() {
            let _ = writeln!(s, "missing renders: {}", self.missing_renders.join(", "));
        }
        for n in &self.notes {
            let _ = writeln!(s, "note: {n}");
        }
        s
    }
}

/// Reads an image as H×W×3 floats in [0, 1] (8- or 16-bit, gray or colour; alpha dropped).
pub fn read_rgb(path: &Path) -> Result<Array3<f32>> {
    let img = image::open(path).map_err(|e| EvalError::Image { path: path.into(), msg: e.to_string() })?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let rgb = img.to_rgb32f();
    Array3::from_shape_vec((h, w, 3), rgb.into_raw())
        .map_err(|e| EvalError::Image { path: path.into(), msg: e.to_string() })
}

/// Reads a mask image: true where any channel is > 0 (D²RF's `> 1e-3` after /255).
pub fn read_mask(path: &Path) -> Result<Array2<bool>> {
    let img = image::open(path).map_err(|e| EvalError::Image { path: path.into(), msg: e.to_string() })?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let g = img.to_rgb8();
    Ok(Array2::from_shape_fn((h, w), |(y, x)| g.get_pixel(x as u32, y as u32).0.iter().any(|&v| v > 0)))
}

/// Reads a float32 H×W `.npy`.
pub fn read_npy2(path: &Path) -> Result<Array2<f32>> {
    ndarray_npy::read_npy(path).map_err(|e| EvalError::Npy { path: path.into(), msg: e.to_string() })
}

/// Reads a float32 H×W×C `.npy`.
pub fn read_npy3(path: &Path) -> Result<Array3<f32>> {
    ndarray_npy::read_npy(path).map_err(|e| EvalError::Npy { path: path.into(), msg: e.to_string() })
}

/// Area-average resampling (OpenCV INTER_AREA for downscaling) of an H×W×C image to `h`×`w`.
pub fn resize_area(img: &Array3<f32>, h: usize, w: usize) -> Array3<f32> {
    let (sh, sw, c) = img.dim();
    if (sh, sw) == (h, w) || h == 0 || w == 0 || sh == 0 || sw == 0 {
        return img.clone();
    }
    let (fy, fx) = (sh as f64 / h as f64, sw as f64 / w as f64);
    // the source interval [a, b) of each destination pixel, with fractional end weights
    let spans = |n: usize, f: f64, src: usize| -> Vec<Vec<(usize, f64)>> {
        (0..n)
            .map(|i| {
                let (a, b) = (i as f64 * f, ((i + 1) as f64 * f).min(src as f64));
                let mut v = Vec::new();
                let mut k = a.floor() as usize;
                while (k as f64) < b && k < src {
                    let lo = a.max(k as f64);
                    let hi = b.min(k as f64 + 1.0);
                    if hi > lo {
                        v.push((k, hi - lo));
                    }
                    k += 1;
                }
                v
            })
            .collect()
    };
    let ys = spans(h, fy, sh);
    let xs = spans(w, fx, sw);
    let mut out = Array3::<f32>::zeros((h, w, c));
    for (i, yv) in ys.iter().enumerate() {
        for (j, xv) in xs.iter().enumerate() {
            for k in 0..c {
                let (mut s, mut wsum) = (0.0f64, 0.0f64);
                for &(yy, wy) in yv {
                    for &(xx, wx) in xv {
                        s += wy * wx * img[[yy, xx, k]] as f64;
                        wsum += wy * wx;
                    }
                }
                out[[i, j, k]] = if wsum > 0.0 { (s / wsum) as f32 } else { 0.0 };
            }
        }
    }
    out
}

fn image_files(dir: &Path) -> Result<BTreeMap<String, PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|source| EvalError::Io { path: dir.into(), source })?;
    let mut out = BTreeMap::new();
    for entry in rd {
        let entry = entry.map_err(|source| EvalError::Io { path: dir.into(), source })?;
        let p = entry.path();
        let ext = p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) || !p.is_file() {
            continue;
        }
        if let Some(stem) = p.file_stem().and_then(|s| s.to_str()) {
            // prefer PNG when a stem exists twice
            let replace = match out.get(stem) {
                None => true,
                Some(old) => ext.as_deref() == Some("png") && old != &p,
            };
            if replace {
                out.insert(stem.to_string(), p);
            }
        }
    }
    Ok(out)
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    if n == 0 {
        None
    } else {
        Some(s / n as f64)
    }
}

/// Scores every render in `renders` against the ground-truth image of the same name (stem) in `gt`
/// (e.g. a synth scene's `gt/right_sharp/`), and over the moving region where `masks` (e.g.
/// `gt/masks_right/`) holds a mask of that name. A ground truth of another size is resized to the
/// render's with area averaging, as D²RF's eval does. Every render needs a ground truth; ground
/// truths without a render are listed in `missing_renders`.
pub fn evaluate_renders(renders: &Path, gt: &Path, masks: Option<&Path>) -> Result<EvalReport> {
    let rfiles = image_files(renders)?;
    let gfiles = image_files(gt)?;
    let mfiles = match masks {
        Some(m) => image_files(m)?,
        None => BTreeMap::new(),
    };
    if rfiles.is_empty() {
        return Err(EvalError::Input { path: renders.into(), msg: "no PNG or JPEG renders".into() });
    }
    let mut notes = vec![LPIPS_NOTE.to_string()];
    let mut frames = Vec::new();
    let mut resized = 0usize;
    for (stem, rpath) in &rfiles {
        let gpath = gfiles.get(stem).ok_or_else(|| EvalError::Input {
            path: rpath.clone(),
            msg: format!("no ground truth named {stem}.png/.jpg in {}", gt.display()),
        })?;
        let r = read_rgb(rpath)?;
        let mut g = read_rgb(gpath)?;
        let (h, w, _) = r.dim();
        if g.dim().0 != h || g.dim().1 != w {
            g = resize_area(&g, h, w);
            resized += 1;
        }
        let p = psnr(r.view(), g.view(), None)?;
        let s = ssim(r.view(), g.view(), None)?;
        let (mut pd, mut sd) = (None, None);
        if let Some(mpath) = mfiles.get(stem) {
            let m = read_mask(mpath)?;
            if m.dim() != (h, w) {
                return Err(EvalError::Input {
                    path: mpath.clone(),
                    msg: format!("mask is {}x{}, render is {}x{}", m.dim().1, m.dim().0, w, h),
                });
            }
            if m.iter().any(|&v| v) {
                pd = Some(psnr(r.view(), g.view(), Some(m.view()))?);
                sd = Some(ssim(r.view(), g.view(), Some(m.view()))?);
            }
        }
        frames.push(FrameScore { name: stem.clone(), psnr: p, ssim: s, psnr_dynamic: pd, ssim_dynamic: sd, lpips: None });
    }
    if resized > 0 {
        notes.push(format!("{resized} ground-truth frame(s) resized to the render size (area averaging)"));
    }
    if masks.is_some() && frames.iter().all(|f| f.psnr_dynamic.is_none()) {
        notes.push("no frame has a non-empty mask: no dynamic-region scores".into());
    }
    let missing_renders: Vec<String> = gfiles.keys().filter(|k| !rfiles.contains_key(*k)).cloned().collect();
    let mean = MeanScore {
        frames: frames.len(),
        psnr: mean(frames.iter().map(|f| f.psnr)).unwrap_or(f64::NAN),
        ssim: mean(frames.iter().map(|f| f.ssim)).unwrap_or(f64::NAN),
        dynamic_frames: frames.iter().filter(|f| f.psnr_dynamic.is_some()).count(),
        psnr_dynamic: mean(frames.iter().filter_map(|f| f.psnr_dynamic)),
        ssim_dynamic: mean(frames.iter().filter_map(|f| f.ssim_dynamic)),
        lpips: None,
    };
    Ok(EvalReport {
        renders: renders.into(),
        gt: gt.into(),
        masks: masks.map(Path::to_path_buf),
        frames,
        mean,
        lpips: None,
        missing_renders,
        notes,
    })
}
