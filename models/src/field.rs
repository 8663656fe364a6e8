//! Radiance fields behind one interface.
//!
//! A [`Field`] maps points (and directions, and optionally time) to raw outputs: colour logits,
//! raw density and `n_aux` auxiliary channels. What the auxiliary channels mean — blend weight for
//! the static field, scene flow and disocclusion weights for the dynamic one — and their bounded
//! activations live in [`StaticField`] and [`DynamicField`] (paper eq. 11–12), so a different
//! representation only has to implement [`Field`].

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::encoding::{encoded_dim, positional_encoding};
use crate::error::Result;
use crate::params::{Linear, ParamBuilder};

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

/// The auxiliary head's output, or (N, 0) without one.
fn aux_channels(head: Option<&Linear>, h: &Tensor) -> Result<Tensor> {
    Ok(match head {
        Some(l) => l.forward(h)?,
        None => Tensor::zeros((h.dim(0)?, 0), h.dtype(), h.device())?,
    })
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Total variation of the planes: 0 for constant planes; a unit step along x in every plane
    /// that has x (xy, xz) adds 1/(Rx − 1) per plane (one of Rx − 1 neighbour pairs differs by 1).
    #[test]
    fn plane_roughness_is_the_mean_squared_neighbour_difference() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let cfg = PlaneConfig { channels: 2, hidden: 8, ..PlaneConfig::default() };
        let res = [5, 4, 3, 2];
        let field = PlaneField::new(ParamBuilder::new(&vm, 0, &dev), &cfg, res, false, 1).unwrap();
        let vars = vm.data().lock().unwrap().clone();
        let set = |step: bool| {
            for (name, var) in vars.iter().filter(|(n, _)| n.starts_with("plane_")) {
                let (ra, rb) = (res[name.as_bytes()[6] as usize - b'0' as usize], res[name.as_bytes()[7] as usize - b'0' as usize]);
                let x_axis = name == "plane_01" || name == "plane_02";
                let v: Vec<f32> = (0..ra * rb * 2).map(|i| if step && x_axis && i / (rb * 2) >= 2 { 2.0 } else { 1.0 }).collect();
                Var::set(var, &Tensor::from_vec(v, (ra * rb, 2), &dev).unwrap()).unwrap();
            }
        };
        set(false);
        let tv = |f: &PlaneField| f.roughness().unwrap().unwrap().to_scalar::<f32>().unwrap();
        assert!(tv(&field).abs() < 1e-9);
        set(true);
        assert!((tv(&field) - 2.0 / 4.0).abs() < 1e-6, "{}", tv(&field));
    }

    /// With `frame_volume` the time-varying field holds one x·y·t volume instead of the xy, xt and
    /// yt planes (the static field keeps its planes), each time step's layer is its own picture,
    /// and the volume's total variation runs along all three axes.
    #[test]
    fn a_frame_volume_gives_each_time_step_its_own_picture() {
        let dev = Device::Cpu;
        let cfg = PlaneConfig { channels: 2, hidden: 8, frame_volume: true, ..PlaneConfig::default() };
        let res = [8, 6, 4, 3];
        let vm = candle_nn::VarMap::new();
        let field = PlaneField::new(ParamBuilder::new(&vm, 0, &dev), &cfg, res, true, 1).unwrap();
        let shapes: std::collections::BTreeMap<String, Vec<usize>> = vm.data().lock().unwrap().iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
        let grids: Vec<&str> = shapes.keys().filter(|n| n.starts_with("plane_") || n.starts_with("volume_")).map(|s| s.as_str()).collect();
        assert_eq!(grids, ["plane_02", "plane_12", "plane_23", "volume_013"]);
        assert_eq!(shapes["volume_013"], vec![8 * 6 * 3, 2]);
        let statics = candle_nn::VarMap::new();
        PlaneField::new(ParamBuilder::new(&statics, 0, &dev), &cfg, res, false, 1).unwrap();
        assert!(statics.data().lock().unwrap().contains_key("plane_01"), "the static field keeps its planes");

        // Layer 2 (t = 1) raised from 1 to 3: the field changes at t = 1, not at t = −1 (layer 0).
        let pts = Tensor::new(&[[0.1f32, -0.3, 0.5]], &dev).unwrap();
        let at = |t: f32| field.forward(&pts, &pts, Some(&Tensor::new(&[[t]], &dev).unwrap())).unwrap().rgb.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let volume = vm.data().lock().unwrap()["volume_013"].clone();
        let n = 8 * 6 * 3;
        let layer2 = |v: f32| Tensor::from_vec((0..n * 2).map(|i| if (i / 2) % 3 == 2 { v } else { 1.0 }).collect::<Vec<f32>>(), (n, 2), &dev).unwrap();
        volume.set(&layer2(1.0)).unwrap();
        let (flat0, flat2) = (at(-1.0), at(1.0));
        let tv = |f: &PlaneField| f.roughness().unwrap().unwrap().to_scalar::<f32>().unwrap();
        let tv_flat = tv(&field);
        volume.set(&layer2(3.0)).unwrap();
        let moved = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert_eq!(moved(&flat0, &at(-1.0)), 0.0, "time step 0 does not see layer 2");
        assert!(moved(&flat2, &at(1.0)) > 1e-4, "time step 2 reads its own layer");
        // Along t, one of the two neighbour pairs now differs by 2 in every cell: +4/2.
        assert!((tv(&field) - tv_flat - 2.0).abs() < 1e-4, "{} {}", tv(&field), tv_flat);
    }

    /// A multiscale field holds one plane set per scale (x, y, z scaled, time kept; the first set
    /// under the single-scale names) and decodes their concatenated features; bad scales are a
    /// config error.
    #[test]
    fn multiscale_planes_have_a_plane_set_per_scale() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let cfg = PlaneConfig { channels: 2, hidden: 8, scales: vec![1.0, 0.5], ..PlaneConfig::default() };
        let field = PlaneField::new(ParamBuilder::new(&vm, 0, &dev), &cfg, [8, 6, 4, 3], true, 1).unwrap();
        let shapes: std::collections::BTreeMap<String, Vec<usize>> = vm.data().lock().unwrap().iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
        assert_eq!(shapes["plane_01"], vec![8 * 6, 2]);
        assert_eq!(shapes["plane_01_s1"], vec![4 * 3, 2]);
        assert_eq!(shapes["plane_23_s1"], vec![2 * 3, 2], "depth halved, time kept");
        assert_eq!(shapes.keys().filter(|n| n.starts_with("plane_")).count(), 12);
        assert_eq!(shapes["decode.weight"], vec![8, 4], "features of both scales");
        let pts = Tensor::new(&[[0.1f32, -0.3, 0.5], [0.9, 0.2, -0.7]], &dev).unwrap();
        let t = Tensor::new(&[[0.2f32], [-0.4]], &dev).unwrap();
        let out = field.forward(&pts, &pts, Some(&t)).unwrap();
        assert_eq!(out.rgb.dims(), &[2, 3]);
        for scales in [vec![], vec![1.0, 0.0]] {
            let cfg = PlaneConfig { scales, ..cfg.clone() };
            assert!(PlaneField::new(ParamBuilder::new(&candle_nn::VarMap::new(), 0, &dev), &cfg, [8, 6, 4, 3], true, 1).is_err());
        }
    }
}
