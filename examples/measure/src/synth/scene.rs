//! The scene description: objects (meshes, rigid motion, textures), camera paths and intrinsics.
//! Everything is a pure function of the seed and the options, and serialisable into `scene.json`.
//!
//! World frame: right-handed, +y up; the camera starts at the origin looking down −z (OpenGL /
//! nerfstudio convention), the scene lies in front of it (forward-facing, like the paper's).
//! Time is the frame index (object motion is per frame, so a clip's per-frame flow does not depend
//! on its length); camera paths are parameterised by normalised time τ = i / (frames − 1).

use std::sync::Arc;

use glam::{Mat3, Mat4, Quat, Vec3};
use serde::{Deserialize, Serialize};

use super::mesh::{Mesh, MeshKind};
use super::rng::Rng;
use super::texture::{Pattern, Photo, TextureParams};
use super::{CameraPath, Motion, SynthError, SynthOptions, TextureKind};

/// Rigid motion of an object over time (t = frame index).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum ObjectMotion {
    Static,
    /// position(t) = base + amplitude ⊙ sin(omega·t + phase) (per axis), yaw(t) = spin·t.
    Oscillate { amplitude: Vec3, omega: f32, phase: Vec3, spin: f32 },
    /// position(t) = base + velocity·t, yaw(t) = spin·t.
    Linear { velocity: Vec3, spin: f32 },
    /// [`ObjectMotion::Oscillate`] on a clock that runs for `period` frames, then stands for
    /// `period` frames, and so on (a mover that stops and starts).
    StopStart { amplitude: Vec3, omega: f32, phase: Vec3, spin: f32, period: f32 },
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Object {
    pub name: String,
    pub mesh: MeshKind,
    /// Non-uniform scale applied in the mesh frame.
    pub scale: Vec3,
    /// Base orientation (applied after scale, before the motion's yaw).
    pub rotation: Quat,
    pub position: Vec3,
    pub motion: ObjectMotion,
    pub texture: TextureParams,
    /// Texture coordinates = mesh UV × uv_scale (so texture detail has a world-space size).
    pub uv_scale: glam::Vec2,
}

impl Object {
    pub fn is_moving(&self) -> bool {
        !matches!(self.motion, ObjectMotion::Static)
    }

    /// World-from-object transform at time t (frame index, fractional allowed).
    pub fn transform(&self, t: f32) -> Mat4 {
        let oscillate = |amplitude: Vec3, omega: f32, phase: Vec3, spin: f32, t: f32| {
            let s = Vec3::new((omega * t + phase.x).sin(), (omega * t + phase.y).sin(), (omega * t + phase.z).sin());
            (amplitude * s, spin * t)
        };
        let (offset, yaw) = match &self.motion {
            ObjectMotion::Static => (Vec3::ZERO, 0.0),
            ObjectMotion::Oscillate { amplitude, omega, phase, spin } => oscillate(*amplitude, *omega, *phase, *spin, t),
            ObjectMotion::Linear { velocity, spin } => (*velocity * t, spin * t),
            ObjectMotion::StopStart { amplitude, omega, phase, spin, period } => {
                let p = period.max(1e-3);
                let clock = (t / (2.0 * p)).floor() * p + (t.rem_euclid(2.0 * p)).min(p);
                oscillate(*amplitude, *omega, *phase, *spin, clock)
            }
        };
        Mat4::from_translation(self.position + offset)
            * Mat4::from_quat(Quat::from_rotation_y(yaw) * self.rotation)
            * Mat4::from_scale(self.scale)
    }
}

/// A scene: objects, lighting and the sky colour (seen only where no surface is hit).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Scene {
    pub objects: Vec<Object>,
    /// Direction *towards* the light (world frame, normalised).
    pub light_dir: Vec3,
    pub ambient: f32,
    pub sky: Vec3,
    /// The photographs [`Pattern::Photo`] textures index (named in scene.json's options).
    #[serde(skip)]
    pub photos: Vec<Arc<Photo>>,
}

