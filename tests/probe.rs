//! Encode and probe: the regressor learns a known mapping and fails on noise; GTC and KNN-MSE
//! equal hand-computed values; the encode table has one row per frame with its columns.

use candle_core::{DType, Device};
use std::path::{Path, PathBuf};

use pve::data::dataset::CollectArgs;
use pve::data::episode::Episode;
use pve::data::task::Task;
use pve::model::encoder::{Encoder, EncoderShape};
use pve::stages::collect::{self, CollectOptions};
use pve::stages::encode;
use pve::stages::probe::{self, ProbeConfig};
use rand::{Rng, SeedableRng};

fn quick_cfg() -> ProbeConfig {
    ProbeConfig { epochs: 60, batch_size: 64, hidden: 64, ..Default::default() }
}

#[test]
fn probe_recovers_a_linear_map_and_not_noise() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (n_tr, n_te, ds, dy) = (1500, 300, 4, 2);
    let draw = |n: usize, rng: &mut rand_chacha::ChaCha8Rng| {
        let s: Vec<f64> = (0..n * ds).map(|_| rng.random_range(-1.0..1.0)).collect();
        let y: Vec<f64> = s
            .chunks(ds)
            .flat_map(|r| {
                [
                    2.0 * r[0] - r[1] + 0.01 * rng.random_range(-1.0..1.0),
                    0.5 * r[2] + r[3] + 0.01 * rng.random_range(-1.0..1.0),
                ]
            })
            .collect();
        (s, y)
    };
    let (s_tr, y_tr) = draw(n_tr, &mut rng);
    let (s_te, y_te) = draw(n_te, &mut rng);
    let split = |s: &[f64], y: &[f64]| probe::Split::from_row_major(s, ds, y, dy).unwrap();
    let r = probe::probe_states(&quick_cfg(), "linear", &split(&s_tr, &y_tr), &split(&s_te, &y_te)).unwrap();
    assert!(r.mse.iter().all(|&m| m < 0.01), "linear+noise map: test MSE {:?}", r.mse);

    // Targets independent of the states: nothing to learn, MSE near the target variance (1).
    let noise_tr: Vec<f64> = (0..n_tr * dy).map(|_| rng.random_range(-1.0..1.0)).collect();
    let noise_te: Vec<f64> = (0..n_te * dy).map(|_| rng.random_range(-1.0..1.0)).collect();
    let r = probe::probe_states(&quick_cfg(), "noise", &split(&s_tr, &noise_tr), &split(&s_te, &noise_te)).unwrap();
    assert!(r.mse.iter().all(|&m| m > 0.8), "noise targets: test MSE {:?}", r.mse);
    assert!(r.gtc.iter().all(|&g| g < 0.2), "noise GTC {:?}", r.gtc);
}

