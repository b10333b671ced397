//! `pve report`: one table across the variants of a sweep. Polars scans every variant's
//! probe `metrics.parquet`, training `log.parquet` and NFQ `curves.parquet` (with the run's
//! `optimal.parquet`) lazily into one long table (setting, seeds, run, trial, task, camera,
//! encoder, metric, target, value, paper) and aggregates it per setting: mean, standard
//! error, median and range over the seeds (and NFQ's trials), and the ratio to the paper's
//! Table 1.
//!
//! A variant's *setting* is its non-seed settings (a key whose last part is `seed` is a
//! seed): the runs of one setting differ only in seeds, so their spread is the seed spread.
//! An NFQ trial is a seed too (trial t of a run starts from its seed + t). Two settings that
//! differ in one key are also compared pair by pair, on equal seeds and trials.
//!
//! Outputs: `report.parquet` (one row per setting, encoder, metric and target: n, mean,
//! stderr, median, min, max, paper, ratio), `pairs.parquet` (the paired comparisons), `report.md`
//! (Table 1 per task and setting with every encoder, training, NFQ, the pairs) and `ratios.png`
//! (the trained encoder's Table 1 ratios with standard-error bars).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use polars::prelude::*;
use serde::{Deserialize, Serialize};

use crate::io::frame::{floats, strings};
use crate::stage::{Ctx, PipelineFile, Stage, Summary, VariantInfo};

pub const SECTIONS: &[&str] = &["report"];
pub const TABLE: &str = "report.parquet";
pub const PAIRS: &str = "pairs.parquet";
pub const MARKDOWN: &str = "report.md";
pub const FIGURE: &str = "ratios.png";

/// The stages a report can read.
const READABLE: [&str; 3] = ["train", "probe", "nfq"];

/// The `[report]` section: with it, `pve run` runs the report after every variant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReportConfig {
    /// Which stages' outputs it reads: any of train (steps, time), probe (Table 1) and nfq
    /// (final greedy returns). Each must be in the pipeline; `pve run` runs them first.
    pub stages: Vec<String>,
}

impl Default for ReportConfig {
    fn default() -> Self {
        ReportConfig { stages: READABLE.iter().map(|s| s.to_string()).collect() }
    }
}

pub struct Report {
    pub cfg: ReportConfig,
}

pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    #[derive(Deserialize)]
    struct Sections {
        report: Option<ReportConfig>,
    }
    match file.sections::<Sections>()?.report {
        Some(cfg) => Ok(vec![Box::new(Report::new(cfg)?)]),
        None => Ok(Vec::new()),
    }
}

impl Report {
    pub fn new(cfg: ReportConfig) -> Result<Report> {
        ensure!(!cfg.stages.is_empty(), "report.stages is empty: expected some of {}", READABLE.join(", "));
        for s in &cfg.stages {
            ensure!(
                READABLE.contains(&s.as_str()),
                "report.stages: unknown stage '{s}', expected {}",
                READABLE.join(", ")
            );
        }
        Ok(Report { cfg })
    }
}

impl Stage for Report {
    fn name(&self) -> &str {
        "report"
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn gathers(&self) -> Vec<&str> {
        self.cfg.stages.iter().map(String::as_str).collect()
    }
    fn config(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("report config serialises")
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        report(ctx, &self.cfg, &ctx.out)
    }
}

/// Whether a dotted key is a seed.
fn is_seed(key: &str) -> bool {
    key.rsplit('.').next() == Some("seed")
}

/// `key=value,...` of the settings `keep` selects; "default" when none.
fn label_of(v: &VariantInfo, keep: impl Fn(&str) -> bool) -> String {
    let parts: Vec<String> = v.settings.iter().filter(|(k, _)| keep(k)).map(|(k, x)| format!("{k}={x}")).collect();
    if parts.is_empty() { "default".into() } else { parts.join(",") }
}

/// One gathered run: its directory, and the setting and seeds of the (first) variant using it.
struct Source<'a> {
    setting: String,
    seeds: String,
    run: &'a str,
    dir: &'a Path,
}

