//! Where a training step's time goes: wall seconds and calls per named phase, and the
//! floating-point operations of the decoders' matrix products. Off (one atomic load per phase)
//! unless [`enable`]d; phases running on several threads at once add up, so with shards on a
//! pool the phases can sum to more than the step.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};

static ENABLED: AtomicBool = AtomicBool::new(false);
static MATMUL_FLOPS: AtomicU64 = AtomicU64::new(0);
static PHASES: Mutex<BTreeMap<&'static str, (f64, u64)>> = Mutex::new(BTreeMap::new());
/// The first recorded step's operations, in order (for `examples/bench/torch_twin.py`).
static FIRST_STEP: Mutex<(Vec<Op>, bool)> = Mutex::new((Vec::new(), false));

/// Starts (or stops) recording, from zero.
pub fn enable(on: bool) {
    take();
    ENABLED.store(on, Ordering::SeqCst);
}

pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// Runs `f`, adding its wall time to `phase` when recording.
pub fn time<T>(phase: &'static str, f: impl FnOnce() -> T) -> T {
    if !enabled() {
        return f();
    }
    let t = Instant::now();
    let r = f();
    since(phase, t);
    r
}

/// Adds the wall time from `start` to now to `phase` when recording.
pub fn since(phase: &'static str, start: Instant) {
    if !enabled() {
        return;
    }
    let dt = start.elapsed().as_secs_f64();
    let mut p = PHASES.lock().unwrap_or_else(|e| e.into_inner());
    let e = p.entry(phase).or_insert((0.0, 0));
    e.0 += dt;
    e.1 += 1;
}

/// Counts a forward matrix product of (m×k)·(k×n) when recording.
pub fn matmul(m: usize, k: usize, n: usize) {
    if enabled() {
        MATMUL_FLOPS.fetch_add(2 * (m * k * n) as u64, Ordering::Relaxed);
        op(Op::Matmul { m, k, n });
    }
}

/// Records a grid lookup of `points` points in a grid of `dims` grid points × `channels`.
pub fn lookup(points: usize, dims: Vec<usize>, channels: usize) {
    if enabled() {
        op(Op::Lookup { points, dims, channels });
    }
}

/// Ends the first step's record.
pub fn end_step() {
    FIRST_STEP.lock().unwrap_or_else(|e| e.into_inner()).1 = true;
}

fn op(o: Op) {
    let mut f = FIRST_STEP.lock().unwrap_or_else(|e| e.into_inner());
    if !f.1 {
        f.0.push(o);
    }
}

/// What was recorded since the last `take` (or `enable`), and a fresh start.
pub fn take() -> StepProfile {
    let phases = std::mem::take(&mut *PHASES.lock().unwrap_or_else(|e| e.into_inner()));
    let first_step = std::mem::take(&mut *FIRST_STEP.lock().unwrap_or_else(|e| e.into_inner())).0;
    StepProfile {
        first_step,
        phases: phases.into_iter().map(|(name, (seconds, calls))| Phase { name: name.to_string(), seconds, calls }).collect(),
        forward_matmul_flops: MATMUL_FLOPS.swap(0, Ordering::Relaxed),
    }
}

/// The recorded phases, by name.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StepProfile {
    pub phases: Vec<Phase>,
    /// 2·m·k·n summed over the forward products (their backward costs about twice as much).
    pub forward_matmul_flops: u64,
    /// The first step's lookups and products in order, with their shapes.
    pub first_step: Vec<Op>,
}

/// One operation of a step's forward pass.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Op {
    Lookup { points: usize, dims: Vec<usize>, channels: usize },
    Matmul { m: usize, k: usize, n: usize },
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Phase {
    pub name: String,
    pub seconds: f64,
    pub calls: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Other tests of this crate run products beside this one: it looks only at its own phase
    /// and asks at least its own product of what is global.
    #[test]
    fn records_only_when_enabled() {
        let mine = |p: &StepProfile| p.phases.iter().find(|p| p.name == "profile-test").map(|p| (p.calls, p.seconds));
        enable(false);
        time("profile-test", || ());
        assert_eq!(mine(&take()), None);
        enable(true);
        time("profile-test", || std::thread::sleep(std::time::Duration::from_millis(2)));
        time("profile-test", || ());
        matmul(2, 3, 4);
        let p = take();
        enable(false);
        let (calls, seconds) = mine(&p).expect("the phase recorded");
        assert_eq!(calls, 2);
        assert!(seconds >= 0.002);
        assert!(p.forward_matmul_flops >= 48);
    }
}
