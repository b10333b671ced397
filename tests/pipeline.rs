//! `pve run` / `pve status`: reruns only what changed, survives interruption, rejects bad files.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_pve");

fn smoke_text() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml")).unwrap()
}

struct Exp {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    file: PathBuf,
}

impl Exp {
    fn new(text: &str) -> Exp {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("root");
        let file = tmp.path().join("exp.toml");
        std::fs::write(&file, text).unwrap();
        Exp { _tmp: tmp, root, file }
    }
    fn edit(&self, from: &str, to: &str) {
        let text = std::fs::read_to_string(&self.file).unwrap();
        assert!(text.contains(from), "pipeline text lacks '{from}'");
        std::fs::write(&self.file, text.replacen(from, to, 1)).unwrap();
    }
    fn cmd(&self, sub: &str, extra: &[&str]) -> Command {
        let mut c = Command::new(BIN);
        c.arg(sub).arg(&self.file).arg("--root").arg(&self.root).args(extra);
        c
    }
    /// `pve run --json`: stage name -> action.
    fn run(&self, extra: &[&str]) -> Vec<(String, String)> {
        let out = self.cmd("run", &[&["--json"], extra].concat()).output().unwrap();
        assert!(out.status.success(), "pve run failed:\n{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| (s["stage"].as_str().unwrap().to_string(), s["action"].as_str().unwrap().to_string()))
            .collect()
    }
    fn status(&self) -> Vec<(String, String)> {
        let out = self.cmd("status", &["--json"]).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v.as_array()
            .unwrap()
            .iter()
            .map(|s| (s["stage"].as_str().unwrap().to_string(), s["status"].as_str().unwrap().to_string()))
            .collect()
    }
    fn dir(&self) -> PathBuf {
        self.root.join("smoke")
    }
}

fn actions(v: &[(String, String)]) -> Vec<&str> {
    v.iter().map(|(_, a)| a.as_str()).collect()
}

#[test]
fn unchanged_pipeline_reruns_nothing_and_a_changed_key_reruns_its_stage() {
    let e = Exp::new(&smoke_text());
    assert_eq!(actions(&e.status()), ["missing"; 7]);
    assert_eq!(actions(&e.run(&[])), ["ran"; 7]);
    assert_eq!(actions(&e.run(&[])), ["skipped"; 7]);
    assert_eq!(actions(&e.status()), ["up-to-date"; 7]);
    let train_manifest = std::fs::read(e.dir().join("collect_train/manifest.parquet")).unwrap();

    // A test-split key: only collect_test reruns, the training episodes are reused.
    e.edit("episodes = 4", "episodes = 5");
    let st = e.status();
    assert_eq!(st[0].1, "up-to-date");
    assert!(st[1].1.contains("collect.test.episodes 4 -> 5"), "{st:?}");
    assert_eq!(
        actions(&e.run(&["--dry-run"])),
        ["skipped", "would run", "skipped", "would run", "would run", "would run", "would run"]
    );
    assert_eq!(actions(&e.run(&[])), ["skipped", "ran", "skipped", "ran", "ran", "ran", "ran"]);
    assert_eq!(std::fs::read(e.dir().join("collect_train/manifest.parquet")).unwrap(), train_manifest);
    let ds = pve::data::dataset::Dataset::open(&e.dir().join("collect_test")).unwrap();
    assert_eq!(ds.manifest.len(), 5);

    // A training key: only train reruns; the collected episodes are reused.
    e.edit("ramp_steps = 5", "ramp_steps = 6");
    assert!(e.status()[2].1.contains("train.ramp_steps 5 -> 6"), "{:?}", e.status());
    // --only refuses a stage whose inputs would rerun (staleness propagated from train).
    let out = e.cmd("run", &["--only", "probe"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs encode, which is not up to date"));
    assert_eq!(actions(&e.run(&[])), ["skipped", "skipped", "ran", "ran", "ran", "ran", "ran"]);

    // A shared collect key changes both splits and what is trained on them.
    e.edit("size = 16", "size = 20");
    assert_eq!(e.status()[2].1, "stale (input collect_train will rerun)");
    assert_eq!(actions(&e.run(&["--dry-run"])), ["would run"; 7]);
    assert_eq!(actions(&e.run(&[])), ["ran"; 7]);

    // --force, --until and --only select stages. A forced rerun that reproduces the same
    // bytes does not make its dependants stale.
    assert_eq!(
        actions(&e.run(&["--force", "collect_test"])),
        ["skipped", "ran", "skipped", "skipped", "skipped", "skipped", "skipped"]
    );
    e.edit("episodes_per_file = 100", "episodes_per_file = 3");
    assert_eq!(
        actions(&e.run(&["--until", "collect_train"])),
        ["ran", "not selected", "not selected", "not selected", "not selected", "not selected", "not selected"]
    );
    assert_eq!(
        actions(&e.run(&["--only", "collect_test"])),
        ["not selected", "ran", "not selected", "not selected", "not selected", "not selected", "not selected"]
    );
    assert_eq!(
        actions(&e.run(&["--only", "train"])),
        ["not selected", "not selected", "ran", "not selected", "not selected", "not selected", "not selected"]
    );
    // Encode waited for its changed inputs; train's input came back identical.
    assert_eq!(
        actions(&e.run(&["--force", "collect_train"])),
        ["ran", "skipped", "skipped", "ran", "ran", "ran", "ran"]
    );
}

#[test]
fn corrupt_stamp_deleted_or_altered_output_make_a_stage_stale() {
    let e = Exp::new(&smoke_text());
    e.run(&[]);
    let stamp = e.dir().join(".stamps/collect_train.json");
    std::fs::write(&stamp, "{ not json").unwrap();
    assert!(e.status()[0].1.contains("stamp is corrupt"));
    // Collect reruns and writes the same bytes, so train stays up to date.
    assert_eq!(actions(&e.run(&[])), ["ran", "skipped", "skipped", "skipped", "skipped", "skipped", "skipped"]);

    std::fs::remove_file(e.dir().join("collect_test/episodes-00000.mcap")).unwrap();
    assert!(e.status()[1].1.contains("output episodes-00000.mcap is missing"), "{:?}", e.status());
    assert_eq!(actions(&e.run(&[])), ["skipped", "ran", "skipped", "skipped", "skipped", "skipped", "skipped"]);

    let f = e.dir().join("collect_test/manifest.parquet");
    let mut bytes = std::fs::read(&f).unwrap();
    bytes.push(0);
    std::fs::write(&f, bytes).unwrap();
    assert!(e.status()[1].1.contains("output manifest.parquet changed"));
    assert_eq!(actions(&e.run(&[])), ["skipped", "ran", "skipped", "skipped", "skipped", "skipped", "skipped"]);

    std::fs::remove_dir_all(e.dir().join("train")).unwrap();
    assert!(e.status()[2].1.contains("is missing"));
    // Retraining gives the same model (its fingerprint leaves out the log and its wall
    // times), so encode and probe stay up to date.
    assert_eq!(actions(&e.run(&[])), ["skipped", "skipped", "ran", "skipped", "skipped", "skipped", "skipped"]);
}

#[test]
fn a_stage_killed_mid_way_is_rerun_and_leaves_nothing_that_looks_finished() {
    // Enough single-episode files that the run is surely still going when the first appears.
    let text = smoke_text()
        .replace("episodes = 8", "episodes = 400")
        .replace("episodes_per_file = 100", "episodes_per_file = 1");
    let e = Exp::new(&text);
    let mut child = e.cmd("run", &["--quiet"]).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    // Wait (no fixed sleep) until the stage has written into its temporary directory.
    let tmp_has_file = || {
        std::fs::read_dir(e.dir()).ok().into_iter().flatten().flatten().any(|d| {
            d.file_name().to_string_lossy() == ".collect_train.partial"
                && std::fs::read_dir(d.path())
                    .map(|r| r.flatten().any(|f| f.file_name().to_string_lossy().starts_with("episodes-")))
                    .unwrap_or(false)
        })
    };
    while !tmp_has_file() {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it could be interrupted");
        std::thread::yield_now();
    }
    child.kill().unwrap(); // SIGKILL: no chance to clean up
    child.wait().unwrap();

    assert!(!e.dir().join("collect_train").exists(), "an interrupted stage must not leave its output in place");
    assert!(!e.dir().join(".stamps/collect_train.json").exists());
    assert_eq!(e.status()[0].1, "missing");
    assert_eq!(actions(&e.run(&[])), ["ran"; 7]);
    let leftovers: Vec<_> = std::fs::read_dir(e.dir())
        .unwrap()
        .flatten()
        .map(|d| d.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".partial") || n.ends_with(".old"))
        .collect();
    assert!(leftovers.is_empty(), "temporary directories left behind: {leftovers:?}");
    assert_eq!(pve::data::dataset::Dataset::open(&e.dir().join("collect_train")).unwrap().manifest.len(), 400);

    // Output renamed into place but the stamp never written (killed in between): stale.
    std::fs::remove_file(e.dir().join(".stamps/collect_test.json")).unwrap();
    assert!(e.status()[1].1.contains("no stamp"));
    assert_eq!(actions(&e.run(&[])), ["skipped", "ran", "skipped", "skipped", "skipped", "skipped", "skipped"]);
}

#[test]
fn a_second_run_on_the_same_experiment_refuses() {
    let e = Exp::new(&smoke_text());
    std::fs::create_dir_all(e.dir()).unwrap();
    let lock = std::fs::File::options().create(true).truncate(false).write(true).open(e.dir().join(".lock")).unwrap();
    lock.try_lock().unwrap();
    let out = e.cmd("run", &[]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("another pve run is working on experiment 'smoke'"));
    drop(lock);
    assert_eq!(actions(&e.run(&[])), ["ran"; 7]);
}

fn run_err(text: &str) -> String {
    let e = Exp::new(text);
    let out = e.cmd("run", &[]).output().unwrap();
    assert!(!out.status.success(), "pipeline should be rejected:\n{text}");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.contains("exp.toml"), "error does not name the file:\n{err}");
    err
}

#[test]
fn bad_pipeline_files_give_line_numbered_errors() {
    let good = smoke_text();
    let err = run_err(&good.replace("[collect.test]", "[collect.test]\nepisdoes = 3"));
    assert!(err.contains("unknown field `episdoes`") && err.contains("line "), "{err}");

    let err = run_err(&good.replace("size = 16 ", "size = \"big\" "));
    assert!(err.contains("invalid type") && err.contains("line "), "{err}");

    let err = run_err(&good.replace("task = \"pendulum\"", "task = \"acrobot\""));
    assert!(err.contains("unknown variant `acrobot`") && err.contains("line "), "{err}");

    let err = run_err(&good.replace("[collect.test]\nepisodes = 4\n", "[collect.test]\n"));
    assert!(err.contains("missing field `episodes`"), "{err}");

    let err = run_err(&good.replace("camera = \"front\"", "camera = \"top\""));
    assert!(err.contains("unknown camera 'top'"), "{err}");

    let err = run_err(&good.replace("seed = 2", "seed = 1"));
    assert!(err.contains("own seed"), "{err}");

    let err = run_err("[experiment\nname = 'x'");
    assert!(err.contains("line 1"), "{err}");

    let e = Exp::new(&good);
    let out = e.cmd("run", &["--only", "nonsense"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("unknown stage 'nonsense'"));
}

#[test]
fn shipped_pipelines_parse() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
    let mut names = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let p = pve::pipeline::Pipeline::load(&path).unwrap();
        assert_eq!(format!("{}.toml", p.experiment), path.file_name().unwrap().to_string_lossy());
        names.push(p.experiment);
    }
    names.sort();
    assert_eq!(
        names,
        [
            "ball-in-cup",
            "ball-in-cup-96-fixed",
            "ball-in-cup-auto",
            "ball-in-cup-ramp-start",
            "ball-in-cup-resolution",
            "cartpole-moving",
            "cartpole-moving-hold",
            "cartpole-moving-hold-supersample",
            "cartpole-static",
            "cartpole-static-128",
            "cartpole-static-96",
            "cartpole-static-hold",
            "cartpole-static-hold-auto",
            "cartpole-static-hold-supersample",
            "cartpole-static-hold-supersample-8",
            "pendulum",
            "pendulum-auto",
            "pendulum-ramp-start",
            "pendulum-ros2",
            "pendulum-seeds",
            "quick",
            "smoke"
        ]
    );
}

