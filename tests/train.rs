//! Training: each prior against hand-computed values, gradients against finite differences,
//! the curriculum, and a real learning test on synthetic episodes with a known answer.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use pve::data::episode::Episode;
use pve::data::task::Task;
use pve::model::encoder::{Encoder, EncoderShape};
use pve::model::priors::{self, Prior};
use pve::stages::train::{self, Batch, Convergence, TrainConfig, TrainData, Trainer};

fn t3(v: &[f64], shape: (usize, usize, usize)) -> Tensor {
    Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
}

fn val(t: Tensor) -> f64 {
    t.to_scalar::<f64>().unwrap()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * (1.0 + b.abs())
}

#[test]
fn each_prior_matches_a_hand_computed_value() {
    // Two sequences of three 1-D positions: [0, 1, 3] and [0, 2, 2].
    let sp = t3(&[0.0, 1.0, 3.0, 0.0, 2.0, 2.0], (2, 3, 1));
    let e = (-1.0f64).exp();
    // Same-time pairs: distances 0, 1, 1 -> mean of exp(-d) over both orders.
    assert!(close(val(priors::variation(&sp).unwrap()), (1.0 + 2.0 * e) / 3.0));
    // Steps 1, 2 and 2, 0 -> squares 1, 4, 4, 0.
    assert!(close(val(priors::slowness(&sp).unwrap()), 2.25));
    let sv = priors::velocity(&sp, 2.0).unwrap(); // [2, 4], [4, 0]
    assert_eq!(sv.flatten_all().unwrap().to_vec1::<f64>().unwrap(), [2.0, 4.0, 4.0, 0.0]);
    let sa = priors::acceleration(&sv).unwrap(); // [2], [-4]
    assert!(close(val(priors::inertia(&sa).unwrap()), 10.0));
    assert!(close(val(priors::inertia_abs(&sa).unwrap()), 3.0));
    // (|4| - |2|)^2 = 4 and (|0| - |4|)^2 = 16.
    assert!(close(val(priors::conservation(&sv).unwrap()), 10.0));
    // a_1 = 0.5, -0.5 paired with s_a(2) = 2, -4: Cov = ((0.5)(3) + (-0.5)(-3)) / 2 = 1.5.
    let actions = t3(&[9.0, 0.5, 9.0, 9.0, -0.5, 9.0], (2, 3, 1));
    let c = priors::controllability(&actions, &sa).unwrap().to_vec1::<f64>().unwrap();
    assert_eq!(c.len(), 1);
    assert!(close(c[0], (-1.5f64).exp()));
    // Slowness does not depend on alpha; velocity terms scale with it.
    assert!(close(
        val(priors::inertia(&priors::acceleration(&priors::velocity(&sp, 1.0).unwrap()).unwrap()).unwrap()),
        2.5
    ));
}

#[test]
fn vector_positions_use_euclidean_norms() {
    // One step apart by (3, 4): distance 5.
    let sp = t3(&[0.0, 0.0, 3.0, 4.0, 1.0, 1.0, 1.0, 1.0], (2, 2, 2));
    assert!(close(val(priors::slowness(&sp).unwrap()), (25.0 + 0.0) / 2.0));
    // Same-time pairs: t0: |(0,0)-(1,1)| = sqrt 2, t1: |(3,4)-(1,1)| = sqrt 13.
    let want = ((-(2f64).sqrt()).exp() + (-(13f64).sqrt()).exp()) / 2.0;
    assert!(close(val(priors::variation(&sp).unwrap()), want));
}

/// A tiny batch in f64 for gradient checks.
fn tiny_batch(b: usize, t: usize, size: usize, k: usize) -> Batch {
    let d = Device::Cpu;
    let n = b * t * 3 * size * size;
    let images: Vec<f64> = (0..n).map(|i| ((i * 7919) % 101) as f64 / 100.0).collect();
    let actions: Vec<f64> = (0..b * t).map(|i| ((i * 37) % 11) as f64 / 5.0 - 1.0).collect();
    let noise: Vec<f64> = (0..b * t * k).map(|i| ((i * 53) % 17) as f64 / 17.0 * 0.02 - 0.01).collect();
    Batch {
        images: Tensor::from_vec(images, (b * t, size, size, 3), &d).unwrap(),
        actions: Tensor::from_vec(actions, (b, t, 1), &d).unwrap(),
        noise: Tensor::from_vec(noise, (b, t, k), &d).unwrap(),
    }
}