/// The runs of `stage`, once per setting (a run shared by variants of one setting counts once).
fn sources<'a>(ctx: &'a Ctx, stage: &str) -> Result<Vec<Source<'a>>> {
    let mut out: Vec<Source> = Vec::new();
    for v in &ctx.variants {
        let run = v.runs.get(stage).with_context(|| format!("variant {} has no {stage} stage", v.label))?;
        let setting = label_of(v, |k| !is_seed(k));
        if out.iter().any(|s| s.run == run.as_str() && s.setting == setting) {
            continue;
        }
        let dir = ctx.input(run)?;
        out.push(Source { setting, seeds: label_of(v, is_seed), run, dir });
    }
    Ok(out)
}

/// A lazy scan of one run's Parquet file, with the run's setting, seeds and id as columns.
fn scan(src: &Source, file: &str) -> Result<LazyFrame> {
    let path = src.dir.join(file);
    ensure!(path.is_file(), "{}: missing (run {} has not written it)", path.display(), src.run);
    Ok(crate::io::frame::scan(&path)?.with_columns([
        lit(src.setting.as_str()).alias("setting"),
        lit(src.seeds.as_str()).alias("seeds"),
        lit(src.run).alias("run"),
    ]))
}

/// The long table's columns, in order.
fn long_columns() -> Vec<Expr> {
    ["setting", "seeds", "run", "trial", "task", "camera", "encoder", "metric", "target", "value", "paper"]
        .iter()
        .map(|c| col(*c))
        .collect()
}

/// Every gathered run's figures as one long lazy table.
fn long_table(ctx: &Ctx, cfg: &ReportConfig) -> Result<LazyFrame> {
    let null_str = || lit(NULL).cast(DataType::String);
    let mut parts: Vec<LazyFrame> = Vec::new();
    for stage in &cfg.stages {
        for src in sources(ctx, stage)? {
            let lf = scan(&src, stage_file(stage))?;
            parts.push(match stage.as_str() {
                "probe" => lf
                    .filter(col("metric").neq(lit("gtc")))
                    .with_columns([
                        col("value").cast(DataType::Float64),
                        lit(0u32).cast(DataType::UInt32).alias("trial"),
                    ])
                    .select(long_columns()),
                "train" => {
                    let one = |metric: &str, value: Expr| {
                        lf.clone().select([
                            col("setting").first(),
                            col("seeds").first(),
                            col("run").first(),
                            lit(0u32).cast(DataType::UInt32).alias("trial"),
                            null_str().alias("task"),
                            null_str().alias("camera"),
                            lit("trained").alias("encoder"),
                            lit(metric).alias("metric"),
                            lit("all").alias("target"),
                            value.cast(DataType::Float64).alias("value"),
                            lit(NULL).cast(DataType::Float64).alias("paper"),
                        ])
                    };
                    concat(
                        [
                            // The log holds every 10th step and the last, numbered from 0.
                            one("train_steps", col("step").max() + lit(1u32)),
                            one("train_seconds", col("wall_s").max()),
                        ],
                        UnionArgs::default(),
                    )?
                }
                "nfq" => {
                    // Per trial, "final" as the NFQ summary reads it: the mean of its last
                    // epochs' greedy returns; and that as a fraction of the run's optimal reference.
                    let last = crate::stages::nfq::curves::FINAL_EPOCHS as i64;
                    let epoch = || col("epoch").cast(DataType::Int64);
                    let finals = lf
                        .filter(epoch().gt(epoch().max() - lit(last)))
                        .group_by_stable(["setting", "seeds", "run", "source", "trial"].map(col))
                        .agg([col("return").mean().alias("value")]);
                    let optimal = scan(&src, crate::stages::nfq::curves::OPTIMAL)?.collect()?;
                    let optimal = floats(&optimal, "return")?.first().copied().unwrap_or(f64::NAN);
                    let row = |metric: &str, value: Expr| {
                        finals.clone().select([
                            col("setting"),
                            col("seeds"),
                            col("run"),
                            col("trial").cast(DataType::UInt32),
                            null_str().alias("task"),
                            null_str().alias("camera"),
                            col("source").alias("encoder"),
                            lit(metric).alias("metric"),
                            lit("all").alias("target"),
                            value.alias("value"),
                            lit(NULL).cast(DataType::Float64).alias("paper"),
                        ])
                    };
                    concat(
                        [
                            row("nfq_final_return", col("value")),
                            row("nfq_final_of_optimal", col("value") / lit(optimal)),
                        ],
                        UnionArgs::default(),
                    )?
                }
                other => bail!("report: cannot read stage {other}"),
            });
        }
    }
    Ok(concat(parts, UnionArgs::default())?)
}

