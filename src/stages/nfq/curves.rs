//! NFQ's learning curves: the rows of `curves.parquet`, their per-epoch statistics over trials,
//! the summary table and the figure.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result, ensure};
use arrow_array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array};

use crate::data::task::Task;
use crate::stages::nfq::algorithm::{EpochResult, NfqConfig};
use crate::stages::nfq::optimal::Reference;

use crate::stats::{mean, stderr};

pub const CURVES: &str = "curves.parquet";
pub const CURVES_PNG: &str = "curves.png";
pub const SUMMARY: &str = "summary.md";
pub const EPOCHS: &str = "epochs.parquet";
pub const QNETS: &str = "q_networks.safetensors";
pub const OPTIMAL: &str = "optimal.parquet";

/// One row of `curves.parquet`.
#[derive(Clone, Debug)]
pub struct CurveRow {
    pub source: String,
    pub trial: usize,
    pub result: EpochResult,
}

/// Per source: the mean curve's final level and when it got within 90% of the true state's.
#[derive(Clone, Debug)]
pub struct SourceSummary {
    pub source: String,
    /// Mean over trials of the return averaged over the last `FINAL_EPOCHS` epochs.
    pub final_mean: f64,
    pub final_stderr: f64,
    /// Median over trials of the same per-trial level (the "median over trials").
    pub final_median: f64,
    pub best_mean: f64,
    /// First epoch whose mean return reached 90% of the true-state final level.
    pub reaches_90: Option<usize>,
    pub seconds_per_epoch: f64,
    /// Share of the wall time spent fitting the Q-network.
    pub fit_share: f64,
    /// `final_mean` as a fraction of the optimal reference's return.
    pub of_optimal: Option<f64>,
}

/// Epochs averaged for a curve's final level.
pub const FINAL_EPOCHS: usize = 5;

/// Per source and epoch: the returns of every trial.
pub fn per_epoch(rows: &[CurveRow], source: &str, epochs: usize) -> Vec<Vec<f64>> {
    let mut out = vec![Vec::new(); epochs];
    for r in rows.iter().filter(|r| r.source == source) {
        out[r.result.epoch].push(r.result.ret);
    }
    out
}

/// A curve's summary over trials at one epoch.
pub struct EpochStats {
    pub trials: usize,
    pub mean: f64,
    pub stderr: f64,
    pub min: f64,
    pub max: f64,
}

/// Per source (in `cfg.sources` order) and epoch: mean, standard error, min and max over
/// trials, as a polars group-by over the curves.
pub fn epoch_stats(rows: &[CurveRow], cfg: &NfqConfig) -> Result<Vec<(String, Vec<EpochStats>)>> {
    use polars::prelude::*;
    let df = df!(
        "source" => rows.iter().map(|r| r.source.as_str()).collect::<Vec<_>>(),
        "epoch" => rows.iter().map(|r| r.result.epoch as u32).collect::<Vec<_>>(),
        "return" => rows.iter().map(|r| r.result.ret).collect::<Vec<_>>(),
    )?;
    let stats = df
        .lazy()
        .group_by([col("source"), col("epoch")])
        .agg([
            col("return").count().cast(DataType::UInt32).alias("trials"),
            col("return").mean().alias("mean"),
            // One trial has no spread: its standard error is 0, as in `stats::stderr`.
            (col("return").std(1) / col("return").count().cast(DataType::Float64).sqrt())
                .fill_null(lit(0.0))
                .alias("stderr"),
            col("return").min().alias("min"),
            col("return").max().alias("max"),
        ])
        .sort(["source", "epoch"], Default::default())
        .collect()?;
    let source = stats.column("source")?.str()?.clone();
    let epoch = stats.column("epoch")?.u32()?.clone();
    let trials = stats.column("trials")?.u32()?.clone();
    let f = |name: &str| -> Result<Vec<f64>> {
        Ok(stats.column(name)?.f64()?.iter().map(|v| v.unwrap_or(f64::NAN)).collect())
    };
    let (m, se, lo, hi) = (f("mean")?, f("stderr")?, f("min")?, f("max")?);
    let mut out = Vec::new();
    for s in &cfg.sources {
        let mut per = Vec::with_capacity(cfg.epochs);
        for i in (0..stats.height()).filter(|&i| source.get(i) == Some(s.as_str())) {
            ensure!(epoch.get(i) == Some(per.len() as u32), "NFQ curves of {s}: epoch {} is missing", per.len());
            per.push(EpochStats {
                trials: trials.get(i).unwrap_or(0) as usize,
                mean: m[i],
                stderr: se[i],
                min: lo[i],
                max: hi[i],
            });
        }
        ensure!(per.len() == cfg.epochs, "NFQ curves of {s}: {} of {} epochs", per.len(), cfg.epochs);
        out.push((s.clone(), per));
    }
    Ok(out)
}

