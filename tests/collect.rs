//! Collect stage: rendering, determinism, sharding, round trip, re-simulation, Python interop,
//! bad input. Sizes are tiny so the whole file runs in seconds.

mod common;

use std::path::Path;

use common::python;
use std::process::Command;

use pve::data::dataset::CollectArgs;
use pve::data::dataset::Dataset;
use pve::data::episode::{self, Episode};
use pve::data::mcap_file;
use pve::data::sim::Simulator;
use pve::data::task::Task;
use pve::stages::collect::{self, CollectOptions, Shard};
use sha2::{Digest, Sha256};

fn small(task: Task, camera: &str) -> CollectArgs {
    CollectArgs {
        task,
        camera: camera.into(),
        episodes: 6,
        steps: 5,
        size: 24,
        seed: 7,
        episodes_per_file: 2,
        action_hold: 1,
        supersample: 1,
    }
}

fn opts(workers: usize, shard: Option<Shard>) -> CollectOptions {
    CollectOptions { workers, shard, progress: false }
}

fn all_views() -> Vec<(Task, &'static str)> {
    Task::ALL.iter().flat_map(|&t| t.cameras().iter().map(move |&c| (t, c))).collect()
}

/// Mean and standard deviation of the bytes.
fn stats(px: &[u8]) -> (f64, f64) {
    let n = px.len() as f64;
    let mean = px.iter().map(|&p| p as f64).sum::<f64>() / n;
    let var = px.iter().map(|&p| (p as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

fn differing_pixels(a: &[u8], b: &[u8]) -> usize {
    a.chunks(3).zip(b.chunks(3)).filter(|(x, y)| x != y).count()
}

fn digest_dir(dir: &Path, prefix: &str) -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix))
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap();
            (p.file_name().unwrap().to_string_lossy().into_owned(), format!("{:x}", Sha256::digest(&bytes)))
        })
        .collect();
    out.sort();
    out
}

#[test]
fn every_view_renders_a_visible_moving_scene() {
    for (task, camera) in all_views() {
        let mut sim = Simulator::with_camera(task, camera, 32, 1).unwrap();
        let ep = episode::record(&mut sim, 3, 0, 6, 32, 1).unwrap();
        for t in 0..ep.steps {
            let (mean, std) = stats(ep.image(t));
            assert!(mean > 30.0, "{task}/{camera}: frame {t} is nearly black (mean {mean:.1})");
            assert!(std > 5.0, "{task}/{camera}: frame {t} is nearly constant (std {std:.1})");
        }
        for t in 1..ep.steps {
            let moved = ep.qpos(t).iter().zip(ep.qpos(t - 1)).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            if moved > 0.02 {
                let d = differing_pixels(ep.image(t), ep.image(t - 1));
                assert!(d >= 3, "{task}/{camera}: state moved by {moved:.3} but only {d} pixels changed at step {t}");
            }
        }
    }
}

#[test]
fn cartpole_cameras_see_differently() {
    let mut moving = Simulator::with_camera(Task::Cartpole, "moving", 32, 1).unwrap();
    let mut fixed = Simulator::with_camera(Task::Cartpole, "static", 32, 1).unwrap();
    let a = episode::record(&mut moving, 1, 0, 3, 32, 1).unwrap();
    let b = episode::record(&mut fixed, 1, 0, 3, 32, 1).unwrap();
    assert_eq!(a.qpos, b.qpos, "same seed must give the same physics whatever the camera");
    let d = differing_pixels(a.image(0), b.image(0));
    assert!(d > 32 * 32 / 4, "moving and static views differ in only {d} pixels");
}

#[test]
fn same_arguments_give_identical_bytes_and_seeds_matter() {
    let tmp = tempfile::tempdir().unwrap();
    let args = small(Task::Pendulum, "front");
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    collect::collect(&args, &a, &opts(1, None)).unwrap();
    collect::collect(&args, &b, &opts(2, None)).unwrap();
    let (da, db) = (digest_dir(&a, ""), digest_dir(&b, ""));
    assert_eq!(da.len(), 3 + 2, "3 episode files + dataset.json + manifest");
    assert_eq!(da, db, "1 and 2 workers must write the same bytes");

    let c = tmp.path().join("c");
    collect::collect(&CollectArgs { seed: 8, ..args }, &c, &opts(2, None)).unwrap();
    for ((name, ha), (_, hc)) in digest_dir(&a, "episodes-").iter().zip(&digest_dir(&c, "episodes-")) {
        assert_ne!(ha, hc, "{name}: seeds 7 and 8 gave the same file");
    }
}