fn stage_file(stage: &str) -> &'static str {
    match stage {
        "probe" => crate::stages::probe::METRICS,
        "train" => crate::stages::train::LOG,
        _ => crate::stages::nfq::curves::CURVES,
    }
}

/// Per setting, encoder, metric and target: n, mean, stderr, min, max, paper, ratio.
///
/// A figure that does not depend on the seed that varies counts once: GTC and KNN-MSE repeat
/// for every probe seed of a training, the true-state probe and NFQ's true-state trials for
/// every training. Equal values of one setting, metric, target and trial are those repeats,
/// except a training's own figures: [`sources`] gathers each training once per setting, and
/// two trainings of equal length are two runs.
fn aggregate(long: LazyFrame) -> Result<DataFrame> {
    let keys = ["setting", "task", "camera", "encoder", "metric", "target"].map(col);
    let distinct: Vec<Expr> =
        ["setting", "task", "camera", "encoder", "metric", "target", "trial", "value", "training"].map(col).to_vec();
    let training = col("metric").eq(lit("train_steps")).or(col("metric").eq(lit("train_seconds")));
    Ok(long
        .with_column(when(training).then(col("run")).otherwise(lit(NULL).cast(DataType::String)).alias("training"))
        .unique_stable_generic(Some(distinct), UniqueKeepStrategy::First)
        .group_by_stable(keys)
        .agg([
            col("value").count().cast(DataType::Float64).alias("n"),
            col("value").mean().alias("mean"),
            col("value").median().alias("median"),
            col("value").std(1).alias("std"),
            col("value").min().alias("min"),
            col("value").max().alias("max"),
            col("paper").first().alias("paper"),
        ])
        .with_columns([
            (col("std") / col("n").sqrt()).alias("stderr"),
            (col("mean") / col("paper")).alias("ratio"),
            col("n").cast(DataType::UInt32),
        ])
        .select(
            [
                "setting", "task", "camera", "encoder", "metric", "target", "n", "mean", "stderr", "median", "min",
                "max", "paper", "ratio",
            ]
            .map(col),
        )
        .collect()?)
}

/// Pairs of settings to compare: those that differ in exactly one key, or the only two
/// settings there are (a zip changes several keys together): (keys, values in a, values in
/// b, the settings both share, a, b).
fn comparable(variants: &[VariantInfo]) -> Vec<(String, String, String, String, String, String)> {
    let mut settings: Vec<(String, BTreeMap<&str, &str>)> = Vec::new();
    for v in variants {
        let label = label_of(v, |k| !is_seed(k));
        if !settings.iter().any(|(l, _)| *l == label) {
            let map = v.settings.iter().filter(|(k, _)| !is_seed(k)).map(|(k, x)| (k.as_str(), x.as_str())).collect();
            settings.push((label, map));
        }
    }
    let mut out = Vec::new();
    for (j, (lb, b)) in settings.iter().enumerate() {
        for (la, a) in &settings[j + 1..] {
            let diff: Vec<&str> = a.keys().filter(|k| a.get(*k) != b.get(*k)).copied().collect();
            if a.len() == b.len() && !diff.is_empty() && (diff.len() == 1 || settings.len() == 2) {
                let values = |m: &BTreeMap<&str, &str>| diff.iter().map(|k| m[k]).collect::<Vec<_>>().join(",");
                let shared: Vec<String> =
                    a.iter().filter(|(k, _)| !diff.contains(k)).map(|(k, v)| format!("{k}={v}")).collect();
                out.push((diff.join(","), values(a), values(b), shared.join(","), la.clone(), lb.clone()));
            }
        }
    }
    out
}

