//! The factorised-plane field (K-Planes style).

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::{aux_channels, Field, FieldRaw};
use crate::encoding::{encoded_dim, positional_encoding};
use crate::error::Result;
use crate::params::{Linear, ParamBuilder};

/// A factorised-plane field (K-planes style): features bilinearly interpolated from axis-aligned
/// 2-D grids — xy, xz, yz, and for time-varying fields also xt, yt, zt — multiplied together,
/// then decoded by a small MLP. Far fewer FLOPs per point than the paper's MLP on a CPU. With
/// several `scales` the field is K-Planes' multiscale one: a plane set per scale (x, y and depth
/// resolutions multiplied by the scale, time kept), their features concatenated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlaneConfig {
    /// Grid points along NDC x and y per pixel of the training images (NDC x, y span the image:
    /// 1.0 resolves single pixels, which a sharp field needs; 0.5 cannot be sharper than ~2 px).
    pub cells_per_pixel: f32,
    /// Grid points along NDC depth.
    pub depth_resolution: usize,
    /// Grid points along time (0: one per frame).
    pub time_resolution: usize,
    /// Feature channels per plane.
    pub channels: usize,
    /// Width of the decoder MLP.
    pub hidden: usize,
    /// Frequencies of the direction encoding.
    pub dir_freqs: usize,
    /// Resolution scales of the plane sets (1.0: the resolution above).
    pub scales: Vec<f32>,
    /// The time-varying field's xy, xt and yt planes replaced by one x·y·t volume — a feature
    /// image per time step — so a moving texture is not forced into products of xt and yt (which
    /// streak it); the volume holds x·y·t·channels values.
    pub frame_volume: bool,
}

impl Default for PlaneConfig {
    fn default() -> Self {
        Self { cells_per_pixel: 1.0, depth_resolution: 64, time_resolution: 0, channels: 16, hidden: 64, dir_freqs: 2, scales: vec![1.0], frame_volume: false }
    }
}

impl PlaneConfig {
    /// Grid points along x, y, z and t for `width`×`height` images and `frames` frames.
    pub fn resolution(&self, width: usize, height: usize, frames: usize) -> [usize; 4] {
        let along = |px: usize| ((px as f32 * self.cells_per_pixel).round() as usize).max(2);
        let t = if self.time_resolution == 0 { frames } else { self.time_resolution };
        [along(width), along(height), self.depth_resolution.max(2), t.max(2)]
    }

    /// The x, y, z, t grid points of the plane set at `scale` of the full resolution `res`.
    fn scaled(res: [usize; 4], scale: f32) -> [usize; 4] {
        let s = |n: usize| ((n as f32 * scale).round() as usize).max(2);
        [s(res[0]), s(res[1]), s(res[2]), res[3]]
    }
}

/// One feature grid: its axes as (coordinate column 0..3 = x, y, z, t, grid points along it) —
/// two for a plane, three for a volume — and its values (Π points, C), row-major over the axes.
struct Grid {
    axes: Vec<(usize, usize)>,
    values: Tensor,
}

pub struct PlaneField {
    cfg: PlaneConfig,
    /// The grids of each scale (their features multiplied within a scale).
    scales: Vec<Vec<Grid>>,
    decode: Linear,
    sigma: Linear,
    /// None for no auxiliary channels.
    aux: Option<Linear>,
    rgb_hidden: Linear,
    rgb_out: Linear,
}

