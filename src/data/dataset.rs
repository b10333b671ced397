//! A dataset directory: MCAP episode files (`episodes-NNNNN.mcap`), `dataset.json` (the collect
//! arguments and versions) and `manifest.parquet` (one row per episode). The manifest is
//! written last, so a directory without it is an incomplete collect.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail, ensure};
use arrow_array::{Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};

use crate::data::episode::Episode;
use crate::data::mcap_file::{self, FileInfo};
use crate::data::sim;
use crate::data::task::{Task, TaskInfo};

/// Everything that determines a dataset's content. Worker count and shard do not.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectArgs {
    pub task: Task,
    pub camera: String,
    pub episodes: u32,
    pub steps: u32,
    pub size: u32,
    pub seed: u64,
    pub episodes_per_file: u32,
    /// Control steps each random action is held before the next is drawn. Left out of the
    /// serialised arguments at 1 (every step draws), so datasets collected before the key
    /// existed keep their bytes and fingerprints.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub action_hold: u32,
    /// Rendered samples per frame pixel along each side: each pixel is the mean of
    /// `supersample` x `supersample` rendered pixels (area anti-aliasing). Left out at 1, as
    /// `action_hold`.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub supersample: u32,
}

fn one() -> u32 {
    1
}

fn is_one(v: &u32) -> bool {
    *v == 1
}

impl CollectArgs {
    /// The paper's defaults: 1000 episodes of 20 steps, 64x64 RGB.
    pub fn new(task: Task) -> CollectArgs {
        CollectArgs {
            task,
            camera: task.default_camera().to_string(),
            episodes: 1000,
            steps: 20,
            size: 64,
            seed: 0,
            episodes_per_file: 100,
            action_hold: 1,
            supersample: 1,
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.task.camera(&self.camera)?;
        ensure!((1..=10_000_000).contains(&self.episodes), "episodes = {}: expected 1 to 10000000", self.episodes);
        ensure!((2..=100_000).contains(&self.steps), "steps = {}: expected 2 to 100000", self.steps);
        sim::check_size(self.size as usize)?;
        ensure!(
            (1..=100_000).contains(&self.episodes_per_file),
            "episodes_per_file = {}: expected 1 to 100000",
            self.episodes_per_file
        );
        ensure!(
            (1..=self.steps).contains(&self.action_hold),
            "action_hold = {}: expected 1 to steps ({})",
            self.action_hold,
            self.steps
        );
        sim::check_supersample(self.size as usize, self.supersample as usize)?;
        Ok(())
    }

    /// A simulator that renders this dataset's frames.
    pub fn simulator(&self) -> Result<sim::Simulator> {
        sim::Simulator::with_camera(self.task, &self.camera, self.size as usize, self.supersample as usize)
    }

    /// Records episode `id` of this dataset: its seed, length, frame size and action hold.
    pub fn record(&self, sim: &mut sim::Simulator, id: u32) -> Result<Episode> {
        crate::data::episode::record(
            sim,
            self.seed,
            id,
            self.steps as usize,
            self.size as usize,
            self.action_hold as usize,
        )
    }

    pub fn num_files(&self) -> u32 {
        self.episodes.div_ceil(self.episodes_per_file)
    }

    /// Episode ids stored in file `f`.
    pub fn file_episodes(&self, f: u32) -> std::ops::Range<u32> {
        let start = f * self.episodes_per_file;
        start..(start + self.episodes_per_file).min(self.episodes)
    }
}

pub const DATASET_JSON: &str = "dataset.json";
pub const MANIFEST: &str = "manifest.parquet";

pub fn episode_file_name(index: u32) -> String {
    format!("episodes-{index:05}.mcap")
}

/// `dataset.json`: what every shard of one collect agrees on. A dataset is either collected
/// (`collect`) or imported from recorded logs (`import`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetInfo {
    pub format: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collect: Option<CollectArgs>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub import: Option<ImportInfo>,
    pub pve_version: String,
    pub mujoco_version: String,
}

