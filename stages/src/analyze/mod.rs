//! `analyze`: measures the clip and decides what its training does not need.
//!
//! Inputs: `frames` (the defocus estimate, [`blur`]), `flow` (mover speed, near-duplicate
//! neighbours), `sfm` (parallax; its rotation-only check; the near bound), `masks` (the moving
//! fraction) and `depth` (with the frames' blur, the thin lens: [`lens`]).
//! Artifact: `decisions.json` ([`DecisionsFile`]): every measurement, every decision with its
//! setting (`auto`, or the user's `--set analyze.<decision>=on|off`) and its reason in one
//! sentence. `train` reads it through [`Decisions`] and applies it to its config:
//! - `blur` off (a sharp clip): no blur kernel and no lens fit, pinhole training (`no-defocus`);
//! - `lens` estimated: the estimated lens (c and every frame's focus) is held and the lens fit
//!   skipped (`kernel.lens_fit.hold_estimate`), or the fit's c starts from the estimate;
//! - `dynamic` off (nothing moves): one static field, no blend, no cross-time rendering, no
//!   scene-flow or optical-flow losses (`static_only`);
//! - `parallax` low: nothing is switched off; a warning says what to expect and what to do.
//! - `redundancy` is reported (near-duplicate neighbours); nothing is dropped.

pub mod blur;
pub mod lens;
pub mod measure;

use std::path::{Path, PathBuf};

use d2rf_models::{Ablation, FixedLens, TrainConfig};
use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::common::params::{resolve_params, PlanFiles, StageParams};
use crate::frames::FramesIndex;
use measure::{Camera, Defocus, Motion, Redundancy};

pub struct Analyze;

/// A decision's setting: `auto` follows the measurement, `on`/`off` override it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Switch {
    #[default]
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalyzeParams {
    /// The blur model (kernel and lens fit); auto: off when the frames measure sharp.
    pub blur: Switch,
    /// The dynamic field with its cross-time and flow losses; auto: off when nothing moves.
    pub dynamic: Switch,
    /// The lens from the frames' blur against their depth (`lens::fit`), held or the lens fit's
    /// start (`train.kernel.lens_fit.hold_estimate`); auto: where there is an estimate; off: the
    /// preset's lens fit.
    pub lens: Switch,
    /// A clip whose blur (CoC radius, px) is below this is sharp.
    pub sharp_below_px: f64,
    /// A clip whose mean moving fraction is below this, and no frame's above
    /// `static_frame_below`, is static.
    pub static_below: f64,
    pub static_frame_below: f64,
    /// A baseline ratio (path extent / scene depth) below this is low parallax.
    pub low_parallax_below: f64,
    /// Neighbours whose median flow is below this (px) are near-duplicates.
    pub duplicate_below_px: f64,
    /// A blur that changes by more than max(`focus_pull_px`, 35 % of the blur) over the clip is a
    /// focus pull.
    pub focus_pull_px: f64,
    /// Frames measured for the defocus estimate (evenly spaced).
    pub max_frames: usize,
}

impl Default for AnalyzeParams {
    fn default() -> Self {
        AnalyzeParams {
            blur: Switch::Auto,
            dynamic: Switch::Auto,
            lens: Switch::Auto,
            sharp_below_px: 1.5,
            static_below: 0.005,
            static_frame_below: 0.02,
            low_parallax_below: 0.05,
            duplicate_below_px: 0.25,
            focus_pull_px: 1.5,
            max_frames: 32,
        }
    }
}

impl StageParams for AnalyzeParams {
    fn validate(&self) -> Result<(), StageError> {
        let positive = [
            ("sharp_below_px", self.sharp_below_px),
            ("static_below", self.static_below),
            ("static_frame_below", self.static_frame_below),
            ("low_parallax_below", self.low_parallax_below),
            ("duplicate_below_px", self.duplicate_below_px),
            ("focus_pull_px", self.focus_pull_px),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v >= 0.0) {
                return Err(StageError::Params(format!("analyze: {k} must be ≥ 0, got {v}")));
            }
        }
        if self.max_frames == 0 {
            return Err(StageError::Params("analyze: max_frames must be > 0".into()));
        }
        Ok(())
    }
}

/// Every measurement of the clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measurements {
    pub defocus: Defocus,
    /// Whether the blur changes over the clip (a focus pull).
    pub focus_pull: bool,
    /// The thin lens the blur and the depth imply (None: too few tiles, or a depth without the
    /// cameras' scale; `lens_note` says which).
    #[serde(default)]
    pub lens: Option<lens::LensEstimate>,
    #[serde(default)]
    pub lens_note: Option<String>,
    pub motion: Motion,
    pub camera: Camera,
    pub redundancy: Redundancy,
}

