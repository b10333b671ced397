//! `pve import` on logs written by stock Python tools (mcap-ros2-support, the Foxglove
//! protobuf writer) from pve's own rendered pendulum episodes, so the right answer is known:
//! lossless frames come back bit for bit, targets and actions exactly; JPEG frames come back
//! identical from every container; bad logs are clear errors that leave nothing behind.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use pve::data::dataset::{CollectArgs, Dataset};
use pve::data::episode::Episode;
use pve::data::import::{self, ImportConfig};
use pve::data::task::Task;
use pve::stages::collect::{self, CollectOptions};

const BIN: &str = env!("CARGO_BIN_EXE_pve");

struct Logs {
    tmp: tempfile::TempDir,
    native: PathBuf,
}

impl Logs {
    /// 6 episodes x 20 steps of the pendulum at 32 px, collected natively.
    fn new() -> Logs {
        let tmp = tempfile::tempdir().unwrap();
        let native = tmp.path().join("native");
        let args = CollectArgs { episodes: 6, steps: 20, size: 32, seed: 3, ..CollectArgs::new(Task::Pendulum) };
        collect::collect(&args, &native, &CollectOptions { workers: 2, shard: None, progress: false }).unwrap();
        Logs { tmp, native }
    }

    /// A log written by tests/make_bags.py.
    fn bag(&self, name: &str, format: &str, extra: &[&str]) -> PathBuf {
        let out = self.tmp.path().join(name);
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/make_bags.py");
        let o = Command::new(common::python())
            .arg(script)
            .arg(&self.native)
            .arg(&out)
            .arg(format)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "make_bags.py failed:\n{}", String::from_utf8_lossy(&o.stderr));
        out
    }

    fn import(&self, cfg: &ImportConfig, name: &str) -> anyhow::Result<Vec<Episode>> {
        let out = self.tmp.path().join(name);
        import::import(cfg, &out)?;
        Dataset::open(&out)?.read_all()
    }
}

/// The pendulum's targets from JointState (theta, theta_dot) and the action from `action`.
fn config(files: &[&Path], image: &str, action: (&str, &str), joints: &str) -> ImportConfig {
    let text = format!(
        r#"
name = "pendulum_log"
period = 0.05
steps = 20
size = 32
[image]
topic = "{image}"
[action]
topic = "{}"
fields = ["{}"]
bounds = [-1.0, 1.0]
[[targets]]
name = "cos_theta"
topic = "{joints}"
field = "position[0]"
apply = "cos"
[[targets]]
name = "sin_theta"
topic = "{joints}"
field = "position[0]"
apply = "sin"
[[targets]]
name = "theta_dot"
topic = "{joints}"
field = "velocity[0]"
"#,
        action.0, action.1
    );
    let mut cfg: ImportConfig = toml::from_str(&text).unwrap();
    cfg.files = files.iter().map(|f| f.to_path_buf()).collect();
    cfg
}

fn ros2_config(bag: &Path, image: &str) -> ImportConfig {
    config(&[bag], image, ("/cmd_vel", "linear.x"), "/joint_states")
}

fn assert_same_states(imported: &[Episode], native: &[Episode]) {
    assert_eq!(imported.len(), native.len());
    for (a, b) in imported.iter().zip(native) {
        assert_eq!((a.steps, a.size), (b.steps, b.size));
        assert_eq!(a.actions, b.actions, "episode {}: actions", b.id);
        for (x, y) in a.targets.iter().zip(&b.targets) {
            assert!((x - y).abs() < 1e-12, "episode {}: target {x} vs {y}", b.id);
        }
        assert_eq!(a.targets.len(), b.targets.len());
    }
}