/// Pinhole intrinsics in pixels; pixel (x, y) has its centre at (x + 0.5, y + 0.5).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Square pixels, centred principal point, the given horizontal field of view.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f32) -> Self {
        let fx = 0.5 * width as f32 / (0.5 * hfov_deg.to_radians()).tan();
        Intrinsics { width, height, fx, fy: fx, cx: 0.5 * width as f32, cy: 0.5 * height as f32 }
    }

    /// Camera-frame ray direction through pixel coordinate (u, v), with z component −1, so the
    /// ray parameter t of `o + t·d` is the z-depth.
    pub fn ray_dir(&self, u: f32, v: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx, -(v - self.cy) / self.fy, -1.0)
    }

    /// Pixel coordinate and z-depth of a camera-frame point (None behind the camera).
    pub fn project(&self, p_cam: Vec3) -> Option<(f32, f32, f32)> {
        let z = -p_cam.z;
        if z <= 1e-6 {
            return None;
        }
        Some((self.cx + self.fx * p_cam.x / z, self.cy - self.fy * p_cam.y / z, z))
    }
}

/// An object ready to be intersected at one instant.
pub struct Placed {
    pub mesh: Arc<Mesh>,
    pub world_from_local: Mat4,
    pub local_from_world: Mat4,
    /// Normal matrix of the object's pose at t = 0: shading is baked at t = 0 and moves with the
    /// object (brightness constancy, as flow and the radiance field assume).
    pub shade_normal_matrix: Mat3,
    pub moving: bool,
}

/// The scene frozen at time t.
pub struct Instance<'a> {
    pub scene: &'a Scene,
    pub placed: Vec<Placed>,
}

impl Scene {
    pub fn instance(&self, t: f32) -> Result<Instance<'_>, SynthError> {
        let mut placed = Vec::with_capacity(self.objects.len());
        for o in &self.objects {
            let m = o.transform(t);
            let det = m.determinant();
            if !det.is_finite() || det.abs() < 1e-12 {
                return Err(SynthError::InvalidOption(format!("object {}: degenerate transform", o.name)));
            }
            let inv = m.inverse();
            placed.push(Placed {
                mesh: o.mesh.mesh()?,
                world_from_local: m,
                local_from_world: inv,
                shade_normal_matrix: Mat3::from_mat4(o.transform(0.0).inverse()).transpose(),
                moving: o.is_moving(),
            });
        }
        Ok(Instance { scene: self, placed })
    }
}

/// Height of the ground plane and distance of the back wall of generated scenes.
pub const GROUND_Y: f32 = -1.2;
/// The point every camera path looks towards.
pub const LOOK_AT: Vec3 = Vec3::new(0.0, -0.45, -7.0);

