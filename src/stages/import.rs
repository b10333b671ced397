//! The import stage: recorded MCAP logs to a dataset directory (`data::import`), in place of
//! collect. A pipeline's `[import]` section holds an import config (without `files`) and
//! `[import.train]` / `[import.test]` name each split's files, relative to the pipeline file.

use anyhow::{Context, Result, ensure};

use crate::data::import::{self, ImportConfig};
use crate::stage::{Ctx, PipelineFile, Stage, Summary};

pub const SECTIONS: &[&str] = &["import"];

/// One split's import.
pub struct Import {
    name: &'static str,
    pub cfg: ImportConfig,
}

impl Import {
    /// The import the command line runs (`pve import --config`).
    pub fn new(cfg: ImportConfig) -> Import {
        Import { name: "import", cfg }
    }
}

pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let Some(section) = file.table.get("import") else { return Ok(vec![]) };
    let mut common = section.as_table().context("[import] must be a table")?.clone();
    let dir = file.path.parent().unwrap_or(std::path::Path::new("."));
    let mut stages: Vec<Box<dyn Stage>> = Vec::new();
    let mut splits = Vec::new();
    for split in ["train", "test"] {
        let t = common
            .remove(split)
            .with_context(|| format!("[import.{split}] is missing: it lists the {split} split's files"))?;
        splits.push((split, t));
    }
    ensure!(!common.contains_key("files"), "import.files: name the files in [import.train] and [import.test]");
    for (split, t) in splits {
        let files = t
            .as_table()
            .and_then(|t| t.get("files"))
            .with_context(|| format!("[import.{split}] needs files = [...]"))?
            .clone();
        let mut one = common.clone();
        one.insert("files".into(), files);
        let cfg: ImportConfig = toml::Value::Table(one)
            .try_into()
            .map_err(|e| anyhow::anyhow!("invalid [import] / [import.{split}] settings: {e}"))?;
        let cfg = cfg.relative_to(dir);
        cfg.validate().with_context(|| format!("invalid [import] / [import.{split}] settings"))?;
        let name = if split == "train" { "import_train" } else { "import_test" };
        stages.push(Box::new(Import { name, cfg }));
    }
    Ok(stages)
}

impl Stage for Import {
    fn name(&self) -> &str {
        self.name
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    /// The config plus each input file's size and modification time, so a changed log
    /// makes the import stale.
    fn config(&self) -> serde_json::Value {
        let stamps = import::file_stamps(&self.cfg).unwrap_or_default();
        let mut v = serde_json::to_value(&self.cfg).expect("import config serialises");
        v["file_stamps"] = stamps
            .iter()
            .map(|(f, bytes, modified)| serde_json::json!([f.display().to_string(), bytes, modified.to_string()]))
            .collect();
        v
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        let r = import::import(&self.cfg, &ctx.out)?;
        let dropped: u64 = r.dropped.values().sum();
        Ok(Summary {
            line: format!(
                "{}: {} files, {} episodes, {} frames ({} of {} ticks dropped), {:.0} frames/s",
                self.cfg.name,
                r.files,
                r.episodes,
                r.frames,
                dropped,
                r.ticks,
                r.frames as f64 / r.seconds.max(1e-9)
            ),
            report: Some(import::markdown(&self.cfg, &r)),
        })
    }
}
