//! `kill -9` at seeded points of a smoke run: nothing false is cached, and the resumed run ends
//! with the uninterrupted run's artifacts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::common::*;
use crate::disk_full::limited;
use crate::{demo, manifest_of, s};

/// splitmix64: a seeded, reproducible stream of numbers (no dependency for it).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (self.next() >> 11) as f64 / (1u64 << 53) as f64 * (hi - lo)
    }
}

const STAGES: [&str; 9] = ["frames", "sfm", "flow", "depth", "masks", "poses", "analyze", "train", "render"];

/// Each stage's current artifact: (key, content digest).
fn digests(ws: &Path) -> BTreeMap<String, (String, String)> {
    let mut out = BTreeMap::new();
    for st in STAGES {
        let Ok(p) = std::fs::read(ws.join("current").join(format!("{st}.json"))) else { continue };
        let p: Value = serde_json::from_slice(&p).unwrap();
        let dir = ws.join("cache").join(format!("{st}-v{}", p["version"])).join(p["key"].as_str().unwrap());
        let m: Value = serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        out.insert(st.to_string(), (p["key"].as_str().unwrap().to_string(), m["content_digest"].as_str().unwrap().to_string()));
    }
    out
}

/// The step of training's newest complete checkpoint (0 when none).
fn latest_checkpoint(ws: &Path) -> u64 {
    let Ok(keys) = std::fs::read_dir(ws.join("scratch/train")) else { return 0 };
    keys.flatten()
        .filter_map(|k| std::fs::read_to_string(k.path().join("checkpoints/latest")).ok())
        .filter_map(|name| name.trim().trim_start_matches("step-").parse::<u64>().ok())
        .max()
        .unwrap_or(0)
}

