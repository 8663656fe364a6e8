//! The `d2rf` command line: parse, resolve, call. All work happens in the library crates.

use std::process::ExitCode;

use clap::Parser;

mod cli;
mod cmd;
mod render_names;
mod report;
mod results;
mod suggest;
mod threads;

// glibc malloc costs 15–25 % on the large, short-lived tensors of training (measured in candle).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc v3's `mi_option_purge_delay` (libmimalloc-sys 0.1.49 names no constant for it; the
/// test below checks the index against the option's default, 1000 ms).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory with the process instead of returning it to the OS a second later: a training
/// step frees and reallocates ~200 MB of gradient buffers, which the OS otherwise hands back as
/// fresh pages to fault in and zero, every step. The price: the resident size stays at its peak.
fn keep_freed_memory() {
    // SAFETY: sets one allocator option before any thread exists.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

/// Exit codes (also in the README): 0 success; 1 a stage or command failed (a lock file that
/// cannot be made included); 2 bad usage or input the command could not accept; 3 the workspace
/// is locked by another run.
pub const EXIT_FAILED: u8 = 1;
pub const EXIT_USAGE: u8 = 2;
pub const EXIT_LOCKED: u8 = 3;

fn main() -> ExitCode {
    keep_freed_memory();
    threads::init();
    // `println!` panics when stdout is a closed pipe (`d2rf stage list | head -1`): that is the
    // reader's choice, not an error, so such a panic ends the program quietly and successfully.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info.payload().downcast_ref::<String>().map(String::as_str).or_else(|| info.payload().downcast_ref::<&str>().copied()).unwrap_or("");
        if msg.contains("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(0);
        }
        default_hook(info);
    }));
    let args = cli::Cli::parse();
    match cmd::dispatch(args) {
        Ok(code) => code,
        Err(e) => {
            // A closed stdout (`d2rf … | head`) is not an error.
            if e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)) {
                return ExitCode::SUCCESS;
            }
            eprintln!("error: {e:#}");
            if let Some(h) = suggest::hint(&e) {
                eprintln!("hint: {h}");
            }
            let code = if matches!(e.downcast_ref::<d2rf_pipeline::LockError>(), Some(d2rf_pipeline::LockError::Held { .. })) {
                EXIT_LOCKED
            } else if e.downcast_ref::<cmd::UsageError>().is_some() || e.downcast_ref::<d2rf_pipeline::PlanError>().is_some() || e.downcast_ref::<d2rf_pipeline::runner::GraphError>().is_some() {
                EXIT_USAGE
            } else {
                EXIT_FAILED
            };
            ExitCode::from(code)
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_purge_delay_option_is_the_one_set() {
        // SAFETY: reads one option.
        assert_eq!(unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) }, 1000, "mimalloc's option index moved");
    }
}
