//! Statistics of the skill study (paper §Comparison of Metrics Across Skill Levels, DESIGN.md
//! §7): per-group summaries (mean ± SD, quartiles) and the two-sided Mann-Whitney U test with
//! the rank-biserial correlation.
//!
//! The test follows `scipy.stats.mannwhitneyu` ≥ 1.7 with `method="auto"`
//! (`reference/metrics.md` §3): the returned statistic is U₁ of the first sample; two-sided
//! p = 2·P(U ≥ max(U₁, U₂)), clipped to 1; the exact null distribution when both samples have at
//! most 8 values or either has at most 8 and there are no ties, else the normal approximation
//! with tie correction and continuity correction. Rank-biserial r = 2U₁/(n₁n₂) − 1
//! (= P(X > Y) − P(X < Y), ties counting ½): positive when the first sample tends to be larger.

use serde::{Deserialize, Serialize};

/// Inputs a statistic cannot be computed from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    /// One of the two samples has no value.
    #[error(
        "the {which} sample is empty (n = 0): a Mann-Whitney U test needs at least one value in \
         each group"
    )]
    EmptySample { which: &'static str },
    /// NaN or ±∞ among the values.
    #[error("the {which} sample holds a value that is not finite ({value})")]
    NotFinite { which: &'static str, value: f64 },
    /// The exact distribution assumes no ties.
    #[error("the exact Mann-Whitney distribution assumes no ties, and the samples have ties")]
    ExactWithTies,
}

/// How the p-value was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MwuMethod {
    /// scipy's `auto`: exact for small samples without ties, else asymptotic.
    Auto,
    /// The exact null distribution of U (no tie correction).
    Exact,
    /// Normal approximation with tie and continuity correction.
    Asymptotic,
}

/// The result of a two-sided Mann-Whitney U test of `x` (first sample) against `y`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MannWhitney {
    pub n1: usize,
    pub n2: usize,
    /// U₁ = R₁ − n₁(n₁+1)/2 of the first sample (what scipy ≥ 1.7 returns).
    pub u1: f64,
    /// U₂ = n₁n₂ − U₁.
    pub u2: f64,
    /// Two-sided p-value.
    pub p_value: f64,
    /// Rank-biserial correlation 2U₁/(n₁n₂) − 1, in [−1, 1].
    pub rank_biserial: f64,
    /// `exact` or `asymptotic` (never `auto`).
    pub method: MwuMethod,
    /// Whether the pooled sample has tied values.
    pub ties: bool,
    /// z of the normal approximation (with continuity correction), when it was used and
    /// defined.
    pub z: Option<f64>,
    /// The smallest two-sided p any data of these sizes could give with this method.
    pub min_attainable_p: f64,
    /// Cases worth knowing about (single-member groups, all values tied).
    pub notes: Vec<String>,
}

fn check(which: &'static str, v: &[f64]) -> Result<(), StatsError> {
    if v.is_empty() {
        return Err(StatsError::EmptySample { which });
    }
    match v.iter().find(|x| !x.is_finite()) {
        Some(&value) => Err(StatsError::NotFinite { which, value }),
        None => Ok(()),
    }
}

/// Ranks (1-based) of `values` with ties given their average rank, and the sizes of the tie
/// groups (each ≥ 2).
pub fn average_ranks(values: &[f64]) -> (Vec<f64>, Vec<usize>) {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut ties = Vec::new();
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        while j < order.len() && values[order[j]] == values[order[i]] {
            j += 1;
        }
        // Positions i..j (0-based) share the ranks i+1..=j: their mean is (i + 1 + j) / 2.
        let rank = (i + 1 + j) as f64 / 2.0;
        for &k in &order[i..j] {
            ranks[k] = rank;
        }
        if j - i > 1 {
            ties.push(j - i);
        }
        i = j;
    }
    (ranks, ties)
}

/// Two-sided Mann-Whitney U test with scipy's `method="auto"`.
pub fn mann_whitney_u(x: &[f64], y: &[f64]) -> Result<MannWhitney, StatsError> {
    mann_whitney_u_with(x, y, MwuMethod::Auto)
}