#[test]
fn lossless_ros2_bag_comes_back_bit_for_bit() {
    let logs = Logs::new();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    for raw in ["rgb8", "bgr8"] {
        let bag = logs.bag(&format!("raw-{raw}.mcap"), "ros2", &["--raw", raw]);
        let eps = logs.import(&ros2_config(&bag, "/camera/image_raw"), &format!("raw-{raw}")).unwrap();
        assert_same_states(&eps, &native);
        for (a, b) in eps.iter().zip(&native) {
            assert!(a.images == b.images, "{raw}: episode {} frames differ", b.id);
        }
    }
    // PNG CompressedImage: lossless too.
    let bag = logs.bag("png.mcap", "ros2", &["--png"]);
    let eps = logs.import(&ros2_config(&bag, "/camera/image_raw/compressed"), "png").unwrap();
    assert!(eps.iter().zip(&native).all(|(a, b)| a.images == b.images), "PNG frames differ");
    // mono8: every pixel grey.
    let bag = logs.bag("raw-mono.mcap", "ros2", &["--raw", "mono8"]);
    let eps = logs.import(&ros2_config(&bag, "/camera/image_raw"), "raw-mono").unwrap();
    assert!(eps[0].images.chunks(3).all(|p| p[0] == p[1] && p[1] == p[2]));
}

#[test]
fn jpeg_frames_agree_across_ros2_foxglove_and_json() {
    let logs = Logs::new();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    let ros2 = logs.bag("jpeg.mcap", "ros2", &[]);
    let fox = logs.bag("fox.mcap", "foxglove", &[]);
    let json = logs.bag("fox-json.mcap", "foxglove-json", &[]);
    let a = logs.import(&ros2_config(&ros2, "/camera/image_raw/compressed"), "a").unwrap();
    let fox_cfg = |f: &Path| config(&[f], "/camera", ("/cmd", "effort[0]"), "/joint_states");
    let b = logs.import(&fox_cfg(&fox), "b").unwrap();
    let c = logs.import(&fox_cfg(&json), "c").unwrap();
    assert_same_states(&a, &native);
    assert_same_states(&b, &native);
    assert_same_states(&c, &native);
    // The same JPEG bytes in three containers decode to the same frames.
    for ((x, y), z) in a.iter().zip(&b).zip(&c) {
        assert!(x.images == y.images && y.images == z.images, "episode {}", x.id);
    }
    // And close to the rendered frames (JPEG quality 95, 4:4:4).
    let diff: f64 = a
        .iter()
        .zip(&native)
        .flat_map(|(x, y)| x.images.iter().zip(&y.images))
        .map(|(p, q)| (*p as f64 - *q as f64).abs())
        .sum::<f64>()
        / native.iter().map(|e| e.images.len()).sum::<usize>() as f64;
    assert!(diff < 2.0, "mean absolute difference {diff:.2} of 255");
    // Downscaled on import (32 -> 16 px): with a full decode, the 2 x 2 block means of the
    // full-size frames; through the 1/2 DCT scale, close to them.
    let mut small = ros2_config(&ros2, "/camera/image_raw/compressed");
    small.size = 16;
    small.jpeg_scaling = false;
    let s = logs.import(&small, "small-full").unwrap();
    let worst = s
        .iter()
        .zip(&block_means(&a))
        .flat_map(|(x, y)| x.images.iter().zip(&y.images))
        .map(|(p, q)| p.abs_diff(*q))
        .max();
    assert!(worst <= Some(1), "worst pixel difference {worst:?}");
    small.jpeg_scaling = true;
    let s = logs.import(&small, "small-dct").unwrap();
    let diff = mean_abs_diff(&s, &block_means(&a));
    assert!(diff < 3.0, "JPEG at 1/2 DCT scale against 2 x 2 block means: {diff:.2}");
}

/// 2 x 2 block means of every frame.
fn block_means(eps: &[Episode]) -> Vec<Episode> {
    eps.iter()
        .map(|e| {
            let (n, h) = (e.size, e.size / 2);
            let mut small = Episode { size: h, images: Vec::new(), ..e.clone() };
            for t in 0..e.steps {
                let f = e.image(t);
                for y in 0..h {
                    for x in 0..h {
                        for c in 0..3 {
                            let sum: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                                .iter()
                                .map(|(dx, dy)| f[((2 * y + dy) * n + 2 * x + dx) * 3 + c] as u32)
                                .sum();
                            small.images.push((sum as f64 / 4.0).round() as u8);
                        }
                    }
                }
            }
            small
        })
        .collect()
}

fn mean_abs_diff(a: &[Episode], b: &[Episode]) -> f64 {
    let n: usize = b.iter().map(|e| e.images.len()).sum();
    let sum: f64 = a
        .iter()
        .zip(b)
        .flat_map(|(x, y)| x.images.iter().zip(&y.images))
        .map(|(p, q)| (*p as f64 - *q as f64).abs())
        .sum();
    sum / n as f64
}

