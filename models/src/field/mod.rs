//! Radiance fields behind one interface.
//!
//! A [`Field`] maps points (and directions, and optionally time) to raw outputs: colour logits,
//! raw density and `n_aux` auxiliary channels. What the auxiliary channels mean — blend weight for
//! the static field, scene flow and disocclusion weights for the dynamic one — and their bounded
//! activations live in [`StaticField`] and [`DynamicField`] (paper eq. 11–12), so a different
//! representation only has to implement [`Field`].
//!
//! `mlp` is the paper's MLP, `planes` the factorised planes; `scene_fields` gives their raw outputs
//! their meaning as the static and the dynamic field.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::params::Linear;

mod mlp;
mod planes;
mod scene_fields;
#[cfg(test)]
mod tests;

pub use mlp::{MlpConfig, MlpField};
pub use planes::{PlaneConfig, PlaneField};
pub use scene_fields::{DensityActivation, DynamicField, DynamicSample, StaticField, StaticSample};

/// Raw outputs of a field for N points.
#[derive(Debug, Clone)]
pub struct FieldRaw {
    pub rgb: Tensor,   // (N, 3) logits
    pub sigma: Tensor, // (N, 1) raw density
    pub aux: Tensor,   // (N, n_aux)
}

/// A field representation: pts (N, 3), unit dirs (N, 3), time (N, 1) in [−1, 1] if time-varying.
pub trait Field: Send + Sync {
    fn forward(&self, pts: &Tensor, dirs: &Tensor, time: Option<&Tensor>) -> Result<FieldRaw>;

    /// A smoothness penalty on the representation's own parameters (planes: total variation),
    /// None where it has none (MLPs).
    fn roughness(&self) -> Result<Option<Tensor>> {
        Ok(None)
    }
}

/// The field representation of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Representation {
    /// The paper's MLPs ([`MlpConfig`]).
    #[default]
    Mlp,
    /// Factorised planes ([`PlaneConfig`]).
    Planes,
}

/// The auxiliary head's output, or (N, 0) without one.
fn aux_channels(head: Option<&Linear>, h: &Tensor) -> Result<Tensor> {
    Ok(match head {
        Some(l) => l.forward(h)?,
        None => Tensor::zeros((h.dim(0)?, 0), h.dtype(), h.device())?,
    })
}
