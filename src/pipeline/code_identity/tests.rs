//! The closure rules on small fixture crates.

use super::*;
use std::path::PathBuf;

/// A fixture crate in a fresh temp dir, removed on drop.
struct Fixture(PathBuf);

impl Drop for Fixture {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn fixture(files: &[(&str, &str)]) -> Fixture {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("code_identity_{}_{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for (path, text) in files.iter().chain(&[("Cargo.lock", "")]) {
        std::fs::create_dir_all(dir.join(path).parent().unwrap()).unwrap();
        std::fs::write(dir.join(path), text).unwrap();
    }
    Fixture(dir)
}

fn set(files: &[&str]) -> BTreeSet<String> {
    files.iter().chain(&["Cargo.lock"]).map(|f| f.to_string()).collect()
}

#[test]
fn use_trees_deep_paths_and_intermediate_modules() {
    let f = fixture(&[
        ("src/lib.rs", "pub mod data; pub mod io; pub mod model; pub mod stages; pub mod unused;"),
        ("src/data/mod.rs", "pub mod task; pub mod episode; pub mod extra;"),
        ("src/data/task.rs", "pub struct Task;"),
        ("src/data/episode.rs", ""),
        ("src/data/extra.rs", ""),
        ("src/io.rs", "pub fn write_atomic() {}"),
        ("src/model/mod.rs", "pub mod adam; pub mod other;"),
        ("src/model/adam.rs", "pub struct Adam; impl Adam { pub const B1: f32 = 0.9; }"),
        ("src/model/other.rs", ""),
        ("src/stages/mod.rs", "pub mod train; pub mod collect;"),
        ("src/stages/collect.rs", ""),
        ("src/unused.rs", ""),
        (
            "src/stages/train.rs",
            "use crate::{data::{task::Task as T, episode}, io};\n\
             fn f() -> f32 { crate::io::write_atomic(); crate::model::adam::Adam::B1 }",
        ),
    ]);
    // Passed through only, so absent: lib.rs, data/mod.rs, model/mod.rs.
    // Not reachable, so absent: data/extra.rs, model/other.rs, stages/mod.rs, stages/collect.rs, unused.rs.
    let want =
        set(&["src/data/episode.rs", "src/data/task.rs", "src/io.rs", "src/model/adam.rs", "src/stages/train.rs"]);
    assert_eq!(closure(&f.0, "stages::train", &[]).unwrap(), want);
}

#[test]
fn crate_root_items_do_not_pull_in_every_module() {
    let f = fixture(&[
        ("src/lib.rs", "pub mod a; pub mod b; pub const X: u32 = 1;"),
        ("src/a.rs", "pub fn f() -> u32 { crate::X }"),
        ("src/b.rs", ""),
    ]);
    assert_eq!(closure(&f.0, "a", &[]).unwrap(), set(&["src/a.rs", "src/lib.rs"]));
}

#[test]
fn private_children_super_path_attr_and_assets() {
    let f = fixture(&[
        ("src/lib.rs", "pub mod kernels; pub mod util;"),
        ("src/util.rs", "pub fn lanes() {}"),
        ("src/kernels/mod.rs", "pub mod conv; pub mod gemm; pub mod other;"),
        ("src/kernels/gemm.rs", "pub struct Gemm;"),
        ("src/kernels/other.rs", ""),
        (
            "src/kernels/conv.rs",
            "#[cfg(test)]\nmod direct;\n#[path = \"simd/avx.rs\"]\npub(crate) mod avx;\n\
             const W: &str = include_str!(\"conv/weights.txt\");\n\
             #[cfg(test)]\nmod tests {\n    use super::*;\n    mod helpers;\n}\n",
        ),
        ("src/kernels/conv/tests/helpers.rs", "use super::*;"),
        ("src/kernels/conv/direct.rs", "use super::*;\nuse super::super::gemm::Gemm;"),
        ("src/kernels/conv/weights.txt", "1 2 3"),
        ("src/kernels/simd/avx.rs", "use crate::util::lanes;"),
    ]);
    let want = set(&[
        "src/kernels/conv.rs",
        "src/kernels/conv/direct.rs",
        "src/kernels/conv/tests/helpers.rs", // declared inside the inline `mod tests`
        "src/kernels/conv/weights.txt",
        "src/kernels/gemm.rs",
        "src/kernels/simd/avx.rs",
        "src/util.rs",
    ]);
    assert_eq!(closure(&f.0, "kernels::conv", &[]).unwrap(), want);
}

#[test]
fn strings_chars_lifetimes_and_inline_modules() {
    let f = fixture(&[
        ("src/lib.rs", "pub mod a; pub mod fake;"),
        ("src/fake.rs", ""),
        ("src/a/mod.rs", "pub mod b; pub mod c; pub mod d;"),
        ("src/a/c.rs", "pub struct Thing;"),
        ("src/a/d.rs", ""),
        (
            "src/a/b.rs",
            "const S: &str = \"\\\" crate::fake { super::d\"; /* crate::fake } */\n\
             #[cfg(test)]\nmod tests {\n\
             fn f<'a>(x: &'a str) -> (char, u8) { let _ = r#\"}\" {\"#; ('\\'','}') }\n\
             fn g() -> u8 { b'}' }\n    use super::*;\n}\n\
             use super::c::Thing as T2;",
        ),
    ]);
    assert_eq!(closure(&f.0, "a::b", &[]).unwrap(), set(&["src/a/b.rs", "src/a/c.rs"]));
}

#[test]
fn generated_files_and_included_sources() {
    let proto = "pub mod pb { include!(concat!(env!(\"OUT_DIR\"), \"/pve.rs\")); }\n\
                 const D: &[u8] = include_bytes!(concat!(env!(\"OUT_DIR\"), \"/descriptors.bin\"));\n\
                 include!(\"proto_extra.rs\");";
    let f = fixture(&[
        ("src/lib.rs", "pub mod proto; pub mod util;"),
        ("src/proto.rs", proto),
        ("src/proto_extra.rs", "use crate::util::X;"),
        ("src/util.rs", "pub const X: u8 = 1;"),
    ]);
    let generated: Generated =
        &[("pve.rs", &["schemas/a.proto"]), ("descriptors.bin", &["schemas/a.proto", "schemas/b.proto"])];
    let want = set(&["schemas/a.proto", "schemas/b.proto", "src/proto.rs", "src/proto_extra.rs", "src/util.rs"]);
    assert_eq!(closure(&f.0, "proto", generated).unwrap(), want);
    let err = closure(&f.0, "proto", &generated[..1]).unwrap_err();
    assert!(err.contains("src/proto.rs") && err.contains("descriptors.bin"), "{err}");
}

#[test]
fn missing_module_and_modules_in() {
    let f = fixture(&[
        ("src/lib.rs", "pub mod stages;"),
        ("src/stages/mod.rs", "pub mod train; pub mod collect;"),
        ("src/stages/train.rs", ""),
        ("src/stages/collect/mod.rs", ""),
        ("src/stages/notes.txt", ""),
    ]);
    let err = closure(&f.0, "stages::nope", &[]).unwrap_err();
    assert!(err.contains("src/stages/nope.rs"), "{err}");
    assert_eq!(modules_in(&f.0, "stages").unwrap(), ["stages::collect", "stages::train"]);
}

#[test]
fn digest_frames_paths_and_contents() {
    let f = fixture(&[("src/lib.rs", "x")]);
    let mut bytes = Vec::new();
    digest(&f.0, &set(&["src/lib.rs"]), &mut |b| bytes.extend_from_slice(b)).unwrap();
    assert_eq!(bytes, b"Cargo.lock\0\0src/lib.rs\0x\0");
}
