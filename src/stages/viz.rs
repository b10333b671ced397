//! `pve viz`: look at the learned representation as the paper's figures do. Writes a rerun
//! recording (`recording.rrd`, open with `rerun FILE`) and PNG figures:
//!
//! - `/states/positions`: the test split's position states in the first three principal
//!   components (PCA fitted on the training split), coloured by reward (blue low, red high);
//! - `/states/sequence` and `/camera`: one test episode on the `step` timeline, its positions
//!   as black points and its velocity states as arrows (`/states/sequence/velocity`) in the same projection (drawn at one
//!   control step's length, s_v / alpha), with the camera image of each step;
//! - `/training/states`: the training snapshots (the same held-out frames encoded every
//!   `train.snapshot_every` steps) on the `train_step` timeline, each in its own PCA, with every
//!   prior's loss, the total and alpha as scalar plots on the same timeline (`/training/...`);
//! - `/nfq/<source>/...`: NFQ learning curves on the `epoch` timeline (mean and each trial);
//! - `pca.json`: the explained variance of every component (the paper reads the task's
//!   dimensionality from it); `positions.png`, `sequence.png`, `training.png`.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};

use crate::data::dataset::Dataset;
use crate::io::plot;
use crate::pipeline::data_stages::DataStages;
use crate::stage::{Ctx, PipelineFile, Stage, Summary};
use crate::stages::encode;

pub const RECORDING: &str = "recording.rrd";
pub const PCA_JSON: &str = "pca.json";

/// Principal components of row-major `x` (n x d): mean, components (each a unit vector,
/// sign fixed so its largest-magnitude entry is positive), variances, largest first.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Pca {
    pub mean: Vec<f64>,
    pub components: Vec<Vec<f64>>,
    pub variance: Vec<f64>,
}

impl Pca {
    pub fn fit(x: &[f64], d: usize) -> Result<Pca> {
        let n = x.len() / d;
        ensure!(n >= 2 && d >= 1, "PCA needs at least 2 samples");
        let mean: Vec<f64> = (0..d).map(|c| x.chunks(d).map(|r| r[c]).sum::<f64>() / n as f64).collect();
        let mut cov = vec![0.0; d * d];
        for r in x.chunks(d) {
            for i in 0..d {
                for j in 0..d {
                    cov[i * d + j] += (r[i] - mean[i]) * (r[j] - mean[j]) / (n - 1) as f64;
                }
            }
        }
        let (values, vectors) = symmetric_eigen(cov, d);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
        let components = order
            .iter()
            .map(|&c| {
                let mut v: Vec<f64> = (0..d).map(|r| vectors[r * d + c]).collect();
                let big = v.iter().copied().fold(0.0f64, |m, x| if x.abs() > m.abs() { x } else { m });
                if big < 0.0 {
                    v.iter_mut().for_each(|x| *x = -*x);
                }
                v
            })
            .collect();
        Ok(Pca { mean, components, variance: order.iter().map(|&c| values[c].max(0.0)).collect() })
    }

    pub fn explained(&self) -> Vec<f64> {
        let total: f64 = self.variance.iter().sum();
        self.variance.iter().map(|v| if total > 0.0 { v / total } else { 0.0 }).collect()
    }

    /// The first three coordinates of a point (zeros where there are fewer components).
    pub fn project(&self, row: &[f64]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (o, c) in out.iter_mut().zip(&self.components) {
            *o = c.iter().zip(row.iter().zip(&self.mean)).map(|(c, (x, m))| c * (x - m)).sum();
        }
        out
    }

    /// The first three coordinates of a direction (no centring).
    pub fn project_vector(&self, v: &[f64]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (o, c) in out.iter_mut().zip(&self.components) {
            *o = c.iter().zip(v).map(|(c, x)| c * x).sum();
        }
        out
    }
}

/// Eigen-decomposition of a symmetric d x d matrix (row-major): eigenvalues and the
/// eigenvectors as columns, row-major.
fn symmetric_eigen(a: Vec<f64>, d: usize) -> (Vec<f64>, Vec<f64>) {
    let eig = nalgebra::SymmetricEigen::new(nalgebra::DMatrix::from_row_slice(d, d, &a));
    let vectors = (0..d * d).map(|i| eig.eigenvectors[(i / d, i % d)]).collect();
    (eig.eigenvalues.iter().copied().collect(), vectors)
}