/// The random scene for the options' seed: a textured ground plane and back wall, static boxes,
/// spheres and cylinders standing on the ground, and rigidly moving objects (`movers` of them, two
/// by default; static when motion is None), textured as `opts.texture` says with `photos`.
pub fn build_scene(opts: &SynthOptions, photos: Vec<Arc<Photo>>) -> Scene {
    let (seed, motion) = (opts.seed, opts.motion);
    let mut rng = Rng::new(seed);
    let mut objects = Vec::new();
    let wall_z = -rng.range(11.5, 13.5);
    let flat_up = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2); // quad +z → +y
    let mut ground_tex = TextureParams::random(&mut rng);
    ground_tex.checker_freq = rng.range(0.8, 1.4);
    objects.push(Object {
        name: "ground".into(),
        mesh: MeshKind::Quad,
        scale: Vec3::new(40.0, 40.0, 1.0),
        rotation: flat_up,
        position: Vec3::new(0.0, GROUND_Y, -10.0),
        motion: ObjectMotion::Static,
        texture: ground_tex,
        uv_scale: glam::Vec2::splat(40.0),
    });
    objects.push(Object {
        name: "wall".into(),
        mesh: MeshKind::Quad,
        scale: Vec3::new(48.0, 24.0, 1.0),
        rotation: Quat::IDENTITY,
        position: Vec3::new(0.0, GROUND_Y + 12.0, wall_z),
        motion: ObjectMotion::Static,
        texture: TextureParams::random(&mut rng),
        uv_scale: glam::Vec2::new(48.0, 24.0),
    });

    // Footprints (x range, z range) already taken, to keep objects from interpenetrating.
    let mut taken: Vec<([f32; 2], [f32; 2])> = Vec::new();
    let free = |taken: &Vec<([f32; 2], [f32; 2])>, x: [f32; 2], z: [f32; 2]| {
        taken.iter().all(|(tx, tz)| x[1] < tx[0] || x[0] > tx[1] || z[1] < tz[0] || z[0] > tz[1])
    };

    // Moving objects: a spinning box sliding sideways in the middle distance, a ball further back
    // (more movers alternate between the two kinds at other depths).
    let speed = match motion {
        Motion::None => 0.0,
        _ if opts.mover_speed.is_some() => opts.mover_speed.unwrap_or(0.0),
        Motion::Slow | Motion::StopStart => 0.03,
        Motion::Fast | Motion::Towards => 0.09,
    };
    let mut movers = vec![(MeshKind::Cube, rng.range(-5.4, -4.6)), (MeshKind::Sphere, rng.range(-7.6, -6.8))];
    let n_movers = opts.movers.unwrap_or(2);
    let mut extra = Rng::new(seed ^ 0x4D0E_E125);
    while movers.len() < n_movers {
        let kind = if movers.len() % 2 == 0 { MeshKind::Cube } else { MeshKind::Sphere };
        movers.push((kind, extra.range(-9.0, -4.2)));
    }
    movers.truncate(n_movers);
    let size_scale = opts.mover_size.unwrap_or(1.0);
    let frames = opts.frames.max(1) as f32;
    for (k, (mesh, z)) in movers.into_iter().enumerate() {
        let size = rng.range(0.75, 1.0) * size_scale;
        let amp_x = rng.range(1.0, 1.5);
        let dir = rng.sign();
        let scale = match mesh {
            MeshKind::Cube => Vec3::new(size, size * rng.range(0.9, 1.3), size),
            _ => Vec3::splat(size),
        };
        let hover = if mesh == MeshKind::Sphere { 0.35 } else { 0.0 };
        let base = Vec3::new(rng.range(-0.4, 0.4), GROUND_Y + 0.5 * scale.y + hover, z);
        let amplitude = Vec3::new(amp_x, hover * 0.8, 0.25);
        let phase = Vec3::new(if dir > 0.0 { 0.0 } else { std::f32::consts::PI }, 0.0, 1.3);
        let spin = dir * speed * 0.8 / (0.5 * size);
        let motion = match motion {
            _ if speed == 0.0 => ObjectMotion::Static,
            Motion::Towards => ObjectMotion::Linear { velocity: Vec3::new(0.15 * dir * speed, 0.0, speed), spin },
            Motion::StopStart => ObjectMotion::StopStart { amplitude, omega: speed / amp_x, phase, spin, period: 4.0 },
            _ => ObjectMotion::Oscillate { amplitude, omega: speed / amp_x, phase, spin },
        };
        let r = 0.75 * size;
        let footprint = match motion {
            ObjectMotion::Linear { velocity, .. } => {
                let end = base + velocity * frames;
                ([base.x.min(end.x) - r, base.x.max(end.x) + r], [z - r, end.z + r])
            }
            _ => ([base.x - amp_x - r, base.x + amp_x + r], [z - 0.25 - r, z + 0.25 + r]),
        };
        taken.push(footprint);
        objects.push(Object {
            name: format!("mover{k}"),
            mesh,
            scale,
            rotation: Quat::from_rotation_y(rng.range(0.0, std::f32::consts::TAU)),
            position: base,
            motion,
            texture: TextureParams::random(&mut rng),
            uv_scale: glam::Vec2::splat(size.max(scale.y)),
        });
    }

    // Static objects: one close to the camera (strong foreground blur), others around.
    let n_static = 4 + rng.below(3);
    let mut placed = 0;
    for attempt in 0..200 {
        if placed >= n_static {
            break;
        }
        let mesh = [MeshKind::Cube, MeshKind::Sphere, MeshKind::Cylinder][rng.below(3)];
        let near = placed == 0;
        let z = if near { rng.range(-3.6, -3.0) } else { rng.range(-10.5, -3.5) };
        let half_w = -z * 0.5; // tan(30°) ≈ 0.58, kept a little inside the view
        let x = if near { rng.sign() * rng.range(0.45, 0.8) * half_w } else { rng.range(-0.95, 0.95) * half_w };
        let s = if near { rng.range(0.45, 0.7) } else { rng.range(0.5, 1.3) };
        let scale = match mesh {
            MeshKind::Cube => Vec3::new(s * rng.range(0.7, 1.4), s * rng.range(0.7, 1.8), s * rng.range(0.7, 1.4)),
            MeshKind::Cylinder => Vec3::new(s * 0.8, s * rng.range(1.2, 2.4), s * 0.8),
            _ => Vec3::splat(s),
        };
        let r = 0.75 * scale.x.max(scale.z);
        let fx = [x - r, x + r];
        let fz = [z - r, z + r];
        if z - r < wall_z + 0.3 || !free(&taken, fx, fz) {
            let _ = attempt;
            continue;
        }
        taken.push((fx, fz));
        objects.push(Object {
            name: format!("static{placed}"),
            mesh,
            scale,
            rotation: Quat::from_rotation_y(rng.range(0.0, std::f32::consts::TAU)),
            position: Vec3::new(x, GROUND_Y + 0.5 * scale.y, z),
            motion: ObjectMotion::Static,
            texture: TextureParams::random(&mut rng),
            uv_scale: glam::Vec2::splat(scale.max_element().max(0.5)),
        });
        placed += 1;
    }

    let light_dir = Vec3::new(rng.range(-0.6, 0.6), 1.0, rng.range(0.3, 0.8)).normalize();
    apply_texture_kind(&mut objects, opts.texture, seed, photos.len());
    Scene { objects, light_dir, ambient: 0.45, sky: Vec3::new(0.55, 0.7, 0.9), photos }
}

