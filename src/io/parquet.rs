//! Parquet files: zstd-compressed, written atomically, with pve's provenance as key-value
//! metadata.

use std::fs::File;
use std::path::Path;

use anyhow::Result;
use arrow_array::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

/// Writes one record batch as a zstd-compressed Parquet file, atomically, with key-value
/// metadata (pve records its provenance there).
pub fn write_parquet(path: &Path, batch: &RecordBatch, metadata: &[(String, String)]) -> Result<()> {
    let kv = metadata.iter().map(|(k, v)| KeyValue::new(k.clone(), v.clone())).collect();
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::default()))
        .set_key_value_metadata(Some(kv))
        .build();
    crate::io::atomic::write_atomically(path, |tmp| {
        let mut w = ArrowWriter::try_new(File::create(tmp)?, batch.schema(), Some(props))?;
        w.write(batch)?;
        w.into_inner()?.sync_all()?;
        Ok(())
    })
}
