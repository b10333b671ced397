//! `pve train` on a real (tiny) collected dataset: outputs, Python interop, resume, bad input.

mod common;

use std::path::{Path, PathBuf};

use common::python;
use std::process::Command;

use candle_core::Device;
use pve::data::dataset::CollectArgs;
use pve::data::task::Task;
use pve::model::encoder::Encoder;
use pve::model::priors::Prior;
use pve::stages::collect::{self, CollectOptions};
use pve::stages::train::{self, Convergence, TrainConfig, TrainData, Trainer};

const BIN: &str = env!("CARGO_BIN_EXE_pve");

fn dataset(dir: &Path, steps: u32) -> PathBuf {
    let data = dir.join("data");
    let args = CollectArgs { episodes: 6, steps, size: 16, seed: 3, ..CollectArgs::new(Task::Pendulum) };
    collect::collect(&args, &data, &CollectOptions { workers: 2, shard: None, progress: false }).unwrap();
    data
}

fn tiny_config() -> TrainConfig {
    TrainConfig {
        batch_sequences: 4,
        ramp_steps: 4,
        eval_every: 6,
        log_every: 3,
        checkpoint_every: 5,
        validation_batches: 1,
        phase1: Convergence { min_steps: 6, max_steps: 12, ..Default::default() },
        phase2: Convergence { min_steps: 6, max_steps: 6, ..Default::default() },
        ..Default::default()
    }
}

fn write_config(dir: &Path, cfg: &TrainConfig) -> PathBuf {
    let path = dir.join("train.toml");
    std::fs::write(&path, toml::to_string(cfg).unwrap()).unwrap();
    path
}