#[test]
fn shards_form_the_same_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let args = CollectArgs { episodes: 7, ..small(Task::Cartpole, "static") }; // 4 files
    let whole = tmp.path().join("whole");
    collect::collect(&args, &whole, &opts(2, None)).unwrap();

    let sharded = tmp.path().join("sharded");
    let r = collect::collect(&args, &sharded, &opts(1, Some("1/3".parse().unwrap()))).unwrap();
    assert!(!r.complete);
    let err = Dataset::open(&sharded).unwrap_err().to_string();
    assert!(err.contains("manifest.parquet"), "{err}");
    collect::collect(&args, &sharded, &opts(2, Some("0/3".parse().unwrap()))).unwrap();
    let again = collect::collect(&args, &sharded, &opts(1, Some("0/3".parse().unwrap())));
    assert!(again.unwrap_err().to_string().contains("already collected"));
    let other =
        collect::collect(&CollectArgs { seed: 99, ..args.clone() }, &sharded, &opts(1, Some("2/3".parse().unwrap())));
    assert!(other.unwrap_err().to_string().contains("another dataset"));
    let r = collect::collect(&args, &sharded, &opts(1, Some("2/3".parse().unwrap()))).unwrap();
    assert!(r.complete, "the last shard writes the manifest");

    assert_eq!(digest_dir(&whole, "episodes-"), digest_dir(&sharded, "episodes-"));
    assert_eq!(digest_dir(&whole, "dataset.json"), digest_dir(&sharded, "dataset.json"));
    let (w, s) = (Dataset::open(&whole).unwrap(), Dataset::open(&sharded).unwrap());
    assert_eq!(w.manifest, s.manifest);
    assert_eq!(w.manifest.len(), 7);
}

#[test]
fn reader_returns_what_was_recorded_and_physics_replays() {
    for (task, camera) in all_views() {
        let tmp = tempfile::tempdir().unwrap();
        let args = small(task, camera);
        collect::collect(&args, tmp.path(), &opts(2, None)).unwrap();
        let read: Vec<Episode> = Dataset::open(tmp.path()).unwrap().read_all().unwrap();
        assert_eq!(read.len(), 6);

        let mut sim = Simulator::with_camera(task, camera, 24, 1).unwrap();
        for ep in &read {
            let direct = episode::record(&mut sim, args.seed, ep.id, 5, 24, 1).unwrap();
            assert_eq!(&direct, ep, "{task}/{camera}: episode {} differs after the round trip", ep.id);

            let replay = episode::resimulate(task, ep).unwrap();
            for (name, a, b) in [
                ("qpos", &replay.qpos, &ep.qpos),
                ("qvel", &replay.qvel, &ep.qvel),
                ("targets", &replay.targets, &ep.targets),
            ] {
                let err = a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                assert!(err < 1e-9, "{task}: re-simulated {name} differs by {err}");
            }
            assert_eq!(replay.rewards, ep.rewards);
            // The episode starts from a random state, with random velocities, as documented.
            assert!(ep.qvel(0).iter().any(|v| v.abs() > 1e-6));
        }
        let starts: Vec<f64> = read.iter().map(|e| e.qpos(0)[0]).collect();
        assert!(starts.windows(2).all(|w| w[0] != w[1]), "{task}: episodes share a start");
    }
}

