//! One MCAP file of episodes: the on-disk contract described in `schemas/README.md`.
//!
//! Per step, four messages share one log_time: the camera image (`foxglove.RawImage` on
//! `/camera/<name>`), `pve.State` on `/state`, `pve.Action` on `/action` and `pve.Reward` on
//! `/reward`. A metadata record named `pve` describes the file (see [`FileInfo`]).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions};
use prost::Message;

use crate::data::episode::Episode;
use crate::data::proto::{descriptor_set, foxglove, pve};
use crate::data::task::{Task, TaskInfo};

pub const FORMAT: &str = "pve-episodes/1";
pub const STATE_TOPIC: &str = "/state";
pub const ACTION_TOPIC: &str = "/action";
pub const REWARD_TOPIC: &str = "/reward";
pub const METADATA_NAME: &str = "pve";
/// The `source` metadata value of files `pve import` writes (absent in collected files).
pub const SOURCE_IMPORT: &str = "import";

pub fn camera_topic(camera: &str) -> String {
    format!("/camera/{camera}")
}

/// What the `pve` metadata record of every file says (all values stored as strings).
#[derive(Clone, Debug, PartialEq)]
pub struct FileInfo {
    /// A built-in task (collected) or a recorded one (imported: `task.builtin` is None).
    pub task: TaskInfo,
    pub camera: String,
    pub size: usize,
    pub steps: usize,
    /// The collect arguments (or the import config) this file is part of, as JSON.
    pub collect: String,
    pub seed: u64,
    pub file_index: u32,
    pub first_episode: u32,
    pub episodes_in_file: u32,
    pub nq: usize,
    pub nv: usize,
    pub action_bounds: (f64, f64),
    /// The simulator's timestep (imported: the control period, with one substep).
    pub physics_timestep: f64,
    pub substeps: usize,
    pub pve_version: String,
    pub mujoco_version: String,
}

impl FileInfo {
    /// Control step in nanoseconds: the spacing of log_time between steps.
    pub fn control_dt_ns(&self) -> u64 {
        (self.physics_timestep * 1e9).round() as u64 * self.substeps as u64
    }

    /// Seconds between steps.
    pub fn control_dt(&self) -> f64 {
        self.physics_timestep * self.substeps as f64
    }

    fn to_map(&self) -> BTreeMap<String, String> {
        let t = &self.task;
        let (lo, hi) = self.action_bounds;
        let mut kv = vec![
            ("format", FORMAT.to_string()),
            ("task", t.name.clone()),
            ("camera", self.camera.clone()),
            ("size", self.size.to_string()),
            ("steps", self.steps.to_string()),
            ("seed", self.seed.to_string()),
            ("collect", self.collect.clone()),
            ("file_index", self.file_index.to_string()),
            ("first_episode", self.first_episode.to_string()),
            ("episodes_in_file", self.episodes_in_file.to_string()),
            ("nq", self.nq.to_string()),
            ("nv", self.nv.to_string()),
            ("action_dim", t.action_dim.to_string()),
            ("action_bounds", format!("{lo},{hi}")),
            ("targets", t.targets.join(",")),
            ("physics_timestep", self.physics_timestep.to_string()),
            ("substeps", self.substeps.to_string()),
            ("control_dt", self.control_dt().to_string()),
            ("pve_version", self.pve_version.clone()),
            ("mujoco_version", self.mujoco_version.clone()),
        ];
        if t.builtin.is_none() {
            kv.push(("source", SOURCE_IMPORT.to_string()));
        }
        kv.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
    }

