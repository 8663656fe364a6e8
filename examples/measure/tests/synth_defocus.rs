//! The layered defocus renderer on hand-built scenes: a fronto-parallel plane is blurred with
//! exactly the disk of its CoC radius (paper eq. 4), an in-focus plane is unchanged, and occlusion
//! is handled (no background bleeding over a sharp foreground; a blurred foreground spreads).

use d2rf_measure::synth::defocus::{coc_radius, disk_weight};
use d2rf_measure::synth::mesh::MeshKind;
use d2rf_measure::synth::scene::{Object, ObjectMotion, Scene};
use d2rf_measure::synth::texture::TextureParams;
use d2rf_measure::synth::{self, rng::Rng, CameraPath, Motion, Setup, SynthOptions};
use glam::{Mat4, Quat, Vec2, Vec3};

const W: u32 = 64;
const H: u32 = 48;

fn quad(name: &str, size: f32, centre: Vec3, texture: TextureParams) -> Object {
    Object {
        name: name.into(),
        mesh: MeshKind::Quad,
        scale: Vec3::new(size, size, 1.0),
        rotation: Quat::IDENTITY,
        position: centre,
        motion: ObjectMotion::Static,
        texture,
        uv_scale: Vec2::splat(size),
    }
}

fn scene(objects: Vec<Object>) -> Scene {
    // ambient 1: colour = albedo exactly
    Scene { objects, light_dir: Vec3::Y, ambient: 1.0, sky: Vec3::ZERO, photos: vec![] }
}

fn opts(blur_px: f32, focus: f32) -> SynthOptions {
    SynthOptions {
        seed: 0,
        frames: 1,
        width: W,
        height: H,
        blur_px,
        focus_sweep: Some((focus, focus)),
        motion: Motion::None,
        camera: CameraPath::Static,
        video: false,
        ..Default::default()
    }
}

fn setup(o: &SynthOptions, s: Scene) -> Setup {
    synth::setup_with(o, s, None, vec![Mat4::IDENTITY]).unwrap()
}

fn textured_plane(z: f32) -> Scene {
    let mut t = TextureParams::random(&mut Rng::new(11));
    t.base_freq = 3.0; // detail of a few pixels at this distance
    scene(vec![quad("plane", 40.0, Vec3::new(0.0, 0.0, -z), t)])
}

/// Direct convolution with the antialiased disk w = clamp(γ + 0.5 − r, 0, 1), normalised.
fn disk_convolve(img: &[Vec3], w: usize, h: usize, radius: f32, x: usize, y: usize) -> Vec3 {
    let r = (radius + 0.5).ceil() as i32;
    let (mut s, mut n) = (Vec3::ZERO, 0.0f32);
    for dy in -r..=r {
        for dx in -r..=r {
            let wt = disk_weight(radius, dx, dy);
            if wt > 0.0 {
                let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                assert!(xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h);
                s += wt * img[yy as usize * w + xx as usize];
                n += wt;
            }
        }
    }
    s / n
}

#[test]
fn plane_is_blurred_by_the_disk_of_its_coc() {
    let z = 4.0;
    let zf = 2.0;
    let o = opts(3.0, zf);
    let s = setup(&o, textured_plane(z));
    let gamma = coc_radius(s.aperture, s.intrinsics.fx, z, zf);
    assert!((gamma - 2.91).abs() < 0.05, "γ = {gamma}"); // 3 px max CoC over the ±3 % depth range
    let f = s.render_frame(0).unwrap();
    let (w, h) = (W as usize, H as usize);
    let margin = (gamma + 1.5).ceil() as usize;
    let mut max_err = 0.0f32;
    let mut change = 0.0f32;
    for y in margin..h - margin {
        for x in margin..w - margin {
            let want = disk_convolve(&f.left.color, w, h, gamma, x, y);
            let got = f.defocused[y * w + x];
            max_err = max_err.max((want - got).abs().max_element());
            change = change.max((f.left.color[y * w + x] - got).abs().max_element());
        }
    }
    assert!(max_err < 1e-4, "defocused differs from the disk convolution by {max_err}");
    assert!(change > 0.05, "the blur did nothing visible (max change {change})");
}