#[test]
fn gradient_of_the_total_loss_matches_finite_differences() {
    let (k, size) = (3, 8);
    let enc = Encoder::new(EncoderShape { image_size: size, state_dim: k }, 5, DType::F64, &Device::Cpu).unwrap();
    let batch = tiny_batch(4, 5, size, k);
    let weights: BTreeMap<Prior, f64> = Prior::ALL.into_iter().zip([1.0, 1.0, 0.1, 0.1, 0.2, 0.5]).collect();
    let total = |enc: &Encoder| -> Tensor {
        let ls = train::losses(enc, &batch, 2.0, &Prior::ALL).unwrap();
        assert_eq!(ls.len(), 6);
        ls.iter().map(|(p, l)| (l * weights[p]).unwrap()).reduce(|a, b| (a + b).unwrap()).unwrap()
    };
    let grads = total(&enc).backward().unwrap();
    let h = 1e-6;
    let mut checked = 0;
    for (name, var) in &enc.params {
        let g = grads.get(var).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let n = g.len();
        for idx in [0, n / 3, n - 1] {
            let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let at = |delta: f64| -> f64 {
                let mut p = base.clone();
                p[idx] += delta;
                var.set(&Tensor::from_vec(p, var.shape(), &Device::Cpu).unwrap()).unwrap();
                val(total(&enc))
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            at(0.0);
            let err = (fd - g[idx]).abs() / (1e-6 + fd.abs().max(g[idx].abs()));
            assert!(err < 1e-4, "{name}[{idx}]: autograd {} vs finite difference {fd}", g[idx]);
            checked += 1;
        }
    }
    assert_eq!(checked, 36, "3 entries of each of the 12 parameter tensors");
}

/// Episodes of a bright dot circling the image centre: the true position is the angle.
fn circle_episodes(n: usize, steps: usize, size: usize, seed: u64) -> Vec<Episode> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let c = (size as f64 - 1.0) / 2.0;
    let r = size as f64 * 0.3;
    (0..n)
        .map(|id| {
            let theta0: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let omega: f64 = rng.random_range(-0.35..0.35);
            let mut ep = Episode {
                id: id as u32,
                steps,
                size,
                nq: 1,
                nv: 1,
                action_dim: 1,
                n_targets: 2,
                images: Vec::new(),
                time: Vec::new(),
                qpos: Vec::new(),
                qvel: Vec::new(),
                targets: Vec::new(),
                actions: Vec::new(),
                rewards: Vec::new(),
            };
            for t in 0..steps {
                let th = theta0 + omega * t as f64;
                let (x0, y0) = (c + r * th.cos(), c + r * th.sin());
                for y in 0..size {
                    for x in 0..size {
                        let d2 = (x as f64 - x0).powi(2) + (y as f64 - y0).powi(2);
                        let v = (255.0 * (-d2 / (2.0 * 1.5f64.powi(2))).exp()) as u8;
                        ep.images.extend([v, v, v]);
                    }
                }
                ep.time.push(t as f64);
                ep.qpos.push(th);
                ep.qvel.push(omega);
                ep.targets.extend([th.cos(), th.sin()]);
                ep.actions.push(0.0);
                ep.rewards.push(0.0);
            }
            ep
        })
        .collect()
}

/// R^2 of the least-squares linear map (with intercept) from states to each target, averaged.
fn linear_r2(states: &[Vec<f64>], targets: &[Vec<f64>]) -> f64 {
    let n = states.len();
    let d = states[0].len() + 1;
    let x: Vec<Vec<f64>> = states.iter().map(|s| s.iter().copied().chain([1.0]).collect()).collect();
    let mut xtx = vec![vec![0.0; d]; d];
    for row in &x {
        for i in 0..d {
            for j in 0..d {
                xtx[i][j] += row[i] * row[j];
            }
        }
    }
    let mut r2 = 0.0;
    for k in 0..targets[0].len() {
        let y: Vec<f64> = targets.iter().map(|t| t[k]).collect();
        let mut a = xtx.clone();
        let mut b: Vec<f64> = (0..d).map(|i| x.iter().zip(&y).map(|(r, y)| r[i] * y).sum()).collect();
        for i in 0..d {
            a[i][i] += 1e-9;
        }
        // Gaussian elimination.
        for i in 0..d {
            let p = a[i][i];
            for j in i + 1..d {
                let f = a[j][i] / p;
                for c in i..d {
                    a[j][c] -= f * a[i][c];
                }
                b[j] -= f * b[i];
            }
        }
        let mut w = vec![0.0; d];
        for i in (0..d).rev() {
            w[i] = (b[i] - (i + 1..d).map(|c| a[i][c] * w[c]).sum::<f64>()) / a[i][i];
        }
        let mean = y.iter().sum::<f64>() / n as f64;
        let (mut ss_res, mut ss_tot) = (0.0, 0.0);
        for (row, yi) in x.iter().zip(&y) {
            let pred: f64 = row.iter().zip(&w).map(|(a, b)| a * b).sum();
            ss_res += (yi - pred).powi(2);
            ss_tot += (yi - mean).powi(2);
        }
        r2 += 1.0 - ss_res / ss_tot;
    }
    r2 / targets[0].len() as f64
}

