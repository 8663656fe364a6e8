//! MP4 encoding through ffmpeg (a binary, never a shell): `$D2RF_FFMPEG`, else the one the
//! `imageio-ffmpeg` wheel of the worker environment ships (`$D2RF_PYTHON`, else the managed
//! environment, else `python3`).

use std::path::{Path, PathBuf};
use std::process::Command;

/// The ffmpeg binary, or why there is none.
pub fn find_ffmpeg() -> Result<PathBuf, String> {
    if let Some(p) = std::env::var_os("D2RF_FFMPEG") {
        let p = PathBuf::from(p);
        return if p.is_file() { Ok(p) } else { Err(format!("D2RF_FFMPEG={} is not a file", p.display())) };
    }
    let layout = crate::python_layout();
    let python = if layout.is_installed() { layout.python().to_path_buf() } else { PathBuf::from("python3") };
    let out = Command::new(&python)
        .args(["-c", "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())"])
        .output()
        .map_err(|e| format!("could not run {} ({e}); set D2RF_FFMPEG to an ffmpeg binary", python.display()))?;
    if !out.status.success() {
        return Err(format!("{} has no imageio-ffmpeg; set D2RF_FFMPEG, or run `d2rf doctor --install`", python.display()));
    }
    let p = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    if p.is_file() {
        Ok(p)
    } else {
        Err(format!("imageio-ffmpeg reported {}, which is not a file", p.display()))
    }
}

/// Encodes `frames_dir/%06d.png` as H.264 (yuv420p, crf 12, bit-exact: the same frames give the
/// same file) into `out`.
pub fn encode_mp4(ffmpeg: &Path, frames_dir: &Path, fps: u32, out: &Path) -> Result<(), String> {
    let output = Command::new(ffmpeg)
        .args(["-y", "-hide_banner", "-loglevel", "error", "-framerate"])
        .arg(fps.max(1).to_string())
        .arg("-i")
        .arg(frames_dir.join("%06d.png"))
        .args([
            "-c:v", "libx264", "-preset", "slow", "-crf", "12", "-pix_fmt", "yuv420p", "-threads", "1",
            "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-map_metadata", "-1", "-fflags", "+bitexact", "-flags:v", "+bitexact", "-movflags", "+faststart",
        ])
        .arg(out)
        .output()
        .map_err(|e| format!("could not run {}: {e}", ffmpeg.display()))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!("{} failed ({}): {}", ffmpeg.display(), output.status, String::from_utf8_lossy(&output.stderr).trim()))
    }
}