/// Per source: its final level, best epoch, when it reached 90% of the true state's final
/// level, and (given the optimal reference's return) its final level as a fraction of that.
pub fn summarise(rows: &[CurveRow], cfg: &NfqConfig, optimal: Option<f64>) -> Vec<SourceSummary> {
    let last = FINAL_EPOCHS.min(cfg.epochs);
    let finals = |source: &str| -> Vec<f64> {
        (0..cfg.trials)
            .map(|t| {
                let r: Vec<f64> = rows
                    .iter()
                    .filter(|r| r.source == source && r.trial == t && r.result.epoch + last >= cfg.epochs)
                    .map(|r| r.result.ret)
                    .collect();
                mean(&r)
            })
            .collect()
    };
    let true_final = cfg.sources.iter().any(|s| s == "true_state").then(|| mean(&finals("true_state")));
    cfg.sources
        .iter()
        .map(|s| {
            let curve: Vec<f64> = per_epoch(rows, s, cfg.epochs).iter().map(|v| mean(v)).collect();
            let f = finals(s);
            let last: Vec<&EpochResult> =
                rows.iter().filter(|r| &r.source == s && r.result.epoch + 1 == cfg.epochs).map(|r| &r.result).collect();
            let secs: Vec<f64> = last.iter().map(|r| r.seconds).collect();
            let fit: f64 = last.iter().map(|r| r.fit_seconds).sum();
            SourceSummary {
                source: s.clone(),
                final_mean: mean(&f),
                final_stderr: stderr(&f),
                final_median: crate::stats::median(f.clone()),
                best_mean: curve.iter().copied().fold(f64::MIN, f64::max),
                reaches_90: true_final.filter(|t| *t > 0.0).and_then(|t| curve.iter().position(|&m| m >= 0.9 * t)),
                seconds_per_epoch: mean(&secs) / cfg.epochs as f64,
                fit_share: fit / secs.iter().sum::<f64>().max(1e-12),
                of_optimal: optimal.filter(|o| *o > 0.0).map(|o| mean(&f) / o),
            }
        })
        .collect()
}

pub fn report_markdown(
    task: Task,
    camera: &str,
    cfg: &NfqConfig,
    summary: &[SourceSummary],
    optimal: Option<&Reference>,
) -> String {
    let (decisions, repeat) = cfg.decisions(task);
    let h = decisions * repeat;
    let mut s = format!(
        "# NFQ on {task} ({camera} camera)\n\n{} trials x {} epochs per source; greedy return = sum of the task's \
         reward over {h} control steps (best possible {h}); final = mean of the last {} epochs.\n\n",
        cfg.trials,
        cfg.epochs,
        FINAL_EPOCHS.min(cfg.epochs)
    );
    if let Some(r) = optimal {
        s += &format!(
            "Optimal reference: {:.2}, the best return from the control start with the same actions, decision \
             interval and horizon that a {} over action sequences on the true simulator found ({}).\n\n",
            r.ret,
            r.method(),
            r.budget()
        );
    }
    s += "| source | final return (mean ± s.e.) | of optimal | median over trials (of optimal) | best epoch mean | first epoch >= 90% of true-state final | s/epoch | s/trial | fitting |\n\
          |---|---|---|---|---|---|---|---|---|\n";
    for r in summary {
        let reach = r.reaches_90.map_or("never".to_string(), |e| e.to_string());
        let of = r.of_optimal.map_or("-".to_string(), |f| format!("{:.0}%", 100.0 * f));
        let median_of = optimal
            .filter(|o| o.ret > 0.0)
            .map_or(String::new(), |o| format!(" ({:.0}%)", 100.0 * r.final_median / o.ret));
        s += &format!(
            "| {} | {:.2} ± {:.2} | {of} | {:.2}{median_of} | {:.2} | {} | {:.2} | {:.1} | {:.0}% |\n",
            r.source,
            r.final_mean,
            r.final_stderr,
            r.final_median,
            r.best_mean,
            reach,
            r.seconds_per_epoch,
            r.seconds_per_epoch * cfg.epochs as f64,
            100.0 * r.fit_share
        );
    }
    s
}

pub fn write_curves(path: &Path, rows: &[CurveRow], metadata: &[(String, String)]) -> Result<()> {
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("source", Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source.as_str())))),
        ("trial", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.trial as u32)))),
        ("epoch", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.result.epoch as u32)))),
        ("return", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.ret)))),
        ("steps", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.result.steps as u32)))),
        ("transitions", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.result.transitions as u32)))),
        ("fit_loss", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.loss)))),
        ("seconds", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.seconds)))),
        ("fit_seconds", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.fit_seconds)))),
    ];
    crate::io::parquet::write_parquet(path, &RecordBatch::try_from_iter(cols)?, metadata)
}

