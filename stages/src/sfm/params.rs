//! The `sfm` stage's params: the pycolmap settings and the retry ladder.

use d2rf_pipeline::StageError;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::common::params::StageParams;

/// One rung of the retry ladder: overrides of the base settings (unset = base).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LadderRung {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// `sift` (COLMAP's features and matching) or `tracks` (points followed by optical flow;
    /// `overlap` frames apart at most; `matching` unused).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub features: Option<String>,
    /// `sequential` or `exhaustive`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matching: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overlap: Option<u32>,
    /// `incremental` or `global` (GLOMAP, pycolmap's global_mapping).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mapper: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_num_features: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_threshold: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feature_min_size: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_min_tri_angle: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_min_num_inliers: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub abs_pose_min_num_inliers: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub abs_pose_min_inlier_ratio: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_num_matches: Option<u32>,
    /// Map every k-th frame first, then register the rest (0/1: off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub subsample_init: Option<u32>,
    /// Added to `seed` for this rung.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed_offset: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub filter_min_tri_angle: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_model_size: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focal_factor: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refine_focal: Option<bool>,
    /// Refine the lens distortion (k1) in bundle adjustment (default true; false keeps it at 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refine_distortion: Option<bool>,
    /// The mapper's time limit for this rung, seconds (unset: `max_runtime_s`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_runtime_s: Option<f64>,
}

/// Params of the `sfm` stage (and of the masked pass of `poses`, which reuses them).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SfmParams {
    /// Shared camera model: SIMPLE_RADIAL (default), PINHOLE or SIMPLE_PINHOLE.
    pub camera_model: String,
    /// Known intrinsics `[fx, fy, cx, cy]` at the frames' resolution: a fixed PINHOLE camera.
    pub intrinsics: Option<[f64; 4]>,
    /// The lens's 35 mm-equivalent focal length in mm, as cameras and phones state it (a phone's
    /// main camera: 24–28 mm): the focal is held at it in every rung. None: unknown, `focal_factor`
    /// is the prior. A short clip's frames cannot tell the focal (RESULTS.md, "poses").
    pub focal_35mm: Option<f64>,
    /// Initial focal as a factor of the longer image side (0.9 ≈ 58° horizontal field of view).
    pub focal_factor: f64,
    /// Refine the focal in bundle adjustment in the first rung (false: keep `focal_factor`'s focal
    /// there; the later, relaxed rungs refine it). Sideways pans leave the focal weakly determined.
    pub refine_focal: bool,
    pub seed: u64,
    /// Sequential matching window (frames).
    pub overlap: u32,
    pub max_num_features: u32,
    /// SIFT peak threshold (lower: more features on blurred frames).
    pub peak_threshold: f64,
    /// Frames are upsampled by an integer factor for SIFT until the longer side reaches this.
    pub feature_min_size: u32,
    /// A rung succeeds when at least this fraction of the frames registers; below it after the last
    /// rung, the stage fails.
    pub min_registered: f64,
    /// Camera path extent / median scene depth below which a reconstruction counts as degenerate
    /// (rotation-only or static camera).
    pub min_baseline_ratio: f64,
    /// Before any mapping: a clip whose feature motion a pure camera rotation explains to below this
    /// (px, median over the matches of the frames farthest apart) has no parallax, and the stage
    /// fails at once with advice. A rotating camera measures ~0.2 px; a sideways pan over a far
    /// wall with a few near objects can measure under 0.5 px.
    pub min_parallax_px: f64,
    /// Growth of the moving-region masks (pixels) before features are dropped there.
    pub mask_dilate: u32,
    /// Quality gate of a rung's reconstruction (a video's camera moves smoothly, and its lens is a
    /// plausible one): at most this fraction of the registered frames may jump off the camera path
    /// (those few are dropped; more fail the rung), and at most this fraction may share another
    /// frame's camera centre, as a collapsed reconstruction's do…
    pub max_path_outliers: f64,
    /// …the focal must lie in [min_focal_factor, max_focal_factor] × the longer image side, and the
    /// radial distortion |k1| (SIMPLE_RADIAL, normalised coordinates) at most `max_abs_k1` (both
    /// unchecked with known `intrinsics`).
    pub min_focal_factor: f64,
    pub max_focal_factor: f64,
    pub max_abs_k1: f64,
    /// …and the camera path must show in the frames: a baseline of b × the scene's depth shows as
    /// about b × focal px of parallax; where a pure rotation explains the frames' motion to less than
    /// this share of that (the parallax check's residual), the path is one the frames do not support
    /// (a camera that turns, over a flat or weakly textured scene, mistaken for one that moves).
    /// The suite's tuning half (`d2rf bench suite --stages poses`): weak-still's wrong path
    /// (baseline 0.46 of the depth, truth 0.003) at 0.015, the 21 others measured at ≥ 0.08.
    pub min_parallax_share: f64,
    /// No further rung starts after this many seconds of the ladder (None: no limit). The one
    /// input besides the frames and params that can change the result: a rerun on a slower machine
    /// may stop the ladder at another rung (the summary's attempts say where it stopped).
    pub time_budget_s: Option<f64>,
    /// Threads of pycolmap with `reproducible` false (-1: all).
    pub num_threads: i32,
    /// pycolmap on one thread, so that a rerun on the same frames gives the same cameras bit for
    /// bit (with several, its extraction order, matching draws and mapping vary from run to run).
    /// False: `num_threads` threads, faster on many cores, not reproducible.
    pub reproducible: bool,
    /// Time limit of one mapping run (None: none). Like `time_budget_s`, a wall-clock limit.
    pub max_runtime_s: Option<f64>,
    /// The retry ladder (empty: the built-in one, `DEFAULT_LADDER` in worker.py).
    pub ladder: Vec<LadderRung>,
    /// With `--poses`: triangulate points from the given cameras (for points.ply and the depth bounds
    /// a transforms.json lacks).
    pub triangulate_imported: bool,
}