/// What `pve import` made: the dataset's shape and task, and the import config it came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportInfo {
    pub task: String,
    pub camera: String,
    pub episodes: u32,
    pub steps: u32,
    pub size: u32,
    pub action_dim: usize,
    pub action_bounds: (f64, f64),
    pub targets: Vec<String>,
    /// The control period, seconds.
    pub period: f64,
    /// The import config as resolved, with the source files' sizes and hashes.
    pub config: serde_json::Value,
}

impl DatasetInfo {
    pub fn collected(collect: CollectArgs, mujoco_version: String) -> DatasetInfo {
        DatasetInfo {
            format: mcap_file::FORMAT.into(),
            collect: Some(collect),
            import: None,
            pve_version: crate::PVE_VERSION.into(),
            mujoco_version,
        }
    }

    pub fn task(&self) -> TaskInfo {
        match (&self.collect, &self.import) {
            (Some(c), _) => c.task.into(),
            (None, Some(i)) => {
                TaskInfo { name: i.task.clone(), builtin: None, action_dim: i.action_dim, targets: i.targets.clone() }
            }
            (None, None) => unreachable!("checked by read_dataset_info"),
        }
    }

    /// (camera, episodes, steps per episode, image size).
    pub fn shape(&self) -> (&str, u32, u32, u32) {
        match (&self.collect, &self.import) {
            (Some(c), _) => (&c.camera, c.episodes, c.steps, c.size),
            (None, Some(i)) => (&i.camera, i.episodes, i.steps, i.size),
            (None, None) => unreachable!("checked by read_dataset_info"),
        }
    }

    /// How the episodes were made, as JSON: collect's arguments or the import's record.
    pub fn origin(&self) -> serde_json::Value {
        match (&self.collect, &self.import) {
            (Some(c), _) => serde_json::to_value(c).expect("collect args serialise"),
            (None, Some(i)) => serde_json::json!({ "import": i }),
            (None, None) => serde_json::Value::Null,
        }
    }
}

/// One manifest row.
#[derive(Clone, Debug, PartialEq)]
pub struct ManifestRow {
    pub episode: u32,
    pub file: String,
    pub steps: u32,
    pub seed: u64,
    pub task: String,
    pub camera: String,
    pub size: u32,
}

fn manifest_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("episode", DataType::UInt32, false),
        Field::new("file", DataType::Utf8, false),
        Field::new("steps", DataType::UInt32, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("task", DataType::Utf8, false),
        Field::new("camera", DataType::Utf8, false),
        Field::new("size", DataType::UInt32, false),
    ]))
}

/// Writes a manifest atomically; `info` goes into the Parquet key-value metadata as JSON.
pub fn write_manifest(path: &Path, rows: &[ManifestRow], info: &DatasetInfo) -> Result<()> {
    let schema = manifest_schema();
    let col_u32 = |f: fn(&ManifestRow) -> u32| Arc::new(UInt32Array::from_iter_values(rows.iter().map(f)));
    let col_str = |f: fn(&ManifestRow) -> &str| Arc::new(StringArray::from_iter_values(rows.iter().map(f)));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            col_u32(|r| r.episode),
            col_str(|r| &r.file),
            col_u32(|r| r.steps),
            Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.seed))),
            col_str(|r| &r.task),
            col_str(|r| &r.camera),
            col_u32(|r| r.size),
        ],
    )?;
    crate::io::parquet::write_parquet(path, &batch, &[("pve".into(), serde_json::to_string(info)?)])
}

