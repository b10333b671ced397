//! Protobuf messages of the episode format (generated from `schemas/` at build time) and the
//! FileDescriptorSets we embed as MCAP schemas, so readers need no generated code.

use prost::Message;
use prost_types::FileDescriptorSet;

pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}
pub mod pve {
    include!(concat!(env!("OUT_DIR"), "/pve.rs"));
}

/// All of `schemas/`, compiled by protox in build.rs.
const DESCRIPTORS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptors.bin"));

/// The FileDescriptorSet holding `file` and everything it imports, dependencies first, as
/// the MCAP spec asks for protobuf schemas.
pub fn descriptor_set(file: &str) -> Vec<u8> {
    let all = FileDescriptorSet::decode(DESCRIPTORS).expect("descriptors.bin is built by build.rs");
    let mut out = FileDescriptorSet { file: vec![] };
    add_with_deps(&all, file, &mut out);
    out.encode_to_vec()
}

fn add_with_deps(all: &FileDescriptorSet, name: &str, out: &mut FileDescriptorSet) {
    if out.file.iter().any(|f| f.name() == name) {
        return;
    }
    let f = all.file.iter().find(|f| f.name() == name).unwrap_or_else(|| panic!("{name} not in schemas/"));
    for dep in &f.dependency {
        add_with_deps(all, dep, out);
    }
    // Comments and spans are for humans reading schemas/, not for decoders.
    out.file.push(prost_types::FileDescriptorProto { source_code_info: None, ..f.clone() });
}