/// For each comparable pair of settings, per metric and target of the trained encoder (and
/// NFQ sources): the runs paired on equal seeds, the mean ratio a / b, the ratio of the means
/// (finite where some b is 0, as an NFQ return can be) and how often a is lower.
fn paired(long: &LazyFrame, variants: &[VariantInfo]) -> Result<DataFrame> {
    let mut parts = Vec::new();
    for (key, va, vb, within, a, b) in comparable(variants) {
        let side = |setting: &str, name: &str| {
            long.clone().filter(col("setting").eq(lit(setting)).and(col("encoder").eq(lit("random")).not())).select([
                col("seeds"),
                col("trial"),
                col("encoder"),
                col("metric"),
                col("target"),
                col("run").alias(format!("run_{name}")),
                col("value").alias(name),
            ])
        };
        // In the order of a's rows, so that the table follows the targets' order.
        let args = JoinArgs { maintain_order: MaintainOrderJoin::Left, ..JoinArgs::new(JoinType::Inner) };
        let on = ["seeds", "trial", "encoder", "metric", "target"].map(col);
        parts.push(
            side(&a, "a")
                .join(side(&b, "b"), on.clone(), on, args)
                // A run both settings share (a training under two probe settings) is no pair, nor
                // are equal figures (the true-state probe, whatever the training weights).
                .filter(col("run_a").neq(col("run_b")).and(col("a").neq(col("b"))))
                .with_columns([
                    (col("a") / col("b")).alias("ratio"),
                    col("a").lt(col("b")).cast(DataType::UInt32).alias("a_lower"),
                ])
                .group_by_stable(["encoder", "metric", "target"].map(col))
                .agg([
                    col("ratio").count().cast(DataType::UInt32).alias("pairs"),
                    col("ratio").mean().alias("mean_ratio"),
                    (col("a").mean() / col("b").mean()).alias("ratio_of_means"),
                    col("a_lower").sum().alias("a_lower"),
                ])
                .with_columns([
                    lit(key.as_str()).alias("key"),
                    lit(va.as_str()).alias("a"),
                    lit(vb.as_str()).alias("b"),
                    lit(within.as_str()).alias("within"),
                ])
                .select(
                    [
                        "key",
                        "a",
                        "b",
                        "within",
                        "encoder",
                        "metric",
                        "target",
                        "pairs",
                        "mean_ratio",
                        "ratio_of_means",
                        "a_lower",
                    ]
                    .map(col),
                ),
        );
    }
    if parts.is_empty() {
        return Ok(DataFrame::empty());
    }
    Ok(concat(parts, UnionArgs::default())?.collect()?)
}

fn report(ctx: &Ctx, cfg: &ReportConfig, out: &Path) -> Result<Summary> {
    ensure!(!ctx.variants.is_empty(), "report: the pipeline has no variants");
    let long = long_table(ctx, cfg)?;
    let table = aggregate(long.clone()).context("report: aggregating the runs")?;
    let pairs = paired(&long, &ctx.variants).context("report: pairing the settings")?;
    let provenance = serde_json::json!({
        "report": cfg,
        "variants": ctx.variants.iter().map(|v| &v.label).collect::<Vec<_>>(),
        "versions": crate::versions(),
    })
    .to_string();
    crate::io::frame::write(&out.join(TABLE), &table, &[("pve".into(), provenance.clone())])?;
    crate::io::frame::write(&out.join(PAIRS), &pairs, &[("pve".into(), provenance)])?;
    let text = markdown(ctx, &table, &pairs)?;
    crate::io::atomic::write_bytes(&out.join(MARKDOWN), &text)?;
    let drawn = figure(&out.join(FIGURE), &ctx.experiment, &table)?;
    let settings = strings(&table, "setting")?.into_iter().collect::<std::collections::BTreeSet<_>>().len();
    let line = format!(
        "{} variants, {settings} settings, {} rows, {} paired comparisons{}",
        ctx.variants.len(),
        table.height(),
        pairs.height(),
        if drawn { "" } else { " (no Table 1 figure: no target with a paper figure)" }
    );
    Ok(Summary { line, report: Some(text) })
}

/// Four significant digits, plain.
fn sig(v: f64) -> String {
    if !v.is_finite() {
        return "—".into();
    }
    if v == 0.0 {
        return "0".into();
    }
    let decimals = (3 - v.abs().log10().floor() as i32).clamp(0, 10) as usize;
    let text = format!("{v:.decimals$}");
    if text.contains('.') { text.trim_end_matches('0').trim_end_matches('.').to_string() } else { text }
}

struct Rows {
    setting: Vec<String>,
    task: Vec<String>,
    camera: Vec<String>,
    encoder: Vec<String>,
    metric: Vec<String>,
    target: Vec<String>,
    n: Vec<f64>,
    mean: Vec<f64>,
    stderr: Vec<f64>,
    median: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    paper: Vec<f64>,
    ratio: Vec<f64>,
}

