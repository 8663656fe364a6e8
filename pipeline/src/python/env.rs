//! The environment: where the interpreter, the venv and the materialised workers live (resolved
//! without starting a process), and how the workers are written out and the venv is installed.

use std::fs;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use super::bundle::{short, WorkerBundle};
use super::error::{io_err, WorkerError};
use crate::progress::Progress;

/// Where the interpreter comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Interpreter {
    /// The venv d2rf manages under `$D2RF_HOME`.
    Managed(PathBuf),
    /// `D2RF_PYTHON`.
    External(PathBuf),
}

/// Where the Python side lives, resolved without starting any process (cheap: used for cache keys).
#[derive(Debug, Clone)]
pub struct PythonLayout {
    pub interpreter: Interpreter,
    /// The managed venv's directory (also when an external interpreter is used, for doctor).
    pub venv_dir: PathBuf,
    /// Where the worker package is materialised (goes on PYTHONPATH).
    pub workers_dir: PathBuf,
    /// The whole environment's fingerprint: pinned requirements, every worker source and, for
    /// `D2RF_PYTHON`, the interpreter's path (its packages are the user's to keep pinned). A
    /// stage's key takes [`Self::worker_fingerprint`] instead, over its own workers' sources.
    pub fingerprint: String,
}

impl PythonLayout {
    /// Resolves the layout from `home` (`$D2RF_HOME`) and `external` (`$D2RF_PYTHON`).
    pub fn resolve(bundle: &WorkerBundle, home: &Path, external: Option<PathBuf>) -> Self {
        let venv_dir = home.join(format!("venv-{}", bundle.requirements_digest()));
        let workers_dir = home.join(format!("workers-{}", bundle.files_digest()));
        let interpreter = match external {
            Some(p) => Interpreter::External(p),
            None => Interpreter::Managed(venv_python(&venv_dir)),
        };
        let fingerprint = fingerprint(bundle.requirements, &bundle.files_digest(), &interpreter);
        PythonLayout { interpreter, venv_dir, workers_dir, fingerprint }
    }

    /// What enters the cache key of a stage that runs `workers`: the pinned requirements, the
    /// sources those workers run ([`WorkerBundle::worker_files`]) and, for `D2RF_PYTHON`, the
    /// interpreter's path; so editing one stage's worker re-keys that stage (and, through its
    /// artifact, what is built from it) only. No workers named: [`Self::fingerprint`].
    pub fn worker_fingerprint(&self, bundle: &WorkerBundle, workers: &[&str]) -> String {
        if workers.is_empty() {
            return self.fingerprint.clone();
        }
        let files = bundle.worker_files(workers);
        fingerprint(bundle.requirements, &bundle.digest_of(|p| files.contains(p)), &self.interpreter)
    }

    /// `$D2RF_HOME` or `~/.cache/d2rf`.
    pub fn default_home() -> PathBuf {
        if let Some(h) = std::env::var_os("D2RF_HOME") {
            return PathBuf::from(h);
        }
        let base = std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
            .unwrap_or_else(|| PathBuf::from(".cache"));
        base.join("d2rf")
    }

    /// `$D2RF_PYTHON`, if set and non-empty.
    pub fn external_from_env() -> Option<PathBuf> {
        std::env::var_os("D2RF_PYTHON").filter(|v| !v.is_empty()).map(PathBuf::from)
    }

    /// Whether the managed venv is complete (always true for an external interpreter).
    pub fn is_installed(&self) -> bool {
        match &self.interpreter {
            Interpreter::External(_) => true,
            Interpreter::Managed(_) => self.venv_dir.join(COMPLETE_MARKER).exists(),
        }
    }

    /// The interpreter that runs the workers.
    pub fn python(&self) -> &Path {
        match &self.interpreter {
            Interpreter::Managed(p) | Interpreter::External(p) => p,
        }
    }
}

/// The pinned requirements, the digest of the worker sources that count, and an external
/// interpreter's path.
fn fingerprint(requirements: &str, files_digest: &str, interpreter: &Interpreter) -> String {
    let mut h = blake3::Hasher::new();
    h.update(requirements.as_bytes());
    h.update(files_digest.as_bytes());
    if let Interpreter::External(p) = interpreter {
        h.update(b"external:");
        h.update(p.to_string_lossy().as_bytes());
    }
    short(h.finalize())
}

const COMPLETE_MARKER: &str = ".d2rf-complete";

fn venv_python(venv: &Path) -> PathBuf {
    if cfg!(windows) {
        venv.join("Scripts").join("python.exe")
    } else {
        venv.join("bin").join("python")
    }
}