#[test]
fn pve_train_writes_a_model_python_can_load_and_a_complete_log() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), 12);
    let out = tmp.path().join("model");
    let cfg = write_config(tmp.path(), &tiny_config());
    let st = Command::new(BIN)
        .args(["train", "--data", data.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--config", cfg.to_str().unwrap(), "--seed", "4"])
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let mut names: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(
        names,
        ["config.json", "log.parquet", "model.safetensors", "snapshots.parquet"],
        "no checkpoint or temporary left"
    );

    let (enc, meta) = Encoder::load(&out.join("model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!((enc.shape.image_size, enc.shape.state_dim), (16, 5));
    assert_eq!(meta["seed"], "4");
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(record["config"]["seed"], 4);
    assert_eq!(record["config"]["weights"]["inertia"], 0.1, "paper weights resolved for the pendulum");
    assert_eq!(record["versions"]["mujoco"], pve::data::sim::mujoco_version());
    assert!(record["versions"]["candle-core"].is_string());

    // The log: one row per logged step (first step and every 3rd), all columns present.
    let rows = train::read_log(&out.join("log.parquet")).unwrap();
    let steps: Vec<u64> = rows.iter().map(|r| r["step"].unwrap() as u64).collect();
    assert_eq!(steps, [0, 2, 5, 8, 11, 14, 17]);
    for r in &rows {
        for key in ["alpha", "lr", "wall_s", "total", "variation", "variation_weight", "variation_grad_norm"] {
            assert!(r[key].is_some(), "step {:?}: {key} missing", r["step"]);
        }
        let phase1 = r["phase"] == Some(1.0);
        assert_eq!(phase1, r["alpha"] == Some(0.0));
        assert_eq!(r["inertia"].is_some(), !phase1, "velocity priors only in phase 2");
        assert_eq!(r["controllability"], None, "weight 0: inactive");
    }
    assert!(rows.iter().filter(|r| r["val_total"].is_some()).count() == 3);

    let py = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_model.py"))
        .arg(&out)
        .output()
        .unwrap();
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    let v: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    assert_eq!(v["shapes"]["conv1.weight"], serde_json::json!([16, 3, 5, 5]));
    assert_eq!(v["shapes"]["fc1.weight"], serde_json::json!([128, 64 * 2 * 2]));
    assert_eq!(v["shapes"]["fc3.bias"], serde_json::json!([5]));
    assert_eq!(v["dtype"], "float32");
    assert_eq!(v["metadata"]["state_dim"], "5");
    assert_eq!(v["log_rows"], 7);
}

#[test]
fn training_is_deterministic_and_resume_continues_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = dataset(tmp.path(), 12);
    let cfg = tiny_config();
    let data = TrainData::load(&data_dir, &cfg).unwrap();
    let run_all = || {
        let mut t = Trainer::new(cfg.clone(), Task::Pendulum, 16, Device::Cpu).unwrap();
        t.run(&data, |_| {}, |_| Ok(())).unwrap();
        t
    };
    let (a, b) = (run_all(), run_all());
    let flat = |t: &Trainer| -> Vec<f32> {
        t.enc.params.iter().flat_map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    };
    assert_eq!(flat(&a), flat(&b), "same seed, same weights");

    // Interrupt after the checkpoint at step 10 (phase 1), resume in a fresh trainer.
    let ckpt = tmp.path().join("checkpoint.safetensors");
    let mut first = Trainer::new(cfg.clone(), Task::Pendulum, 16, Device::Cpu).unwrap();
    let record_path = tmp.path().join("unused");
    let _ = record_path;
    let err = first
        .run(
            &data,
            |_| {},
            |t| {
                t.save_checkpoint(&ckpt, &record(t))?;
                anyhow::bail!("interrupted at step {}", t.progress.step)
            },
        )
        .unwrap_err();
    assert_eq!(err.to_string(), "interrupted at step 5");
    let mut resumed = Trainer::new(cfg.clone(), Task::Pendulum, 16, Device::Cpu).unwrap();
    resumed.load_checkpoint(&ckpt, &record(&resumed)).unwrap();
    assert_eq!(resumed.progress.step, 5);
    resumed.run(&data, |_| {}, |_| Ok(())).unwrap();
    assert_eq!(flat(&resumed), flat(&a), "resumed training ends where the uninterrupted one does");
    let steps = |t: &Trainer| t.progress.log.iter().map(|r| (r.step, r.total.to_bits())).collect::<Vec<_>>();
    assert_eq!(steps(&resumed), steps(&a));

    // A checkpoint from another configuration is refused.
    let other = TrainConfig { learning_rate: 0.01, ..cfg.clone() };
    let mut t = Trainer::new(other, Task::Pendulum, 16, Device::Cpu).unwrap();
    let e = t.load_checkpoint(&ckpt, &record(&t)).unwrap_err().to_string();
    assert!(e.contains("another configuration"), "{e}");
}

fn record(t: &Trainer) -> train::TrainRecord {
    train::TrainRecord {
        format: "pve-train/1".into(),
        task: t.task.name.clone(),
        image_size: t.enc.shape.image_size,
        data_collect: serde_json::Value::Null,
        inputs: Default::default(),
        config: t.cfg.clone(),
        versions: pve::versions(),
    }
}

/// A tiny pendulum training under auto weights, logged every step: its config, the trainer
/// after the run, the data and the log rows.
fn auto_weight_run(
    data_dir: &Path,
    auto_velocity: train::AutoVelocity,
) -> (TrainConfig, Trainer, TrainData, Vec<train::LogRow>) {
    let cfg = TrainConfig {
        weights: train::Weights::Auto,
        auto_velocity,
        auto_calibration: 1,
        auto_warmup: 4,
        log_every: 1,
        phase2: Convergence { min_steps: 9, max_steps: 9, ..Default::default() },
        ..tiny_config()
    };
    let data = TrainData::load(data_dir, &cfg).unwrap();
    let mut t = Trainer::new(cfg.clone(), Task::Pendulum, 16, Device::Cpu).unwrap();
    let mut rows = Vec::new();
    t.run(&data, |r| rows.push(r.clone()), |_| Ok(())).unwrap();
    (cfg, t, data, rows)
}

/// A logged row's gradient norm of prior `p`.
fn g(r: &train::LogRow, p: Prior) -> f64 {
    r.grad_norm[p as usize].unwrap()
}

#[test]
fn auto_weights_balance_the_gradient_norms_then_hold() {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg, mut t, data, rows) = auto_weight_run(&dataset(tmp.path(), 12), train::AutoVelocity::AfterRamp);
    // Unit weights through the warm-up; one measurement then sets the weight that makes the
    // prior's weighted gradient norm 1/m of the variation prior's (m = 4 pulling priors on
    // the pendulum: slowness, inertia, inertia_abs, conservation), and it is held.
    let m = 4.0;
    assert!(rows[..4].iter().all(|r| r.weight[Prior::Slowness as usize] == 1.0));
    let cal = &rows[4];
    assert_eq!(cal.step, 4);
    let w = cal.weight[Prior::Slowness as usize];
    assert!((m * w * g(cal, Prior::Slowness) / g(cal, Prior::Variation) - 1.0).abs() < 1e-9);
    assert!(rows[4..].iter().all(|r| r.weight[Prior::Slowness as usize] == w));
    // Velocity priors: weight 1 while alpha ramps, calibrated at full alpha, then held.
    assert!(
        rows.iter()
            .filter(|r| r.phase == 2 && r.alpha > 0.0 && r.alpha < cfg.alpha)
            .all(|r| r.weight[Prior::Inertia as usize] == 1.0)
    );
    let full: Vec<_> = rows.iter().filter(|r| r.phase == 2 && r.alpha == cfg.alpha).collect();
    assert!(full.len() >= 2, "{} rows at full alpha", full.len());
    for p in [Prior::Inertia, Prior::InertiaAbs, Prior::Conservation] {
        let w = full[0].weight[p as usize];
        assert!((m * w * g(full[0], p) / g(full[0], Prior::Variation) - 1.0).abs() < 1e-9, "{p:?}");
        assert!(full.iter().all(|r| r.weight[p as usize] == w), "{p:?} held after calibration");
        assert_eq!(t.progress.weights[&p], w);
    }
    assert_eq!(t.progress.weights[&Prior::Variation], 1.0);
    assert!(!t.progress.weights.contains_key(&Prior::Controllability), "not a pendulum prior");
    // The convergence test validates the objective being trained: with every weight doubled
    // the validation loss doubles; the plateau's best was measured with the final weights.
    assert_eq!(t.progress.best_val_weights, t.progress.weights);
    let val = t.validation_loss(&data).unwrap();
    t.progress.weights.values_mut().for_each(|w| *w *= 2.0);
    let doubled = t.validation_loss(&data).unwrap();
    assert!((doubled / val - 2.0).abs() < 1e-5, "validation {val} -> {doubled} with doubled weights");
}

#[test]
fn ramp_start_calibrates_the_velocity_priors_at_the_final_alpha_before_the_ramp() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = dataset(tmp.path(), 12);
    let (cfg, t, _, rows) = auto_weight_run(&data_dir, train::AutoVelocity::RampStart);
    let m = 4.0;
    // Phase 2's first step trains at alpha 0, where the velocity priors vanish; their norms,
    // measured at the final alpha, set weights that balance them against variation as at the
    // end of the ramp, and those weights hold through the ramp and after it.
    let first = rows.iter().position(|r| r.phase == 2).unwrap();
    let cal = &rows[first];
    assert_eq!(cal.alpha, 0.0);
    assert!(rows[first + 1..].iter().any(|r| r.alpha > 0.0 && r.alpha < cfg.alpha), "a row inside the ramp");
    assert!(rows[first + 1..].iter().any(|r| r.alpha == cfg.alpha), "a row at the final alpha");
    for p in [Prior::Inertia, Prior::InertiaAbs, Prior::Conservation] {
        assert!(rows[..first].iter().all(|r| r.weight[p as usize] == 0.0), "{p:?} unset in phase 1");
        assert!(cal.value[p as usize].is_none(), "{p:?} has no loss at alpha 0");
        let w = cal.weight[p as usize];
        assert!(g(cal, p) > 0.0 && w > 0.0 && w != 1.0, "{p:?}: norm {} weight {w}", g(cal, p));
        assert!((m * w * g(cal, p) / g(cal, Prior::Variation) - 1.0).abs() < 1e-9, "{p:?}");
        assert!(rows[first..].iter().all(|r| r.weight[p as usize] == w), "{p:?} held");
        assert_eq!(t.progress.weights[&p], w);
    }
    // Not after the ramp: the weights a later measurement at the final alpha would set differ
    // (the states moved), so the test above is not the after-ramp rule by another name.
    let (_, after, _, _) = auto_weight_run(&data_dir, train::AutoVelocity::AfterRamp);
    assert_ne!(after.progress.weights[&Prior::Inertia], t.progress.weights[&Prior::Inertia]);
}

