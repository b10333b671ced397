//! `pve bench`: kept throughput benchmarks, so every figure in a note can be rerun.

use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;

use crate::data::dataset::CollectArgs;
use crate::data::dataset::Dataset;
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

    let mut sim = args.simulator()?;
    let t = Instant::now();
    for id in 0..args.episodes {
        std::hint::black_box(args.record(&mut sim, id)?);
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
    use crate::model::rprop::{Rprop, STEP_MIN};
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
        let mut rprop = Rprop::new(&q.net, 0.01, STEP_MIN, 1.0);
        let t = Instant::now();
        loss = fit(&mut q, &batch, &targets, epochs, &mut rprop)?;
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

/// The dense tile alone: one 12 x 32 tile of C = A B with inner dimension 250 (the shape of
/// the fit's hidden-layer tiles; A 12 KB and B 32 KB stay in the core's L1 and L2 caches),
/// `reps` times; multiply-adds/s on one thread, then on every thread running its own tiles at
/// once (their total over the wall time from a common start to the last one's end), medians
/// over `rounds`. NFQ's fit (`nfq_bench`) is these tiles plus the sigmoid and bookkeeping, so
/// this is what it can reach at most on this machine (virtual cores may share their physical
/// core's units).
pub fn dense_bench(reps: usize, rounds: usize) -> Result<String> {
    use crate::kernels::dense::{Init, LANES, MR, Strided, tile};
    anyhow::ensure!(reps >= 1 && rounds >= 1, "reps and rounds must be at least 1");
    let (k, n) = (250, 2 * LANES);
    let macs = (MR * n * k * reps) as f64;
    let a: Vec<f32> = (0..MR * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let run = || {
        let mut c = vec![0.0f32; MR * n];
        for _ in 0..reps {
            tile(MR, 2, k, Strided { data: &a, rs: k, cs: 1 }, &b, n, &mut c, n, Init::Zero);
            std::hint::black_box(&mut c);
        }
    };
    let threads = rayon::current_num_threads();
    let (mut one, mut all) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let t = Instant::now();
        run();
        one.push(macs / t.elapsed().as_secs_f64());
        let start = std::sync::Barrier::new(threads + 1);
        let seconds = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        start.wait();
                        run()
                    })
                })
                .collect();
            start.wait();
            let t = Instant::now();
            handles.into_iter().for_each(|h| h.join().expect("a tile thread panicked"));
            t.elapsed().as_secs_f64()
        });
        all.push(threads as f64 * macs / seconds);
    }
    Ok(format!(
        "dense tile, 12 x 32 x 250: median {:.2} G multiply-adds/s on 1 thread, {:.2} G on {threads} threads at once, over {rounds} rounds\n",
        crate::stats::median(one) / 1e9,
        crate::stats::median(all) / 1e9
    ))
}

/// KNN-MSE on `rows` random states of `dims` dimensions (3 target dimensions): the probe's
/// k-d tree against a brute-force search over all pairs, alternated; both must agree.
pub fn knn_bench(rows: usize, dims: usize, k: usize, rounds: usize) -> Result<String> {
    use rand::{Rng, SeedableRng};
    anyhow::ensure!(rows > k && k >= 1 && rounds >= 1 && dims >= 1, "need rows > k >= 1, dims >= 1, rounds >= 1");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let s: Vec<f64> = (0..rows * dims).map(|_| rng.random::<f64>()).collect();
    let y: Vec<f64> = (0..rows * 3).map(|_| rng.random::<f64>()).collect();
    let brute = || {
        let mut total = 0.0;
        let mut dist: Vec<(f64, usize)> = Vec::with_capacity(rows);
        for i in 0..rows {
            dist.clear();
            dist.extend(
                (0..rows)
                    .filter(|&j| j != i)
                    .map(|j| ((0..dims).map(|c| (s[i * dims + c] - s[j * dims + c]).powi(2)).sum::<f64>(), j)),
            );
            dist.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
            for &(_, j) in &dist[..k] {
                total += (0..3).map(|c| (y[i * 3 + c] - y[j * 3 + c]).powi(2)).sum::<f64>() / k as f64;
            }
        }
        total / rows as f64
    };
    let (mut tree_s, mut brute_s) = (Vec::new(), Vec::new());
    let (mut a, mut b) = (0.0, 0.0);
    for _ in 0..rounds {
        let t = Instant::now();
        a = crate::stages::probe::knn_mse(&s, dims, &y, 3, k)?;
        tree_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        b = brute();
        brute_s.push(t.elapsed().as_secs_f64());
    }
    anyhow::ensure!((a - b).abs() <= 1e-9 * b.abs(), "k-d tree {a} and brute force {b} disagree");
    let (tree, brute) = (crate::stats::median(tree_s), crate::stats::median(brute_s));
    Ok(format!(
        "knn-mse, {rows} rows x {dims} dims, k = {k}: k-d tree {:.2} ms, brute force {:.2} ms (median of {rounds}, alternated): {:.1}x\n",
        1e3 * tree,
        1e3 * brute,
        brute / tree
    ))
}

