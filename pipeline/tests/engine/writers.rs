//! Writers: one per workspace (the lock), and several on one shared cache.

use std::collections::BTreeMap;
use std::fs;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;

use d2rf_pipeline::{LockError, Workspace, WorkspaceLock};
use serde_json::{json, Value};

#[test]
fn second_writer_is_refused_naming_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let first = WorkspaceLock::acquire(dir.path(), false, "d2rf pipeline run a.mp4").unwrap();
    let err = WorkspaceLock::acquire(dir.path(), false, "d2rf pipeline run b.mp4").unwrap_err();
    match &err {
        LockError::Held { holder, .. } => assert!(holder.contains("d2rf pipeline run a.mp4") && holder.contains(&std::process::id().to_string()), "{holder}"),
        e => panic!("{e}"),
    }
    drop(first);
    WorkspaceLock::acquire(dir.path(), false, "again").unwrap();
}

#[test]
fn a_waiting_writer_gets_the_lock_when_released() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().to_path_buf();
    let first = WorkspaceLock::acquire(&path, false, "first").unwrap();
    let got = Arc::new(AtomicU32::new(0));
    let g = got.clone();
    let p = path.clone();
    let t = std::thread::spawn(move || {
        let _l = WorkspaceLock::acquire(&p, true, "second").unwrap();
        g.store(1, Ordering::SeqCst);
    });
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert_eq!(got.load(Ordering::SeqCst), 0, "the second writer did not wait");
    drop(first);
    t.join().unwrap();
    assert_eq!(got.load(Ordering::SeqCst), 1);
}

/// Two writers of one key on a shared cache: the second finds the first's artifact and adopts
/// it (its own build discarded), unless it replaces on purpose (forced, damaged); the manifest
/// returned is the one the cache holds.
#[test]
fn a_second_writer_of_a_key_adopts_the_published_artifact() {
    use d2rf_pipeline::cache::Published;
    let dir = tempfile::tempdir().unwrap();
    let shared = dir.path().join("shared");
    let (a, b) = (Workspace::open(&dir.path().join("a"), Some(&shared)).unwrap(), Workspace::open(&dir.path().join("b"), Some(&shared)).unwrap());
    let ki = d2rf_pipeline::KeyInputs { stage: "s".into(), version: 1, params: json!({}), inputs: Default::default(), files: Default::default(), python: None };
    let build = |ws: &Workspace, text: &str| {
        let d = ws.store.new_build_dir("s", &ki.key()).unwrap();
        fs::write(d.join("out.txt"), text).unwrap();
        d
    };
    let (first, how) = a.store.publish(&build(&a, "first"), ki.clone(), 0.0, BTreeMap::new(), Value::Null, false).unwrap();
    assert_eq!(how, Published::New);
    let second_dir = build(&b, "second, different");
    let (second, how) = b.store.publish(&second_dir, ki.clone(), 0.0, BTreeMap::new(), Value::Null, false).unwrap();
    assert_eq!(how, Published::Adopted);
    assert_eq!(second.content_digest, first.content_digest);
    assert!(!second_dir.exists(), "the losing build is discarded");
    let art = a.store.artifact_dir("s", 1, &ki.key());
    assert_eq!(fs::read_to_string(art.join("out.txt")).unwrap(), "first");
    let (third, how) = b.store.publish(&build(&b, "third"), ki.clone(), 0.0, BTreeMap::new(), Value::Null, true).unwrap();
    assert_eq!(how, Published::Replaced);
    assert_ne!(third.content_digest, first.content_digest);
    assert_eq!(fs::read_to_string(art.join("out.txt")).unwrap(), "third");
    // Both workspaces recorded the shared cache: opened without it, they still use it.
    assert_eq!(Workspace::open(&dir.path().join("a"), None).unwrap().store.cache_root, shared.canonicalize().unwrap());
    // And gc of a workspace on a shared cache removes no artifact (others may use it).
    let r = d2rf_pipeline::gc::collect(&b, 0).unwrap();
    assert!(r.shared_cache_kept && r.artifacts.is_empty() && art.exists());
}

/// A shared cache on another file system than the workspace (here tmpfs `/dev/shm` against the
/// temp dir's disk, when they differ): the artifact is published all the same.
#[test]
fn a_cache_on_another_file_system_is_published_to() {
    use std::os::unix::fs::MetadataExt;
    let shm = std::path::Path::new("/dev/shm");
    let dir = tempfile::tempdir().unwrap();
    let Ok(cache) = tempfile::tempdir_in(shm) else { return };
    if fs::metadata(dir.path()).unwrap().dev() == fs::metadata(cache.path()).unwrap().dev() {
        return; // one file system here: nothing to show
    }
    let ws = Workspace::open(&dir.path().join("ws"), Some(cache.path())).unwrap();
    let ki = d2rf_pipeline::KeyInputs { stage: "s".into(), version: 1, params: json!({}), inputs: Default::default(), files: Default::default(), python: None };
    let build = ws.store.new_build_dir("s", &ki.key()).unwrap();
    fs::create_dir_all(build.join("sub")).unwrap();
    fs::write(build.join("sub/out.txt"), "across").unwrap();
    let (m, _) = ws.store.publish(&build, ki.clone(), 0.0, BTreeMap::new(), Value::Null, false).unwrap();
    let art = ws.store.artifact_dir("s", 1, &ki.key());
    assert_eq!(fs::read_to_string(art.join("sub/out.txt")).unwrap(), "across");
    assert_eq!(d2rf_pipeline::cache::read_manifest(&art).unwrap().unwrap().content_digest, m.content_digest);
    assert!(!build.exists());
    assert!(fs::read_dir(art.parent().unwrap()).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().starts_with(".incoming")));
}
