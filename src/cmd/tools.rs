//! `d2rf render`, `d2rf synth`, `d2rf eval`: the model and the measuring stick, from the shell.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use d2rf_pipeline::ProgressSet;
use d2rf_measure::synth::{self, SynthOptions};
use serde_json::json;

use super::UsageError;
use crate::cli::{EvalArgs, ExportArgs, ImportArgs, RenderArgs, SynthArgs};

/// The current artifact of `stage` in a workspace, or a clear error.
pub(crate) fn current_artifact(workspace: &Path, stage: &str) -> Result<PathBuf> {
    let ws = super::open_workspace(workspace)?;
    let p = ws.pointer(stage).ok_or_else(|| UsageError(format!("{}: no {stage} artifact yet; run `d2rf pipeline run` first", workspace.display())))?;
    Ok(ws.artifact_dir(&p))
}

pub fn render(a: RenderArgs) -> Result<ExitCode> {
    let ws = super::open_workspace(&a.workspace)?;
    // The cameras first: a bad file is refused before the model is loaded.
    let (cameras, given) = match &a.cameras {
        Some(c) => (super::existing(c, "--cameras")?, true),
        None => (current_artifact(&a.workspace, "poses")?.join("transforms.json"), false),
    };
    let cams = d2rf_stages::common::cameras::Cameras::read_transforms(&cameras).map_err(|e| UsageError(e.to_string()))?;
    if cams.frames.is_empty() {
        return Err(UsageError(format!("{}: no frames to render", cameras.display())).into());
    }
    let mut views = d2rf_stages::render::views_from_cameras(&cams);
    // --cameras: each frame's file_path, sub-folders kept, under --out. The training cameras
    // (no --cameras) are written under their frame names.
    let mut added_png = Vec::new();
    if given {
        let paths: Vec<&str> = cams.frames.iter().map(|f| f.file_path.as_str()).collect();
        let names = crate::render_names::output_names(&paths, cameras.parent().unwrap_or(Path::new("/")))
            .map_err(|e| UsageError(format!("{}: {e}", cameras.display())))?;
        for (v, n) in views.iter_mut().zip(names) {
            if n.added_png {
                added_png.push(n.rel.display().to_string());
            }
            v.name = n.rel.to_string_lossy().into_owned();
        }
    }
    let p = ws.pointer("train").ok_or_else(|| UsageError(format!("{}: no train artifact yet; run `d2rf pipeline run` first", a.workspace.display())))?;
    let train = ws.artifact_dir(&p);
    let progress = ProgressSet::new(!a.json);
    let bar = progress.stage("render");
    let device = d2rf_stages::train::device(&a.device)?;
    let model = d2rf_stages::render::load_model(&train, &device)?;
    d2rf_stages::render::render_views(&model, &views, &a.out, None, a.chunk, &bar)?;
    bar.finish();
    // What was written, counted on disk.
    let files: Vec<&str> = views.iter().map(|v| v.name.as_str()).filter(|n| a.out.join(n).is_file()).collect();
    let in_sub_folders = files.iter().filter(|n| Path::new(n).components().count() > 1).count();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"views": files.len(), "files": files, "png_added": added_png, "out": a.out, "cameras": cameras}))?);
    } else {
        let sub = if in_sub_folders > 0 { format!(" ({in_sub_folders} in sub-folders)") } else { String::new() };
        println!("rendered {} views into {}{sub}", files.len(), a.out.display());
        if !added_png.is_empty() {
            println!("note: {} file_path(s) had no image extension; .png added (e.g. {})", added_png.len(), added_png[0]);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let bad = || UsageError(format!("--size {s}: expected WxH, e.g. 192x108"));
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok((w.trim().parse().map_err(|_| bad())?, h.trim().parse().map_err(|_| bad())?))
}

fn parse_enum<T: serde::de::DeserializeOwned>(flag: &str, v: &str, valid: &str) -> Result<T> {
    serde_json::from_value(json!(v)).map_err(|_| UsageError(format!("{flag} {v}: expected one of {valid}")).into())
}

pub fn synth(a: SynthArgs) -> Result<ExitCode> {
    let opts = match (&a.suite, &a.scene) {
        (Some(suite), Some(name)) => {
            let suite = synth::load_suite(suite)?;
            let valid = suite.scenes.iter().map(|s| s.name.clone()).collect::<Vec<_>>().join(", ");
            suite.scenes.into_iter().find(|s| &s.name == name).map(|s| s.options).ok_or_else(|| UsageError(format!("no scene '{name}' in the suite; scenes: {valid}")))?
        }
        (Some(_), None) => return Err(UsageError("--suite needs --scene NAME".into()).into()),
        _ => {
            let (width, height) = parse_size(&a.size)?;
            let focus_sweep = match &a.focus_sweep {
                Some(s) => {
                    let bad = || UsageError(format!("--focus-sweep {s}: expected A:B (two distances)"));
                    let (x, y) = s.split_once(':').ok_or_else(bad)?;
                    Some((x.trim().parse().map_err(|_| bad())?, y.trim().parse().map_err(|_| bad())?))
                }
                None => None,
            };
            SynthOptions {
                seed: a.seed,
                frames: a.frames,
                width,
                height,
                blur_px: a.blur,
                focus_sweep,
                motion: parse_enum("--motion", &a.motion, "none, slow, fast, towards, stop-start")?,
                camera: parse_enum("--camera", &a.camera, "static, still, pan, handheld, dolly, orbit")?,
                texture: parse_enum("--texture", &a.texture, "noise, photo, tiles, bricks, stripes, checker, weak, fine")?,
                photos: a.photos.clone(),
                movers: a.movers,
                mover_speed: a.mover_speed,
                mover_size: a.mover_size,
                sharp: a.sharp,
                ..SynthOptions::default()
            }
        }
    };
    opts.validate().map_err(|e| UsageError(e.to_string()))?;
    let progress = ProgressSet::new(!a.json);
    let bar = progress.stage("synth");
    let summary = synth::generate(&opts, &a.out, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} frames {}×{} in {:.1} s → {}\nmean PSNR of the defocused input against the sharp frames: {:.2} dB (max CoC {:.1} px)",
            summary.frames, summary.width, summary.height, summary.seconds, a.out.display(), summary.mean_psnr_defocused_vs_sharp, summary.max_coc_px
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The scene's test cameras in the run's world: carried by the similarity that maps the scene's
/// training cameras onto the run's (the identity for a run given the scene's own cameras, a
/// real change for COLMAP's). Written to the workspace's eval folder, whose path is returned.
fn test_cameras_in_run(ws: &d2rf_pipeline::Workspace, cams: &Path, scene: &Path, notes: &mut Vec<String>) -> Result<PathBuf> {
    use d2rf_measure::eval::align;
    use d2rf_stages::common::cameras::Cameras;
    let artifact = |stage: &str| ws.pointer(stage).map(|p| ws.artifact_dir(&p));
    let test = Cameras::read_transforms(cams).map_err(|e| UsageError(e.to_string()))?;
    let gt = Cameras::read_transforms(&scene.join("transforms.json")).map_err(|e| UsageError(e.to_string()))?;
    let run = artifact("poses").and_then(|d| d2rf_stages::common::pose_files::PosesArtifact(&d).cameras().ok());
    let names = align::scene_names(artifact("frames").as_deref());
    let Some(sim) = run.as_ref().and_then(|r| align::scene_to_run(&gt, r, &names)) else {
        notes.push("the run's cameras could not be aligned to the scene's (fewer than 3 in common, or no camera path): test cameras rendered as given".into());
        return Ok(cams.to_path_buf());
    };
    let run = run.expect("aligned to it");
    notes.push(format!(
        "test cameras carried into the run's world by the similarity of the training cameras (scale {:.4}), with the run's focal ({:+.2} % against the scene's)",
        sim.scale,
        100.0 * (run.fx * gt.width as f64 / run.width as f64 / gt.fx - 1.0)
    ));
    let path = ws.root.join("eval").join("test_cameras_aligned.json");
    std::fs::create_dir_all(path.parent().expect("a parent")).with_context(|| format!("creating {}", path.display()))?;
    let cams = align::with_run_intrinsics(&align::carried(&test, &sim), &gt, &run);
    cams.write_transforms(&path).map_err(|e| anyhow::anyhow!(e.to_string()))?;
    Ok(path)
}

/// What `eval` says about a run trained with `--preset smoke`.
const SMOKE_WARNING: &str = "this run used --preset smoke, which is for tests: its model is tiny and its render a meaningless image, so these scores say nothing about d2rf (use --preset fast)";

pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    let mut run_scores = None;
    let mut preset = None;
    let (renders, gt, masks) = match (&a.workspace, &a.renders) {
        (Some(ws), None) => {
            let w = super::open_workspace(ws)?;
            preset = w.read_plan().map(|p| p.preset);
            let artifact = |stage: &str| w.pointer(stage).map(|p| w.artifact_dir(&p));
            let mut scores = d2rf_measure::eval::run::evaluate_run(&artifact, &a.gt)?;
            if w.pointer("train").is_none() {
                // Nothing to render yet: the priors' scores are all there is.
                if a.json {
                    println!("{}", serde_json::to_string_pretty(&json!({"renders": null, "run": scores}))?);
                } else {
                    print!("{}note: no trained model yet; renders not scored\n", scores.to_table());
                }
                return Ok(ExitCode::SUCCESS);
            }
            let train = current_artifact(ws, "train")?;
            let cams = a.gt.join("test_cameras.json");
            if !cams.exists() {
                return Err(UsageError(format!("{}: not a synth scene (no test_cameras.json)", a.gt.display())).into());
            }
            let out = a.out.clone().unwrap_or_else(|| ws.join("eval").join("renders"));
            let cams = test_cameras_in_run(&w, &cams, &a.gt, &mut scores.notes)?;
            let progress = ProgressSet::new(!a.json);
            let bar = progress.stage("render");
            d2rf_stages::render::render_cameras(&train, &cams, &out, 4096, "cpu", &bar).context("rendering the test cameras")?;
            bar.finish();
            run_scores = Some(scores);
            (out, a.gt.join("gt/right_sharp"), Some(a.gt.join("gt/masks_right")))
        }
        (None, Some(r)) => (r.clone(), a.gt.clone(), a.masks.clone()),
        _ => return Err(UsageError("give --workspace DIR --gt SCENE_DIR, or --renders DIR --gt DIR".into()).into()),
    };
    let report = d2rf_measure::eval::evaluate_renders(&renders, &gt, masks.as_deref())?;
    let warning = (preset.as_deref() == Some("smoke")).then_some(SMOKE_WARNING);
    let doc = json!({"renders": report, "run": run_scores, "preset": preset, "warning": warning});
    if let Some(ws) = &a.workspace {
        // Kept in the workspace, and shown by its run report.
        let path = crate::report::eval_metrics_path(ws);
        std::fs::create_dir_all(path.parent().expect("a parent")).with_context(|| format!("creating {}", path.display()))?;
        std::fs::write(&path, serde_json::to_vec_pretty(&doc)?).with_context(|| format!("writing {}", path.display()))?;
        if let Err(e) = super::report::write(ws, None) {
            eprintln!("warning: the run report was not updated: {e:#}");
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{}", report.to_table());
        if let Some(r) = &run_scores {
            print!("{}", r.to_table());
        }
    }
    // After the tables, where the reader's eye ends up.
    if let Some(w) = warning {
        eprintln!("warning: {w}");
    }
    Ok(ExitCode::SUCCESS)
}

pub fn export(a: ExportArgs) -> Result<ExitCode> {
    let poses = current_artifact(&a.workspace, "poses").or_else(|_| current_artifact(&a.workspace, "sfm"))?;
    let files = d2rf_stages::common::pose_files::export_poses(&poses, &a.out)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"files": files}))?);
    } else {
        for f in files {
            println!("{}", f.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Converts the scene folder, then seals each converted folder as the artifact of the stage it
/// replaces (keyed by the scene folder's digest) and points the workspace at it.
pub fn import(a: ImportArgs) -> Result<ExitCode> {
    use d2rf_pipeline::{cache, Plan, WorkspaceLock};
    let scene = super::existing(&a.scene, "scene folder")?;
    let _lock = WorkspaceLock::acquire(&a.workspace, false, &format!("d2rf import {}", scene.display()))?;
    let ws = super::open_or_create(&a.workspace)?;
    let graph = d2rf_stages::graph();
    let stages: Vec<_> = graph.stages().collect();
    let plan = Plan::resolve(&stages, &d2rf_stages::presets(), &a.preset, &[], Default::default())?;
    let env = d2rf_stages::open_python(true)?;
    let progress = ProgressSet::new(!a.json);
    let bar = progress.stage("import");
    let staging = ws.store.tmp_path("import");
    let _ = std::fs::remove_dir_all(&staging);
    let imported = d2rf_stages::sfm::import_nsff(&env, &scene, &staging, &bar)?;
    bar.finish();
    let digest = cache::digest_path(&scene)?;
    let mut parts = vec![("frames", Some(imported.frames.clone())), ("sfm", Some(imported.sfm.clone())), ("depth", imported.depth.clone()), ("flow", imported.flow.clone()), ("masks", imported.masks.clone())];
    // The second pose pass is the imported cameras too.
    let poses_copy = staging.join("poses");
    copy_dir(&imported.sfm, &poses_copy)?;
    parts.push(("poses", Some(poses_copy)));
    let (mut imported_stages, mut missing) = (Vec::new(), Vec::new());
    for (stage, dir) in parts {
        let Some(dir) = dir else {
            if !a.json {
                println!("{stage:<8} not in the scene folder: run `d2rf stage run {stage} -w {}`", a.workspace.display());
            }
            missing.push(stage);
            continue;
        };
        seal(&ws, stage, &dir, json!({"imported_from": scene, "scene_digest": digest}), imported.report.clone())?;
        if !a.json {
            println!("{stage:<8} imported");
        }
        imported_stages.push(stage);
    }
    let _ = std::fs::remove_dir_all(&staging);
    ws.write_plan(&plan)?;
    let next = format!("d2rf stage run analyze -w {ws} && d2rf stage run train -w {ws} && d2rf stage run render -w {ws}", ws = a.workspace.display());
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({"workspace": ws.root, "imported": imported_stages, "missing": missing, "next": next}))?);
    } else {
        println!("next: {next}");
    }
    Ok(ExitCode::SUCCESS)
}

/// Seals the folder `dir` as the current `stage` artifact of `ws`, keyed by `params` alone (it was
/// made outside the pipeline: imported, or a bench's ground truth), with `summary` in its manifest.
pub(crate) fn seal(ws: &d2rf_pipeline::Workspace, stage: &str, dir: &Path, params: serde_json::Value, summary: serde_json::Value) -> Result<()> {
    let version = d2rf_stages::graph().get(stage)?.version();
    let key_inputs = d2rf_pipeline::KeyInputs { stage: stage.to_string(), version, params, inputs: Default::default(), files: Default::default(), python: None };
    let m = ws.store.commit(dir, key_inputs, d2rf_pipeline::cache::now_s(), super::tool_versions(), summary)?;
    ws.set_pointer(&d2rf_pipeline::workspace::Pointer { stage: stage.to_string(), version, key: m.key })?;
    Ok(())
}

fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        let dest = to.join(e.file_name());
        if e.file_type()?.is_dir() {
            copy_dir(&e.path(), &dest)?;
        } else {
            std::fs::copy(e.path(), dest)?;
        }
    }
    Ok(())
}
