//! `pve inspect`: a human summary of a dataset directory, one episode file, or the channels of
//! any MCAP file (a rosbag2 bag, a Foxglove recording) before importing it.

use std::fmt::Write;
use std::path::Path;

use anyhow::Result;

use crate::data::dataset::Dataset;
use crate::data::episode::Episode;
use crate::data::mcap_file::{self, FileInfo};

pub fn inspect(path: &Path) -> Result<String> {
    let mut out = String::new();
    let (info, episodes, files) = if path.is_dir() {
        let ds = Dataset::open(path)?;
        let files = ds.files().len();
        let eps = ds.read_all()?;
        let first = ds.files()[0].clone();
        (mcap_file::read_info(&first)?, eps, files)
    } else {
        match mcap_file::read_info(path) {
            // Another tool's file (no `pve` metadata record): its channels.
            Err(e) if !mcap_file::has_pve_metadata(path) => return channels(path, &format!("{e:#}")),
            Err(e) => return Err(e),
            Ok(_) => {}
        }
        let (info, eps) = mcap_file::read(path)?;
        (info, eps, 1)
    };
    header(&mut out, path, &info, &episodes, files);
    ranges(&mut out, &info, &episodes)?;
    Ok(out)
}

fn header(out: &mut String, path: &Path, info: &FileInfo, eps: &[Episode], files: usize) {
    let frames: usize = eps.iter().map(|e| e.steps).sum();
    let _ = writeln!(out, "{}", path.display());
    let _ = writeln!(out, "  task {}  camera {}  image {}x{} rgb8", info.task, info.camera, info.size, info.size);
    let _ = writeln!(
        out,
        "  episodes {}  steps {}  frames {}  files {}  seed {}",
        eps.len(),
        info.steps,
        frames,
        files,
        info.seed
    );
    let _ = writeln!(
        out,
        "  control step {} s ({} x {} s)  pve {}  MuJoCo {}",
        info.control_dt(),
        info.substeps,
        info.physics_timestep,
        info.pve_version,
        info.mujoco_version
    );
    let _ = writeln!(
        out,
        "  channels: {} (foxglove.RawImage), /state (pve.State), /action (pve.Action), /reward (pve.Reward): {frames} messages each",
        mcap_file::camera_topic(&info.camera)
    );
}

/// Min, mean, max and std of every recorded value: rewards, actions and true-state targets as
/// one polars table aggregated per column; the pixels, too many to hold as f64s, streamed.
fn ranges(out: &mut String, info: &FileInfo, eps: &[Episode]) -> Result<()> {
    use polars::prelude::*;
    let mut columns =
        vec![Column::new("reward".into(), eps.iter().flat_map(|e| e.rewards.iter().copied()).collect::<Vec<f64>>())];
    for d in 0..info.task.action_dim {
        let v: Vec<f64> = eps.iter().flat_map(|e| (0..e.steps).map(move |t| e.action(t)[d])).collect();
        columns.push(Column::new(format!("action[{d}]").into(), v));
    }
    for (i, name) in info.task.targets.iter().enumerate() {
        let v: Vec<f64> = eps.iter().flat_map(|e| (0..e.steps).map(move |t| e.target(t)[i])).collect();
        columns.push(Column::new(name.as_str().into(), v));
    }
    let names: Vec<String> = columns.iter().map(|c| c.name().to_string()).collect();
    let stat = |f: fn(Expr) -> Expr| -> Result<Vec<f64>> {
        let row = DataFrame::new_infer_height(columns.clone())?.lazy().select([f(all().as_expr())]).collect()?;
        let mut v = Vec::new();
        for c in row.columns() {
            v.push(c.cast(&DataType::Float64)?.f64()?.get(0).unwrap_or(f64::NAN));
        }
        Ok(v)
    };
    let (min, mean, max, std) = (stat(|e| e.min())?, stat(|e| e.mean())?, stat(|e| e.max())?, stat(|e| e.std(0))?);
    let _ = writeln!(out, "  {:<14} {:>10} {:>10} {:>10} {:>10}", "value", "min", "mean", "max", "std");
    for (i, name) in names.iter().enumerate() {
        let _ = writeln!(out, "  {name:<14} {:>10.4} {:>10.4} {:>10.4} {:>10.4}", min[i], mean[i], max[i], std[i]);
    }
    let m = crate::stats::Moments::of(eps.iter().flat_map(|e| e.images.iter().map(|&p| p as f64)));
    let _ = writeln!(out, "  {:<14} {:>10.4} {:>10.4} {:>10.4} {:>10.4}", "pixel", m.min, m.mean(), m.max, m.std());
    Ok(())
}

