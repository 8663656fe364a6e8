//! A CPU ray caster: pinhole camera, stratified supersampling (antialiasing), back-face culled
//! triangles tested per object after a bounding-box test in the object's frame (scenes have few
//! objects, so no BVH is needed), rayon over image rows.
//!
//! Besides the sharp colour it can produce a *layer stack* for the layered defocus renderer: every
//! sub-sample ray is followed through all surfaces it crosses (depth peeling), each surface is
//! assigned to a depth layer (uniform in disparity, i.e. in CoC), and per pixel and layer the ray
//! caster records colour and coverage. Coverage of layer k is *conditional*: the fraction of the
//! pixel's sub-samples that are not covered by a nearer layer and hit layer k (or, where nearer
//! layers cover the whole pixel, the fraction of sub-samples hitting layer k behind them — the
//! occluded surface the paper's Fig. 2 says a defocused pixel also gathers). With this choice,
//! compositing the *unblurred* layers back to front reproduces the antialiased sharp pixel exactly.

use glam::{Mat4, Vec3};
use rayon::prelude::*;

use super::mesh::MeshHit;
use super::scene::{Instance, Intrinsics};

/// Depth layers, uniform in disparity 1/z between `disp_min` and `disp_max`; layer 0 is the
/// farthest. Surfaces outside the range go to the end layers.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct LayerSpec {
    pub disp_min: f32,
    pub disp_max: f32,
    pub count: usize,
}

pub const MAX_LAYERS: usize = 64;

impl LayerSpec {
    pub fn index(&self, z: f32) -> usize {
        let n = self.count.clamp(1, MAX_LAYERS);
        let span = (self.disp_max - self.disp_min).max(1e-12);
        let x = ((1.0 / z.max(1e-6)) - self.disp_min) / span * n as f32;
        if x.is_nan() {
            return 0;
        }
        (x.max(0.0) as usize).min(n - 1)
    }

    /// Disparity at the centre of layer k.
    pub fn centre_disparity(&self, k: usize) -> f32 {
        let n = self.count.clamp(1, MAX_LAYERS) as f32;
        self.disp_min + (self.disp_max - self.disp_min) * (k as f32 + 0.5) / n
    }
}

/// What the centre ray of a pixel hit (the geometric ground truth: depth, flow, masks).
#[derive(Debug, Clone, Copy)]
pub struct CenterHit {
    /// Index into the scene's objects, or `SKY`.
    pub object: u32,
    /// The hit point in the object's frame (world frame for the sky).
    pub local: Vec3,
    /// z-depth in the camera frame.
    pub depth: f32,
}

pub const SKY: u32 = u32::MAX;

/// Per-layer premultiplied colour and coverage planes (layer-major), and the mean disparity of the
/// surfaces each layer holds in this view.
#[derive(Debug, Clone)]
pub struct LayerStack {
    pub spec: LayerSpec,
    /// planes[k][y·w + x] = (r·a, g·a, b·a, a)
    pub planes: Vec<Vec<[f32; 4]>>,
    pub disp_sum: Vec<f64>,
    pub disp_count: Vec<u64>,
}

impl LayerStack {
    /// Mean disparity of the surfaces in layer k (its centre disparity if it holds none).
    pub fn mean_disparity(&self, k: usize) -> f32 {
        match (self.disp_sum.get(k), self.disp_count.get(k)) {
            (Some(&s), Some(&c)) if c > 0 => (s / c as f64) as f32,
            _ => self.spec.centre_disparity(k),
        }
    }
}

#[derive(Debug, Clone)]
pub struct ViewRender {
    pub width: usize,
    pub height: usize,
    /// Sharp, antialiased colour (row-major).
    pub color: Vec<Vec3>,
    pub center: Vec<CenterHit>,
    pub layers: Option<LayerStack>,
}

#[derive(Clone, Copy)]
struct Hit {
    t: f32,
    obj: u32,
    mh: MeshHit,
}

