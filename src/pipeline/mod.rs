//! A pipeline file (`pipelines/<name>.toml`, format in `schemas/pipeline.md`): one experiment
//! and the settings of its stages; and running it make-style ([`runner`]).

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::Deserialize;

use crate::stage::{PipelineFile, Stage};
use crate::stages::REGISTRY;

pub mod code_hash;
pub mod code_identity;
pub mod data_stages;
pub mod runner;
pub mod stamps;

#[derive(Deserialize)]
struct ExperimentSection {
    experiment: Experiment,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Experiment {
    name: String,
}

/// A loaded, validated pipeline: the experiment and its stages in dependency order.
pub struct Pipeline {
    pub experiment: String,
    pub stages: Vec<Box<dyn Stage>>,
}

impl Pipeline {
    pub fn load(path: &Path) -> Result<Pipeline> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read pipeline {}", path.display()))?;
        Pipeline::parse(path, text).with_context(|| format!("in pipeline {}", path.display()))
    }

    fn parse(path: &Path, text: String) -> Result<Pipeline> {
        let file = PipelineFile::parse(path, text)?;
        let name = file.sections::<ExperimentSection>()?.experiment.name;
        anyhow::ensure!(
            !name.is_empty()
                && name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
                && !name.starts_with('.'),
            "experiment.name = '{name}': expected letters, digits, '-', '_' or '.' (it names a directory)"
        );
        let known: Vec<&str> =
            std::iter::once("experiment").chain(REGISTRY.iter().flat_map(|(s, _)| s.iter().copied())).collect();
        if let Some(key) = file.table.keys().find(|k| !known.contains(&k.as_str())) {
            let at = file.line_of(key).map_or(String::new(), |l| format!(" (line {l})"));
            bail!("unknown section `{key}`{at}: expected one of {}", known.join(", "));
        }
        let mut stages: Vec<Box<dyn Stage>> = Vec::new();
        for (_, build) in REGISTRY {
            stages.extend(build(&file)?);
        }
        for s in &stages {
            for input in s.inputs() {
                anyhow::ensure!(
                    stages.iter().any(|t| t.name() == *input),
                    "stage {} reads {input}, which this pipeline does not have",
                    s.name()
                );
            }
        }
        Ok(Pipeline { experiment: name, stages })
    }

    /// The stage called `name`.
    pub fn stage(&self, name: &str) -> Result<&dyn Stage> {
        self.stages.iter().find(|s| s.name() == name).map(|s| s.as_ref()).with_context(|| {
            let names: Vec<_> = self.stages.iter().map(|s| s.name()).collect();
            format!("unknown stage '{name}': expected one of {}", names.join(", "))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn smoke() -> String {
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/smoke.toml")).unwrap()
    }

    #[test]
    fn every_registered_stage_in_dependency_order() {
        let p = Pipeline::parse(Path::new("smoke.toml"), smoke()).unwrap();
        let names: Vec<&str> = p.stages.iter().map(|s| s.name()).collect();
        assert_eq!(names, ["collect_train", "collect_test", "train", "encode", "probe", "nfq", "viz"]);
        for (i, s) in p.stages.iter().enumerate() {
            for input in s.inputs() {
                assert!(names[..i].contains(input), "{} reads {input}, which comes later", s.name());
            }
        }
        assert_eq!(p.stage("collect_test").unwrap().key_path("seed"), "collect.test.seed");
        assert!(p.stage("nope").err().unwrap().to_string().contains("expected one of collect_train"));
    }

    #[test]
    fn an_unknown_section_is_named_with_its_line() {
        let text = smoke() + "\n[trian]\nseed = 1\n";
        let line = text.lines().position(|l| l == "[trian]").unwrap() + 1;
        let err = Pipeline::parse(Path::new("x.toml"), text).err().unwrap().to_string();
        assert!(err.contains(&format!("unknown section `trian` (line {line})")), "{err}");
    }
}
