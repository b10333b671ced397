//! Each stage module's code hash, computed by build.rs over the module's closure in the module
//! graph ([`super::code_identity`]).
//!
//! It names no other part of pve: every stage's code hash includes it.

mod hashes {
    include!(concat!(env!("OUT_DIR"), "/code_hash.rs"));
}

/// The code hash of a stage's module (`module_path!()` of its implementation): a hash of
/// every source file reachable from it through the module graph, of the assets it embeds and
/// of Cargo.lock.
pub fn of(module: &str) -> &'static str {
    let module = module.strip_prefix("pve::").unwrap_or(module);
    hashes::HASHES
        .iter()
        .find(|(m, _)| *m == module)
        .map(|(_, h)| *h)
        .unwrap_or_else(|| panic!("build.rs hashed no stage module '{module}': stages live in src/stages/"))
}
