//! Helpers the binary's integration tests share: running `d2rf`, the worker environment's
//! interpreter, and small test inputs made with OpenCV.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d2rf"))
}

pub fn d2rf(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

pub fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

/// The worker environment's interpreter (bootstrapping the managed one if needed, once).
pub fn python() -> &'static Path {
    static PY: OnceLock<PathBuf> = OnceLock::new();
    PY.get_or_init(|| {
        let o = d2rf(&["doctor", "--install", "--json"]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "d2rf doctor --install failed:\n{out}\n{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        PathBuf::from(v["python_path"].as_str().unwrap())
    })
}

/// Runs `code` with the worker environment's interpreter; panics with its stderr on failure.
pub fn py(code: &str) {
    let o = Command::new(python()).args(["-c", code]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A small test video (mp4v) of a textured image panning: `frames` frames of w×h.
pub fn make_video(path: &Path, frames: usize, w: u32, h: u32) {
    py(&format!(
        "import cv2, numpy as np\n\
         rng = np.random.default_rng(1)\n\
         base = (rng.random(({hh}, {ww}, 3)) * 255).astype(np.uint8)\n\
         vw = cv2.VideoWriter({p:?}, cv2.VideoWriter_fourcc(*'mp4v'), 10, ({w}, {h}))\n\
         assert vw.isOpened()\n\
         for i in range({frames}):\n    vw.write(np.ascontiguousarray(base[:{h}, i:i + {w}]))\n\
         vw.release()\n",
        hh = h + 4,
        ww = w as usize + frames + 4,
        p = path.to_str().unwrap(),
    ));
}
