//! Surface textures. The default pattern is multi-scale value noise mapped through a palette, a
//! checker and coloured blobs — detail at several scales, so blur is measurable and SfM/flow have
//! something to track. The other patterns span what people film: photographs tiled over a
//! surface, repetitive tiles, bricks and stripes (where matching is ambiguous), a checkerboard,
//! weak texture (a smooth gradient: little for flow or SfM to hold on to) and fine detail.

use std::sync::Arc;

use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};

use super::rng::{mix64, Rng};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TextureParams {
    pub seed: u64,
    /// Four colours the noise is mapped through.
    pub palette: [Vec3; 4],
    /// Texture-space frequency of the coarsest noise octave (cycles per texture unit).
    pub base_freq: f32,
    /// Checker cells per texture unit; 0 = no checker.
    pub checker_freq: f32,
    /// Strength of the checker modulation in [0, 1].
    pub checker_amp: f32,
    /// Blob cells per texture unit.
    pub blob_freq: f32,
    /// A flat colour instead of the pattern (for tests and hand-built scenes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat: Option<Vec3>,
    /// The pattern the palette is laid out in.
    #[serde(default, skip_serializing_if = "Pattern::is_noise")]
    pub pattern: Pattern,
}

/// How a texture lays out its colours.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Pattern {
    /// Fractal value noise, grain, an optional checker and blobs.
    #[default]
    Noise,
    /// Photograph `index` of the scene's photos, mirror-tiled with `size` texture units per tile.
    Photo { index: usize, size: f32, offset: Vec2 },
    /// Square tiles with grout lines, each tile a slightly different palette colour.
    Tiles { cells: f32 },
    /// Bricks: rows of 2:1 cells, every other row shifted by half a brick.
    Bricks { cells: f32 },
    /// Hard stripes at an angle (radians).
    Stripes { cells: f32, angle: f32 },
    /// A two-colour checkerboard.
    Checker { cells: f32 },
    /// A smooth low-contrast gradient: almost no texture.
    Weak,
    /// High-frequency noise and grain at several times the default's frequency.
    Fine,
}

impl Pattern {
    fn is_noise(&self) -> bool {
        *self == Pattern::Noise
    }
}

/// An RGB photograph in linear [0, 1] floats, row-major, for [`Pattern::Photo`].
#[derive(Clone, PartialEq)]
pub struct Photo {
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<Vec3>,
}

impl std::fmt::Debug for Photo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Photo({} {}x{})", self.name, self.width, self.height)
    }
}

impl Photo {
    /// Bilinear lookup at texture coordinate `p` (one tile per unit), mirror-tiled so that tiles
    /// meet without seams.
    fn sample(&self, p: Vec2) -> Vec3 {
        let mirror = |v: f32| {
            let m = v.rem_euclid(2.0);
            if m > 1.0 {
                2.0 - m
            } else {
                m
            }
        };
        let x = mirror(p.x) * (self.width - 1) as f32;
        let y = mirror(p.y) * (self.height - 1) as f32;
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let at = |x: usize, y: usize| self.rgb[y * self.width + x];
        let top = at(x0, y0).lerp(at(x1, y0), fx);
        let bot = at(x0, y1).lerp(at(x1, y1), fx);
        top.lerp(bot, fy)
    }
}

impl TextureParams {
    pub fn random(rng: &mut Rng) -> Self {
        let hue0 = rng.f32();
        let palette = std::array::from_fn(|i| {
            let h = (hue0 + 0.23 * i as f32 + rng.range(-0.06, 0.06)).rem_euclid(1.0);
            hsv(h, rng.range(0.35, 0.9), rng.range(0.3, 0.95))
        });
        TextureParams {
            seed: rng.next_u64(),
            palette,
            base_freq: rng.range(0.6, 1.2),
            checker_freq: if rng.f32() < 0.5 { rng.range(1.0, 2.5) } else { 0.0 },
            checker_amp: rng.range(0.15, 0.35),
            blob_freq: rng.range(1.0, 2.5),
            flat: None,
            pattern: Pattern::Noise,
        }
    }

    /// A single flat colour.
    pub fn flat(color: Vec3) -> Self {
        TextureParams {
            seed: 0,
            palette: [color; 4],
            base_freq: 0.0,
            checker_freq: 0.0,
            checker_amp: 0.0,
            blob_freq: 0.0,
            flat: Some(color),
            pattern: Pattern::Noise,
        }
    }