#[test]
fn area_filter_on_lossless_frames_is_the_block_mean() {
    let logs = Logs::new();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    let bag = logs.bag("raw.mcap", "ros2", &["--raw", "rgb8"]);
    let mut cfg = ros2_config(&bag, "/camera/image_raw");
    cfg.size = 16;
    let eps = logs.import(&cfg, "raw16").unwrap();
    let want = block_means(&native);
    // Exact up to rounding (the filter sums in f32).
    let worst =
        eps.iter().zip(&want).flat_map(|(x, y)| x.images.iter().zip(&y.images)).map(|(p, q)| p.abs_diff(*q)).max();
    assert!(worst <= Some(1), "worst pixel difference {worst:?}");
    // A crop: the right half's top 16 x 16 is taken as is.
    cfg.crop = Some([16, 0, 16, 16]);
    let eps = logs.import(&cfg, "crop").unwrap();
    let f = native[0].image(0);
    let want: Vec<u8> = (0..16).flat_map(|y| f[(y * 32 + 16) * 3..(y * 32 + 32) * 3].to_vec()).collect();
    assert_eq!(eps[0].image(0), &want[..]);
}

#[test]
fn ticks_follow_the_period_and_gaps_split_episodes() {
    let logs = Logs::new();
    let bag = logs.bag("jpeg.mcap", "ros2", &[]);
    // Twice the period: every other frame; the 120 steps on one clock become 60 ticks, 3
    // episodes of 20.
    let mut cfg = ros2_config(&bag, "/camera/image_raw/compressed");
    cfg.period = 0.1;
    let out = logs.tmp.path().join("slow");
    let r = import::import(&cfg, &out).unwrap();
    assert_eq!((r.ticks, r.episodes), (60, 3));
    let eps = Dataset::open(&out).unwrap().read_all().unwrap();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    assert_eq!(eps[0].targets[3..6], native[0].targets[6..9], "tick 1 shows step 2");
    // Steps of 50 ticks: 2 episodes from 120 ticks, a tail of 20 dropped and counted.
    let mut cfg = ros2_config(&bag, "/camera/image_raw/compressed");
    cfg.steps = 50;
    let r = import::import(&cfg, &logs.tmp.path().join("long")).unwrap();
    assert_eq!((r.episodes, r.dropped["tail shorter than steps"]), (2, 20));
    let md = std::fs::read_to_string(logs.tmp.path().join("long/import.md")).unwrap();
    assert!(
        md.contains(
            "| /camera/image_raw/compressed | image | sensor_msgs/msg/CompressedImage | cdr | log time | 120 | 100 | 20 |"
        ),
        "{md}"
    );
}

/// pve's own episode files are a Foxglove recording too (foxglove.RawImage and pve's messages
/// in protobuf): imported through the generic path, they give back the dataset they hold.
#[test]
fn pve_episode_files_import_as_a_foxglove_recording() {
    let logs = Logs::new();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    let text = r#"
name = "pendulum"
period = 0.05
size = 32
image = { topic = "/camera/front" }
action = { topic = "/action", fields = ["values[0]"] }
reward = { topic = "/reward", field = "value" }
targets = [
  { name = "cos_theta", topic = "/state", field = "targets[0]" },
  { name = "sin_theta", topic = "/state", field = "targets[1]" },
  { name = "theta_dot", topic = "/state", field = "targets[2]" },
]
"#;
    let mut cfg: ImportConfig = toml::from_str(text).unwrap();
    cfg.files = vec![logs.native.clone()];
    let eps = logs.import(&cfg, "self").unwrap();
    assert_eq!(eps.len(), native.len());
    for (a, b) in eps.iter().zip(&native) {
        assert!(a.images == b.images && a.actions == b.actions && a.targets == b.targets && a.rewards == b.rewards);
    }
    // The action's bounds default to the range in the log.
    let info = Dataset::open(&logs.tmp.path().join("self")).unwrap().info;
    let (lo, hi) = info.import.unwrap().action_bounds;
    let all: Vec<f64> = native.iter().flat_map(|e| e.actions.clone()).collect();
    assert_eq!((lo, hi), (all.iter().cloned().fold(f64::MAX, f64::min), all.iter().cloned().fold(f64::MIN, f64::max)));
}

