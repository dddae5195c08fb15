//! Summaries of repeated measurements, and the statistics of comparing
//! methods over few seeds that Agarwal et al. (2021, "Deep RL at the Edge of
//! the Statistical Precipice", the rliable library) recommend: the
//! interquartile mean, stratified-bootstrap intervals and the probability of
//! improvement.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// The median; the mean of the two middle values for an even count, NaN
/// for none.
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// The arithmetic mean; 0 for none.
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The interquartile mean: the mean of the middle half, a quarter of the
/// values (rounded down) cut from each end, as `scipy.stats.trim_mean(v,
/// 0.25)` does for rliable. Less swayed by one diverged seed than the mean,
/// less noisy than the median. NaN for none.
pub fn iqm(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let cut = s.len() / 4;
    mean(&s[cut..s.len() - cut])
}

/// The `q`-quantile (0..=1) of sorted values, linearly interpolated between
/// neighbours (numpy's default).
fn quantile_of_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (pos - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Resamples a bootstrap interval draws unless told otherwise (rliable's
/// default is 50,000; 2,000 keep a percentile interval's ends within a
/// fraction of a point here, at a report's cost of milliseconds).
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// The percentile-bootstrap 95% interval of `statistic`, with every stratum
/// (a task, a method) resampled with replacement on its own, so that each
/// resample keeps the design's run counts: rliable's stratified bootstrap.
/// The draws come from `seed`: the same input gives the same interval. A
/// stratum of one run contributes no spread; none at all gives NaNs.
pub fn stratified_bootstrap_ci(
    strata: &[Vec<f64>],
    statistic: impl Fn(&[Vec<f64>]) -> f64,
    resamples: usize,
    seed: u64,
) -> (f64, f64) {
    if strata.is_empty() || strata.iter().any(Vec::is_empty) || resamples == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut resample: Vec<Vec<f64>> = strata.to_vec();
    let mut stats: Vec<f64> = (0..resamples)
        .map(|_| {
            for (drawn, stratum) in resample.iter_mut().zip(strata) {
                for x in drawn.iter_mut() {
                    *x = stratum[rng.random_range(0..stratum.len())];
                }
            }
            statistic(&resample)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    (
        quantile_of_sorted(&stats, 0.025),
        quantile_of_sorted(&stats, 0.975),
    )
}

/// The bootstrap 95% interval of the mean of `v` (one stratum).
pub fn mean_ci(v: &[f64]) -> (f64, f64) {
    stratified_bootstrap_ci(&[v.to_vec()], |s| mean(&s[0]), BOOTSTRAP_RESAMPLES, 0)
}

/// The probability that a run of method X beats a run of method Y on a
/// task, ties counted half: the Mann-Whitney U statistic over `x.len() *
/// y.len()` pairs. NaN when either has no run.
pub fn probability_of_improvement(x: &[f64], y: &[f64]) -> f64 {
    if x.is_empty() || y.is_empty() {
        return f64::NAN;
    }
    let wins: f64 = x
        .iter()
        .flat_map(|a| y.iter().map(move |b| (a, b)))
        .map(|(a, b)| match a.total_cmp(b) {
            std::cmp::Ordering::Greater => 1.0,
            std::cmp::Ordering::Equal => 0.5,
            std::cmp::Ordering::Less => 0.0,
        })
        .sum();
    wins / (x.len() * y.len()) as f64
}

/// The probability of improvement of X over Y averaged over tasks
/// (`x[t]`, `y[t]`: the runs' scores on task `t`), with its stratified
/// bootstrap 95% interval (each method's runs resampled within each task).
pub fn probability_of_improvement_ci(x: &[Vec<f64>], y: &[Vec<f64>]) -> (f64, (f64, f64)) {
    let tasks = x.len().min(y.len());
    let average = |x: &[Vec<f64>], y: &[Vec<f64>]| {
        mean(
            &(0..tasks)
                .map(|t| probability_of_improvement(&x[t], &y[t]))
                .collect::<Vec<_>>(),
        )
    };
    let strata: Vec<Vec<f64>> = x[..tasks].iter().chain(&y[..tasks]).cloned().collect();
    let ci = stratified_bootstrap_ci(
        &strata,
        |s| average(&s[..tasks], &s[tasks..]),
        BOOTSTRAP_RESAMPLES,
        0,
    );
    (average(x, y), ci)
}

/// Whether two success rates, of `n1` and `n2` episodes, differ at the 5%
/// level: the two-proportion z-test with the pooled rate. Rates that are
/// both 0 (or both 1) do not differ.
pub fn rates_differ(p1: f64, n1: u64, p2: f64, n2: u64) -> bool {
    const Z: f64 = 1.959_963_984_540_054;
    let (n1, n2) = (n1 as f64, n2 as f64);
    let pooled = (p1 * n1 + p2 * n2) / (n1 + n2);
    let se = (pooled * (1.0 - pooled) * (1.0 / n1 + 1.0 / n2)).sqrt();
    se > 0.0 && ((p1 - p2) / se).abs() > Z
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_cuts_a_quarter_from_each_end() {
        // scipy.stats.trim_mean([1, 2, 3, 4, 100], 0.25) = mean(2, 3, 4) = 3.
        assert_eq!(iqm(&[100.0, 3.0, 1.0, 4.0, 2.0]), 3.0);
        // Eight values: two cut from each end.
        assert_eq!(iqm(&[0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 9.0, 9.0]), 2.5);
        // Fewer than four: nothing cut.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
        assert!(iqm(&[]).is_nan());
    }

    #[test]
    fn quantiles_interpolate_as_numpy_does() {
        let s = [1.0, 2.0, 3.0, 4.0];
        // numpy.percentile([1, 2, 3, 4], [2.5, 50, 97.5]) = [1.075, 2.5, 3.925]
        assert!((quantile_of_sorted(&s, 0.025) - 1.075).abs() < 1e-12);
        assert!((quantile_of_sorted(&s, 0.5) - 2.5).abs() < 1e-12);
        assert!((quantile_of_sorted(&s, 0.975) - 3.925).abs() < 1e-12);
    }

    #[test]
    fn the_bootstrap_interval_brackets_the_mean_and_repeats() {
        let v = [0.62, 0.91, 0.48, 0.88, 0.75];
        let (lo, hi) = mean_ci(&v);
        assert!(lo < mean(&v) && mean(&v) < hi, "[{lo}, {hi}]");
        assert!(lo >= 0.48 && hi <= 0.91, "within the values: [{lo}, {hi}]");
        assert_eq!(mean_ci(&v), (lo, hi), "the same draws");
        // Identical seeds leave nothing to resample.
        assert_eq!(mean_ci(&[0.5; 4]), (0.5, 0.5));
        assert!(mean_ci(&[]).0.is_nan());
    }

    #[test]
    fn strata_are_resampled_each_on_its_own() {
        // Two strata of very different levels: a resample that mixed them
        // would put the first stratum's mean above 1 sometimes.
        let strata = vec![vec![0.0, 1.0], vec![10.0, 11.0]];
        let (lo, hi) = stratified_bootstrap_ci(&strata, |s| mean(&s[0]), 500, 1);
        assert!(lo >= 0.0 && hi <= 1.0, "[{lo}, {hi}]");
        let (lo, hi) = stratified_bootstrap_ci(&strata, |s| mean(&s[1]), 500, 1);
        assert!(lo >= 10.0 && hi <= 11.0, "[{lo}, {hi}]");
    }

    #[test]
    fn probability_of_improvement_counts_pairs_and_ties() {
        assert_eq!(probability_of_improvement(&[2.0, 3.0], &[1.0, 0.0]), 1.0);
        assert_eq!(probability_of_improvement(&[1.0, 0.0], &[2.0, 3.0]), 0.0);
        // (1 > 0) + (1 = 1) / 2 + (3 > 0) + (3 > 1): 3.5 of 4 pairs.
        assert_eq!(probability_of_improvement(&[1.0, 3.0], &[0.0, 1.0]), 0.875);
        assert!(probability_of_improvement(&[], &[1.0]).is_nan());
        let (p, (lo, hi)) = probability_of_improvement_ci(
            &[vec![0.9, 0.8, 0.95], vec![0.7, 0.6, 0.8]],
            &[vec![0.1, 0.2, 0.3], vec![0.65, 0.5, 0.9]],
        );
        // Task 1: 9 of 9 pairs; task 2: 0.7 and 0.8 beat 0.65 and 0.5, 0.6
        // beats 0.5: 5 of 9.
        assert!((p - (1.0 + 5.0 / 9.0) / 2.0).abs() < 1e-12, "{p}");
        assert!(lo <= p && p <= hi && hi <= 1.0, "[{lo}, {hi}]");
    }

    #[test]
    fn two_rates_differ_where_the_z_test_says_so() {
        // 5.8% against 9.6% of 500: z = 2.25 (by hand: pooled 7.7%, se 1.686 points).
        assert!(rates_differ(0.058, 500, 0.096, 500));
        // 65.4% against 64.2%: z = 0.40.
        assert!(!rates_differ(0.654, 500, 0.642, 500));
        // 56.2% against 62.6%: z = 2.06, just beyond 1.96.
        assert!(rates_differ(0.562, 500, 0.626, 500));
        assert!(!rates_differ(0.0, 500, 0.0, 500));
        assert!(!rates_differ(1.0, 500, 1.0, 1000));
    }

    #[test]
    fn median_of_even_and_odd_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn mean_of_some_and_none() {
        assert_eq!(mean(&[1.0, 2.0, 6.0]), 3.0);
        assert_eq!(mean(&[]), 0.0);
    }
}
