//! Progress bars for stages, and the log files beside them. Bars are hidden when stderr is not a
//! terminal or when `--json` asked for quiet; the logs are written either way.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The set of bars of one run; each running stage gets one.
#[derive(Clone)]
pub struct ProgressSet {
    multi: MultiProgress,
}

impl ProgressSet {
    /// `visible = false` draws nothing (for `--json` and tests); otherwise bars go to stderr
    /// when it is a terminal.
    pub fn new(visible: bool) -> Self {
        let target = if visible { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() };
        ProgressSet { multi: MultiProgress::with_draw_target(target) }
    }

    /// A bar for one stage, a spinner until a length is known.
    pub fn stage(&self, name: &str) -> Progress {
        let bar = self.multi.add(ProgressBar::new_spinner());
        bar.set_style(spinner_style());
        bar.set_prefix(name.to_string());
        bar.enable_steady_tick(Duration::from_millis(200));
        Progress { bar, log: None }
    }

    /// Prints a line above the bars (or plainly when hidden).
    pub fn println(&self, line: &str) {
        if self.multi.is_hidden() {
            eprintln!("{line}");
        } else {
            let _ = self.multi.println(line);
        }
    }
}

fn spinner_style() -> ProgressStyle {
    ProgressStyle::with_template("{prefix:>8.bold} {spinner} [{elapsed_precise}] {msg}").expect("static template")
}

/// Once the total is known: the bar, the count and the time left.
fn bar_style() -> ProgressStyle {
    ProgressStyle::with_template("{prefix:>8.bold} [{elapsed_precise}] {bar:30} {pos}/{len} ETA {eta} {msg}")
        .expect("static template")
        .progress_chars("=> ")
}

/// One stage's progress. Cheap to clone; safe to use from several threads.
#[derive(Clone)]
pub struct Progress {
    bar: ProgressBar,
    log: Option<Arc<LogFile>>,
}

impl Progress {
    /// A bar that draws nothing (for library use and tests).
    pub fn hidden() -> Self {
        Progress { bar: ProgressBar::hidden(), log: None }
    }
    /// The same bar, its messages also written (at most one a second) to `log`.
    pub fn logging_to(mut self, log: Arc<LogFile>) -> Self {
        self.log = Some(log);
        self
    }
    /// Sets the total amount of work.
    pub fn set_length(&self, total: u64) {
        if self.bar.length().is_none() {
            self.bar.set_style(bar_style());
        }
        self.bar.set_length(total);
        self.bar.set_position(self.bar.position().min(total));
    }
    /// Sets the work done so far (never past the total: a counter reads "8/8", not "24/8").
    pub fn set_position(&self, done: u64) {
        self.bar.set_position(self.bar.length().map_or(done, |n| done.min(n)));
    }
    /// Adds to the work done.
    pub fn inc(&self, n: u64) {
        self.set_position(self.bar.position() + n);
    }
    /// Sets the text after the bar.
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        if let Some(log) = &self.log {
            let count = self.bar.length().map(|n| format!("{}/{n} ", self.bar.position())).unwrap_or_default();
            log.line_throttled(&format!("{count}{msg}"));
        }
        self.bar.set_message(msg);
    }
    /// Removes the bar, leaving the terminal clean.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// An append-only log file whose lines start with the UTC time. A log that cannot be opened or
/// written is skipped silently: logging never fails a run.
pub struct LogFile {
    file: Mutex<Option<File>>,
    last: Mutex<Option<Instant>>,
}

impl LogFile {
    /// Opens `path` for appending, creating it and its folder.
    pub fn append(path: &Path) -> Arc<LogFile> {
        if let Some(d) = path.parent() {
            let _ = std::fs::create_dir_all(d);
        }
        let file = OpenOptions::new().create(true).append(true).open(path).ok();
        Arc::new(LogFile { file: Mutex::new(file), last: Mutex::new(None) })
    }

    /// Writes `line` with the time in front.
    pub fn line(&self, line: &str) {
        if let Some(f) = self.file.lock().expect("log file").as_mut() {
            let _ = writeln!(f, "{} {line}", utc_now());
        }
    }

    /// [`Self::line`], unless a throttled line was written less than a second ago.
    fn line_throttled(&self, line: &str) {
        let mut last = self.last.lock().expect("log throttle");
        if last.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
            return;
        }
        *last = Some(Instant::now());
        self.line(line);
    }
}

/// The time now as `2026-12-22T05:43:17Z`.
pub fn utc_now() -> String {
    let secs = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    utc(secs)
}

/// Unix seconds as an ISO-8601 UTC time (the civil calendar from days since 1970-01-01).
pub fn utc(secs: u64) -> String {
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates() {
        assert_eq!(utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc(1_798_000_997), "2026-12-23T04:43:17Z");
        // `date -u -d @1700000000`: Tue Nov 14 22:13:20 UTC 2023.
        assert_eq!(utc(1_700_000_000), "2023-11-14T22:13:20Z");
    }

    #[test]
    fn counters_stop_at_the_total() {
        let p = Progress::hidden();
        p.set_length(8);
        p.set_position(24);
        assert_eq!(p.bar.position(), 8);
        p.inc(3);
        assert_eq!(p.bar.position(), 8);
        p.set_length(4);
        assert_eq!(p.bar.position(), 4);
    }

    #[test]
    fn messages_reach_the_log_at_most_once_a_second() {
        let dir = std::env::temp_dir().join(format!("d2rf-progress-log-{}", std::process::id()));
        let path = dir.join("logs/train.log");
        let p = Progress::hidden().logging_to(LogFile::append(&path));
        p.set_length(10);
        p.set_position(3);
        p.set_message("loss 0.1");
        p.set_message("loss 0.09"); // within the second: not written
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 1, "{text}");
        assert!(text.trim_end().ends_with(" 3/10 loss 0.1"), "{text}");
        let _ = std::fs::remove_dir_all(dir);
    }
}