#[test]
fn gtc_and_knn_mse_match_hand_computed_values() {
    // Learned states (2-D) and true states (1-D) of four samples.
    let s = [0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 3.0, 3.0];
    let y = [0.0, 1.0, 4.0, 9.0];
    // Pearson of y with s[:,0] = (0,1,0,3): cov..., computed by hand below.
    let pearson = |a: &[f64], b: &[f64]| {
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
        let c: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
        c / (a.iter().map(|x| (x - ma).powi(2)).sum::<f64>() * b.iter().map(|x| (x - mb).powi(2)).sum::<f64>()).sqrt()
    };
    let want = pearson(&[0.0, 1.0, 0.0, 3.0], &y).abs().max(pearson(&[0.0, 0.0, 2.0, 3.0], &y).abs());
    let got = probe::gtc(&s, 2, &y, 1);
    assert!((got[0] - want).abs() < 1e-12, "{got:?} vs {want}");
    // GTC of a perfectly anti-correlated dimension is 1.
    assert!((probe::gtc(&[1.0, 2.0, 3.0], 1, &[-2.0, -4.0, -6.0], 1)[0] - 1.0).abs() < 1e-12);

    // k = 1 nearest neighbours in s: 0 -> 1 (d 1), 1 -> 0 (d 1), 2 -> 0 (d 2), 3 -> 2 (d sqrt 10).
    // Squared true-state distances: (0-1)^2, (1-0)^2, (4-0)^2, (9-4)^2 = 1, 1, 16, 25.
    assert!((probe::knn_mse(&s, 2, &y, 1, 1).unwrap() - (1.0 + 1.0 + 16.0 + 25.0) / 4.0).abs() < 1e-12);
    // k = 2: 0 -> {1, 2}: 1 + 16; 1 -> {0, 2} (d 1, sqrt 5): 1 + 9; 2 -> {0, 1} (d 2, sqrt 5): 16 + 9;
    // 3 -> {2, 1} (d sqrt 10, sqrt 13): 25 + 64.
    let want = ((1.0 + 16.0) / 2.0 + (1.0 + 9.0) / 2.0 + (16.0 + 9.0) / 2.0 + (25.0 + 64.0) / 2.0) / 4.0;
    assert!((probe::knn_mse(&s, 2, &y, 1, 2).unwrap() - want).abs() < 1e-12);
}

/// A collect of `args` encoded by an untrained encoder of `state_dim` states and written to
/// `dir/t.parquet`: the episodes, the encoded table and its path.
fn encoded(dir: &Path, args: &CollectArgs, state_dim: usize) -> (Vec<Episode>, encode::Encoded, PathBuf) {
    let data = dir.join("d");
    collect::collect(args, &data, &CollectOptions { workers: 1, shard: None, progress: false }).unwrap();
    let episodes = pve::data::dataset::Dataset::open(&data).unwrap().read_all().unwrap();
    let shape = EncoderShape { image_size: args.size as usize, state_dim };
    let enc = Encoder::new(shape, 1, DType::F32, &Device::Cpu).unwrap();
    let e = encode::encode_episodes(&enc, 10.0, args.task, &episodes).unwrap();
    let path = dir.join("t.parquet");
    encode::write(&path, &e, &[]).unwrap();
    (episodes, e, path)
}

#[test]
fn encode_writes_one_row_per_frame_with_the_documented_columns() {
    let tmp = tempfile::tempdir().unwrap();
    let args = CollectArgs { episodes: 3, steps: 6, size: 16, seed: 2, ..CollectArgs::new(Task::Cartpole) };
    let (episodes, e, path) = encoded(tmp.path(), &args, 4);
    let back = encode::read(&path).unwrap();
    assert_eq!(back.len(), 18, "one row per frame");
    assert_eq!(back.k, 4);
    let names: Vec<&str> = back.columns.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        ["action_0", "x", "cos_theta", "sin_theta", "x_dot", "theta_dot", "qpos_0", "qpos_1", "qvel_0", "qvel_1"]
    );
    for i in 0..back.len() {
        let first = back.step[i] == 0;
        assert_eq!(back.v[i * 4].is_nan(), first, "velocity is null exactly at each episode's first step");
        if !first {
            let want = 10.0 * (back.p[i * 4] - back.p[(i - 1) * 4]);
            assert!((back.v[i * 4] - want).abs() < 1e-5);
        }
        let ep = &episodes[back.episode[i] as usize];
        let t = back.step[i] as usize;
        assert_eq!(back.column("x").unwrap()[i], ep.target(t)[0]);
        assert_eq!(back.column("qvel_1").unwrap()[i], ep.qvel(t)[1]);
        assert_eq!(back.reward[i], ep.rewards[t]);
    }
    // Round trip (NaN != NaN, so velocities compare by bits).
    assert_eq!(
        (&back.episode, &back.step, &back.p, &back.reward, &back.columns),
        (&e.episode, &e.step, &e.p, &e.reward, &e.columns)
    );
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&back.v), bits(&e.v));
}

