//! A pipeline file (`pipelines/<name>.toml`, format in `schemas/pipeline.md`): one experiment,
//! the configuration of each stage, and the fixed stage graph.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::collect::CollectArgs;
use crate::nfq::NfqConfig;
use crate::probe::ProbeConfig;
use crate::task::Task;
use crate::train::TrainConfig;

/// The stages, in dependency order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    CollectTrain,
    CollectTest,
    Train,
    Encode,
    Probe,
    Nfq,
    Viz,
}

impl Stage {
    pub const ALL: [Stage; 7] =
        [Stage::CollectTrain, Stage::CollectTest, Stage::Train, Stage::Encode, Stage::Probe, Stage::Nfq, Stage::Viz];

    pub fn name(self) -> &'static str {
        match self {
            Stage::CollectTrain => "collect_train",
            Stage::CollectTest => "collect_test",
            Stage::Train => "train",
            Stage::Encode => "encode",
            Stage::Probe => "probe",
            Stage::Nfq => "nfq",
            Stage::Viz => "viz",
        }
    }

    pub fn parse(s: &str) -> Result<Stage> {
        Stage::ALL.into_iter().find(|st| st.name() == s).with_context(|| {
            let names: Vec<_> = Stage::ALL.iter().map(|s| s.name()).collect();
            format!("unknown stage '{s}': expected one of {}", names.join(", "))
        })
    }

    /// The stages whose outputs this stage reads.
    pub fn inputs(self) -> &'static [Stage] {
        match self {
            Stage::CollectTrain | Stage::CollectTest => &[],
            Stage::Train => &[Stage::CollectTrain],
            Stage::Encode => &[Stage::Train, Stage::CollectTrain, Stage::CollectTest],
            Stage::Probe => &[Stage::Encode],
            // The encode tables give the state statistics NFQ standardises its inputs with.
            Stage::Nfq => &[Stage::Train, Stage::Encode],
            // NFQ's curves join the recording, so viz comes last.
            Stage::Viz => &[Stage::Train, Stage::CollectTest, Stage::Encode, Stage::Nfq],
        }
    }

    /// The pipeline-file key of a field of this stage's resolved config, for messages.
    pub fn key_path(self, field: &str) -> String {
        let split = match self {
            Stage::CollectTrain => "train",
            Stage::CollectTest => "test",
            Stage::Train => return format!("train.{field}"),
            Stage::Encode => return format!("encode.{field}"),
            Stage::Probe => return format!("probe.{field}"),
            Stage::Nfq => return format!("nfq.{field}"),
            Stage::Viz => return format!("viz.{field}"),
        };
        match field {
            "episodes" | "seed" => format!("collect.{split}.{field}"),
            _ => format!("collect.{field}"),
        }
    }

    /// Output files left out of the fingerprint dependants record: they carry wall times, so
    /// a rerun that reproduces the results (the model, the Q-networks) does not rerun what
    /// follows. (Viz reads some of them; its code hash covers the code that writes them.)
    pub fn fingerprint_skips(self) -> &'static [&'static str] {
        match self {
            Stage::Train => &[crate::train::LOG],
            // Curves and summary carry wall times; the Q-networks determine every return in them.
            Stage::Nfq => &[crate::control::CURVES, crate::control::SUMMARY, crate::control::CURVES_PNG],
            _ => &[],
        }
    }

    /// Hash of the source files this stage's result depends on (computed by build.rs), so
    /// a code change reruns exactly the stages it can affect.
    pub fn code_hash(self) -> &'static str {
        match self {
            Stage::CollectTrain | Stage::CollectTest => crate::code_hash::COLLECT,
            Stage::Train => crate::code_hash::TRAIN,
            Stage::Encode => crate::code_hash::ENCODE,
            Stage::Probe => crate::code_hash::PROBE,
            Stage::Nfq => crate::code_hash::NFQ,
            Stage::Viz => crate::code_hash::VIZ,
        }
    }
}

/// The file as written by the user.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PipelineFile {
    experiment: ExperimentSection,
    collect: CollectSection,
    #[serde(default)]
    train: TrainConfig,
    #[serde(default)]
    probe: ProbeConfig,
    #[serde(default)]
    nfq: NfqConfig,
    #[serde(default)]
    viz: VizConfig,
}

