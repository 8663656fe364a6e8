//! A full disk, as far as a writer can tell: a file-size limit.

use std::os::unix::process::CommandExt;
use std::process::Command;

use crate::common::*;
use crate::{cached, s};

/// `cmd` with the file-size limit `bytes` (RLIMIT_FSIZE) and SIGXFSZ ignored, so that a write
/// past the limit fails with EFBIG ("File too large") instead of killing the process.
pub(crate) fn limited(cmd: &mut Command, bytes: u64) -> &mut Command {
    // SAFETY: setrlimit and signal are async-signal-safe; nothing else runs before exec.
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit { rlim_cur: bytes as libc::rlim_t, rlim_max: bytes as libc::rlim_t };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        })
    }
}

/// A file-size limit hit by a Python worker: the error names the file and the cause, exit 1,
/// nothing cached; the same run without the limit then succeeds.
#[test]
fn a_file_size_limit_names_the_file_and_the_cause() {
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("clip.mp4");
    make_video(&video, 8, 192, 128);
    let ws = tmp.path().join("ws");
    let args = ["pipeline", "run", &s(&video), "-w", &s(&ws), "--until", "frames"];
    // Above the plan's and the logs' size, below one frame's (≈ 70 kB of noise).
    let o = limited(bin().args(args), 40 << 10).output().unwrap();
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}\n{err}");
    assert!(err.contains("frames/000000.png") && err.contains("File too large") && err.contains("file-size limit"), "{err}");
    assert!(cached(&ws).is_empty(), "{:?}", cached(&ws));
    let o = d2rf(&args);
    assert!(o.status.success(), "{}", text(&o).1);
    assert_eq!(cached(&ws).get("frames-v1"), Some(&1));
    println!("FAULTS file-size limit: named the file and the cause");
}
