//! `pve inspect`: a human summary of a dataset directory or one episode file.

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
        let (info, eps) = mcap_file::read(path)?;
        (info, eps, 1)
    };
    header(&mut out, path, &info, &episodes, files);
    ranges(&mut out, &info, &episodes);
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
        info.physics_timestep * info.task.substeps() as f64,
        info.task.substeps(),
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

fn ranges(out: &mut String, info: &FileInfo, eps: &[Episode]) {
    let _ = writeln!(out, "  {:<14} {:>10} {:>10} {:>10} {:>10}", "value", "min", "mean", "max", "std");
    let mut row = |name: &str, values: &mut dyn Iterator<Item = f64>| {
        let m = crate::stats::Moments::of(values);
        let _ = writeln!(out, "  {name:<14} {:>10.4} {:>10.4} {:>10.4} {:>10.4}", m.min, m.mean(), m.max, m.std());
    };
    row("reward", &mut eps.iter().flat_map(|e| e.rewards.iter().copied()));
    for d in 0..info.task.action_dim() {
        row(&format!("action[{d}]"), &mut eps.iter().flat_map(|e| (0..e.steps).map(move |t| e.action(t)[d])));
    }
    for (i, name) in info.task.target_names().iter().enumerate() {
        row(name, &mut eps.iter().flat_map(|e| (0..e.steps).map(move |t| e.target(t)[i])));
    }
    row("pixel", &mut eps.iter().flat_map(|e| e.images.iter().map(|&p| p as f64)));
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
