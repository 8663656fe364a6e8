//! Embeds the Python workers and the pinned requirements into the binary, so an installed `d2rf`
//! works from any directory. The package `d2rf_workers` is put together from two places:
//! * `python/d2rf_workers/**.py`: the protocol, the entry point and the shared `common/` helpers,
//!   embedded under their own paths;
//! * each stage folder's Python: `src/<stage>/worker.py` becomes the module `d2rf_workers.<stage>`
//!   and any other `src/<stage>/<name>.py` the module `d2rf_workers.<stage>_<name>`.
//!
//! `workers.rs` lists `(path in the package, contents)`; `worker_sources.rs` lists `(path in the
//! package, source file)` for the test that the embedded files are this checkout's.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn py_files(dir: &Path, recurse: bool) -> Vec<PathBuf> {
    let mut out = vec![];
    let Ok(entries) = std::fs::read_dir(dir) else { return out };
    for p in entries.filter_map(|e| e.ok().map(|e| e.path())) {
        if p.is_dir() && recurse {
            out.extend(py_files(&p, true));
        } else if p.extension().is_some_and(|x| x == "py") {
            out.push(p);
        }
    }
    out
}

fn main() {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let pkg = manifest.join("python").join("d2rf_workers");
    let stages = manifest.join("src");
    let mut files: Vec<(String, PathBuf)> = vec![];
    for f in py_files(&pkg, true) {
        let rel = f.strip_prefix(&pkg).unwrap().to_string_lossy().replace('\\', "/");
        files.push((format!("d2rf_workers/{rel}"), f));
    }
    let mut stage_dirs: Vec<PathBuf> = std::fs::read_dir(&stages).expect("stages/src exists").filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    stage_dirs.sort();
    for dir in stage_dirs {
        println!("cargo:rerun-if-changed={}", dir.display());
        let stage = dir.file_name().unwrap().to_string_lossy().into_owned();
        for f in py_files(&dir, false) {
            let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
            let module = if stem == "worker" { stage.clone() } else { format!("{stage}_{stem}") };
            files.push((format!("d2rf_workers/{module}.py"), f));
        }
    }
    files.sort();
    for w in files.windows(2) {
        assert!(w[0].0 != w[1].0, "two Python files embed as {}: {} and {}", w[0].0, w[0].1.display(), w[1].1.display());
    }
    println!("cargo:rerun-if-changed={}", pkg.display());
    println!("cargo:rerun-if-changed={}", pkg.join("common").display());
    let (mut embedded, mut sources) = (String::from("&[\n"), String::from("&[\n"));
    for (rel, f) in &files {
        println!("cargo:rerun-if-changed={}", f.display());
        writeln!(embedded, "    ({rel:?}, include_str!({:?})),", f.display().to_string()).unwrap();
        writeln!(sources, "    ({rel:?}, {:?}),", f.display().to_string()).unwrap();
    }
    embedded.push(']');
    sources.push(']');
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    std::fs::write(out.join("workers.rs"), embedded).unwrap();
    std::fs::write(out.join("worker_sources.rs"), sources).unwrap();
}
