//! Summary statistics shared by the stages: the per-column standardisation statistics of
//! states (NFQ, the probe, viz; a polars aggregation), the spread of trials (NFQ's curves),
//! medians (benchmarks) and streaming value ranges (inspect).

use anyhow::Result;
use polars::prelude::{DataType, Expr, LazyFrame, col};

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

/// Per column of `lf` (cast to f64, nulls left out): the mean and the population standard
/// deviation, in one aggregation.
pub fn column_mean_std(mut lf: LazyFrame) -> Result<(Vec<f64>, Vec<f64>)> {
    let names = crate::io::frame::column_names(&mut lf)?;
    let cast = |n: &String| col(n.as_str()).cast(DataType::Float64);
    let aggs: Vec<Expr> = names
        .iter()
        .flat_map(|n| [cast(n).mean().alias(format!("mean {n}")), cast(n).std(0).alias(format!("std {n}"))])
        .collect();
    let row = lf.select(aggs).collect()?;
    let get = |name: String| -> Result<f64> {
        Ok(crate::io::frame::floats(&row, &name)?.first().copied().unwrap_or(f64::NAN))
    };
    let mean = names.iter().map(|n| get(format!("mean {n}"))).collect::<Result<_>>()?;
    let std = names.iter().map(|n| get(format!("std {n}"))).collect::<Result<_>>()?;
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
    use polars::prelude::{IntoLazy, df};

    #[test]
    fn column_statistics_of_a_known_table() {
        let df = df!("a" => [1.0f64, 3.0, 5.0], "b" => [10.0f32, 10.0, 10.0]).unwrap();
        let (m, s) = column_mean_std(df.lazy()).unwrap();
        assert_eq!(m, [3.0, 10.0]);
        assert!((s[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12 && s[1] == 0.0, "{s:?}");
    }

    #[test]
    fn nulls_are_left_out_of_the_column_statistics() {
        let (m, s) = column_mean_std(df!("v" => [None, Some(2.0f32), Some(4.0)]).unwrap().lazy()).unwrap();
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
        let (mean2, std2) = column_mean_std(df!("v" => &v).unwrap().lazy()).unwrap();
        assert_eq!(m.n, 100);
        assert!((m.mean() - mean2[0]).abs() < 1e-12 && (m.std() - std2[0]).abs() < 1e-9);
        assert_eq!((m.min, m.max), min_max(v.iter().copied()));
    }
}
