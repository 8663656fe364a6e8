//! The cameras and sparse points, seen from above.

use std::fmt::Write as _;
use std::path::Path;

use serde_json::Value;

use crate::report::html::{escape, json_view, table};
use crate::report::svg::{self, CameraMark};
use crate::report::{read_json, Sources};

/// Sparse points of a PLY file (ASCII or binary little-endian; x y z and optional uchar colour).
pub(crate) fn read_ply(path: &Path) -> Option<Vec<([f64; 3], [u8; 3])>> {
    let bytes = std::fs::read(path).ok()?;
    let end = bytes.windows(11).position(|w| w == b"end_header\n")? + 11;
    let header = std::str::from_utf8(&bytes[..end]).ok()?;
    let mut format = "";
    let mut count = 0usize;
    let mut props: Vec<(String, String)> = Vec::new();
    let mut in_vertex = false;
    for line in header.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", fmt, ..] => format = fmt,
            ["element", name, n] => {
                in_vertex = *name == "vertex";
                if in_vertex {
                    count = n.parse().ok()?;
                }
            }
            ["property", ty, name] if in_vertex => props.push((ty.to_string(), name.to_string())),
            _ => {}
        }
    }
    let size = |ty: &str| match ty {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        _ => 8,
    };
    let idx = |n: &str| props.iter().position(|(_, p)| p == n);
    let (ix, iy, iz) = (idx("x")?, idx("y")?, idx("z")?);
    let (ir, ig, ib) = (idx("red"), idx("green"), idx("blue"));
    let mut out = Vec::with_capacity(count);
    if format == "ascii" {
        let text = std::str::from_utf8(&bytes[end..]).ok()?;
        for line in text.lines().take(count) {
            let v: Vec<f64> = line.split_whitespace().filter_map(|t| t.parse().ok()).collect();
            let c = |i: Option<usize>| i.and_then(|i| v.get(i)).map_or(160, |x| *x as u8);
            out.push(([*v.get(ix)?, *v.get(iy)?, *v.get(iz)?], [c(ir), c(ig), c(ib)]));
        }
    } else if format == "binary_little_endian" {
        let stride: usize = props.iter().map(|(t, _)| size(t)).sum();
        let offsets: Vec<usize> = props.iter().scan(0, |o, (t, _)| {
            let at = *o;
            *o += size(t);
            Some(at)
        }).collect();
        let value = |rec: &[u8], i: usize| -> f64 {
            let b = &rec[offsets[i]..offsets[i] + size(&props[i].0)];
            match props[i].0.as_str() {
                "float" | "float32" => f32::from_le_bytes(b.try_into().unwrap()) as f64,
                "double" | "float64" => f64::from_le_bytes(b.try_into().unwrap()),
                "uchar" | "uint8" => b[0] as f64,
                "char" | "int8" => b[0] as i8 as f64,
                "short" | "int16" => i16::from_le_bytes(b.try_into().unwrap()) as f64,
                "ushort" | "uint16" => u16::from_le_bytes(b.try_into().unwrap()) as f64,
                "int" | "int32" => i32::from_le_bytes(b.try_into().unwrap()) as f64,
                _ => u32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
            }
        };
        for rec in bytes[end..].chunks_exact(stride).take(count) {
            let c = |i: Option<usize>| i.map_or(160, |i| value(rec, i) as u8);
            out.push(([value(rec, ix), value(rec, iy), value(rec, iz)], [c(ir), c(ig), c(ib)]));
        }
    } else {
        return None;
    }
    Some(out)
}