fn rgb(t: f64) -> rerun::Color {
    let c = plot::blue_red(t);
    rerun::Color::from_rgb(c.0, c.1, c.2)
}

fn f32x3(p: [f64; 3]) -> [f32; 3] {
    [p[0] as f32, p[1] as f32, p[2] as f32]
}

/// Where viz reads from; `nfq` is optional.
pub struct VizInputs<'a> {
    pub experiment: &'a str,
    pub train: &'a Path,
    pub encoded: &'a Path,
    pub test_data: &'a Path,
    pub nfq: Option<&'a Path>,
    /// Test episode (by position in the split) shown as the sequence.
    pub episode: usize,
}

pub struct VizReport {
    pub explained: Vec<f64>,
    pub points: usize,
    pub snapshots: usize,
}

/// `pve viz`: writes recording.rrd, pca.json and the PNGs into `out`.
pub fn viz(inp: &VizInputs, out: &Path) -> Result<VizReport> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let train = encode::read(&inp.encoded.join("trained_train.parquet"))?;
    let test = encode::read(&inp.encoded.join("trained_test.parquet"))?;
    let k = train.k;
    let as_f64 = |p: &[f32]| p.iter().map(|&v| v as f64).collect::<Vec<f64>>();
    let pca = Pca::fit(&as_f64(&train.p), k)?;
    let (rmin, rmax) = crate::stats::min_max(test.reward.iter().copied());
    let norm_reward = |r: f64| if rmax > rmin { (r - rmin) / (rmax - rmin) } else { 0.5 };
    let proj: Vec<[f64; 3]> = test.p.chunks(k).map(|r| pca.project(&as_f64(r))).collect();

    // The encoder's alpha and hash, as encode recorded them with the states.
    let test_table = inp.encoded.join("trained_test.parquet");
    let meta = encode::read_metadata(&test_table)?;
    let alpha = meta["alpha"].as_f64().with_context(|| format!("{}: metadata lacks 'alpha'", test_table.display()))?;
    let model_hash = meta["model_sha256"]
        .as_str()
        .with_context(|| format!("{}: metadata lacks 'model_sha256'", test_table.display()))?
        .to_string();
    let ds = Dataset::open(inp.test_data)?;
    let (task, camera) = (ds.info.task(), ds.info.shape().0.to_string());
    let episodes = ds.read_all()?;
    let ep = episodes
        .get(inp.episode)
        .with_context(|| format!("viz.episode = {}: the test split has {} episodes", inp.episode, episodes.len()))?;
    let rows: Vec<usize> = (0..test.len()).filter(|&i| test.episode[i] == ep.id).collect();
    ensure!(!rows.is_empty(), "test episode {} is not in the encode table", ep.id);

    // The episode's velocity states in the PCA projection, at one control step's length.
    let velocity: Vec<Option<[f64; 3]>> = rows
        .iter()
        .map(|&i| {
            let v = &test.v[i * k..(i + 1) * k];
            v.iter()
                .all(|x| x.is_finite())
                .then(|| pca.project_vector(&v.iter().map(|&x| x as f64 / alpha.max(1e-12)).collect::<Vec<_>>()))
        })
        .collect();
    let rrd = out.join(RECORDING);
    let mut snapshots = 0;
    crate::io::atomic::write_atomically(&rrd, |tmp| {
        let rec = rerun::RecordingStreamBuilder::new("pve").save(tmp)?;
        rec.send_recording_name(inp.experiment)?;
        let text = |v: &str| [rerun::components::Text::from(v)];
        rec.send_property(
            "pve",
            &rerun::AnyValues::default()
                .with_component::<rerun::components::Text>("experiment", text(inp.experiment))
                .with_component::<rerun::components::Text>("task", text(&task.name))
                .with_component::<rerun::components::Text>("camera", text(&camera))
                .with_component::<rerun::components::Text>("model_sha256", text(&model_hash))
                .with_component::<rerun::components::Text>("pve_version", text(crate::PVE_VERSION)),
        )?;
        // The whole test split, static: one point per frame.
        rec.log_static(
            "states/positions",
            &rerun::Points3D::new(proj.iter().map(|&p| f32x3(p)))
                .with_colors(test.reward.iter().map(|&r| rgb(norm_reward(r))))
                .with_radii([0.02f32 * scale(&proj)? as f32]),
        )?;
        // One episode stepped along `step`.
        for (t, &i) in rows.iter().enumerate() {
            rec.set_time_sequence("step", t as i64);
            let image = ep.image(test.step[i] as usize).to_vec();
            rec.log("camera", &rerun::Image::from_rgb24(image, [ep.size as u32, ep.size as u32]))?;
            let pts = rows[..=t].iter().map(|&j| f32x3(proj[j]));
            rec.log("states/sequence", &rerun::Points3D::new(pts).with_colors([rerun::Color::from_rgb(0, 0, 0)]))?;
            if let Some(dv) = velocity[t] {
                rec.log(
                    "states/sequence/velocity",
                    &rerun::Arrows3D::from_vectors([f32x3(dv)])
                        .with_origins([f32x3(proj[i])])
                        .with_colors([rerun::Color::from_rgb(0, 0, 0)]),
                )?;
            }
        }
        rec.reset_time();
        snapshots = log_training(&rec, inp.train)?;
        rec.reset_time();
        if let Some(nfq) = inp.nfq {
            log_nfq(&rec, nfq)?;
        }
        rec.flush_blocking().map_err(|e| anyhow::anyhow!("flushing the recording: {e}"))?;
        drop(rec);
        Ok(())
    })?;

    let explained = pca.explained();
    let json = serde_json::json!({
        "fitted_on": "trained_train.parquet (position states of the training split)",
        "explained_variance_ratio": explained,
        "pca": pca,
        "model_sha256": model_hash,
        "versions": crate::versions(),
    });
    crate::io::atomic::write_bytes(&out.join(PCA_JSON), serde_json::to_string_pretty(&json)? + "\n")?;

    let title = format!("{task} ({camera} camera)");
    let ev = |i: usize| explained.get(i).copied().unwrap_or(0.0) * 100.0;
    let axes = (format!("PC1 ({:.0}% of variance)", ev(0)), format!("PC2 ({:.0}%)", ev(1)));
    let points: Vec<(f64, f64, plot::RGBColor)> =
        proj.iter().zip(&test.reward).map(|(p, &r)| (p[0], p[1], plot::blue_red(norm_reward(r)))).collect();
    plot::scatter(
        &out.join("positions.png"),
        &format!("{title}: test position states"),
        (&axes.0, &axes.1),
        &points,
        &[],
        &[],
    )?;
    let faint: Vec<(f64, f64, plot::RGBColor)> =
        points.iter().map(|&(x, y, c)| (x, y, plot::RGBColor(c.0 / 2 + 127, c.1 / 2 + 127, c.2 / 2 + 127))).collect();
    let seq: Vec<(f64, f64)> = rows.iter().map(|&i| (proj[i][0], proj[i][1])).collect();
    let segments: Vec<((f64, f64), (f64, f64))> = rows
        .iter()
        .zip(&velocity)
        .filter_map(|(&i, dv)| dv.map(|dv| ((proj[i][0], proj[i][1]), (proj[i][0] + dv[0], proj[i][1] + dv[1]))))
        .collect();
    plot::scatter(
        &out.join("sequence.png"),
        &format!("{title}: test episode {} with velocity lines", ep.id),
        (&axes.0, &axes.1),
        &faint,
        &seq,
        &segments,
    )?;
    training_png(&out.join("training.png"), inp.train, &title)?;
    Ok(VizReport { explained, points: proj.len(), snapshots })
}

