//! The Python bridge: a managed virtual environment and the worker protocol.
//!
//! * **Environment.** On first need, a venv is created under `$D2RF_HOME/venv-<digest>` (digest
//!   of the pinned requirements), filled with pip (its output drives a progress bar) and marked
//!   complete last (`.d2rf-complete`); an incomplete one is removed and rebuilt. An install lock
//!   keeps two processes from installing at once. `D2RF_PYTHON=/path/to/python` uses an existing
//!   interpreter instead.
//! * **Workers** are embedded in the binary (the caller hands over a [`WorkerBundle`]) and written
//!   to `$D2RF_HOME/workers-<digest>/` so an installed binary works from any directory.
//! * **Protocol** (`stages/python/d2rf_workers/protocol.py` is the other half): `python -m
//!   d2rf_workers <name>`, one JSON request on stdin, JSON progress lines and log lines on stderr,
//!   one JSON result on stdout; on failure `{"error": …, "file": …}` and a non-zero exit.
//!   No shell anywhere: every process gets an argument vector.
//! * **Supervision.** Each worker runs in its own process group with a timeout (default
//!   [`DEFAULT_WORKER_TIMEOUT`], per stage `--set <stage>.timeout_s=…`); on timeout, and on
//!   Ctrl-C / SIGTERM / SIGHUP of the binary, the whole group is killed (so are threads' and
//!   pools' children), and on Linux a worker also dies with the binary (`PR_SET_PDEATHSIG`, for
//!   `kill -9`). A result must be one JSON object (no `error` key) holding the keys the caller's
//!   [`ResultSchema`] requires, of the right types; anything else is an error naming the worker.

use std::fs;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

use crate::progress::Progress;

/// What the binary embeds: the pinned requirements and the worker package's files.
#[derive(Clone, Copy)]
pub struct WorkerBundle {
    /// Contents of requirements.txt (exact pins).
    pub requirements: &'static str,
    /// `(path relative to the package root, contents)`, e.g. `("d2rf_workers/flow.py", …)`.
    pub files: &'static [(&'static str, &'static str)],
}

impl WorkerBundle {
    fn requirements_digest(&self) -> String {
        short(blake3::hash(self.requirements.as_bytes()))
    }

    fn files_digest(&self) -> String {
        let mut h = blake3::Hasher::new();
        for (path, text) in self.files {
            h.update(path.as_bytes());
            h.update(&[0]);
            h.update(text.as_bytes());
            h.update(&[0]);
        }
        short(h.finalize())
    }
}

fn short(h: blake3::Hash) -> String {
    h.to_hex()[..16].to_string()
}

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
    /// Enters the cache key of every Python stage: pinned requirements, worker sources and,
    /// for `D2RF_PYTHON`, the interpreter's path (its packages are the user's to keep pinned).
    pub fingerprint: String,
}

