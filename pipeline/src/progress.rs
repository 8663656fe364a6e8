//! Progress bars for stages. Hidden when stderr is not a terminal or when `--json` asked for quiet.

use std::time::Duration;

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

    /// A bar for one stage, starting as a spinner until a length is known.
    pub fn stage(&self, name: &str) -> Progress {
        let bar = self.multi.add(ProgressBar::new_spinner());
        bar.set_style(
            ProgressStyle::with_template("{prefix:>8.bold} {spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} {msg}")
                .expect("static template")
                .progress_chars("=> "),
        );
        bar.set_prefix(name.to_string());
        bar.enable_steady_tick(Duration::from_millis(200));
        Progress { bar }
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

/// One stage's progress. Cheap to clone; safe to use from several threads.
#[derive(Clone)]
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A bar that draws nothing (for library use and tests).
    pub fn hidden() -> Self {
        Progress { bar: ProgressBar::hidden() }
    }
    /// Sets the total amount of work.
    pub fn set_length(&self, total: u64) {
        self.bar.set_length(total);
    }
    /// Sets the work done so far.
    pub fn set_position(&self, done: u64) {
        self.bar.set_position(done);
    }
    /// Adds to the work done.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
    }
    /// Sets the text after the bar.
    pub fn set_message(&self, msg: impl Into<String>) {
        self.bar.set_message(msg.into());
    }
    /// Removes the bar, leaving the terminal clean.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
