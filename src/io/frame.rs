//! Polars tables: lazy scans of Parquet files by column name, atomic zstd writes with pve's
//! provenance, and the conversions between a table and the row-major matrices the learners
//! take.

use std::path::Path;

use anyhow::{Result, anyhow, ensure};
use polars::prelude::*;

/// A lazy scan of one Parquet file (nothing is read until it is collected). The path is
/// taken as it is: no glob patterns, and no hive partitions, which polars would otherwise
/// read from run directories such as `probe@probe.seed=0/` as an extra column.
pub fn scan(path: &Path) -> Result<LazyFrame> {
    ensure!(path.is_file(), "{}: no such file", path.display());
    let args = ScanArgsParquet { hive_options: HiveOptions::new_disabled(), glob: false, ..Default::default() };
    LazyFrame::scan_parquet(PlRefPath::new(path.to_string_lossy().as_ref()), args)
        .map_err(|e| anyhow!("cannot scan {}: {e}", path.display()))
}

/// Writes `df` as a zstd-compressed Parquet file, atomically, with key-value metadata (pve
/// records its provenance there).
pub fn write(path: &Path, df: &DataFrame, metadata: &[(String, String)]) -> Result<()> {
    crate::io::atomic::write_atomically(path, |tmp| {
        let mut file = std::fs::File::create(tmp)?;
        ParquetWriter::new(&mut file)
            .with_compression(ParquetCompression::Zstd(None))
            .with_key_value_metadata((!metadata.is_empty()).then(|| KeyValueMetadata::from_static(metadata.to_vec())))
            .finish(&mut df.clone())
            .map_err(|e| anyhow!("{e}"))?;
        file.sync_all()?;
        Ok(())
    })
}

/// The column names of a scan, in file order.
pub fn column_names(lf: &mut LazyFrame) -> Result<Vec<String>> {
    Ok(lf.collect_schema()?.iter_names().map(|n| n.to_string()).collect())
}

/// A column as f64 values (any numeric type; NaN for null).
pub fn floats(df: &DataFrame, name: &str) -> Result<Vec<f64>> {
    let c = df.column(name)?;
    ensure!(c.dtype().is_primitive_numeric(), "column '{name}' has type {}, expected a number", c.dtype());
    Ok(c.cast(&DataType::Float64)?.f64()?.iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

/// A string column as owned values ("" for null).
pub fn strings(df: &DataFrame, name: &str) -> Result<Vec<String>> {
    let c = df.column(name)?;
    let s = c.str().map_err(|_| anyhow!("column '{name}' has type {}, expected a string", c.dtype()))?;
    Ok(s.iter().map(|v| v.unwrap_or_default().to_string()).collect())
}

/// Every column of `df` as f64, row-major (n x columns; NaN for null): the layout the MLPs
/// and the k-d tree read.
pub fn row_major(df: &DataFrame) -> Result<Vec<f64>> {
    let cols: Vec<Vec<f64>> = df.get_column_names().iter().map(|n| floats(df, n.as_str())).collect::<Result<_>>()?;
    let (n, d) = (df.height(), cols.len());
    let mut out = Vec::with_capacity(n * d);
    for i in 0..n {
        out.extend(cols.iter().map(|c| c[i]));
    }
    Ok(out)
}

/// A row-major n x `names.len()` matrix as a table with those column names.
pub fn from_row_major(values: &[f64], names: &[String]) -> Result<DataFrame> {
    let d = names.len();
    ensure!(d > 0 && values.len() % d == 0, "{} values do not make rows of {d} columns", values.len());
    let columns = names
        .iter()
        .enumerate()
        .map(|(c, name)| {
            Column::new(name.as_str().into(), values.iter().skip(c).step_by(d).copied().collect::<Vec<_>>())
        })
        .collect();
    Ok(DataFrame::new_infer_height(columns)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_major_round_trip() {
        let names = ["a".to_string(), "b".to_string()];
        let df = from_row_major(&[1.0, 10.0, 3.0, 10.0, 5.0, 10.0], &names).unwrap();
        assert_eq!(df.get_column_names(), ["a", "b"]);
        assert_eq!(row_major(&df).unwrap(), [1.0, 10.0, 3.0, 10.0, 5.0, 10.0]);
        assert!(row_major(&df!("v" => [None, Some(2.0f32)]).unwrap()).unwrap()[0].is_nan());
        assert!(from_row_major(&[1.0, 2.0, 3.0], &names).is_err());
    }

    #[test]
    fn a_written_table_reads_back_with_its_metadata() {
        // A run directory's name looks like a hive partition to polars.
        let dir = std::env::temp_dir().join(format!("pve-frame-{}/probe@probe.seed=0", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.parquet");
        let df = df!("x" => [1.5f64, 2.5], "name" => ["a", "b"]).unwrap();
        write(&path, &df, &[("pve".into(), "{}".into())]).unwrap();
        let back = scan(&path).unwrap().collect().unwrap();
        assert_eq!(back.get_column_names(), ["x", "name"]);
        assert_eq!(floats(&back, "x").unwrap(), [1.5, 2.5]);
        assert_eq!(strings(&back, "name").unwrap(), ["a", "b"]);
        assert!(strings(&back, "x").unwrap_err().to_string().contains("expected a string"));
        let meta = crate::stages::encode::read_metadata(&path).unwrap();
        assert_eq!(meta, serde_json::json!({}));
        assert!(scan(&dir.join("missing.parquet")).err().unwrap().to_string().contains("no such file"));
        std::fs::remove_dir_all(dir.parent().unwrap()).unwrap();
    }
}
