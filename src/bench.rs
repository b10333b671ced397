//! `pve bench`: kept throughput benchmarks, so every figure in a note can be rerun.

use std::fmt::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::collect::{self, CollectArgs, CollectOptions};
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

    let mut one = 0.0;
    for workers in [1, max_workers] {
        if workers == 1 && one > 0.0 {
            continue;
        }
        let dir = scratch_dir(workers);
        let opts = CollectOptions {
            workers,
            shard: None,
            progress: false,
        };
        let report = collect::collect(args, &dir, &opts);
        let _ = std::fs::remove_dir_all(&dir);
        let fps = report?.frames_per_second();
        if workers == 1 {
            one = fps;
        }
        let _ = writeln!(
            out,
            "  collect, {workers} worker(s):    {fps:>8.0} frames/s  ({:.2}x of sim+render, {:.2}x of 1 worker)",
            fps / raw,
            fps / one
        );
        if max_workers == 1 {
            break;
        }
    }
    Ok(out)
}

fn scratch_dir(tag: usize) -> PathBuf {
    std::env::temp_dir().join(format!("pve-bench-{}-{tag}", std::process::id()))
}