/// Lays every object's palette out in `kind`'s pattern, drawn from a stream of its own so the
/// scene's geometry is the same whatever the texture. Sizes are in texture units (world units on
/// the ground and wall, the object's size on the others).
fn apply_texture_kind(objects: &mut [Object], kind: TextureKind, seed: u64, n_photos: usize) {
    let mut rng = Rng::new(seed ^ 0x7E87_0A11);
    for (k, o) in objects.iter_mut().enumerate() {
        let large = matches!(o.name.as_str(), "ground" | "wall");
        let unit = if large { 1.0 } else { 1.0 / o.uv_scale.x.max(1e-3) };
        o.texture.pattern = match kind {
            TextureKind::Noise => Pattern::Noise,
            TextureKind::Photo => Pattern::Photo {
                index: if n_photos == 0 { 0 } else { k % n_photos },
                size: if large { rng.range(5.0, 8.0) } else { rng.range(1.2, 2.0) * unit },
                offset: glam::Vec2::new(rng.f32(), rng.f32()),
            },
            TextureKind::Tiles => Pattern::Tiles { cells: rng.range(1.5, 2.5) / unit },
            TextureKind::Bricks => Pattern::Bricks { cells: rng.range(2.5, 4.0) / unit },
            TextureKind::Stripes => Pattern::Stripes { cells: rng.range(1.5, 3.0) / unit, angle: rng.range(-0.4, 0.4) },
            TextureKind::Checker => Pattern::Checker { cells: rng.range(1.5, 3.0) / unit },
            TextureKind::Weak => Pattern::Weak,
            TextureKind::Fine => Pattern::Fine,
        };
    }
}