#[test]
fn held_actions_change_only_where_a_block_starts_and_the_hold_is_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let held = CollectArgs { steps: 7, action_hold: 3, episodes: 2, ..small(Task::Cartpole, "moving") };
    let every = CollectArgs { action_hold: 1, ..held.clone() };
    let (a, b) = (tmp.path().join("held"), tmp.path().join("every"));
    collect::collect(&held, &a, &opts(2, None)).unwrap();
    collect::collect(&every, &b, &opts(2, None)).unwrap();
    let (ha, eb) = (Dataset::open(&a).unwrap().read_all().unwrap(), Dataset::open(&b).unwrap().read_all().unwrap());
    for (h, e) in ha.iter().zip(&eb) {
        for t in [1, 2, 4, 5] {
            assert_eq!(h.action(t), h.action(t - 1), "episode {}: the action changed inside a block at step {t}", h.id);
        }
        for t in [3, 6] {
            assert_ne!(h.action(t), h.action(t - 1), "episode {}: no new action where a block starts (step {t})", h.id);
        }
        // The same stream: the first draw, the start and the first step's physics agree.
        assert_eq!(h.action(0), e.action(0));
        assert_eq!((h.qpos(1), h.qvel(1)), (e.qpos(1), e.qvel(1)));
        assert_ne!(h.action(1), e.action(1), "drawing every step must differ from holding");
    }
    let json = |d: &Path| std::fs::read_to_string(d.join("dataset.json")).unwrap();
    assert!(json(&a).contains("\"action_hold\": 3"), "dataset.json must record the hold: {}", json(&a));
    assert!(
        !json(&b).contains("action_hold"),
        "a hold of 1 is left out, so older datasets keep their bytes: {}",
        json(&b)
    );
}

#[test]
fn supersampled_frames_are_the_box_mean_of_a_larger_render_and_are_recorded() {
    let (n, k) = (16, 4);
    let mut fine = Simulator::with_camera(Task::Cartpole, "static", n * k, 1).unwrap();
    let mut coarse = Simulator::with_camera(Task::Cartpole, "static", n, 1).unwrap();
    let mut smooth = Simulator::with_camera(Task::Cartpole, "static", n, k).unwrap();
    for (x, theta) in [(0.0, 0.3), (0.83, -1.2), (-1.4, 2.9)] {
        let (mut big, mut plain, mut averaged) = (vec![], vec![], vec![]);
        for (sim, out) in [(&mut fine, &mut big), (&mut coarse, &mut plain), (&mut smooth, &mut averaged)] {
            sim.reset(&[x, theta], &[0.0, 0.0]);
            sim.render_into(out).unwrap();
        }
        assert_eq!(averaged.len(), n * n * 3);
        for (i, &v) in averaged.iter().enumerate() {
            let (y, xp, c) = (i / (n * 3), (i / 3) % n, i % 3);
            let sum: u32 = (0..k * k).map(|j| big[((y * k + j / k) * n * k + xp * k + j % k) * 3 + c] as u32).sum();
            let mean = (sum as f64 / (k * k) as f64).round() as u8;
            assert_eq!(v, mean, "x = {x}: pixel ({y}, {xp}) channel {c} is not the mean of its {k} x {k} block");
        }
        assert!(differing_pixels(&averaged, &plain) >= 8, "x = {x}: supersampling changed almost nothing");
    }

    let tmp = tempfile::tempdir().unwrap();
    let args = CollectArgs { supersample: 2, episodes: 2, ..small(Task::Pendulum, "front") };
    collect::collect(&args, tmp.path(), &opts(2, None)).unwrap();
    let json = std::fs::read_to_string(tmp.path().join("dataset.json")).unwrap();
    assert!(json.contains("\"supersample\": 2"), "dataset.json must record supersample: {json}");
    let mut sim = Simulator::with_camera(Task::Pendulum, "front", 24, 2).unwrap();
    for ep in Dataset::open(tmp.path()).unwrap().read_all().unwrap() {
        let direct = episode::record(&mut sim, args.seed, ep.id, 5, 24, 1).unwrap();
        assert_eq!(direct, ep, "episode {}: the collect did not render with supersample 2", ep.id);
    }
    for bad in [0, 9] {
        let err = CollectArgs { supersample: bad, ..args.clone() }.validate().unwrap_err().to_string();
        assert!(err.contains("supersample"), "supersample = {bad}: {err}");
    }
}

