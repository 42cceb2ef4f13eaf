//! Order statistics with one rank rule for the whole project: the **nearest rank**, the
//! smallest value with at least a share `q` of the values at or below it (rank `⌈q·n⌉`,
//! at least 1). The p95 of a run's latencies and the p99 of a benchmark mean the same.

/// The value of `sorted` (ascending) at quantile `q` in [0, 1] by nearest rank; `None` when empty.
pub fn nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

/// The quantiles `qs` of `values` (any order; NaN sorts last) by nearest rank; 0 when empty.
pub fn quantiles<const N: usize>(values: &[f64], qs: [f64; N]) -> [f64; N] {
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    qs.map(|q| nearest_rank(&s, q).unwrap_or(0.0))
}

/// One quantile of `values` (see [`quantiles`]); 0 when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    let [v] = quantiles(values, [q]);
    v
}

/// Mean and sample standard deviation (n − 1; 0 for fewer than two values); (0, 0) when empty.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 { values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_picks_the_smallest_value_covering_the_share() {
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(nearest_rank(&v, 0.5), Some(50));
        assert_eq!(nearest_rank(&v, 0.99), Some(99));
        assert_eq!(nearest_rank(&v, 1.0), Some(100));
        assert_eq!(nearest_rank(&v, 0.0), Some(1));
        assert_eq!(nearest_rank(&[7u64], 0.99), Some(7));
        assert_eq!(nearest_rank::<u64>(&[], 0.5), None);
        assert_eq!(quantiles(&[3.0, 1.0, 2.0, 4.0], [0.5, 0.95]), [2.0, 4.0]);
        assert_eq!(quantile(&[], 0.95), 0.0);
    }

    #[test]
    fn mean_and_sample_deviation() {
        assert_eq!(mean_std(&[]), (0.0, 0.0));
        assert_eq!(mean_std(&[4.0]), (4.0, 0.0));
        let (m, s) = mean_std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert!((m - 5.0).abs() < 1e-12 && (s - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
    }
}
