//! The two-frame floor's state: the true positions at t and their change since t-1, as a
//! PVE's velocity is its positions' change. Both the probe (the floor any two-frame state
//! meets in regression) and NFQ (the `two_frames` state source) read it from an encode table,
//! one module so that they read the same state and neither stage's code is in the other's.

use std::path::Path;

use anyhow::{Result, ensure};
use polars::prelude::*;

/// The rows of the encode table at `path` that have a velocity (all but an episode's first)
/// with the state's columns added: the true positions (the first `positions` of `targets`)
/// and, for each, `{name}_change` since the episode's previous step. Returns the table and
/// the state's column names, positions first.
pub fn table(path: &Path, targets: &[String], positions: usize) -> Result<(DataFrame, Vec<String>)> {
    let positions = &targets[..positions];
    let previous = |c: &str| col(c).shift(lit(1)).over([col("episode")]);
    let mut before = vec![previous("step")?.alias("step_previous")];
    for t in positions {
        before.push((col(t.as_str()) - previous(t)?).alias(format!("{t}_change")));
    }
    let df = crate::io::frame::scan(path)?
        .with_columns(before)
        .filter(col("step").gt(lit(0u32)))
        .collect()
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    let (step, before) = (crate::io::frame::floats(&df, "step")?, crate::io::frame::floats(&df, "step_previous")?);
    ensure!(
        step.iter().zip(&before).all(|(s, b)| *b == s - 1.0),
        "{}: an episode's rows are not consecutive steps (the two-frame floor needs frame t-1 before t)",
        path.display()
    );
    let states = positions.iter().cloned().chain(positions.iter().map(|t| format!("{t}_change"))).collect();
    Ok((df, states))
}
