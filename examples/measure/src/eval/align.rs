//! A run's cameras against a synth scene's: which scene frame each of the run's frames is (a run
//! keeps a subsample of the video's frames, renumbered), and the similarity that carries the
//! scene's world into the run's (COLMAP's world has its own origin, axes and scale), so the
//! scene's test cameras can be rendered by a model trained on estimated poses.

use std::collections::BTreeMap;
use std::path::Path;

use glam::{DMat3, DQuat, DVec3};

use super::Sim3;
use d2rf_stages::common::cameras::Cameras;
use d2rf_stages::frames::FramesIndex;

fn stem(p: &str) -> String {
    Path::new(p).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// The run's frame names → the scene's (`000003` → `000006` when every other frame was kept):
/// by the frames artifact's source index; the names themselves when there is no frames index.
pub fn scene_names(frames_artifact: Option<&Path>) -> BTreeMap<String, String> {
    let Some(index) = frames_artifact.and_then(|d| FramesIndex::read(d).ok()) else { return BTreeMap::new() };
    index.frames.iter().map(|f| (stem(&f.file), format!("{:06}", f.source_index))).collect()
}

/// The scene name of run frame `name` under `names` (itself when the map does not know it).
pub fn scene_name<'a>(names: &'a BTreeMap<String, String>, name: &'a str) -> &'a str {
    names.get(name).map(String::as_str).unwrap_or(name)
}

fn rotation(c2w: &[[f64; 4]; 4]) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(c2w[0][0], c2w[1][0], c2w[2][0]),
        DVec3::new(c2w[0][1], c2w[1][1], c2w[2][1]),
        DVec3::new(c2w[0][2], c2w[1][2], c2w[2][2]),
    )
}

fn centre(c2w: &[[f64; 4]; 4]) -> DVec3 {
    DVec3::new(c2w[0][3], c2w[1][3], c2w[2][3])
}

/// The similarity `run ≈ s·R·scene + t` from the cameras both know (matched by name through
/// `names`): the rotation is the mean of the per-camera rotations `R_run·R_sceneᵀ` (so a straight
/// pan, whose centres leave the roll about the path open, is still aligned), then scale and
/// translation are least squares on the centres. `None` with fewer than 3 common cameras or a
/// path too short to give a scale.
pub fn scene_to_run(scene: &Cameras, run: &Cameras, names: &BTreeMap<String, String>) -> Option<Sim3> {
    let by_name: BTreeMap<String, &[[f64; 4]; 4]> = scene.frames.iter().map(|f| (stem(&f.file_path), &f.c2w)).collect();
    let pairs: Vec<(&[[f64; 4]; 4], &[[f64; 4]; 4])> = run
        .frames
        .iter()
        .filter_map(|f| {
            let own = stem(&f.file_path);
            by_name.get(scene_name(names, &own)).map(|g| (*g, &f.c2w))
        })
        .collect();
    if pairs.len() < 3 {
        return None;
    }
    let quats: Vec<DQuat> = pairs.iter().map(|(g, e)| DQuat::from_mat3(&(rotation(e) * rotation(g).transpose())).normalize()).collect();
    let mut sum = DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0);
    for q in &quats {
        // q and −q are one rotation: sum them on one side.
        let q = if q.dot(quats[0]) < 0.0 { -*q } else { *q };
        sum = sum + q;
    }
    let rot = DMat3::from_quat(sum.normalize());
    let (g, e): (Vec<DVec3>, Vec<DVec3>) = pairs.iter().map(|(g, e)| (centre(g), centre(e))).unzip();
    let n = g.len() as f64;
    let (gm, em) = (g.iter().sum::<DVec3>() / n, e.iter().sum::<DVec3>() / n);
    let (mut num, mut den) = (0.0, 0.0);
    for (gi, ei) in g.iter().zip(&e) {
        let rg = rot * (*gi - gm);
        num += rg.dot(*ei - em);
        den += rg.length_squared();
    }
    let spread = g.iter().map(|p| (*p - gm).length()).fold(0.0, f64::max);
    if den <= 1e-18 || spread <= 1e-9 || num <= 0.0 {
        return None;
    }
    let scale = num / den;
    Some(Sim3 { scale, rotation: rot, translation: em - scale * (rot * gm) })
}

