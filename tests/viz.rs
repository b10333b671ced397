//! The smoke pipeline's nfq and viz outputs: the recording verifies with rerun's own tool and
//! holds the documented entities with the right counts; PNGs are real pictures; NFQ's curve
//! table has one row per (source, trial, epoch). Plus PCA against hand-computed projections.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use pve::stages::viz::Pca;

const BIN: &str = env!("CARGO_BIN_EXE_pve");

#[test]
fn pca_matches_a_hand_computed_projection() {
    // Points on the line y = 2x: one component, (1, 2) / sqrt(5), all the variance.
    let x = [1.0, 2.0, -1.0, -2.0, 2.0, 4.0, -2.0, -4.0];
    let pca = Pca::fit(&x, 2).unwrap();
    let s5 = 5f64.sqrt();
    assert!((pca.components[0][0] - 1.0 / s5).abs() < 1e-12 && (pca.components[0][1] - 2.0 / s5).abs() < 1e-12);
    let ev = pca.explained();
    assert!((ev[0] - 1.0).abs() < 1e-12 && ev[1].abs() < 1e-12, "{ev:?}");
    let p = pca.project(&[1.0, 2.0]);
    assert!((p[0] - s5).abs() < 1e-12 && p[1].abs() < 1e-12 && p[2] == 0.0, "{p:?}");
    // Mean 10 per axis, no covariance; variances (sample, n - 1 = 5) 8/5, 2/5, 32/5 along
    // axes 0, 1, 2: the components come out as axes 2, 0, 1.
    let x = [12.0, 10.0, 10.0, 8.0, 10.0, 10.0, 10.0, 11.0, 10.0, 10.0, 9.0, 10.0, 10.0, 10.0, 14.0, 10.0, 10.0, 6.0];
    let pca = Pca::fit(&x, 3).unwrap();
    let expect = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    for (c, e) in pca.components.iter().zip(expect) {
        for (a, b) in c.iter().zip(e) {
            assert!((a - b).abs() < 1e-9, "{:?}", pca.components);
        }
    }
    let var = [32.0 / 5.0, 8.0 / 5.0, 2.0 / 5.0];
    for (a, b) in pca.variance.iter().zip(var) {
        assert!((a - b).abs() < 1e-9, "{:?}", pca.variance);
    }
    assert_eq!(pca.project(&[12.0, 10.0, 10.0]), [0.0, 2.0, 0.0]);

    // Correlated 5-D data: every component is a unit eigenvector of the sample covariance,
    // orthogonal to the others, with its variance as eigenvalue, largest first.
    let d = 5;
    let x: Vec<f64> = (0..40)
        .flat_map(|i| {
            let (a, b, c) = ((i as f64 * 0.7).sin(), (i as f64 * 1.3).cos(), ((i * i) % 7) as f64 / 7.0);
            [a + 0.5 * b, 2.0 * a - c, b + 0.1 * c, a * b, c - 0.3 * a]
        })
        .collect();
    let pca = Pca::fit(&x, d).unwrap();
    let n = (x.len() / d) as f64;
    let mean: Vec<f64> = (0..d).map(|j| x.chunks(d).map(|r| r[j]).sum::<f64>() / n).collect();
    let cov = |i: usize, j: usize| x.chunks(d).map(|r| (r[i] - mean[i]) * (r[j] - mean[j])).sum::<f64>() / (n - 1.0);
    for (c, lambda) in pca.components.iter().zip(&pca.variance) {
        for i in 0..d {
            let av: f64 = (0..d).map(|j| cov(i, j) * c[j]).sum();
            assert!((av - lambda * c[i]).abs() < 1e-9, "not an eigenvector: {av} vs {}", lambda * c[i]);
        }
    }
    for (i, a) in pca.components.iter().enumerate() {
        for (j, b) in pca.components.iter().enumerate() {
            let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9, "components {i}, {j}: {dot}");
        }
    }
    assert!(pca.variance.windows(2).all(|w| w[0] >= w[1]), "{:?}", pca.variance);
}