/// Writes the worker package into `dir` (once per bundle digest; atomically via rename).
pub(super) fn materialise_workers(bundle: &WorkerBundle, dir: &Path) -> Result<(), WorkerError> {
    if dir.join(COMPLETE_MARKER).exists() {
        return Ok(());
    }
    let parent = dir.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(io_err(format!("creating {}", parent.display())))?;
    let tmp = parent.join(format!(".tmp-workers-{}", std::process::id()));
    let _ = fs::remove_dir_all(&tmp);
    for (rel, text) in bundle.files {
        let path = tmp.join(rel);
        if let Some(p) = path.parent() {
            fs::create_dir_all(p).map_err(io_err(format!("creating {}", p.display())))?;
        }
        fs::write(&path, text).map_err(io_err(format!("writing {}", path.display())))?;
    }
    fs::write(tmp.join(COMPLETE_MARKER), b"").map_err(io_err("writing the workers' marker"))?;
    match fs::rename(&tmp, dir) {
        Ok(()) => Ok(()),
        // Another process won the race: its copy is identical.
        Err(_) if dir.join(COMPLETE_MARKER).exists() => {
            let _ = fs::remove_dir_all(&tmp);
            Ok(())
        }
        Err(e) => Err(io_err(format!("moving workers into {}", dir.display()))(e)),
    }
}

/// Finds a base interpreter: `$D2RF_BASE_PYTHON`, else `python3`, else `python` on PATH.
fn base_python() -> Result<PathBuf, WorkerError> {
    let candidates: Vec<PathBuf> = std::env::var_os("D2RF_BASE_PYTHON")
        .map(|p| vec![PathBuf::from(p)])
        .unwrap_or_else(|| vec!["python3".into(), "python".into()]);
    let mut tried = Vec::new();
    for c in candidates {
        let ok = Command::new(&c)
            .args(["-c", "import sys, venv; sys.exit(0 if sys.version_info >= (3, 9) else 1)"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if ok {
            return Ok(c);
        }
        tried.push(c.display().to_string());
    }
    Err(WorkerError::NoPython(format!("tried {}", tried.join(", "))))
}

pub(super) fn install_venv(bundle: &WorkerBundle, venv: &Path, progress: &Progress) -> Result<(), WorkerError> {
    let home = venv.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(home).map_err(io_err(format!("creating {}", home.display())))?;
    // One installer at a time; whoever waited finds the venv complete.
    let lock_path = home.join(".install.lock");
    let lock = fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .map_err(io_err(format!("opening {}", lock_path.display())))?;
    fs4::fs_std::FileExt::lock_exclusive(&lock).map_err(io_err(format!("locking {}", lock_path.display())))?;
    if venv.join(COMPLETE_MARKER).exists() {
        return Ok(());
    }
    if venv.exists() {
        fs::remove_dir_all(venv).map_err(io_err(format!("removing the incomplete {}", venv.display())))?;
    }
    let python = base_python()?;
    let fail = |message: String, log: String| WorkerError::Install { dir: venv.to_path_buf(), message, log };
    progress.set_message("creating the Python environment");
    let out = Command::new(&python)
        .args(["-m", "venv"])
        .arg(venv)
        .output()
        .map_err(|e| fail(format!("{} -m venv: {e}", python.display()), String::new()))?;
    if !out.status.success() {
        return Err(fail(format!("{} -m venv failed", python.display()), String::from_utf8_lossy(&out.stderr).into_owned()));
    }
    let req = venv.join("requirements.txt");
    fs::write(&req, bundle.requirements).map_err(io_err(format!("writing {}", req.display())))?;
    let n_pkgs = bundle.requirements.lines().filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#')).count();
    progress.set_length(n_pkgs as u64);
    let mut child = Command::new(venv_python(venv))
        .args(["-m", "pip", "install", "--disable-pip-version-check", "--no-input", "--progress-bar", "off", "-r"])
        .arg(&req)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| fail(format!("starting pip: {e}"), String::new()))?;
    let stderr = child.stderr.take().expect("piped stderr");
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = BufReader::new(stderr).read_to_string(&mut s);
        s
    });
    let mut log = String::new();
    let mut done = 0u64;
    for line in BufReader::new(child.stdout.take().expect("piped stdout")).lines().map_while(Result::ok) {
        if line.starts_with("Collecting ") && done < n_pkgs as u64 {
            done += 1;
            progress.set_position(done);
        }
        progress.set_message(line.chars().take(60).collect::<String>());
        log.push_str(&line);
        log.push('\n');
    }
    let status = child.wait().map_err(|e| fail(format!("waiting for pip: {e}"), log.clone()))?;
    let err = err_reader.join().unwrap_or_default();
    if !status.success() {
        return Err(fail(format!("pip install exited with {status}"), format!("{log}{err}")));
    }
    // Marked complete last: an interrupted install is never taken for a finished one.
    fs::write(venv.join(COMPLETE_MARKER), bundle.requirements).map_err(io_err("marking the environment complete"))?;
    Ok(())
}