#[test]
fn an_interrupted_training_resumes_from_its_checkpoint() {
    let e = Exp::new(&smoke_text());
    assert_eq!(
        actions(&e.run(&["--until", "collect_train"])),
        ["ran", "not selected", "not selected", "not selected", "not selected", "not selected", "not selected"]
    );
    // What a training killed after its first checkpoint leaves behind.
    let p = pve::pipeline::Pipeline::load(&e.file).unwrap();
    let cfg: pve::stages::train::TrainConfig = serde_json::from_value(p.stage("train").unwrap().config()).unwrap();
    let data = pve::stages::train::TrainData::load(&e.dir().join("collect_train"), &cfg).unwrap();
    let tmp = pve::stage::work_dir(&e.dir().join("train"));
    std::fs::create_dir_all(&tmp).unwrap();
    let task = pve::data::task::Task::Pendulum;
    let mut t = pve::stages::train::Trainer::new(cfg, task, 16, candle_core::Device::Cpu).unwrap();
    let mut record = t.record(&e.dir().join("collect_train")).unwrap();
    let stamp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(e.dir().join(".stamps/collect_train.json")).unwrap()).unwrap();
    record.inputs.insert("collect_train".into(), stamp["fingerprint"].as_str().unwrap().into());
    let ckpt = tmp.join(pve::stages::train::CHECKPOINT);
    let _ = t.run(
        &data,
        |_| {},
        |t| {
            t.save_checkpoint(&ckpt, &record)?;
            anyhow::bail!("killed")
        },
    );
    assert!(ckpt.exists());
    let out = e.cmd("run", &["--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["stages"][2]["action"], "ran");
    assert!(v["stages"][2]["summary"].as_str().unwrap().ends_with("(resumed)"), "{v}");
    assert!(!tmp.exists());
    assert!(!e.dir().join("train").join(pve::stages::train::CHECKPOINT).exists());
}

/// `pve run --json` on a sweep: run id -> action.
fn run_actions(e: &Exp, extra: &[&str]) -> Vec<(String, String)> {
    let out = e.cmd("run", &[&["--json"], extra].concat()).output().unwrap();
    assert!(out.status.success(), "pve run failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let runs = v["stages"].as_array().unwrap().iter();
    runs.map(|s| (s["run"].as_str().unwrap().to_string(), s["action"].as_str().unwrap().to_string())).collect()
}

fn ran(v: &[(String, String)]) -> Vec<&str> {
    v.iter().filter(|(_, a)| a == "ran" || a == "would run").map(|(r, _)| r.as_str()).collect()
}

const SWEEP: &str = "\n[sweep]\n\"train.seed\" = [0, 1]\n\"probe.seed\" = [0, 1]\n";

#[test]
fn a_sweep_shares_equal_stages_and_reruns_only_new_variants() {
    let e = Exp::new(&(smoke_text() + SWEEP));
    let all = run_actions(&e, &[]);
    // One collect per split serves both training seeds; one training serves both probe seeds.
    assert_eq!(
        ran(&all),
        [
            "collect_train",
            "collect_test",
            "train@train.seed=0",
            "train@train.seed=1",
            "encode@train.seed=0",
            "encode@train.seed=1",
            "probe@train.seed=0,probe.seed=0",
            "probe@train.seed=0,probe.seed=1",
            "probe@train.seed=1,probe.seed=0",
            "probe@train.seed=1,probe.seed=1",
            "nfq@train.seed=0",
            "nfq@train.seed=1",
            "viz@train.seed=0",
            "viz@train.seed=1",
        ]
    );
    assert!(ran(&run_actions(&e, &[])).is_empty(), "an unchanged sweep reruns nothing");

    // A variant computes what the same settings compute without a sweep, byte for byte; the
    // two training seeds differ.
    let plain = Exp::new(&smoke_text());
    plain.run(&[]);
    let read = |dir: PathBuf| std::fs::read(dir.join("metrics.parquet")).unwrap();
    assert_eq!(read(e.dir().join("probe@train.seed=0,probe.seed=0")), read(plain.dir().join("probe")));
    assert_ne!(read(e.dir().join("probe@train.seed=1,probe.seed=0")), read(plain.dir().join("probe")));
    let model = |dir: PathBuf| std::fs::read(dir.join("model.safetensors")).unwrap();
    assert_eq!(model(e.dir().join("train@train.seed=0")), model(plain.dir().join("train")));

    // A third probe seed adds two probe runs and nothing else; --variant and --only narrow it.
    e.edit("\"probe.seed\" = [0, 1]", "\"probe.seed\" = [0, 1, 2]");
    let plan = run_actions(&e, &["--dry-run"]);
    assert_eq!(ran(&plan), ["probe@train.seed=0,probe.seed=2", "probe@train.seed=1,probe.seed=2"]);
    let one = run_actions(&e, &["--variant", "train.seed=1", "--only", "probe"]);
    assert_eq!(ran(&one), ["probe@train.seed=1,probe.seed=2"]);
    let selected: Vec<&str> = one.iter().filter(|(_, a)| a != "not selected").map(|(r, _)| r.as_str()).collect();
    assert_eq!(
        selected,
        ["probe@train.seed=1,probe.seed=0", "probe@train.seed=1,probe.seed=1", "probe@train.seed=1,probe.seed=2"]
    );
    assert_eq!(ran(&run_actions(&e, &["--until", "probe"])), ["probe@train.seed=0,probe.seed=2"]);

    // Status: one row per run, naming the variants that use it.
    let out = e.cmd("status", &["--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), 16);
    assert!(rows.iter().all(|r| r["status"] == "up-to-date"));
    let train1 = rows.iter().find(|r| r["run"] == "train@train.seed=1").unwrap();
    assert_eq!(train1["variants"].as_array().unwrap().len(), 3);
    let text = String::from_utf8(e.cmd("status", &[]).output().unwrap().stdout).unwrap();
    assert!(text.contains("6 variants, 16 stage runs"), "{text}");
    assert!(text.lines().any(|l| l.trim_start().starts_with("train.seed=1,probe.seed=2  done")), "{text}");
}

#[test]
fn a_zip_pairs_its_lists() {
    let text = smoke_text() + "\n[[sweep.zip]]\n\"train.seed\" = [0, 1]\n\"probe.seed\" = [3, 4]\n";
    let e = Exp::new(&text);
    let plan = run_actions(&e, &["--dry-run", "--until", "probe"]);
    let probes: Vec<&str> = ran(&plan).into_iter().filter(|r| r.starts_with("probe")).collect();
    assert_eq!(probes, ["probe@train.seed=0,probe.seed=3", "probe@train.seed=1,probe.seed=4"]);
}

#[test]
fn bad_sweeps_are_named_with_their_line() {
    let good = smoke_text();
    let line = |text: &str, key: &str| text.lines().position(|l| l.starts_with(key)).unwrap() + 1;
    let check = |sweep: &str, key: &str, what: &str| {
        let text = format!("{good}\n{sweep}");
        let err = run_err(&text);
        let at = format!("(line {})", line(&text, key));
        assert!(err.contains(what) && err.contains(at.as_str()), "expected '{what}' and '{at}' in:\n{err}");
    };
    check("[sweep]\n\"train.sed\" = [0, 1]\n", "\"train.sed\"", "unknown field `sed`");
    check("[sweep]\n\"train.seed\" = []\n", "\"train.seed\"", "the list is empty");
    check("[sweep]\n\"train.seed\" = 3\n", "\"train.seed\"", "expected a list");
    check("[sweep]\n\"experiment.name\" = [\"a\", \"b\"]\n", "\"experiment.name\"", "cannot be swept");
    check("[sweep]\n\"bogus.seed\" = [1]\n", "\"bogus.seed\"", "no [bogus] section");
    check("[sweep]\n\"train.seed\" = [\"zero\"]\n", "\"train.seed\"", "invalid type");
    check(
        "[[sweep.zip]]\n\"train.seed\" = [0, 1]\n\"probe.seed\" = [0, 1, 2]\n",
        "\"probe.seed\"",
        "paired lists must have one length",
    );
    let e = Exp::new(&(good.clone() + SWEEP));
    let out = e.cmd("run", &["--variant", "train.seed=7"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("no variant has these settings"));
    let out = e.cmd("run", &["--variant", "nfq.seed=0"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("`nfq.seed` is not swept"));
}

/// NFQ in the report: every trial of every run is a sample, its final return the mean of its
/// last epochs, also as a fraction of the run's optimal reference.
#[test]
fn the_report_pools_nfq_trials_over_runs() {
    use polars::prelude::*;
    let sweep = "\n[sweep]\n\"nfq.seed\" = [0, 1]\n\n[report]\nstages = [\"train\", \"probe\", \"nfq\"]\n";
    let e = Exp::new(&(smoke_text() + sweep));
    run_actions(&e, &[]);
    let read = |path: PathBuf| ParquetReader::new(std::fs::File::open(path).unwrap()).finish().unwrap();
    let (mut finals, mut fractions) = (Vec::new(), Vec::new());
    for seed in 0..2 {
        let dir = e.dir().join(format!("nfq@nfq.seed={seed}"));
        let curves = read(dir.join("curves.parquet"));
        let optimal = read(dir.join("optimal.parquet")).column("return").unwrap().f64().unwrap().get(0).unwrap();
        let last = curves.column("epoch").unwrap().u32().unwrap().max().unwrap();
        for trial in 0..2u32 {
            let r = curves
                .clone()
                .lazy()
                .filter(col("source").eq(lit("true_state")).and(col("trial").eq(lit(trial))))
                .filter(col("epoch").cast(DataType::Int64).gt(lit(last as i64 - 5)))
                .collect()
                .unwrap();
            let v: Vec<f64> = r.column("return").unwrap().f64().unwrap().into_no_null_iter().collect();
            finals.push(v.iter().sum::<f64>() / v.len() as f64);
            fractions.push(finals.last().unwrap() / optimal);
        }
    }
    let table = read(e.dir().join("report/report.parquet"));
    let get = |metric: &str, c: &str| {
        let row = table
            .clone()
            .lazy()
            .filter(col("encoder").eq(lit("true_state")).and(col("metric").eq(lit(metric))))
            .collect()
            .unwrap();
        assert_eq!(row.height(), 1, "{row}");
        row.column(c).unwrap().cast(&DataType::Float64).unwrap().f64().unwrap().get(0).unwrap()
    };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let mut sorted = finals.clone();
    sorted.sort_by(f64::total_cmp);
    assert_eq!(get("nfq_final_return", "n"), 4.0, "2 runs x 2 trials");
    assert!((get("nfq_final_return", "mean") - mean(&finals)).abs() < 1e-9);
    assert!((get("nfq_final_return", "median") - 0.5 * (sorted[1] + sorted[2])).abs() < 1e-9);
    assert_eq!(get("nfq_final_return", "max"), sorted[3]);
    assert!((get("nfq_final_of_optimal", "mean") - mean(&fractions)).abs() < 1e-9);
    let md = std::fs::read_to_string(e.dir().join("report/report.md")).unwrap();
    assert!(md.contains("## NFQ: final greedy return") && md.contains("| true_state | 4 |"), "{md}");
}

#[test]
fn the_report_aggregates_every_variant_over_seeds() {
    use polars::prelude::*;
    let sweep = "\n[sweep]\n\"train.seed\" = [0, 1]\n\"probe.seed\" = [0, 1]\n\"probe.hidden\" = [32, 16]\n\n[report]\nstages = [\"train\", \"probe\"]\n";
    let e = Exp::new(&(smoke_text().replace("[probe]\n", "[probe]\ntwo_frames = true\n") + sweep));
    // Before the runs exist the report names what it is missing.
    let out = Command::new(BIN).arg("report").arg(&e.file).arg("--root").arg(&e.root).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("stage report needs probe@") && err.contains("not up to date"),
        "{err}"
    );
    // --variant runs that variant's stages, not the report over all of them.
    let one =
        run_actions(&e, &["--variant", "train.seed=0", "--variant", "probe.seed=0", "--variant", "probe.hidden=32"]);
    assert_eq!(ran(&one).len(), 7, "{one:?}");
    assert!(!ran(&one).contains(&"report"));
    let all = run_actions(&e, &[]);
    assert_eq!(all.last().unwrap(), &("report".to_string(), "ran".to_string()));

    let read = |path: PathBuf| ParquetReader::new(std::fs::File::open(path).unwrap()).finish().unwrap();
    let table = read(e.dir().join("report/report.parquet"));
    // The one row of setting probe.hidden=16 for an encoder, metric and target.
    let row_of = |encoder: &str, metric: &str, target: &str| {
        let row = table
            .clone()
            .lazy()
            .filter(
                col("setting")
                    .eq(lit("probe.hidden=16"))
                    .and(col("encoder").eq(lit(encoder)))
                    .and(col("metric").eq(lit(metric)))
                    .and(col("target").eq(lit(target))),
            )
            .collect()
            .unwrap();
        assert_eq!(row.height(), 1, "{row}");
        row
    };
    let row = row_of("trained", "test_mse", "sin_theta");
    let get = |c: &str| row.column(c).unwrap().cast(&DataType::Float64).unwrap().f64().unwrap().get(0).unwrap();
    // The same figures from the four runs' own metrics files.
    let sin_theta = |hidden: usize| {
        let mut values = Vec::new();
        for t in 0..2 {
            for p in 0..2 {
                let stage = format!("probe@train.seed={t},probe.seed={p},probe.hidden={hidden}");
                let m = read(e.dir().join(format!("{stage}/metrics.parquet")));
                let m = m
                    .lazy()
                    .filter(col("encoder").eq(lit("trained")).and(col("target").eq(lit("sin_theta"))))
                    .filter(col("metric").eq(lit("test_mse")))
                    .collect()
                    .unwrap();
                values.push(m.column("value").unwrap().f64().unwrap().get(0).unwrap());
            }
        }
        values
    };
    let values = sin_theta(16);
    let mean = values.iter().sum::<f64>() / 4.0;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
    assert_eq!(get("n"), 4.0);
    assert!((get("mean") - mean).abs() < 1e-12 && (get("stderr") - sd / 2.0).abs() < 1e-12);
    assert_eq!(get("min"), values.iter().copied().fold(f64::INFINITY, f64::min));
    assert_eq!(get("paper"), 0.0002);
    assert!((get("ratio") - mean / 0.0002).abs() < 1e-6);
    // Figures that do not depend on the seed that varies count once: GTC depends on the
    // training only (2 of the 4 runs are repeats), the true-state probe on the probe seed only.
    let n_of = |encoder: &str, metric: &str, target: &str| {
        row_of(encoder, metric, target).column("n").unwrap().u32().unwrap().get(0).unwrap()
    };
    assert_eq!(n_of("trained", "gtc_mean", "all"), 2);
    assert_eq!(n_of("true_state", "test_mse", "sin_theta"), 2);
    assert_eq!(n_of("two_frames", "test_mse", "theta_dot"), 2);
    // Each training counts once, also where two trainings took as many steps (equal values).
    let steps = |t: usize| {
        let log = pve::stages::train::read_log(&e.dir().join(format!("train@train.seed={t}/log.parquet"))).unwrap();
        log.last().unwrap()["step"].unwrap()
    };
    assert_eq!(steps(0), steps(1), "the smoke trainings run to their step limit");
    assert_eq!(n_of("trained", "train_steps", "all"), 2);
    assert_eq!(n_of("trained", "train_seconds", "all"), 2);

    // hidden 16 against 32, paired on the four seed pairs (trainings are shared: no pair).
    let pairs = read(e.dir().join("report/pairs.parquet"));
    let keys = pairs.column("key").unwrap().str().unwrap();
    assert!(keys.iter().all(|k| k == Some("probe.hidden")));
    let n = pairs.column("pairs").unwrap().u32().unwrap();
    assert!(n.iter().all(|v| v == Some(4)), "{pairs}");
    let metrics: Vec<Option<&str>> = pairs.column("metric").unwrap().str().unwrap().iter().collect();
    assert!(!metrics.contains(&Some("train_steps")));
    // The sin θ pair against the runs' own figures: the mean of the ratios and the ratio of
    // the means.
    let pair = pairs
        .clone()
        .lazy()
        .filter(col("encoder").eq(lit("trained")).and(col("metric").eq(lit("test_mse"))))
        .filter(col("target").eq(lit("sin_theta")))
        .collect()
        .unwrap();
    let (a, b) = (sin_theta(16), sin_theta(32));
    let pair_value = |c: &str| pair.column(c).unwrap().f64().unwrap().get(0).unwrap();
    let mean_ratio = a.iter().zip(&b).map(|(a, b)| a / b).sum::<f64>() / 4.0;
    assert!((pair_value("mean_ratio") - mean_ratio).abs() < 1e-9, "{pair}");
    let of_means = a.iter().sum::<f64>() / b.iter().sum::<f64>();
    assert!((pair_value("ratio_of_means") - of_means).abs() < 1e-9, "{pair}");
    let md = std::fs::read_to_string(e.dir().join("report/report.md")).unwrap();
    // Each setting's table per encoder ends with the trained encoder's error over the floor's.
    let floor = row_of("two_frames", "test_mse", "theta_dot");
    let floor = floor.column("mean").unwrap().f64().unwrap().get(0).unwrap();
    let trained = row_of("trained", "test_mse", "theta_dot");
    let trained = trained.column("mean").unwrap().f64().unwrap().get(0).unwrap();
    let table = md
        .split("### pendulum (front), probe.hidden=16: test MSE per encoder")
        .nth(1)
        .unwrap_or_else(|| panic!("{md}"));
    let line = table.lines().find(|l| l.starts_with("| theta_dot |")).unwrap();
    assert!(line.ends_with(&format!(" {:.2} |", trained / floor)), "{line}");
    assert!(table.contains("| two true frames | paper | trained / two frames |"), "{table}");
    assert!(
        md.contains("| sin_theta |") && md.contains("## Training") && md.contains("probe.hidden: 16 vs 32"),
        "{md}"
    );
    assert!(e.dir().join("report/ratios.png").exists());

    // A report over some variants only: another set of inputs, so it reruns.
    let out = Command::new(BIN)
        .arg("report")
        .arg(&e.file)
        .arg("--root")
        .arg(&e.root)
        .args(["--variant", "train.seed=1", "--quiet"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = read(e.dir().join("report/report.parquet"));
    let n = table.column("n").unwrap().u32().unwrap();
    assert!(n.iter().all(|v| v.is_some_and(|v| v <= 2)), "{table}");
}