#[test]
fn encode_tables_are_read_by_column_name() {
    use polars::prelude::*;
    let tmp = tempfile::tempdir().unwrap();
    let args = CollectArgs { episodes: 2, steps: 5, size: 16, seed: 3, ..CollectArgs::new(Task::Pendulum) };
    let (_, e, path) = encoded(tmp.path(), &args, 2);
    let table = pve::io::frame::scan(&path).unwrap().collect().unwrap();
    // Another writer's column order: the same table.
    let shuffled = tmp.path().join("shuffled.parquet");
    let order = ["theta_dot", "v_1", "reward", "p_1", "step", "action_0", "v_0", "episode", "p_0"];
    let rest: Vec<String> =
        table.get_column_names().iter().map(|n| n.to_string()).filter(|n| !order.contains(&n.as_str())).collect();
    let reordered = table.select(order.iter().map(|s| s.to_string()).chain(rest)).unwrap();
    pve::io::frame::write(&shuffled, &reordered, &[]).unwrap();
    let back = encode::read(&shuffled).unwrap();
    assert_eq!((back.k, &back.episode, &back.step, &back.p, &back.reward), (e.k, &e.episode, &e.step, &e.p, &e.reward));
    for (name, v) in &e.columns {
        assert_eq!(back.column(name).unwrap(), v.as_slice(), "column {name}");
    }
    // The probe's rows: every frame but an episode's first, its states and targets by name.
    let targets: Vec<String> = ["cos_theta", "theta_dot"].map(String::from).to_vec();
    let split = probe::Split::read(&shuffled, &targets).unwrap();
    assert_eq!(split.states.get_column_names(), ["p_0", "p_1", "v_0", "v_1"]);
    assert_eq!((split.states.height(), split.targets.width()), (2 * 4, 2));
    let want: Vec<f64> = (0..e.len()).filter(|&i| e.step[i] > 0).map(|i| e.column("theta_dot").unwrap()[i]).collect();
    assert_eq!(pve::io::frame::floats(&split.targets, "theta_dot").unwrap(), want);

    // Bad tables: errors name the file and the column.
    let bad = |df: DataFrame| {
        let p = tmp.path().join("bad.parquet");
        pve::io::frame::write(&p, &df, &[]).unwrap();
        format!("{:#}", encode::read(&p).unwrap_err())
    };
    let err = bad(table.drop("v_1").unwrap());
    assert!(err.contains("bad.parquet") && err.contains("'v_1' missing"), "{err}");
    let err = bad(table.clone().lazy().with_column(col("episode").cast(DataType::Float64)).collect().unwrap());
    assert!(err.contains("'episode' has type f64, expected u32"), "{err}");
    let err = bad(table.clone().lazy().with_column(lit("x").alias("qpos_0")).collect().unwrap());
    assert!(err.contains("'qpos_0' has type str, expected f64"), "{err}");
    let err = bad(table.clone().lazy().with_column(col("p_1").cast(DataType::Float64)).collect().unwrap());
    assert!(err.contains("'p_1' has type f64, expected f32"), "{err}");
    let err = bad(table.clone().lazy().with_column(col("v_0").alias("v_2")).collect().unwrap());
    assert!(err.contains("'v_2' has no p_2"), "{err}");
    let err = bad(table.select(["episode", "step"]).unwrap());
    assert!(err.contains("no column 'p_0'"), "{err}");
    let err = format!("{:#}", probe::Split::read(&path, &["ball_x".to_string()]).unwrap_err());
    assert!(err.contains("t.parquet") && err.contains("'ball_x' missing"), "{err}");
}