    fn from_map(m: &BTreeMap<String, String>) -> Result<FileInfo> {
        let get = |k: &str| m.get(k).with_context(|| format!("metadata 'pve' lacks key '{k}'"));
        fn parse<T: std::str::FromStr>(k: &str, v: &str) -> Result<T> {
            v.parse().map_err(|_| anyhow::anyhow!("metadata 'pve' key '{k}': cannot parse '{v}'"))
        }
        let format = get("format")?;
        ensure!(format == FORMAT, "metadata 'pve': format '{format}', expected '{FORMAT}'");
        let num = |k: &str| -> Result<u64> { parse(k, get(k)?) };
        let name = get("task")?;
        let task = match m.get("source").map(String::as_str) {
            None => TaskInfo::from(name.parse::<Task>()?),
            Some(SOURCE_IMPORT) => TaskInfo {
                name: name.clone(),
                builtin: None,
                action_dim: num("action_dim")? as usize,
                targets: get("targets")?.split(',').filter(|s| !s.is_empty()).map(str::to_string).collect(),
            },
            Some(other) => bail!("metadata 'pve' key 'source': '{other}', expected '{SOURCE_IMPORT}' or none"),
        };
        let bounds = get("action_bounds")?;
        let action_bounds = bounds
            .split_once(',')
            .and_then(|(lo, hi)| Some((lo.parse().ok()?, hi.parse().ok()?)))
            .with_context(|| format!("metadata 'pve' key 'action_bounds': cannot parse '{bounds}'"))?;
        let info = FileInfo {
            task,
            camera: get("camera")?.clone(),
            size: num("size")? as usize,
            steps: num("steps")? as usize,
            collect: get("collect")?.clone(),
            seed: num("seed")?,
            file_index: num("file_index")? as u32,
            first_episode: num("first_episode")? as u32,
            episodes_in_file: num("episodes_in_file")? as u32,
            nq: num("nq")? as usize,
            nv: num("nv")? as usize,
            action_bounds,
            physics_timestep: parse("physics_timestep", get("physics_timestep")?)?,
            substeps: num("substeps")? as usize,
            pve_version: get("pve_version")?.clone(),
            mujoco_version: get("mujoco_version")?.clone(),
        };
        if let Some(t) = info.task.builtin {
            t.camera(&info.camera)?;
        }
        Ok(info)
    }
}

/// Writes `episodes` (consecutive ids from `info.first_episode`) to `path`, atomically.
pub fn write(path: &Path, info: &FileInfo, episodes: &[Episode]) -> Result<()> {
    crate::io::atomic::write_atomically(path, |tmp| write_to(tmp, info, episodes))
}

fn write_to(path: &Path, info: &FileInfo, episodes: &[Episode]) -> Result<()> {
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w =
        WriteOptions::new().compression(Some(Compression::Zstd)).create(BufWriter::with_capacity(1 << 20, file))?;
    let task = &info.task;

    let image_schema = w.add_schema("foxglove.RawImage", "protobuf", &descriptor_set("foxglove/RawImage.proto"))?;
    let episode_fds = descriptor_set("pve/episode.proto");
    let state_schema = w.add_schema("pve.State", "protobuf", &episode_fds)?;
    let action_schema = w.add_schema("pve.Action", "protobuf", &episode_fds)?;
    let reward_schema = w.add_schema("pve.Reward", "protobuf", &episode_fds)?;
    let meta = |kv: &[(&str, String)]| -> BTreeMap<String, String> {
        kv.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
    };
    let (lo, hi) = info.action_bounds;
    let image_ch = w.add_channel(image_schema, &camera_topic(&info.camera), "protobuf", &BTreeMap::new())?;
    let state_ch =
        w.add_channel(state_schema, STATE_TOPIC, "protobuf", &meta(&[("targets", task.targets.join(","))]))?;
    let action_ch = w.add_channel(
        action_schema,
        ACTION_TOPIC,
        "protobuf",
        &meta(&[("bounds", format!("{lo},{hi}")), ("dim", task.action_dim.to_string())]),
    )?;
    let reward_ch = w.add_channel(reward_schema, REWARD_TOPIC, "protobuf", &BTreeMap::new())?;

    let dt = info.control_dt_ns();
    let mut buf = Vec::new();
    for (i, ep) in episodes.iter().enumerate() {
        ensure!(ep.id == info.first_episode + i as u32, "episode ids must be consecutive");
        ensure!(ep.steps == info.steps && ep.size == info.size, "episode {} has another shape", ep.id);
        for t in 0..ep.steps {
            let log_time = (ep.id as u64 * ep.steps as u64 + t as u64) * dt;
            let header =
                |channel_id| MessageHeader { channel_id, sequence: t as u32, log_time, publish_time: log_time };
            let (episode, step) = (ep.id, t as u32);
            let image = foxglove::RawImage {
                timestamp: Some(prost_types::Timestamp {
                    seconds: (log_time / 1_000_000_000) as i64,
                    nanos: (log_time % 1_000_000_000) as i32,
                }),
                frame_id: info.camera.clone(),
                width: ep.size as u32,
                height: ep.size as u32,
                encoding: "rgb8".into(),
                step: ep.size as u32 * 3,
                data: ep.image(t).to_vec(),
                pve_episode: episode,
                pve_step: step,
            };
            put(&mut w, &mut buf, &header(image_ch), &image)?;
            let state = pve::State {
                episode,
                step,
                time: ep.time[t],
                qpos: ep.qpos(t).to_vec(),
                qvel: ep.qvel(t).to_vec(),
                targets: ep.target(t).to_vec(),
            };
            put(&mut w, &mut buf, &header(state_ch), &state)?;
            put(&mut w, &mut buf, &header(action_ch), &pve::Action { episode, step, values: ep.action(t).to_vec() })?;
            put(&mut w, &mut buf, &header(reward_ch), &pve::Reward { episode, step, value: ep.rewards[t] })?;
        }
    }
    w.write_metadata(&Metadata { name: METADATA_NAME.into(), metadata: info.to_map() })?;
    w.finish()?;
    let file = w.into_inner().into_inner().map_err(|e| e.into_error())?;
    file.sync_all()?;
    Ok(())
}