const MAX_HITS: usize = 24;

/// Renders one view of `inst` with camera-to-world `c2w`. `supersample` (odd, ≥ 1) sub-samples
/// per pixel side; the middle one is the pixel centre. Rays that hit nothing see the sky at
/// `sky_depth`.
pub fn render_view(
    inst: &Instance,
    intr: &Intrinsics,
    c2w: Mat4,
    supersample: u32,
    layers: Option<&LayerSpec>,
    sky_depth: f32,
) -> ViewRender {
    let (w, h) = (intr.width as usize, intr.height as usize);
    let s = supersample.max(1) as usize;
    let origin = c2w.transform_point3(Vec3::ZERO);
    let spec = layers.map(|l| LayerSpec { count: l.count.clamp(1, MAX_LAYERS), ..*l });
    let nl = spec.map(|l| l.count).unwrap_or(0);

    struct Row {
        color: Vec<Vec3>,
        center: Vec<CenterHit>,
        layer: Vec<[f32; 4]>, // (x, k) → x·nl + k
        disp_sum: Vec<f64>,
        disp_count: Vec<u64>,
    }

    let rows: Vec<Row> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut row = Row {
                color: Vec::with_capacity(w),
                center: Vec::with_capacity(w),
                layer: vec![[0.0; 4]; w * nl],
                disp_sum: vec![0.0; nl],
                disp_count: vec![0; nl],
            };
            let mut hits = [Hit { t: 0.0, obj: 0, mh: MeshHit { t: 0.0, tri: 0, b1: 0.0, b2: 0.0 } }; MAX_HITS];
            for x in 0..w {
                let mut sum = Vec3::ZERO;
                let mut center = CenterHit { object: SKY, local: Vec3::ZERO, depth: sky_depth };
                // per-layer accumulators: first-hit (visible) and peeled
                let mut vis_sum = [Vec3::ZERO; MAX_LAYERS];
                let mut vis_n = [0u32; MAX_LAYERS];
                let mut peel_sum = [Vec3::ZERO; MAX_LAYERS];
                let mut peel_n = [0u32; MAX_LAYERS];
                for sy in 0..s {
                    for sx in 0..s {
                        let u = x as f32 + (sx as f32 + 0.5) / s as f32;
                        let v = y as f32 + (sy as f32 + 0.5) / s as f32;
                        let d = c2w.transform_vector3(intr.ray_dir(u, v));
                        let n = cast(inst, origin, d, &mut hits);
                        let is_center = sx == s / 2 && sy == s / 2;
                        let first = if n > 0 {
                            let hh = hits[0];
                            let c = shade(inst, &hh, d);
                            if is_center {
                                let pl = &inst.placed[hh.obj as usize];
                                let pw = origin + d * hh.t;
                                center = CenterHit {
                                    object: hh.obj,
                                    local: pl.local_from_world.transform_point3(pw),
                                    depth: hh.t,
                                };
                            }
                            (c, hh.t)
                        } else {
                            if is_center {
                                center = CenterHit { object: SKY, local: origin + d * sky_depth, depth: sky_depth };
                            }
                            (inst.scene.sky, sky_depth)
                        };
                        sum += first.0;
                        if let Some(spec) = &spec {
                            let k0 = spec.index(first.1);
                            vis_sum[k0] += first.0;
                            vis_n[k0] += 1;
                            let mut seen: u64 = 0;
                            if n == 0 {
                                seen |= 1 << k0;
                                peel_sum[k0] += first.0;
                                peel_n[k0] += 1;
                                row.disp_sum[k0] += 1.0 / sky_depth as f64;
                                row.disp_count[k0] += 1;
                            }
                            for (i, hh) in hits[..n].iter().enumerate() {
                                let k = spec.index(hh.t);
                                if seen & (1 << k) != 0 {
                                    continue;
                                }
                                seen |= 1 << k;
                                let c = if i == 0 { first.0 } else { shade(inst, hh, d) };
                                peel_sum[k] += c;
                                peel_n[k] += 1;
                                row.disp_sum[k] += 1.0 / hh.t as f64;
                                row.disp_count[k] += 1;
                            }
                        }
                    }
                }
                let ns = (s * s) as f32;
                row.color.push(sum / ns);
                row.center.push(center);
                if spec.is_some() {
                    // u = sub-samples whose first hit is in layer ≤ k (not covered by nearer layers)
                    let mut u = 0u32;
                    for k in 0..nl {
                        u += vis_n[k];
                        let px = &mut row.layer[x * nl + k];
                        if u > 0 {
                            if vis_n[k] > 0 {
                                let a = vis_n[k] as f32 / u as f32;
                                let c = vis_sum[k] / vis_n[k] as f32 * a;
                                *px = [c.x, c.y, c.z, a];
                            }
                        } else if peel_n[k] > 0 {
                            let a = peel_n[k] as f32 / ns;
                            let c = peel_sum[k] / peel_n[k] as f32 * a;
                            *px = [c.x, c.y, c.z, a];
                        }
                    }
                }
            }
            row
        })
        .collect();

    let mut color = Vec::with_capacity(w * h);
    let mut center = Vec::with_capacity(w * h);
    let mut stack = spec.map(|spec| LayerStack {
        spec,
        planes: vec![vec![[0.0; 4]; w * h]; nl],
        disp_sum: vec![0.0; nl],
        disp_count: vec![0; nl],
    });
    for (y, row) in rows.into_iter().enumerate() {
        color.extend_from_slice(&row.color);
        center.extend_from_slice(&row.center);
        if let Some(st) = stack.as_mut() {
            for k in 0..nl {
                st.disp_sum[k] += row.disp_sum[k];
                st.disp_count[k] += row.disp_count[k];
                for x in 0..w {
                    st.planes[k][y * w + x] = row.layer[x * nl + k];
                }
            }
        }
    }
    ViewRender { width: w, height: h, color, center, layers: stack }
}

