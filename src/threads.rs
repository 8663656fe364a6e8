//! The process's threads, sized once at start: d2rf's parallel work (a training step's shards,
//! render's views, the benches) runs on rayon's global pool of `D2RF_THREADS` threads (default:
//! `RAYON_NUM_THREADS`, else the machine's cores), and candle's matrix products run on the thread
//! that calls them. A product split over threads waits for its slowest thread at every call; a
//! step makes hundreds of small ones, and where cores are shared (two trainings side by side, a
//! build beside a run) those waits multiplied the step time by three to nine.

use std::num::NonZeroUsize;

/// Sizes the global pool and keeps candle's products on their calling thread (candle reads
/// `RAYON_NUM_THREADS` at every product). Children inherit `D2RF_THREADS`, so a `d2rf` started
/// by this one sizes its pool the same way. Call first thing in `main`, before any thread exists.
pub fn init() {
    let from = |name: &str| std::env::var(name).ok().and_then(|v| v.trim().parse::<usize>().ok()).filter(|&n| n > 0);
    let threads = from("D2RF_THREADS")
        .or_else(|| from("RAYON_NUM_THREADS"))
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, NonZeroUsize::get));
    std::env::set_var("D2RF_THREADS", threads.to_string());
    std::env::set_var("RAYON_NUM_THREADS", "1");
    // Fails only when a pool already exists, which `init` coming first rules out.
    let _ = rayon::ThreadPoolBuilder::new().num_threads(threads).build_global();
}