fn put<W: Write + std::io::Seek>(
    w: &mut mcap::Writer<W>,
    buf: &mut Vec<u8>,
    header: &MessageHeader,
    msg: &impl Message,
) -> Result<()> {
    buf.clear();
    msg.encode(buf)?;
    w.write_to_known_channel(header, buf)?;
    Ok(())
}

/// Reads a whole episode file back, checking it against its own metadata.
pub fn read(path: &Path) -> Result<(FileInfo, Vec<Episode>)> {
    let buf = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    read_bytes(&buf).with_context(|| format!("{}: not a valid pve episode file", path.display()))
}

/// Reads only the `pve` metadata record (and checks the channels), without decoding messages.
pub fn read_info(path: &Path) -> Result<FileInfo> {
    let buf = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    info_of(&buf).with_context(|| format!("{}: not a valid pve episode file", path.display()))
}

/// Whether `path` is an MCAP file with a readable summary that indexes a `pve` metadata record
/// (written by pve, whatever else may be wrong with it).
pub fn has_pve_metadata(path: &Path) -> bool {
    let Ok(buf) = std::fs::read(path) else { return false };
    matches!(mcap::Summary::read(&buf), Ok(Some(s)) if s.metadata_indexes.iter().any(|m| m.name == METADATA_NAME))
}

fn info_of(buf: &[u8]) -> Result<FileInfo> {
    ensure!(buf.starts_with(mcap::MAGIC), "not an MCAP file (bad magic bytes)");
    let summary = match mcap::Summary::read(buf) {
        Ok(Some(s)) => s,
        Ok(None) => {
            bail!("MCAP file has no summary section (truncated, or written by another tool?)")
        }
        Err(e) => bail!("corrupt or truncated MCAP file: {e}"),
    };
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == METADATA_NAME)
        .context("no 'pve' metadata record: this MCAP file was not written by pve collect")?;
    let meta = mcap::read::metadata(buf, index).map_err(|e| anyhow::anyhow!("corrupt metadata record: {e}"))?;
    let info = FileInfo::from_map(&meta.metadata)?;

    // Every expected channel must carry the expected protobuf schema.
    let image_topic = camera_topic(&info.camera);
    let expected = [
        (image_topic.as_str(), "foxglove.RawImage"),
        (STATE_TOPIC, "pve.State"),
        (ACTION_TOPIC, "pve.Action"),
        (REWARD_TOPIC, "pve.Reward"),
    ];
    for (topic, schema) in expected {
        let ch =
            summary.channels.values().find(|c| c.topic == topic).with_context(|| format!("channel {topic} missing"))?;
        let found = ch.schema.as_ref().map(|s| (s.name.as_str(), s.encoding.as_str()));
        ensure!(
            found == Some((schema, "protobuf")) && ch.message_encoding == "protobuf",
            "channel {topic} has schema {found:?} and encoding '{}', expected protobuf '{schema}'",
            ch.message_encoding
        );
    }
    Ok(info)
}