/// A contact sheet: one row per episode (the first `rows`), one column per step, as a PNG, so
/// a person can see what the camera saw.
pub fn contact_sheet(path: &Path, png_path: &Path, rows: usize) -> Result<()> {
    let episodes: Vec<Episode> = if path.is_dir() {
        let ds = Dataset::open(path)?;
        let first = ds.files()[0].clone();
        ds.read_file(&first)?.1
    } else {
        mcap_file::read(path)?.1
    };
    let eps = &episodes[..rows.min(episodes.len())];
    let (s, steps) = (eps[0].size, eps[0].steps);
    let (w, h) = (steps * s, eps.len() * s);
    let mut img = vec![0u8; w * h * 3];
    for (r, ep) in eps.iter().enumerate() {
        for t in 0..steps {
            let frame = ep.image(t);
            for y in 0..s {
                let dst = ((r * s + y) * w + t * s) * 3;
                img[dst..dst + s * 3].copy_from_slice(&frame[y * s * 3..(y + 1) * s * 3]);
            }
        }
    }
    crate::io::png::write_png(png_path, w, h, &img)
}

/// Any MCAP file: per channel, its topic, schema, encodings, message count, time span and rate.
pub fn channels(path: &Path, why_not_pve: &str) -> Result<String> {
    use std::collections::BTreeMap;
    let buf = std::fs::read(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    anyhow::ensure!(buf.starts_with(mcap::MAGIC), "{}: not an MCAP file (bad magic bytes)", path.display());
    // (schema, schema encoding, message encoding, count, first, last) by topic.
    let mut topics: BTreeMap<String, (String, String, String, u64, u64, u64)> = BTreeMap::new();
    for (n, m) in mcap::MessageStream::new(&buf)?.enumerate() {
        let m = m.map_err(|e| {
            anyhow::anyhow!(
                "{}: corrupt or truncated MCAP file after {n} messages: {e} (pve import --skip-corrupt imports what precedes)",
                path.display()
            )
        })?;
        let c = &m.channel;
        let t = topics.entry(c.topic.clone()).or_insert_with(|| {
            let (name, enc) =
                c.schema.as_ref().map_or(("(none)".into(), "".into()), |s| (s.name.clone(), s.encoding.clone()));
            (name, enc, c.message_encoding.clone(), 0, m.log_time, m.log_time)
        });
        t.3 += 1;
        t.4 = t.4.min(m.log_time);
        t.5 = t.5.max(m.log_time);
    }
    let mut out = String::new();
    let _ = writeln!(out, "{}", path.display());
    let _ = writeln!(out, "  not a pve episode file ({why_not_pve}); its channels:");
    let _ = writeln!(
        out,
        "  {:<32} {:<34} {:<10} {:<9} {:>9} {:>9} {:>8}",
        "topic", "schema", "schema enc", "msg enc", "messages", "span (s)", "rate Hz"
    );
    for (topic, (schema, senc, menc, n, first, last)) in &topics {
        let span = (last - first) as f64 * 1e-9;
        let rate = if *n > 1 && span > 0.0 { (*n - 1) as f64 / span } else { 0.0 };
        let _ = writeln!(out, "  {topic:<32} {schema:<34} {senc:<10} {menc:<9} {n:>9} {span:>9.2} {rate:>8.1}");
    }
    Ok(out)
}