/// One decision: its name, what it came to, how it was set and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub name: String,
    /// `on`/`off` for a switch, `ok`/`low` for parallax, `ok`/`redundant` for redundancy.
    pub value: String,
    /// `auto`, or `set` where the user's `--set analyze.<name>=…` decided.
    pub setting: String,
    pub reason: String,
}

/// `decisions.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionsFile {
    pub measurements: Measurements,
    pub decisions: Vec<Decision>,
}

/// What `train` takes from the analyze artifact.
#[derive(Debug, Clone, PartialEq)]
pub struct Decisions {
    pub blur: bool,
    pub dynamic: bool,
    pub low_parallax: bool,
    /// The lens estimate the lens fit starts from (decision `lens` = `estimated`).
    pub lens: Option<lens::LensEstimate>,
    pub all: Vec<Decision>,
}

impl Decisions {
    pub const FILE: &'static str = "decisions.json";

    /// Reads the analyze artifact's `decisions.json`.
    pub fn read(artifact: &Path) -> Result<Self, StageError> {
        let path = artifact.join(Self::FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| StageError::io(format!("reading {}", path.display()), e))?;
        let file: DecisionsFile = serde_json::from_str(&text).map_err(|e| StageError::input(&path, format!("invalid decisions.json: {e}")))?;
        Ok(Self::from_file(file))
    }

    /// The decisions whose value differs, as `decision changed: blur on → off`; `None` when
    /// every decision is the same (only a measurement moved).
    pub fn changes(old: &Decisions, new: &Decisions) -> Option<String> {
        let changed: Vec<String> = new
            .all
            .iter()
            .filter_map(|d| {
                let before = old.all.iter().find(|o| o.name == d.name).map_or("(none)", |o| o.value.as_str());
                (before != d.value).then(|| format!("{} {before} → {}", d.name, d.value))
            })
            .collect();
        (!changed.is_empty()).then(|| format!("decision changed: {}", changed.join(", ")))
    }

    pub fn from_file(file: DecisionsFile) -> Self {
        let value = |name: &str| file.decisions.iter().find(|d| d.name == name).map(|d| d.value.as_str());
        Decisions {
            blur: value("blur") != Some("off"),
            dynamic: value("dynamic") != Some("off"),
            low_parallax: value("parallax") == Some("low"),
            lens: file.measurements.lens.filter(|_| value("lens") == Some("estimated")),
            all: file.decisions,
        }
    }

    /// Applies the decisions to a training config for the training frames at `frames` in the
    /// frames index; returns one line per change (or per decision that a config setting keeps
    /// from applying).
    pub fn apply(&self, cfg: &mut TrainConfig, frames: &[usize]) -> Vec<String> {
        let mut notes = Vec::new();
        if !self.blur {
            match cfg.ablation {
                Ablation::Full => {
                    cfg.ablation = Ablation::NoDefocus;
                    notes.push("blur off: pinhole training, no blur kernel, no lens fit (ablation no-defocus)".into());
                }
                Ablation::NoDefocus => {}
                other => notes.push(format!("blur off not applied: the config's ablation {other:?} keeps its kernel")),
            }
        }
        if let (Some(l), true) = (&self.lens, self.blur) {
            let fit = &cfg.kernel.lens_fit;
            let to_c = |radius_px: f64| 2.0 * radius_px * l.width as f64 / cfg.kernel.reference_width as f64;
            if cfg.lens_fit_run().is_none() {
                notes.push("lens estimate not applied: the config fits no lens of its own (kernel.lens_fit.steps = 0 or a lens given)".into());
            } else if fit.hold_estimate {
                let focus: Vec<f32> = l.focus_at(frames).into_iter().map(|d| d.clamp(0.01, 0.99) as f32).collect();
                notes.push(format!("lens: the estimate held (c {:.2} px, focus {:.2} → {:.2}); no lens fit", l.coc_px, focus.first().unwrap_or(&0.5), focus.last().unwrap_or(&0.5)));
                cfg.kernel.lens = Some(FixedLens { coc_px: l.coc_px as f32, focus });
            } else {
                // The fit's c starts at 2 · radius_px · width / reference_width: at least at the
                // preset's start, as the fit comes down onto a lens better than it climbs up to one.
                let preset = to_c(fit.radius_px as f64);
                let start = l.coc_px.max(preset);
                cfg.kernel.lens_fit.radius_px = (start / to_c(1.0)) as f32;
                notes.push(format!("lens: the fit starts at c {start:.2} px (estimated {:.2} px; the preset's start {preset:.2} px)", l.coc_px));
            }
        }
        if !self.dynamic {
            if cfg.ablation == Ablation::NoStatic {
                notes.push("dynamic off not applied: the config's ablation no-static has no static field".into());
            } else if !cfg.static_only {
                cfg.static_only = true;
                notes.push("dynamic off: one static field, no blend, no cross-time rendering, no scene-flow or flow losses".into());
            }
        }
        notes
    }
}