/// The `[viz]` section.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VizConfig {
    /// The test episode (position in the split) shown as a sequence.
    pub episode: usize,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExperimentSection {
    name: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CollectSection {
    task: Task,
    camera: Option<String>,
    #[serde(default = "default_steps")]
    steps: u32,
    #[serde(default = "default_size")]
    size: u32,
    #[serde(default = "default_episodes_per_file")]
    episodes_per_file: u32,
    train: SplitSection,
    test: SplitSection,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SplitSection {
    episodes: u32,
    seed: u64,
}

fn default_steps() -> u32 {
    20
}
fn default_size() -> u32 {
    64
}
fn default_episodes_per_file() -> u32 {
    100
}

/// A loaded, validated pipeline with every stage's configuration resolved (defaults filled).
#[derive(Clone, Debug)]
pub struct Pipeline {
    pub experiment: String,
    pub collect_train: CollectArgs,
    pub collect_test: CollectArgs,
    pub train: TrainConfig,
    pub probe: ProbeConfig,
    pub nfq: NfqConfig,
    pub viz: VizConfig,
}

/// The resolved configuration of one stage, as recorded in its stamp.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum StageConfig {
    Collect(CollectArgs),
    Train(TrainConfig),
    /// Encode has no settings of its own: it follows the model and the datasets.
    Encode {},
    Probe(ProbeConfig),
    Nfq(NfqConfig),
    Viz(VizConfig),
}

impl Pipeline {
    pub fn load(path: &Path) -> Result<Pipeline> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read pipeline {}", path.display()))?;
        Pipeline::parse(&text).with_context(|| format!("in pipeline {}", path.display()))
    }

    pub fn parse(text: &str) -> Result<Pipeline> {
        // toml's errors carry the line, column and key ("unknown field", "missing field",
        // "invalid type"), with the offending line quoted.
        let file: PipelineFile = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
        let name = file.experiment.name;
        anyhow::ensure!(
            !name.is_empty()
                && name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
                && !name.starts_with('.'),
            "experiment.name = '{name}': expected letters, digits, '-', '_' or '.' (it names a directory)"
        );
        let c = &file.collect;
        let split = |s: &SplitSection, key: &str| -> Result<CollectArgs> {
            let args = CollectArgs {
                task: c.task,
                camera: c.camera.clone().unwrap_or_else(|| c.task.default_camera().into()),
                episodes: s.episodes,
                steps: c.steps,
                size: c.size,
                seed: s.seed,
                episodes_per_file: c.episodes_per_file,
            };
            args.validate().with_context(|| format!("invalid [collect] / [{key}] settings"))?;
            Ok(args)
        };
        let collect_train = split(&c.train, "collect.train")?;
        let collect_test = split(&c.test, "collect.test")?;
        anyhow::ensure!(
            c.train.seed != c.test.seed,
            "collect.train.seed and collect.test.seed are both {}: the test split must be collected with its own seed",
            c.train.seed
        );
        let train = file.train.resolve(c.task);
        train.validate(c.task).context("invalid [train] settings")?;
        file.probe.validate().context("invalid [probe] settings")?;
        let nfq = file.nfq.resolve(c.task);
        nfq.validate().context("invalid [nfq] settings")?;
        Ok(Pipeline { experiment: name, collect_train, collect_test, train, probe: file.probe, nfq, viz: file.viz })
    }

    pub fn config(&self, stage: Stage) -> StageConfig {
        match stage {
            Stage::CollectTrain => StageConfig::Collect(self.collect_train.clone()),
            Stage::CollectTest => StageConfig::Collect(self.collect_test.clone()),
            Stage::Train => StageConfig::Train(self.train.clone()),
            Stage::Encode => StageConfig::Encode {},
            Stage::Probe => StageConfig::Probe(self.probe.clone()),
            Stage::Nfq => StageConfig::Nfq(self.nfq.clone()),
            Stage::Viz => StageConfig::Viz(self.viz.clone()),
        }
    }
}
