//! `pve bench`: kept throughput benchmarks, so every figure in a note can be rerun.

use std::fmt::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::collect::{self, CollectArgs, CollectOptions};
use crate::dataset::Dataset;
use crate::episode;
use crate::sim::Simulator;

/// Collect throughput: raw MuJoCo step + render on one thread (the ceiling), then the whole
/// collect (simulate, render, encode, compress, write) with 1 and with `max_workers` workers.
pub fn collect_bench(args: &CollectArgs, max_workers: usize) -> Result<String> {
    args.validate()?;
    let mut out = String::new();
    let frames = args.episodes as usize * args.steps as usize;
    let _ = writeln!(
        out,
        "task {} camera {} size {} px: {} episodes x {} steps = {frames} frames",
        args.task, args.camera, args.size, args.episodes, args.steps
    );

    let mut sim = Simulator::with_camera(args.task, &args.camera, args.size as usize)?;
    let t = Instant::now();
    for id in 0..args.episodes {
        std::hint::black_box(episode::record(
            &mut sim,
            args.seed,
            id,
            args.steps as usize,
            args.size as usize,
        )?);
    }
    let raw = frames as f64 / t.elapsed().as_secs_f64();
    let _ = writeln!(out, "  sim+render only, 1 thread: {raw:>8.0} frames/s");

    let mut counts = vec![1];
    if max_workers > 1 {
        counts.push(max_workers);
    }
    let mut one = 0.0;
    for workers in counts {
        let dir = scratch_dir(workers);
        let opts = CollectOptions {
            workers,
            shard: None,
            progress: false,
        };
        let result = collect::collect(args, &dir, &opts).and_then(|report| {
            // Reading back is what every later stage pays: time the library reader too.
            let t = Instant::now();
            let n = Dataset::open(&dir)?.read_all()?.len() * args.steps as usize;
            Ok((
                report.frames_per_second(),
                n as f64 / t.elapsed().as_secs_f64(),
            ))
        });
        let _ = std::fs::remove_dir_all(&dir);
        let (fps, read_fps) = result?;
        if workers == 1 {
            one = fps;
        }
        let _ = writeln!(
            out,
            "  collect, {workers} worker(s):    {fps:>8.0} frames/s  ({:.2}x of sim+render, {:.2}x of 1 worker)",
            fps / raw,
            fps / one
        );
        let _ = writeln!(
            out,
            "  read back, 1 thread:       {read_fps:>8.0} frames/s  (decode + checks)"
        );
    }
    Ok(out)
}

fn scratch_dir(tag: usize) -> PathBuf {
    std::env::temp_dir().join(format!("pve-bench-{}-{tag}", std::process::id()))
}
