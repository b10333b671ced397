//! `pve run --executor slurm` on a real single-node Slurm (Debian's slurm-wlm and munge, which
//! `./setup.sh test` installs), started in a temporary directory by `tests/slurm/start.sh`
//! and stopped again: the smoke sweep run as jobs gives the same bytes as a local run, a
//! cancelled job leaves its run not done, and an sbatch failure shows sbatch's stderr.

use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_pve");

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/slurm").join(name)
}

/// A private cluster, stopped on drop.
struct Cluster {
    dir: tempfile::TempDir,
    conf: String,
}

impl Cluster {
    fn start() -> Cluster {
        // Short path: the munge socket's must stay under 108 bytes.
        let dir = tempfile::Builder::new().prefix("pve-slurm").tempdir_in("/tmp").unwrap();
        // Ports of this process's own, so that parallel test runs do not meet.
        let port = 20000 + 2 * (std::process::id() % 10000);
        let out = Command::new(script("start.sh"))
            .arg(dir.path())
            .env("SLURM_TEST_CTLD_PORT", port.to_string())
            .env("SLURM_TEST_SLURMD_PORT", (port + 1).to_string())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "cannot start the test cluster (./setup.sh test installs slurm-wlm and munge):\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let conf = String::from_utf8_lossy(&out.stdout).trim().strip_prefix("export SLURM_CONF=").unwrap().to_string();
        Cluster { dir, conf }
    }

    fn pve(&self, args: &[&str]) -> Command {
        let mut c = Command::new(BIN);
        c.args(args).env("SLURM_CONF", &self.conf);
        c
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(script("stop.sh")).arg(self.dir.path()).status();
    }
}

fn smoke() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml")).unwrap()
}

/// Runs `pve` and returns (run id, action) from its `--json` output.
fn actions(c: &mut Command) -> Vec<(String, String)> {
    let out = c.arg("--json").output().unwrap();
    assert!(out.status.success(), "pve failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let runs = v["stages"].as_array().unwrap().iter();
    runs.map(|s| (s["run"].as_str().unwrap().to_string(), s["action"].as_str().unwrap().to_string())).collect()
}

/// `pve status --json` rows.
fn status(cluster: &Cluster, file: &Path, root: &Path) -> Vec<serde_json::Value> {
    let out = cluster.pve(&["status"]).arg(file).arg("--root").arg(root).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap().as_array().unwrap().clone()
}

/// Waits until no recorded job is queued or running (a guard against a hung cluster, not a
/// timing assertion: jobs take about a second each here).
fn wait_for_jobs(cluster: &Cluster, file: &Path, root: &Path) -> Vec<serde_json::Value> {
    for _ in 0..1200 {
        let rows = status(cluster, file, root);
        let active = rows.iter().any(|r| {
            r["job"]
                .as_str()
                .is_some_and(|j| ["PENDING", "RUNNING", "COMPLETING", "CONFIGURING"].iter().any(|s| j.contains(s)))
        });
        if !active {
            return rows;
        }
        std::thread::sleep(std::time::Duration::from_millis(250));
    }
    panic!("slurm jobs still active after 5 minutes: {:?}", status(cluster, file, root));
}

fn fingerprints(root: &Path) -> Vec<(String, String)> {
    let dir = root.join("smoke/.stamps");
    let mut out: Vec<(String, String)> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| {
            let path = e.unwrap().path();
            let stamp: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            (stamp["stage"].as_str().unwrap().to_string(), stamp["fingerprint"].as_str().unwrap().to_string())
        })
        .collect();
    out.sort();
    out
}