#[test]
fn rewards_and_targets_follow_the_task_definitions() {
    use std::f64::consts::PI;
    assert_eq!(Task::Pendulum.reward(&[0.0], &[0.0]), 1.0);
    assert!(Task::Pendulum.reward(&[PI], &[0.0]) < 1e-12);
    assert_eq!(Task::Pendulum.targets(&[PI / 2.0], &[3.0]), vec![(PI / 2.0).cos(), 1.0, 3.0]);
    assert_eq!(Task::Cartpole.reward(&[0.0, 0.0], &[0.0, 0.0]), 1.0);
    assert!(Task::Cartpole.reward(&[1.5, 0.0], &[0.0, 0.0]) < 0.6);
    // ball_in_cup: qpos = cup x, cup z, ball x, ball z.
    assert_eq!(Task::BallInCup.reward(&[0.1, 0.1, 0.12, 0.12], &[0.0; 4]), 1.0);
    assert_eq!(Task::BallInCup.reward(&[0.1, 0.1, 0.1, -0.2], &[0.0; 4]), 0.0);
}

#[test]
fn python_mcap_readers_decode_images_and_states() {
    let tmp = tempfile::tempdir().unwrap();
    let args = small(Task::BallInCup, "front");
    collect::collect(&args, tmp.path(), &opts(2, None)).unwrap();
    let out = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/interop_read.py"))
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "python reader failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    let ep = &Dataset::open(tmp.path()).unwrap().read_all().unwrap()[0];
    assert_eq!(v["manifest_rows"], 6);
    assert_eq!(v["image"]["schema"], "foxglove.RawImage");
    assert_eq!(v["image"]["encoding"], "rgb8");
    assert_eq!((v["image"]["width"].as_u64(), v["image"]["height"].as_u64()), (Some(24), Some(24)));
    assert_eq!((v["image"]["episode"].as_u64(), v["image"]["step"].as_u64()), (Some(0), Some(0)));
    assert_eq!(v["image"]["sha256"].as_str().unwrap(), format!("{:x}", Sha256::digest(ep.image(0))));
    let qpos: Vec<f64> = serde_json::from_value(v["state"]["qpos"].clone()).unwrap();
    let targets: Vec<f64> = serde_json::from_value(v["state"]["targets"].clone()).unwrap();
    assert_eq!(qpos, ep.qpos(0));
    assert_eq!(targets, ep.target(0));
    assert_eq!(v["state"]["targets_names"], Task::BallInCup.target_names().join(","));
    assert_eq!(v["counts"]["/camera/front"], 10, "2 episodes x 5 steps in the first file");
    assert_eq!(v["metadata"]["pve"]["task"], "ball_in_cup");
    assert_eq!(v["metadata"]["pve"]["mujoco_version"], pve::data::sim::mujoco_version());
}

/// Runs the binary; returns (success, stderr).
fn pve(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_pve")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn assert_fails(args: &[&str], needle: &str) {
    let (ok, err) = pve(args);
    assert!(!ok, "pve {args:?} should fail");
    assert!(err.contains(needle), "pve {args:?}: error does not mention '{needle}':\n{err}");
}

#[test]
fn bad_collect_arguments_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let o = out.to_str().unwrap();
    // A small valid collect, with `extra` replacing or adding flags.
    let base = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["collect", "--out", o, "--steps", "3"].iter().map(|s| s.to_string()).collect();
        for (flag, value) in [("--episodes", "1"), ("--size", "16")] {
            if !extra.contains(&flag) {
                v.extend([flag.to_string(), value.to_string()]);
            }
        }
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let run = |extra: &[&str], needle: &str| {
        let v = base(extra);
        assert_fails(&v.iter().map(String::as_str).collect::<Vec<_>>(), needle);
    };
    run(&["--task", "acrobot"], "unknown task 'acrobot'");
    run(&["--task", "cartpole", "--camera", "top"], "unknown camera 'top'");
    run(&["--task", "pendulum", "--size", "0"], "image size 0 px is out of range");
    run(&["--task", "pendulum", "--size", "100000"], "out of range");
    run(&["--task", "pendulum", "--episodes", "0"], "episodes = 0");
    run(&["--task", "pendulum", "--shard", "3/3"], "shard '3/3'");
    run(&["--task", "pendulum", "--action-hold", "0"], "action_hold = 0");
    run(&["--task", "pendulum", "--action-hold", "4"], "action_hold = 4: expected 1 to steps (3)");
    assert!(!out.exists(), "a rejected collect must not create its output directory");

    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    run(&["--task", "pendulum"], "is not empty");
    assert_eq!(std::fs::read_to_string(out.join("notes.txt")).unwrap(), "mine", "nothing lost");

    let blocked = tmp.path().join("file");
    std::fs::write(&blocked, "x").unwrap();
    let sub = blocked.join("sub");
    assert_fails(
        &[
            "collect",
            "--task",
            "pendulum",
            "--episodes",
            "1",
            "--steps",
            "3",
            "--size",
            "16",
            "--out",
            sub.to_str().unwrap(),
        ],
        "cannot create output directory",
    );
}