/// Two-sided Mann-Whitney U test with a chosen method.
pub fn mann_whitney_u_with(
    x: &[f64],
    y: &[f64],
    method: MwuMethod,
) -> Result<MannWhitney, StatsError> {
    check("first", x)?;
    check("second", y)?;
    let (n1, n2) = (x.len(), y.len());
    let pooled: Vec<f64> = x.iter().chain(y).copied().collect();
    let (ranks, tie_groups) = average_ranks(&pooled);
    let r1: f64 = ranks[..n1].iter().sum();
    let u1 = r1 - (n1 * (n1 + 1)) as f64 / 2.0;
    let nn = (n1 * n2) as f64;
    let u2 = nn - u1;
    let ties = !tie_groups.is_empty();
    let method = match method {
        MwuMethod::Auto if (n1 > 8 && n2 > 8) || ties => MwuMethod::Asymptotic,
        MwuMethod::Auto => MwuMethod::Exact,
        MwuMethod::Exact if ties => return Err(StatsError::ExactWithTies),
        m => m,
    };
    let u = u1.max(u2);
    let mut notes = Vec::new();
    let (p_value, z, min_attainable_p) = match method {
        MwuMethod::Exact => {
            let counts = u_null_counts(n1.min(n2), n1.max(n2));
            let total: f64 = counts.iter().sum();
            // P(U ≥ u) = P(U ≤ n1n2 − u) by symmetry; the lower tail is summed (its terms are
            // the exactly computed small coefficients).
            let k = (nn - u).round() as usize;
            let tail: f64 = counts[..=k].iter().sum();
            let p = (2.0 * tail / total).min(1.0);
            (p, None, (2.0 * counts[0] / total).min(1.0))
        }
        _ => {
            let n = (n1 + n2) as f64;
            let tie_term: f64 = tie_groups
                .iter()
                .map(|&t| {
                    let t = t as f64;
                    t * t * t - t
                })
                .sum::<f64>();
            let tie_term = if n > 1.0 {
                tie_term / (n * (n - 1.0))
            } else {
                0.0
            };
            let sigma = (nn / 12.0 * ((n + 1.0) - tie_term)).max(0.0).sqrt();
            let mu = nn / 2.0;
            // The extreme U = n1n2 without ties, for the smallest attainable p.
            let sigma_untied = (nn / 12.0 * (n + 1.0)).sqrt();
            let min_p = normal_two_sided((nn - mu - 0.5) / sigma_untied);
            if sigma > 0.0 {
                let z = (u - mu - 0.5) / sigma;
                (normal_two_sided(z), Some(z), min_p)
            } else {
                // Every value is the same: U₁ = U₂ and no evidence of a difference (scipy
                // 1.17.1 returns p = 1 too; here without dividing by σ = 0).
                notes.push("all values are equal: p = 1, r = 0".to_string());
                (1.0, None, min_p)
            }
        }
    };
    for (which, n) in [("first", n1), ("second", n2)] {
        if n == 1 {
            notes.push(format!(
                "the {which} sample has a single value: the test cannot reach p < {:.3}",
                min_attainable_p
            ));
        }
    }
    if n1 > 1 && n2 > 1 && min_attainable_p >= 0.05 {
        notes.push(format!(
            "samples this small (n = {n1} and {n2}) cannot reach p < 0.05 (smallest possible p = \
             {min_attainable_p:.3})"
        ));
    }
    Ok(MannWhitney {
        n1,
        n2,
        u1,
        u2,
        p_value,
        rank_biserial: 2.0 * u1 / nn - 1.0,
        method,
        ties,
        z,
        min_attainable_p,
        notes,
    })
}

/// Two-sided normal tail 2·(1 − Φ(z)) for z ≥ 0 (erfc keeps tiny p exact), clipped to [0, 1].
fn normal_two_sided(z: f64) -> f64 {
    libm::erfc(z / std::f64::consts::SQRT_2).clamp(0.0, 1.0)
}

/// How many of the C(m + n, m) arrangements of two samples of sizes `m` ≤ `n` (no ties) give
/// U = 0, 1, …, mn: the coefficients of the Gaussian binomial [m + n choose m]_q, built as
/// Π_{i=1..m} (1 − q^{n+i}) / (1 − q^i). After each factor the polynomial is again a Gaussian
/// binomial with non-negative integer coefficients; in f64 they are exact up to 2⁵³, beyond
/// that the relative error is ~1e-16.
pub fn u_null_counts(m: usize, n: usize) -> Vec<f64> {
    let (m, n) = (m.min(n), m.max(n));
    let deg = m * n;
    let mut c = vec![0.0; deg + 1];
    c[0] = 1.0;
    for i in 1..=m {
        let a = n + i;
        // × (1 − q^a): the degree so far is (i − 1)·n; the result has degree (i − 1)n + a.
        for k in (a..=deg).rev() {
            c[k] -= c[k - a];
        }
        // ÷ (1 − q^i): multiply by 1 + q^i + q^{2i} + … (running sums with stride i).
        for k in i..=deg {
            c[k] += c[k - i];
        }
    }
    c
}