impl PlaneField {
    /// `res`: grid points along x, y, z, t ([`PlaneConfig::resolution`]).
    pub fn new(pb: ParamBuilder, cfg: &PlaneConfig, res: [usize; 4], with_time: bool, n_aux: usize) -> Result<Self> {
        let grids: Vec<Vec<usize>> = match (with_time, cfg.frame_volume) {
            (false, _) => vec![vec![0, 1], vec![0, 2], vec![1, 2]],
            (true, false) => vec![vec![0, 1], vec![0, 2], vec![1, 2], vec![0, 3], vec![1, 3], vec![2, 3]],
            (true, true) => vec![vec![0, 1, 3], vec![0, 2], vec![1, 2], vec![2, 3]],
        };
        if cfg.scales.is_empty() || cfg.scales.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(crate::error::Error::InvalidConfig(format!("planes.scales must be positive numbers, got {:?}", cfg.scales)));
        }
        let mut scales = Vec::new();
        for (i, &scale) in cfg.scales.iter().enumerate() {
            let res = PlaneConfig::scaled(res, scale);
            let mut set = Vec::new();
            for axes in &grids {
                let axes: Vec<(usize, usize)> = axes.iter().map(|&a| (a, res[a])).collect();
                let cells: usize = axes.iter().map(|&(_, r)| r).product();
                let kind = if axes.len() == 2 { "plane" } else { "volume" };
                let tag: String = axes.iter().map(|(a, _)| a.to_string()).collect();
                // The first scale keeps the single-scale names (checkpoints stay loadable).
                let name = if i == 0 { format!("{kind}_{tag}") } else { format!("{kind}_{tag}_s{i}") };
                // Multiplicative combination: start near 1 (K-planes: space U(0.1, 0.5), time 1).
                let values = pb.get((cells, cfg.channels), &name, crate::params::Init::UniformIn(0.9, 1.1))?;
                set.push(Grid { axes, values });
            }
            scales.push(set);
        }
        let c = cfg.channels * cfg.scales.len();
        let h = cfg.hidden;
        let dir_dim = encoded_dim(3, cfg.dir_freqs);
        Ok(Self {
            cfg: cfg.clone(),
            scales,
            decode: Linear::new(pb.pp("decode"), c, h)?,
            sigma: Linear::new(pb.pp("sigma"), h, 1)?,
            aux: if n_aux > 0 { Some(Linear::new(pb.pp("aux"), h, n_aux)?) } else { None },
            rgb_hidden: Linear::new(pb.pp("rgb_hidden"), h + dir_dim, h / 2)?,
            rgb_out: Linear::new(pb.pp("rgb_out"), h / 2, 3)?,
        })
    }
}

impl Field for PlaneField {
    fn forward(&self, pts: &Tensor, dirs: &Tensor, time: Option<&Tensor>) -> Result<FieldRaw> {
        let coords = match time {
            Some(t) => Tensor::cat(&[pts, t], 1)?, // (N, 4): x, y, z, t
            None => pts.clone(),
        };
        let mut feats = Vec::with_capacity(self.scales.len());
        for set in &self.scales {
            let mut feat: Option<Tensor> = None;
            for grid in set {
                let f = crate::grid::lookup(&grid.values, &coords, &grid.axes)?;
                feat = Some(match feat {
                    None => f,
                    Some(p) => (p * f)?,
                });
            }
            feats.push(feat.expect("at least one plane"));
        }
        let feat = if feats.len() == 1 { feats.pop().expect("one scale") } else { Tensor::cat(&feats, 1)? };
        let h = self.decode.forward(&feat)?.relu()?;
        let sigma = self.sigma.forward(&h)?;
        let aux = aux_channels(self.aux.as_ref(), &h)?;
        let d = positional_encoding(dirs, self.cfg.dir_freqs)?;
        let h2 = self.rgb_hidden.forward(&Tensor::cat(&[h, d], 1)?)?.relu()?;
        Ok(FieldRaw { rgb: self.rgb_out.forward(&h2)?, sigma, aux })
    }

    /// K-Planes' total variation: per grid, the mean squared difference of neighbouring grid
    /// points along each of its axes, summed over the grids.
    fn roughness(&self) -> Result<Option<Tensor>> {
        let mut total: Option<Tensor> = None;
        for grid in self.scales.iter().flatten() {
            let mut dims: Vec<usize> = grid.axes.iter().map(|&(_, r)| r).collect();
            dims.push(self.cfg.channels);
            let g = grid.values.reshape(dims.as_slice())?;
            for (k, &(_, r)) in grid.axes.iter().enumerate() {
                let l = (g.narrow(k, 1, r - 1)? - g.narrow(k, 0, r - 1)?)?.sqr()?.mean_all()?;
                total = Some(match total {
                    None => l,
                    Some(t) => (t + l)?,
                });
            }
        }
        Ok(total)
    }
}