#[test]
fn corrupt_truncated_and_foreign_files_are_rejected() {
    let tmp = tempfile::tempdir().unwrap();
    let args = small(Task::Pendulum, "front");
    let dir = tmp.path().join("d");
    collect::collect(&args, &dir, &opts(1, None)).unwrap();
    let good = std::fs::read(dir.join("episodes-00000.mcap")).unwrap();

    let truncated = tmp.path().join("truncated.mcap");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    assert_fails(&["inspect", truncated.to_str().unwrap()], "truncated");

    let mut bytes = good.clone();
    for b in &mut bytes[200..260] {
        *b ^= 0x5a;
    }
    let corrupt = tmp.path().join("corrupt.mcap");
    std::fs::write(&corrupt, &bytes).unwrap();
    let (ok, err) = pve(&["inspect", corrupt.to_str().unwrap()]);
    assert!(!ok && err.contains("corrupt.mcap: not a valid pve episode file"), "{err}");

    let text = tmp.path().join("notes.mcap");
    std::fs::write(&text, "hello").unwrap();
    assert_fails(&["inspect", text.to_str().unwrap()], "not an MCAP file");

    // An MCAP file from another tool (no pve metadata): inspect lists its channels.
    let foreign = tmp.path().join("foreign.mcap");
    write_foreign(&foreign, None);
    let out = Command::new(env!("CARGO_BIN_EXE_pve")).arg("inspect").arg(&foreign).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("not written by pve collect") && text.contains("/camera/front"),
        "{text}"
    );
    // pve metadata, but /state carries another schema.
    let (info_map, _) = pve_metadata(&dir.join("episodes-00000.mcap"));
    let other = tmp.path().join("other_schema.mcap");
    write_foreign(&other, Some(info_map));
    assert_fails(&["inspect", other.to_str().unwrap()], "channel /camera/front has schema");

    // A dataset whose episode file was swapped for a truncated one.
    std::fs::write(dir.join("episodes-00001.mcap"), &good[..good.len() - 100]).unwrap();
    assert_fails(&["inspect", dir.to_str().unwrap()], "episodes-00001.mcap");
    // A dataset without its manifest is incomplete.
    std::fs::remove_file(dir.join("manifest.parquet")).unwrap();
    assert_fails(&["inspect", dir.to_str().unwrap()], "has not finished");
    assert!(mcap_file::read(&dir.join("episodes-00000.mcap")).is_ok());
}

fn pve_metadata(path: &Path) -> (std::collections::BTreeMap<String, String>, ()) {
    let buf = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    let idx = summary.metadata_indexes.iter().find(|m| m.name == "pve").unwrap();
    (mcap::read::metadata(&buf, idx).unwrap().metadata, ())
}

fn write_foreign(path: &Path, pve_meta: Option<std::collections::BTreeMap<String, String>>) {
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(path).unwrap())).unwrap();
    let schema = w.add_schema("other.Thing", "jsonschema", b"{}").unwrap();
    let ch = w.add_channel(schema, "/camera/front", "json", &Default::default()).unwrap();
    let header = mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: 0, publish_time: 0 };
    w.write_to_known_channel(&header, b"{}").unwrap();
    if let Some(m) = pve_meta {
        w.write_metadata(&mcap::records::Metadata { name: "pve".into(), metadata: m }).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn every_subcommand_has_help() {
    for sub in [&["collect"][..], &["inspect"], &["bench", "collect"]] {
        let mut args: Vec<&str> = sub.to_vec();
        args.push("--help");
        let out = Command::new(env!("CARGO_BIN_EXE_pve")).args(&args).output().unwrap();
        assert!(out.status.success(), "pve {args:?}");
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage: pve"));
    }
}
