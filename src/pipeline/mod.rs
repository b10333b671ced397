//! A pipeline file (`pipelines/<name>.toml`, format in `schemas/pipeline.md`): one experiment,
//! the settings of its stages and perhaps a sweep over them; planned into the stage runs its
//! variants need (shared where their resolved inputs are equal) and run make-style
//! ([`runner`]).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::stage::{PipelineFile, Stage};
use crate::stages::REGISTRY;

pub mod code_hash;
pub mod code_identity;
pub mod data_stages;
pub mod runner;
pub mod slurm;
pub mod stamps;
pub mod sweep;

#[derive(Deserialize)]
struct ExperimentSection {
    experiment: Experiment,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Experiment {
    name: String,
}

/// Top-level sections that are not a stage's.
const PIPELINE_SECTIONS: &[&str] = &["experiment", "sweep", "slurm"];

/// A loaded, validated pipeline: its variants and the stage runs they need.
pub struct Pipeline {
    pub experiment: String,
    /// The sweep's variants in order; one, with no settings, without a sweep.
    pub variants: Vec<Variant>,
    /// Every distinct stage run, in dependency order: variants whose stage has the same
    /// resolved config and the same input runs share one.
    pub runs: Vec<StageRun>,
    /// sbatch settings (`[slurm]`) for `pve run --executor slurm`.
    pub slurm: slurm::SlurmSection,
}

/// One setting of the sweep.
pub struct Variant {
    /// `train.seed=1,probe.seed=0` (empty without a sweep).
    pub label: String,
    pub settings: sweep::Settings,
    /// Its stage runs (indices into [`Pipeline::runs`]), in stage order.
    pub runs: Vec<usize>,
}

/// One stage as run for one or more variants.
pub struct StageRun {
    /// Its output directory under the experiment's: the stage's name, or for a stage that
    /// differs between variants `<name>@<the settings that set it apart>`.
    pub id: String,
    pub stage: Box<dyn Stage>,
    /// The run each input (by stage name) comes from.
    pub inputs: BTreeMap<String, usize>,
    /// The variants (indices) that use it.
    pub variants: Vec<usize>,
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
            PIPELINE_SECTIONS.iter().copied().chain(REGISTRY.iter().flat_map(|(s, _)| s.iter().copied())).collect();
        if let Some(key) = file.table.keys().find(|k| !known.contains(&k.as_str())) {
            let at = file.line_of(key).map_or(String::new(), |l| format!(" (line {l})"));
            bail!("unknown section `{key}`{at}: expected one of {}", known.join(", "));
        }
        // Built from the file as written, so that errors keep its line numbers.
        let base = build_stages(&file)?;
        let names: Vec<String> = base.iter().map(|s| s.name().to_string()).collect();
        let slurm = slurm::SlurmSection::parse(&file.table, &names.iter().map(String::as_str).collect::<Vec<_>>())?;
        let mut base = Some(base);
        let mut per_variant = Vec::new();
        for settings in sweep::variants(&file)? {
            if settings.is_empty() {
                // Without a sweep the one variant is the file as written.
                per_variant.push((settings, base.take().expect("one variant without settings")));
                continue;
            }
            let label = sweep::label(&settings);
            let stages = build_stages(&sweep::apply(&file, &settings)?)
                .map_err(sweep::without_snippet)
                .with_context(|| format!("in sweep variant {label}"))?;
            anyhow::ensure!(
                stages.iter().map(|s| s.name()).eq(names.iter().map(String::as_str)),
                "sweep variant {label} has other stages than the pipeline without the sweep"
            );
            per_variant.push((settings, stages));
        }
        let mut pipeline = plan(name, per_variant);
        pipeline.slurm = slurm;
        Ok(pipeline)
    }