impl Rows {
    fn of(df: &DataFrame) -> Result<Rows> {
        Ok(Rows {
            setting: strings(df, "setting")?,
            task: strings(df, "task")?,
            camera: strings(df, "camera")?,
            encoder: strings(df, "encoder")?,
            metric: strings(df, "metric")?,
            target: strings(df, "target")?,
            n: floats(df, "n")?,
            mean: floats(df, "mean")?,
            stderr: floats(df, "stderr")?,
            median: floats(df, "median")?,
            min: floats(df, "min")?,
            max: floats(df, "max")?,
            paper: floats(df, "paper")?,
            ratio: floats(df, "ratio")?,
        })
    }
    /// `mean ± stderr (min-max)`, or the value alone for one run.
    fn cell(&self, i: usize) -> String {
        // One run, or runs that all gave the same figure (GTC does not depend on the probe seed).
        if self.n[i] < 2.0 || self.min[i] == self.max[i] {
            return sig(self.mean[i]);
        }
        format!("{} ± {} ({}-{})", sig(self.mean[i]), sig(self.stderr[i]), sig(self.min[i]), sig(self.max[i]))
    }
    /// The row of one task and camera's figure.
    fn find_task(
        &self,
        (task, camera): (&str, &str),
        setting: &str,
        encoder: &str,
        metric: &str,
        target: &str,
    ) -> Option<usize> {
        (0..self.setting.len()).find(|&i| {
            self.task[i] == task
                && self.camera[i] == camera
                && self.setting[i] == setting
                && self.encoder[i] == encoder
                && self.metric[i] == metric
                && self.target[i] == target
        })
    }

    fn find(&self, setting: &str, encoder: &str, metric: &str, target: &str) -> Option<usize> {
        (0..self.setting.len()).find(|&i| {
            self.setting[i] == setting
                && self.encoder[i] == encoder
                && self.metric[i] == metric
                && self.target[i] == target
        })
    }
}

/// Distinct values in first-seen order.
fn distinct(values: &[String]) -> Vec<&str> {
    let mut out: Vec<&str> = Vec::new();
    for v in values {
        if !out.contains(&v.as_str()) {
            out.push(v);
        }
    }
    out
}

/// One setting's Table 1 with every encoder beside the trained one (Table 1's layout with
/// the paper's baselines), and the trained encoder's error over the two-frame floor's.
fn every_encoder(s: &mut String, r: &Rows, setting: &str, task: &str, camera: &str, targets: &[String]) {
    let find = |enc: &str, t: &str| r.find_task((task, camera), setting, enc, "test_mse", t);
    let floor = targets.iter().any(|t| find("two_frames", t).is_some());
    let encoders = [("trained", "trained"), ("random", "untrained"), ("true_state", "true state")]
        .into_iter()
        .chain(floor.then_some(("two_frames", "two true frames")))
        .collect::<Vec<_>>();
    let _ = writeln!(s, "### {task} ({camera}), {setting}: test MSE per encoder\n");
    let head: String = encoders.iter().map(|(_, label)| format!(" {label} |")).collect();
    let (ratio_head, ratio_rule) = if floor { (" trained / two frames |", " --- |") } else { ("", "") };
    let _ = writeln!(
        s,
        "| target |{head} paper |{ratio_head}\n| --- |{} --- |{ratio_rule}",
        " --- |".repeat(encoders.len())
    );
    for t in targets {
        let cells: String = encoders
            .iter()
            .map(|(enc, _)| find(enc, t).map_or(" — |".to_string(), |i| format!(" {} |", r.cell(i))))
            .collect();
        let paper = find("trained", t).map_or(f64::NAN, |i| r.paper[i]);
        let over_floor = match (floor, find("trained", t), find("two_frames", t)) {
            (false, ..) => String::new(),
            (true, Some(i), Some(j)) if (r.mean[i] / r.mean[j]).is_finite() => {
                format!(" {:.2} |", r.mean[i] / r.mean[j])
            }
            (true, ..) => " — |".to_string(),
        };
        let _ = writeln!(s, "| {t} |{cells} {} |{over_floor}", sig(paper));
    }
    s.push('\n');
}

