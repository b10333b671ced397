//! What training writes: model.safetensors, config.json, log.parquet, snapshots.parquet and
//! the checkpoint an interrupted training resumes from.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::batches::TrainData;
use super::config::TrainConfig;
use super::trainer::{LogRow, Snapshot, Trainer};
use crate::data::episode::Episode;
use crate::io::safetensors::save_safetensors;
use crate::model::priors::Prior;

/// The fixed frames snapshots encode: the first `n` frames of the held-out episodes (of the
/// training episodes when none are held out), in episode order.
pub fn snapshot_episodes(data: &TrainData, n: usize) -> Vec<(&Episode, usize)> {
    let eps = if data.validation.is_empty() { &data.train } else { &data.validation };
    eps.iter().flat_map(|e| (0..e.steps).map(move |t| (e, t))).take(n).collect()
}

pub(super) fn snapshot_frames(data: &TrainData, n: usize, device: &Device) -> Result<Option<Tensor>> {
    let frames = snapshot_episodes(data, n);
    if frames.is_empty() {
        return Ok(None);
    }
    let px: Vec<f32> = frames.iter().flat_map(|(e, t)| e.image(*t).iter().map(|&v| v as f32 / 255.0)).collect();
    Ok(Some(Tensor::from_vec(px, (frames.len(), data.size, data.size, 3), device)?))
}

/// Snapshots as Parquet: one row per (snapshot, frame): train_step, alpha, episode, step,
/// reward, p_0..p_{k-1}.
pub fn write_snapshots(path: &Path, data: &TrainData, cfg: &TrainConfig, snaps: &[Snapshot]) -> Result<()> {
    use arrow_array::{ArrayRef, Float32Array, Float64Array, RecordBatch, UInt32Array, UInt64Array};
    use std::sync::Arc;
    let frames = snapshot_episodes(data, cfg.snapshot_frames);
    let k = cfg.state_dim;
    let rows = || snaps.iter().flat_map(|s| frames.iter().enumerate().map(move |(i, f)| (s, i, f)));
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("train_step".into(), Arc::new(UInt64Array::from_iter_values(rows().map(|(s, _, _)| s.step)))),
        ("alpha".into(), Arc::new(Float64Array::from_iter_values(rows().map(|(s, _, _)| s.alpha)))),
        ("episode".into(), Arc::new(UInt32Array::from_iter_values(rows().map(|(_, _, (e, _))| e.id)))),
        ("step".into(), Arc::new(UInt32Array::from_iter_values(rows().map(|(_, _, (_, t))| *t as u32)))),
        ("reward".into(), Arc::new(Float64Array::from_iter_values(rows().map(|(_, _, (e, t))| e.rewards[*t])))),
    ];
    for d in 0..k {
        cols.push((format!("p_{d}"), Arc::new(Float32Array::from_iter_values(rows().map(|(s, i, _)| s.p[i * k + d])))));
    }
    crate::io::parquet::write_parquet(path, &RecordBatch::try_from_iter(cols)?, &[])
}

// ---------------------------------------------------------------------------------------
// Outputs: model.safetensors, config.json, log.parquet, snapshots.parquet, checkpoint.safetensors

pub const MODEL: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
pub const LOG: &str = "log.parquet";
pub const SNAPSHOTS: &str = "snapshots.parquet";
pub const CHECKPOINT: &str = "checkpoint.safetensors";

/// What `config.json` (and the model's metadata) records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainRecord {
    pub format: String,
    /// The task's name (a built-in task's or an imported dataset's).
    pub task: String,
    pub image_size: usize,
    pub data_collect: serde_json::Value,
    /// Fingerprints of the pipeline stages trained on (empty outside a pipeline).
    pub inputs: BTreeMap<String, String>,
    pub config: TrainConfig,
    pub versions: BTreeMap<String, String>,
}

