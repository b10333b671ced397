//! `pve probe`: how much true position and velocity information the states hold (paper,
//! "Regression to True Positions and Velocities", Table 1), plus the two metrics state-
//! representation toolkits report: ground-truth correlation (GTC) and KNN-MSE.
//!
//! Beside the trained and untrained encoders it probes references made of true states: the
//! true state itself (near zero: the regressor's own error) and, with `two_frames` on a
//! built-in task, a PVE state of true positions ("two_frames"): the positions at t and their
//! change since t-1, as a PVE's velocity is its positions' change. A velocity state is made
//! of two frames, so the same regressor on two true frames measures the floor any such state
//! meets: what the last control step's random action did between the frames is in neither.
//! (Given the positions at t and t-1 as they are, the regressor does worse: it must learn
//! the difference, of angles through their cos and sin, itself.)
//!
//! The regressor is the paper's: fully connected, 3 hidden layers of 256 ReLU units, Adam,
//! MSE on targets normalised with training-split statistics, trained on the training split
//! and tested on the separately collected test split. The paper trains "for 200 steps": by
//! default read as 200 epochs (passes over the training split) in mini-batches; `steps`
//! (> 0) reads it literally, as that many Adam steps. The probe config (`steps` only when set)
//! is recorded with the metrics.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use polars::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::data::task::{Task, TaskInfo};
use crate::model::adam::MlpAdam;
use crate::model::mlp::{Activation, Mlp};
use crate::stage::{Ctx, PipelineFile, Stage, Summary};
use crate::stages::encode;

/// The metrics table probe writes.
pub const METRICS: &str = "metrics.parquet";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProbeConfig {
    pub seed: u64,
    pub hidden: usize,
    pub layers: usize,
    pub epochs: usize,
    /// Train for this many Adam steps (mini-batches) instead of `epochs` passes; 0 (the
    /// default) trains for `epochs`. A number either way, so a sweep can compare the readings.
    #[serde(skip_serializing_if = "is_zero")]
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// k of KNN-MSE.
    pub knn_k: usize,
    /// Also probe the two-frame floor (built-in tasks): one more regressor, on true positions,
    /// so off unless asked for.
    #[serde(skip_serializing_if = "is_false")]
    pub two_frames: bool,
}

fn is_false(b: &bool) -> bool {
    !b
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl ProbeConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(self.hidden >= 1 && self.layers >= 1, "probe.hidden and probe.layers must be at least 1");
        ensure!(self.epochs >= 1 && self.batch_size >= 1, "probe.epochs and probe.batch_size must be at least 1");
        ensure!(self.learning_rate > 0.0 && self.learning_rate.is_finite(), "probe.learning_rate must be positive");
        ensure!(self.knn_k >= 1, "probe.knn_k must be at least 1");
        Ok(())
    }
}

impl Default for ProbeConfig {
    fn default() -> Self {
        ProbeConfig {
            seed: 0,
            hidden: 256,
            layers: 3,
            epochs: 200,
            steps: 0,
            batch_size: 256,
            learning_rate: 1e-3,
            knn_k: 5,
            two_frames: false,
        }
    }
}