    /// Albedo in [0, 1]^3 at texture coordinate `p`; `photos` are the scene's photographs that
    /// [`Pattern::Photo`] indexes (a missing one renders mid-grey).
    pub fn albedo(&self, p: Vec2, photos: &[Arc<Photo>]) -> Vec3 {
        if let Some(c) = self.flat {
            return c.clamp(Vec3::ZERO, Vec3::ONE);
        }
        let c = match self.pattern {
            Pattern::Noise => return self.noise_albedo(p),
            Pattern::Photo { index, size, offset } => match photos.get(index) {
                Some(photo) => photo.sample(p / size.max(1e-3) + offset),
                None => Vec3::splat(0.5),
            },
            Pattern::Tiles { cells } => {
                let q = p * cells;
                let f = q - q.floor();
                let grout = f.x < 0.08 || f.y < 0.08;
                let h = hash2(q.x.floor() as i64, q.y.floor() as i64, self.seed);
                let tile = palette(&self.palette, 0.35 + 0.3 * ((h >> 40) & 0xFF) as f32 / 255.0);
                let g = 0.9 + 0.2 * value_noise(p * cells * 8.0, self.seed ^ 0x77);
                if grout {
                    Vec3::splat(0.85)
                } else {
                    tile * g
                }
            }
            Pattern::Bricks { cells } => {
                let row = (p.y * cells).floor();
                let shift = if (row as i64) & 1 == 0 { 0.0 } else { 0.5 };
                let q = Vec2::new(p.x * cells * 0.5 + shift, p.y * cells);
                let f = q - q.floor();
                let mortar = f.x < 0.05 || f.y < 0.1;
                let h = hash2(q.x.floor() as i64, row as i64, self.seed);
                let brick = palette(&self.palette, ((h >> 40) & 0xFF) as f32 / 255.0);
                let g = 0.85 + 0.3 * value_noise(p * cells * 6.0, self.seed ^ 0x99);
                if mortar {
                    Vec3::splat(0.8)
                } else {
                    brick * g
                }
            }
            Pattern::Stripes { cells, angle } => {
                let (s, c) = angle.sin_cos();
                let u = (p.x * c + p.y * s) * cells;
                if u.rem_euclid(1.0) < 0.5 {
                    self.palette[0]
                } else {
                    self.palette[2]
                }
            }
            Pattern::Checker { cells } => {
                let q = (p * cells).floor();
                if ((q.x as i64 + q.y as i64) & 1) == 1 {
                    self.palette[1]
                } else {
                    self.palette[3]
                }
            }
            Pattern::Weak => {
                let n = value_noise(p * (self.base_freq * 0.15), self.seed);
                palette(&self.palette, 0.4 + 0.2 * n) * (0.95 + 0.05 * value_noise(p * 0.5, self.seed ^ 3))
            }
            Pattern::Fine => {
                let mut n = 0.0;
                let mut amp = 0.5;
                let mut f = self.base_freq * 3.0;
                for o in 0..3u64 {
                    n += amp * value_noise(p * f, self.seed.wrapping_add(o));
                    amp *= 0.7;
                    f *= 1.9;
                }
                // contrast stretched around the middle, and strong grain a few pixels across
                let n = (0.5 + 1.8 * (n / 0.9 - 0.5)).clamp(0.0, 1.0);
                let g = value_noise(p * (self.base_freq * 9.0), self.seed ^ 0xA5A5);
                palette(&self.palette, n) * (0.4 + 1.2 * g)
            }
        };
        c.clamp(Vec3::ZERO, Vec3::ONE)
    }

    /// The default pattern: fractal noise, grain, an optional checker and blobs.
    fn noise_albedo(&self, p: Vec2) -> Vec3 {
        // fractal value noise, 4 octaves
        let mut n = 0.0;
        let mut amp = 0.5;
        let mut f = self.base_freq;
        for o in 0..4u64 {
            n += amp * value_noise(p * f, self.seed.wrapping_add(o));
            amp *= 0.55;
            f *= 2.03;
        }
        let n = (n / 0.93).clamp(0.0, 1.0);
        let mut c = palette(&self.palette, n);
        // fine grain: independent high-frequency luminance detail
        let g = value_noise(p * (self.base_freq * 6.1), self.seed ^ 0xA5A5);
        c *= 0.75 + 0.5 * g;
        if self.checker_freq > 0.0 {
            let q = (p * self.checker_freq).floor();
            let odd = ((q.x as i64 + q.y as i64) & 1) == 1;
            c *= if odd { 1.0 - self.checker_amp } else { 1.0 };
        }
        // blobs: one disc of random colour and radius per cell, in some cells
        let q = p * self.blob_freq;
        let cell = q.floor();
        let h = hash2(cell.x as i64, cell.y as i64, self.seed ^ 0x51ED);
        if h & 3 == 0 {
            let cx = ((h >> 8) & 0xFFFF) as f32 / 65535.0;
            let cy = ((h >> 24) & 0xFFFF) as f32 / 65535.0;
            let r = 0.15 + 0.25 * ((h >> 40) & 0xFF) as f32 / 255.0;
            let centre = cell + Vec2::new(0.2 + 0.6 * cx, 0.2 + 0.6 * cy);
            if (q - centre).length() < r {
                let hue = ((h >> 48) & 0xFFFF) as f32 / 65535.0;
                c = hsv(hue, 0.8, 0.9);
            }
        }
        c.clamp(Vec3::ZERO, Vec3::ONE)
    }
}

fn palette(p: &[Vec3; 4], t: f32) -> Vec3 {
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    let f = x - i as f32;
    p[i].lerp(p[i + 1], f)
}

fn hash2(x: i64, y: i64, seed: u64) -> u64 {
    mix64((x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ mix64((y as u64) ^ seed.rotate_left(17)))
}

fn lattice(x: i64, y: i64, seed: u64) -> f32 {
    (hash2(x, y, seed) >> 40) as f32 / (1u64 << 24) as f32
}

/// Smoothly interpolated lattice noise in [0, 1].
fn value_noise(p: Vec2, seed: u64) -> f32 {
    let f = p.floor();
    let (x0, y0) = (f.x as i64, f.y as i64);
    let t = p - f;
    let s = t * t * (Vec2::splat(3.0) - 2.0 * t);
    let a = lattice(x0, y0, seed);
    let b = lattice(x0 + 1, y0, seed);
    let c = lattice(x0, y0 + 1, seed);
    let d = lattice(x0 + 1, y0 + 1, seed);
    let top = a + (b - a) * s.x;
    let bot = c + (d - c) * s.x;
    top + (bot - top) * s.y
}

pub fn hsv(h: f32, s: f32, v: f32) -> Vec3 {
    let h6 = h.rem_euclid(1.0) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 {
        0 => Vec3::new(v, t, p),
        1 => Vec3::new(q, v, p),
        2 => Vec3::new(p, v, t),
        3 => Vec3::new(p, q, v),
        4 => Vec3::new(t, p, v),
        _ => Vec3::new(v, p, q),
    }
}
