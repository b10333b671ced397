//! The fast CPU convolution op against candle's reference ops: values, gradients, odd shapes,
//! batch 1, thread-count independence, and whole training runs.

use candle_core::{DType, Device, Tensor, Var};
use pve::data::task::Task;
use pve::kernels::conv::{Kernels, conv_relu};
use pve::model::encoder::{Encoder, EncoderShape};
use pve::stages::train::{Convergence, TrainConfig, Trainer, sample_batch};
use rand::{Rng, SeedableRng};

fn random(shape: &[usize], seed: u64, scale: f32) -> Tensor {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(err <= 1e-4 * scale, "{what}: max error {err} (scale {scale})");
}

/// relu(conv(x) + b) in NHWC through candle's own ops.
fn reference(x: &Tensor, w: &Tensor, b: &Tensor, stride: usize, pad: usize) -> Tensor {
    let y = x.permute((0, 3, 1, 2)).unwrap().contiguous().unwrap().conv2d(w, pad, stride, 1, 1).unwrap();
    let y = y.broadcast_add(&b.reshape((1, b.dim(0).unwrap(), 1, 1)).unwrap()).unwrap().relu().unwrap();
    y.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap()
}

/// (y, dx, dw, db) of loss = sum(y * r) for a fixed random r.
fn run(fast: Option<Kernels>, shape: (usize, usize, usize, usize, usize), stride: usize, pad: usize) -> Vec<Vec<f32>> {
    let (n, h, w, cin, cout) = shape;
    let x = Var::from_tensor(&random(&[n, h, w, cin], 1, 1.0)).unwrap();
    let wt = Var::from_tensor(&random(&[cout, cin, 5, 5], 2, 0.3)).unwrap();
    let b = Var::from_tensor(&random(&[cout], 3, 0.1)).unwrap();
    let y = if let Some(kernels) = fast {
        conv_relu(x.as_tensor(), wt.as_tensor(), b.as_tensor(), (stride, pad), true, kernels).unwrap()
    } else {
        reference(x.as_tensor(), wt.as_tensor(), b.as_tensor(), stride, pad)
    };
    let r = random(y.dims(), 4, 1.0);
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    vec![flat(&y), flat(grads.get(&x).unwrap()), flat(grads.get(&wt).unwrap()), flat(grads.get(&b).unwrap())]
}

#[test]
fn fast_conv_matches_candle_values_and_gradients() {
    // Channels in multiples of 16 take the direct kernels (on AVX-512 CPUs), others im2col + GEMM;
    // Kernels::Gemm pins GEMM for all.
    let shapes = [
        (1, 8, 8, 3, 4),      // batch 1
        (3, 13, 11, 5, 7),    // odd sizes, non-square
        (20, 16, 16, 16, 32), // more images than work groups
        (2, 5, 5, 3, 2),      // smaller than the kernel's reach
        (1, 9, 7, 16, 16),    // direct: batch 1, odd sizes
        (3, 11, 13, 32, 64),  // direct: odd sizes, 4 registers of output channels
        (2, 6, 6, 48, 48),    // direct: 3 registers
        (2, 12, 10, 3, 16),   // direct forward and weights, GEMM input gradient (3 input channels)
    ];
    for kernels in [Kernels::Best, Kernels::Gemm] {
        for shape in shapes {
            for (stride, pad) in [(2, 2), (1, 0), (2, 0), (1, 2)] {
                if shape.1 + 2 * pad < 5 {
                    continue;
                }
                let (f, r) = (run(Some(kernels), shape, stride, pad), run(None, shape, stride, pad));
                for (i, what) in ["output", "input grad", "weight grad", "bias grad"].iter().enumerate() {
                    assert_close(&f[i], &r[i], &format!("{kernels:?} {shape:?} stride {stride} pad {pad}: {what}"));
                }
            }
        }
    }
}

#[test]
fn the_image_gets_no_gradient_but_the_weights_do() {
    let x = Var::from_tensor(&random(&[2, 8, 8, 3], 1, 1.0)).unwrap();
    let w = Var::from_tensor(&random(&[4, 3, 5, 5], 2, 0.3)).unwrap();
    let b = Var::from_tensor(&random(&[4], 3, 0.1)).unwrap();
    let y = conv_relu(x.as_tensor(), w.as_tensor(), b.as_tensor(), (2, 2), false, Kernels::Best).unwrap();
    let grads = y.sum_all().unwrap().backward().unwrap();
    assert!(grads.get(&x).is_none());
    assert!(grads.get(&w).is_some() && grads.get(&b).is_some());
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    for kernels in [Kernels::Best, Kernels::Gemm] {
        let in_pool = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let layer = pool.install(|| run(Some(kernels), (37, 16, 16, 16, 32), 2, 2));
            // 20 px reaches the paired-row kernels; 48 px gives fc1 enough work to split its
            // GEMM across the workers.
            let stack = pool.install(|| [encoder_grads(Some(kernels), 37, 20), encoder_grads(Some(kernels), 37, 48)]);
            (layer, stack)
        };
        let (one, three) = (in_pool(1), in_pool(3));
        assert_eq!(one.0, three.0, "{kernels:?} layer: 1 and 3 threads must give the same bits");
        assert_eq!(one.1, three.1, "{kernels:?} stack: 1 and 3 threads must give the same bits");
    }
}

