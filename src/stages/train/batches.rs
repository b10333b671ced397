//! Episodes in memory and the mini-batches a training step draws from them.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::config::TrainConfig;
use crate::data::dataset::Dataset;
use crate::data::episode::Episode;
use crate::data::task::TaskInfo;

/// Episodes in memory, split into training and validation sets.
pub struct TrainData {
    pub task: TaskInfo,
    pub size: usize,
    pub train: Vec<Episode>,
    pub validation: Vec<Episode>,
}

impl TrainData {
    pub fn load(dir: &Path, cfg: &TrainConfig) -> Result<TrainData> {
        let ds = Dataset::open(dir)?;
        let episodes = ds.read_all()?;
        TrainData::new(ds.info.task(), episodes, cfg).with_context(|| format!("training data {}", dir.display()))
    }

    pub fn new(task: impl Into<TaskInfo>, mut episodes: Vec<Episode>, cfg: &TrainConfig) -> Result<TrainData> {
        let task = task.into();
        ensure!(!episodes.is_empty(), "no episodes");
        let size = episodes[0].size;
        for e in &episodes {
            ensure!(
                e.steps >= cfg.sequence_length,
                "episode {} has {} steps, shorter than train.sequence_length = {}",
                e.id,
                e.steps,
                cfg.sequence_length
            );
            ensure!(e.size == size && e.size > 0, "episode {} has images of {} px, others {} px", e.id, e.size, size);
        }
        // A seeded shuffle picks the held-out episodes.
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x76616c);
        for i in (1..episodes.len()).rev() {
            episodes.swap(i, rng.random_range(0..=i));
        }
        let n_val = if episodes.len() >= 2 {
            ((episodes.len() as f64 * cfg.validation_fraction).round() as usize).min(episodes.len() - 1)
        } else {
            0
        };
        let validation = episodes.split_off(episodes.len() - n_val);
        Ok(TrainData { task, size, train: episodes, validation })
    }
}

/// B sequences of T consecutive steps: images (B*T) x H x W x 3 in [0, 1], actions B x T x A.
pub struct Batch {
    pub images: Tensor,
    pub actions: Tensor,
    pub noise: Tensor,
}

/// The mini-batch of step `step` is a pure function of (seed, step, stream), so a resumed
/// run sees exactly the batches the uninterrupted run would have.
pub fn sample_batch(episodes: &[Episode], cfg: &TrainConfig, stream: u64, step: u64, device: &Device) -> Result<Batch> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(stream.wrapping_mul(1 << 40).wrapping_add(step));
    let (b, t) = (cfg.batch_sequences, cfg.sequence_length);
    let (size, adim) = (episodes[0].size, episodes[0].action_dim);
    let frame = size * size;
    let mut images = vec![0f32; b * t * 3 * frame];
    let mut actions = Vec::with_capacity(b * t * adim);
    for s in 0..b {
        let ep = &episodes[rng.random_range(0..episodes.len())];
        let start = rng.random_range(0..=ep.steps - t);
        for k in 0..t {
            // HWC u8 -> HWC f32 in [0, 1].
            let dst = &mut images[(s * t + k) * 3 * frame..(s * t + k + 1) * 3 * frame];
            for (d, &p) in dst.iter_mut().zip(ep.image(start + k)) {
                *d = p as f32 * (1.0 / 255.0);
            }
            actions.extend(ep.action(start + k).iter().map(|&a| a as f32));
        }
    }
    let noise: Vec<f32> = (0..b * t * cfg.state_dim).map(|_| StandardNormal.sample(&mut rng)).collect::<Vec<f32>>();
    Ok(Batch {
        images: Tensor::from_vec(images, (b * t, size, size, 3), device)?,
        actions: Tensor::from_vec(actions, (b, t, adim), device)?,
        noise: (Tensor::from_vec(noise, (b, t, cfg.state_dim), device)? * cfg.noise_std)?,
    })
}

pub(super) const TRAIN_STREAM: u64 = 1;
pub(super) const VALIDATION_STREAM: u64 = 2;