pub(super) fn cameras(src: &Sources) -> Option<String> {
    let poses = src.artifact("poses").or_else(|| src.artifact("sfm"))?;
    let t = read_json(&poses.join("transforms.json"))?;
    let frames = t.get("frames")?.as_array()?;
    let mats: Vec<([f64; 3], [f64; 3], [f64; 3], f64)> = frames
        .iter()
        .filter_map(|f| {
            let m = f.get("transform_matrix")?.as_array()?;
            let row = |r: usize| -> Option<Vec<f64>> { m.get(r)?.as_array()?.iter().map(Value::as_f64).collect() };
            let (r0, r1, r2) = (row(0)?, row(1)?, row(2)?);
            let col = |c: usize| [r0[c], r1[c], r2[c]];
            // OpenGL axes: column 0 is the camera's right, column 2 its back (it looks down −z).
            let back = col(2);
            Some((col(3), col(0), [-back[0], -back[1], -back[2]], f.get("time").and_then(Value::as_f64).unwrap_or(0.0)))
        })
        .collect();
    if mats.is_empty() {
        return None;
    }
    // The plot's plane: the cameras' mean right and mean viewing direction (orthogonalised).
    let n = mats.len() as f64;
    let mean = |get: &dyn Fn(&([f64; 3], [f64; 3], [f64; 3], f64)) -> [f64; 3]| -> [f64; 3] {
        let s = mats.iter().map(get).fold([0.0; 3], |a, v| [a[0] + v[0], a[1] + v[1], a[2] + v[2]]);
        [s[0] / n, s[1] / n, s[2] / n]
    };
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let norm = |a: [f64; 3]| {
        let l = dot(a, a).sqrt().max(1e-12);
        [a[0] / l, a[1] / l, a[2] / l]
    };
    let centre = mean(&|m| m.0);
    let u = norm(mean(&|m| m.1));
    let f = mean(&|m| m.2);
    let v = norm([f[0] - dot(f, u) * u[0], f[1] - dot(f, u) * u[1], f[2] - dot(f, u) * u[2]]);
    let project = |p: [f64; 3]| {
        let d = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
        (dot(d, u), dot(d, v))
    };
    let marks: Vec<CameraMark> = mats.iter().map(|m| CameraMark { at: project(m.0), dir: (dot(m.2, u), dot(m.2, v)), time: m.3 }).collect();
    let points = read_ply(&poses.join("points.ply")).unwrap_or_default();
    // At most 4000 points drawn, every k-th.
    let step = points.len().div_ceil(4000).max(1);
    let drawn: Vec<(f64, f64, [u8; 3])> = points.iter().step_by(step).map(|(p, c)| {
        let (x, y) = project(*p);
        (x, y, *c)
    }).collect();
    let mut body = String::new();
    let _ = write!(body, r#"<div class="plots">{}</div>"#, svg::top_down("Top-down view", &marks, &drawn));
    let summary = read_json(&poses.join("summary.json"));
    if let Some(s) = summary.as_ref().and_then(Value::as_object) {
        let keep = ["source", "registered", "frames", "registered_fraction", "mean_reprojection_error_px", "points", "focal_px", "camera_model", "masked"];
        let rows: Vec<Vec<String>> = keep.iter().filter_map(|k| s.get(*k).map(|v| vec![escape(k), json_view(v, 0)])).collect();
        body.push_str(&table(&["camera poses", ""], &rows));
    }
    let _ = write!(body, "<p>{} cameras, {} sparse points (<code>results/cameras/</code>).</p>", mats.len(), points.len());
    Some(body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_and_ascii_ply_read_alike() {
        let dir = tempfile::tempdir().unwrap();
        let ascii = dir.path().join("a.ply");
        std::fs::write(&ascii, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n1 2 3 255 0 0\n-1 0.5 2 0 255 0\n").unwrap();
        let mut bin = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n".to_vec();
        for (p, c) in [([1f32, 2.0, 3.0], [255u8, 0, 0]), ([-1.0, 0.5, 2.0], [0, 255, 0])] {
            for x in p {
                bin.extend(x.to_le_bytes());
            }
            bin.extend(c);
        }
        let binary = dir.path().join("b.ply");
        std::fs::write(&binary, bin).unwrap();
        let a = read_ply(&ascii).unwrap();
        assert_eq!(a, read_ply(&binary).unwrap());
        assert_eq!(a[1], ([-1.0, 0.5, 2.0], [0, 255, 0]));
    }
}