impl Trainer {
    pub fn record(&self, data_dir: &Path) -> Result<TrainRecord> {
        let collect =
            crate::data::dataset::read_dataset_info(data_dir).map(|i| i.origin()).unwrap_or(serde_json::Value::Null);
        Ok(TrainRecord {
            format: "pve-train/1".into(),
            task: self.task.name.clone(),
            image_size: self.enc.shape.image_size,
            data_collect: collect,
            inputs: BTreeMap::new(),
            config: self.cfg.clone(),
            versions: crate::versions(),
        })
    }

    pub fn metadata(&self, record: &TrainRecord) -> Result<HashMap<String, String>> {
        let mut m = HashMap::new();
        m.insert("format".into(), "pve-encoder/1".into());
        m.insert("image_size".into(), self.enc.shape.image_size.to_string());
        m.insert("state_dim".into(), self.enc.shape.state_dim.to_string());
        m.insert("alpha".into(), self.cfg.alpha.to_string());
        m.insert("task".into(), self.task.name.clone());
        m.insert("seed".into(), self.cfg.seed.to_string());
        m.insert(
            "input".into(),
            "N x H x W x 3 float32 RGB in [0, 1] (NHWC); features flatten in (C, H, W) order".into(),
        );
        m.insert("record".into(), serde_json::to_string(record)?);
        Ok(m)
    }

    pub fn save_checkpoint(&self, path: &Path, record: &TrainRecord) -> Result<()> {
        let mut tensors = HashMap::new();
        for (i, (name, var)) in self.enc.params.iter().enumerate() {
            tensors.insert(format!("param/{name}"), var.as_tensor().clone());
            tensors.insert(format!("adam_m/{name}"), self.adam.m[i].clone());
            tensors.insert(format!("adam_v/{name}"), self.adam.v[i].clone());
        }
        let mut meta = self.metadata(record)?;
        meta.insert("progress".into(), serde_json::to_string(&self.progress)?);
        meta.insert("adam_t".into(), self.adam.t.to_string());
        // The training code's hash, in the checkpoint only: a checkpoint from other code is not
        // resumed, while the finished model records what it computed, not the text that did.
        meta.insert("code".into(), crate::pipeline::code_hash::of("stages::train").into());
        save_safetensors(path, &tensors, meta)
    }

    /// Restores a checkpoint written by the same config (anything else is an error).
    pub fn load_checkpoint(&mut self, path: &Path, record: &TrainRecord) -> Result<()> {
        let ctx = || format!("checkpoint {} is missing or corrupt", path.display());
        let bytes = std::fs::read(path).with_context(ctx)?;
        let (_, st) = safetensors::SafeTensors::read_metadata(&bytes).with_context(ctx)?;
        let meta = st.metadata().clone().with_context(ctx)?;
        let saved: TrainRecord = serde_json::from_str(meta.get("record").with_context(ctx)?).with_context(ctx)?;
        ensure!(
            serde_json::to_value(&saved.config)? == serde_json::to_value(&record.config)?
                && saved.image_size == record.image_size
                && saved.task == record.task
                && saved.data_collect == record.data_collect
                && meta.get("code").map(String::as_str) == Some(crate::pipeline::code_hash::of("stages::train"))
                && saved.inputs == record.inputs,
            "checkpoint {} was written with another configuration, dataset or code: remove it or train without --resume",
            path.display()
        );
        let tensors = candle_core::safetensors::load_buffer(&bytes, &self.device).with_context(ctx)?;
        for (i, (name, var)) in self.enc.params.iter().enumerate() {
            let get = |k: String| tensors.get(&k).cloned().with_context(|| format!("{}: tensor {k} missing", ctx()));
            var.set(&get(format!("param/{name}"))?)?;
            self.adam.m[i] = get(format!("adam_m/{name}"))?;
            self.adam.v[i] = get(format!("adam_v/{name}"))?;
        }
        self.adam.t = meta.get("adam_t").and_then(|t| t.parse().ok()).with_context(ctx)?;
        self.progress = serde_json::from_str(meta.get("progress").with_context(ctx)?).with_context(ctx)?;
        Ok(())
    }
}