/// The encoder's output and every parameter's gradient of sum(s_p * r), for `n` random frames
/// of `size` px: through the fast op with `kernels`, or plain candle ops (None).
fn encoder_grads(kernels: Option<Kernels>, n: usize, size: usize) -> Vec<Vec<f32>> {
    let shape = EncoderShape { image_size: size, state_dim: 5 };
    let mut enc = Encoder::new(shape, 7, DType::F32, &Device::Cpu).unwrap();
    enc.reference = kernels.is_none();
    enc.kernels = kernels.unwrap_or_default();
    let images = (random(&[n, size, size, 3], 5, 0.5) + 0.5).unwrap();
    let sp = enc.forward(&images).unwrap();
    let r = random(sp.dims(), 6, 1.0);
    let grads = (&sp * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let mut out = vec![flat(&sp)];
    out.extend(enc.params.iter().map(|(_, v)| flat(grads.get(v).unwrap())));
    out
}

#[test]
fn the_fused_encoder_matches_plain_candle_on_odd_sizes_and_batch_1() {
    // The whole encoder as one op (convolutions depth first on the direct kernels, or layer by layer
    // on GEMMs) against candle's conv2d and matmul: output and all 12 parameter gradients.
    for kernels in [Kernels::Best, Kernels::Gemm] {
        for (n, size) in [(1, 17), (3, 13), (2, 20), (5, 9)] {
            let (f, r) = (encoder_grads(Some(kernels), n, size), encoder_grads(None, n, size));
            assert_eq!(f.len(), 13);
            for (i, (a, b)) in f.iter().zip(&r).enumerate() {
                assert_close(a, b, &format!("{kernels:?} batch {n} size {size}: tensor {i}"));
            }
        }
    }
}

#[test]
fn training_with_the_fast_op_follows_the_reference_loss_curve() {
    let cfg = TrainConfig {
        state_dim: 3,
        batch_sequences: 6,
        ramp_steps: 5,
        eval_every: 1000,
        log_every: 1,
        phase1: Convergence { min_steps: 8, max_steps: 8, ..Default::default() },
        phase2: Convergence { min_steps: 8, max_steps: 8, ..Default::default() },
        ..Default::default()
    };
    let episodes: Vec<_> = (0..4)
        .map(|id| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(id);
            pve::data::episode::Episode {
                id: id as u32,
                steps: 12,
                size: 20,
                nq: 1,
                nv: 1,
                action_dim: 1,
                n_targets: 0,
                images: (0..12 * 20 * 20 * 3).map(|_| rng.random::<u8>()).collect(),
                time: vec![0.0; 12],
                qpos: vec![0.0; 12],
                qvel: vec![0.0; 12],
                targets: vec![],
                actions: (0..12).map(|_| rng.random_range(-1.0..1.0)).collect(),
                rewards: vec![0.0; 12],
            }
        })
        .collect();
    // Along one training run (phase 1, then phase 2 with all priors), at every step both
    // implementations evaluate every prior and its gradient from the same parameters.
    let mut t = Trainer::new(cfg.clone(), Task::Pendulum, 20, Device::Cpu).unwrap();
    let active = cfg.clone().resolve(Task::Pendulum).active(Task::Pendulum);
    for step in 0..16u64 {
        let batch = sample_batch(&episodes, &cfg, 1, step, &Device::Cpu).unwrap();
        if step == 8 {
            t.progress.phase = 2;
            t.progress.phase_start = 8;
        }
        t.progress.step = step;
        let alpha = t.alpha();
        let mut eval = |reference: bool| -> Vec<(f64, Vec<f32>)> {
            t.enc.reference = reference;
            pve::stages::train::losses(&t.enc, &batch, alpha, &active)
                .unwrap()
                .iter()
                .map(|(_, l)| {
                    let g = l.backward().unwrap();
                    let grad: Vec<f32> = t.enc.params.iter().flat_map(|(_, v)| flat(g.get(v).unwrap())).collect();
                    (l.to_scalar::<f32>().unwrap() as f64, grad)
                })
                .collect()
        };
        let (fast, slow) = (eval(false), eval(true));
        assert_eq!(fast.len(), if alpha == 0.0 { 2 } else { 5 });
        for (i, ((lf, gf), (ls, gs))) in fast.iter().zip(&slow).enumerate() {
            assert!((lf - ls).abs() <= 1e-5 * ls.abs().max(1e-3), "step {step} prior {i}: {lf} vs {ls}");
            assert_close(gf, gs, &format!("step {step} prior {i} gradient"));
        }
        t.enc.reference = false;
        t.step(&batch, false).unwrap();
    }
    let _ = DType::F32;
}