/// Standardisation with a training split's statistics: per column (x - mean) / std, the std
/// floored so a constant column does not divide by zero.
struct Standardise {
    names: Vec<String>,
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Standardise {
    fn fit(df: &DataFrame) -> Result<Standardise> {
        let (mean, std) = crate::stats::column_mean_std(df)?;
        let names = df.get_column_names().iter().map(|n| n.to_string()).collect();
        Ok(Standardise { names, mean, std: std.into_iter().map(|s| s.max(1e-8)).collect() })
    }

    /// `df` standardised, row-major.
    fn apply(&self, df: &DataFrame) -> Result<Vec<f64>> {
        let exprs: Vec<Expr> = (0..self.names.len())
            .map(|c| {
                let n = self.names[c].as_str();
                ((col(n).cast(DataType::Float64) - lit(self.mean[c])) / lit(self.std[c])).alias(n)
            })
            .collect();
        crate::io::frame::row_major(&df.clone().lazy().select(exprs).collect()?)
    }
}

/// An MLP regressor trained with Adam on MSE; returns test predictions (n_test x d_out).
/// Single-threaded (see [`crate::model::mlp`]), so the probe fits its representations side by side.
pub fn regress(
    cfg: &ProbeConfig,
    x_train: &[f64],
    y_train: &[f64],
    x_test: &[f64],
    d_in: usize,
    d_out: usize,
) -> Result<Vec<f64>> {
    let n = x_train.len() / d_in;
    ensure!(n >= 2, "probe needs at least 2 training samples");
    ensure!(!x_test.is_empty(), "probe needs at least 1 test sample");
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let sizes: Vec<usize> = [d_in].into_iter().chain((0..cfg.layers).map(|_| cfg.hidden)).chain([d_out]).collect();
    let mut net = Mlp::new(&sizes, Activation::Relu, &mut rng);
    let mut adam = MlpAdam::new(&net, cfg.learning_rate);
    let to_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (x_train, y_train) = (to_f32(x_train), to_f32(y_train));
    let mut order: Vec<usize> = (0..n).collect();
    let bs = cfg.batch_size.min(n).max(1);
    let (mut xb, mut yb) = (Vec::with_capacity(bs * d_in), Vec::with_capacity(bs * d_out));
    // `steps` > 0: epochs until that many mini-batches, the last one cut short.
    let (epochs, mut steps_left) = match cfg.steps {
        0 => (cfg.epochs, usize::MAX),
        s => (s.div_ceil(n.div_ceil(bs)), s),
    };
    let mut scratch = crate::model::mlp::Scratch::default();
    for epoch in 0..epochs {
        for i in (1..n).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        for chunk in order.chunks(bs) {
            if steps_left == 0 {
                break;
            }
            steps_left -= 1;
            xb.clear();
            yb.clear();
            for &r in chunk {
                xb.extend_from_slice(&x_train[r * d_in..(r + 1) * d_in]);
                yb.extend_from_slice(&y_train[r * d_out..(r + 1) * d_out]);
            }
            let (loss, grads) = net.mse_gradient(&mut scratch, &xb, &yb, chunk.len());
            ensure!(loss.is_finite(), "probe regressor: the training loss became {loss} in epoch {epoch}");
            adam.step(&mut net, grads);
        }
    }
    let pred = net.forward(&to_f32(x_test), x_test.len() / d_in);
    Ok(pred.into_iter().map(f64::from).collect())
}

/// Per target: mean squared error of predictions (both n x d).
pub fn mse(pred: &[f64], y: &[f64], d: usize) -> Vec<f64> {
    let n = y.len() / d;
    (0..d).map(|c| (0..n).map(|r| (pred[r * d + c] - y[r * d + c]).powi(2)).sum::<f64>() / n as f64).collect()
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa == 0.0 || sbb == 0.0 { 0.0 } else { sab / (saa * sbb).sqrt() }
}

/// Ground-truth correlation: per true dimension, the largest |Pearson r| with any learned
/// dimension. `s` is n x ds learned states, `y` n x dy true states.
pub fn gtc(s: &[f64], ds: usize, y: &[f64], dy: usize) -> Vec<f64> {
    let col = |m: &[f64], d: usize, c: usize| m.chunks(d).map(|r| r[c]).collect::<Vec<_>>();
    (0..dy).map(|j| (0..ds).map(|i| pearson(&col(s, ds, i), &col(y, dy, j)).abs()).fold(0.0, f64::max)).collect()
}

/// KNN-MSE: the mean, over samples, of the squared distance in true state `y` between a
/// sample and each of its `k` nearest neighbours (Euclidean, in learned state `s`), the
/// sample itself excluded. [`probe_states`] passes states and true states normalised with
/// training-split statistics, so the alpha-scaled velocity dimensions do not dominate.
pub fn knn_mse(s: &[f64], ds: usize, y: &[f64], dy: usize, k: usize) -> Result<f64> {
    let n = s.len() / ds;
    let k = k.min(n.saturating_sub(1));
    if k == 0 {
        return Ok(f64::NAN);
    }
    let neighbours = nearest(s, ds, k)?;
    let mut total = 0.0;
    for (i, near) in neighbours.chunks(k).enumerate() {
        for &j in near {
            total += (0..dy).map(|c| (y[i * dy + c] - y[j * dy + c]).powi(2)).sum::<f64>() / k as f64;
        }
    }
    Ok(total / n as f64)
}

/// The `k` nearest neighbours of every row of `s` (n x ds), itself excluded, through a k-d
/// tree (kiddo's dimension is a compile-time constant, hence the dispatch).
fn nearest(s: &[f64], ds: usize, k: usize) -> Result<Vec<usize>> {
    fn within<const D: usize>(s: &[f64], k: usize) -> Vec<usize> {
        use kiddo::{ImmutableKdTree, SquaredEuclidean};
        let points: Vec<[f64; D]> = s.chunks_exact(D).map(|c| c.try_into().expect("D columns")).collect();
        let tree: ImmutableKdTree<f64, D> = ImmutableKdTree::new_from_slice(&points).expect("points to index");
        let wanted = std::num::NonZero::new(k + 1).expect("k + 1 > 0");
        let mut out = Vec::with_capacity(points.len() * k);
        for (i, p) in points.iter().enumerate() {
            let found = tree.query(p).nearest_n::<SquaredEuclidean<f64>>(wanted).execute();
            out.extend(found.into_iter().map(|r| r.item as usize).filter(|&j| j != i).take(k));
        }
        out
    }
    macro_rules! dispatch {
        ($($d:literal)*) => {
            match ds {
                $($d => Ok(within::<$d>(s, k)),)*
                _ => bail!("KNN-MSE: states of {ds} dimensions; the k-d tree takes 1 to 32"),
            }
        };
    }
    dispatch!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23 24 25 26 27 28 29 30 31 32)
}