fn train_err(data: &Path, out: &Path, cfg: &TrainConfig, extra: &[&str]) -> String {
    let c = write_config(out.parent().unwrap(), cfg);
    let st = Command::new(BIN)
        .args([
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--config",
            c.to_str().unwrap(),
        ])
        .args(extra)
        .output()
        .unwrap();
    assert!(!st.status.success());
    String::from_utf8_lossy(&st.stderr).into_owned()
}

#[test]
fn bad_training_input_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), 8);
    let out = tmp.path().join("out");

    let e = train_err(&data, &out, &tiny_config(), &[]);
    assert!(e.contains("has 8 steps, shorter than train.sequence_length = 10"), "{e}");

    let cfg = TrainConfig { sequence_length: 5, learning_rate: 1e30, ..tiny_config() };
    let e = train_err(&data, &tmp.path().join("nan"), &cfg, &[]);
    assert!(e.contains("step ") && e.contains("is NaN") || e.contains("is inf"), "{e}");
    assert!(!tmp.path().join("nan/model.safetensors").exists(), "a failed training leaves no model");

    let cfg = TrainConfig { sequence_length: 5, ..tiny_config() };
    let e = train_err(&data, &tmp.path().join("none"), &cfg, &["--resume"]);
    assert!(e.contains("no checkpoint"), "{e}");
    // A corrupt checkpoint in the work directory an interrupted run left.
    let corrupt = tmp.path().join("corrupt");
    std::fs::create_dir_all(pve::stage::work_dir(&corrupt)).unwrap();
    std::fs::write(pve::stage::work_dir(&corrupt).join("checkpoint.safetensors"), b"garbage").unwrap();
    let e = train_err(&data, &corrupt, &cfg, &["--resume"]);
    assert!(e.contains("checkpoint") && e.contains("corrupt"), "{e}");
    // An output directory with someone's files in it is never written into.
    std::fs::create_dir_all(&corrupt).unwrap();
    std::fs::write(corrupt.join("notes.txt"), "mine").unwrap();
    let e = train_err(&data, &corrupt, &cfg, &[]);
    assert!(e.contains("is not empty"), "{e}");
    assert_eq!(std::fs::read_to_string(corrupt.join("notes.txt")).unwrap(), "mine");

    std::fs::write(tmp.path().join("bad.toml"), "learning_rat = 0.1\n").unwrap();
    let st = Command::new(BIN)
        .args(["train", "--data", data.to_str().unwrap(), "--out", tmp.path().join("x").to_str().unwrap()])
        .args(["--config", tmp.path().join("bad.toml").to_str().unwrap()])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&st.stderr);
    assert!(e.contains("bad.toml") && e.contains("line 1") && e.contains("unknown field `learning_rat`"), "{e}");

    // A model for 16 px frames cannot train on 24 px ones.
    let big = tmp.path().join("big");
    let args = CollectArgs { episodes: 2, steps: 12, size: 24, seed: 1, ..CollectArgs::new(Task::Pendulum) };
    collect::collect(&args, &big, &CollectOptions { workers: 1, shard: None, progress: false }).unwrap();
    let data24 = TrainData::load(&big, &tiny_config()).unwrap();
    let mut t = Trainer::new(tiny_config(), Task::Pendulum, 16, Device::Cpu).unwrap();
    let e = t.run(&data24, |_| {}, |_| Ok(())).unwrap_err().to_string();
    assert!(e.contains("dataset images are 24 px, the model expects 16 px"), "{e}");
}

#[test]
fn bench_train_reports_throughput_and_where_the_time_goes() {
    // The kept benchmark at a tiny size: one line of throughput, one of the step's parts.
    let out =
        Command::new(BIN).args(["bench", "train", "--size", "16", "--steps", "2", "--batch", "2"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let number = |after: &str, unit: &str| -> f64 {
        let rest = &text[text.find(after).unwrap_or_else(|| panic!("no '{after}' in:\n{text}")) + after.len()..];
        rest[..rest.find(unit).unwrap()].trim().parse().unwrap_or_else(|e| panic!("{after}: {e} in:\n{text}"))
    };
    assert!(text.contains("train step 16x16, batch 2x10 = 20 images"), "{text}");
    assert!(number("ms/step over 2 steps, ", "images/s") > 0.0, "{text}");
    // Printed to 0.1 ms, so a fast machine may show 0.0 for this tiny network: the parts only
    // have to be there and parse (no test depends on timing).
    for part in ["forward + losses ", "backward ", "Adam "] {
        assert!(number(part, " ms") >= 0.0, "{part} in:\n{text}");
    }
}