#[test]
fn regressor_gradients_match_candle_autograd() {
    use candle_core::{Tensor, Var};
    use pve::model::mlp::Mlp;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (n, sizes) = (7, [3, 5, 4, 2]);
    let net = Mlp::new(&sizes, pve::model::mlp::Activation::Relu, &mut rng);
    let x: Vec<f32> = (0..n * sizes[0]).map(|_| rng.random_range(-1.0..1.0)).collect();
    let y: Vec<f32> = (0..n * sizes[3]).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut scratch = pve::model::mlp::Scratch::default();
    let (loss, grads) = net.mse_gradient(&mut scratch, &x, &y, n);

    let dev = Device::Cpu;
    let vars: Vec<(Var, Var)> = (0..3)
        .map(|l| {
            let w = Tensor::from_vec(net.weights[l].clone(), (sizes[l], sizes[l + 1]), &dev).unwrap();
            let b = Tensor::from_vec(net.biases[l].clone(), sizes[l + 1], &dev).unwrap();
            (Var::from_tensor(&w).unwrap(), Var::from_tensor(&b).unwrap())
        })
        .collect();
    let mut h = Tensor::from_vec(x.clone(), (n, sizes[0]), &dev).unwrap();
    for (l, (w, b)) in vars.iter().enumerate() {
        h = h.matmul(w.as_tensor()).unwrap().broadcast_add(b.as_tensor()).unwrap();
        if l < 2 {
            h = h.relu().unwrap();
        }
    }
    assert!(
        net.forward(&x, n)
            .iter()
            .zip(h.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .all(|(a, b)| (a - b).abs() < 1e-6)
    );
    let want = (h - Tensor::from_vec(y, (n, sizes[3]), &dev).unwrap()).unwrap().sqr().unwrap().mean_all().unwrap();
    assert!((want.to_scalar::<f32>().unwrap() - loss).abs() < 1e-6);
    let store = want.backward().unwrap();
    let close = |got: &[f32], t: &Tensor| {
        let t = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        got.len() == t.len() && got.iter().zip(&t).all(|(a, b)| (a - b).abs() < 1e-6 + 1e-4 * b.abs())
    };
    for (l, (w, b)) in vars.iter().enumerate() {
        assert!(close(&grads.weights[l], store.get(w).unwrap()), "layer {l} weight gradient");
        assert!(close(&grads.biases[l], store.get(b).unwrap()), "layer {l} bias gradient");
    }
}

/// `steps` counts Adam steps: whole epochs' worth is the same fit as `epochs`; fewer steps stop
/// mid-epoch, and 200 steps learn much less than 200 epochs.
#[test]
fn probe_steps_count_adam_steps() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let (n, d) = (640, 2);
    let x: Vec<f64> = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let y: Vec<f64> = x.chunks(d).map(|r| (3.0 * r[0]).sin() * r[1]).collect();
    let cfg = ProbeConfig { batch_size: 64, hidden: 32, ..Default::default() };
    let fit = |c: ProbeConfig| probe::regress(&c, &x, &y, &x, d, 1).unwrap();
    // 10 mini-batches an epoch.
    assert_eq!(fit(ProbeConfig { epochs: 3, ..cfg.clone() }), fit(ProbeConfig { steps: 30, ..cfg.clone() }));
    assert_ne!(fit(ProbeConfig { steps: 25, ..cfg.clone() }), fit(ProbeConfig { steps: 30, ..cfg.clone() }));
    let err = |p: Vec<f64>| probe::mse(&p, &y, 1)[0];
    let (few, many) =
        (err(fit(ProbeConfig { steps: 20, ..cfg.clone() })), err(fit(ProbeConfig { epochs: 100, ..cfg.clone() })));
    assert!(many < few / 2.0, "100 epochs {many} vs 20 steps {few}");
    // 0 is the epochs reading.
    assert_eq!(fit(ProbeConfig { epochs: 3, steps: 0, ..cfg.clone() }), fit(ProbeConfig { epochs: 3, ..cfg }));
}