pub fn read_manifest(path: &Path) -> Result<Vec<ManifestRow>> {
    let ctx = || format!("{}: not a valid pve manifest", path.display());
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).with_context(ctx)?.build().with_context(ctx)?;
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.with_context(ctx)?;
        let col = |name: &str| -> Result<&dyn Array> {
            Ok(batch.column_by_name(name).with_context(|| format!("{}: column '{name}' missing", ctx()))?.as_ref())
        };
        fn typed<'a, T: 'static>(a: &'a dyn Array, name: &str) -> Result<&'a T> {
            a.as_any()
                .downcast_ref::<T>()
                .with_context(|| format!("manifest column '{name}' has type {}", a.data_type()))
        }
        let episode = typed::<UInt32Array>(col("episode")?, "episode")?;
        let file = typed::<StringArray>(col("file")?, "file")?;
        let steps = typed::<UInt32Array>(col("steps")?, "steps")?;
        let seed = typed::<UInt64Array>(col("seed")?, "seed")?;
        let task = typed::<StringArray>(col("task")?, "task")?;
        let camera = typed::<StringArray>(col("camera")?, "camera")?;
        let size = typed::<UInt32Array>(col("size")?, "size")?;
        for i in 0..batch.num_rows() {
            rows.push(ManifestRow {
                episode: episode.value(i),
                file: file.value(i).to_string(),
                steps: steps.value(i),
                seed: seed.value(i),
                task: task.value(i).to_string(),
                camera: camera.value(i).to_string(),
                size: size.value(i),
            });
        }
    }
    Ok(rows)
}

pub fn read_dataset_info(dir: &Path) -> Result<DatasetInfo> {
    let path = dir.join(DATASET_JSON);
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let info: DatasetInfo =
        serde_json::from_str(&text).with_context(|| format!("{}: not a valid pve dataset.json", path.display()))?;
    ensure!(
        info.collect.is_some() != info.import.is_some(),
        "{}: expected exactly one of 'collect' and 'import'",
        path.display()
    );
    Ok(info)
}

/// A complete dataset on disk.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub dir: PathBuf,
    pub info: DatasetInfo,
    pub manifest: Vec<ManifestRow>,
}

impl Dataset {
    pub fn open(dir: &Path) -> Result<Dataset> {
        ensure!(dir.is_dir(), "{}: not a directory", dir.display());
        let manifest_path = dir.join(MANIFEST);
        if !manifest_path.exists() {
            bail!(
                "{}: no {MANIFEST}: the collect that writes this dataset has not finished \
                 (or, if sharded, not every shard has finished)",
                dir.display()
            );
        }
        let info = read_dataset_info(dir)?;
        let manifest = read_manifest(&manifest_path)?;
        ensure!(
            manifest.len() == info.shape().1 as usize,
            "{}: manifest lists {} episodes, dataset.json says {}",
            dir.display(),
            manifest.len(),
            info.shape().1
        );
        Ok(Dataset { dir: dir.to_path_buf(), info, manifest })
    }

    /// Episode files in order, each listed once.
    pub fn files(&self) -> Vec<PathBuf> {
        let mut names: Vec<&str> = self.manifest.iter().map(|r| r.file.as_str()).collect();
        names.dedup();
        names.into_iter().map(|n| self.dir.join(n)).collect()
    }

    /// Streams the episodes file by file, checking each file's task, camera, size and steps
    /// against `dataset.json`.
    pub fn episodes(&self) -> impl Iterator<Item = Result<Episode>> + '_ {
        self.files().into_iter().flat_map(move |path| match self.read_file(&path) {
            Ok((_, eps)) => eps.into_iter().map(Ok).collect::<Vec<_>>(),
            Err(e) => vec![Err(e)],
        })
    }

    pub fn read_file(&self, path: &Path) -> Result<(FileInfo, Vec<Episode>)> {
        let (info, eps) = mcap_file::read(path)?;
        let (camera, _, steps, size) = self.info.shape();
        ensure!(
            info.task == self.info.task()
                && info.camera == camera
                && info.size == size as usize
                && info.steps == steps as usize,
            "{}: task/camera/size/steps differ from {}",
            path.display(),
            DATASET_JSON
        );
        Ok((info, eps))
    }

    pub fn read_all(&self) -> Result<Vec<Episode>> {
        self.episodes().collect()
    }
}
