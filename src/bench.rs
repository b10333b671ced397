//! `pve bench`: kept throughput benchmarks, so every figure in a note can be rerun.

use std::fmt::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::data::dataset::CollectArgs;
use crate::data::dataset::Dataset;
use crate::data::episode;
use crate::data::sim::Simulator;
use crate::stages::collect::{self, CollectOptions};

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
        std::hint::black_box(episode::record(&mut sim, args.seed, id, args.steps as usize, args.size as usize)?);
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
        let opts = CollectOptions { workers, shard: None, progress: false };
        let result = collect::collect(args, &dir, &opts).and_then(|report| {
            // Reading back is what every later stage pays: time the library reader too.
            let t = Instant::now();
            let n = Dataset::open(&dir)?.read_all()?.len() * args.steps as usize;
            Ok((report.frames_per_second(), n as f64 / t.elapsed().as_secs_f64()))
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
        let _ = writeln!(out, "  read back, 1 thread:       {read_fps:>8.0} frames/s  (decode + checks)");
    }
    Ok(out)
}

fn scratch_dir(tag: usize) -> PathBuf {
    std::env::temp_dir().join(format!("pve-bench-{}-{tag}", std::process::id()))
}

/// Training-step throughput: forward + backward + Adam of one mini-batch (B sequences x T
/// steps) of `size` x `size` frames, the real [`Trainer::step`] on synthetic frames.
pub fn train_bench(size: usize, steps: usize, batch_sequences: usize, alpha: f64) -> Result<String> {
    use crate::data::task::Task;
    use crate::stages::train::{TrainConfig, Trainer, losses, sample_batch, weighted_sum};
    let mut cfg = TrainConfig::paper(Task::Pendulum);
    cfg.batch_sequences = batch_sequences;
    cfg.alpha = alpha;
    let mut trainer = Trainer::new(cfg.clone(), Task::Pendulum, size, crate::stages::train::default_device()?)?;
    // Phase 2 at full alpha exercises every prior; alpha = 0 is phase 1 (2 priors).
    if alpha > 0.0 {
        trainer.progress.phase = 2;
        trainer.progress.phase_start = 0;
        trainer.progress.step = cfg.ramp_steps as u64;
    }
    let episodes = synthetic_episodes(size, cfg.sequence_length, 8);
    let images = (batch_sequences * cfg.sequence_length) as f64;
    let flops = 3.0 * trainer.enc.shape.forward_flops() * images; // forward + 2x for backward
    let mut times = Vec::new();
    for i in 0..steps + 1 {
        let batch = sample_batch(&episodes, &cfg, 1, i as u64, &trainer.device)?;
        let t = Instant::now();
        trainer.step(&batch, false)?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64()); // the first step warms up allocations
        }
    }
    // Where a step's time goes: the same step split into its three parts, timed apart.
    let (alpha, active) = (trainer.alpha(), trainer.cfg.active(Task::Pendulum));
    // (On a rayon worker, as `Trainer::step` runs.)
    let parts = rayon::scope(|_| -> Result<[Vec<f64>; 3]> {
        let mut parts = [vec![], vec![], vec![]];
        for i in 0..steps {
            let batch = sample_batch(&episodes, &cfg, 1, i as u64, &trainer.device)?;
            let t0 = Instant::now();
            let ls = losses(&trainer.enc, &batch, alpha, &active)?;
            let total = weighted_sum(&ls, &trainer.progress.weights)?;
            total.to_scalar::<f32>()?;
            let t1 = Instant::now();
            let grads = total.backward()?;
            let t2 = Instant::now();
            trainer.adam.step(&trainer.enc.params, &grads)?;
            let t3 = Instant::now();
            for (part, d) in parts.iter_mut().zip([t1 - t0, t2 - t1, t3 - t2]) {
                part.push(d.as_secs_f64());
            }
        }
        Ok(parts)
    })?;
    let [fwd, bwd, adam] = parts.map(|p| crate::stats::median(p) * 1e3);
    let median = crate::stats::median(times.clone());
    let best = times.iter().copied().fold(f64::INFINITY, f64::min);
    // The best step too: on a shared machine the median moves with the neighbours' load.
    Ok(format!(
        "train step {size}x{size}, batch {batch_sequences}x{} = {images} images, alpha {alpha}: median {:.1} ms/step over {steps} steps, {:.0} images/s, {:.1} GFLOP/s; best {:.0} images/s\n  parts (medians): forward + losses {fwd:.1} ms, backward {bwd:.1} ms, Adam {adam:.1} ms\n",
        cfg.sequence_length,
        median * 1e3,
        images / median,
        flops / median / 1e9,
        images / best
    ))
}

fn synthetic_episodes(size: usize, steps: usize, n: usize) -> Vec<crate::data::episode::Episode> {
    (0..n)
        .map(|id| crate::data::episode::Episode {
            id: id as u32,
            steps,
            size,
            nq: 1,
            nv: 1,
            action_dim: 1,
            n_targets: 0,
            images: (0..steps * size * size * 3).map(|i| ((i * 2654435761 + id * 97) >> 7) as u8).collect(),
            time: vec![0.0; steps],
            qpos: vec![0.0; steps],
            qvel: vec![0.0; steps],
            targets: vec![],
            actions: (0..steps).map(|t| (t as f64 * 0.37).sin()).collect(),
            rewards: vec![0.0; steps],
        })
        .collect()
}

/// NFQ's Q-network fit: full-batch Rprop of the 2 x 250 sigmoid network (10 inputs, 3
/// actions) over `transitions` synthetic transitions for `epochs` epochs, `rounds` times after
/// a warm-up fit; the median of transition-passes/s (transitions x epochs / seconds). The same
/// fit and data as `bench/torch_nfq_fit.py`.
pub fn nfq_bench(transitions: usize, epochs: usize, rounds: usize) -> Result<String> {
    use crate::stages::nfq::algorithm::{QNet, Transition, fit};
    anyhow::ensure!(
        transitions >= 1 && epochs >= 1 && rounds >= 1,
        "transitions, epochs and rounds must be at least 1"
    );
    let (d, actions) = (10, 3);
    let batch: Vec<Transition> = (0..transitions)
        .map(|i| Transition {
            state: (0..d).map(|j| ((i * 7 + j * 3) % 17) as f32 / 17.0).collect(),
            action: i % actions,
            rescaled: 0.0,
            next: vec![0.0; d],
            terminal: true,
        })
        .collect();
    // Targets in Q units; the network fits Q / scale (scale 1 here, as the PyTorch script).
    let targets: Vec<f64> = (0..transitions).map(|i| -((i % 50) as f64) / 100.0).collect();
    let mut rates = Vec::new();
    let mut loss = 0.0;
    for r in 0..=rounds {
        let mut q = QNet::new(d, 250, 2, actions, 1.0, 0)?;
        let t = Instant::now();
        loss = fit(&mut q, &batch, &targets, epochs, (0.01, 1.0))?;
        if r > 0 {
            rates.push((transitions * epochs) as f64 / t.elapsed().as_secs_f64());
        }
    }
    Ok(format!(
        "nfq fit, {transitions} transitions x {epochs} epochs, {} threads: median {:.0} transition-passes/s over {rounds} fits (loss {loss:.4})\n",
        rayon::current_num_threads(),
        crate::stats::median(rates)
    ))
}