impl Default for SfmParams {
    fn default() -> Self {
        SfmParams {
            camera_model: "SIMPLE_RADIAL".into(),
            intrinsics: None,
            focal_35mm: None,
            focal_factor: 0.9,
            refine_focal: false,
            seed: 0,
            overlap: 15,
            max_num_features: 8192,
            peak_threshold: 0.001,
            feature_min_size: 320,
            min_registered: 0.9,
            min_baseline_ratio: 0.01,
            min_parallax_px: 0.3,
            mask_dilate: 2,
            max_path_outliers: 0.1,
            min_focal_factor: 0.4,
            max_focal_factor: 3.0,
            max_abs_k1: 0.25,
            min_parallax_share: 0.035,
            time_budget_s: Some(300.0),
            num_threads: -1,
            reproducible: true,
            max_runtime_s: None,
            ladder: Vec::new(),
            triangulate_imported: true,
        }
    }
}

impl StageParams for SfmParams {
    fn validate(&self) -> Result<(), StageError> {
        let bad = |m: String| Err(StageError::Params(format!("sfm: {m}")));
        if !matches!(self.camera_model.as_str(), "SIMPLE_RADIAL" | "PINHOLE" | "SIMPLE_PINHOLE") {
            return bad(format!("camera_model {} (SIMPLE_RADIAL, PINHOLE or SIMPLE_PINHOLE)", self.camera_model));
        }
        if !(self.min_registered > 0.0 && self.min_registered <= 1.0) {
            return bad(format!("min_registered {} must be in (0, 1]", self.min_registered));
        }
        if !(self.focal_factor.is_finite() && self.focal_factor > 0.05 && self.focal_factor < 20.0) {
            return bad(format!("focal_factor {} must be in (0.05, 20)", self.focal_factor));
        }
        if let Some(f) = self.focal_35mm {
            if !(f.is_finite() && (4.0..=2000.0).contains(&f)) {
                return bad(format!("focal_35mm {f} must be a 35 mm-equivalent focal length in mm, 4–2000"));
            }
            if self.intrinsics.is_some() {
                return bad("focal_35mm and intrinsics both given: give one".into());
            }
        }
        if !(0.0..1.0).contains(&self.max_path_outliers) {
            return bad(format!("max_path_outliers {} must be in [0, 1)", self.max_path_outliers));
        }
        if !(self.min_focal_factor >= 0.0 && self.min_focal_factor < self.max_focal_factor) {
            return bad(format!("min_focal_factor {} must be ≥ 0 and below max_focal_factor {}", self.min_focal_factor, self.max_focal_factor));
        }
        if !(self.min_parallax_px >= 0.0) {
            return bad(format!("min_parallax_px {} must be ≥ 0", self.min_parallax_px));
        }
        if !(self.max_abs_k1 >= 0.0) {
            return bad(format!("max_abs_k1 {} must be ≥ 0", self.max_abs_k1));
        }
        if !(0.0..=1.0).contains(&self.min_parallax_share) {
            return bad(format!("min_parallax_share {} must be in [0, 1] (0: unchecked)", self.min_parallax_share));
        }
        if let Some(t) = self.time_budget_s {
            if !(t.is_finite() && t > 0.0) {
                return bad(format!("time_budget_s {t} must be a positive number of seconds"));
            }
        }
        if let Some(i) = self.intrinsics {
            if i.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                return bad(format!("intrinsics {i:?} must be positive numbers [fx, fy, cx, cy]"));
            }
        }
        for r in &self.ladder {
            if let Some(f) = &r.features {
                if f != "sift" && f != "tracks" {
                    return bad(format!("ladder features {f} (sift or tracks)"));
                }
            }
            if let Some(m) = &r.matching {
                if m != "sequential" && m != "exhaustive" {
                    return bad(format!("ladder matching {m} (sequential or exhaustive)"));
                }
            }
            if let Some(m) = &r.mapper {
                if m != "incremental" && m != "global" {
                    return bad(format!("ladder mapper {m} (incremental or global)"));
                }
            }
        }
        Ok(())
    }
}

impl SfmParams {
    /// The worker's params (mode sfm).
    pub(crate) fn worker_params(&self, use_masks: bool) -> Value {
        let mut v = serde_json::to_value(self).expect("params serialise");
        v["mode"] = json!("sfm");
        // The `tracks` rungs follow points with the flow stage's default DIS.
        v["tracks_dis"] = serde_json::to_value(crate::flow::flow_dis_default()).expect("params serialise");
        v["use_masks"] = json!(use_masks);
        if self.intrinsics.is_some() {
            v["camera_model"] = json!("PINHOLE");
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_known_lens_is_a_plausible_focal_length_and_not_given_twice() {
        let lens = |f: f64| SfmParams { focal_35mm: Some(f), ..SfmParams::default() };
        assert!(lens(26.0).validate().is_ok());
        for f in [0.0, 2.0, f64::NAN, 5000.0] {
            assert!(lens(f).validate().is_err(), "{f}");
        }
        let both = SfmParams { intrinsics: Some([100.0, 100.0, 80.0, 45.0]), ..lens(26.0) };
        assert!(both.validate().unwrap_err().to_string().contains("give one"));
    }
}