/// Summary of one group's values of one metric.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupSummary {
    pub n: usize,
    pub mean: Option<f64>,
    /// Sample SD (n − 1 in the denominator); `None` for fewer than 2 values.
    pub sd: Option<f64>,
    pub median: Option<f64>,
    /// Quartiles by linear interpolation between order statistics (numpy's default).
    pub q1: Option<f64>,
    pub q3: Option<f64>,
    pub min: Option<f64>,
    pub max: Option<f64>,
    /// Why a statistic is missing.
    pub note: Option<String>,
}

/// Mean, SD, quartiles of `values` (non-finite values are the caller's to drop; they make
/// every statistic `None` here, with a note).
pub fn summarize(values: &[f64]) -> GroupSummary {
    let none = |n, note: String| GroupSummary {
        n,
        mean: None,
        sd: None,
        median: None,
        q1: None,
        q3: None,
        min: None,
        max: None,
        note: Some(note),
    };
    if values.is_empty() {
        return none(0, "no values (n = 0)".into());
    }
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return none(values.len(), format!("a value is not finite ({v})"));
    }
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n as f64;
    let sd = (n >= 2)
        .then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    GroupSummary {
        n,
        mean: Some(mean),
        sd,
        median: Some(quantile_sorted(&sorted, 0.5)),
        q1: Some(quantile_sorted(&sorted, 0.25)),
        q3: Some(quantile_sorted(&sorted, 0.75)),
        min: sorted.first().copied(),
        max: sorted.last().copied(),
        note: (n == 1).then(|| "a single value (n = 1): no SD".to_string()),
    }
}

/// Quantile `q` ∈ [0, 1] of sorted, non-empty `sorted`: linear interpolation between order
/// statistics at position q·(n − 1) (numpy's `linear`, R's type 7).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// "32.9 ± 1.2" with `decimals`, or what is missing: "32.9 (n = 1, no SD)", "– (n = 0)".
pub fn format_mean_sd(s: &GroupSummary, decimals: usize) -> String {
    match (s.mean, s.sd) {
        (Some(m), Some(sd)) => format!("{m:.decimals$} ± {sd:.decimals$}"),
        (Some(m), None) => format!("{m:.decimals$} (n = 1, no SD)"),
        _ => format!("– (n = {})", s.n),
    }
}

