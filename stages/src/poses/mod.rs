//! `poses` stage: camera poses, second pass — SfM with the moving regions masked, only when enough
//! of the scene moves (the masks' `moving_fraction`); else the sfm result, as it is. Writes the
//! poses artifact ([`crate::common::pose_files`]).

use d2rf_pipeline::{Stage, StageContext, StageError};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::common::params::{resolve_params, PlanFiles, StageParams};
use crate::common::pose_files::{copy_pose_files, write_json, PosesArtifact, POSE_FILES};
use crate::frames::FramesIndex;
use crate::masks::MasksArtifact;
use crate::sfm::{run_pass, SfmParams};

pub struct Poses;

/// Params of the `poses` stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PosesParams {
    /// The masked second pass runs only when the masks' `moving_fraction` is at least this; else the
    /// sfm result is reused.
    pub min_moving_fraction: f64,
    /// When the masked pass fails, keep the unmasked result (noted in the summary) instead of failing.
    pub fall_back_to_unmasked: bool,
}

impl Default for PosesParams {
    fn default() -> Self {
        PosesParams { min_moving_fraction: 0.02, fall_back_to_unmasked: true }
    }
}

impl StageParams for PosesParams {
    fn validate(&self) -> Result<(), StageError> {
        Ok(())
    }
}

impl Stage for Poses {
    fn name(&self) -> &'static str {
        "poses"
    }
    fn version(&self) -> u32 {
        3
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["frames", "sfm", "masks"]
    }
    fn default_params(&self) -> Value {
        PosesParams::default().to_json()
    }
    fn resolve_params(&self, params: &Value, files: &PlanFiles) -> Result<Value, String> {
        resolve_params::<PosesParams>(self.name(), params, files)
    }
    /// The masked pass is sfm's worker.
    fn python_workers(&self) -> &'static [&'static str] {
        &["sfm"]
    }
    fn about(&self) -> &'static str {
        "camera poses, second pass: SfM with moving regions masked when enough moves (else the sfm result)"
    }
    fn run(&self, ctx: &StageContext) -> Result<(), StageError> {
        let p: PosesParams = ctx.params()?;
        let sfm_dir = ctx.input("sfm")?;
        let sfm_summary = PosesArtifact(sfm_dir).summary()?;
        let moving = MasksArtifact(ctx.input("masks")?).moving_fraction()?;
        let reuse = |why: &str, extra: Value| -> Result<(), StageError> {
            copy_pose_files(sfm_dir, ctx.out_dir)?;
            let mut s = sfm_summary.clone();
            s["pass"] = json!("reused_sfm");
            s["reused_because"] = json!(why);
            s["moving_fraction"] = json!(moving);
            if let (Some(o), Some(e)) = (s.as_object_mut(), extra.as_object()) {
                for (k, v) in e {
                    o.insert(k.clone(), v.clone());
                }
            }
            write_json(&ctx.out_dir.join("summary.json"), &s)
        };
        if sfm_summary.get("source").and_then(Value::as_str) == Some("import") {
            return reuse("the cameras were given (--poses)", json!({}));
        }
        let Some(mf) = moving else {
            return reuse("the masks artifact has no moving_fraction", json!({}));
        };
        if mf < p.min_moving_fraction {
            return reuse(&format!("moving_fraction {mf:.4} < min_moving_fraction {}", p.min_moving_fraction), json!({}));
        }
        // The masked pass uses exactly the settings of the unmasked one.
        let sp: SfmParams = match sfm_summary.get("params") {
            Some(v) => serde_json::from_value(v.clone())
                .map_err(|e| StageError::Internal(format!("sfm summary.json params: {e}")))?,
            None => SfmParams::default(),
        };
        let frames = FramesIndex::read(ctx.input("frames")?)?;
        let registered = |s: &Value| s.get("registered").and_then(Value::as_u64).unwrap_or(0);
        match run_pass(ctx, &frames, &sp, true, json!({"pass": "masked", "moving_fraction": mf})) {
            Ok(()) => {
                // The masked pass must not end worse than the unmasked one.
                let masked = registered(&PosesArtifact(ctx.out_dir).summary()?);
                let unmasked = registered(&sfm_summary);
                if masked >= unmasked {
                    return Ok(());
                }
                for f in POSE_FILES {
                    let _ = std::fs::remove_file(ctx.out_dir.join(f));
                }
                reuse(&format!("the masked pass registered fewer frames ({masked}, unmasked {unmasked})"), json!({"masked_registered": masked}))
            }
            Err(StageError::Worker(e)) if p.fall_back_to_unmasked => {
                for f in POSE_FILES {
                    let _ = std::fs::remove_file(ctx.out_dir.join(f));
                }
                reuse("the masked pass failed", json!({"masked_pass_error": e.to_string()}))
            }
            Err(e) => Err(e),
        }
    }
}