/// Random parameters of a camera path (drawn from the seed, stored in scene.json).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PathParams {
    pub kind: CameraPath,
    /// Lateral travel over the whole clip (pan and handheld drift).
    pub travel: f32,
    /// Handheld jitter: three sinusoids per axis (cycles per clip, phase), translation and rotation.
    pub jitter_freq: [[f32; 3]; 6],
    pub jitter_phase: [[f32; 3]; 6],
    pub jitter_translation: f32,
    pub jitter_rotation: f32,
}

impl PathParams {
    pub fn random(kind: CameraPath, seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0xC0FFEE);
        let travel = rng.range(0.8, 1.1) * rng.sign();
        let jitter_freq = std::array::from_fn(|_| std::array::from_fn(|_| rng.range(0.4, 2.2)));
        let jitter_phase = std::array::from_fn(|_| std::array::from_fn(|_| rng.range(0.0, std::f32::consts::TAU)));
        PathParams { kind, travel, jitter_freq, jitter_phase, jitter_translation: 0.05, jitter_rotation: 0.012 }
    }

    /// Camera-to-world (OpenGL axes) of the left camera at normalised time τ ∈ [0, 1].
    pub fn c2w(&self, tau: f32) -> Mat4 {
        let jitter = |k: usize| -> f32 {
            (0..3)
                .map(|j| (std::f32::consts::TAU * self.jitter_freq[k][j] * tau + self.jitter_phase[k][j]).sin())
                .sum::<f32>()
                / 3.0
        };
        let (pos, rot_jitter) = match self.kind {
            CameraPath::Static => (Vec3::ZERO, Vec3::ZERO),
            CameraPath::Pan => {
                let s = tau - 0.5;
                (Vec3::new(self.travel * s, 0.0, 0.08 * self.travel.abs() * (0.25 - s * s)), Vec3::ZERO)
            }
            CameraPath::Handheld => {
                let s = tau - 0.5;
                let drift = Vec3::new(0.6 * self.travel * s, 0.0, -0.15 * self.travel.abs() * s);
                let j = Vec3::new(jitter(0), jitter(1), jitter(2)) * self.jitter_translation;
                let r = Vec3::new(jitter(3), jitter(4), jitter(5)) * self.jitter_rotation;
                (drift + j, r)
            }
            CameraPath::Dolly => {
                // forward towards the scene, with a little sideways drift
                let s = tau - 0.5;
                (Vec3::new(0.12 * self.travel * s, 0.0, -1.6 * self.travel.abs() * s), Vec3::ZERO)
            }
            CameraPath::Orbit => {
                // an arc around the look-at point: the camera turns with it (±0.2 rad)
                let angle = 0.4 * self.travel.signum() * (tau - 0.5);
                (LOOK_AT + Quat::from_rotation_y(angle) * (Vec3::ZERO - LOOK_AT), Vec3::ZERO)
            }
            CameraPath::Still => {
                // a camera held still by hand: a few centimetres of drift and jitter
                let s = tau - 0.5;
                let j = Vec3::new(jitter(0), jitter(1), jitter(2)) * (0.2 * self.jitter_translation);
                let r = Vec3::new(jitter(3), jitter(4), jitter(5)) * (0.3 * self.jitter_rotation);
                (Vec3::new(0.04 * self.travel * s, 0.0, 0.0) + j, r)
            }
        };
        look_at_c2w(pos, LOOK_AT) * Mat4::from_euler(glam::EulerRot::YXZ, rot_jitter.y, rot_jitter.x, rot_jitter.z)
    }
}

/// Camera-to-world for a camera at `eye` looking at `target` with +y up (camera looks down −z).
pub fn look_at_c2w(eye: Vec3, target: Vec3) -> Mat4 {
    // glam's look_at_rh gives world-to-camera in exactly this convention
    Mat4::look_at_rh(eye, target, Vec3::Y).inverse()
}
