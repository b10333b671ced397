//! The `pve` command line: argument parsing and printing only; the work is in the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use pve::data::dataset::CollectArgs;
use pve::data::inspect;
use pve::data::task::Task;
use pve::pipeline::runner::{self, RunOptions, Runner};
use pve::stage::{self as stages, Ctx, Existing, Resume, Stage};
use pve::stages::collect::{Collect, Shard};
use pve::stages::encode::Encode;
use pve::stages::nfq::Nfq;
use pve::stages::probe::Probe;
use pve::stages::train::{Train, TrainConfig};
use pve::stages::viz::{Viz, VizConfig};

#[derive(Parser)]
#[command(name = "pve", version, about = "Position-Velocity Encoders: state representations from pixels")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Collect random-start, random-policy episodes of a task as rendered MCAP files.
    Collect(CollectCmd),
    /// Import recorded MCAP logs (rosbag2 bags, Foxglove recordings) as a dataset directory.
    Import {
        /// The import config: files, topics, field paths, control period (README: "Bring your own MCAP").
        #[arg(long)]
        config: PathBuf,
        /// The dataset directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Skip corrupt chunks and the unreadable tail of a truncated file, counting them.
        #[arg(long)]
        skip_corrupt: bool,
    },
    /// Write a dataset as a ROS 2 bag (MCAP, cdr) or a Foxglove recording, for other tools.
    Export {
        /// A dataset directory (collected or imported).
        #[arg(long)]
        data: PathBuf,
        /// The .mcap file to write.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "ros2")]
        format: pve::data::export::Format,
        /// Frames as JPEG, PNG (CompressedImage) or raw rgb8 (Image / RawImage).
        #[arg(long, value_enum, default_value = "jpeg")]
        image: pve::data::export::ImageFormat,
        #[arg(long, default_value_t = 90)]
        jpeg_quality: i32,
    },
    /// Train a position-velocity encoder on a collected dataset (no labels used).
    Train {
        /// A dataset directory written by `pve collect`.
        #[arg(long)]
        data: PathBuf,
        /// Output directory for model.safetensors, config.json and log.parquet.
        #[arg(long)]
        out: PathBuf,
        /// A TOML file of training settings (the keys of a pipeline's [train] section).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed (overrides the config file's).
        #[arg(long)]
        seed: Option<u64>,
        /// Require continuing an interrupted run of this command (its checkpoint in the hidden
        /// work directory beside --out); without it, training continues when it can.
        #[arg(long)]
        resume: bool,
    },
    /// Encode episodes into position/velocity states (Parquet), with the trained and the untrained encoder.
    Encode {
        /// A train output directory (with model.safetensors).
        #[arg(long)]
        model: PathBuf,
        /// The training-split dataset.
        #[arg(long)]
        train: PathBuf,
        /// The test-split dataset.
        #[arg(long)]
        test: PathBuf,
        /// Output directory for {trained,random}_{train,test}.parquet.
        #[arg(long)]
        out: PathBuf,
    },
    /// Regress true positions/velocities from encoded states (the paper's Table 1), GTC, KNN-MSE.
    Probe {
        /// An encode output directory.
        #[arg(long)]
        encoded: PathBuf,
        /// Output directory for metrics.parquet and report.md.
        #[arg(long)]
        out: PathBuf,
        /// A TOML file of probe settings (the keys of a pipeline's [probe] section).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Control the task from learned states with NFQ: learning curves for the trained PVE, the untrained PVE and the true state.
    Nfq {
        /// A train output directory (with model.safetensors).
        #[arg(long)]
        model: PathBuf,
        /// An encode output directory (its training-split tables standardise the states).
        #[arg(long)]
        encoded: PathBuf,
        /// Output directory for curves.parquet, curves.png, summary.md, q_networks.safetensors.
        /// Until they are written, finished trials are kept beside it (.OUT.partial/trials), and
        /// the same command after an interruption runs only the trials that had not finished.
        #[arg(long)]
        out: PathBuf,
        /// A TOML file of NFQ settings (the keys of a pipeline's [nfq] section).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Worker threads, each with its own renderer (default: all cores).
        #[arg(long)]
        workers: Option<usize>,
    },
    /// Rerun recording (recording.rrd) and PNG figures of the learned states and the learning process.
    Viz {
        /// A train output directory (model.safetensors, log.parquet, snapshots.parquet).
        #[arg(long)]
        model: PathBuf,
        /// An encode output directory.
        #[arg(long)]
        encoded: PathBuf,
        /// The test-split dataset (camera images of the sequence).
        #[arg(long)]
        test: PathBuf,
        /// An nfq output directory, to add its learning curves.
        #[arg(long)]
        nfq: Option<PathBuf>,
        /// Output directory for recording.rrd, pca.json, positions.png, sequence.png, training.png.
        #[arg(long)]
        out: PathBuf,
        /// The test episode (position in the split) shown as a sequence.
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Recording name (default: the output directory's name).
        #[arg(long)]
        name: Option<String>,
    },
    /// Summarise a dataset directory or one episode .mcap file.
    Inspect {
        /// A dataset directory (with manifest.parquet) or an episodes-NNNNN.mcap file.
        path: PathBuf,
        /// Also write a PNG contact sheet of the first episodes (one row each).
        #[arg(long)]
        sheet: Option<PathBuf>,
        /// Episodes (rows) on the contact sheet.
        #[arg(long, default_value_t = 8)]
        sheet_rows: usize,
    },
    /// Run a pipeline make-style: only stages whose config, inputs or code changed.
    Run(RunCmd),
    /// One table across a pipeline's variants: mean, standard error and range over seeds,
    /// ratios to the paper's Table 1 and paired comparisons, into <root>/<experiment>/report/.
    Report {
        /// The pipeline file (its train, probe and nfq runs must be up to date).
        file: PathBuf,
        #[command(flatten)]
        root: RootArg,
        /// Only the variants with this setting (repeatable: all must hold), e.g. those whose
        /// runs are done.
        #[arg(long = "variant")]
        variants: Vec<String>,
        /// Do not print the report.
        #[arg(long)]
        quiet: bool,
    },
    /// Show each stage of a pipeline as up-to-date, stale (and why) or missing.
    Status {
        /// The pipeline file, e.g. pipelines/quick.toml.
        file: PathBuf,
        #[command(flatten)]
        root: RootArg,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Throughput benchmarks.
    #[command(subcommand)]
    Bench(BenchCmd),
}

#[derive(Args)]
struct RootArg {
    /// Where experiments' outputs go (default: $PVE_ROOT, else ./datasets).
    #[arg(long)]
    root: Option<PathBuf>,
}

impl RootArg {
    fn resolve(&self) -> PathBuf {
        self.root
            .clone()
            .or_else(|| std::env::var_os(runner::ROOT_ENV).map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from(runner::DEFAULT_ROOT))
    }
}

#[derive(Args)]
struct RunCmd {
    /// The pipeline file, e.g. pipelines/quick.toml.
    file: PathBuf,
    #[command(flatten)]
    root: RootArg,
    /// Rerun this stage even if it is up to date (repeatable).
    #[arg(long)]
    force: Vec<String>,
    /// Run only up to this stage (it and what it depends on).
    #[arg(long)]
    until: Option<String>,
    /// Run only this stage (its inputs must be up to date).
    #[arg(long, conflicts_with = "until")]
    only: Option<String>,
    /// Where stages run: here, one after another, or as Slurm jobs (sbatch, with
    /// --dependency=afterok on their inputs' jobs; resources from the file's [slurm]).
    #[arg(long, value_enum, default_value_t = Executor::Local)]
    executor: Executor,
    /// Run exactly this stage run (by its id, as `pve status` lists it): what a Slurm job runs.
    #[arg(long, hide = true, conflicts_with_all = ["until", "only", "executor"])]
    run: Option<String>,
    /// With --run on a collect: collect only shard K/N into its work directory.
    #[arg(long, hide = true, requires = "run")]
    shard: Option<pve::stages::collect::Shard>,
    /// With --run on a collect: move the completed shards into place and stamp the run.
    #[arg(long, hide = true, requires = "run")]
    finish_shards: bool,
    /// With --run: run it even if it is up to date.
    #[arg(long, hide = true, requires = "run")]
    force_run: bool,
    /// Only the sweep's variants with this setting, e.g. `--variant train.seed=1` (repeatable:
    /// all must hold).
    #[arg(long = "variant")]
    variants: Vec<String>,
    /// Print the plan without running anything.
    #[arg(long)]
    dry_run: bool,
    /// No per-stage lines or progress bars.
    #[arg(long)]
    quiet: bool,
    /// Print a machine-readable summary (JSON) at the end.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum Executor {
    Local,
    Slurm,
}

#[derive(Args)]
struct DataArgs {
    /// Task: pendulum, cartpole or ball_in_cup.
    #[arg(long)]
    task: Task,
    /// Camera (default: the task's first; cartpole has "moving" and "static").
    #[arg(long)]
    camera: Option<String>,
    /// Number of episodes.
    #[arg(long, default_value_t = 1000)]
    episodes: u32,
    /// Steps (observations) per episode.
    #[arg(long, default_value_t = 20)]
    steps: u32,
    /// Image side in pixels (square RGB frames).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Base seed; episode e uses the ChaCha8 stream e of this seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes per MCAP file.
    #[arg(long, default_value_t = 100)]
    episodes_per_file: u32,
    /// Control steps each random action is held before the next is drawn.
    #[arg(long, default_value_t = 1)]
    action_hold: u32,
    /// Rendered samples per pixel along each side; each pixel is their mean (anti-aliasing).
    #[arg(long, default_value_t = 1)]
    supersample: u32,
}

impl DataArgs {
    fn resolve(&self) -> CollectArgs {
        CollectArgs {
            task: self.task,
            camera: self.camera.clone().unwrap_or_else(|| self.task.default_camera().into()),
            episodes: self.episodes,
            steps: self.steps,
            size: self.size,
            seed: self.seed,
            episodes_per_file: self.episodes_per_file,
            action_hold: self.action_hold,
            supersample: self.supersample,
        }
    }
}

#[derive(Args)]
struct CollectCmd {
    #[command(flatten)]
    data: DataArgs,
    /// Output directory (must be empty or absent, unless joining other shards).
    #[arg(long)]
    out: PathBuf,
    /// Worker threads, each with its own renderer (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Collect only shard K of N (K/N, 0-based) of the episode files.
    #[arg(long)]
    shard: Option<Shard>,
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Collect throughput in frames/s: sim+render ceiling, 1 worker, all workers.
    Collect {
        #[command(flatten)]
        data: DataArgs,
        /// Largest worker count to measure.
        #[arg(long)]
        workers: Option<usize>,
    },
    /// Import throughput in frames/s: 640 x 480 JPEG frames in a ROS 2 bag to 64 x 64.
    Import {
        /// Frames in the generated bag.
        #[arg(long, default_value_t = 2000)]
        frames: usize,
        /// Input width and height.
        #[arg(long, default_value_t = 640)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// Training frame size.
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Timed imports (after one warm-up); the median is reported.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Keep the generated bag here (for the peer baseline, bench/py_import.py).
        #[arg(long)]
        keep: Option<PathBuf>,
    },
    /// NFQ's Q-network fit (full-batch Rprop, 2 x 250 sigmoid units) in transition-passes/s.
    Nfq {
        /// Transitions in the batch.
        #[arg(long, default_value_t = 3000)]
        transitions: usize,
        /// Rprop epochs per fit.
        #[arg(long, default_value_t = 30)]
        epochs: usize,
        /// Timed fits (after one warm-up fit); the median is reported.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
    },
    /// The dense tile alone (the NFQ fit's hidden-layer shape, operands in cache), in
    /// multiply-adds/s on one thread and on every thread at once: the ceiling of the fit's rate
    /// on this machine.
    Dense {
        /// Tiles per timed run.
        #[arg(long, default_value_t = 100_000)]
        reps: usize,
        /// Timed rounds; the median is reported.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
    },
    /// KNN-MSE (the probe's) through the k-d tree against the brute-force O(n^2) search it
    /// replaced, alternated, on random states.
    Knn {
        /// Rows (test samples); the pendulum's test split has 1,900.
        #[arg(long, default_value_t = 1900)]
        rows: usize,
        /// State dimensions ([s_p; s_v]: 10 for the paper's k = 5).
        #[arg(long, default_value_t = 10)]
        dims: usize,
        /// Neighbours.
        #[arg(long, default_value_t = 5)]
        k: usize,
        /// Timed rounds of each; the median is reported.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
    },
    /// Training-step throughput (forward + backward + Adam) in images/s and GFLOP/s.
    Train {
        /// Image side in pixels.
        #[arg(long, default_value_t = 64)]
        size: usize,
        /// Timed steps (after one warm-up step); the median is reported.
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Sequences per mini-batch (of 10 steps each).
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Velocity scaling: > 0 runs phase 2 (the pendulum's five priors of Table 2), 0 phase 1 (variation and slowness).
        #[arg(long, default_value_t = 10.0)]
        alpha: f64,
    },
}

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

unsafe extern "C" {
    /// mimalloc's option setter (exported by the mimalloc the allocator links).
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
}
/// `mi_option_purge_delay` in mimalloc 3's option enum.
const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;

fn main() -> ExitCode {
    // A training step frees and reallocates the same large buffers: by default mimalloc gives
    // freed memory back to the OS after 10 ms and every step pays page faults and zeroing again
    // (~25,000 faults in 30 steps, 12% of CPU time). Keep it instead.
    // SAFETY: a plain setter; any value is valid for this option.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    // candle runs large elementwise ops on its own barrier pool, whose thread then spins
    // (25,000 pauses, ~1 ms) before it parks: time taken from the rayon workers that run the
    // encoder's kernels (a 32 x 32 train step: 24-32 ms instead of 32-39 ms with it). Without
    // it those few ops run on the calling thread.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    // Mesa's llvmpipe splits each frame over its own threads, which for small frames costs more
    // than it gains and fights our one-renderer-per-worker parallelism: rasterise inline.
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("LP_NUM_THREADS", "0") };
    }
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Collect(c) => {
            let stage = Collect::new(c.data.resolve(), c.shard);
            one_stage(&stage, c.out, &[], c.workers, Resume::Never, None)
        }
        Command::Import { config, out, skip_corrupt } => {
            let mut cfg = pve::data::import::ImportConfig::load(&config)?;
            cfg.skip_corrupt |= skip_corrupt;
            cfg.validate().with_context(|| format!("invalid import config {}", config.display()))?;
            one_stage(&pve::stages::import::Import::new(cfg), out, &[], None, Resume::Never, None)
        }
        Command::Export { data, out, format, image, jpeg_quality } => {
            anyhow::ensure!(!out.exists(), "{} exists: export writes a new file", out.display());
            let r = pve::data::export::export(&data, &out, format, image, jpeg_quality)?;
            println!("export: {} frames, {} messages -> {}", r.frames, r.messages, out.display());
            Ok(())
        }
        Command::Train { data, out, config, seed, resume } => {
            let mut cfg: TrainConfig = read_toml(config.as_deref())?;
            if let Some(s) = seed {
                cfg.seed = s;
            }
            let resume = if resume { Resume::Required } else { Resume::Auto };
            one_stage(&Train::new(cfg), out, &[("collect_train", data)], None, resume, None)
        }
        Command::Encode { model, train, test, out } => {
            let inputs = [("train", model), ("collect_train", train), ("collect_test", test)];
            one_stage(&Encode::default(), out, &inputs, None, Resume::Never, None)
        }
        Command::Probe { encoded, out, config } => {
            let stage = Probe { cfg: read_toml(config.as_deref())? };
            one_stage(&stage, out, &[("encode", encoded)], None, Resume::Never, None)
        }
        Command::Nfq { model, encoded, out, config, workers } => {
            let stage = Nfq { cfg: read_toml(config.as_deref())? };
            one_stage(&stage, out, &[("train", model), ("encode", encoded)], workers, Resume::Auto, None)
        }
        Command::Viz { model, encoded, test, nfq, out, episode, name } => {
            let mut inputs = vec![("train", model), ("encode", encoded), ("collect_test", test)];
            inputs.extend(nfq.map(|n| ("nfq", n)));
            let stage = Viz::new(VizConfig { episode });
            one_stage(&stage, out, &inputs, None, Resume::Never, name)
        }
        Command::Inspect { path, sheet, sheet_rows } => {
            print!("{}", inspect::inspect(&path)?);
            if let Some(png) = sheet {
                inspect::contact_sheet(&path, &png, sheet_rows)?;
                println!("  contact sheet: {}", png.display());
            }
            Ok(())
        }
        Command::Run(r) => {
            let runner = Runner::new(&r.file, &r.root.resolve())?;
            let opts = RunOptions {
                force: r.force,
                until: r.until,
                only: r.only,
                variants: r.variants,
                dry_run: r.dry_run,
                quiet: r.quiet || r.json,
            };
            let reports = if let Some(id) = &r.run {
                vec![runner.run_one(id, r.shard, r.finish_shards, r.force_run, &opts)?]
            } else if r.executor == Executor::Slurm {
                let root = r.root.resolve();
                std::fs::create_dir_all(&root)?;
                runner.submit(&opts, &r.file, &root)?
            } else {
                runner.run(&opts)?
            };
            if r.json {
                let v = serde_json::json!({ "experiment": runner.pipeline.experiment, "stages": reports });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else if r.dry_run && runner.pipeline.is_sweep() {
                print!("{}", runner.matrix_text(&runner.status()));
            }
            Ok(())
        }
        Command::Report { file, root, variants, quiet } => {
            let mut runner = Runner::new(&file, &root.resolve())?;
            if !variants.is_empty() {
                let keep = runner.variants_matching(&variants)?;
                runner.pipeline.restrict(&keep);
            }
            let runner = runner.with_report()?;
            let opts = RunOptions { only: Some("report".into()), quiet, ..Default::default() };
            let reports = runner.run(&opts)?;
            let dir = runner.output_dir("report");
            if !quiet && reports.iter().any(|r| r.run == "report" && r.action == "skipped") {
                print!("{}", std::fs::read_to_string(dir.join(pve::stages::report::MARKDOWN))?);
            }
            println!("report: {}", dir.display());
            Ok(())
        }
        Command::Status { file, root, json } => {
            let runner = Runner::new(&file, &root.resolve())?;
            if json {
                let p = &runner.pipeline;
                let jobs = runner.jobs()?;
                let v: Vec<_> = p
                    .runs
                    .iter()
                    .zip(runner.status())
                    .map(|(r, f)| {
                        let variants: Vec<&str> = r.variants.iter().map(|&v| p.variants[v].label.as_str()).collect();
                        serde_json::json!({
                            "stage": r.stage.name(), "run": r.id, "status": f.label(), "variants": variants,
                            "dir": runner.output_dir(&r.id), "job": jobs.get(&r.id),
                        })
                    })
                    .collect();
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                print!("{}", runner.status_text());
            }
            Ok(())
        }
        Command::Bench(BenchCmd::Import { frames, width, height, size, rounds, keep }) => {
            print!("{}", pve::bench::import_bench(frames, width, height, size, rounds, keep.as_deref())?);
            Ok(())
        }
        Command::Bench(BenchCmd::Train { size, steps, batch, alpha }) => {
            print!("{}", pve::bench::train_bench(size, steps, batch, alpha)?);
            Ok(())
        }
        Command::Bench(BenchCmd::Dense { reps, rounds }) => {
            print!("{}", pve::bench::dense_bench(reps, rounds)?);
            Ok(())
        }
        Command::Bench(BenchCmd::Knn { rows, dims, k, rounds }) => {
            print!("{}", pve::bench::knn_bench(rows, dims, k, rounds)?);
            Ok(())
        }
        Command::Bench(BenchCmd::Nfq { transitions, epochs, rounds }) => {
            print!("{}", pve::bench::nfq_bench(transitions, epochs, rounds)?);
            Ok(())
        }
        Command::Bench(BenchCmd::Collect { data, workers }) => {
            print!("{}", pve::bench::collect_bench(&data.resolve(), workers.unwrap_or_else(stages::default_workers))?);
            Ok(())
        }
    }
}

/// Runs one stage on the directories named on the command line (its output must not exist
/// yet) and prints its summary.
fn one_stage(
    stage: &dyn Stage,
    out: PathBuf,
    inputs: &[(&str, PathBuf)],
    workers: Option<usize>,
    resume: Resume,
    name: Option<String>,
) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let experiment = name.unwrap_or_else(|| out.file_name().map_or("pve".into(), |n| n.to_string_lossy().into_owned()));
    let ctx = Ctx {
        inputs: inputs.iter().map(|(k, v)| (k.to_string(), v.clone())).collect(),
        fingerprints: Default::default(),
        out: out.clone(),
        experiment,
        resume: false,
        progress: std::io::stderr().is_terminal(),
        workers: workers.unwrap_or_else(stages::default_workers),
        variants: Vec::new(),
    };
    let s = stages::commit(stage, ctx, Existing::Refuse, resume)?;
    println!("{}: {} -> {}", stage.name(), s.line, out.display());
    if let Some(report) = s.report {
        print!("{report}");
    }
    Ok(())
}

/// Settings from a TOML file (defaults for every key it leaves out), or all defaults.
fn read_toml<T: serde::de::DeserializeOwned + Default>(path: Option<&std::path::Path>) -> anyhow::Result<T> {
    let Some(path) = path else { return Ok(T::default()) };
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("in {}: {e}", path.display()))
}