#[test]
fn knn_mse_through_the_kd_tree_equals_brute_force() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (n, ds, dy, k) = (600, 10, 3, 5);
    let s: Vec<f64> = (0..n * ds).map(|_| rng.random::<f64>()).collect();
    let y: Vec<f64> = (0..n * dy).map(|_| rng.random::<f64>()).collect();
    let mut want = 0.0;
    for i in 0..n {
        let mut d: Vec<(f64, usize)> = (0..n)
            .filter(|&j| j != i)
            .map(|j| ((0..ds).map(|c| (s[i * ds + c] - s[j * ds + c]).powi(2)).sum(), j))
            .collect();
        d.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, j) in &d[..k] {
            want += (0..dy).map(|c| (y[i * dy + c] - y[j * dy + c]).powi(2)).sum::<f64>() / k as f64;
        }
    }
    want /= n as f64;
    let got = probe::knn_mse(&s, ds, &y, dy, k).unwrap();
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    let err = probe::knn_mse(&vec![0.0; 33 * 4], 33, &[0.0; 4], 1, 1).unwrap_err().to_string();
    assert!(err.contains("33 dimensions"), "{err}");
}

#[test]
fn two_true_frames_know_the_velocity_that_one_frame_does_not() {
    use polars::prelude::*;
    let tmp = tempfile::tempdir().unwrap();
    let args = CollectArgs { episodes: 80, steps: 20, size: 16, seed: 4, ..CollectArgs::new(Task::Pendulum) };
    let (_, e, path) = encoded(tmp.path(), &args, 2);

    // The rows and order of the encoder's split; the states are the positions at t, then their
    // change since t-1.
    let targets: Vec<String> = Task::Pendulum.target_names().iter().map(|s| s.to_string()).collect();
    let split = probe::Split::two_frames(&path, &targets, Task::Pendulum.position_targets()).unwrap();
    let encoded = probe::Split::read(&path, &targets).unwrap();
    assert_eq!(split.states.get_column_names(), ["cos_theta", "sin_theta", "cos_theta_change", "sin_theta_change"]);
    assert_eq!(split.targets, encoded.targets);
    let rows: Vec<usize> = (0..e.len()).filter(|&i| e.step[i] > 0).collect();
    let sin = e.column("sin_theta").unwrap();
    let change: Vec<f64> = rows.iter().map(|&i| sin[i] - sin[i - 1]).collect();
    assert_eq!(pve::io::frame::floats(&split.states, "sin_theta_change").unwrap(), change);

    // Learning: the first 60 episodes train, the last 20 test. Two frames give theta-dot (the
    // random start velocities are independent of the angle); the frame at t alone does not.
    let cut = split.targets.height() * 60 / 80;
    let part = |s: &probe::Split, cols: &[&str], rows: std::ops::Range<usize>| probe::Split {
        states: s.states.select(cols.iter().copied()).unwrap().slice(rows.start as i64, rows.len()),
        targets: s.targets.slice(rows.start as i64, rows.len()),
    };
    let n = split.targets.height();
    let probe_of = |cols: &[&str]| {
        let r =
            probe::probe_states(&quick_cfg(), "x", &part(&split, cols, 0..cut), &part(&split, cols, cut..n)).unwrap();
        r.mse[2]
    };
    let two = probe_of(&["cos_theta", "sin_theta", "cos_theta_change", "sin_theta_change"]);
    let one = probe_of(&["cos_theta", "sin_theta"]);
    assert!(two < 0.05 && one > 0.5, "theta-dot test MSE from two frames {two}, from one {one}");

    // A table whose episode skips a step: an error naming the file.
    let table = pve::io::frame::scan(&path).unwrap().collect().unwrap();
    let gap = tmp.path().join("gap.parquet");
    let kept = table.lazy().filter(col("episode").neq(lit(3u32)).or(col("step").neq(lit(7u32)))).collect().unwrap();
    pve::io::frame::write(&gap, &kept, &[]).unwrap();
    let err = format!("{:#}", probe::Split::two_frames(&gap, &targets, 2).unwrap_err());
    assert!(err.contains("gap.parquet") && err.contains("not consecutive steps"), "{err}");
}