    /// The stage called `name` (of the first variant).
    pub fn stage(&self, name: &str) -> Result<&dyn Stage> {
        self.variants[0].runs.iter().map(|&r| self.runs[r].stage.as_ref()).find(|s| s.name() == name).with_context(
            || {
                let names: Vec<_> = self.stage_names();
                format!("unknown stage '{name}': expected one of {}", names.join(", "))
            },
        )
    }

    /// The stages' names, in order.
    pub fn stage_names(&self) -> Vec<&str> {
        self.variants[0].runs.iter().map(|&r| self.runs[r].stage.name()).collect()
    }

    /// Keeps only the variants `keep` (indices, in order) and the runs they use.
    pub fn restrict(&mut self, keep: &[usize]) {
        let used: Vec<bool> =
            (0..self.runs.len()).map(|r| keep.iter().any(|&v| self.variants[v].runs.contains(&r))).collect();
        let mut new_index = vec![usize::MAX; self.runs.len()];
        let mut runs = Vec::new();
        for (i, mut run) in std::mem::take(&mut self.runs).into_iter().enumerate() {
            if used[i] {
                new_index[i] = runs.len();
                // A gathering run (the report) keeps the runs of the kept variants.
                run.inputs.retain(|_, r| new_index[*r] != usize::MAX);
                run.inputs.values_mut().for_each(|r| *r = new_index[*r]);
                run.variants =
                    keep.iter().enumerate().filter(|(_, v)| run.variants.contains(v)).map(|(j, _)| j).collect();
                runs.push(run);
            }
        }
        let mut variants: Vec<Option<Variant>> = std::mem::take(&mut self.variants).into_iter().map(Some).collect();
        self.variants = keep.iter().map(|&v| variants[v].take().expect("each kept once")).collect();
        for v in &mut self.variants {
            v.runs.iter_mut().for_each(|r| *r = new_index[*r]);
        }
        self.runs = runs;
    }

    /// Whether the file sweeps (more than one variant, or any setting).
    pub fn is_sweep(&self) -> bool {
        self.variants.len() > 1 || !self.variants[0].settings.is_empty()
    }
}

/// Every stage a pipeline file (without a sweep) defines, in dependency order, each input
/// checked to be one of them.
fn build_stages(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let mut stages: Vec<Box<dyn Stage>> = Vec::new();
    for (_, build) in REGISTRY {
        stages.extend(build(file)?);
    }
    for s in &stages {
        for input in s.inputs().iter().copied().chain(s.gathers()) {
            anyhow::ensure!(
                stages.iter().any(|t| t.name() == input),
                "stage {} reads {input}, which this pipeline does not have",
                s.name()
            );
        }
    }
    Ok(stages)
}