#[test]
fn a_gap_in_the_log_ends_the_episode_and_files_never_join() {
    let logs = Logs::new();
    // 2 s missing after step 50. The default gap is two periods: the two ticks after the last
    // frame still take it, the next 38 are dropped. Runs of 52 and 70 ticks give 2 + 3
    // episodes, with tails of 12 and 10.
    let bag = logs.bag("gap.mcap", "ros2", &["--gap-after", "50", "--gap-seconds", "2"]);
    let out = logs.tmp.path().join("gap");
    let r = import::import(&ros2_config(&bag, "/camera/image_raw/compressed"), &out).unwrap();
    assert_eq!(r.episodes, 5, "{r:?}");
    assert_eq!(r.dropped["tail shorter than steps"], 22);
    assert_eq!(r.dropped["frame older than gap"], 38, "{r:?}");
    let eps = Dataset::open(&out).unwrap().read_all().unwrap();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    // The third episode starts at the first step after the gap: step 50 + 20 of episode 0.
    let flat: Vec<f64> = native.iter().flat_map(|e| e.targets.clone()).collect();
    assert_eq!(eps[2].targets[..3], flat[50 * 3..51 * 3]);
    // A directory (a rosbag2 bag: metadata.yaml beside the .mcap files) is its .mcap files in
    // name order.
    let bag_dir = logs.tmp.path().join("rosbag2_dir");
    std::fs::create_dir(&bag_dir).unwrap();
    std::fs::copy(logs.bag("a0.mcap", "ros2", &[]), bag_dir.join("bag_0.mcap")).unwrap();
    std::fs::write(bag_dir.join("metadata.yaml"), "rosbag2_bagfile_information: {}\n").unwrap();
    let r =
        import::import(&ros2_config(&bag_dir, "/camera/image_raw/compressed"), &logs.tmp.path().join("dir")).unwrap();
    assert_eq!((r.files, r.episodes), (1, 6));
    // Two files: their ticks never join into one episode.
    let a = logs.bag("a.mcap", "ros2", &[]);
    let mut cfg = ros2_config(&a, "/camera/image_raw/compressed");
    cfg.files = vec![a.clone(), a.clone()];
    cfg.steps = 50;
    let r = import::import(&cfg, &logs.tmp.path().join("two")).unwrap();
    assert_eq!((r.episodes, r.dropped["tail shorter than steps"]), (4, 40));
}

