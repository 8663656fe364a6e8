//! The command-line surface (clap derive); doc comments become `--help`.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

mod bench;
pub use bench::*;

#[derive(Debug, Parser)]
#[command(name = "d2rf", version, about = "Sharp space-time radiance fields from defocused monocular video (D²RF)")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Share artifacts between workspaces through this cache directory (any command). A
    /// workspace records the cache it was run with, so later commands on it find it without
    /// the flag; `--cache <workspace>/cache` goes back to its own.
    #[arg(long, global = true, value_name = "DIR", env = "D2RF_CACHE")]
    pub cache: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run, inspect or batch the whole pipeline.
    #[command(subcommand)]
    Pipeline(PipelineCmd),
    /// List stages, or rerun one stage from cached inputs.
    #[command(subcommand)]
    Stage(StageCmd),
    /// Render sharp images from a workspace's trained model at given cameras and times.
    Render(RenderArgs),
    /// Make a synthetic defocused dynamic scene with ground truth (the measuring stick).
    Synth(SynthArgs),
    /// Score renders against ground truth: PSNR/SSIM (whole and moving region), and a run's priors.
    Eval(EvalArgs),
    /// Import an NSFF/D²RF preprocessed scene folder as a workspace's frames, sfm/poses, depth, flow
    /// and masks artifacts; then `d2rf stage run train -w WS` trains on it directly.
    Import(ImportArgs),
    /// Export a workspace's cameras as transforms.json, poses_bounds.npy and points.ply.
    Export(ExportArgs),
    /// Clean or check a workspace's cache.
    #[command(subcommand)]
    Cache(CacheCmd),
    /// Benchmarks: time against error, on this machine.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// Check the installation: Python environment, packages, devices.
    Doctor(DoctorArgs),
    /// Write a workspace's run report: one self-contained HTML page (renders, cameras, priors,
    /// training curves, the lens, decisions, scores, stage times).
    Report(ReportArgs),
    /// Merge the summaries of a batch's shards (`pipeline batch --shard`) into one table and
    /// `batch-summary.json`; names the shards that are missing.
    BatchSummary(BatchSummaryArgs),
    /// Print a shell completion script: `d2rf completions bash > ~/.local/share/bash-completion/completions/d2rf`.
    Completions(CompletionsArgs),
}

#[derive(Debug, Args)]
pub struct BatchSummaryArgs {
    /// Batch output folders (their batch-summary*.json) or summary files.
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    /// Where the merged summary goes (default: batch-summary.json in the first folder).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    /// Where the page goes (default: <workspace>/results/report.html).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Machine-readable output on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct CompletionsArgs {
    /// bash, zsh, fish, elvish or powershell.
    pub shell: clap_complete::Shell,
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    /// Cameras in transforms.json convention, in the poses' world frame (default: the training cameras).
    #[arg(long, value_name = "FILE")]
    pub cameras: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Rays per batch (bounds memory).
    #[arg(long, default_value_t = 4096)]
    pub chunk: usize,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Machine-readable output on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The scene folder (images*/, poses_bounds.npy, disp/ or dpt/, flow_i1/, motion_masks/).
    pub scene: PathBuf,
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    /// The preset the workspace's plan starts from (for the later train and render stages).
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Machine-readable output on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Machine-readable output on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder (the synth layout: video.mp4, frames/, transforms.json, test_cameras.json, gt/, scene.json).
    pub out: PathBuf,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value_t = 24)]
    pub frames: usize,
    /// WxH.
    #[arg(long, default_value = "192x108")]
    pub size: String,
    /// Largest circle-of-confusion radius over the clip, in pixels.
    #[arg(long, default_value_t = 5.0)]
    pub blur: f32,
    /// Focal distance at the first and last frame, A:B (default: pulled from near to far).
    #[arg(long, value_name = "A:B")]
    pub focus_sweep: Option<String>,
    /// none | slow | fast | towards | stop-start.
    #[arg(long, default_value = "slow")]
    pub motion: String,
    /// static | still | pan | handheld | dolly | orbit.
    #[arg(long, default_value = "pan")]
    pub camera: String,
    /// noise | photo | tiles | bricks | stripes | checker | weak | fine.
    #[arg(long, default_value = "noise")]
    pub texture: String,
    /// Photos for `--texture photo` (scikit-image sample names, comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub photos: Vec<String>,
    /// Number of moving objects (default 2).
    #[arg(long)]
    pub movers: Option<usize>,
    /// Mover speed, world units per frame (default: the motion's own).
    #[arg(long)]
    pub mover_speed: Option<f32>,
    /// Mover size factor (default 1).
    #[arg(long)]
    pub mover_size: Option<f32>,
    /// No defocus: the input video is the sharp left view.
    #[arg(long)]
    pub sharp: bool,
    /// Take the options of scene NAME of a benchmark suite instead (e.g. examples/bench/suite.json).
    #[arg(long, value_name = "FILE")]
    pub suite: Option<PathBuf>,
    #[arg(long, value_name = "NAME", requires = "suite")]
    pub scene: Option<String>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A run to score: its model renders the scene's test cameras (needs --gt SCENE_DIR).
    #[arg(long, short = 'w', conflicts_with = "renders")]
    pub workspace: Option<PathBuf>,
    /// A folder of renders to score (files matched by name with --gt).
    #[arg(long)]
    pub renders: Option<PathBuf>,
    /// A synth scene folder (with --workspace), or a folder of ground-truth images (with --renders).
    #[arg(long)]
    pub gt: PathBuf,
    /// Moving-region masks (PNG, 255 = moving), matched by name (with --renders).
    #[arg(long)]
    pub masks: Option<PathBuf>,
    /// Where --workspace renders go (default: <workspace>/eval).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Subcommand)]