/// Merges the variants' stages into shared runs: a stage's identity is its name, resolved
/// config and the identities of its input runs, so a run is shared by exactly the variants
/// that would compute the same thing.
fn plan(experiment: String, per_variant: Vec<(sweep::Settings, Vec<Box<dyn Stage>>)>) -> Pipeline {
    let n_stages = per_variant[0].1.len();
    let mut identities: Vec<Vec<String>> = vec![Vec::new(); per_variant.len()];
    for (v, (_, stages)) in per_variant.iter().enumerate() {
        for stage in stages {
            let mut h = Sha256::new();
            h.update(stage.name().as_bytes());
            h.update([0]);
            h.update(serde_json::to_string(&stage.config()).expect("a config serialises").as_bytes());
            for input in stage.inputs() {
                let i = stages.iter().position(|s| s.name() == *input).expect("inputs were checked");
                h.update([0]);
                h.update(identities[v][i].as_bytes());
            }
            // A gathering stage reads every variant's runs: one run serves the whole sweep.
            if !stage.gathers().is_empty() {
                h.update(b"\0gathers every variant");
            }
            identities[v].push(format!("{:x}", h.finalize()));
        }
    }
    let mut variants: Vec<Variant> = per_variant
        .iter()
        .map(|(settings, _)| Variant { label: sweep::label(settings), settings: settings.clone(), runs: Vec::new() })
        .collect();
    let mut stages_of: Vec<Vec<Option<Box<dyn Stage>>>> =
        per_variant.into_iter().map(|(_, s)| s.into_iter().map(Some).collect()).collect();
    let mut runs: Vec<StageRun> = Vec::new();
    for s in 0..n_stages {
        // The distinct identities of this stage, in variant order.
        let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
        for (v, ids) in identities.iter().enumerate() {
            match groups.iter_mut().find(|(id, _)| *id == ids[s]) {
                Some((_, members)) => members.push(v),
                None => groups.push((ids[s].clone(), vec![v])),
            }
        }
        let labels = run_labels(&variants, &groups);
        for ((identity, members), label) in groups.iter().zip(labels) {
            let stage = stages_of[members[0]][s].take().expect("each stage is taken once");
            let name = stage.name().to_string();
            let id = match label {
                None => name.clone(),
                Some(l) if !l.is_empty() => format!("{name}@{l}"),
                Some(_) => format!("{name}@{}", &identity[..12]),
            };
            let v0 = &variants[members[0]];
            let inputs = if stage.gathers().is_empty() {
                stage
                    .inputs()
                    .iter()
                    .map(|input| {
                        let r = v0.runs.iter().copied().find(|&r| runs[r].stage.name() == *input);
                        (input.to_string(), r.expect("inputs come first"))
                    })
                    .collect()
            } else {
                gathered(&runs, &stage.gathers())
            };
            for &v in members {
                variants[v].runs.push(runs.len());
            }
            runs.push(StageRun { id, stage, inputs, variants: members.clone() });
        }
    }
    Pipeline { experiment, variants, runs, slurm: Default::default() }
}

/// Every run of the `stages` so far, keyed by run id: a gathering stage's inputs.
pub(crate) fn gathered(runs: &[StageRun], stages: &[&str]) -> BTreeMap<String, usize> {
    runs.iter().enumerate().filter(|(_, r)| stages.contains(&r.stage.name())).map(|(i, r)| (r.id.clone(), i)).collect()
}

/// The label of each run of one stage: `None` when all variants share it; otherwise the
/// settings its variants have in common, restricted to the keys whose values tell the runs
/// apart (empty where that does not make the labels unique).
fn run_labels(variants: &[Variant], groups: &[(String, Vec<usize>)]) -> Vec<Option<String>> {
    if groups.len() == 1 {
        return vec![None];
    }
    let common = |members: &[usize]| -> sweep::Settings {
        let first = &variants[members[0]].settings;
        first.iter().filter(|kv| members.iter().all(|&m| variants[m].settings.contains(kv))).cloned().collect()
    };
    let commons: Vec<sweep::Settings> = groups.iter().map(|(_, m)| common(m)).collect();
    let telling = |key: &str| {
        let values: Vec<Option<&toml::Value>> =
            commons.iter().map(|c| c.iter().find(|(k, _)| k == key).map(|(_, v)| v)).collect();
        values.iter().any(|v| *v != values[0])
    };
    let labels: Vec<String> = commons
        .iter()
        .map(|c| sweep::label(&c.iter().filter(|(k, _)| telling(k)).cloned().collect::<Vec<_>>()))
        .collect();
    let unique = labels.iter().all(|l| !l.is_empty() && labels.iter().filter(|m| *m == l).count() == 1);
    labels.into_iter().map(|l| Some(if unique { l } else { String::new() })).collect()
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
        let names: Vec<&str> = p.stage_names();
        assert_eq!(names, ["collect_train", "collect_test", "train", "encode", "probe", "nfq", "viz"]);
        for (i, run) in p.runs.iter().enumerate() {
            assert_eq!(run.id, run.stage.name(), "without a sweep a run is its stage");
            for input in run.stage.inputs() {
                assert!(names[..i].contains(input), "{} reads {input}, which comes later", run.id);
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