/// Typical spread of the points (for marker sizes).
fn scale(p: &[[f64; 3]]) -> Result<f64> {
    let names = ["pc1", "pc2", "pc3"].map(String::from);
    let points = crate::io::frame::from_row_major(p.as_flattened(), &names)?;
    let (_, std) = crate::stats::column_mean_std(&points)?;
    Ok(std.iter().map(|s| s * s).sum::<f64>().sqrt().max(1e-6))
}

/// The learning process: snapshots (each in its own PCA) and scalar losses on `train_step`.
fn log_training(rec: &rerun::RecordingStream, train_dir: &Path) -> Result<usize> {
    let log = crate::stages::train::outputs::read_log(&train_dir.join(crate::stages::train::outputs::LOG))?;
    for row in &log {
        let Some(step) = row.get("step").copied().flatten() else { continue };
        rec.set_time_sequence("train_step", step as i64);
        for name in
            ["total", "val_total", "alpha"].into_iter().chain(crate::model::priors::Prior::ALL.iter().map(|p| p.name()))
        {
            if let Some(Some(v)) = row.get(name) {
                let path = if name == "alpha" { "training/alpha".to_string() } else { format!("training/loss/{name}") };
                rec.log(path, &rerun::Scalars::new([*v]))?;
            }
        }
    }
    let path = train_dir.join(crate::stages::train::outputs::SNAPSHOTS);
    if !path.exists() {
        return Ok(0);
    }
    let snaps = read_snapshots(&path)?;
    for s in &snaps {
        rec.set_time_sequence("train_step", s.step as i64);
        let pca = Pca::fit(&s.p, s.k)?;
        let pts: Vec<[f64; 3]> = s.p.chunks(s.k).map(|r| pca.project(r)).collect();
        let (lo, hi) = crate::stats::min_max(s.reward.iter().copied());
        rec.log(
            "training/states",
            &rerun::Points3D::new(pts.iter().map(|&p| f32x3(p)))
                .with_colors(s.reward.iter().map(|&r| rgb(if hi > lo { (r - lo) / (hi - lo) } else { 0.5 })))
                .with_radii([0.02f32 * scale(&pts)? as f32]),
        )?;
    }
    Ok(snaps.len())
}