pub enum PipelineCmd {
    /// Run the pipeline on a video or image folder (the bundled demo when none is given).
    Run(RunArgs),
    /// Each stage's state (fresh / stale and why / missing) and its current artifact.
    Status(StatusArgs),
    /// Run every video of a folder, each in its own workspace; one failure stops no other video.
    Batch(BatchArgs),
}

#[derive(Debug, Subcommand)]
pub enum CacheCmd {
    /// Remove tmp/ leftovers of dead runs and the artifacts no current/ pointer uses.
    Gc(CacheGcArgs),
    /// Check every artifact's files against its manifest (sizes and digests); exit 1 if any is damaged.
    Verify(CacheVerifyArgs),
}

#[derive(Debug, Args)]
pub struct CacheGcArgs {
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    /// Keep the N newest unused artifacts of each stage (a reverted param finds them again).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub keep: usize,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct CacheVerifyArgs {
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Subcommand)]
pub enum StageCmd {
    /// The stages, their inputs and versions.
    List(JsonFlag),
    /// Rerun one stage from its inputs' cached artifacts, and nothing else.
    Run(StageRunArgs),
}

#[derive(Debug, Args)]
pub struct JsonFlag {
    /// Machine-readable output on stdout.
    #[arg(long)]
    pub json: bool,
}

/// What a run is made of: preset, config, overrides and input files.
#[derive(Debug, Args, Clone, Default)]
pub struct PlanArgs {
    /// Named param set: fast (the CPU default), preview (a first look in minutes, softer), paper
    /// (the published setup, for a GPU), smoke (for tests only: every stage in seconds, a
    /// meaningless image).
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// A JSON file of overrides: {"stage.key": value, …}; applied before --set.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override a param: --set frames.max_frames=8 (repeatable).
    #[arg(long = "set", value_name = "STAGE.KEY=VALUE")]
    pub set: Vec<String>,
    /// Known cameras (transforms.json or poses_bounds.npy): COLMAP is skipped.
    #[arg(long, value_name = "FILE")]
    pub poses: Option<PathBuf>,
    /// A monocular depth model (ONNX; MiDaS/DPT/Depth-Anything exports).
    #[arg(long, value_name = "FILE.onnx")]
    pub depth_model: Option<PathBuf>,
    /// An optical flow model (ONNX; RAFT-style exports).
    #[arg(long, value_name = "FILE.onnx")]
    pub flow_model: Option<PathBuf>,
    /// A segmentation model (ONNX) whose object masks are added to the motion masks.
    #[arg(long, value_name = "FILE.onnx")]
    pub seg_model: Option<PathBuf>,
    /// Train an ablation of the paper's Table 2: no-layered, no-kernel-opt, no-static, no-cross-time, no-defocus.
    #[arg(long, value_name = "NAME")]
    pub ablation: Option<String>,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// A video file (anything OpenCV's FFmpeg decodes) or a folder of images.
    pub input: Option<PathBuf>,
    /// Where the run's artifacts live (default: runs/<stem of INPUT>).
    #[arg(long, short = 'w')]
    pub workspace: Option<PathBuf>,
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Stop after this stage.
    #[arg(long, value_name = "STAGE")]
    pub until: Option<String>,
    /// Rebuild this stage even if fresh (repeatable).
    #[arg(long, value_name = "STAGE")]
    pub force: Vec<String>,
    /// Print the resolved plan and each stage's freshness; build nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Machine-readable output on stdout.
    #[arg(long)]
    pub json: bool,
    /// Wait for another run holding the workspace instead of exiting.
    #[arg(long)]
    pub wait: bool,
    /// Stages built side by side.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Check the full digest of every reused artifact's files (by default: sizes, and digests
    /// only of files whose mtime changed).
    #[arg(long)]
    pub verify: bool,
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The video or image folder the workspace was run on: its workspace is runs/<stem of INPUT>,
    /// as `pipeline run` names it (the bundled demo's, runs/demo, when neither this nor -w is given).
    pub input: Option<PathBuf>,
    /// The workspace (default: as `pipeline run` would name it).
    #[arg(long, short = 'w')]
    pub workspace: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BatchArgs {
    /// A folder of videos (and image folders).
    pub dir: PathBuf,
    /// Each input gets the workspace OUT/<stem>.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Videos processed at once.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Run every video even after a failure (the default).
    #[arg(long, default_value_t = true, overrides_with = "fail_fast")]
    pub keep_going: bool,
    /// Start no further video after the first failure (running ones finish).
    #[arg(long)]
    pub fail_fast: bool,
    /// Process only the i-th of n shards (0-based): --shard 0/4, or --shard auto inside a Slurm,
    /// SGE or LSF job array. Shards are independent jobs; each writes
    /// batch-summary-I-of-N.json, merged by `d2rf batch-summary OUT`.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Stop each video after this stage.
    #[arg(long, value_name = "STAGE")]
    pub until: Option<String>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct StageRunArgs {
    /// The stage to rerun.
    pub stage: String,
    #[arg(long, short = 'w')]
    pub workspace: PathBuf,
    /// Rebuild even if its artifact is fresh.
    #[arg(long)]
    pub force: bool,
    /// Override a param of the workspace's plan (recorded in it).
    #[arg(long = "set", value_name = "STAGE.KEY=VALUE")]
    pub set: Vec<String>,
    #[arg(long)]
    pub json: bool,
    #[arg(long)]
    pub wait: bool,
    /// Check the full digest of the input artifacts' files.
    #[arg(long)]
    pub verify: bool,
}

#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// Create the managed Python environment if it is missing.
    #[arg(long)]
    pub install: bool,
    #[arg(long)]
    pub json: bool,
}