/// Whether `path` is a readable checkpoint written with `cfg`, on the dataset in `data_dir`,
/// by this training code (used to resume interrupted pipeline runs).
pub fn checkpoint_matches(path: &Path, cfg: &TrainConfig, data_dir: &Path, inputs: &BTreeMap<String, String>) -> bool {
    let read = || -> Option<bool> {
        let bytes = std::fs::read(path).ok()?;
        let (_, st) = safetensors::SafeTensors::read_metadata(&bytes).ok()?;
        let saved: TrainRecord = serde_json::from_str(st.metadata().as_ref()?.get("record")?).ok()?;
        let info = crate::data::dataset::read_dataset_info(data_dir).ok()?;
        let data = info.origin();
        let same_cfg = serde_json::to_value(&saved.config).ok()?
            == serde_json::to_value(cfg.clone().resolve(info.task().builtin)).ok()?;
        let same_code = st.metadata().as_ref()?.get("code").map(String::as_str)
            == Some(crate::pipeline::code_hash::of("stages::train"));
        Some(same_cfg && saved.data_collect == data && same_code && &saved.inputs == inputs)
    };
    read().unwrap_or(false)
}

/// The training log as Parquet: one row per logged step, wide (one column per prior and
/// quantity), nulls where a prior was inactive or a quantity not measured.
pub fn write_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch, UInt8Array, UInt64Array};
    use std::sync::Arc;
    let f64s =
        |f: &dyn Fn(&LogRow) -> Option<f64>| -> ArrayRef { Arc::new(rows.iter().map(f).collect::<Float64Array>()) };
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("step".into(), Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.step)))),
        ("phase".into(), Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.phase)))),
        ("alpha".into(), f64s(&|r| Some(r.alpha))),
        ("lr".into(), f64s(&|r| Some(r.lr))),
        ("wall_s".into(), f64s(&|r| Some(r.wall_s))),
        ("total".into(), f64s(&|r| Some(r.total))),
        ("val_total".into(), f64s(&|r| r.val_total)),
    ];
    for (i, p) in Prior::ALL.iter().enumerate() {
        cols.push((p.name().into(), f64s(&|r| r.value[i])));
        cols.push((format!("{}_weight", p.name()), f64s(&|r| Some(r.weight[i]))));
        cols.push((format!("{}_grad_norm", p.name()), f64s(&|r| r.grad_norm[i])));
    }
    let batch = RecordBatch::try_from_iter(cols)?;
    crate::io::parquet::write_parquet(path, &batch, &[])
}

/// Reads `log.parquet` back into rows (tests, viz).
pub fn read_log(path: &Path) -> Result<Vec<BTreeMap<String, Option<f64>>>> {
    use arrow_array::Array;
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)?.build()?;
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch?;
        let schema = batch.schema();
        for i in 0..batch.num_rows() {
            let mut row = BTreeMap::new();
            for (c, field) in schema.fields().iter().enumerate() {
                let col = arrow_cast(batch.column(c))?;
                row.insert(field.name().clone(), if col.is_null(i) { None } else { Some(col.value(i)) });
            }
            rows.push(row);
        }
    }
    Ok(rows)
}

fn arrow_cast(a: &arrow_array::ArrayRef) -> Result<arrow_array::Float64Array> {
    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, UInt8Type, UInt64Type};
    Ok(match a.data_type() {
        arrow_schema::DataType::Float64 => a.as_primitive::<Float64Type>().clone(),
        arrow_schema::DataType::UInt64 => a.as_primitive::<UInt64Type>().iter().map(|v| v.map(|x| x as f64)).collect(),
        arrow_schema::DataType::UInt8 => a.as_primitive::<UInt8Type>().iter().map(|v| v.map(|x| x as f64)).collect(),
        t => bail!("unexpected column type {t}"),
    })
}
