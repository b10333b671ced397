//! Summary statistics shared by the stages: the per-column standardisation statistics of
//! states (NFQ, the probe, viz; from polars columns), the spread of trials (NFQ's curves),
//! medians (benchmarks) and streaming value ranges (inspect).

use anyhow::{Result, ensure};
use polars::prelude::{ChunkAgg, ChunkVar, DataFrame, DataType};

/// Mean of `v` (0 for an empty slice).
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Standard error of the mean: the sample standard deviation (n - 1) over sqrt(n); 0 for
/// fewer than two values.
pub fn stderr(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt() / (v.len() as f64).sqrt()
}

/// The median (the mean of the middle two of an even count). Panics on an empty vector.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Smallest and largest value (infinite for an empty iterator).
pub fn min_max(v: impl IntoIterator<Item = f64>) -> (f64, f64) {
    v.into_iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)))
}

/// Per column of `df` (any numeric type, as f64; nulls left out): the mean and the
/// population standard deviation. Each column is one chunk first, so the sums, and with them
/// the bytes of everything standardised by them, do not depend on how the table was read.
/// A column that is not numeric, has no values or has a NaN or infinite one is an error
/// naming it.
pub fn column_mean_std(df: &DataFrame) -> Result<(Vec<f64>, Vec<f64>)> {
    let (mut mean, mut std) = (Vec::new(), Vec::new());
    for c in df.columns() {
        let name = c.name();
        ensure!(c.dtype().is_primitive_numeric(), "column '{name}' has type {}, expected a number", c.dtype());
        let values = c.cast(&DataType::Float64)?.f64()?.rechunk().into_owned();
        ensure!(values.len() > values.null_count(), "column '{name}' has no values");
        ensure!(values.iter().flatten().all(f64::is_finite), "column '{name}' has NaN or infinite values");
        mean.push(values.mean().unwrap_or(f64::NAN));
        std.push(values.std(0).unwrap_or(f64::NAN));
    }
    Ok((mean, std))
}

/// Count, mean, std, min and max of a stream of values in one pass (for data too large to
/// hold twice, like every pixel of a dataset).
#[derive(Clone, Copy, Debug)]
pub struct Moments {
    pub n: usize,
    sum: f64,
    sq: f64,
    pub min: f64,
    pub max: f64,
}

impl Moments {
    pub fn of(values: impl IntoIterator<Item = f64>) -> Moments {
        let mut m = Moments { n: 0, sum: 0.0, sq: 0.0, min: f64::INFINITY, max: f64::NEG_INFINITY };
        for v in values {
            m.n += 1;
            m.sum += v;
            m.sq += v * v;
            m.min = m.min.min(v);
            m.max = m.max.max(v);
        }
        m
    }

    pub fn mean(&self) -> f64 {
        self.sum / self.n.max(1) as f64
    }

    /// Population standard deviation (from the running sums: fine at the precision shown).
    pub fn std(&self) -> f64 {
        let mean = self.mean();
        (self.sq / self.n.max(1) as f64 - mean * mean).max(0.0).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use polars::prelude::df;

    #[test]
    fn column_statistics_of_a_known_table() {
        let df = df!("a" => [1.0f64, 3.0, 5.0], "b" => [10.0f32, 10.0, 10.0]).unwrap();
        let (m, s) = column_mean_std(&df).unwrap();
        assert_eq!(m, [3.0, 10.0]);
        assert!((s[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12 && s[1] == 0.0, "{s:?}");
        let err = |df: DataFrame| column_mean_std(&df).unwrap_err().to_string();
        assert!(err(df!("x" => [1.0, f64::NAN]).unwrap()).contains("'x' has NaN or infinite values"));
        assert!(err(df!("s" => ["a"]).unwrap()).contains("'s' has type str, expected a number"));
        assert!(err(df!("e" => [None::<f64>]).unwrap()).contains("'e' has no values"));
    }

    #[test]
    fn nulls_are_left_out_of_the_column_statistics() {
        let (m, s) = column_mean_std(&df!("v" => [None, Some(2.0f32), Some(4.0)]).unwrap()).unwrap();
        assert_eq!((m[0], s[0]), (3.0, 1.0));
    }

    #[test]
    fn spread_of_trials() {
        assert_eq!(mean(&[]), 0.0);
        assert_eq!(stderr(&[4.0]), 0.0);
        // Sample std of 1, 2, 3 is 1; over sqrt(3).
        assert!((stderr(&[1.0, 2.0, 3.0]) - 1.0 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(min_max([2.0, -1.0, 5.0]), (-1.0, 5.0));
    }

    #[test]
    fn streaming_moments_match_the_two_pass_ones() {
        let v: Vec<f64> = (0..100).map(|i| (i as f64 * 0.37).sin()).collect();
        let m = Moments::of(v.iter().copied());
        let (mean2, std2) = column_mean_std(&df!("v" => &v).unwrap()).unwrap();
        assert_eq!(m.n, 100);
        assert!((m.mean() - mean2[0]).abs() < 1e-12 && (m.std() - std2[0]).abs() < 1e-9);
        assert_eq!((m.min, m.max), min_max(v.iter().copied()));
    }
}
