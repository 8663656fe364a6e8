//! Triangle meshes loaded from OBJ files with tobj, and ray/mesh intersection.
//!
//! The built-in meshes are the OBJ files in `examples/meshes/` (written by `make_meshes.py`), embedded
//! in the binary so an installed `d2rf` synthesises scenes from any directory.

use std::io::Cursor;
use std::path::Path;
use std::sync::{Arc, OnceLock};

use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};

use super::SynthError;

/// The meshes a scene is built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MeshKind {
    /// The unit square in the xy plane, facing +z.
    Quad,
    /// The unit cube [-0.5, 0.5]^3.
    Cube,
    /// A UV sphere of radius 0.5.
    Sphere,
    /// A capped cylinder of radius 0.5 and height 1 along y.
    Cylinder,
}

impl MeshKind {
    pub fn file_name(self) -> &'static str {
        match self {
            MeshKind::Quad => "quad.obj",
            MeshKind::Cube => "cube.obj",
            MeshKind::Sphere => "sphere.obj",
            MeshKind::Cylinder => "cylinder.obj",
        }
    }

    fn source(self) -> &'static str {
        match self {
            MeshKind::Quad => include_str!("../../../meshes/quad.obj"),
            MeshKind::Cube => include_str!("../../../meshes/cube.obj"),
            MeshKind::Sphere => include_str!("../../../meshes/sphere.obj"),
            MeshKind::Cylinder => include_str!("../../../meshes/cylinder.obj"),
        }
    }

    /// The embedded mesh, parsed once.
    pub fn mesh(self) -> Result<Arc<Mesh>, SynthError> {
        static CACHE: OnceLock<Vec<Result<Arc<Mesh>, String>>> = OnceLock::new();
        let all = CACHE.get_or_init(|| {
            [MeshKind::Quad, MeshKind::Cube, MeshKind::Sphere, MeshKind::Cylinder]
                .iter()
                .map(|k| Mesh::from_obj_str(k.file_name(), k.source()).map(Arc::new).map_err(|e| e.to_string()))
                .collect()
        });
        let idx = self as usize;
        match all.get(idx) {
            Some(Ok(m)) => Ok(m.clone()),
            Some(Err(e)) => Err(SynthError::Mesh { name: self.file_name().into(), msg: e.clone() }),
            None => Err(SynthError::Mesh { name: self.file_name().into(), msg: "unknown mesh".into() }),
        }
    }
}

#[derive(Debug, Clone)]
struct Tri {
    p0: Vec3,
    e1: Vec3,
    e2: Vec3,
    uv: [Vec2; 3],
    n: [Vec3; 3],
}

/// A triangle mesh in its local frame, with its bounding box.
#[derive(Debug, Clone)]
pub struct Mesh {
    pub name: String,
    tris: Vec<Tri>,
    pub bounds_min: Vec3,
    pub bounds_max: Vec3,
}

/// Where a ray hit a mesh: distance along the ray, triangle, barycentrics.
#[derive(Debug, Clone, Copy)]
pub struct MeshHit {
    pub t: f32,
    pub tri: u32,
    pub b1: f32,
    pub b2: f32,
}

