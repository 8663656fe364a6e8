//! The NeRF/NSFF MLP field.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::{aux_channels, Field, FieldRaw};
use crate::encoding::{encoded_dim, positional_encoding};
use crate::error::Result;
use crate::params::{Linear, ParamBuilder};

/// The NeRF/NSFF MLP: `depth` ReLU layers of `width`, the encoded input re-concatenated into
/// layer `skip`, density and auxiliary heads from the trunk, colour from a view-dependent branch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MlpConfig {
    pub depth: usize,
    pub width: usize,
    /// Index of the layer that receives the input again (paper: 5, i.e. NeRF's `skips=[4]`).
    pub skip: Option<usize>,
    /// Frequencies of the position encoding (paper: 10).
    pub pos_freqs: usize,
    /// Frequencies of the time encoding for time-varying fields (paper: 10, jointly with xyz).
    pub time_freqs: usize,
    /// Frequencies of the direction encoding (paper: 4).
    pub dir_freqs: usize,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl MlpConfig {
    pub fn paper() -> Self {
        Self { depth: 8, width: 256, skip: Some(5), pos_freqs: 10, time_freqs: 10, dir_freqs: 4 }
    }
}

pub struct MlpField {
    cfg: MlpConfig,
    with_time: bool,
    layers: Vec<Linear>,
    sigma: Linear,
    /// None for no auxiliary channels.
    aux: Option<Linear>,
    feature: Linear,
    rgb_hidden: Linear,
    rgb_out: Linear,
}

impl MlpField {
    pub fn new(pb: ParamBuilder, cfg: &MlpConfig, with_time: bool, n_aux: usize) -> Result<Self> {
        let in_dim = encoded_dim(3, cfg.pos_freqs) + if with_time { encoded_dim(1, cfg.time_freqs) } else { 0 };
        let w = cfg.width;
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let d_in = if i == 0 {
                in_dim
            } else if Some(i) == cfg.skip {
                w + in_dim
            } else {
                w
            };
            layers.push(Linear::new(pb.pp(&format!("layers.{i}")), d_in, w)?);
        }
        let dir_dim = encoded_dim(3, cfg.dir_freqs);
        Ok(Self {
            cfg: cfg.clone(),
            with_time,
            layers,
            sigma: Linear::new(pb.pp("sigma"), w, 1)?,
            aux: if n_aux > 0 { Some(Linear::new(pb.pp("aux"), w, n_aux)?) } else { None },
            feature: Linear::new(pb.pp("feature"), w, w)?,
            rgb_hidden: Linear::new(pb.pp("rgb_hidden"), w + dir_dim, (w / 2).max(8))?,
            rgb_out: Linear::new(pb.pp("rgb_out"), (w / 2).max(8), 3)?,
        })
    }
}

impl Field for MlpField {
    fn forward(&self, pts: &Tensor, dirs: &Tensor, time: Option<&Tensor>) -> Result<FieldRaw> {
        let mut input = positional_encoding(pts, self.cfg.pos_freqs)?;
        if self.with_time {
            let t = time.expect("a time-varying field needs time");
            input = Tensor::cat(&[input, positional_encoding(t, self.cfg.time_freqs)?], 1)?;
        }
        let mut h = input.clone(); // (N, in)
        for (i, layer) in self.layers.iter().enumerate() {
            if i > 0 && Some(i) == self.cfg.skip {
                h = Tensor::cat(&[&input, &h], 1)?;
            }
            h = layer.forward(&h)?.relu()?; // (N, W)
        }
        let sigma = self.sigma.forward(&h)?;
        let aux = aux_channels(self.aux.as_ref(), &h)?;
        let feat = self.feature.forward(&h)?;
        let d = positional_encoding(dirs, self.cfg.dir_freqs)?;
        let h2 = self.rgb_hidden.forward(&Tensor::cat(&[feat, d], 1)?)?.relu()?;
        let rgb = self.rgb_out.forward(&h2)?;
        Ok(FieldRaw { rgb, sigma, aux })
    }
}