fn markdown(ctx: &Ctx, table: &DataFrame, pairs: &DataFrame) -> Result<String> {
    let r = Rows::of(table)?;
    let settings = distinct(&r.setting);
    let mut s = format!("# Report: {}\n\n", ctx.experiment);
    let seed_keys: Vec<&str> = {
        let mut keys: Vec<&str> = Vec::new();
        for v in &ctx.variants {
            for (k, _) in v.settings.iter().filter(|(k, _)| is_seed(k)) {
                if !keys.contains(&k.as_str()) {
                    keys.push(k);
                }
            }
        }
        keys
    };
    let over =
        if seed_keys.is_empty() { "one run each".to_string() } else { format!("over {}", seed_keys.join(" x ")) };
    let _ = writeln!(
        s,
        "{} variants in {} settings, {over}. Each cell: mean ± standard error (min-max) over the \
         setting's runs; probe figures are test MSE in normalised units (Table 1), ratio = mean / \
         the paper's figure.\n",
        ctx.variants.len(),
        settings.len()
    );
    // Table 1 per task and camera, trained encoder.
    let probe_rows: Vec<usize> = (0..r.metric.len()).filter(|&i| r.metric[i] == "test_mse").collect();
    let mut tasks: Vec<(String, String)> = Vec::new();
    for &i in &probe_rows {
        let tc = (r.task[i].clone(), r.camera[i].clone());
        if !tasks.contains(&tc) {
            tasks.push(tc);
        }
    }
    for (task, camera) in &tasks {
        let _ = writeln!(s, "## {task} ({camera}): test MSE of the trained encoder\n");
        let mut head = "| target |".to_string();
        let mut rule = "| --- |".to_string();
        for st in &settings {
            head += &format!(" {st} |");
            rule += " --- |";
        }
        head += " paper |";
        rule += " --- |";
        for st in &settings {
            head += &format!(" ratio {st} |");
            rule += " --- |";
        }
        let _ = writeln!(s, "{head}\n{rule}");
        let of_task: Vec<String> = probe_rows
            .iter()
            .filter(|&&i| r.task[i] == *task && r.camera[i] == *camera)
            .map(|&i| r.target[i].clone())
            .collect();
        let targets: Vec<String> = distinct(&of_task).into_iter().map(String::from).collect();
        for t in &targets {
            let mut line = format!("| {t} |");
            let mut ratios = String::new();
            let mut paper = f64::NAN;
            for st in &settings {
                match r.find_task((task, camera), st, "trained", "test_mse", t) {
                    Some(i) => {
                        line += &format!(" {} |", r.cell(i));
                        ratios += &format!(
                            " {} |",
                            if r.ratio[i].is_finite() { format!("{:.2}", r.ratio[i]) } else { "—".into() }
                        );
                        paper = r.paper[i];
                    }
                    None => {
                        line += " |";
                        ratios += " |";
                    }
                }
            }
            let _ = writeln!(s, "{line} {} |{ratios}", sig(paper));
        }
        // The other encoders and the whole-state metrics, one row per setting.
        let _ = writeln!(
            s,
            "\n| setting | untrained (random) mean MSE | true-state mean MSE | GTC (trained) | KNN-MSE (trained) |\n| --- | --- | --- | --- | --- |"
        );
        for st in &settings {
            let mean_of = |enc: &str| {
                let v: Vec<f64> = probe_rows
                    .iter()
                    .filter(|&&i| {
                        r.setting[i] == *st && r.encoder[i] == enc && r.task[i] == *task && r.camera[i] == *camera
                    })
                    .map(|&i| r.mean[i])
                    .collect();
                if v.is_empty() { "—".to_string() } else { sig(v.iter().sum::<f64>() / v.len() as f64) }
            };
            let whole = |metric: &str| {
                r.find_task((task, camera), st, "trained", metric, "all").map_or("—".to_string(), |i| r.cell(i))
            };
            let _ = writeln!(
                s,
                "| {st} | {} | {} | {} | {} |",
                mean_of("random"),
                mean_of("true_state"),
                whole("gtc_mean"),
                whole("knn_mse")
            );
        }
        s.push('\n');
        for st in &settings {
            every_encoder(&mut s, &r, st, task, camera, &targets);
        }
    }
    // Training.
    if r.metric.iter().any(|m| m == "train_steps") {
        let _ = writeln!(s, "## Training\n\n| setting | runs | steps | wall time (s) |\n| --- | --- | --- | --- |");
        for st in &settings {
            if let (Some(i), Some(j)) =
                (r.find(st, "trained", "train_steps", "all"), r.find(st, "trained", "train_seconds", "all"))
            {
                let _ = writeln!(s, "| {st} | {} | {} | {} |", r.n[i], r.cell(i), r.cell(j));
            }
        }
        s.push('\n');
    }
    // NFQ.
    let nfq: Vec<usize> = (0..r.metric.len()).filter(|&i| r.metric[i] == "nfq_final_return").collect();
    if !nfq.is_empty() {
        let _ = writeln!(
            s,
            "## NFQ: final greedy return\n\nPer trial the mean of its last {} epochs' greedy returns, over every trial of the setting's runs; of optimal: that over the run's optimal reference.\n\n| setting | source | trials | final return | median | of optimal (mean, median) |\n| --- | --- | --- | --- | --- | --- |",
            crate::stages::nfq::curves::FINAL_EPOCHS
        );
        for &i in &nfq {
            let of = r
                .find(&r.setting[i], &r.encoder[i], "nfq_final_of_optimal", "all")
                .map_or("—".to_string(), |j| format!("{:.0}%, {:.0}%", 100.0 * r.mean[j], 100.0 * r.median[j]));
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {of} |",
                r.setting[i],
                r.encoder[i],
                r.n[i],
                r.cell(i),
                sig(r.median[i])
            );
        }
        s.push('\n');
    }
    // Paired comparisons.
    if pairs.height() > 0 {
        let (key, a, b) = (strings(pairs, "key")?, strings(pairs, "a")?, strings(pairs, "b")?);
        let (enc, metric, target) = (strings(pairs, "encoder")?, strings(pairs, "metric")?, strings(pairs, "target")?);
        let (n, ratio, lower) = (floats(pairs, "pairs")?, floats(pairs, "mean_ratio")?, floats(pairs, "a_lower")?);
        let of_means = floats(pairs, "ratio_of_means")?;
        let show = |v: f64| if v.is_finite() { format!("{v:.3}") } else { "—".into() };
        let _ = writeln!(
            s,
            "## Paired comparisons\n\nSettings that differ in one key (or the only two settings), runs paired \
             on equal seeds (shared runs and equal figures left out): the mean of a / b over the pairs (— where \
             some b is 0), the mean of a over the mean of b, and in how many pairs a is lower.\n\n| key: a vs b \
             (where both hold) | encoder | metric | target | pairs | mean a / b | mean a / mean b | a lower |\n| --- \
             | --- | --- | --- | --- | --- | --- | --- |"
        );
        let within = strings(pairs, "within")?;
        for i in 0..pairs.height() {
            let at = if within[i].is_empty() { String::new() } else { format!(" ({})", within[i]) };
            let _ = writeln!(
                s,
                "| {}: {} vs {}{at} | {} | {} | {} | {} | {} | {} | {} of {} |",
                key[i],
                a[i],
                b[i],
                enc[i],
                metric[i],
                target[i],
                n[i],
                show(ratio[i]),
                show(of_means[i]),
                lower[i],
                n[i]
            );
        }
        s.push('\n');
    }
    Ok(s)
}

