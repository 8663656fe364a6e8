//! `d2rf bench …`'s arguments.

use std::path::PathBuf;

use clap::{Args, Subcommand};

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// The engine: no-op rerun and status of a complete workspace, frames on a 640×360 10 s clip.
    Engine(BenchEngineArgs),
    /// Camera poses: registered fraction, ATE after Sim(3) alignment, focal error and time on synth scenes.
    Poses(BenchPosesArgs),
    /// Optical flow: EPE and seconds per pair on Middlebury Motorcycle and synth scenes.
    Flow(BenchPriorsArgs),
    /// Classical depth: AbsRel (scale-shift aligned) and seconds per frame.
    Depth(BenchPriorsArgs),
    /// Motion masks: IoU against synth ground truth, seconds per frame, a real clip's masks.
    Masks(BenchPriorsArgs),
    /// The prior stages over the benchmark suite, each beside the plain library baseline on the
    /// same frames, and whole trained runs on a few of its scenes (`--stages model`); per scene,
    /// and per half the mean and the worst scene. Writes RESULTS.md's suite section.
    Suite(BenchSuiteArgs),
    /// The model: full D²RF, each ablation and the sharp-video oracle on the main synth scene
    /// (the pipeline's own priors, ground-truth camera import), scored on the sharp right views.
    Model(BenchModelArgs),
    /// One training step: its phases, its FLOP rate beside the machine's, and its time with 1 and
    /// 2 threads, 1 and 2 shards, and two runs side by side. Writes RESULTS.md's step section.
    Step(BenchStepArgs),
    /// Novel-view PSNR against training seconds along each run (presets and knobs) on suite
    /// scenes, with each scene's Pareto front: a plot (SVG, PNG) and RESULTS.md's tradeoff section.
    Tradeoff(BenchTradeoffArgs),
    /// Time and peak memory of preprocessing, training and rendering at several sizes of the main
    /// scene, and a line through them to the paper's size. Writes RESULTS.md's scaling section.
    Scaling(BenchScalingArgs),
}

