//! `pve train`: learn the encoder from unlabelled episodes by making its position-velocity
//! states consistent with the robotic priors (paper, "Training Procedure"). In reading
//! order: [`config`], [`batches`] (data and mini-batches), [`trainer`] (one training step and
//! the curriculum loop), [`outputs`].

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use serde::Deserialize;

use crate::data::dataset::Dataset;
use crate::io::safetensors::save_safetensors;
use crate::stage::{Ctx, PipelineFile, Stage, Summary};

pub mod batches;
pub mod config;
pub mod outputs;
pub mod trainer;

use crate::pipeline::data_stages::DataStages;
pub use batches::{Batch, TrainData, sample_batch};
pub use config::{AutoVelocity, Convergence, TrainConfig, Weights};
pub use outputs::{CHECKPOINT, CONFIG, LOG, MODEL, SNAPSHOTS, TrainRecord, checkpoint_matches, read_log};
use outputs::{write_log, write_snapshots};
pub use trainer::{LogRow, Progress, Snapshot, Trainer, losses, weighted_sum};

pub struct TrainOptions {
    pub resume: bool,
    pub progress: bool,
    /// Recorded in checkpoints so that only a run on the same inputs resumes from them.
    pub inputs: BTreeMap<String, String>,
}

pub struct TrainReport {
    pub steps: u64,
    pub phase1_steps: u64,
    pub seconds: f64,
    /// The last validation loss (at the weights then trained).
    pub final_val: Option<f64>,
}

/// `pve train`: data directory in, model directory out (model, config, log).
pub fn train(data_dir: &Path, out: &Path, cfg: &TrainConfig, opts: &TrainOptions) -> Result<TrainReport> {
    let task = Dataset::open(data_dir)?.info.task();
    let cfg = &cfg.clone().resolve(task.builtin);
    cfg.validate(task.clone())?;
    std::fs::create_dir_all(out)?;
    let data = TrainData::load(data_dir, cfg)?;
    let mut trainer = Trainer::new(cfg.clone(), task, data.size, default_device()?)?;
    let mut record = trainer.record(data_dir)?;
    record.inputs = opts.inputs.clone();
    let ckpt = out.join(CHECKPOINT);
    if opts.resume && ckpt.exists() {
        trainer.load_checkpoint(&ckpt, &record)?;
    } else if opts.resume {
        bail!("--resume: no checkpoint in {}", out.display());
    }
    let bar = progress_bar(opts.progress, cfg);
    trainer.run(
        &data,
        |row| {
            bar.set_position(row.step);
            bar.set_message(format!("phase {} alpha {:.2} loss {:.4}", row.phase, row.alpha, row.total));
        },
        |t| t.save_checkpoint(&ckpt, &record),
    )?;
    bar.finish_and_clear();

    write_log(&out.join(LOG), &trainer.progress.log)?;
    if cfg.snapshot_every > 0 {
        write_snapshots(&out.join(SNAPSHOTS), &data, cfg, &trainer.progress.snapshots)?;
    }
    crate::io::atomic::write_bytes(&out.join(CONFIG), serde_json::to_string_pretty(&record)? + "\n")?;
    // The model is written last: its presence marks a finished training.
    save_safetensors(&out.join(MODEL), &trainer.enc.tensors(), trainer.metadata(&record)?)?;
    if ckpt.exists() {
        std::fs::remove_file(&ckpt)?;
    }
    let p = &trainer.progress;
    Ok(TrainReport {
        steps: p.step,
        phase1_steps: if p.phase == 2 { p.phase_start } else { p.step },
        seconds: p.wall_s,
        final_val: p.log.iter().rev().find_map(|r| r.val_total),
    })
}

/// The device training runs on: the CPU (the train step's kernels are CPU kernels; see the
/// README for how GPU training would come).
pub fn default_device() -> Result<Device> {
    Ok(Device::Cpu)
}

fn progress_bar(show: bool, cfg: &TrainConfig) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new((cfg.phase1.max_steps + cfg.phase2.max_steps) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} train step {pos} (max {len}) {msg} [{elapsed}]")
            .expect("valid template"),
    );
    bar
}

// ---------------------------------------------------------------------------------------
// The stage

/// The pipeline sections train reads (`[collect]` for the task its defaults follow).
pub const SECTIONS: &[&str] = &["train"];

/// `train`: a dataset in (`collect_train` or `import_train`), a model directory out.
pub struct Train {
    pub cfg: TrainConfig,
    inputs: &'static [&'static str],
}

impl Train {
    /// Train on `collect_train` (the command line names its input so).
    pub fn new(cfg: TrainConfig) -> Train {
        Train { cfg, inputs: &["collect_train"] }
    }
}

#[derive(Deserialize)]
struct Sections {
    #[serde(default)]
    train: TrainConfig,
    collect: Option<crate::data::task::TaskOnly>,
}

pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let s = file.sections::<Sections>()?;
    let task = s.collect.map(|c| c.task);
    let cfg = s.train.resolve(task);
    if let Some(t) = task {
        cfg.validate(t).context("invalid [train] settings")?;
    }
    let inputs = match DataStages::of(file)? {
        DataStages::Collect => &["collect_train"],
        DataStages::Import => &["import_train"],
    };
    Ok(vec![Box::new(Train { cfg, inputs })])
}

impl Stage for Train {
    fn name(&self) -> &str {
        "train"
    }
    fn inputs(&self) -> &'static [&'static str] {
        self.inputs
    }
    fn config(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("train config serialises")
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    /// The log carries wall times; the model determines everything downstream.
    fn fingerprint_skips(&self) -> &'static [&'static str] {
        &[outputs::LOG]
    }
    fn can_resume(&self, ctx: &Ctx) -> bool {
        let Ok(data) = ctx.input(self.inputs[0]) else { return false };
        checkpoint_matches(&ctx.out.join(outputs::CHECKPOINT), &self.cfg, data, &ctx.fingerprints)
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        let opts = TrainOptions { resume: ctx.resume, progress: ctx.progress, inputs: ctx.fingerprints.clone() };
        let r = train(ctx.input(self.inputs[0])?, &ctx.out, &self.cfg, &opts)?;
        Ok(Summary::line(format!(
            "{} steps ({} in phase 1), validation loss {:.4}, {:.0} s{}",
            r.steps,
            r.phase1_steps,
            r.final_val.unwrap_or(f64::NAN),
            r.seconds,
            if ctx.resume { " (resumed)" } else { "" }
        )))
    }
}