fn encode_all(enc: &Encoder, eps: &[Episode]) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let size = eps[0].size;
    let mut states = Vec::new();
    let mut targets = Vec::new();
    for ep in eps {
        let px: Vec<f32> = ep.images.iter().map(|&p| p as f32 / 255.0).collect();
        let x = Tensor::from_vec(px, (ep.steps, size, size, 3), &Device::Cpu).unwrap();
        let sp = enc.forward(&x).unwrap().to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        states.extend(sp);
        targets.extend((0..ep.steps).map(|t| ep.target(t).to_vec()));
    }
    (states, targets)
}

fn synthetic_config() -> TrainConfig {
    let mut cfg = TrainConfig::paper(Task::Pendulum);
    cfg.state_dim = 2;
    cfg.batch_sequences = 16;
    cfg.ramp_steps = 30;
    cfg.eval_every = 20;
    cfg.log_every = 10;
    cfg.phase1 = Convergence { min_steps: 150, max_steps: 150, patience: 3, min_improvement: 0.01 };
    cfg.phase2 = Convergence { min_steps: 60, max_steps: 60, patience: 3, min_improvement: 0.01 };
    cfg
}

#[test]
fn training_on_a_circling_dot_learns_its_position() {
    let (size, steps) = (16, 20);
    let cfg = synthetic_config();
    let data = TrainData::new(Task::Pendulum, circle_episodes(120, steps, size, 1), &cfg).unwrap();
    let test = circle_episodes(30, steps, size, 2);
    let mut trainer = Trainer::new(cfg.clone(), Task::Pendulum, size, Device::Cpu).unwrap();
    let (s0, y0) = encode_all(&trainer.enc, &test);
    let before = linear_r2(&s0, &y0);
    let mut rows = Vec::new();
    trainer.run(&data, |r| rows.push(r.clone()), |_| Ok(())).unwrap();
    let (s1, y1) = encode_all(&trainer.enc, &test);
    let after = linear_r2(&s1, &y1);
    eprintln!("linear R^2 of (cos, sin) from s_p: untrained {before:.3}, trained {after:.3}");
    assert!(after > 0.9, "trained R^2 {after:.3}");
    assert!(before < 0.9, "untrained R^2 {before:.3}");

    // The curriculum: alpha is 0 through phase 1, then ramps linearly to its final value.
    let p1: Vec<_> = rows.iter().filter(|r| r.phase == 1).collect();
    let p2: Vec<_> = rows.iter().filter(|r| r.phase == 2).collect();
    assert!(!p1.is_empty() && !p2.is_empty());
    assert!(p1.iter().all(|r| r.alpha == 0.0));
    let start = p2[0].step - 0; // first logged phase-2 step
    let phase2_start = trainer.progress.phase_start;
    for r in &p2 {
        let want = cfg.alpha * ((r.step - phase2_start) as f64 / cfg.ramp_steps as f64).min(1.0);
        assert!((r.alpha - want).abs() < 1e-9, "step {}: alpha {} expected {want}", r.step, r.alpha);
    }
    assert!(start >= 150 && p2.last().unwrap().alpha == cfg.alpha);
    // Velocity priors only take part once alpha > 0; every logged row has every active value.
    for r in &rows {
        let active = if r.alpha > 0.0 { 5 } else { 2 };
        assert_eq!(r.value.iter().filter(|v| v.is_some()).count(), active, "step {}", r.step);
        assert_eq!(r.grad_norm.iter().filter(|v| v.is_some()).count(), active, "step {}", r.step);
        assert!(r.total.is_finite() && r.wall_s >= 0.0);
    }
    assert_eq!(rows.iter().filter(|r| r.val_total.is_some()).count(), 210 / 20);
}

