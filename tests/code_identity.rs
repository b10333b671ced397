//! Stage code hashes follow the real module graph: what a stage's module reaches is hashed,
//! what it does not reach is not, and build.rs hashed the same closure this test computes.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use pve::pipeline::code_identity::{self, Generated};
use sha2::{Digest, Sha256};

const PROTOS: &[&str] =
    &["schemas/pve/episode.proto", "schemas/foxglove/RawImage.proto", "schemas/foxglove/CompressedImage.proto"];
const GENERATED: Generated = &[
    ("pve.rs", PROTOS),
    ("foxglove.rs", PROTOS),
    ("descriptors.bin", PROTOS),
    ("versions.rs", &["Cargo.lock"]),
    ("code_hash.rs", &[]),
];

fn manifest() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn closure(root: &Path, stage: &str) -> BTreeSet<String> {
    code_identity::closure(root, &format!("stages::{stage}"), GENERATED).unwrap()
}

fn hash(root: &Path, stage: &str) -> String {
    let mut h = Sha256::new();
    code_identity::digest(root, &closure(root, stage), &mut |b| h.update(b)).unwrap();
    format!("{:x}", h.finalize())
}

/// A copy of the crate's sources (src, schemas, Cargo.lock) to edit.
fn copy_tree() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                copy(&p, &to.join(e.file_name()))
            } else {
                std::fs::copy(&p, to.join(e.file_name())).map(|_| ()).unwrap()
            }
        }
    }
    copy(&manifest().join("src"), &tmp.path().join("src"));
    copy(&manifest().join("schemas"), &tmp.path().join("schemas"));
    std::fs::copy(manifest().join("Cargo.lock"), tmp.path().join("Cargo.lock")).unwrap();
    tmp
}

fn append(root: &Path, file: &str) {
    let path = root.join(file);
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str("\n// an edit\n");
    std::fs::write(path, text).unwrap();
}

#[test]
fn build_rs_hashed_every_stage_as_this_test_does() {
    let stages = code_identity::modules_in(&manifest(), "stages").unwrap();
    assert_eq!(
        stages,
        [
            "stages::collect",
            "stages::encode",
            "stages::import",
            "stages::nfq",
            "stages::probe",
            "stages::report",
            "stages::train",
            "stages::viz"
        ]
    );
    for module in stages {
        let stage = module.strip_prefix("stages::").unwrap();
        assert_eq!(pve::pipeline::code_hash::of(&module), hash(&manifest(), stage), "{module}");
    }
}

#[test]
fn each_stage_reaches_the_modules_it_runs_and_only_those() {
    let root = manifest();
    let train = closure(&root, "train");
    for f in [
        "src/kernels/direct.rs",
        "src/kernels/conv.rs",
        "src/kernels/gemm.rs",
        "src/model/encoder.rs",
        "src/model/priors.rs",
        "src/model/adam.rs",
        "src/data/task.rs",
        "src/data/tasks/pendulum.xml",
        "src/data/episode.rs",
        "src/data/mcap_file.rs",
        "src/data/proto.rs",
        "schemas/pve/episode.proto",
        "src/io/safetensors.rs",
        "src/stage.rs",
        "src/stages/train/trainer.rs",
        "Cargo.lock",
    ] {
        assert!(train.contains(f), "train's hash misses {f}: {train:?}");
    }
    for f in ["src/stages/viz.rs", "src/stages/probe.rs", "src/stages/nfq/mod.rs", "src/io/plot.rs", "src/main.rs"] {
        assert!(!train.contains(f), "train's hash covers {f}, which it never runs");
    }
    let collect = closure(&root, "collect");
    for f in
        ["src/data/sim.rs", "src/data/tasks/ball_in_cup.xml", "schemas/foxglove/RawImage.proto", "src/io/atomic.rs"]
    {
        assert!(collect.contains(f), "collect's hash misses {f}");
    }
    assert!(!collect.contains("src/kernels/direct.rs"), "collect renders, it does not run the encoder");
    // The probe's regressor and its Adam.
    let probe = closure(&root, "probe");
    assert!(probe.contains("src/model/mlp.rs") && probe.contains("src/model/adam.rs"), "{probe:?}");
    // viz reads NFQ's curves and the training log.
    let viz = closure(&root, "viz");
    assert!(viz.contains("src/stages/nfq/curves.rs") && viz.contains("src/stages/train/outputs.rs"), "{viz:?}");
}

#[test]
fn editing_the_train_kernels_makes_train_stale_and_editing_viz_does_not() {
    let tree = copy_tree();
    let root = tree.path();
    let before: Vec<String> = ["train", "viz", "collect"].iter().map(|s| hash(root, s)).collect();
    assert_eq!(before[0], hash(&manifest(), "train"), "the copy hashes like the tree");

    append(root, "src/kernels/direct.rs");
    assert_ne!(hash(root, "train"), before[0], "editing the AVX-512 kernels must make train stale");
    assert_eq!(hash(root, "collect"), before[2], "collect does not run the kernels");

    let after_kernels = hash(root, "train");
    append(root, "src/stages/viz.rs");
    assert_eq!(hash(root, "train"), after_kernels, "editing viz must not make train stale");
    assert_ne!(hash(root, "viz"), before[1]);

    // An embedded asset counts: the pendulum's MJCF model.
    append(root, "src/data/tasks/pendulum.xml");
    assert_ne!(hash(root, "collect"), before[2], "editing a task's MJCF must make collect stale");
}