#[test]
fn a_sweep_runs_as_slurm_jobs_with_the_bytes_of_a_local_run() {
    let cluster = Cluster::start();
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("sweep.toml");
    let text =
        smoke() + "\n[sweep]\n\"train.seed\" = [0, 1]\n\n[slurm]\ncpus = 1\n\n[slurm.collect_train]\nshards = 2\n";
    std::fs::write(&file, &text).unwrap();
    let (local, remote) = (tmp.path().join("local"), tmp.path().join("slurm"));

    let ran = actions(Command::new(BIN).arg("run").arg(&file).arg("--root").arg(&local));
    assert!(ran.iter().all(|(_, a)| a == "ran"), "{ran:?}");

    let submitted = actions(cluster.pve(&["run"]).arg(&file).arg("--root").arg(&remote).args(["--executor", "slurm"]));
    assert_eq!(submitted.len(), ran.len());
    assert!(submitted.iter().all(|(_, a)| a == "submitted"), "{submitted:?}");
    let rows = wait_for_jobs(&cluster, &file, &remote);
    assert!(rows.iter().all(|r| r["status"] == "up-to-date"), "not every job succeeded: {rows:#?}");
    // The collect ran as two shard jobs and a third that completed it.
    let jobs = std::fs::read_dir(remote.join("smoke/.slurm")).unwrap().count();
    assert!(remote.join("smoke/.slurm/collect_train.shard1.sh").exists(), "{jobs} files");
    // Every output is what the local run wrote (wall-time files aside, as in fingerprints).
    assert_eq!(fingerprints(&local), fingerprints(&remote));
    let model = |root: &Path| std::fs::read(root.join("smoke/train@train.seed=1/model.safetensors")).unwrap();
    assert_eq!(model(&local), model(&remote));

    // Up to date: nothing is submitted again.
    let again = actions(cluster.pve(&["run"]).arg(&file).arg("--root").arg(&remote).args(["--executor", "slurm"]));
    assert!(again.iter().all(|(_, a)| a == "skipped"), "{again:?}");

    // Held jobs are queued, not submitted twice; cancelled, their runs stay not done.
    let held = text
        .replace("[probe]\nepochs = 5", "[probe]\nepochs = 6")
        .replace("cpus = 1\n", "cpus = 1\nextra = [\"--hold\"]\n");
    std::fs::write(&file, held).unwrap();
    let probes = actions(cluster.pve(&["run"]).arg(&file).arg("--root").arg(&remote).args(["--executor", "slurm"]));
    let sub: Vec<&str> = probes.iter().filter(|(_, a)| a == "submitted").map(|(r, _)| r.as_str()).collect();
    assert_eq!(sub, ["probe@train.seed=0", "probe@train.seed=1"]);
    let rows = status(&cluster, &file, &remote);
    let probe0 = rows.iter().find(|r| r["run"] == "probe@train.seed=0").unwrap();
    assert!(probe0["job"].as_str().unwrap().contains("PENDING"), "{probe0}");
    let twice = actions(cluster.pve(&["run"]).arg(&file).arg("--root").arg(&remote).args(["--executor", "slurm"]));
    let queued: Vec<&str> = twice.iter().filter(|(_, a)| a == "queued").map(|(r, _)| r.as_str()).collect();
    assert_eq!(queued, sub);
    let job = probe0["job"].as_str().unwrap().split_whitespace().nth(2).unwrap().to_string();
    let job1 = std::fs::read_to_string(remote.join("smoke/.slurm/probe@train.seed=1.job")).unwrap();
    assert!(
        Command::new("scancel").arg(&job).arg(job1.trim()).env("SLURM_CONF", &cluster.conf).status().unwrap().success()
    );
    let rows = wait_for_jobs(&cluster, &file, &remote);
    for r in rows.iter().filter(|r| r["stage"] == "probe") {
        assert!(r["status"].as_str().unwrap().starts_with("stale (config changed"), "{r}");
    }

    // An sbatch failure is an error with sbatch's own message.
    std::fs::write(
        &file,
        text.replace("cpus = 1\n", "cpus = 1\npartition = \"nowhere\"\n")
            .replace("[probe]\nepochs = 5", "[probe]\nepochs = 7"),
    )
    .unwrap();
    let out =
        cluster.pve(&["run"]).arg(&file).arg("--root").arg(&remote).args(["--executor", "slurm"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("sbatch failed") && err.contains("nvalid partition"), "{err}");
}