/// One snapshot as read back: k, per-frame rewards, positions.
pub struct SnapshotRows {
    pub step: u64,
    pub k: usize,
    pub reward: Vec<f64>,
    pub p: Vec<f64>,
}

pub fn read_snapshots(path: &Path) -> Result<Vec<SnapshotRows>> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Float64Type, UInt64Type};
    let ctx = || format!("{}: not a pve snapshot table", path.display());
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).with_context(ctx)?.build()?;
    let mut out: Vec<SnapshotRows> = Vec::new();
    for b in reader {
        let b = b.with_context(ctx)?;
        let k = b.schema().fields().iter().filter(|f| f.name().starts_with("p_")).count();
        let step = b.column_by_name("train_step").and_then(|c| c.as_primitive_opt::<UInt64Type>()).with_context(ctx)?;
        let reward = b.column_by_name("reward").and_then(|c| c.as_primitive_opt::<Float64Type>()).with_context(ctx)?;
        let p: Vec<_> = (0..k)
            .map(|d| {
                b.column_by_name(&format!("p_{d}")).and_then(|c| c.as_primitive_opt::<Float32Type>()).with_context(ctx)
            })
            .collect::<Result<_>>()?;
        for i in 0..b.num_rows() {
            let s = step.value(i);
            if out.last().is_none_or(|l| l.step != s) {
                out.push(SnapshotRows { step: s, k, reward: Vec::new(), p: Vec::new() });
            }
            let last = out.last_mut().unwrap();
            last.reward.push(reward.value(i));
            last.p.extend(p.iter().map(|c| c.value(i) as f64));
        }
    }
    Ok(out)
}