/// `epochs.parquet`: [`epoch_stats`] as a table.
pub fn write_epochs(path: &Path, rows: &[CurveRow], cfg: &NfqConfig, metadata: &[(String, String)]) -> Result<()> {
    let stats = epoch_stats(rows, cfg)?;
    let flat: Vec<(&str, usize, &EpochStats)> =
        stats.iter().flat_map(|(s, v)| v.iter().enumerate().map(move |(e, x)| (s.as_str(), e, x))).collect();
    let f64s = |f: &dyn Fn(&EpochStats) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(flat.iter().map(|o| f(o.2))))
    };
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("source", Arc::new(StringArray::from_iter_values(flat.iter().map(|o| o.0)))),
        ("epoch", Arc::new(UInt32Array::from_iter_values(flat.iter().map(|o| o.1 as u32)))),
        ("trials", Arc::new(UInt32Array::from_iter_values(flat.iter().map(|o| o.2.trials as u32)))),
        ("mean", f64s(&|x| x.mean)),
        ("stderr", f64s(&|x| x.stderr)),
        ("min", f64s(&|x| x.min)),
        ("max", f64s(&|x| x.max)),
    ];
    crate::io::parquet::write_parquet(path, &RecordBatch::try_from_iter(cols)?, metadata)
}

/// `optimal.parquet`: one row (task, camera, return, method, budget, decisions, action_repeat,
/// horizon, the action indices as a comma-separated list).
pub fn write_optimal(
    path: &Path,
    task: Task,
    camera: &str,
    r: &Reference,
    repeat: usize,
    metadata: &[(String, String)],
) -> Result<()> {
    let one = |v: &str| -> ArrayRef { Arc::new(StringArray::from_iter_values([v])) };
    let count = |v: usize| -> ArrayRef { Arc::new(UInt32Array::from_iter_values([v as u32])) };
    let actions: Vec<String> = r.actions.iter().map(|a| a.to_string()).collect();
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("task", one(task.name())),
        ("camera", one(camera)),
        ("return", Arc::new(Float64Array::from_iter_values([r.ret]))),
        ("method", one(r.method())),
        ("budget", one(&r.budget())),
        ("decisions", count(r.actions.len())),
        ("action_repeat", count(repeat)),
        ("horizon", count(r.actions.len() * repeat)),
        ("actions", one(&actions.join(","))),
    ];
    crate::io::parquet::write_parquet(path, &RecordBatch::try_from_iter(cols)?, metadata)
}

/// Reads `curves.parquet` back (viz logs it; tests check it).
pub fn read_curves(path: &Path) -> Result<Vec<CurveRow>> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, UInt32Type};
    let ctx = || format!("{}: not a pve nfq curve table", path.display());
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).with_context(ctx)?.build()?;
    let mut rows = Vec::new();
    for b in reader {
        let b = b.with_context(ctx)?;
        let col = |n: &str| b.column_by_name(n).with_context(|| format!("{}: column '{n}' missing", ctx()));
        let u = |n: &str| -> Result<Vec<u32>> {
            Ok(col(n)?
                .as_primitive_opt::<UInt32Type>()
                .with_context(|| format!("{}: '{n}' is not uint32", ctx()))?
                .values()
                .to_vec())
        };
        let f = |n: &str| -> Result<Vec<f64>> {
            Ok(col(n)?
                .as_primitive_opt::<Float64Type>()
                .with_context(|| format!("{}: '{n}' is not float64", ctx()))?
                .values()
                .to_vec())
        };
        let source =
            col("source")?.as_string_opt::<i32>().with_context(|| format!("{}: 'source' is not a string", ctx()))?;
        let (trial, epoch, steps, transitions) = (u("trial")?, u("epoch")?, u("steps")?, u("transitions")?);
        let (ret, loss, seconds, fit_seconds) = (f("return")?, f("fit_loss")?, f("seconds")?, f("fit_seconds")?);
        for i in 0..b.num_rows() {
            rows.push(CurveRow {
                source: source.value(i).to_string(),
                trial: trial[i] as usize,
                result: EpochResult {
                    epoch: epoch[i] as usize,
                    ret: ret[i],
                    steps: steps[i] as usize,
                    transitions: transitions[i] as usize,
                    loss: loss[i],
                    seconds: seconds[i],
                    fit_seconds: fit_seconds[i],
                },
            });
        }
    }
    ensure!(!rows.is_empty(), "{}: no rows", path.display());
    Ok(rows)
}

/// The paper's learning-curve figure: mean, standard-error band and min-max band per source.
pub fn plot_curves(path: &Path, title: &str, rows: &[CurveRow], cfg: &NfqConfig, optimal: Option<f64>) -> Result<()> {
    let bands: Vec<crate::io::plot::Band> = epoch_stats(rows, cfg)?
        .into_iter()
        .map(|(s, v)| crate::io::plot::Band {
            name: s.replace('_', " "),
            x: (0..v.len()).map(|e| e as f64).collect(),
            mean: v.iter().map(|x| x.mean).collect(),
            inner: v.iter().map(|x| (x.mean - x.stderr, x.mean + x.stderr)).collect(),
            outer: v.iter().map(|x| (x.min, x.max)).collect(),
        })
        .collect();
    let levels: Vec<(&str, f64)> = optimal.map(|o| ("optimal (beam search)", o)).into_iter().collect();
    crate::io::plot::bands(path, title, "epoch", "greedy return", &bands, &levels)
}