/// `cams` (in the scene's world) carried into the run's by `sim`: orientations turned, centres
/// moved; intrinsics, names and times kept.
pub fn carried(cams: &Cameras, sim: &Sim3) -> Cameras {
    let mut out = cams.clone();
    for f in &mut out.frames {
        let r = sim.rotation * rotation(&f.c2w);
        let c = sim.apply(centre(&f.c2w));
        for row in 0..3 {
            for col in 0..3 {
                f.c2w[row][col] = r.col(col)[row];
            }
            f.c2w[row][3] = c[row];
        }
    }
    out.bounds = None;
    out
}

/// `test` (cameras of the scene, like its training cameras `scene`) with the run's lens: the
/// run's focal and principal point (`run`'s, at the scene's resolution) in place of the scene's,
/// by the same ratio and offset. A run whose focal is a few per cent off has built its world for
/// that focal; rendered with the true one, its novel views would be zoomed against the truth.
pub fn with_run_intrinsics(test: &Cameras, scene: &Cameras, run: &Cameras) -> Cameras {
    let (sx, sy) = (scene.width as f64 / run.width as f64, scene.height as f64 / run.height as f64);
    let mut out = test.clone();
    out.fx *= run.fx * sx / scene.fx;
    out.fy *= run.fy * sy / scene.fy;
    out.cx += (run.cx * sx - scene.cx) * test.width as f64 / scene.width as f64;
    out.cy += (run.cy * sy - scene.cy) * test.height as f64 / scene.height as f64;
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use d2rf_stages::common::cameras::CameraFrame;

    fn cams(frames: Vec<([[f64; 4]; 4], &str)>) -> Cameras {
        Cameras {
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 32.0,
            cy: 24.0,
            k1: None,
            frames: frames.into_iter().map(|(c2w, n)| CameraFrame { file_path: format!("frames/{n}.png"), c2w, time: 0.0 }).collect(),
            bounds: None,
        }
    }

    fn pose(r: DMat3, c: DVec3) -> [[f64; 4]; 4] {
        let mut m = [[0.0; 4]; 4];
        for row in 0..3 {
            for col in 0..3 {
                m[row][col] = r.col(col)[row];
            }
            m[row][3] = c[row];
        }
        m[3][3] = 1.0;
        m
    }

    /// A straight pan (collinear centres, cameras slightly turned) seen in another world: the
    /// alignment recovers it, and carries a camera off the path where it belongs.
    #[test]
    fn a_straight_pan_in_another_world_is_aligned() {
        let truth = Sim3 { scale: 0.37, rotation: DMat3::from_euler(glam::EulerRot::XYZ, 0.4, -1.1, 2.0), translation: DVec3::new(3.0, -2.0, 0.5) };
        let scene_frames: Vec<_> = (0..6).map(|i| (pose(DMat3::from_rotation_y(0.02 * i as f64), DVec3::new(i as f64 * 0.1, 0.0, 0.0)), format!("{:06}", 2 * i))).collect();
        let scene = cams(scene_frames.iter().map(|(p, n)| (*p, n.as_str())).collect());
        let run_frames: Vec<_> = scene_frames.iter().enumerate().map(|(k, (p, _))| {
            let moved = carried(&cams(vec![(*p, "x")]), &truth);
            (moved.frames[0].c2w, format!("{k:06}"))
        }).collect();
        let run = cams(run_frames.iter().map(|(p, n)| (*p, n.as_str())).collect());
        let names: BTreeMap<String, String> = (0..6).map(|k| (format!("{k:06}"), format!("{:06}", 2 * k))).collect();
        let sim = scene_to_run(&scene, &run, &names).expect("aligned");
        assert!((sim.scale - truth.scale).abs() < 1e-9, "{}", sim.scale);
        let off = pose(DMat3::from_rotation_x(0.3), DVec3::new(0.25, 0.3, -0.2));
        let (a, b) = (carried(&cams(vec![(off, "t")]), &sim), carried(&cams(vec![(off, "t")]), &truth));
        for row in 0..3 {
            for col in 0..4 {
                assert!((a.frames[0].c2w[row][col] - b.frames[0].c2w[row][col]).abs() < 1e-9);
            }
        }
        // Without the name map the frames do not line up (000002 ≠ the run's 000002).
        assert!(scene_to_run(&scene, &run, &BTreeMap::new()).map_or(true, |s| (s.scale - truth.scale).abs() > 1e-3));
    }
}