impl PythonLayout {
    /// Resolves the layout from `home` (`$D2RF_HOME`) and `external` (`$D2RF_PYTHON`).
    pub fn resolve(bundle: &WorkerBundle, home: &Path, external: Option<PathBuf>) -> Self {
        let venv_dir = home.join(format!("venv-{}", bundle.requirements_digest()));
        let workers_dir = home.join(format!("workers-{}", bundle.files_digest()));
        let mut h = blake3::Hasher::new();
        h.update(bundle.requirements.as_bytes());
        h.update(bundle.files_digest().as_bytes());
        let interpreter = match external {
            Some(p) => {
                h.update(b"external:");
                h.update(p.to_string_lossy().as_bytes());
                Interpreter::External(p)
            }
            None => Interpreter::Managed(venv_python(&venv_dir)),
        };
        PythonLayout { interpreter, venv_dir, workers_dir, fingerprint: short(h.finalize()) }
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

const COMPLETE_MARKER: &str = ".d2rf-complete";

fn venv_python(venv: &Path) -> PathBuf {
    if cfg!(windows) {
        venv.join("Scripts").join("python.exe")
    } else {
        venv.join("bin").join("python")
    }
}

/// Failures of the Python side, each with what the user can do about it.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("no Python interpreter found to create the worker environment ({0}); install Python 3.9+ or set D2RF_PYTHON")]
    NoPython(String),
    #[error("installing the Python environment into {dir} failed: {message}\n{log}")]
    Install { dir: PathBuf, message: String, log: String },
    #[error("the Python environment is not installed ({0}); run `d2rf doctor --install` or any pipeline command")]
    NotInstalled(PathBuf),
    #[error("D2RF_PYTHON={interpreter}: {message}")]
    BadExternal { interpreter: PathBuf, message: String },
    #[error("{message}")]
    Failed { worker: String, message: String, file: Option<PathBuf>, log_tail: String },
    #[error("worker '{worker}' crashed ({status}){}", tail_suffix(.log_tail))]
    Crashed { worker: String, status: String, log_tail: String },
    #[error("worker '{worker}' ran past its timeout of {seconds} s and was killed (with its process group); raise it with --set <stage>.timeout_s=SECONDS{}", tail_suffix(.log_tail))]
    TimedOut { worker: String, seconds: f64, log_tail: String },
    #[error("worker '{worker}' exited 0 but its result does not match what the stage expects: {problem}{}", tail_suffix(.log_tail))]
    BadResult { worker: String, problem: String, log_tail: String },
    // The OS's reason is part of each message, not a separate source, so it is printed once.
    #[error("could not run worker '{worker}' with {interpreter}: {reason}")]
    Spawn { worker: String, interpreter: PathBuf, reason: std::io::Error },
    #[error("{context}: {reason}")]
    Io { context: String, reason: std::io::Error },
}

fn tail_suffix(tail: &str) -> String {
    if tail.is_empty() {
        String::new()
    } else {
        format!("; its last output:\n{tail}")
    }
}

fn io_err(context: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> WorkerError {
    let context = context.to_string();
    move |reason| WorkerError::Io { context, reason }
}

/// How long a worker may run unless the plan says otherwise (`<stage>.timeout_s`): generous,
/// since a paper-sized SfM of a long clip takes hours on a CPU; it only catches hung workers.
pub const DEFAULT_WORKER_TIMEOUT: Duration = Duration::from_secs(12 * 3600);

/// The JSON type a result key must have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Integer,
    Number,
    String,
    Bool,
    Array,
    Object,
    /// Present, any value (also `null`).
    Any,
}

impl Kind {
    fn matches(self, v: &Value) -> bool {
        match self {
            Kind::Integer => v.is_i64() || v.is_u64(),
            Kind::Number => v.is_number(),
            Kind::String => v.is_string(),
            Kind::Bool => v.is_boolean(),
            Kind::Array => v.is_array(),
            Kind::Object => v.is_object(),
            Kind::Any => true,
        }
    }
    fn describe(self) -> &'static str {
        match self {
            Kind::Integer => "an integer",
            Kind::Number => "a number",
            Kind::String => "a string",
            Kind::Bool => "a boolean",
            Kind::Array => "a list",
            Kind::Object => "an object",
            Kind::Any => "any value",
        }
    }
}

/// What a worker's result must hold: required keys and their types. `ResultSchema::ANY_OBJECT`
/// (no keys) still requires a JSON object without an `error` key.
#[derive(Debug, Clone, Copy)]
pub struct ResultSchema {
    pub required: &'static [(&'static str, Kind)],
}

impl ResultSchema {
    pub const ANY_OBJECT: ResultSchema = ResultSchema { required: &[] };

    /// `Ok` or the first problem, in words (`missing key 'pairs' (an integer)`).
    pub fn check(&self, v: &Value) -> Result<(), String> {
        let Some(map) = v.as_object() else {
            return Err(format!("expected a JSON object, got {}", short_json(v)));
        };
        if let Some(e) = map.get("error") {
            return Err(format!("it carries an error ({})", short_json(e)));
        }
        for (key, kind) in self.required {
            match map.get(*key) {
                None => return Err(format!("missing key '{key}' ({})", kind.describe())),
                Some(x) if !kind.matches(x) => return Err(format!("key '{key}' should be {}, got {}", kind.describe(), short_json(x))),
                Some(_) => {}
            }
        }
        Ok(())
    }
}

fn short_json(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 80 {
        format!("{}…", s.chars().take(80).collect::<String>())
    } else {
        s
    }
}

/// A ready interpreter with the workers materialised.
#[derive(Debug, Clone)]
pub struct PythonEnv {
    layout: PythonLayout,
    timeout: Duration,
}

impl PythonEnv {
    /// Makes the environment ready: writes the workers, and creates the managed venv if needed
    /// (`install = false` returns [`WorkerError::NotInstalled`] instead).
    pub fn open(bundle: &WorkerBundle, layout: PythonLayout, install: bool, progress: &Progress) -> Result<Self, WorkerError> {
        materialise_workers(bundle, &layout.workers_dir)?;
        match &layout.interpreter {
            Interpreter::External(p) => {
                if !p.exists() {
                    return Err(WorkerError::BadExternal { interpreter: p.clone(), message: "no such file".into() });
                }
            }
            Interpreter::Managed(_) => {
                if !layout.is_installed() {
                    if !install {
                        return Err(WorkerError::NotInstalled(layout.venv_dir.clone()));
                    }
                    install_venv(bundle, &layout.venv_dir, progress)?;
                }
            }
        }
        Ok(PythonEnv { layout, timeout: DEFAULT_WORKER_TIMEOUT })
    }

