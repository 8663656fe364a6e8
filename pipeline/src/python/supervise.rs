//! Process groups of running workers: killed on timeout, after the worker exits, and when the
//! binary gets SIGINT, SIGTERM or SIGHUP (then the signal's default action follows).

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