/// One split of one representation: a row per frame, its states and its true targets.
#[derive(Clone, Debug)]
pub struct Split {
    pub states: DataFrame,
    pub targets: DataFrame,
}

impl Split {
    /// The rows the probe uses from an encode table, read by column name: every frame with a
    /// velocity (all but an episode's first), its states [p; v] and the task's targets.
    pub fn read(path: &Path, targets: &[String]) -> Result<Split> {
        let mut lf = crate::io::frame::scan(path)?;
        let names = crate::io::frame::column_names(&mut lf)?;
        let k = encode::state_dim(path, &names)?;
        for t in targets.iter().chain(["step".to_string()].iter()) {
            ensure!(names.contains(t), "{}: column '{t}' missing (the task's targets are {targets:?})", path.display());
        }
        let states: Vec<String> = ["p", "v"].iter().flat_map(|x| (0..k).map(move |d| format!("{x}_{d}"))).collect();
        let df = lf
            .filter(col("step").gt(lit(0u32)))
            .select(states.iter().chain(targets).map(|c| col(c.as_str())).collect::<Vec<_>>())
            .collect()
            .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        for c in df.columns() {
            ensure!(
                c.dtype().is_float() && c.null_count() == 0,
                "{}: column '{}' has type {} with {} nulls, expected floats without nulls after an episode's first step",
                path.display(),
                c.name(),
                c.dtype(),
                c.null_count()
            );
        }
        Ok(Split { states: df.select(states)?, targets: df.select(targets.iter().map(String::as_str))? })
    }

    /// The two-frame floor's rows: the same rows as [`Split::read`], the representation the
    /// true positions (the task's first `positions` targets) at t and their change since t-1.
    pub fn two_frames(path: &Path, targets: &[String], positions: usize) -> Result<Split> {
        let (df, states) = crate::data::two_frames::table(path, targets, positions)?;
        Ok(Split { states: df.select(states)?, targets: df.select(targets.iter().map(String::as_str))? })
    }