    pub fn layout(&self) -> &PythonLayout {
        &self.layout
    }

    /// The same environment, its workers limited to `timeout` each (a stage's `timeout_s`).
    pub fn with_timeout(&self, timeout: Duration) -> PythonEnv {
        PythonEnv { layout: self.layout.clone(), timeout }
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Runs worker `name` on `request`; its progress lines drive `progress`, its other stderr
    /// lines are appended to `log_file` when given and kept (the tail) for error messages.
    /// The result must be a JSON object without `error` ([`ResultSchema::ANY_OBJECT`]).
    pub fn run_worker(&self, name: &str, request: &Value, progress: &Progress, log_file: Option<&Path>) -> Result<Value, WorkerError> {
        self.run_worker_expect(name, request, &ResultSchema::ANY_OBJECT, progress, log_file)
    }

    /// [`Self::run_worker`], the result checked against `schema`.
    pub fn run_worker_expect(&self, name: &str, request: &Value, schema: &ResultSchema, progress: &Progress, log_file: Option<&Path>) -> Result<Value, WorkerError> {
        let python = self.layout.python();
        let mut cmd = Command::new(python);
        cmd.arg("-m")
            .arg("d2rf_workers")
            .arg(name)
            .env("PYTHONPATH", &self.layout.workers_dir)
            .env("PYTHONUNBUFFERED", "1")
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        supervise::prepare(&mut cmd);
        let mut child = cmd.spawn().map_err(|reason| WorkerError::Spawn { worker: name.into(), interpreter: python.to_path_buf(), reason })?;
        // From here on the worker's group is killed if the binary is interrupted.
        let guard = supervise::Group::register(child.id());

        let mut stdin = child.stdin.take().expect("piped stdin");
        let body = serde_json::to_vec(request).expect("a JSON value serialises");
        let writer = std::thread::spawn(move || {
            let _ = stdin.write_all(&body); // a worker that exits early closes the pipe; its exit says why
        });
        let stderr = child.stderr.take().expect("piped stderr");
        let progress_bar = progress.clone();
        let mut log = log_file.and_then(|p| fs::OpenOptions::new().create(true).append(true).open(p).ok());
        let reader = std::thread::spawn(move || {
            let mut tail: Vec<String> = Vec::new();
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some((done, total, msg)) = parse_progress(&line) {
                    progress_bar.set_length(total);
                    progress_bar.set_position(done);
                    if let Some(m) = msg {
                        progress_bar.set_message(m);
                    }
                    continue;
                }
                if let Some(f) = log.as_mut() {
                    let _ = writeln!(f, "{line}");
                }
                tail.push(line);
                if tail.len() > 40 {
                    tail.remove(0);
                }
            }
            tail.join("\n")
        });
        let mut stdout = child.stdout.take().expect("piped stdout");
        let out_reader = std::thread::spawn(move || {
            let mut out = String::new();
            stdout.read_to_string(&mut out).map(|_| out)
        });
        // The watchdog kills the group when the timeout passes first.
        let (stop, stopped) = std::sync::mpsc::channel::<()>();
        let timeout = self.timeout;
        let group = guard.pgid();
        let watchdog = std::thread::spawn(move || match stopped.recv_timeout(timeout) {
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                supervise::kill_group(group);
                true
            }
            _ => false,
        });
        let status = child.wait().map_err(io_err(format!("waiting for worker '{name}'")));
        let _ = stop.send(());
        let timed_out = watchdog.join().unwrap_or(false);
        // Whatever the worker left running in its group (a pool's processes) goes with it, and
        // then its pipes close.
        supervise::kill_group(group);
        drop(guard);
        let status = status?;
        let out = out_reader
            .join()
            .unwrap_or_else(|_| Ok(String::new()))
            .map_err(io_err(format!("reading the output of worker '{name}'")))?;
        let _ = writer.join();
        let log_tail = reader.join().unwrap_or_default();
        if timed_out {
            return Err(WorkerError::TimedOut { worker: name.into(), seconds: timeout.as_secs_f64(), log_tail });
        }

        let last = out.lines().rev().find(|l| !l.trim().is_empty());
        let result: Option<Value> = last.and_then(|l| serde_json::from_str(l).ok());
        match result {
            Some(v) if status.success() => match schema.check(&v) {
                Ok(()) => Ok(v),
                Err(problem) => Err(WorkerError::BadResult { worker: name.into(), problem, log_tail }),
            },
            Some(Value::Object(map)) if map.contains_key("error") => Err(WorkerError::Failed {
                worker: name.into(),
                message: map["error"].as_str().unwrap_or("unknown error").to_string(),
                file: map.get("file").and_then(Value::as_str).map(PathBuf::from),
                log_tail,
            }),
            None if status.success() => Err(WorkerError::BadResult {
                worker: name.into(),
                problem: match last {
                    Some(l) => format!("its last output line is not JSON: {}", l.chars().take(80).collect::<String>()),
                    None => "it printed no result".into(),
                },
                log_tail,
            }),
            _ => Err(WorkerError::Crashed { worker: name.into(), status: status.to_string(), log_tail }),
        }
    }
}

