//! The static and the dynamic field: what a representation's auxiliary channels mean and their
//! bounded activations (paper eq. 11–12).

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::{Field, MlpConfig, MlpField, PlaneConfig, PlaneField};
use crate::error::Result;
use crate::params::ParamBuilder;

/// Static samples: colour, density, blend weight b (the dynamic share; NSFF's `w_linear`).
#[derive(Debug, Clone)]
pub struct StaticSample {
    pub rgb: Tensor,   // (N, 3) in (0, 1)
    pub sigma: Tensor, // (N, 1) ≥ 0
    pub blend: Tensor, // (N, 1) in (0, 1)
}

/// Dynamic samples at time t.
#[derive(Debug, Clone)]
pub struct DynamicSample {
    pub rgb: Tensor,      // (N, 3)
    pub sigma: Tensor,    // (N, 1)
    pub sf_bwd: Tensor,   // (N, 3) NDC displacement t → t−1, tanh-bounded
    pub sf_fwd: Tensor,   // (N, 3) NDC displacement t → t+1
    pub prob_bwd: Tensor, // (N, 1) disocclusion weight toward t−1, sigmoid
    pub prob_fwd: Tensor, // (N, 1)
}

/// How raw density becomes σ ≥ 0 (after the training noise is added to the raw value).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DensityActivation {
    /// ReLU, as NSFF and D2RF. Without `raw_noise_std` a region can die (σ = 0 with no gradient).
    #[default]
    Relu,
    /// Softplus: σ > 0 everywhere, so no region dies and the 1e10 last interval makes every ray
    /// opaque (no black holes where nothing was learned).
    Softplus,
}

impl DensityActivation {
    fn apply(self, raw: &Tensor, noise: Option<&Tensor>) -> Result<Tensor> {
        let x = match noise {
            Some(n) => (raw + n)?,
            None => raw.clone(),
        };
        Ok(match self {
            DensityActivation::Relu => x.relu()?,
            // log(1 + e^x) = max(x, 0) + log(1 + e^−|x|), stable for any x.
            DensityActivation::Softplus => (x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?,
        })
    }
}

/// The time-invariant field G_st (eq. 12), with its blend weight head when it shares the scene
/// with a dynamic field (`blend`); alone (a static-only model) it has none.
pub struct StaticField {
    field: Box<dyn Field>,
    activation: DensityActivation,
    blend: bool,
}

impl StaticField {
    pub fn new(field: Box<dyn Field>, activation: DensityActivation, blend: bool) -> Self {
        Self { field, activation, blend }
    }

    pub fn mlp(pb: ParamBuilder, cfg: &MlpConfig, activation: DensityActivation, blend: bool) -> Result<Self> {
        Ok(Self::new(Box::new(MlpField::new(pb, cfg, false, usize::from(blend))?), activation, blend))
    }

    pub fn planes(pb: ParamBuilder, cfg: &PlaneConfig, res: [usize; 4], activation: DensityActivation, blend: bool) -> Result<Self> {
        Ok(Self::new(Box::new(PlaneField::new(pb, cfg, res, false, usize::from(blend))?), activation, blend))
    }

    pub fn roughness(&self) -> Result<Option<Tensor>> {
        self.field.roughness()
    }

    /// pts, dirs (N, 3); noise (N, 1) added to raw density in training.
    pub fn forward(&self, pts: &Tensor, dirs: &Tensor, noise: Option<&Tensor>) -> Result<StaticSample> {
        let raw = self.field.forward(pts, dirs, None)?;
        Ok(StaticSample {
            rgb: candle_nn::ops::sigmoid(&raw.rgb)?,
            sigma: self.activation.apply(&raw.sigma, noise)?,
            blend: if self.blend { candle_nn::ops::sigmoid(&raw.aux)? } else { raw.sigma.zeros_like()? },
        })
    }
}

/// The time-varying field G_dy (eq. 11).
pub struct DynamicField {
    field: Box<dyn Field>,
    activation: DensityActivation,
}

impl DynamicField {
    pub fn new(field: Box<dyn Field>, activation: DensityActivation) -> Self {
        Self { field, activation }
    }

    pub fn mlp(pb: ParamBuilder, cfg: &MlpConfig, activation: DensityActivation) -> Result<Self> {
        Ok(Self::new(Box::new(MlpField::new(pb, cfg, true, 8)?), activation))
    }

    pub fn planes(pb: ParamBuilder, cfg: &PlaneConfig, res: [usize; 4], activation: DensityActivation) -> Result<Self> {
        Ok(Self::new(Box::new(PlaneField::new(pb, cfg, res, true, 8)?), activation))
    }

    pub fn roughness(&self) -> Result<Option<Tensor>> {
        self.field.roughness()
    }

    /// pts, dirs (N, 3); time (N, 1) in [−1, 1]; noise (N, 1).
    pub fn forward(&self, pts: &Tensor, dirs: &Tensor, time: &Tensor, noise: Option<&Tensor>) -> Result<DynamicSample> {
        let raw = self.field.forward(pts, dirs, Some(time))?;
        let sf = raw.aux.narrow(1, 0, 6)?.tanh()?;
        let prob = candle_nn::ops::sigmoid(&raw.aux.narrow(1, 6, 2)?)?;
        Ok(DynamicSample {
            rgb: candle_nn::ops::sigmoid(&raw.rgb)?,
            sigma: self.activation.apply(&raw.sigma, noise)?,
            sf_bwd: sf.narrow(1, 0, 3)?,
            sf_fwd: sf.narrow(1, 3, 3)?,
            prob_bwd: prob.narrow(1, 0, 1)?,
            prob_fwd: prob.narrow(1, 1, 1)?,
        })
    }
}