    /// A split from row-major matrices: n x `ds` states and n x `dy` targets.
    pub fn from_row_major(states: &[f64], ds: usize, targets: &[f64], dy: usize) -> Result<Split> {
        let names = |x: &str, d: usize| (0..d).map(|i| format!("{x}_{i}")).collect::<Vec<_>>();
        Ok(Split {
            states: crate::io::frame::from_row_major(states, &names("s", ds))?,
            targets: crate::io::frame::from_row_major(targets, &names("y", dy))?,
        })
    }
}

/// One probed representation's results.
#[derive(Clone, Debug)]
pub struct ProbeResult {
    pub encoder: String,
    pub mse: Vec<f64>,
    pub gtc: Vec<f64>,
    pub knn_mse: f64,
}

/// Probes one representation: regression test MSE, GTC and KNN-MSE on the test split. States
/// and targets are standardised with the training split's statistics.
pub fn probe_states(cfg: &ProbeConfig, name: &str, train: &Split, test: &Split) -> Result<ProbeResult> {
    let (ds, dy) = (train.states.width(), train.targets.width());
    ensure!(
        test.states.width() == ds && test.targets.width() == dy,
        "probe {name}: the test split has {} states and {} targets, the training split {ds} and {dy}",
        test.states.width(),
        test.targets.width()
    );
    let (sx, sy) = (Standardise::fit(&train.states)?, Standardise::fit(&train.targets)?);
    let (xn_tr, xn_te) = (sx.apply(&train.states)?, sx.apply(&test.states)?);
    let (yn_tr, yn_te) = (sy.apply(&train.targets)?, sy.apply(&test.targets)?);
    let pred = regress(cfg, &xn_tr, &yn_tr, &xn_te, ds, dy)?;
    let (s_te, y_te) = (crate::io::frame::row_major(&test.states)?, crate::io::frame::row_major(&test.targets)?);
    Ok(ProbeResult {
        encoder: name.into(),
        mse: mse(&pred, &yn_te, dy),
        gtc: gtc(&s_te, ds, &y_te, dy),
        knn_mse: knn_mse(&xn_te, ds, &yn_te, dy, cfg.knn_k)?,
    })
}

/// The paper's Table 1 test MSE for a target, as a reference figure in reports.
pub fn paper_mse(task: Task, camera: &str, target: &str) -> Option<f64> {
    let v = match (task, camera, target) {
        (Task::Pendulum, _, "cos_theta") => 0.0003,
        (Task::Pendulum, _, "sin_theta") => 0.0002,
        (Task::Pendulum, _, "theta_dot") => 0.0003,
        (Task::Cartpole, "moving", t) => match t {
            "x" => 0.0007,
            "cos_theta" => 0.0013,
            "sin_theta" => 0.0012,
            "x_dot" => 0.0069,
            "theta_dot" => 0.0110,
            _ => return None,
        },
        (Task::Cartpole, "static", t) => match t {
            "x" => 0.0015,
            "cos_theta" => 0.0021,
            "sin_theta" => 0.0033,
            "x_dot" => 0.0198,
            "theta_dot" => 0.0264,
            _ => return None,
        },
        (Task::BallInCup, _, t) => match t {
            "cup_x" => 0.0622,
            "cup_z" => 0.0645,
            "ball_x" => 0.0187,
            "ball_z" => 0.0294,
            "cup_x_dot" => 0.6654,
            "cup_z_dot" => 0.6372,
            "ball_x_dot" => 0.1535,
            "ball_z_dot" => 0.2359,
            _ => return None,
        },
        _ => return None,
    };
    Some(v)
}

pub struct ProbeReport {
    pub results: Vec<ProbeResult>,
    pub targets: Vec<String>,
    pub markdown: String,
}