/// The stages `pid` is building now (its `tmp/<stage>-<key>-<pid>` folders).
fn building(ws: &Path, pid: u32) -> Vec<String> {
    let suffix = format!("-{pid}");
    let mut out: Vec<String> = std::fs::read_dir(ws.join("tmp"))
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    let stage = n.strip_suffix(&suffix)?.split('-').next()?.to_string();
                    STAGES.contains(&stage.as_str()).then_some(stage)
                })
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// `kill -9` at ≥ 20 seeded random points of a smoke run (every stage, training the most), each
/// followed by a check that nothing false is cached; the run then completes with every stage's
/// artifact identical (key and content digest) to an uninterrupted run's.
///
/// A kill point is a stage and a fraction of that stage's uninterrupted build time, counted from
/// the moment its build folder appears (in training: from the checkpoint that opens one of its
/// thirds), and never later than the start of a stage that needs it. COLMAP's triangulation is not reproducible from run to
/// run (issue 22, item 8), so after the kills inside sfm the interrupted workspace is given the
/// uninterrupted run's sfm artifact, under the same key, as a shared cache would.
#[test]
fn kill_9_at_seeded_points_resumes_to_identical_artifacts() {
    let tmp = tempfile::tempdir().unwrap();
    python();
    let video = demo().join("video.mp4");
    let poses = demo().join("transforms.json");
    let run_args = |ws: &Path| -> Vec<String> {
        ["pipeline", "run", &s(&video), "-w", &s(ws), "--preset", "smoke", "--poses", &s(&poses), "--set", "render.video_frames=2", "--json"].iter().map(|a| a.to_string()).collect()
    };
    // The uninterrupted reference and each stage's build time.
    let a = tmp.path().join("a");
    let o = bin().args(run_args(&a)).output().unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let report: Value = serde_json::from_str(&out).unwrap();
    let seconds: BTreeMap<String, f64> = report["report"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["stage"].as_str().unwrap().to_string(), s["seconds"].as_f64().unwrap_or(0.0)))
        .collect();
    let reference = digests(&a);
    assert_eq!(reference.len(), STAGES.len(), "{out}");

    // The kill points: two per stage in graph order, and two in each third of training (the
    // smoke preset checkpoints every 8 of its 24 steps: a resumed run starts at the last
    // checkpoint, so training's points count from the checkpoint that opens their third);
    // fractions seeded.
    let mut rng = Rng(22);
    let mut points: Vec<(&str, u64, f64)> = Vec::new();
    for st in STAGES {
        let thirds: &[u64] = if st == "train" { &[0, 1, 2] } else { &[0] };
        for third in thirds {
            let mut f: Vec<f64> = (0..2).map(|_| rng.uniform(0.05, 0.95)).collect();
            f.sort_by(f64::total_cmp);
            points.extend(f.into_iter().map(|x| (st, *third, x)));
        }
    }
    let b = tmp.path().join("b");
    let (mut tried, mut survived) = (0, 0);
    let mut landed: BTreeMap<String, usize> = BTreeMap::new();
    let mut problems = Vec::new();
    let mut sfm_given = false;
    let mut trail: Vec<String> = Vec::new();
    for (target, third, fraction) in &points {
        if *target != "frames" && *target != "sfm" && !sfm_given {
            // Give b the reference's sfm artifact (same key: frames are reproducible).
            let (key, _) = &reference["sfm"];
            let from = std::fs::read_dir(a.join("cache")).unwrap().flatten().find(|d| d.file_name().to_string_lossy().starts_with("sfm-v")).unwrap().path();
            let to = b.join("cache").join(from.file_name().unwrap()).join(key);
            std::fs::create_dir_all(to.parent().unwrap()).unwrap();
            let _ = std::fs::remove_dir_all(&to); // b's own, when a kill came only after it
            copy_dir(&from.join(key), &to);
            sfm_given = true;
        }
        let target_at = STAGES.iter().position(|s| s == target).unwrap();
        let mut child = bin().args(run_args(&b)).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
        let pid = child.id();
        // Within training, a third is short (and timings vary with the machine's load): its
        // point is at most 0.3 s past the checkpoint that opens it.
        let span = if *target == "train" { (seconds["train"] / 3.0).min(0.3) } else { seconds[*target] };
        let dur = Duration::from_secs_f64(span * fraction);
        // Stages that start only once the target is done: when one of them starts, the kill
        // comes at once (so no kill point is ever skipped past, however fast this run is).
        let first_dependant = match target_at {
            1 => 3,     // sfm: depth (flow runs beside it)
            2 | 3 => 4, // flow, depth: masks
            p => p + 1,
        };
        let mut seen: Option<Instant> = None;
        let exited = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break Some(st);
            }
            let now = building(&b, pid);
            let dependant = now.iter().any(|s| STAGES.iter().position(|x| x == s).unwrap() >= first_dependant);
            if dependant {
                break None;
            }
            // Training's thirds open with a checkpoint (every 8 of the smoke preset's 24 steps).
            let reached = now.iter().any(|s| s == target) && (*third == 0 || latest_checkpoint(&b) >= 8 * third);
            if seen.is_none() && reached {
                seen = Some(Instant::now());
            }
            if seen.is_some_and(|t| t.elapsed() >= dur) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        if exited.is_some() {
            continue; // it finished before the point: not a kill
        }
        let at = building(&b, pid);
        // SAFETY: signals the child this test started.
        unsafe {
            libc::kill(pid as i32, libc::SIGKILL);
        }
        child.wait().unwrap();
        tried += 1;
        let where_ = if at.is_empty() { "between stages".to_string() } else { at.join("+") };
        trail.push(format!("{target}/{third}@{fraction:.2} (+{:.2}s of {span:.2}s) → {where_}", seen.map_or(0.0, |t| t.elapsed().as_secs_f64())));
        *landed.entry(where_.clone()).or_default() += 1;
        // Nothing false cached: every artifact verifies, every pointer names a complete one.
        let o = d2rf(&["cache", "verify", "-w", &s(&b)]);
        let (vout, verr) = text(&o);
        if o.status.success() {
            survived += 1;
        } else {
            problems.push(format!("after a kill in {where_} ({target} third {third} at {fraction:.2}): cache verify:\n{vout}\n{verr}"));
        }
    }
    // The rerun completes, and removes the killed builds' leftovers.
    let o = bin().args(run_args(&b)).output().unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let leftovers: Vec<_> = std::fs::read_dir(b.join("tmp")).map(|d| d.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
    let resumed = digests(&b);
    let differing: Vec<&str> = STAGES.iter().copied().filter(|s| reference.get(*s) != resumed.get(*s)).collect();
    println!("FAULTS kills survived {survived}/{tried} (landed: {landed:?}); artifacts identical to the uninterrupted run: {}/{}", STAGES.len() - differing.len(), STAGES.len());
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert!(tried >= 20, "only {tried} kills landed: {landed:?}");
    assert!(landed.keys().any(|k| k.contains("train")), "no kill landed in training: {landed:?}\n{}\nreference seconds {seconds:?}", trail.join("\n"));
    let files_differing: Vec<String> = differing.iter().flat_map(|st| files_that_differ(&artifact_of(&a, st), &artifact_of(&b, st)).into_iter().map(move |f| format!("{st}/{f}"))).collect();
    // For a text file that differs, its first differing line in each.
    let first_diff: Vec<String> = files_differing
        .iter()
        .filter(|f| f.ends_with(".json") || f.ends_with(".jsonl"))
        .filter_map(|f| {
            let (st, rel) = f.split_once('/')?;
            let (x, y) = (std::fs::read_to_string(artifact_of(&a, st).join(rel)).ok()?, std::fs::read_to_string(artifact_of(&b, st).join(rel)).ok()?);
            let n = x.lines().zip(y.lines()).position(|(p, q)| p != q).unwrap_or(x.lines().count().min(y.lines().count()));
            Some(format!("{f} line {n}: uninterrupted {:?} / resumed {:?} ({} / {} lines)", x.lines().nth(n), y.lines().nth(n), x.lines().count(), y.lines().count()))
        })
        .collect();
    assert!(differing.is_empty(), "artifacts differ from the uninterrupted run: {differing:?}; files: {files_differing:?}\n{}", first_diff.join("\n"));
    assert!(leftovers.is_empty(), "tmp/ keeps {leftovers:?}");

    // A file-size limit (a full disk, as far as the writer can tell) on a Rust-side writer: the
    // render command names the file and the cause, and leaves the workspace as it was.
    let views = tmp.path().join("views");
    let o = limited(bin().args(["render", "-w", &s(&b), "--out", &s(&views)]), 64).output().unwrap();
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains(&s(&views)) && err.contains(".png") && err.contains("File too large"), "{err}");
    assert_eq!(err.matches("os error").count(), 1, "{err}");
    assert!(!views.join("000000.png").exists(), "a truncated image was left behind");
    assert_eq!(digests(&b), resumed);

    // render --cameras: names keep their sub-folders under --out, get .png when they have no
    // extension, and the summary counts what was written.
    let mut cams: Value = serde_json::from_slice(&std::fs::read(demo().join("test_cameras.json")).unwrap()).unwrap();
    let frames = cams["frames"].as_array_mut().unwrap();
    frames.truncate(3);
    for (f, name) in frames.iter_mut().zip(["left/a.png", "right/a.png", "./test/r_0"]) {
        f["file_path"] = json!(name);
    }
    let cams_file = tmp.path().join("cams.json");
    std::fs::write(&cams_file, cams.to_string()).unwrap();
    let named = tmp.path().join("named");
    let o = d2rf(&["render", "-w", &s(&b), "--cameras", &s(&cams_file), "--out", &s(&named), "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["views"], 3);
    assert_eq!(v["files"], json!(["left/a.png", "right/a.png", "test/r_0.png"]));
    assert_eq!(v["png_added"], json!(["test/r_0.png"]));
    for f in ["left/a.png", "right/a.png", "test/r_0.png"] {
        assert!(image_size(&named.join(f)) > 0, "{f}");
    }
}

/// The current artifact's folder of `stage`.
fn artifact_of(ws: &Path, stage: &str) -> PathBuf {
    let p: Value = serde_json::from_slice(&std::fs::read(ws.join("current").join(format!("{stage}.json"))).unwrap()).unwrap();
    ws.join("cache").join(format!("{stage}-v{}", p["version"])).join(p["key"].as_str().unwrap())
}

/// The files whose digests differ between two artifacts' manifests (or that only one has).
fn files_that_differ(x: &Path, y: &Path) -> Vec<String> {
    let files = |d: &Path| -> BTreeMap<String, Value> {
        manifest_of(d)["files"].as_array().unwrap().iter().map(|f| (f["path"].as_str().unwrap().to_string(), f["blake3"].clone())).collect()
    };
    let (fx, fy) = (files(x), files(y));
    fx.keys().chain(fy.keys()).filter(|k| fx.get(*k) != fy.get(*k)).cloned().collect::<std::collections::BTreeSet<_>>().into_iter().collect()
}

fn image_size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}