/// All front-facing hits along the ray, sorted by distance (at most MAX_HITS, the nearest kept).
fn cast(inst: &Instance, o: Vec3, d: Vec3, hits: &mut [Hit; MAX_HITS]) -> usize {
    let mut n = 0usize;
    for (oi, pl) in inst.placed.iter().enumerate() {
        let lo = pl.local_from_world.transform_point3(o);
        let ld = pl.local_from_world.transform_vector3(d);
        pl.mesh.intersect_all(lo, ld, 1e-4, |mh| {
            let hit = Hit { t: mh.t, obj: oi as u32, mh };
            if n < MAX_HITS {
                hits[n] = hit;
                n += 1;
            } else if let Some(far) = (0..MAX_HITS).max_by(|&a, &b| hits[a].t.total_cmp(&hits[b].t)) {
                if hits[far].t > hit.t {
                    hits[far] = hit;
                }
            }
        });
    }
    hits[..n].sort_by(|a, b| a.t.total_cmp(&b.t).then(a.obj.cmp(&b.obj)));
    n
}

/// Texture × (ambient + diffuse) with a fixed directional light; no shadows, no view dependence,
/// so a surface point keeps its colour as it moves (brightness constancy for flow).
fn shade(inst: &Instance, h: &Hit, _d: Vec3) -> Vec3 {
    let pl = &inst.placed[h.obj as usize];
    let obj = &inst.scene.objects[h.obj as usize];
    let (_, uv, n_local) = pl.mesh.surface(&h.mh);
    let n = (pl.shade_normal_matrix * n_local).normalize_or_zero();
    let albedo = obj.texture.albedo(uv * obj.uv_scale, &inst.scene.photos);
    let amb = inst.scene.ambient;
    let light = amb + (1.0 - amb) * n.dot(inst.scene.light_dir).max(0.0);
    albedo * light
}