/// `pve probe`: reads `encode/` tables, writes `metrics.parquet` and `report.md` into `out`.
pub fn probe(encode_dir: &Path, out: &Path, cfg: &ProbeConfig) -> Result<ProbeReport> {
    cfg.validate()?;
    let meta = encode::read_metadata(&encode_dir.join("trained_train.parquet"))?;
    // All four tables must come from one encode run (one model).
    for name in encode::ENCODERS {
        for split in encode::SPLITS {
            let path = encode_dir.join(format!("{name}_{split}.parquet"));
            let m = encode::read_metadata(&path)?;
            ensure!(
                m["model_sha256"] == meta["model_sha256"] && m["task"] == meta["task"],
                "{} was encoded with another model than trained_train.parquet: rerun encode",
                path.display()
            );
        }
    }
    let task = encode::task_of(&meta)?;
    let camera = meta["camera"].as_str().unwrap_or_default().to_string();
    let targets = task.targets.clone();
    // Per representation: (name, training split, test split).
    let mut inputs = Vec::new();
    for name in encode::ENCODERS {
        let split = |s: &str| Split::read(&encode_dir.join(format!("{name}_{s}.parquet")), &targets);
        inputs.push((name.to_string(), split("train")?, split("test")?));
    }
    // The sanity row: the true state itself as the representation (should be near zero).
    let (_, tr, te) = inputs.first().context("no encoded tables")?;
    let truth = |s: &Split| Split { states: s.targets.clone(), targets: s.targets.clone() };
    let (tr, te) = (truth(tr), truth(te));
    inputs.push(("true_state".into(), tr, te));
    if cfg.two_frames {
        let Some(builtin) = task.builtin else {
            bail!("probe.two_frames: task '{task}' is imported, so which of its targets are positions is unknown")
        };
        let split = |s: &str| {
            Split::two_frames(&encode_dir.join(format!("trained_{s}.parquet")), &targets, builtin.position_targets())
        };
        inputs.push(("two_frames".into(), split("train")?, split("test")?));
    }
    // Each regressor runs on one thread of its own (results do not depend on scheduling).
    let results: Vec<ProbeResult> = std::thread::scope(|scope| {
        let handles: Vec<_> =
            inputs.iter().map(|(name, tr, te)| scope.spawn(move || probe_states(cfg, name, tr, te))).collect();
        handles.into_iter().map(|h| h.join().expect("probe thread panicked")).collect::<Result<_>>()
    })?;

    std::fs::create_dir_all(out)?;
    let table = metrics_table(&results, &targets, &task, &camera, cfg.seed)?;
    let provenance = serde_json::json!({ "probe": cfg, "encode": meta, "versions": crate::versions() }).to_string();
    crate::io::frame::write(&out.join(METRICS), &table, &[("pve".into(), provenance)])?;
    let markdown = report(&task, &camera, &targets, &results, cfg);
    crate::io::atomic::write_bytes(&out.join("report.md"), &markdown)?;
    Ok(ProbeReport { results, targets, markdown })
}

/// The long metrics table: a row per encoder, metric and target (test MSE and GTC per target;
/// mean GTC and KNN-MSE over all), with the probe seed, the task, the camera and the paper's
/// Table 1 figure beside the trained encoder's test MSE.
fn metrics_table(
    results: &[ProbeResult],
    targets: &[String],
    task: &TaskInfo,
    camera: &str,
    seed: u64,
) -> Result<DataFrame> {
    let mut rows: Vec<(&str, &str, f64, &str)> = Vec::new();
    for r in results {
        for (j, t) in targets.iter().enumerate() {
            rows.push((t, "test_mse", r.mse[j], &r.encoder));
            rows.push((t, "gtc", r.gtc[j], &r.encoder));
        }
        rows.push(("all", "gtc_mean", r.gtc.iter().sum::<f64>() / targets.len() as f64, &r.encoder));
        rows.push(("all", "knn_mse", r.knn_mse, &r.encoder));
    }
    let paper = |(target, metric, _, encoder): &(&str, &str, f64, &str)| match (*metric, *encoder, task.builtin) {
        ("test_mse", "trained", Some(b)) => paper_mse(b, camera, target),
        _ => None,
    };
    Ok(df!(
        "target" => rows.iter().map(|r| r.0).collect::<Vec<_>>(),
        "metric" => rows.iter().map(|r| r.1).collect::<Vec<_>>(),
        "value" => rows.iter().map(|r| r.2).collect::<Vec<_>>(),
        "encoder" => rows.iter().map(|r| r.3).collect::<Vec<_>>(),
        "seed" => vec![seed; rows.len()],
        "task" => vec![task.name.as_str(); rows.len()],
        "camera" => vec![camera; rows.len()],
        "paper" => rows.iter().map(paper).collect::<Vec<_>>(),
    )?)
}