#[test]
fn bad_logs_are_clear_errors() {
    let logs = Logs::new();
    let bag = logs.bag("jpeg.mcap", "ros2", &["--chunk-size", "20000"]);
    let err = |cfg: &ImportConfig| format!("{:#}", import::import(cfg, &logs.tmp.path().join("bad")).unwrap_err());
    let good = ros2_config(&bag, "/camera/image_raw/compressed");

    let e = err(&ImportConfig { image: import::config::ImageSource { topic: "/nope".into() }, ..good.clone() });
    assert!(e.contains("no messages on topic /nope") && e.contains("jpeg.mcap") && e.contains("/joint_states"), "{e}");
    let e = err(&ImportConfig { image: import::config::ImageSource { topic: "/joint_states".into() }, ..good.clone() });
    assert!(e.contains("sensor_msgs/msg/JointState") && e.contains("is not an image"), "{e}");
    let mut c = good.clone();
    c.action.fields = vec!["linear.w".into()];
    let e = err(&c);
    assert!(e.contains("/cmd_vel") && e.contains("geometry_msgs/Vector3 has no field 'w'"), "{e}");
    let mut c = good.clone();
    c.targets[2].field = "velocity[3]".into();
    let e = err(&c);
    assert!(e.contains("/joint_states at log time") && e.contains("index 3 is out of range"), "{e}");

    let yuv = logs.bag("yuv.mcap", "ros2", &["--raw", "yuv422"]);
    let e = err(&ros2_config(&yuv, "/camera/image_raw"));
    assert!(e.contains("pixel format 'yuv422' is not supported") && e.contains("log time"), "{e}");
    let back = logs.bag("back.mcap", "ros2", &["--backwards"]);
    let e = err(&ros2_config(&back, "/camera/image_raw/compressed"));
    assert!(e.contains("back.mcap") && e.contains("goes backwards"), "{e}");
    assert!(!logs.tmp.path().join("bad").join("manifest.parquet").exists());

    // Truncated: no summary, an unreadable tail. An error, or with skip_corrupt the part before.
    let bytes = std::fs::read(&bag).unwrap();
    let cut = logs.tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = err(&ros2_config(&cut, "/camera/image_raw/compressed"));
    assert!(e.contains("cut.mcap") && e.contains("truncated") && e.contains("--skip-corrupt"), "{e}");
    let mut c = ros2_config(&cut, "/camera/image_raw/compressed");
    c.skip_corrupt = true;
    let r = import::import(&c, &logs.tmp.path().join("cut")).unwrap();
    assert!(r.episodes >= 1 && r.episodes < 6 && r.skipped.len() == 1, "{r:?}");
    // A corrupt chunk in a file with its summary: the others are read with skip_corrupt.
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(summary.chunk_indexes.len() >= 2, "the bag has {} chunks", summary.chunk_indexes.len());
    let chunk = &summary.chunk_indexes[0];
    let mut broken = bytes.clone();
    let mid = (chunk.chunk_start_offset + chunk.chunk_length / 2) as usize;
    for b in &mut broken[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let bad = logs.tmp.path().join("corrupt.mcap");
    std::fs::write(&bad, &broken).unwrap();
    let e = err(&ros2_config(&bad, "/camera/image_raw/compressed"));
    assert!(e.contains("corrupt.mcap") && e.contains("corrupt chunk at byte"), "{e}");
    let mut c = ros2_config(&bad, "/camera/image_raw/compressed");
    c.skip_corrupt = true;
    let r = import::import(&c, &logs.tmp.path().join("skipped")).unwrap();
    assert!(r.skipped.len() == 1 && r.skipped[0].contains("chunk at byte"), "{:?}", r.skipped);
    assert!(r.episodes >= 1 && r.episodes < 6, "{} episodes", r.episodes);
    let md = std::fs::read_to_string(logs.tmp.path().join("skipped/import.md")).unwrap();
    assert!(md.contains("Skipped (skip_corrupt)"), "{md}");

    // The command line leaves nothing behind on failure.
    let out = logs.tmp.path().join("cli-out");
    let cfg_file = logs.tmp.path().join("source.toml");
    let text =
        toml::to_string(&ImportConfig { image: import::config::ImageSource { topic: "/nope".into() }, ..good.clone() })
            .unwrap();
    std::fs::write(&cfg_file, text).unwrap();
    let o = Command::new(BIN).args(["import", "--config"]).arg(&cfg_file).arg("--out").arg(&out).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no messages on topic /nope"));
    assert!(
        !out.exists()
            && std::fs::read_dir(logs.tmp.path()).unwrap().all(|e| !e
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains("cli-out.partial"))
    );
}

#[test]
fn inspect_lists_any_mcap_channels() {
    let logs = Logs::new();
    let bag = logs.bag("jpeg.mcap", "ros2", &[]);
    let o = Command::new(BIN).arg("inspect").arg(&bag).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    for want in
        ["/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage", "ros2msg", "cdr", "/cmd_vel", "120", "20.0"]
    {
        assert!(text.contains(want), "inspect lacks '{want}':\n{text}");
    }
}

/// A pipeline with `[import]` in place of `[collect]`: import, train, encode, probe and viz run
/// on a recorded log; nfq is refused.
#[test]
fn pipeline_imports_trains_and_probes() {
    let logs = Logs::new();
    let bag = logs.bag("jpeg.mcap", "ros2", &[]);
    let cfg = ros2_config(&bag, "/camera/image_raw/compressed");
    let mut import = toml::Table::try_from(&cfg).unwrap();
    import.remove("files");
    let mut import_text =
        toml::to_string(&toml::Table::from_iter([("import".to_string(), toml::Value::Table(import))])).unwrap();
    import_text.push_str(&format!(
        "\n[import.train]\nfiles = [\"{}\"]\n\n[import.test]\nfiles = [\"jpeg.mcap\"]\n",
        bag.display()
    ));
    let text = format!(
        "[experiment]\nname = \"logs\"\n\n{import_text}\n[train]\nbatch_sequences = 4\nramp_steps = 5\neval_every = 10\nlog_every = 5\n\
         checkpoint_every = 10\nvalidation_batches = 1\nphase1 = {{ min_steps = 10, max_steps = 20 }}\n\
         phase2 = {{ min_steps = 10, max_steps = 10 }}\nsnapshot_every = 5\nsnapshot_frames = 20\n\n[probe]\nepochs = 5\nhidden = 32\n"
    );
    let file = logs.tmp.path().join("logs.toml");
    std::fs::write(&file, &text).unwrap();
    let root = logs.tmp.path().join("root");
    let o = Command::new(BIN).arg("run").arg(&file).arg("--root").arg(&root).output().unwrap();
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(root.join("logs/probe/report.md")).unwrap();
    for t in ["cos_theta", "sin_theta", "theta_dot", "pendulum_log"] {
        assert!(report.contains(t), "report lacks {t}:\n{report}");
    }
    assert!(root.join("logs/viz/recording.rrd").exists());
    assert!(root.join("logs/import_train/import.md").exists());
    // Rerun: nothing to do; a touched log makes the import (and what follows) stale.
    let o = Command::new(BIN).arg("status").arg(&file).arg("--root").arg(&root).output().unwrap();
    assert!(!String::from_utf8_lossy(&o.stdout).contains("stale"), "{}", String::from_utf8_lossy(&o.stdout));
    let f = std::fs::File::options().append(true).open(&bag).unwrap();
    f.set_modified(std::time::SystemTime::now() + std::time::Duration::from_secs(5)).unwrap();
    let o = Command::new(BIN).arg("status").arg(&file).arg("--root").arg(&root).output().unwrap();
    let status = String::from_utf8_lossy(&o.stdout);
    assert!(status.contains("import_train") && status.contains("stale"), "{status}");
    // NFQ needs a simulator.
    std::fs::write(&file, format!("{text}\n[nfq]\ntrials = 1\n")).unwrap();
    let o = Command::new(BIN).arg("status").arg(&file).arg("--root").arg(&root).output().unwrap();
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("[nfq] needs a simulated task"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // The two-frame floor needs to know which targets are positions: built-in tasks only.
    let cfg = pve::stages::probe::ProbeConfig { two_frames: true, epochs: 1, hidden: 8, ..Default::default() };
    let out = logs.tmp.path().join("probe");
    let err = format!("{:#}", pve::stages::probe::probe(&root.join("logs/encode"), &out, &cfg).err().unwrap());
    assert!(err.contains("probe.two_frames") && err.contains("imported"), "{err}");
}

/// `pve export` writes what `pve import` and the stock Python readers read back: lossless
/// frames bit for bit, targets, actions and rewards exactly.
#[test]
fn export_then_import_gives_the_dataset_back() {
    let logs = Logs::new();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    let targets = |topic: &dyn Fn(&str) -> (String, String)| -> Vec<import::config::TargetSource> {
        ["cos_theta", "sin_theta", "theta_dot"]
            .iter()
            .map(|n| {
                let (topic, field) = topic(n);
                import::config::TargetSource { name: n.to_string(), topic, field, apply: None }
            })
            .collect()
    };
    let ros2_targets = targets(&|n| (format!("/targets/{n}"), "data".to_string()));
    let fox_targets = targets(&|n| ("/targets".to_string(), n.to_string()));
    let cases = [
        ("ros2", "png", "/camera/front/image_raw/compressed", "data[0]", &ros2_targets),
        ("ros2", "raw", "/camera/front/image_raw", "data[0]", &ros2_targets),
        ("foxglove", "png", "/camera/front", "values[0]", &fox_targets),
        ("foxglove", "raw", "/camera/front", "values[0]", &fox_targets),
    ];
    for (format, image, topic, action, targets) in cases {
        let bag = logs.tmp.path().join(format!("export-{format}-{image}.mcap"));
        let o = Command::new(BIN)
            .arg("export")
            .arg("--data")
            .arg(&logs.native)
            .arg("--out")
            .arg(&bag)
            .args(["--format", format, "--image", image])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut cfg = config(&[&bag], topic, ("/action", action), "/unused");
        cfg.targets = targets.clone();
        cfg.reward = Some(import::config::FieldSource {
            topic: "/reward".into(),
            field: if format == "ros2" { "data" } else { "value" }.into(),
        });
        let eps = logs.import(&cfg, &format!("back-{format}-{image}")).unwrap();
        assert_eq!(eps.len(), native.len());
        for (a, b) in eps.iter().zip(&native) {
            assert!(a.images == b.images, "{format} {image}: frames of episode {}", b.id);
            assert!(a.actions == b.actions && a.targets == b.targets && a.rewards == b.rewards, "{format} {image}");
        }
    }
    // The ROS 2 bag through mcap-ros2-support's decoder: every message decodes.
    let bag = logs.tmp.path().join("export-ros2-png.mcap");
    let script = "import sys\nfrom mcap.reader import make_reader\nfrom mcap_ros2.decoder import DecoderFactory\n\
        n = {}\nfor s, c, m, d in make_reader(open(sys.argv[1], 'rb'), decoder_factories=[DecoderFactory()]).iter_decoded_messages():\n    \
        n[c.topic] = n.get(c.topic, 0) + 1\n    if c.topic == '/joint_states': q = list(d.position)\nprint(sorted(n.items()), len(q))";
    let o = Command::new(common::python()).args(["-c", script]).arg(&bag).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        text.contains("('/camera/front/image_raw/compressed', 120)") && text.contains("('/joint_states', 120)"),
        "{text}"
    );
    // An existing output is refused.
    let o = Command::new(BIN).arg("export").arg("--data").arg(&logs.native).arg("--out").arg(&bag).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("exists"));
}

