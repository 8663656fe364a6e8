//! Running one worker: the request on stdin, progress and log lines from stderr, the result from
//! stdout, under a timeout, its process group supervised.

use std::fs;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

use super::bundle::WorkerBundle;
use super::env::{install_venv, materialise_workers, Interpreter, PythonLayout};
use super::error::{io_err, WorkerError};
use super::schema::ResultSchema;
use super::supervise;
use super::DEFAULT_WORKER_TIMEOUT;
use crate::progress::Progress;

/// A ready interpreter with the workers materialised.
#[derive(Debug, Clone)]
pub struct PythonEnv {
    layout: PythonLayout,
    timeout: Duration,
    /// The workers it may run (a stage's declared ones, which its key covers); empty: any.
    workers: &'static [&'static str],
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
        Ok(PythonEnv { layout, timeout: DEFAULT_WORKER_TIMEOUT, workers: &[] })
    }

    pub fn layout(&self) -> &PythonLayout {
        &self.layout
    }

    /// The same environment, its workers limited to `timeout` each (a stage's `timeout_s`).
    pub fn with_timeout(&self, timeout: Duration) -> PythonEnv {
        PythonEnv { timeout, ..self.clone() }
    }

    /// The same environment, running only `workers` (a stage's [`crate::Stage::python_workers`],
    /// whose sources its cache key covers); none named: any worker.
    pub fn for_workers(&self, workers: &'static [&'static str]) -> PythonEnv {
        PythonEnv { workers, ..self.clone() }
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
        if !self.workers.is_empty() && !self.workers.contains(&name) {
            return Err(WorkerError::Undeclared { worker: name.into(), declared: self.workers.join(", ") });
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A stage's environment refuses a worker the stage does not declare, before starting anything
    /// (its sources are not in the stage's key).
    #[test]
    fn an_undeclared_worker_is_refused() {
        let bundle = WorkerBundle { requirements: "", files: &[] };
        let layout = PythonLayout::resolve(&bundle, Path::new("/nonexistent"), Some(PathBuf::from("/nonexistent/python")));
        let env = PythonEnv { layout, timeout: DEFAULT_WORKER_TIMEOUT, workers: &[] }.for_workers(&["flow"]);
        let err = env.run_worker("depth", &Value::Null, &Progress::hidden(), None).unwrap_err();
        assert!(matches!(&err, WorkerError::Undeclared { worker, declared } if worker == "depth" && declared == "flow"), "{err}");
        assert!(matches!(env.run_worker("flow", &Value::Null, &Progress::hidden(), None), Err(WorkerError::Spawn { .. })));
    }
}