fn report(task: &TaskInfo, camera: &str, targets: &[String], results: &[ProbeResult], cfg: &ProbeConfig) -> String {
    let by: BTreeMap<&str, &ProbeResult> = results.iter().map(|r| (r.encoder.as_str(), r)).collect();
    let mut s = String::new();
    let floor = by.get("two_frames");
    let _ = writeln!(s, "# Probe: {task} ({camera})\n");
    let _ = writeln!(
        s,
        "Test MSE of an MLP ({} x {} ReLU, Adam, {}, batch {}) from the state [s_p; s_v] to each normalised target, trained on the training split, tested on the test split; GTC = max |Pearson r| with any state dimension.{}\n",
        cfg.layers,
        cfg.hidden,
        if cfg.steps == 0 { format!("{} epochs", cfg.epochs) } else { format!("{} steps", cfg.steps) },
        cfg.batch_size,
        if floor.is_some() {
            " Two true frames: the same regressor on the true positions at t and their change since t-1 (a PVE state of true positions), the floor of a velocity state made of two frames."
        } else {
            ""
        }
    );
    let (floor_head, floor_rule) = if floor.is_some() { (" two true frames MSE |", " --- |") } else { ("", "") };
    let _ = writeln!(
        s,
        "| target | trained MSE | random MSE | true-state MSE |{floor_head} paper MSE | trained GTC | random GTC |"
    );
    let _ = writeln!(s, "| --- | --- | --- | --- |{floor_rule} --- | --- | --- |");
    for (j, t) in targets.iter().enumerate() {
        let paper = task.builtin.and_then(|b| paper_mse(b, camera, t)).map_or("—".to_string(), |v| format!("{v:.4}"));
        let floor = floor.map_or(String::new(), |r| format!(" {:.4} |", r.mse[j]));
        let _ = writeln!(
            s,
            "| {t} | {:.4} | {:.4} | {:.4} |{floor} {paper} | {:.3} | {:.3} |",
            by["trained"].mse[j],
            by["random"].mse[j],
            by["true_state"].mse[j],
            by["trained"].gtc[j],
            by["random"].gtc[j]
        );
    }
    let mean = |r: &ProbeResult| r.gtc.iter().sum::<f64>() / r.gtc.len() as f64;
    let _ = writeln!(
        s,
        "\nMean GTC: trained {:.3}, random {:.3}. KNN-MSE (k = {}, normalised true state): trained {:.4}, random {:.4}, true state {:.4}.",
        mean(by["trained"]),
        mean(by["random"]),
        cfg.knn_k,
        by["trained"].knn_mse,
        by["random"].knn_mse,
        by["true_state"].knn_mse
    );
    s
}

// ---------------------------------------------------------------------------------------
// The stage

/// The pipeline sections probe reads.
pub const SECTIONS: &[&str] = &["probe"];

/// `probe`: the state tables (`encode`) in, Table 1's metrics out.
pub struct Probe {
    pub cfg: ProbeConfig,
}

#[derive(Deserialize)]
struct Sections {
    #[serde(default)]
    probe: ProbeConfig,
}

pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let cfg = file.sections::<Sections>()?.probe;
    cfg.validate().context("invalid [probe] settings")?;
    Ok(vec![Box::new(Probe { cfg })])
}

impl Stage for Probe {
    fn name(&self) -> &str {
        "probe"
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["encode"]
    }
    fn config(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("probe config serialises")
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        let r = probe(ctx.input("encode")?, &ctx.out, &self.cfg)?;
        let mean =
            |name: &str| r.results.iter().find(|x| x.encoder == name).map_or(f64::NAN, |x| crate::stats::mean(&x.mse));
        let line = format!(
            "mean test MSE: trained {:.4}, random {:.4}, true state {:.4}",
            mean("trained"),
            mean("random"),
            mean("true_state")
        );
        Ok(Summary { line, report: Some(r.markdown) })
    }
}
