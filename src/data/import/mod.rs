//! `pve import`: recorded MCAP logs (rosbag2 bags, Foxglove recordings) to the dataset
//! directory `pve collect` writes, so train, encode, probe and viz run on them unchanged.
//!
//! Each file is read twice. The first pass reads the frames' times and every scalar the
//! config names (action, targets, reward); control ticks at `period` over the file's time,
//! from its first frame, take the latest frame and the latest value of each at or before the
//! tick. A tick where one is missing or older than `gap` is dropped, and ends the run of ticks;
//! each run is cut into episodes of `steps` ticks. The second pass decodes only the frames the
//! kept ticks use, in parallel, into `size` x `size` RGB.

pub mod codec;
pub mod config;
pub mod image;
pub mod path;
pub mod ros2msg;

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use rayon::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::data::dataset::{self, DatasetInfo, ImportInfo, ManifestRow};
use crate::data::episode::Episode;
use crate::data::mcap_file::{self, FileInfo};
use crate::data::task::TaskInfo;
pub use codec::Codec;
pub use config::{Apply, ImportConfig, TimeSource};
use image::ImageKind;
use path::FieldPath;

/// Per topic: what was read and what the dataset uses.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TopicReport {
    pub roles: Vec<String>,
    /// The clock its messages were aligned by: "log time" or "header stamp".
    pub time: String,
    pub schema: String,
    pub encoding: String,
    pub read: u64,
    /// Messages at least one kept tick takes.
    pub used: u64,
    pub first_ns: u64,
    pub last_ns: u64,
}

