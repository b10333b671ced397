//! `pve encode`: episodes -> position/velocity states, one Parquet row per frame, with the
//! rewards, actions and every true-state column copied along so other learners need only
//! the table. Besides the trained encoder, the untrained one (the same initialisation the
//! training started from: the paper's baseline) is encoded too.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use arrow_array::{ArrayRef, Float32Array, Float64Array, RecordBatch, UInt32Array};
use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};

use crate::data::dataset::Dataset;
use crate::data::episode::Episode;
use crate::data::task::{Task, TaskInfo};
use crate::model::encoder::{Encoder, EncoderShape};
use crate::model::priors;
use crate::pipeline::data_stages::DataStages;
use crate::stage::{Ctx, PipelineFile, Stage, Summary};

/// The splits and encoders `encode/` holds: `<encoder>_<split>.parquet`.
pub const ENCODERS: [&str; 2] = ["trained", "random"];
pub const SPLITS: [&str; 2] = ["train", "test"];
const BATCH: usize = 256;

/// Encoded frames of one split, column-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Encoded {
    pub k: usize,
    pub episode: Vec<u32>,
    pub step: Vec<u32>,
    /// n x k position states.
    pub p: Vec<f32>,
    /// n x k velocity states; NaN (null in the file) at the first step of an episode.
    pub v: Vec<f32>,
    pub reward: Vec<f64>,
    /// Named f64 columns: action_i, the task's probe targets, qpos_i, qvel_i.
    pub columns: Vec<(String, Vec<f64>)>,
}

impl Encoded {
    pub fn len(&self) -> usize {
        self.episode.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        self.columns.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice())
    }
}

/// Encodes episodes with `enc`; velocities are alpha (s_p(t) - s_p(t-1)).
pub fn encode_episodes(enc: &Encoder, alpha: f64, task: impl Into<TaskInfo>, episodes: &[Episode]) -> Result<Encoded> {
    let task = task.into();
    let k = enc.shape.state_dim;
    let mut out = Encoded { k, ..Default::default() };
    let mut cols: BTreeMap<usize, (String, Vec<f64>)> = BTreeMap::new();
    let mut names: Vec<String> = Vec::new();
    if let Some(e) = episodes.first() {
        names.extend((0..e.action_dim).map(|i| format!("action_{i}")));
        names.extend(task.targets.iter().cloned());
        names.extend((0..e.nq).map(|i| format!("qpos_{i}")));
        names.extend((0..e.nv).map(|i| format!("qvel_{i}")));
        for (i, n) in names.iter().enumerate() {
            cols.insert(i, (n.clone(), Vec::new()));
        }
    }
    for ep in episodes {
        ensure!(
            ep.size == enc.shape.image_size,
            "episode {} has {} px frames, the model expects {} px",
            ep.id,
            ep.size,
            enc.shape.image_size
        );
        let sp = encode_frames(enc, ep)?;
        for t in 0..ep.steps {
            out.episode.push(ep.id);
            out.step.push(t as u32);
            out.p.extend_from_slice(&sp[t * k..(t + 1) * k]);
            if t == 0 {
                out.v.extend(std::iter::repeat_n(f32::NAN, k));
            } else {
                out.v.extend(priors::velocity_of(&sp[t * k..(t + 1) * k], &sp[(t - 1) * k..t * k], alpha));
            }
            out.reward.push(ep.rewards[t]);
            let row = ep.action(t).iter().chain(ep.target(t)).chain(ep.qpos(t)).chain(ep.qvel(t));
            for (i, v) in row.enumerate() {
                cols.get_mut(&i).unwrap().1.push(*v);
            }
        }
    }
    out.columns = cols.into_values().collect();
    Ok(out)
}