/// The same config and logs give the same bytes, file for file.
#[test]
fn an_import_is_deterministic() {
    let logs = Logs::new();
    let bag = logs.bag("jpeg.mcap", "ros2", &[]);
    let cfg = ros2_config(&bag, "/camera/image_raw/compressed");
    let (a, b) = (logs.tmp.path().join("one"), logs.tmp.path().join("two"));
    import::import(&cfg, &a).unwrap();
    import::import(&cfg, &b).unwrap();
    let mut names: Vec<_> = std::fs::read_dir(&a).unwrap().map(|e| e.unwrap().file_name()).collect();
    names.sort();
    assert!(names.len() >= 5, "{names:?}");
    for n in names {
        assert!(std::fs::read(a.join(&n)).unwrap() == std::fs::read(b.join(&n)).unwrap(), "{n:?} differs");
    }
}

/// Images logged 70 ms after they were taken (more than a period): by log time each frame
/// pairs with the next step's action; by header stamp (`time = "header"`) every step is the
/// native one again. Twist has no header, so the action keeps its log time (the report says so).
#[test]
fn header_stamps_undo_camera_latency() {
    let logs = Logs::new();
    let native = Dataset::open(&logs.native).unwrap().read_all().unwrap();
    let bag = logs.bag("late.mcap", "ros2", &["--raw", "rgb8", "--camera-latency", "0.07"]);
    let mut cfg = ros2_config(&bag, "/camera/image_raw");
    cfg.time = import::TimeSource::Header;
    let out = logs.tmp.path().join("header");
    let r = import::import(&cfg, &out).unwrap();
    assert_eq!(r.topics["/camera/image_raw"].time, "header stamp");
    assert_eq!(r.topics["/cmd_vel"].time, "log time");
    let eps = Dataset::open(&out).unwrap().read_all().unwrap();
    assert_same_states(&eps, &native);
    assert!(eps.iter().zip(&native).all(|(a, b)| a.images == b.images));
    // By log time: the frame of step k meets the action of step k + 1.
    cfg.time = import::TimeSource::Log;
    let eps = logs.import(&cfg, "log").unwrap();
    let flat = |e: &[Episode], f: fn(&Episode) -> &[f64]| e.iter().flat_map(|x| f(x).to_vec()).collect::<Vec<f64>>();
    let (a, b) = (flat(&eps, |e| &e.actions), flat(&native, |e| &e.actions));
    assert_eq!(a[..50], b[1..51]);
}
