//! The report's sections, one function each; a function returns `None` when its data are not in
//! the workspace, so a section appears as soon as a stage produces what it shows.
//! Each section's maker lives in the module named after what it shows.

use std::path::Path;

use super::Sources;

mod cameras;
mod evaluation;
mod media;
mod priors;
mod stages;
mod training;

pub use evaluation::eval_metrics_path;

use cameras::cameras;
use evaluation::{evaluation, plots};
use media::{renders, videos};
use priors::{analysis, priors};
use stages::stages;
use training::{lens, training};

/// (id, heading, HTML body) of every section that has data, in reading order.
pub fn all(src: &Sources) -> Vec<(String, String, String)> {
    let makers: [(&str, &str, fn(&Sources) -> Option<String>); 10] = [
        ("renders", "Input frames and sharp renders", renders),
        ("videos", "Videos", videos),
        ("cameras", "Cameras and sparse points", cameras),
        ("priors", "Depth, flow and motion masks", priors),
        ("analysis", "Scene analysis: decisions", analysis),
        ("training", "Training", training),
        ("lens", "The lens found", lens),
        ("eval", "Evaluation", evaluation),
        ("plots", "Plots", plots),
        ("stages", "Stages: times and cache", stages),
    ];
    makers.iter().filter_map(|(id, heading, make)| make(src).map(|body| (id.to_string(), heading.to_string(), body))).collect()
}

/// The sorted file names (PNG) of a folder.
fn pngs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).map(|r| r.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.ends_with(".png")).collect()).unwrap_or_default();
    v.sort();
    v
}

/// Up to `n` evenly spaced items, first and last included.
fn spread<T: Clone>(items: &[T], n: usize) -> Vec<T> {
    if items.len() <= n {
        return items.to_vec();
    }
    (0..n).map(|i| items[i * (items.len() - 1) / (n - 1).max(1)].clone()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_keeps_the_ends() {
        assert_eq!(spread(&[0, 1, 2, 3, 4, 5, 6, 7], 4), vec![0, 2, 4, 7]);
        assert_eq!(spread(&[0, 1], 4), vec![0, 1]);
    }
}