fn log_nfq(rec: &rerun::RecordingStream, nfq_dir: &Path) -> Result<()> {
    let rows = crate::stages::nfq::curves::read_curves(&nfq_dir.join(crate::stages::nfq::curves::CURVES))?;
    let mut sources: Vec<String> = rows.iter().map(|r| r.source.clone()).collect();
    sources.dedup();
    let epochs = rows.iter().map(|r| r.result.epoch + 1).max().unwrap_or(0);
    for s in &sources {
        for (e, returns) in crate::stages::nfq::curves::per_epoch(&rows, s, epochs).iter().enumerate() {
            rec.set_time_sequence("epoch", e as i64);
            let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
            rec.log(format!("nfq/{s}/mean"), &rerun::Scalars::new([mean]))?;
            for r in rows.iter().filter(|r| &r.source == s && r.result.epoch == e) {
                rec.log(format!("nfq/{s}/trial_{}", r.trial), &rerun::Scalars::new([r.result.ret]))?;
            }
        }
    }
    rec.reset_time();
    Ok(())
}

/// Loss curves (log10) and alpha over training steps.
fn training_png(path: &Path, train_dir: &Path, title: &str) -> Result<()> {
    let log = crate::stages::train::outputs::read_log(&train_dir.join(crate::stages::train::outputs::LOG))?;
    let series = |name: &str| -> Vec<(f64, f64)> {
        log.iter()
            .filter_map(|r| Some((r.get("step").copied()??, r.get(name).copied()??)))
            .filter(|(_, v)| *v > 0.0)
            .map(|(s, v)| (s, v.log10()))
            .collect()
    };
    let mut lines: Vec<plot::Line> = ["total", "val_total"]
        .into_iter()
        .chain(crate::model::priors::Prior::ALL.iter().map(|p| p.name()))
        .map(|n| plot::Line { name: n.to_string(), points: series(n) })
        .filter(|l| !l.points.is_empty())
        .collect();
    lines.truncate(plot::PALETTE.len());
    plot::lines(path, &format!("{title}: training losses"), "training step", "log10 loss", &lines)
}

// ---------------------------------------------------------------------------------------
// The stage

/// The pipeline sections viz reads.
pub const SECTIONS: &[&str] = &["viz"];

/// The `[viz]` section.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VizConfig {
    /// The test episode (position in the split) shown as a sequence.
    pub episode: usize,
}

/// `viz`: the model, the state tables, the test split and (optionally) NFQ's curves in; the
/// recording and figures out. The recording is named after the experiment.
pub struct Viz {
    pub cfg: VizConfig,
    /// The model, the test split (collected or imported), the state tables, NFQ (if any).
    pub inputs: &'static [&'static str],
}

impl Viz {
    pub fn new(cfg: VizConfig) -> Viz {
        Viz { cfg, inputs: &["train", "collect_test", "encode", "nfq"] }
    }
}

#[derive(Deserialize)]
struct Sections {
    #[serde(default)]
    viz: VizConfig,
}

pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let cfg = file.sections::<Sections>()?.viz;
    let inputs: &'static [&'static str] = match DataStages::of(file)? {
        DataStages::Collect => &["train", "collect_test", "encode", "nfq"],
        // NFQ needs a simulator: an imported dataset has none.
        DataStages::Import => &["train", "import_test", "encode"],
    };
    Ok(vec![Box::new(Viz { cfg, inputs })])
}

impl Stage for Viz {
    fn name(&self) -> &str {
        "viz"
    }
    /// NFQ's curves join the recording, so viz comes last (on the command line `nfq` may be
    /// left out).
    fn inputs(&self) -> &'static [&'static str] {
        self.inputs
    }
    fn config(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("viz config serialises")
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    /// rerun's row and chunk ids in the recording are time-based.
    fn fingerprint_skips(&self) -> &'static [&'static str] {
        &["recording.rrd"]
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        let inp = VizInputs {
            experiment: &ctx.experiment,
            train: ctx.input("train")?,
            encoded: ctx.input("encode")?,
            test_data: ctx.input(self.inputs[1])?,
            nfq: ctx.inputs.get("nfq").map(|p| p.as_path()),
            episode: self.cfg.episode,
        };
        let r = viz(&inp, &ctx.out)?;
        let ev: Vec<String> = r.explained.iter().map(|e| format!("{e:.2}")).collect();
        Ok(Summary::line(format!(
            "{} points, {} training snapshots; PCA explained variance {}",
            r.points,
            r.snapshots,
            ev.join(" / ")
        )))
    }
}