/// Runs the smoke pipeline once into a temporary root.
fn smoke() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml");
    let out = Command::new(BIN).arg("run").arg(&file).arg("--root").arg(tmp.path()).arg("--quiet").output().unwrap();
    assert!(out.status.success(), "smoke pipeline failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let dir = tmp.path().join("smoke");
    (tmp, dir)
}

/// Fraction of non-white pixels and number of distinct colours of a PNG.
fn png_content(path: &Path) -> (f64, usize) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let px: Vec<&[u8]> = buf[..info.buffer_size()].chunks(3).collect();
    let ink = px.iter().filter(|p| p.iter().any(|&c| c < 250)).count() as f64 / px.len() as f64;
    let colours: BTreeSet<&[u8]> = px.iter().copied().collect();
    (ink, colours.len())
}

#[test]
fn smoke_pipeline_writes_nfq_curves_and_a_verified_recording() {
    let (_tmp, dir) = smoke();
    let p = pve::pipeline::Pipeline::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml")).unwrap();
    let config = |stage: &str| p.stage(stage).unwrap().config();
    let nfq: pve::stages::nfq::algorithm::NfqConfig = serde_json::from_value(config("nfq")).unwrap();
    let collect_test: pve::data::dataset::CollectArgs = serde_json::from_value(config("collect_test")).unwrap();

    // NFQ: one row per (source, trial, epoch).
    let rows = pve::stages::nfq::read_curves(&dir.join("nfq/curves.parquet")).unwrap();
    let keys: BTreeSet<(String, usize, usize)> =
        rows.iter().map(|r| (r.source.clone(), r.trial, r.result.epoch)).collect();
    let n = nfq.sources.len() * nfq.trials * nfq.epochs;
    assert_eq!((rows.len(), keys.len()), (n, n));
    let horizon = nfq.horizon.unwrap() as f64;
    assert!(rows.iter().all(|r| (0.0..=horizon).contains(&r.result.ret)), "returns outside [0, horizon]");
    // epochs.parquet: per (source, epoch) the mean, standard error, min and max over trials.
    let out = Command::new(common::python())
        .arg("-c")
        .arg(
            "import sys, polars as pl\n\
             c = pl.read_parquet(sys.argv[1]); e = pl.read_parquet(sys.argv[2])\n\
             g = c.group_by(['source', 'epoch']).agg(pl.col('return').mean().alias('m'), pl.col('return').min().alias('lo'), pl.col('return').max().alias('hi'), pl.col('return').std().alias('sd'), pl.len().alias('n'))\n\
             j = e.join(g, on=['source', 'epoch'])\n\
             assert j.height == e.height == g.height, (j.height, e.height, g.height)\n\
             assert ((j['mean'] - j['m']).abs() < 1e-9).all() and (j['min'] == j['lo']).all() and (j['max'] == j['hi']).all()\n\
             assert ((j['stderr'] - j['sd'] / j['n'].cast(pl.Float64).sqrt()).abs() < 1e-9).all()\n\
             print(e.height)",
        )
        .arg(dir.join("nfq/curves.parquet"))
        .arg(dir.join("nfq/epochs.parquet"))
        .output()
        .unwrap();
    assert!(out.status.success(), "epochs.parquet check failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let n_epochs: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(n_epochs, nfq.sources.len() * nfq.epochs);
    for f in ["curves.png", "summary.md", "q_networks.safetensors", "optimal.parquet"] {
        assert!(dir.join("nfq").join(f).exists(), "nfq/{f} missing");
    }
    // The optimal reference, and every source's final return as a fraction of it.
    let py = std::env::var("PVE_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&py)
        .arg("-c")
        .arg("import sys, polars as pl; o = pl.read_parquet(sys.argv[1]); print(o['return'][0], o['horizon'][0], o['method'][0])")
        .arg(dir.join("nfq/optimal.parquet"))
        .output()
        .unwrap();
    assert!(out.status.success(), "optimal.parquet: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let fields: Vec<&str> = text.split_whitespace().collect();
    let best: f64 = fields[0].parse().unwrap();
    assert!(best > 0.0 && best <= horizon, "{text}");
    assert_eq!(fields[1..], ["16", "beam", "search"], "{text}");
    let summary = std::fs::read_to_string(dir.join("nfq/summary.md")).unwrap();
    assert!(
        summary.contains(&format!("Optimal reference: {best:.2}")) && summary.contains("| of optimal |"),
        "{summary}"
    );

    // The recording: rerun's verifier accepts it ...
    let viz = dir.join("viz");
    let rrd = viz.join("recording.rrd");
    let rerun = common::python().with_file_name("rerun");
    let out = Command::new(&rerun).args(["rrd", "verify"]).arg(&rrd).output().unwrap();
    assert!(
        out.status.success(),
        "rerun rrd verify failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    // ... and it holds the documented entities with the right counts.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_rrd.py");
    let out = Command::new(common::python()).arg(&script).arg(&rrd).output().unwrap();
    assert!(out.status.success(), "read_rrd.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let test_frames = (collect_test.episodes * collect_test.steps) as u64;
    let steps = collect_test.steps as u64;
    assert_eq!(v["/states/positions"]["points"], test_frames, "{v}");
    assert_eq!(v["/camera"]["rows"], steps, "{v}");
    assert_eq!(v["/states/sequence"]["rows"], steps, "{v}");
    assert_eq!(v["/states/sequence"]["last_points"], steps, "{v}");
    assert_eq!(v["/states/sequence/velocity"]["rows"], steps - 1, "first step has no velocity: {v}");
    let snapshots = pve::stages::viz::read_snapshots(&dir.join("train/snapshots.parquet")).unwrap();
    assert!(snapshots.len() >= 3, "snapshots at step 0, every 5 steps and the end");
    assert_eq!(v["/training/states"]["rows"], snapshots.len() as u64, "{v}");
    assert_eq!(v["/nfq/trained/mean"]["rows"], nfq.epochs as u64, "{v}");
    assert!(v["/training/loss/variation"]["rows"].as_u64().unwrap() > 0, "{v}");
    assert!(v["/training/alpha"]["rows"].as_u64().unwrap() > 0, "{v}");
    assert_eq!(v["properties"]["experiment"], "smoke", "{v}");
    assert_eq!(v["properties"]["task"], "pendulum", "{v}");

    // PCA explained variance sums to one.
    let pca: serde_json::Value = serde_json::from_slice(&std::fs::read(viz.join("pca.json")).unwrap()).unwrap();
    let ev: f64 = pca["explained_variance_ratio"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).sum();
    assert!((ev - 1.0).abs() < 1e-9, "{pca}");

    // PNGs are pictures: ink and many colours (axes, text, points or curves).
    for png in
        [viz.join("positions.png"), viz.join("sequence.png"), viz.join("training.png"), dir.join("nfq/curves.png")]
    {
        let (ink, colours) = png_content(&png);
        assert!(ink > 0.01 && colours > 20, "{} looks blank: {ink:.3} ink, {colours} colours", png.display());
    }
}

#[test]
fn nfq_and_viz_reproduce_their_results_resume_and_name_bad_inputs() {
    let (_a, first) = smoke();
    let (_b, second) = smoke();
    for f in ["nfq/q_networks.safetensors", "viz/pca.json", "train/snapshots.parquet"] {
        assert_eq!(std::fs::read(first.join(f)).unwrap(), std::fs::read(second.join(f)).unwrap(), "{f} differs");
    }
    let returns = |d: &Path| -> Vec<f64> {
        pve::stages::nfq::read_curves(&d.join("nfq/curves.parquet")).unwrap().iter().map(|r| r.result.ret).collect()
    };
    assert_eq!(returns(&first), returns(&second));

    // An nfq run stopped after its first trial keeps that trial; run again as a stage, it
    // runs only the others and writes the uninterrupted run's files and bytes, whatever else
    // the stopped run left in its work directory. A trial kept under other settings is run
    // again; one kept from a run with another source beside is not (the sources' statistics
    // are each their own).
    use pve::stage::{Ctx, Existing, Resume, commit, work_dir};
    use pve::stages::nfq::{Nfq, algorithm::NfqConfig, nfq};
    let p = pve::pipeline::Pipeline::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml")).unwrap();
    let cfg: NfqConfig = serde_json::from_value(p.stage("nfq").unwrap().config()).unwrap();
    assert!(cfg.sources.len() * cfg.trials >= 2);
    let (model, encoded) = (first.join("train"), first.join("encode"));
    let stop = |_: &str, _: usize| -> anyhow::Result<()> { anyhow::bail!("stopped by the test") };
    let names = |dir: &Path| -> BTreeSet<String> {
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect()
    };
    let other = NfqConfig { epsilon: cfg.epsilon / 2.0, ..cfg.clone() };
    let more = NfqConfig { sources: [cfg.sources.clone(), vec!["two_frames".into()]].concat(), ..cfg.clone() };
    for (stopped_with, resumed) in [(&cfg, true), (&other, false), (&more, true)] {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("nfq");
        let work = work_dir(&out);
        let err = nfq(&model, &encoded, &work, stopped_with, 1, false, &stop).err().expect("the run stopped");
        assert!(format!("{err:#}").contains("stopped by the test"), "{err:#}");
        assert_eq!(std::fs::read_dir(work.join("trials")).unwrap().count(), 1);
        std::fs::write(work.join(".q_networks.safetensors.tmp-1-0"), "left by a kill").unwrap();
        std::fs::write(work.join("optimal.parquet"), "left by a failed run").unwrap();
        let ctx = Ctx {
            inputs: [("train".to_string(), model.clone()), ("encode".to_string(), encoded.clone())].into(),
            fingerprints: Default::default(),
            out: out.clone(),
            experiment: "smoke".into(),
            resume: false,
            progress: false,
            workers: 1,
            variants: Vec::new(),
        };
        let summary = commit(&Nfq { cfg: cfg.clone() }, ctx, Existing::Refuse, Resume::Auto).unwrap();
        assert_eq!(summary.line.contains("1 trial resumed"), resumed, "{}", summary.line);
        assert_eq!(summary.line.contains("resumed"), resumed, "{}", summary.line);
        assert!(!work.exists());
        assert_eq!(names(&out), names(&first.join("nfq")));
        for f in ["q_networks.safetensors", "epochs.parquet", "optimal.parquet"] {
            assert_eq!(std::fs::read(first.join("nfq").join(f)).unwrap(), std::fs::read(out.join(f)).unwrap(), "{f}");
        }
        assert_eq!(returns(tmp.path()), returns(&first));
    }

    // The two-frame diagnostic sources run on request, standardised from the encode tables.
    let tmp = tempfile::tempdir().unwrap();
    let sources = vec!["two_frames".to_string(), "two_frames_angle".into()];
    let two = NfqConfig { sources: sources.clone(), trials: 1, optimal_width: Some(0), ..cfg.clone() };
    let keep = |_: &str, _: usize| -> anyhow::Result<()> { Ok(()) };
    let r = nfq(&model, &encoded, tmp.path(), &two, 1, false, &keep).unwrap();
    assert_eq!(r.rows.len(), 2 * cfg.epochs);
    for s in &sources {
        assert_eq!(r.rows.iter().filter(|row| &row.source == s && row.result.ret.is_finite()).count(), cfg.epochs);
        assert!(r.markdown.contains(&format!("| {s} ")), "{s}: {}", r.markdown);
    }

    // Bad input: clear errors naming what is missing, and no output left behind.
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("nfq-out");
    let r = Command::new(BIN)
        .args(["nfq", "--model"])
        .arg(tmp.path().join("nope"))
        .arg("--encoded")
        .arg(first.join("encode"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("nope/model.safetensors"), "{err}");
    assert!(!out.exists());
    let r = Command::new(BIN)
        .args(["viz", "--model"])
        .arg(first.join("train"))
        .arg("--encoded")
        .arg(first.join("encode"))
        .arg("--test")
        .arg(first.join("collect_test"))
        .args(["--episode", "99", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("viz.episode = 99") && err.contains("4 episodes"), "{err}");
    assert!(!out.exists());
    let cfg = tmp.path().join("nfq.toml");
    std::fs::write(&cfg, "trials = 2\nepsilom = 0.5\n").unwrap();
    let r = Command::new(BIN)
        .args(["nfq", "--model"])
        .arg(first.join("train"))
        .arg("--encoded")
        .arg(first.join("encode"))
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("nfq.toml") && err.contains("epsilom"), "{err}");
}