#[derive(Debug, Args)]
pub struct BenchScalingArgs {
    /// The suite file (its `main` scene is made at each size).
    #[arg(long, default_value = "examples/bench/suite.json")]
    pub suite: PathBuf,
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Sizes as WIDTHxHEIGHTxFRAMES.
    #[arg(long, value_delimiter = ',', default_value = "192x108x24,480x270x24,480x270x64")]
    pub sizes: Vec<String>,
    /// Steps of each training phase timed (the preset's counts are estimated from them).
    #[arg(long, default_value_t = 30)]
    pub steps: usize,
    /// Where the scenes and workspaces go.
    #[arg(long, default_value = "runs/bench-scaling")]
    pub dir: PathBuf,
    /// The results file whose scaling section is rewritten (`-`: none).
    #[arg(long, default_value = "examples/bench/RESULTS.md")]
    pub results: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchTradeoffArgs {
    /// The suite file.
    #[arg(long, default_value = "examples/bench/suite.json")]
    pub suite: PathBuf,
    /// Suite scenes to train on.
    #[arg(long, value_delimiter = ',', default_value = "main,photo-handheld,bricks-pan-fast")]
    pub scenes: Vec<String>,
    /// What to train: PRESET[+stage.key=value…], e.g. `fast+train.iterations=2000`.
    #[arg(long, value_delimiter = ',', default_value = "fast,preview")]
    pub runs: Vec<String>,
    /// Models kept and scored along each run's field training.
    #[arg(long, default_value_t = 8)]
    pub points: usize,
    /// Where the scenes and workspaces go.
    #[arg(long, default_value = "runs/bench-tradeoff")]
    pub dir: PathBuf,
    /// Where tradeoff.svg and tradeoff.png go.
    #[arg(long, value_name = "DIR", default_value = "examples/bench")]
    pub plot_dir: Option<PathBuf>,
    /// The results file whose tradeoff section is rewritten (`-`: none).
    #[arg(long, default_value = "examples/bench/RESULTS.md")]
    pub results: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchStepArgs {
    /// Where the scene, the prepared workspace and the runs go.
    #[arg(long, default_value = "runs/bench-step")]
    pub dir: PathBuf,
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Steps per timed run.
    #[arg(long, default_value_t = 30)]
    pub steps: usize,
    /// Runs of each configuration (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// A Python with PyTorch (a bench-only environment): also time the PyTorch twin of the step,
    /// eager and with torch.compile (`examples/bench/torch_twin.py`).
    #[arg(long, value_name = "PYTHON")]
    pub torch: Option<PathBuf>,
    /// The results file whose step section is rewritten (`-`: none).
    #[arg(long, default_value = "examples/bench/RESULTS.md")]
    pub results: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchModelArgs {
    /// Where the scenes, workspaces and results go.
    #[arg(long, default_value = "runs/bench-model")]
    pub dir: PathBuf,
    /// Variants to train: full, no-layered, no-kernel-opt, no-static, no-cross-time, no-defocus, oracle.
    #[arg(long, value_delimiter = ',', default_value = "full,no-defocus,oracle,no-layered,no-kernel-opt,no-static,no-cross-time")]
    pub variants: Vec<String>,
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Extra plan overrides for every variant (STAGE.KEY=VALUE).
    #[arg(long = "set", value_name = "STAGE.KEY=VALUE")]
    pub set: Vec<String>,
    /// Variants trained side by side (each single-threaded).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// The synth scene's seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training seeds (`train.seed`): every variant is trained once per seed, and the table and
    /// the goals' differences use the means over them (one run's PSNR swings by a few tenths).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub train_seeds: Vec<u64>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchSuiteArgs {
    /// The suite file.
    #[arg(long, default_value = "examples/bench/suite.json")]
    pub suite: PathBuf,
    /// tuning | check | all.
    #[arg(long, default_value = "all")]
    pub half: String,
    /// Only these scenes (repeatable).
    #[arg(long = "scene", value_name = "NAME")]
    pub scenes: Vec<String>,
    /// The stages to measure: flow, depth, masks, poses (the sfm stage's whole ladder: minutes a scene), analyze (its measurements and decisions from ground-truth inputs), model (whole runs trained and scored on a few scenes: the named ones, else four of the check half; minutes to hours).
    #[arg(long, value_delimiter = ',', default_value = "flow,depth,masks")]
    pub stages: Vec<String>,
    /// The preset the model stage trains with.
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Plan overrides for the measured stages (STAGE.KEY=VALUE), over the `fast` preset.
    #[arg(long = "set", value_name = "STAGE.KEY=VALUE")]
    pub set: Vec<String>,
    /// The model's true-priors run: which of the estimated priors (depth, flow, masks) the scene's
    /// ground truth replaces; the others are estimated as in the full run (masks from the flow and
    /// depth it is given), so the gap splits by prior.
    #[arg(long, value_delimiter = ',', default_value = "depth,flow,masks")]
    pub true_priors: Vec<String>,
    /// Where the scenes and the stages' outputs go.
    #[arg(long, default_value = "runs/bench-suite")]
    pub dir: PathBuf,
    /// The results file whose suite section is regenerated (`-` = none).
    #[arg(long, default_value = "examples/bench/RESULTS.md")]
    pub results: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchPosesArgs {
    /// Synth scene folders (frames/ and ground-truth transforms.json), e.g. made by `d2rf synth`.
    #[arg(long = "scene", value_name = "DIR", required = true)]
    pub scenes: Vec<PathBuf>,
    #[arg(long, default_value = "runs/bench-poses")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchPriorsArgs {
    /// Synth scene folders to measure on (default: scenes generated at 192×108 and 480×270).
    #[arg(long = "scene", value_name = "DIR")]
    pub scenes: Vec<PathBuf>,
    /// A real clip with a moving subject (masks), e.g. opencv-doc's vtest.avi.
    #[arg(long, value_name = "FILE")]
    pub video: Option<PathBuf>,
    /// Where previews and the JSON go.
    #[arg(long, default_value = "runs/bench-priors")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchEngineArgs {
    /// Where the bench's clip and workspace go.
    #[arg(long, default_value = "runs/bench-engine")]
    pub dir: PathBuf,
    /// Repetitions of each timed command (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub repeat: usize,
    #[arg(long)]
    pub json: bool,
}