/// Import throughput: a ROS 2 bag (cdr `sensor_msgs/msg/CompressedImage` JPEG frames of
/// `width` x `height` and `std_msgs/msg/Float64` actions at 20 Hz) imported to `size` px
/// frames: read, align, decode, crop, resize, write the dataset. Median over `rounds`.
pub fn import_bench(
    frames: usize,
    width: u32,
    height: u32,
    size: u32,
    rounds: usize,
    keep: Option<&Path>,
) -> Result<String> {
    use crate::data::import::{self, ImportConfig};
    anyhow::ensure!(frames >= 20 && rounds >= 1, "need at least 20 frames and 1 round");
    let dir = scratch_dir(9000);
    std::fs::create_dir_all(&dir)?;
    let bag = keep.map_or_else(|| dir.join("bench.mcap"), Path::to_path_buf);
    let (jpeg_bytes, sample) = write_bench_bag(&bag, frames, width, height)?;
    let cfg = ImportConfig {
        name: "bench".into(),
        files: vec![bag.clone()],
        period: 0.05,
        time: import::TimeSource::Log,
        steps: 20,
        size,
        crop: None,
        gap: None,
        episodes_per_file: 100,
        jpeg_scaling: true,
        camera: "camera".into(),
        skip_corrupt: false,
        image: import::config::ImageSource { topic: "/camera/image_raw/compressed".into() },
        action: import::config::ActionSource { topic: "/cmd".into(), fields: vec!["data".into()], bounds: None },
        targets: vec![],
        reward: None,
    };
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{frames} JPEG frames of {width} x {height} ({:.1} KB each) in a ROS 2 bag -> {size} x {size}, {} threads",
        jpeg_bytes as f64 / frames as f64 / 1e3,
        rayon::current_num_threads()
    );
    // The decoder alone, one thread: what the import's parallel part costs per frame.
    let mut frame = vec![0u8; (size * size * 3) as usize];
    for scaling in [false, true] {
        let t = Instant::now();
        let n = 200;
        for _ in 0..n {
            import::image::compressed(&sample, None, size as usize, scaling, &mut frame)?;
        }
        let _ = writeln!(
            out,
            "  JPEG decode + crop + resize, 1 thread, DCT scaling {}: {:>8.0} frames/s",
            if scaling { "on " } else { "off" },
            n as f64 / t.elapsed().as_secs_f64()
        );
    }
    let mut rates = Vec::new();
    for round in 0..=rounds {
        let target = dir.join(format!("out-{round}"));
        let r = import::import(&cfg, &target)?;
        let _ = std::fs::remove_dir_all(&target);
        if round > 0 {
            rates.push(r.frames as f64 / r.seconds);
        }
    }
    if keep.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let _ = writeln!(out, "  import: {:>8.0} frames/s (median of {rounds})", crate::stats::median(rates));
    Ok(out)
}

/// The bench's bag: smooth synthetic frames with a moving disc, JPEG quality 90.
fn write_bench_bag(path: &Path, frames: usize, width: u32, height: u32) -> Result<(usize, Vec<u8>)> {
    use crate::data::export::{Cdr, jpeg, ros2_definition};
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .create(std::io::BufWriter::new(std::fs::File::create(path)?))?;
    let mut schema = |name: &str| w.add_schema(name, "ros2msg", ros2_definition(name).as_bytes());
    let (image_schema, action_schema) = (schema("sensor_msgs/msg/CompressedImage")?, schema("std_msgs/msg/Float64")?);
    let none = std::collections::BTreeMap::new();
    let image_ch = w.add_channel(image_schema, "/camera/image_raw/compressed", "cdr", &none)?;
    let action_ch = w.add_channel(action_schema, "/cmd", "cdr", &none)?;
    // A cycle of distinct frames (encoding is not what is measured).
    let distinct = 64.min(frames);
    let jpegs: Vec<Vec<u8>> = (0..distinct)
        .map(|i| {
            let (cx, cy) = (width as f32 * (0.3 + 0.4 * i as f32 / distinct as f32), height as f32 * 0.5);
            let mut px = Vec::with_capacity((width * height * 3) as usize);
            for y in 0..height {
                for x in 0..width {
                    let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)).sqrt();
                    let disc = if d < height as f32 * 0.08 { 200.0 } else { 0.0 };
                    let tex = ((x / 8 + y / 8) % 2) as f32 * 12.0;
                    px.push((40.0 + x as f32 * 0.2 + tex + disc).min(255.0) as u8);
                    px.push((60.0 + y as f32 * 0.2 + tex) as u8);
                    px.push((90.0 + tex + disc * 0.3) as u8);
                }
            }
            jpeg(&px, width as usize, height as usize, 90)
        })
        .collect::<Result<_>>()?;
    let mut total = 0;
    for i in 0..frames {
        let t = i as u64 * 50_000_000;
        let data = &jpegs[i % distinct];
        total += data.len();
        let header =
            |channel_id| mcap::records::MessageHeader { channel_id, sequence: i as u32, log_time: t, publish_time: t };
        let mut m = Cdr::new();
        m.header(t, "camera").string("jpeg").bytes(data);
        w.write_to_known_channel(&header(image_ch), &m.0)?;
        w.write_to_known_channel(&header(action_ch), &Cdr::new().f64((i as f64 * 0.1).sin()).0)?;
    }
    w.finish()?;
    Ok((total, jpegs[0].clone()))
}