impl Mesh {
    /// Parses an OBJ file (all its models merged; materials ignored).
    pub fn from_obj_file(path: &Path) -> Result<Mesh, SynthError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| SynthError::Io { path: path.to_path_buf(), source })?;
        Mesh::from_obj_str(&path.display().to_string(), &text)
    }

    pub fn from_obj_str(name: &str, text: &str) -> Result<Mesh, SynthError> {
        let err = |msg: String| SynthError::Mesh { name: name.to_string(), msg };
        let opts = tobj::LoadOptions { triangulate: true, single_index: true, ..Default::default() };
        let (models, _) = tobj::load_obj_buf(&mut Cursor::new(text.as_bytes()), &opts, |_| {
            Err(tobj::LoadError::OpenFileFailed)
        })
        .map_err(|e| err(format!("not a valid OBJ file: {e}")))?;
        let mut tris = Vec::new();
        for model in &models {
            let m = &model.mesh;
            let nv = m.positions.len() / 3;
            let pos = |i: usize| Vec3::new(m.positions[3 * i], m.positions[3 * i + 1], m.positions[3 * i + 2]);
            for f in m.indices.chunks_exact(3) {
                let idx = [f[0] as usize, f[1] as usize, f[2] as usize];
                if idx.iter().any(|&i| i >= nv) {
                    return Err(err(format!("model {}: face index out of range", model.name)));
                }
                let p = idx.map(pos);
                let face_n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
                if face_n == Vec3::ZERO {
                    continue; // degenerate triangle
                }
                let uv = idx.map(|i| {
                    if m.texcoords.len() >= 2 * (i + 1) {
                        Vec2::new(m.texcoords[2 * i], m.texcoords[2 * i + 1])
                    } else {
                        Vec2::ZERO
                    }
                });
                let n = idx.map(|i| {
                    if m.normals.len() >= 3 * (i + 1) {
                        let n = Vec3::new(m.normals[3 * i], m.normals[3 * i + 1], m.normals[3 * i + 2]);
                        let n = n.normalize_or_zero();
                        if n == Vec3::ZERO { face_n } else { n }
                    } else {
                        face_n
                    }
                });
                tris.push(Tri { p0: p[0], e1: p[1] - p[0], e2: p[2] - p[0], uv, n });
            }
        }
        if tris.is_empty() {
            return Err(err("no triangles".into()));
        }
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for t in &tris {
            for p in [t.p0, t.p0 + t.e1, t.p0 + t.e2] {
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
        if !lo.is_finite() || !hi.is_finite() {
            return Err(err("non-finite vertex".into()));
        }
        Ok(Mesh { name: name.to_string(), tris, bounds_min: lo, bounds_max: hi })
    }

    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// Calls `hit` for every front-facing triangle the ray `o + t·d` crosses with `t > t_min`.
    /// `d` need not be normalised (t is in units of `d`).
    pub fn intersect_all(&self, o: Vec3, d: Vec3, t_min: f32, mut hit: impl FnMut(MeshHit)) {
        if !ray_box(o, d, self.bounds_min, self.bounds_max, t_min) {
            return;
        }
        for (i, tri) in self.tris.iter().enumerate() {
            // Möller–Trumbore with back-face culling (det > 0: counter-clockwise seen from the ray).
            let pv = d.cross(tri.e2);
            let det = tri.e1.dot(pv);
            if det <= 1e-12 {
                continue;
            }
            let inv = 1.0 / det;
            let tv = o - tri.p0;
            let b1 = tv.dot(pv) * inv;
            if !(0.0..=1.0).contains(&b1) {
                continue;
            }
            let qv = tv.cross(tri.e1);
            let b2 = d.dot(qv) * inv;
            if b2 < 0.0 || b1 + b2 > 1.0 {
                continue;
            }
            let t = tri.e2.dot(qv) * inv;
            if t > t_min {
                hit(MeshHit { t, tri: i as u32, b1, b2 });
            }
        }
    }

    /// Local position, UV and (unnormalised) shading normal at a hit.
    pub fn surface(&self, h: &MeshHit) -> (Vec3, Vec2, Vec3) {
        let tri = &self.tris[(h.tri as usize).min(self.tris.len() - 1)];
        let b0 = 1.0 - h.b1 - h.b2;
        let p = tri.p0 + h.b1 * tri.e1 + h.b2 * tri.e2;
        let uv = b0 * tri.uv[0] + h.b1 * tri.uv[1] + h.b2 * tri.uv[2];
        let n = b0 * tri.n[0] + h.b1 * tri.n[1] + h.b2 * tri.n[2];
        (p, uv, n)
    }
}

fn ray_box(o: Vec3, d: Vec3, lo: Vec3, hi: Vec3, t_min: f32) -> bool {
    let inv = d.recip();
    let a = (lo - o) * inv;
    let b = (hi - o) * inv;
    // NaN (0 · inf) compares false, so max/min ignore it; pad the box by a hair for flat meshes.
    let tn = a.min(b).max_element() - 1e-4;
    let tf = a.max(b).min_element() + 1e-4;
    tf >= tn && tf > t_min
}