fn encode_frames(enc: &Encoder, ep: &Episode) -> Result<Vec<f32>> {
    let frame = ep.size * ep.size * 3;
    let mut out = Vec::with_capacity(ep.steps * enc.shape.state_dim);
    for start in (0..ep.steps).step_by(BATCH) {
        let n = BATCH.min(ep.steps - start);
        let px: Vec<f32> =
            ep.images[start * frame..(start + n) * frame].iter().map(|&p| p as f32 * (1.0 / 255.0)).collect();
        let x = Tensor::from_vec(px, (n, ep.size, ep.size, 3), &Device::Cpu)?;
        out.extend(enc.forward(&x)?.detach().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(out)
}

/// Writes one split as Parquet: episode, step, p_0.., v_0.. (null at step 0), reward, then
/// the named columns; `metadata` goes into the file's key-value metadata.
pub fn write(path: &Path, e: &Encoded, metadata: &[(String, String)]) -> Result<()> {
    let n = e.len();
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("episode".into(), Arc::new(UInt32Array::from(e.episode.clone()))),
        ("step".into(), Arc::new(UInt32Array::from(e.step.clone()))),
    ];
    for d in 0..e.k {
        cols.push((format!("p_{d}"), Arc::new(Float32Array::from_iter_values((0..n).map(|i| e.p[i * e.k + d])))));
    }
    for d in 0..e.k {
        let v = (0..n).map(|i| e.v[i * e.k + d]).map(|x| if x.is_nan() { None } else { Some(x) });
        cols.push((format!("v_{d}"), Arc::new(v.collect::<Float32Array>())));
    }
    cols.push(("reward".into(), Arc::new(Float64Array::from(e.reward.clone()))));
    for (name, v) in &e.columns {
        cols.push((name.clone(), Arc::new(Float64Array::from(v.clone()))));
    }
    crate::io::parquet::write_parquet(path, &RecordBatch::try_from_iter(cols)?, metadata)
}

/// The number k of position columns `p_0 .. p_{k-1}` of an encode table (with as many
/// `v_*`), from its column names.
pub fn state_dim(path: &Path, names: &[String]) -> Result<usize> {
    let k = (0..).take_while(|d| names.contains(&format!("p_{d}"))).count();
    ensure!(k > 0, "{}: no column 'p_0': not a pve encode table", path.display());
    for d in 0..k {
        let v = format!("v_{d}");
        ensure!(names.contains(&v), "{}: column '{v}' missing (there is a p_{d})", path.display());
    }
    let stray = format!("v_{k}");
    ensure!(!names.contains(&stray), "{}: column '{stray}' has no p_{k}", path.display());
    Ok(k)
}

/// Reads a split written by [`write`], every column by its name: the state columns, the
/// fixed ones, and every other column as a named f64 column (in file order).
pub fn read(path: &Path) -> Result<Encoded> {
    use polars::prelude::DataType;
    let mut lf = crate::io::frame::scan(path)?;
    let names =
        crate::io::frame::column_names(&mut lf).with_context(|| format!("{}: not a Parquet table", path.display()))?;
    let k = state_dim(path, &names)?;
    let df = lf.collect().with_context(|| format!("cannot read {}", path.display()))?;
    let ctx = |name: &str| format!("{}: column '{name}'", path.display());
    let ids = |name: &str| -> Result<Vec<u32>> {
        let c = df.column(name).with_context(|| format!("{} missing", ctx(name)))?;
        ensure!(c.dtype() == &DataType::UInt32, "{} has type {}, expected u32", ctx(name), c.dtype());
        ensure!(c.null_count() == 0, "{} has nulls", ctx(name));
        Ok(c.u32()?.into_no_null_iter().collect())
    };
    let floats = |name: &str, want: DataType| -> Result<Vec<f64>> {
        let c = df.column(name).with_context(|| format!("{} missing", ctx(name)))?;
        ensure!(c.dtype() == &want, "{} has type {}, expected {want}", ctx(name), c.dtype());
        crate::io::frame::floats(&df, name)
    };
    let (episode, step, reward) = (ids("episode")?, ids("step")?, floats("reward", DataType::Float64)?);
    let n = episode.len();
    let (mut p, mut v) = (vec![0.0f32; n * k], vec![0.0f32; n * k]);
    for d in 0..k {
        let (pd, vd) = (floats(&format!("p_{d}"), DataType::Float32)?, floats(&format!("v_{d}"), DataType::Float32)?);
        for i in 0..n {
            p[i * k + d] = pd[i] as f32;
            v[i * k + d] = vd[i] as f32;
        }
    }
    let fixed = |name: &str| {
        ["episode", "step", "reward"].contains(&name)
            || name
                .strip_prefix(['p', 'v'])
                .and_then(|r| r.strip_prefix('_'))
                .and_then(|r| r.parse::<usize>().ok())
                .is_some_and(|d| d < k)
    };
    let columns = names
        .iter()
        .filter(|n| !fixed(n))
        .map(|n| Ok((n.clone(), floats(n, DataType::Float64)?)))
        .collect::<Result<_>>()?;
    Ok(Encoded { k, episode, step, p, v, reward, columns })
}

/// The `pve` key-value metadata of an encode table (encoder, split, model_sha256, ...).
pub fn read_metadata(path: &Path) -> Result<serde_json::Value> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a Parquet file", path.display()))?;
    let kv = builder.metadata().file_metadata().key_value_metadata().cloned().unwrap_or_default();
    let text = kv
        .iter()
        .find(|k| k.key == "pve")
        .and_then(|k| k.value.clone())
        .with_context(|| format!("{}: no 'pve' metadata: not written by pve encode", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: 'pve' metadata is not JSON", path.display()))
}

/// The task an encode table's metadata names: a built-in task, or an imported dataset's
/// (recorded under `collect.import`, with its targets).
pub fn task_of(meta: &serde_json::Value) -> Result<TaskInfo> {
    let name = meta["task"].as_str().context("encode metadata lacks the task")?;
    let import = &meta["collect"]["import"];
    if import.is_null() {
        return Ok(name.parse::<Task>()?.into());
    }
    let targets: Vec<String> =
        serde_json::from_value(import["targets"].clone()).context("encode metadata: import lacks targets")?;
    let action_dim = import["action_dim"].as_u64().context("encode metadata: import lacks action_dim")? as usize;
    Ok(TaskInfo { name: name.to_string(), builtin: None, action_dim, targets })
}

pub struct EncodeReport {
    pub frames: usize,
    pub seconds: f64,
}

/// `pve encode`: writes `{trained,random}_{train,test}.parquet` into `out`.
pub fn encode(model_dir: &Path, train_dir: &Path, test_dir: &Path, out: &Path) -> Result<EncodeReport> {
    let start = Instant::now();
    let model_path = model_dir.join(crate::stages::train::outputs::MODEL);
    let (trained, meta) = Encoder::load(&model_path, &Device::Cpu)?;
    let alpha: f64 = meta.get("alpha").and_then(|a| a.parse().ok()).context("model metadata lacks 'alpha'")?;
    let seed: u64 = meta.get("seed").and_then(|a| a.parse().ok()).context("model metadata lacks 'seed'")?;
    let random = Encoder::new(EncoderShape { ..trained.shape }, seed, DType::F32, &Device::Cpu)?;
    let model_hash = format!("{:x}", Sha256::digest(std::fs::read(&model_path)?));
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut frames = 0;
    for (split, dir) in SPLITS.iter().zip([train_dir, test_dir]) {
        let ds = Dataset::open(dir)?;
        let task = ds.info.task();
        let episodes = ds.read_all()?;
        for (name, enc) in ENCODERS.iter().zip([&trained, &random]) {
            let e = encode_episodes(enc, alpha, task.clone(), &episodes)
                .with_context(|| format!("encoding {}", dir.display()))?;
            frames += e.len();
            let metadata =
                vec![
                ("pve".to_string(), serde_json::json!({
                    "encoder": name,
                    "split": split,
                    "model_sha256": model_hash,
                    "alpha": alpha,
                    "state_dim": enc.shape.state_dim,
                    "task": task.name,
                    "camera": ds.info.shape().0,
                    "collect": ds.info.origin(),
                    "train_record": meta.get("record").and_then(|r| serde_json::from_str::<serde_json::Value>(r).ok()),
                    "versions": crate::versions(),
                }).to_string()),
            ];
            write(&out.join(format!("{name}_{split}.parquet")), &e, &metadata)?;
        }
    }
    Ok(EncodeReport { frames, seconds: start.elapsed().as_secs_f64() })
}

// ---------------------------------------------------------------------------------------
// The stage

/// Encode has no settings of its own: it follows the model and the datasets.
pub const SECTIONS: &[&str] = &["encode"];

/// `encode`: the model (`train`) and both splits in, the four state tables out.
pub struct Encode {
    /// The model's stage and the two splits' (collected or imported).
    pub inputs: &'static [&'static str],
}

impl Default for Encode {
    fn default() -> Encode {
        Encode { inputs: &["train", "collect_train", "collect_test"] }
    }
}

pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let inputs: &'static [&'static str] = match DataStages::of(file)? {
        DataStages::Collect => &["train", "collect_train", "collect_test"],
        DataStages::Import => &["train", "import_train", "import_test"],
    };
    Ok(vec![Box::new(Encode { inputs })])
}

impl Stage for Encode {
    fn name(&self) -> &str {
        "encode"
    }
    fn inputs(&self) -> &'static [&'static str] {
        self.inputs
    }
    fn config(&self) -> serde_json::Value {
        serde_json::json!({})
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        let (model, train, test) = (ctx.input("train")?, ctx.input(self.inputs[1])?, ctx.input(self.inputs[2])?);
        let r = encode(model, train, test, &ctx.out)?;
        Ok(Summary::line(format!("{} frames, {:.0} frames/s", r.frames, r.frames as f64 / r.seconds.max(1e-9))))
    }
}
