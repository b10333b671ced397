//! The import config (`pve import --config source.toml`, or a pipeline's `[import]`): which
//! files, which topic carries the camera, which fields are the action, the true state for the
//! probe and the reward, and how log time becomes control steps.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};

use super::image::Crop;
use super::path::FieldPath;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportConfig {
    /// The task's name, recorded in the dataset (reports and figures show it).
    pub name: String,
    /// MCAP files, or directories (a rosbag2 bag): every `.mcap` inside, in name order.
    /// Relative paths are relative to the config file.
    #[serde(default)]
    pub files: Vec<PathBuf>,
    /// Seconds between control steps: ticks at this period over each file's log time, from its
    /// first frame.
    pub period: f64,
    /// Which clock aligns the topics: `log` (each message's log time, when the recorder got it)
    /// or `header` (the stamp in the message, `header.stamp` or Foxglove's `timestamp`, when
    /// the sensor took it; log time for messages without one, as the report shows per topic).
    #[serde(default)]
    pub time: TimeSource,
    /// Steps per episode: each unbroken run of ticks is cut into episodes of this length.
    #[serde(default = "default_steps")]
    pub steps: u32,
    /// Side of the square training frames, pixels.
    #[serde(default = "default_size")]
    pub size: u32,
    /// `[x, y, width, height]` of the input frame to keep; default: the centred square.
    #[serde(default)]
    pub crop: Option<Crop>,
    /// A tick whose latest frame, action, target or reward is older than this (seconds) is
    /// dropped, and ends the run of ticks (an episode never spans a gap in the log). Default:
    /// two periods (a camera at half the control rate still fills every tick).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gap: Option<f64>,
    #[serde(default = "default_episodes_per_file")]
    pub episodes_per_file: u32,
    /// Decode JPEG frames at a reduced DCT scale (1/2, 1/4, 1/8) when the crop stays at least
    /// `size` pixels: several times faster on large frames, a slightly different low-pass than
    /// the area filter alone (false: full decode, then the area filter).
    #[serde(default = "default_true")]
    pub jpeg_scaling: bool,
    /// The camera's name in the dataset (its topic becomes `/camera/<camera>`).
    #[serde(default = "default_camera")]
    pub camera: String,
    /// Skip corrupt chunks (and the unreadable tail of a truncated file), counting them,
    /// instead of stopping with an error.
    #[serde(default)]
    pub skip_corrupt: bool,
    pub image: ImageSource,
    pub action: ActionSource,
    /// True-state values recorded with every step, for the probe.
    #[serde(default)]
    pub targets: Vec<TargetSource>,
    #[serde(default)]
    pub reward: Option<FieldSource>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSource {
    #[default]
    Log,
    Header,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSource {
    pub topic: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSource {
    pub topic: String,
    /// One field path per action dimension (`linear.x`, `data[0]`, `effort[1]`).
    pub fields: Vec<String>,
    /// The action's range, recorded in the dataset; default: the range seen in the log.
    #[serde(default)]
    pub bounds: Option<(f64, f64)>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetSource {
    pub name: String,
    pub topic: String,
    pub field: String,
    /// A function applied to the value: `cos` or `sin` (a joint angle as the probe's
    /// cos θ / sin θ targets).
    #[serde(default)]
    pub apply: Option<Apply>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Apply {
    Cos,
    Sin,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSource {
    pub topic: String,
    pub field: String,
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
fn default_true() -> bool {
    true
}
fn default_camera() -> String {
    "camera".into()
}

fn is_name(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

impl ImportConfig {
    /// Reads a config file; relative file paths become relative to its directory.
    pub fn load(path: &Path) -> Result<ImportConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let cfg: ImportConfig =
            toml::from_str(&text).with_context(|| format!("{}: not a valid import config", path.display()))?;
        Ok(cfg.relative_to(path.parent().unwrap_or(Path::new("."))))
    }

    pub fn relative_to(mut self, dir: &Path) -> ImportConfig {
        for f in &mut self.files {
            if f.is_relative() {
                *f = dir.join(&*f);
            }
        }
        self
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(is_name(&self.name), "name = '{}': expected letters, digits, '_' or '-'", self.name);
        ensure!(is_name(&self.camera), "camera = '{}': expected letters, digits, '_' or '-'", self.camera);
        ensure!(!self.files.is_empty(), "files: no input files given");
        ensure!(self.period > 0.0 && self.period.is_finite(), "period = {}: expected seconds > 0", self.period);
        ensure!(self.gap_s() > 0.0 && self.gap_s().is_finite(), "gap = {}: expected seconds > 0", self.gap_s());
        ensure!((2..=100_000).contains(&self.steps), "steps = {}: expected 2 to 100000", self.steps);
        crate::data::sim::check_size(self.size as usize).context("size")?;
        ensure!(
            (1..=100_000).contains(&self.episodes_per_file),
            "episodes_per_file = {}: expected 1 to 100000",
            self.episodes_per_file
        );
        if let Some(c) = self.crop {
            ensure!(c[2] > 0 && c[3] > 0, "crop = {c:?}: width and height must be > 0");
        }
        ensure!(!self.action.fields.is_empty(), "action.fields: give at least one field path");
        for f in &self.action.fields {
            FieldPath::parse(f).context("action.fields")?;
        }
        if let Some((lo, hi)) = self.action.bounds {
            ensure!(lo < hi, "action.bounds = [{lo}, {hi}]: expected low < high");
        }
        for (i, t) in self.targets.iter().enumerate() {
            ensure!(is_name(&t.name), "targets[{i}].name = '{}': expected letters, digits, '_' or '-'", t.name);
            ensure!(
                !self.targets[..i].iter().any(|u| u.name == t.name),
                "targets[{i}].name = '{}' is listed twice",
                t.name
            );
            FieldPath::parse(&t.field).with_context(|| format!("targets[{i}].field"))?;
        }
        if let Some(r) = &self.reward {
            FieldPath::parse(&r.field).context("reward.field")?;
        }
        Ok(())
    }

    /// The gap in seconds (two periods unless set).
    pub fn gap_s(&self) -> f64 {
        self.gap.unwrap_or(2.0 * self.period)
    }

    /// The MCAP files to read, in order: directories expand to their `.mcap` files by name.
    pub fn input_files(&self) -> Result<Vec<PathBuf>> {
        let mut out = Vec::new();
        for f in &self.files {
            if f.is_dir() {
                let mut inside: Vec<PathBuf> = std::fs::read_dir(f)
                    .with_context(|| format!("cannot list {}", f.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                    .collect();
                inside.sort();
                ensure!(!inside.is_empty(), "{}: a directory without .mcap files", f.display());
                out.extend(inside);
            } else {
                ensure!(f.is_file(), "{}: no such file", f.display());
                out.push(f.clone());
            }
        }
        Ok(out)
    }
}
