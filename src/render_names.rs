//! Output names of `d2rf render --cameras`: each frame's `file_path`, relative sub-folders kept,
//! always under `--out`.
//!
//! * `./` is dropped; `a/../b.png` is `b.png`; a name that would leave `--out` (`../x.png`) or an
//!   absolute path outside the cameras file's folder is an error naming the frame.
//! * A name without an image extension (Blender's `./test/r_0`) gets `.png` added (`r_0.png`);
//!   `.png`, `.jpg` and `.jpeg` are kept.
//! * Two frames that would write one file are an error naming both frames.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

/// One frame's output name, relative to `--out`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputName {
    pub rel: PathBuf,
    /// `.png` was added (the file_path had no image extension).
    pub added_png: bool,
}

const KEPT: &[&str] = &["png", "jpg", "jpeg"];

/// The output names of `file_paths` (in frame order); `cameras_dir` is the cameras file's folder.
pub fn output_names(file_paths: &[&str], cameras_dir: &Path) -> Result<Vec<OutputName>, String> {
    let mut out = Vec::with_capacity(file_paths.len());
    for (i, fp) in file_paths.iter().enumerate() {
        let p = Path::new(fp);
        let rel = if p.is_absolute() {
            p.strip_prefix(cameras_dir)
                .map_err(|_| format!("frame {i} ({fp}): an absolute file_path outside the cameras file's folder {}; renders are written under --out", cameras_dir.display()))?
        } else {
            p
        };
        let mut clean = PathBuf::new();
        for c in rel.components() {
            match c {
                Component::Normal(x) => clean.push(x),
                Component::CurDir => {}
                Component::ParentDir => {
                    if !clean.pop() {
                        return Err(format!("frame {i} ({fp}): the name leads outside --out"));
                    }
                }
                Component::RootDir | Component::Prefix(_) => return Err(format!("frame {i} ({fp}): not a relative name")),
            }
        }
        if clean.as_os_str().is_empty() {
            return Err(format!("frame {i} ({fp:?}): no file name"));
        }
        let ext = clean.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        let added_png = !ext.is_some_and(|e| KEPT.contains(&e.as_str()));
        if added_png {
            let mut s = clean.into_os_string();
            s.push(".png");
            clean = PathBuf::from(s);
        }
        out.push(OutputName { rel: clean, added_png });
    }
    let mut by_name: BTreeMap<&Path, Vec<usize>> = BTreeMap::new();
    for (i, n) in out.iter().enumerate() {
        by_name.entry(n.rel.as_path()).or_default().push(i);
    }
    let clashes: Vec<String> = by_name
        .iter()
        .filter(|(_, v)| v.len() > 1)
        .map(|(name, v)| {
            let frames: Vec<String> = v.iter().map(|i| format!("{i} ({})", file_paths[*i])).collect();
            format!("frames {} would all be written as {}", frames.join(", "), name.display())
        })
        .collect();
    if !clashes.is_empty() {
        let more = if clashes.len() > 3 { format!(" (and {} more)", clashes.len() - 3) } else { String::new() };
        return Err(format!("{}{more}; give each frame its own file_path", clashes.into_iter().take(3).collect::<Vec<_>>().join("; ")));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(paths: &[&str]) -> Result<Vec<String>, String> {
        output_names(paths, Path::new("/data/scene")).map(|v| v.into_iter().map(|n| n.rel.display().to_string()).collect())
    }

    #[test]
    fn sub_folders_are_kept_and_names_stay_under_out() {
        assert_eq!(names(&["a.png", "sub/a.png", "./test/r_0", "x/../b.JPG", "/data/scene/abs/c.png", "frame.0001"]).unwrap(), ["a.png", "sub/a.png", "test/r_0.png", "b.JPG", "abs/c.png", "frame.0001.png"]);
        let e = names(&["ok.png", "../../etc/passwd"]).unwrap_err();
        assert!(e.contains("frame 1 (../../etc/passwd)") && e.contains("outside --out"), "{e}");
        let e = names(&["/elsewhere/c.png"]).unwrap_err();
        assert!(e.contains("frame 0") && e.contains("outside the cameras file's folder"), "{e}");
        assert!(names(&["."]).unwrap_err().contains("no file name"));
    }

    #[test]
    fn duplicates_name_every_frame_involved() {
        let e = names(&["a.png", "b.png", "./a.png", "x/../a.png", "r_0", "r_0.png"]).unwrap_err();
        assert!(e.contains("frames 0 (a.png), 2 (./a.png), 3 (x/../a.png) would all be written as a.png"), "{e}");
        assert!(e.contains("frames 4 (r_0), 5 (r_0.png) would all be written as r_0.png"), "{e}");
        assert_eq!(output_names(&["r_0"], Path::new("/")).unwrap()[0].added_png, true);
    }
}