/// The decisions the measurements lead to under `p`.
pub fn decide(m: &Measurements, p: &AnalyzeParams) -> Vec<Decision> {
    let switch = |name: &str, setting: Switch, auto_on: bool, why: String, set_why: &str| -> Decision {
        let (on, setting_name, reason) = match setting {
            Switch::Auto => (auto_on, "auto", why),
            Switch::On => (true, "set", format!("set on by analyze.{name}=on ({set_why})")),
            Switch::Off => (false, "set", format!("set off by analyze.{name}=off ({set_why})")),
        };
        Decision { name: name.into(), value: if on { "on" } else { "off" }.into(), setting: setting_name.into(), reason }
    };
    let d = &m.defocus;
    let sharp = d.blur_px < p.sharp_below_px;
    let blur_why = if sharp {
        format!("the frames measure sharp (blur {:.2} px CoC < {} px): no blur kernel, no lens fit, pinhole training", d.blur_px, p.sharp_below_px)
    } else if m.focus_pull {
        format!("the frames are defocused (blur {:.2} px CoC) and the focus changes over the clip (by {:.2} px): the blur kernel and the lens are kept", d.blur_px, d.variation_px)
    } else {
        format!("the frames are defocused (blur {:.2} px CoC, constant focus): the blur kernel and the lens are kept", d.blur_px)
    };
    let blur = switch("blur", p.blur, !sharp, blur_why, &format!("measured {:.2} px", d.blur_px));
    let lens = match (&m.lens, p.lens, blur.value == "on") {
        (_, _, false) => Decision { name: "lens".into(), value: "none".into(), setting: "auto".into(), reason: "blur off: no lens".into() },
        (_, Switch::Off, true) => Decision { name: "lens".into(), value: "preset".into(), setting: "set".into(), reason: "set off by analyze.lens=off: the preset's lens fit".into() },
        (Some(l), _, true) => {
            let (first, last) = (l.focus.first().copied().unwrap_or(f64::NAN), l.focus.last().copied().unwrap_or(f64::NAN));
            Decision {
                name: "lens".into(),
                value: "estimated".into(),
                setting: if p.lens == Switch::On { "set" } else { "auto" }.into(),
                reason: format!(
                    "the blur of {} tiles against their depth fits a thin lens of c {:.2} px with the focus at disparity {first:.2} → {last:.2} (median residual {:.2} px): training uses it",
                    l.tiles, l.coc_px, l.residual_px
                ),
            }
        }
        (None, _, true) => Decision {
            name: "lens".into(),
            value: "preset".into(),
            setting: "auto".into(),
            reason: format!("no lens estimate ({}): the preset's lens fit", m.lens_note.as_deref().unwrap_or("not measured")),
        },
    };
    let mo = &m.motion;
    let still = mo.moving_fraction < p.static_below && mo.max_frame_moving_fraction < p.static_frame_below;
    let dyn_why = if still {
        format!(
            "nothing moves ({:.2} % moving pixels on average, at most {:.2} % in a frame): one static field, no dynamic field, cross-time rendering or flow losses",
            100.0 * mo.moving_fraction,
            100.0 * mo.max_frame_moving_fraction
        )
    } else {
        format!("{:.2} % of the pixels move on average (at most {:.2} % in a frame): the dynamic field is kept", 100.0 * mo.moving_fraction, 100.0 * mo.max_frame_moving_fraction)
    };
    let dynamic = switch("dynamic", p.dynamic, !still, dyn_why, &format!("measured {:.2} % moving", 100.0 * mo.moving_fraction));
    let c = &m.camera;
    let low = c.baseline_ratio.is_some_and(|r| r < p.low_parallax_below);
    let parallax = Decision {
        name: "parallax".into(),
        value: if low { "low" } else { "ok" }.into(),
        setting: "auto".into(),
        reason: match c.baseline_ratio {
            Some(r) if low => format!(
                "warning: the camera moves little for the scene's depth (baseline/depth {r:.3} < {}): novel views far from the camera path will be poor; film with a sideways move of at least a tenth of the subject's distance, or render near the path",
                p.low_parallax_below
            ),
            Some(r) => format!("the camera path gives parallax (baseline/depth {r:.3} ≥ {})", p.low_parallax_below),
            None => "no baseline could be measured from the cameras".into(),
        },
    };
    let r = &m.redundancy;
    let redundancy = Decision {
        name: "redundancy".into(),
        value: if r.near_duplicate_pairs > 0 { "redundant" } else { "ok" }.into(),
        setting: "auto".into(),
        reason: format!("{} of {} neighbouring pairs move less than {} px (near-duplicates); every frame is kept here; the frames stage drops those in which nothing changes (frames.duplicate_below)", r.near_duplicate_pairs, r.pair_flow_px.len(), p.duplicate_below_px),
    };
    vec![blur, lens, dynamic, parallax, redundancy]
}