#[test]
fn settings_that_cannot_train_are_rejected() {
    let base = TrainConfig::default();
    let err = |c: TrainConfig, task: Task| c.resolve(task).validate(task).unwrap_err().to_string();
    assert!(err(TrainConfig { noise_std: 0.0, ..base.clone() }, Task::Pendulum).contains("noise_std must be > 0"));
    assert!(err(TrainConfig { validation_batches: 0, ..base.clone() }, Task::Pendulum).contains("validation_batches"));
    let short = TrainConfig {
        ramp_steps: 100,
        phase2: Convergence { min_steps: 10, max_steps: 100, ..Default::default() },
        ..base.clone()
    };
    assert!(err(short, Task::Pendulum).contains("must exceed train.ramp_steps"));
    // Ball in cup uses controllability (2 action dims) also under auto weights.
    let auto = TrainConfig { state_dim: 1, weights: pve::stages::train::Weights::Auto, ..base.clone() };
    assert!(err(auto, Task::BallInCup).contains("needs state_dim >= 2"));
    let by_hand = TrainConfig { auto_velocity: pve::stages::train::AutoVelocity::RampStart, ..base.clone() };
    assert!(err(by_hand, Task::Pendulum).contains("train.auto_velocity applies to weights = \"auto\" only"));
    assert!(TrainConfig { state_dim: 1, ..base }.resolve(Task::Pendulum).validate(Task::Pendulum).is_ok());
}

#[test]
fn fused_adam_matches_the_tensor_formula() {
    // The CPU f32 update (one pass, large parameters in parallel chunks) against the same
    // Adam as tensor ops (what f64 runs), over a few steps with changing gradients: one
    // parameter large enough to be split into chunks, one small.
    use candle_core::Var;
    let params = |dtype: DType| -> Vec<(String, Var)> {
        [(0, 70_001), (1, 7)]
            .map(|(seed, n)| {
                let t = Tensor::randn(0f32, 1.0, n, &Device::Cpu).unwrap();
                let t = (t * (seed as f64 + 1.0)).unwrap().to_dtype(dtype).unwrap();
                (format!("p{seed}"), Var::from_tensor(&t).unwrap())
            })
            .into_iter()
            .collect()
    };
    let (p32, p64, p32_alone) = (params(DType::F32), params(DType::F64), params(DType::F32));
    for ((a, b), c) in p32.iter().zip(&p64).zip(&p32_alone) {
        b.1.set(&a.1.as_tensor().to_dtype(DType::F64).unwrap()).unwrap();
        c.1.set(a.1.as_tensor()).unwrap();
    }
    let start: Vec<Vec<f32>> = p32.iter().map(|(_, v)| v.as_tensor().to_vec1().unwrap()).collect();
    let (mut adam32, mut adam64) =
        (pve::model::adam::Adam::new(&p32, 1e-2).unwrap(), pve::model::adam::Adam::new(&p64, 1e-2).unwrap());
    // The same f32 run again on one thread: the chunks must not change a bit.
    let mut adam_alone = pve::model::adam::Adam::new(&p32_alone, 1e-2).unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    for step in 0..4 {
        for (p, adam, pool) in
            [(&p32, &mut adam32, None), (&p64, &mut adam64, None), (&p32_alone, &mut adam_alone, Some(&one))]
        {
            // Loss sum(p^3 / 3 + step * p): gradients p^2 + step, different every step.
            let mut loss: Option<Tensor> = None;
            for (_, v) in p.iter() {
                let l = ((v.as_tensor().powf(3.0).unwrap() / 3.0).unwrap() + (v.as_tensor() * step as f64).unwrap())
                    .unwrap()
                    .sum_all()
                    .unwrap();
                loss = Some(match loss {
                    None => l,
                    Some(t) => (t + l).unwrap(),
                });
            }
            let grads = loss.unwrap().backward().unwrap();
            match pool {
                Some(pool) => pool.install(|| adam.step(p, &grads)).unwrap(),
                None => adam.step(p, &grads).unwrap(),
            }
        }
    }
    for (a, c) in p32.iter().zip(&p32_alone) {
        let (a, c): (Vec<f32>, Vec<f32>) = (a.1.as_tensor().to_vec1().unwrap(), c.1.as_tensor().to_vec1().unwrap());
        assert_eq!(a, c, "fused Adam on 1 thread and on the default pool must give the same bits");
    }
    for ((a, b), start) in p32.iter().zip(&p64).zip(&start) {
        let a: Vec<f32> = a.1.as_tensor().to_vec1().unwrap();
        let b: Vec<f64> = b.1.as_tensor().to_vec1().unwrap();
        let worst = a.iter().zip(&b).map(|(x, y)| (*x as f64 - y).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-5, "fused f32 Adam differs from the tensor formula by {worst}");
        // Adam moves each entry by about lr per step: the parameters did change.
        let moved = a.iter().zip(start).map(|(x, s)| (x - s).abs()).fold(0.0, f32::max);
        assert!(moved > 0.02, "4 Adam steps moved the parameters by only {moved}");
    }
}