#[test]
fn plane_in_focus_is_unchanged() {
    let z = 4.0;
    let s = setup(&opts(3.0, z), textured_plane(z));
    let gamma = coc_radius(s.aperture, s.intrinsics.fx, z, z);
    assert!(gamma < 1e-3, "γ = {gamma}");
    let f = s.render_frame(0).unwrap();
    let max = f.left.color.iter().zip(&f.defocused).map(|(a, b)| (*a - *b).abs().max_element()).fold(0.0, f32::max);
    assert!(max < 1e-5, "in-focus plane changed by {max}");
}

const RED: Vec3 = Vec3::new(1.0, 0.0, 0.0);
const BLUE: Vec3 = Vec3::new(0.0, 0.0, 1.0);

/// A red square (side 1.2, at z = 3) in front of a blue wall (z = 8).
fn two_planes() -> Scene {
    scene(vec![
        quad("wall", 40.0, Vec3::new(0.0, 0.0, -8.0), TextureParams::flat(BLUE)),
        quad("square", 1.2, Vec3::new(0.0, 0.0, -3.0), TextureParams::flat(RED)),
    ])
}

/// Pixels whose own and 8 neighbours' centre rays hit the square: fully covered by it.
fn inside_square(s: &Setup, f: &synth::FrameRender) -> Vec<bool> {
    let (w, h) = (W as usize, H as usize);
    let fg = |x: usize, y: usize| f.left.center[y * w + x].object == 1;
    let _ = s;
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            x > 0 && y > 0 && x + 1 < w && y + 1 < h && (0..9).all(|k| fg(x + k % 3 - 1, y + k / 3 - 1))
        })
        .collect()
}

#[test]
fn sharp_foreground_does_not_take_the_blurred_background() {
    let s = setup(&opts(4.0, 3.0), two_planes());
    let f = s.render_frame(0).unwrap();
    let inside = inside_square(&s, &f);
    let n_inside = inside.iter().filter(|&&v| v).count();
    assert!(n_inside > 50, "square too small: {n_inside} px");
    for (i, &is_in) in inside.iter().enumerate() {
        if is_in {
            let d = f.defocused[i];
            assert!((d - RED).abs().max_element() < 1e-5, "background bled onto the sharp foreground at {i}: {d}");
        }
    }
    // and the background is blurred indeed: the wall's CoC is large
    let gamma_bg = coc_radius(s.aperture, s.intrinsics.fx, 8.0, 3.0);
    assert!(gamma_bg > 2.0, "γ(background) = {gamma_bg}");
}

#[test]
fn blurred_foreground_spreads_over_the_sharp_background() {
    let s = setup(&opts(4.0, 8.0), two_planes());
    let gamma_fg = coc_radius(s.aperture, s.intrinsics.fx, 3.0, 8.0);
    assert!(gamma_fg > 3.0, "γ(foreground) = {gamma_fg}");
    let f = s.render_frame(0).unwrap();
    let (w, h) = (W as usize, H as usize);
    // distance (px) of each pixel centre outside the square's silhouette, from the centre hits
    let fg: Vec<bool> = f.left.center.iter().map(|c| c.object == 1).collect();
    let dist_out = |x: usize, y: usize| -> f32 {
        let mut best = f32::INFINITY;
        for yy in 0..h {
            for xx in 0..w {
                if fg[yy * w + xx] {
                    let d = ((xx as f32 - x as f32).powi(2) + (yy as f32 - y as f32).powi(2)).sqrt();
                    best = best.min(d);
                }
            }
        }
        best
    };
    let (mut spread, mut near_n, mut far_clean) = (0usize, 0usize, true);
    for y in 0..h {
        for x in 0..w {
            if fg[y * w + x] {
                continue;
            }
            let d = dist_out(x, y);
            let c = f.defocused[y * w + x];
            // coverage normalisation: red + blue = 1 everywhere (flat colours, no green)
            assert!((c.x + c.z - 1.0).abs() < 1e-4 && c.y.abs() < 1e-6, "not a red/blue mix at ({x},{y}): {c}");
            if d <= gamma_fg - 1.5 {
                near_n += 1;
                if c.x > 0.05 {
                    spread += 1;
                }
            }
            if d > gamma_fg + 1.5 && c.x > 1e-5 {
                far_clean = false;
            }
        }
    }
    assert!(near_n > 20 && spread == near_n, "foreground spread into {spread} of {near_n} nearby background pixels");
    assert!(far_clean, "foreground colour beyond its CoC");
}