/// Significance stars as in the paper's figures: *** p < 0.001, ** p < 0.01, * p < 0.05,
/// else "n.s.".
pub fn stars(p: f64) -> &'static str {
    if p < 0.001 {
        "***"
    } else if p < 0.01 {
        "**"
    } else if p < 0.05 {
        "*"
    } else {
        "n.s."
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn reference_values_without_ties_exact() {
        // reference/metrics.md §3 (scipy 1.17.1).
        let x = [1.1, 2.3, 3.5, 4.0, 5.2];
        let y = [2.0, 6.1, 7.3, 8.8, 9.9, 10.4];
        let r = mann_whitney_u(&x, &y).unwrap();
        assert_eq!(r.method, MwuMethod::Exact);
        assert_eq!(r.u1, 4.0);
        assert_eq!(r.u2, 26.0);
        assert!(close(r.p_value, 0.051948, 5e-7), "{}", r.p_value);
        assert!(close(r.p_value, 24.0 / 462.0, 1e-15));
        assert!(close(r.rank_biserial, -0.733333, 5e-7));
        assert!(!r.ties);
        // The same data with the normal approximation.
        let a = mann_whitney_u_with(&x, &y, MwuMethod::Asymptotic).unwrap();
        assert!(close(a.p_value, 0.055234, 5e-7), "{}", a.p_value);
        // Swapping the samples: same p, U₁ ↔ U₂, r changes sign.
        let s = mann_whitney_u(&y, &x).unwrap();
        assert_eq!(s.u1, 26.0);
        assert!(close(s.p_value, r.p_value, 1e-15));
        assert!(close(s.rank_biserial, -r.rank_biserial, 1e-15));
    }

    #[test]
    fn reference_values_with_ties_use_the_normal_approximation() {
        let x = [1.0, 2.0, 2.0, 3.0, 4.0];
        let y = [2.0, 3.0, 5.0, 6.0, 7.0, 7.0];
        let r = mann_whitney_u(&x, &y).unwrap();
        assert_eq!(r.method, MwuMethod::Asymptotic);
        assert!(r.ties);
        assert_eq!(r.u1, 4.5);
        assert!(close(r.p_value, 0.064147, 5e-7), "{}", r.p_value);
        assert!(close(r.rank_biserial, -0.70, 1e-12));
        assert_eq!(
            mann_whitney_u_with(&x, &y, MwuMethod::Exact),
            Err(StatsError::ExactWithTies)
        );
    }

    /// The large samples of `scripts/mwu_reference.py`: n = 50 and 60, distinct values.
    fn large_samples() -> (Vec<f64>, Vec<f64>) {
        let x = (0..50).map(|i| ((i * 37) % 101) as f64 + 0.5).collect();
        let y = (0..60)
            .map(|i| ((i * 53) % 97) as f64 * 1.04 + 12.0)
            .collect();
        (x, y)
    }

    /// Reference values printed by `scripts/mwu_reference.py` with scipy 1.17.1
    /// (`scipy.stats.mannwhitneyu(x, y, alternative="two-sided")`, default `method="auto"`,
    /// which is the normal approximation here since both n > 8): hard-coded below.
    #[test]
    fn large_samples_match_scipy() {
        let (x, y) = large_samples();
        let r = mann_whitney_u(&x, &y).unwrap();
        assert_eq!(r.method, MwuMethod::Asymptotic);
        assert!(!r.ties);
        assert_eq!(r.u1, 1250.0);
        assert!(close(r.p_value, 0.1341984596935834, 1e-12), "{}", r.p_value);
        assert!(close(r.rank_biserial, -0.16666666666666663, 1e-12));

        // Rounded to multiples of 10 (numpy rounds halves to even; no value here is a half).
        let round10 = |v: &f64| (v / 10.0).round() * 10.0;
        let xr: Vec<f64> = x.iter().map(round10).collect();
        let yr: Vec<f64> = y.iter().map(round10).collect();
        let t = mann_whitney_u(&xr, &yr).unwrap();
        assert!(t.ties);
        assert_eq!(t.u1, 1260.5);
        assert!(
            close(t.p_value, 0.14963181642601692, 1e-12),
            "{}",
            t.p_value
        );

        // Well separated (y + 40): the paper's p < 1e-6 regime; erfc keeps the tail accurate.
        let ys: Vec<f64> = y.iter().map(|v| v + 40.0).collect();
        let s = mann_whitney_u(&x, &ys).unwrap();
        assert_eq!(s.u1, 412.0);
        assert!(
            close(s.p_value, 6.653592444011668e-11, 1e-9 * 6.65e-11),
            "{}",
            s.p_value
        );
        assert!(close(s.rank_biserial, -0.7253333333333334, 1e-12));

        // One sample of 4, the other of 25, no ties: scipy's auto is still exact.
        let xe = [20.5, 35.5, 61.5, 80.5];
        let e = mann_whitney_u(&xe, &y[..25]).unwrap();
        assert_eq!(e.method, MwuMethod::Exact);
        assert_eq!(e.u1, 44.0);
        assert!(close(e.p_value, 0.7374847374847374, 1e-12), "{}", e.p_value);
        let a = mann_whitney_u_with(&xe, &y[..25], MwuMethod::Asymptotic).unwrap();
        assert!(close(a.p_value, 0.7279524296106983, 1e-12), "{}", a.p_value);
    }

    #[test]
    fn all_ties_give_p_one_not_nan() {
        let r = mann_whitney_u(&[3.0, 3.0, 3.0], &[3.0; 4]).unwrap();
        assert_eq!(r.p_value, 1.0);
        assert_eq!(r.rank_biserial, 0.0);
        assert_eq!(r.u1, 6.0);
        assert_eq!(r.z, None);
        assert!(r.notes.iter().any(|n| n.contains("all values are equal")));
        // Large all-tied samples too.
        let r = mann_whitney_u(&[1.0; 20], &[1.0; 30]).unwrap();
        assert_eq!(r.p_value, 1.0);
        assert!(!r.p_value.is_nan() && !r.rank_biserial.is_nan());
    }

    #[test]
    fn empty_and_single_member_samples() {
        let e = mann_whitney_u(&[], &[1.0, 2.0]).unwrap_err();
        assert_eq!(e, StatsError::EmptySample { which: "first" });
        assert!(e.to_string().contains("n = 0"), "{e}");
        let e = mann_whitney_u(&[1.0], &[]).unwrap_err();
        assert_eq!(e, StatsError::EmptySample { which: "second" });
        let e = mann_whitney_u(&[1.0, f64::NAN], &[2.0]).unwrap_err();
        assert!(matches!(e, StatsError::NotFinite { which: "first", .. }));

        // One value against three: exact, p = 2·P(U ≥ 3) = 2/4 (scipy: 0.5).
        let r = mann_whitney_u(&[10.0], &[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(r.method, MwuMethod::Exact);
        assert_eq!(r.u1, 3.0);
        assert!(close(r.p_value, 0.5, 1e-15));
        assert!(close(r.min_attainable_p, 0.5, 1e-15));
        assert_eq!(r.rank_biserial, 1.0);
        assert!(
            r.notes.iter().any(|n| n.contains("single value")),
            "{:?}",
            r.notes
        );
        // Both single: the only arrangement pair, p = 1.
        let r = mann_whitney_u(&[1.0], &[2.0]).unwrap();
        assert_eq!(r.p_value, 1.0);

        let s = summarize(&[]);
        assert_eq!((s.n, s.mean, s.sd), (0, None, None));
        assert!(s.note.unwrap().contains("n = 0"));
        let s = summarize(&[4.2]);
        assert_eq!((s.mean, s.sd, s.median), (Some(4.2), None, Some(4.2)));
        assert!(s.note.as_deref().unwrap().contains("no SD"));
        assert_eq!(format_mean_sd(&s, 1), "4.2 (n = 1, no SD)");
        assert_eq!(format_mean_sd(&summarize(&[]), 1), "– (n = 0)");
    }

    #[test]
    fn null_distribution_counts() {
        // [4 choose 2]_q = 1 + q + 2q² + q³ + q⁴.
        assert_eq!(u_null_counts(2, 2), vec![1.0, 1.0, 2.0, 1.0, 1.0]);
        for (m, n) in [(1, 1), (3, 5), (5, 6), (8, 8), (4, 40)] {
            let c = u_null_counts(m, n);
            assert_eq!(c.len(), m * n + 1);
            let total: f64 = c.iter().sum();
            let binom = (1..=m).fold(1.0, |acc, i| acc * (n + i) as f64 / i as f64);
            assert!(close(total, binom, 1e-6 * binom), "{m} {n}");
            for k in 0..c.len() {
                assert!(c[k] >= 0.0 && c[k].fract() == 0.0);
                assert_eq!(c[k], c[c.len() - 1 - k], "symmetry {m} {n} {k}");
            }
        }
    }

    /// The exact distribution against brute force: every choice of which m of m + n distinct
    /// ranks belong to the first sample.
    #[test]
    fn null_distribution_matches_enumeration() {
        for (m, n) in [(1, 4), (3, 4), (4, 6), (5, 5)] {
            let mut counts = vec![0.0; m * n + 1];
            for mask in 0u32..(1 << (m + n)) {
                if mask.count_ones() as usize != m {
                    continue;
                }
                let x: Vec<f64> = (0..m + n)
                    .filter(|i| mask & (1 << i) != 0)
                    .map(|i| i as f64)
                    .collect();
                let y: Vec<f64> = (0..m + n)
                    .filter(|i| mask & (1 << i) == 0)
                    .map(|i| i as f64)
                    .collect();
                let u1 = mann_whitney_u(&x, &y).unwrap().u1;
                counts[u1 as usize] += 1.0;
            }
            assert_eq!(u_null_counts(m, n), counts, "{m} {n}");
        }
    }

    #[test]
    fn summary_statistics() {
        let s = summarize(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.mean, Some(2.5));
        assert!(close(s.sd.unwrap(), (5.0f64 / 3.0).sqrt(), 1e-15));
        assert_eq!((s.q1, s.median, s.q3), (Some(1.75), Some(2.5), Some(3.25)));
        assert_eq!(format_mean_sd(&s, 2), "2.50 ± 1.29");
        assert_eq!(stars(0.0005), "***");
        assert_eq!(stars(0.005), "**");
        assert_eq!(stars(0.03), "*");
        assert_eq!(stars(0.2), "n.s.");
    }
}