fn read_bytes(buf: &[u8]) -> Result<(FileInfo, Vec<Episode>)> {
    let info = info_of(buf)?;
    let (n, first, steps, size) = (info.episodes_in_file as usize, info.first_episode, info.steps, info.size);
    let (adim, ntar) = (info.task.action_dim, info.task.targets.len());
    let frame = size * size * 3;
    let mut eps: Vec<Episode> = (0..n)
        .map(|i| Episode {
            id: first + i as u32,
            steps,
            size,
            nq: info.nq,
            nv: info.nv,
            action_dim: adim,
            n_targets: ntar,
            images: vec![0; steps * frame],
            time: vec![0.0; steps],
            qpos: vec![0.0; steps * info.nq],
            qvel: vec![0.0; steps * info.nv],
            targets: vec![0.0; steps * ntar],
            actions: vec![0.0; steps * adim],
            rewards: vec![0.0; steps],
        })
        .collect();
    // seen[kind][episode * steps + step]: each message exactly once.
    let mut seen = vec![vec![false; n * steps]; 4];
    let image_topic = camera_topic(&info.camera);
    let mut mark = |kind: usize, episode: u32, step: u32, what: &str| -> Result<(usize, usize)> {
        let (e, t) = ((episode as usize).wrapping_sub(first as usize), step as usize);
        ensure!(e < n && t < steps, "{what} message for episode {episode} step {step} outside this file's range");
        let slot = &mut seen[kind][e * steps + t];
        ensure!(!*slot, "duplicate {what} message for episode {episode} step {step}");
        *slot = true;
        Ok((e, t))
    };
    for msg in mcap::MessageStream::new(buf)? {
        let msg = msg.map_err(|e| anyhow::anyhow!("corrupt or truncated MCAP data: {e}"))?;
        let topic = msg.channel.topic.as_str();
        let data = msg.data.as_ref();
        if topic == image_topic {
            let m = foxglove::RawImage::decode(data).context("undecodable foxglove.RawImage")?;
            let (e, t) = mark(0, m.pve_episode, m.pve_step, "image")?;
            ensure!(
                m.encoding == "rgb8" && m.width as usize == size && m.height as usize == size && m.data.len() == frame,
                "image of episode {} step {t}: {}x{} '{}' with {} bytes, expected {size}x{size} rgb8",
                m.pve_episode,
                m.width,
                m.height,
                m.encoding,
                m.data.len()
            );
            eps[e].images[t * frame..(t + 1) * frame].copy_from_slice(&m.data);
        } else if topic == STATE_TOPIC {
            let m = pve::State::decode(data).context("undecodable pve.State")?;
            let (e, t) = mark(1, m.episode, m.step, "state")?;
            ensure!(
                m.qpos.len() == info.nq && m.qvel.len() == info.nv && m.targets.len() == ntar,
                "state of episode {} step {t} has the wrong number of values",
                m.episode
            );
            let ep = &mut eps[e];
            ep.time[t] = m.time;
            ep.qpos[t * info.nq..(t + 1) * info.nq].copy_from_slice(&m.qpos);
            ep.qvel[t * info.nv..(t + 1) * info.nv].copy_from_slice(&m.qvel);
            ep.targets[t * ntar..(t + 1) * ntar].copy_from_slice(&m.targets);
        } else if topic == ACTION_TOPIC {
            let m = pve::Action::decode(data).context("undecodable pve.Action")?;
            let (e, t) = mark(2, m.episode, m.step, "action")?;
            ensure!(
                m.values.len() == adim,
                "action of episode {} step {t} has {} values, expected {adim}",
                m.episode,
                m.values.len()
            );
            eps[e].actions[t * adim..(t + 1) * adim].copy_from_slice(&m.values);
        } else if topic == REWARD_TOPIC {
            let m = pve::Reward::decode(data).context("undecodable pve.Reward")?;
            let (e, t) = mark(3, m.episode, m.step, "reward")?;
            eps[e].rewards[t] = m.value;
        }
    }
    for (kind, what) in ["image", "state", "action", "reward"].iter().enumerate() {
        if let Some(i) = seen[kind].iter().position(|s| !s) {
            bail!("missing {what} message for episode {} step {}", first as usize + i / steps, i % steps);
        }
    }
    Ok((info, eps))
}