/// `ratios.png`: per target with a paper figure, each setting's ratio (mean / paper) with
/// standard-error bars; false when no target has a paper figure.
fn figure(path: &Path, experiment: &str, table: &DataFrame) -> Result<bool> {
    let r = Rows::of(table)?;
    let rows: Vec<usize> = (0..r.metric.len())
        .filter(|&i| r.metric[i] == "test_mse" && r.encoder[i] == "trained" && r.paper[i].is_finite())
        .collect();
    if rows.is_empty() {
        return Ok(false);
    }
    let categories: Vec<String> =
        distinct(&rows.iter().map(|&i| format!("{} {}", r.task[i], r.target[i])).collect::<Vec<_>>())
            .into_iter()
            .map(String::from)
            .collect();
    let series: Vec<crate::io::plot::Bars> = distinct(&rows.iter().map(|&i| r.setting[i].clone()).collect::<Vec<_>>())
        .into_iter()
        .map(|st| crate::io::plot::Bars {
            name: st.to_string(),
            points: rows
                .iter()
                .filter(|&&i| r.setting[i] == st)
                .map(|&i| {
                    let c =
                        categories.iter().position(|c| *c == format!("{} {}", r.task[i], r.target[i])).expect("listed");
                    let e = if r.stderr[i].is_finite() { r.stderr[i] / r.paper[i] } else { 0.0 };
                    (c, r.ratio[i], e)
                })
                .collect(),
        })
        .collect();
    crate::io::plot::error_bars(
        path,
        &format!("{experiment}: test MSE / paper (Table 1)"),
        &categories,
        "ratio to the paper",
        &series,
        1.0,
    )?;
    Ok(true)
}