/// The upstream artifacts the analysis reads.
pub struct Inputs {
    pub frames: PathBuf,
    pub flow: PathBuf,
    pub sfm: PathBuf,
    pub masks: PathBuf,
    pub depth: PathBuf,
}

impl Inputs {
    /// The artifacts as sub-folders of `dir` named after their stages.
    pub fn in_folder(dir: &Path) -> Self {
        Inputs { frames: dir.join("frames"), flow: dir.join("flow"), sfm: dir.join("sfm"), masks: dir.join("masks"), depth: dir.join("depth") }
    }
}

/// Measures the clip of the upstream artifacts.
pub fn measure(i: &Inputs, p: &AnalyzeParams) -> Result<Measurements, StageError> {
    let index = FramesIndex::read(&i.frames)?;
    let tiles = measure::frame_tiles(&i.frames, &index, p.max_frames)?;
    let defocus = measure::defocus(&tiles);
    let focus_pull = defocus.variation_px > p.focus_pull_px.max(0.35 * defocus.blur_px) && defocus.blur_px >= p.sharp_below_px;
    let (motion, redundancy) = measure::motion_and_redundancy(&index, &i.flow, &i.masks, p.duplicate_below_px)?;
    // δ = near/z needs the disparity in the cameras' scale: the classical depth's (and a bench's
    // ground truth), not a monocular model's relative one.
    let method = std::fs::read(i.depth.join("summary.json")).ok().and_then(|b| serde_json::from_slice::<Value>(&b).ok()).and_then(|v| v["method"].as_str().map(str::to_string));
    let near = crate::common::pose_files::PosesArtifact(&i.sfm).cameras().ok().and_then(|c| c.bounds).map(|b| b.iter().map(|x| x[0]).fold(f64::INFINITY, f64::min)).filter(|n| n.is_finite() && *n > 0.0);
    let (lens, lens_note) = match (method.as_deref(), near) {
        (Some("onnx"), _) => (None, Some("the depth is a monocular model's relative disparity, not in the cameras' scale".to_string())),
        (_, None) => (None, Some("the cameras have no depth bounds".to_string())),
        (_, Some(near)) => match measure::lens(&tiles, &index, &i.depth, &i.masks, near)? {
            Some(l) => (Some(l), None),
            None => (None, Some(format!("fewer than {} textured static tiles with depth", lens::MIN_TILES))),
        },
    };
    Ok(Measurements { defocus, focus_pull, lens, lens_note, motion, camera: measure::camera(&i.sfm)?, redundancy })
}

impl Stage for Analyze {
    fn name(&self) -> &'static str {
        "analyze"
    }
    fn version(&self) -> u32 {
        2
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "flow", "sfm", "masks", "depth"]
    }
    fn default_params(&self) -> Value {
        AnalyzeParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<AnalyzeParams>(self.name(), params, files)
    }
    fn about(&self) -> &'static str {
        "measures blur, motion, parallax and redundancy; decides what training skips (decisions.json)"
    }
    fn describe_change(&self, old: &Path, new: &Path) -> Option<String> {
        Decisions::changes(&Decisions::read(old).ok()?, &Decisions::read(new).ok()?)
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: AnalyzeParams = ctx.params()?;
        ctx.progress.set_message("measuring");
        let input = |name: &str| ctx.input(name).map(Path::to_path_buf);
        let inputs = Inputs { frames: input("frames")?, flow: input("flow")?, sfm: input("sfm")?, masks: input("masks")?, depth: input("depth")? };
        let m = measure(&inputs, &p)?;
        let file = DecisionsFile { decisions: decide(&m, &p), measurements: m };
        let mut text = serde_json::to_string_pretty(&file).expect("decisions serialise");
        text.push('\n');
        let path = ctx.out_dir.join(Decisions::FILE);
        std::fs::write(&path, text).map_err(|e| StageError::io(format!("writing {}", path.display()), e))
    }
}

#[cfg(test)]
mod tests {
    use super::{Decision, Decisions};

    fn decisions(blur: &str, dynamic: &str) -> Decisions {
        let d = |name: &str, value: &str| Decision { name: name.into(), value: value.into(), setting: "auto".into(), reason: String::new() };
        Decisions { blur: blur == "on", dynamic: dynamic == "on", low_parallax: false, lens: None, all: vec![d("blur", blur), d("dynamic", dynamic)] }
    }

    /// What train's stale reason says when the analysis changed its mind.
    #[test]
    fn a_changed_decision_is_named_with_both_values() {
        assert_eq!(Decisions::changes(&decisions("on", "on"), &decisions("off", "on")).as_deref(), Some("decision changed: blur on → off"));
        assert_eq!(Decisions::changes(&decisions("on", "on"), &decisions("on", "on")), None);
    }
}
