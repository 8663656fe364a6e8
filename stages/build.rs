//! Embeds the Python worker package (`python/d2rf_workers/*.py`) and the pinned requirements into
//! the binary, so an installed `d2rf` works from any directory.

use std::fmt::Write as _;
use std::path::Path;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("python");
    println!("cargo:rerun-if-changed={}", root.display());
    let pkg = root.join("d2rf_workers");
    println!("cargo:rerun-if-changed={}", pkg.display());
    let mut files: Vec<_> = std::fs::read_dir(&pkg)
        .expect("stages/python/d2rf_workers exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "py"))
        .collect();
    files.sort();
    let mut out = String::from("&[\n");
    for f in &files {
        println!("cargo:rerun-if-changed={}", f.display());
        let name = f.file_name().unwrap().to_string_lossy();
        writeln!(out, "    (\"d2rf_workers/{name}\", include_str!({:?})),", f.display().to_string()).unwrap();
    }
    out.push(']');
    let dest = Path::new(&std::env::var("OUT_DIR").unwrap()).join("workers.rs");
    std::fs::write(dest, out).unwrap();
}