impl TopicReport {
    pub fn rate_hz(&self) -> f64 {
        if self.read < 2 || self.last_ns <= self.first_ns {
            return 0.0;
        }
        (self.read - 1) as f64 / ((self.last_ns - self.first_ns) as f64 * 1e-9)
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct ImportReport {
    pub files: usize,
    pub episodes: usize,
    pub frames: usize,
    pub ticks: u64,
    /// Ticks dropped, by reason.
    pub dropped: BTreeMap<String, u64>,
    pub topics: BTreeMap<String, TopicReport>,
    /// Corrupt chunks skipped, and truncated file tails, with `skip_corrupt`.
    pub skipped: Vec<String>,
    /// Wall time (not written: the report's bytes follow from the config and the logs).
    #[serde(skip)]
    pub seconds: f64,
}

/// The values of one scalar source over a file: (log time, values), in log-time order.
type Stream = Vec<(u64, Vec<f64>)>;

/// A scalar source: a topic and the field paths read from each of its messages.
struct Source {
    what: String,
    topic: String,
    fields: Vec<FieldPath>,
    apply: Option<Apply>,
}

/// A kept tick: the frame it shows (index among the file's frames) and its values.
struct Tick {
    time: u64,
    frame: usize,
    /// Per source, the index of the message its values come from.
    sources: Vec<usize>,
    action: Vec<f64>,
    targets: Vec<f64>,
    reward: f64,
}

/// One file's messages in file order, chunk by chunk; corrupt chunks (and a truncated tail)
/// are errors, or skipped and recorded with `skip_corrupt`.
fn for_each_message(
    buf: &[u8],
    file: &Path,
    skip_corrupt: bool,
    skipped: &mut Vec<String>,
    mut f: impl FnMut(&mcap::Message) -> Result<()>,
) -> Result<()> {
    let hint = "(import what is readable with --skip-corrupt)";
    ensure!(buf.starts_with(mcap::MAGIC), "{}: not an MCAP file (bad magic bytes)", file.display());
    let summary = mcap::Summary::read(buf).ok().flatten();
    match summary {
        Some(s) if !s.chunk_indexes.is_empty() => {
            let mut chunks = s.chunk_indexes.clone();
            chunks.sort_by_key(|c| c.chunk_start_offset);
            for c in &chunks {
                let messages: Result<Vec<mcap::Message>, _> = s.stream_chunk(buf, c).and_then(|m| m.collect());
                match messages {
                    Ok(ms) => ms.iter().try_for_each(&mut f)?,
                    Err(e) if skip_corrupt => skipped.push(format!(
                        "{}: chunk at byte {} ({} to {} ns): {e}",
                        file.display(),
                        c.chunk_start_offset,
                        c.message_start_time,
                        c.message_end_time
                    )),
                    Err(e) => bail!(
                        "{}: corrupt chunk at byte {} (log time {} to {} ns): {e} {hint}",
                        file.display(),
                        c.chunk_start_offset,
                        c.message_start_time,
                        c.message_end_time
                    ),
                }
            }
        }
        _ => {
            // No summary (a truncated or unindexed file): read from the start as far as it goes.
            let mut n = 0u64;
            for m in mcap::MessageStream::new(buf).with_context(|| format!("{}: unreadable MCAP", file.display()))? {
                match m {
                    Ok(m) => {
                        n += 1;
                        f(&m)?;
                    }
                    Err(e) if skip_corrupt => {
                        skipped.push(format!("{}: unreadable after {n} messages: {e}", file.display()));
                        break;
                    }
                    Err(e) => bail!("{}: corrupt or truncated after {n} messages: {e} {hint}", file.display()),
                }
            }
        }
    }
    Ok(())
}

/// The channels' codecs, built on first sight (channel ids are per file).
#[derive(Default)]
struct Codecs(HashMap<u16, Codec>);

impl Codecs {
    fn get(&mut self, ch: &mcap::Channel, file: &Path) -> Result<&Codec> {
        if !self.0.contains_key(&ch.id) {
            let schema = ch.schema.as_ref().map(|s| (s.name.as_str(), s.encoding.as_str(), s.data.as_ref()));
            let codec = Codec::new(&ch.message_encoding, schema)
                .with_context(|| format!("{}: topic {}", file.display(), ch.topic))?;
            self.0.insert(ch.id, codec);
        }
        Ok(&self.0[&ch.id])
    }
}

fn schema_name(ch: &mcap::Channel) -> String {
    ch.schema.as_ref().map_or("(none)".into(), |s| s.name.clone())
}

/// The latest of `items` (sorted by `time`) at or before `tick`, searching on from `*ptr`,
/// which is left at its index.
fn latest<T>(items: &[T], time: impl Fn(&T) -> u64, ptr: &mut usize, tick: u64) -> Option<u64> {
    if items.get(*ptr).is_none_or(|x| time(x) > tick) {
        return None;
    }
    while items.get(*ptr + 1).is_some_and(|x| time(x) <= tick) {
        *ptr += 1;
    }
    Some(time(&items[*ptr]))
}

/// Imports `cfg`'s files into the dataset directory `out` (an empty or new directory).
pub fn import(cfg: &ImportConfig, out: &Path) -> Result<ImportReport> {
    cfg.validate()?;
    let start = Instant::now();
    let files = cfg.input_files()?;
    let sources = sources(cfg)?;
    let mut report = ImportReport { files: files.len(), ..Default::default() };
    report.topics.entry(cfg.image.topic.clone()).or_default().roles.push("image".into());
    for s in &sources {
        report.topics.entry(s.topic.clone()).or_default().roles.push(s.what.clone());
    }
    let mut episodes: Vec<Episode> = Vec::new();
    let mut hashes = Vec::new();
    for file in &files {
        let handle = std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
        // Safety: the map is read-only and lives for this iteration; a log changed by another
        // process while it is imported is outside what an import can promise (as for a read).
        let buf = unsafe { memmap2::Mmap::map(&handle) }.with_context(|| format!("cannot map {}", file.display()))?;
        hashes.push(serde_json::json!({
            "file": file.display().to_string(),
            "bytes": buf.len(),
            "sha256": format!("{:x}", Sha256::digest(&buf)),
        }));
        let scan = scan(&buf, file, cfg, &sources, &mut report)?;
        let runs = ticks(&scan, cfg, &sources, &mut report);
        let dest = cut_episodes(&runs, cfg, &sources, scan.frames.len(), &mut episodes, &mut report);
        decode_frames(&buf, file, cfg, &scan, &dest, &mut episodes)?;
    }
    ensure!(
        !episodes.is_empty(),
        "no episode of {} steps could be formed: {} ticks, dropped: {}",
        cfg.steps,
        report.ticks,
        report.dropped.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
    );
    report.episodes = episodes.len();
    report.frames = episodes.len() * cfg.steps as usize;
    write_dataset(cfg, out, &episodes, hashes, &report)?;
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// The scalar sources the config names: the action, each target, the reward (in that order).
fn sources(cfg: &ImportConfig) -> Result<Vec<Source>> {
    let one = |what: String, topic: &str, field: &str, apply| -> Result<Source> {
        Ok(Source { what, topic: topic.to_string(), fields: vec![FieldPath::parse(field)?], apply })
    };
    let mut out = vec![Source {
        what: "action".into(),
        topic: cfg.action.topic.clone(),
        fields: cfg.action.fields.iter().map(|f| FieldPath::parse(f)).collect::<Result<_>>()?,
        apply: None,
    }];
    for t in &cfg.targets {
        out.push(one(format!("target {}", t.name), &t.topic, &t.field, t.apply)?);
    }
    if let Some(r) = &cfg.reward {
        out.push(one("reward".into(), &r.topic, &r.field, None)?);
    }
    Ok(out)
}

/// Where messages carry the time their data was taken: ROS 2's `header.stamp`, Foxglove's
/// `timestamp` (protobuf, then JSON field names).
const STAMPS: [(&str, &str); 3] = [
    ("header.stamp.sec", "header.stamp.nanosec"),
    ("timestamp.seconds", "timestamp.nanos"),
    ("timestamp.sec", "timestamp.nsec"),
];

/// The [`STAMPS`] a channel's schema has (all of them for JSON, which has no schema: each
/// message is tried), found once per channel.
fn stamp_candidates(codec: &Codec, stamps: &[(FieldPath, FieldPath)]) -> Vec<usize> {
    (0..stamps.len()).filter(|&i| codec.check(&stamps[i].0).is_ok() && codec.check(&stamps[i].1).is_ok()).collect()
}

/// A message's stamp in nanoseconds, from the first of `candidates` it carries.
fn stamp(msg: &codec::Decoded, stamps: &[(FieldPath, FieldPath)], candidates: &[usize]) -> Result<Option<u64>> {
    for &i in candidates {
        let (s, n) = &stamps[i];
        let (Ok(sec), Ok(nsec)) = (msg.num(s), msg.num(n)) else { continue };
        ensure!(sec >= 0.0 && nsec >= 0.0, "negative header stamp {sec} s {nsec} ns");
        return Ok(Some(sec as u64 * 1_000_000_000 + nsec as u64));
    }
    Ok(None)
}

/// What the first pass over a file finds.
struct Scan {
    codecs: Codecs,
    image_kind: ImageKind,
    /// Log times of the image topic's messages, in file order.
    frames: Vec<u64>,
    /// Per source, its values over the file.
    streams: Vec<Stream>,
}

/// Pass 1: frame times and every source's values; checks each channel's schema and field
/// paths on first sight, per-topic log-time order, and that every topic is there.
fn scan(buf: &[u8], file: &Path, cfg: &ImportConfig, sources: &[Source], report: &mut ImportReport) -> Result<Scan> {
    let mut codecs = Codecs::default();
    let mut frames: Vec<u64> = Vec::new();
    let mut streams: Vec<Stream> = vec![Vec::new(); sources.len()];
    let mut last_time: HashMap<String, u64> = HashMap::new();
    // Per channel, on first sight: which stamps its schema has.
    let mut checked: HashMap<u16, Vec<usize>> = HashMap::new();
    let mut image_kind: Option<ImageKind> = None;
    let stamps: Vec<(FieldPath, FieldPath)> = STAMPS
        .iter()
        .map(|(s, n)| (FieldPath::parse(s).expect("valid"), FieldPath::parse(n).expect("valid")))
        .collect();
    for_each_message(buf, file, cfg.skip_corrupt, &mut report.skipped, |m| {
        let topic = m.channel.topic.as_str();
        let Some(t) = report.topics.get_mut(topic) else { return Ok(()) };
        let at = || format!("{}: topic {topic} at log time {} ns", file.display(), m.log_time);
        let codec = codecs.get(&m.channel, file)?;
        if !checked.contains_key(&m.channel.id) {
            let ctx = || format!("{}: topic {topic} (schema {})", file.display(), schema_name(&m.channel));
            if topic == cfg.image.topic {
                let kind = ImageKind::of_schema(&schema_name(&m.channel)).with_context(ctx)?;
                ensure!(
                    image_kind.is_none_or(|k| k == kind),
                    "{}: the image topic changes type between channels",
                    ctx()
                );
                image_kind = Some(kind);
            }
            for s in sources.iter().filter(|s| s.topic == topic) {
                for p in &s.fields {
                    codec.check(p).with_context(|| format!("{} for the {}", ctx(), s.what))?;
                }
            }
            t.schema = schema_name(&m.channel);
            t.encoding = m.channel.message_encoding.clone();
            checked.insert(m.channel.id, stamp_candidates(codec, &stamps));
        }
        let is_source = sources.iter().any(|s| s.topic == topic);
        let msg = match (is_source, cfg.time) {
            (true, _) | (false, TimeSource::Header) => Some(codec.decode(&m.data).with_context(at)?),
            _ => None,
        };
        let stamp = match (&msg, cfg.time) {
            (Some(msg), TimeSource::Header) => stamp(msg, &stamps, &checked[&m.channel.id]).with_context(at)?,
            _ => None,
        };
        let (time, clock) = stamp.map_or((m.log_time, "log time"), |s| (s, "header stamp"));
        match last_time.get_mut(topic) {
            Some(prev) => {
                ensure!(
                    time >= *prev,
                    "{}: {clock} goes backwards, from {prev} ns to {time} ns (expected messages in time order)",
                    at()
                );
                *prev = time;
            }
            None => {
                last_time.insert(topic.to_string(), time);
            }
        }
        if t.read == 0 {
            t.first_ns = time;
            t.time = clock.into();
        }
        t.read += 1;
        t.last_ns = time;
        if topic == cfg.image.topic {
            frames.push(time);
        }
        let Some(msg) = msg.filter(|_| is_source) else { return Ok(()) };
        for (s, stream) in sources.iter().zip(&mut streams).filter(|(s, _)| s.topic == topic) {
            let mut values = Vec::with_capacity(s.fields.len());
            for p in &s.fields {
                let v = msg.num(p).with_context(|| format!("{} ({})", at(), s.what))?;
                values.push(match s.apply {
                    Some(Apply::Cos) => v.cos(),
                    Some(Apply::Sin) => v.sin(),
                    None => v,
                });
            }
            stream.push((time, values));
        }
        Ok(())
    })?;
    let missing: Vec<&str> = std::iter::once(cfg.image.topic.as_str())
        .chain(sources.iter().map(|s| s.topic.as_str()))
        .filter(|t| !last_time.contains_key(*t))
        .collect();
    if !missing.is_empty() {
        let mut here = Vec::new();
        let _ = for_each_message(buf, file, true, &mut Vec::new(), |m| {
            if !here.contains(&m.channel.topic) {
                here.push(m.channel.topic.clone());
            }
            Ok(())
        });
        here.sort();
        bail!(
            "{}: no messages on topic {} (its topics: {})",
            file.display(),
            missing.join(", "),
            if here.is_empty() { "none".to_string() } else { here.join(", ") }
        );
    }
    Ok(Scan { codecs, image_kind: image_kind.expect("the image topic was seen"), frames, streams })
}

/// Control ticks over the file's log time, from its first frame, as runs of kept ticks: a
/// tick whose frame or source value is missing or older than the gap is dropped (counted by
/// reason) and ends the run.
fn ticks(scan: &Scan, cfg: &ImportConfig, sources: &[Source], report: &mut ImportReport) -> Vec<Vec<Tick>> {
    let period_ns = (cfg.period * 1e9).round() as u64;
    let gap_ns = (cfg.gap_s() * 1e9).round() as u64;
    let (t0, end) = (scan.frames[0], *scan.frames.last().expect("frames"));
    let mut runs: Vec<Vec<Tick>> = vec![Vec::new()];
    let mut frame_ptr = 0;
    let mut ptrs = vec![0usize; sources.len()];
    for tick in (0..).map(|k| t0 + k * period_ns).take_while(|&t| t <= end) {
        report.ticks += 1;
        let mut why: Option<String> = None;
        match latest(&scan.frames, |t| *t, &mut frame_ptr, tick) {
            None => why = Some("no frame yet".into()),
            Some(t) if tick - t > gap_ns => why = Some("frame older than gap".into()),
            _ => {}
        }
        let mut values = Vec::with_capacity(sources.len());
        for (s, (stream, ptr)) in sources.iter().zip(scan.streams.iter().zip(ptrs.iter_mut())) {
            match latest(stream, |v| v.0, ptr, tick) {
                None => {
                    why.get_or_insert_with(|| format!("no {} yet", s.what));
                }
                Some(t) if tick - t > gap_ns => {
                    why.get_or_insert_with(|| format!("{} older than gap", s.what));
                }
                Some(_) => values.push(stream[*ptr].1.clone()),
            }
        }
        if let Some(why) = why {
            *report.dropped.entry(why).or_default() += 1;
            if !runs.last().expect("a run").is_empty() {
                runs.push(Vec::new());
            }
            continue;
        }
        let mut it = values.into_iter();
        let action = it.next().expect("the action comes first");
        let targets: Vec<f64> = (0..cfg.targets.len()).map(|_| it.next().expect("a target")[0]).collect();
        let reward = it.next().map_or(0.0, |r| r[0]);
        let tick = Tick { time: tick, frame: frame_ptr, sources: ptrs.clone(), action, targets, reward };
        runs.last_mut().expect("a run").push(tick);
    }
    runs
}

/// Cuts each run into episodes of `steps` ticks (appended to `episodes`, their frames still
/// blank); returns, per frame of the file, the (episode, step) slots that show it.
fn cut_episodes(
    runs: &[Vec<Tick>],
    cfg: &ImportConfig,
    sources: &[Source],
    n_frames: usize,
    episodes: &mut Vec<Episode>,
    report: &mut ImportReport,
) -> Vec<Vec<(usize, usize)>> {
    let (steps, size, n_targets, adim) =
        (cfg.steps as usize, cfg.size as usize, cfg.targets.len(), cfg.action.fields.len());
    let frame_len = size * size * 3;
    let mut dest: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n_frames];
    let mut used: BTreeMap<&str, std::collections::BTreeSet<usize>> = BTreeMap::new();
    for run in runs {
        let tail = run.len() % steps;
        if tail > 0 {
            *report.dropped.entry("tail shorter than steps".into()).or_default() += tail as u64;
        }
        for chunk in run.chunks_exact(steps) {
            let e = episodes.len();
            let mut ep = Episode {
                id: e as u32,
                steps,
                size,
                nq: 0,
                nv: 0,
                action_dim: adim,
                n_targets,
                images: vec![0; steps * frame_len],
                time: Vec::with_capacity(steps),
                qpos: Vec::new(),
                qvel: Vec::new(),
                targets: Vec::with_capacity(steps * n_targets),
                actions: Vec::with_capacity(steps * adim),
                rewards: Vec::with_capacity(steps),
            };
            for (t, tick) in chunk.iter().enumerate() {
                ep.time.push((tick.time - chunk[0].time) as f64 * 1e-9);
                ep.actions.extend_from_slice(&tick.action);
                ep.targets.extend_from_slice(&tick.targets);
                ep.rewards.push(tick.reward);
                dest[tick.frame].push((e, t));
                for (s, &i) in sources.iter().zip(&tick.sources) {
                    used.entry(s.topic.as_str()).or_default().insert(i);
                }
            }
            episodes.push(ep);
        }
    }
    let frames_used = dest.iter().filter(|d| !d.is_empty()).count();
    report.topics.get_mut(&cfg.image.topic).expect("image topic").used += frames_used as u64;
    for (topic, set) in used {
        report.topics.get_mut(topic).expect("source topic").used += set.len() as u64;
    }
    dest
}

/// Pass 2: decodes the frames the episodes use, a batch at a time, in parallel, into their slots.
fn decode_frames(
    buf: &[u8],
    file: &Path,
    cfg: &ImportConfig,
    scan: &Scan,
    dest: &[Vec<(usize, usize)>],
    episodes: &mut [Episode],
) -> Result<()> {
    let size = cfg.size as usize;
    let frame_len = size * size * 3;
    // (frame index, log time, message data, channel id)
    type Pending = Vec<(usize, u64, Vec<u8>, u16)>;
    let decode = |batch: &mut Pending, episodes: &mut [Episode]| -> Result<()> {
        let decoded: Vec<Result<Vec<u8>>> = batch
            .par_iter()
            .map(|(_, time, data, ch)| {
                let mut out = vec![0u8; frame_len];
                let msg = scan.codecs.0[ch].decode(data)?;
                image::frame(scan.image_kind, &msg, cfg.crop, size, cfg.jpeg_scaling, &mut out)
                    .with_context(|| format!("{}: topic {} at log time {time} ns", file.display(), cfg.image.topic))?;
                Ok(out)
            })
            .collect();
        for ((i, _, _, _), px) in batch.iter().zip(decoded) {
            let px = px?;
            for &(e, t) in &dest[*i] {
                episodes[e].images[t * frame_len..(t + 1) * frame_len].copy_from_slice(&px);
            }
        }
        batch.clear();
        Ok(())
    };
    let mut index = 0usize;
    let mut batch: Pending = Vec::new();
    for_each_message(buf, file, cfg.skip_corrupt, &mut Vec::new(), |m| {
        if m.channel.topic != cfg.image.topic {
            return Ok(());
        }
        if !dest[index].is_empty() {
            batch.push((index, m.log_time, m.data.to_vec(), m.channel.id));
        }
        index += 1;
        if batch.len() >= 256 {
            decode(&mut batch, episodes)?;
        }
        Ok(())
    })?;
    decode(&mut batch, episodes)
}

fn write_dataset(
    cfg: &ImportConfig,
    out: &Path,
    episodes: &[Episode],
    sources: Vec<serde_json::Value>,
    report: &ImportReport,
) -> Result<()> {
    let adim = cfg.action.fields.len();
    let bounds = cfg.action.bounds.unwrap_or_else(|| {
        let all = episodes.iter().flat_map(|e| e.actions.iter().copied());
        let m = crate::stats::Moments::of(all);
        (m.min, m.max)
    });
    let task = TaskInfo {
        name: cfg.name.clone(),
        builtin: None,
        action_dim: adim,
        targets: cfg.targets.iter().map(|t| t.name.clone()).collect(),
    };
    let mut recorded = serde_json::to_value(cfg)?;
    recorded["sources"] = serde_json::Value::Array(sources);
    let info = DatasetInfo {
        format: mcap_file::FORMAT.into(),
        collect: None,
        import: Some(ImportInfo {
            task: cfg.name.clone(),
            camera: cfg.camera.clone(),
            episodes: episodes.len() as u32,
            steps: cfg.steps,
            size: cfg.size,
            action_dim: adim,
            action_bounds: bounds,
            targets: task.targets.clone(),
            period: cfg.period,
            config: recorded.clone(),
        }),
        pve_version: crate::PVE_VERSION.into(),
        mujoco_version: "none".into(),
    };
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::io::atomic::write_bytes(&out.join(dataset::DATASET_JSON), serde_json::to_string_pretty(&info)? + "\n")?;
    let per = cfg.episodes_per_file as usize;
    let groups: Vec<&[Episode]> = episodes.chunks(per).collect();
    groups.par_iter().enumerate().try_for_each(|(f, eps)| {
        let file_info = FileInfo {
            task: task.clone(),
            camera: cfg.camera.clone(),
            size: cfg.size as usize,
            steps: cfg.steps as usize,
            collect: serde_json::to_string(&recorded)?,
            seed: 0,
            file_index: f as u32,
            first_episode: eps[0].id,
            episodes_in_file: eps.len() as u32,
            nq: 0,
            nv: 0,
            action_bounds: bounds,
            physics_timestep: cfg.period,
            substeps: 1,
            pve_version: crate::PVE_VERSION.into(),
            mujoco_version: "none".into(),
        };
        mcap_file::write(&out.join(dataset::episode_file_name(f as u32)), &file_info, eps)
    })?;
    crate::io::atomic::write_bytes(&out.join(REPORT_MD), markdown(cfg, report))?;
    crate::io::atomic::write_bytes(&out.join(REPORT_JSON), serde_json::to_string_pretty(report)? + "\n")?;
    let rows: Vec<ManifestRow> = episodes
        .iter()
        .map(|e| ManifestRow {
            episode: e.id,
            file: dataset::episode_file_name(e.id / cfg.episodes_per_file),
            steps: e.steps as u32,
            seed: 0,
            task: cfg.name.clone(),
            camera: cfg.camera.clone(),
            size: cfg.size,
        })
        .collect();
    // The manifest is written last: it marks the dataset complete.
    dataset::write_manifest(&out.join(dataset::MANIFEST), &rows, &info)
}

pub const REPORT_MD: &str = "import.md";
pub const REPORT_JSON: &str = "import.json";

/// The per-topic report, in inspect's style.
pub fn markdown(cfg: &ImportConfig, r: &ImportReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Import: {} ({} files)\n", cfg.name, r.files);
    let _ = writeln!(
        s,
        "{} episodes x {} steps = {} frames at {} x {} px; {} ticks at {} s, {} dropped.\n",
        r.episodes,
        cfg.steps,
        r.frames,
        cfg.size,
        cfg.size,
        r.ticks,
        cfg.period,
        r.dropped.values().sum::<u64>()
    );
    let _ =
        writeln!(s, "| topic | role | schema | encoding | clock | messages | used | unused | rate (Hz) | span (s) |");
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for (topic, t) in &r.topics {
        let _ = writeln!(
            s,
            "| {topic} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.2} |",
            t.roles.join(", "),
            t.schema,
            t.encoding,
            t.time,
            t.read,
            t.used,
            t.read - t.used,
            t.rate_hz(),
            t.last_ns.saturating_sub(t.first_ns) as f64 * 1e-9
        );
    }
    let _ = writeln!(
        s,
        "\nA message is used when a kept tick takes it (the latest at or before the tick); the rest \
         were superseded before a tick, or fell in a dropped tick."
    );
    if !r.dropped.is_empty() {
        let _ = writeln!(s, "\nDropped ticks:\n");
        for (why, n) in &r.dropped {
            let _ = writeln!(s, "- {why}: {n}");
        }
    }
    if !r.skipped.is_empty() {
        let _ = writeln!(s, "\nSkipped (skip_corrupt):\n");
        for k in &r.skipped {
            let _ = writeln!(s, "- {k}");
        }
    }
    s
}

/// Files whose content the import reads, for a stage's stamp: path, size and modification time.
pub fn file_stamps(cfg: &ImportConfig) -> Result<Vec<(PathBuf, u64, u128)>> {
    cfg.input_files()?
        .into_iter()
        .map(|f| {
            let m = std::fs::metadata(&f).with_context(|| format!("cannot read {}", f.display()))?;
            let modified = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
            Ok((f, m.len(), modified.map_or(0, |d| d.as_nanos())))
        })
        .collect()
}