/// Process groups of running workers: killed on timeout, after the worker exits, and when the
/// binary gets SIGINT, SIGTERM or SIGHUP (then the signal's default action follows).
mod supervise {
    use std::process::Command;

    #[cfg(unix)]
    mod imp {
        use std::os::unix::process::CommandExt;
        use std::process::Command;
        use std::sync::atomic::{AtomicI32, Ordering};
        use std::sync::Once;

        const SLOTS: usize = 128;
        static GROUPS: [AtomicI32; SLOTS] = [const { AtomicI32::new(0) }; SLOTS];

        extern "C" fn on_signal(sig: libc::c_int) {
            for g in &GROUPS {
                let pgid = g.load(Ordering::SeqCst);
                if pgid > 0 {
                    // SAFETY: kill, signal and raise are async-signal-safe.
                    unsafe {
                        libc::kill(-pgid, libc::SIGKILL);
                    }
                }
            }
            unsafe {
                libc::signal(sig, libc::SIG_DFL);
                libc::raise(sig);
            }
        }

        fn install() {
            static ONCE: Once = Once::new();
            ONCE.call_once(|| {
                for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
                    // SAFETY: a plain handler installed once; the previous one is only replaced
                    // when it was the default (a parent's SIG_IGN, e.g. nohup, is kept).
                    unsafe {
                        let mut old: libc::sigaction = std::mem::zeroed();
                        libc::sigaction(sig, std::ptr::null(), &mut old);
                        if old.sa_sigaction != libc::SIG_DFL {
                            continue;
                        }
                        let mut sa: libc::sigaction = std::mem::zeroed();
                        sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
                        libc::sigemptyset(&mut sa.sa_mask);
                        libc::sigaction(sig, &sa, std::ptr::null_mut());
                    }
                }
            });
        }

        pub fn prepare(cmd: &mut Command) {
            install();
            cmd.process_group(0);
            #[cfg(target_os = "linux")]
            // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
            unsafe {
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0);
                    Ok(())
                });
            }
        }

        pub struct Group {
            slot: Option<usize>,
            pgid: i32,
        }

        impl Group {
            pub fn register(pid: u32) -> Group {
                let pgid = pid as i32;
                let slot = GROUPS.iter().position(|g| g.compare_exchange(0, pgid, Ordering::SeqCst, Ordering::SeqCst).is_ok());
                Group { slot, pgid }
            }
            pub fn pgid(&self) -> i32 {
                self.pgid
            }
        }

        impl Drop for Group {
            fn drop(&mut self) {
                if let Some(s) = self.slot {
                    GROUPS[s].store(0, Ordering::SeqCst);
                }
            }
        }

        pub fn kill_group(pgid: i32) {
            if pgid > 0 {
                // SAFETY: signals a process group this process created.
                unsafe {
                    libc::kill(-pgid, libc::SIGKILL);
                }
            }
        }
    }

    #[cfg(not(unix))]
    mod imp {
        use std::process::Command;
        pub fn prepare(_: &mut Command) {}
        pub struct Group(i32);
        impl Group {
            pub fn register(_: u32) -> Group {
                Group(0)
            }
            pub fn pgid(&self) -> i32 {
                self.0
            }
        }
        pub fn kill_group(_: i32) {}
    }

    pub use imp::{kill_group, Group};

    pub fn prepare(cmd: &mut Command) {
        imp::prepare(cmd)
    }
}

/// `{"progress": [done, total], "message": …}` → (done, total, message).
fn parse_progress(line: &str) -> Option<(u64, u64, Option<String>)> {
    if !line.starts_with("{\"progress\"") {
        return None;
    }
    let v: Value = serde_json::from_str(line).ok()?;
    let p = v.get("progress")?.as_array()?;
    let done = p.first()?.as_u64()?;
    let total = p.get(1)?.as_u64()?;
    Some((done, total, v.get("message").and_then(Value::as_str).map(str::to_string)))
}

/// Writes the worker package into `dir` (once per bundle digest; atomically via rename).
fn materialise_workers(bundle: &WorkerBundle, dir: &Path) -> Result<(), WorkerError> {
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

fn install_venv(bundle: &WorkerBundle, venv: &Path, progress: &Progress) -> Result<(), WorkerError> {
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
