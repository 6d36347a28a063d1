//! Descriptor matching: nearest neighbour on SIFT descriptors with Lowe's ratio test, a mutual
//! check, and one match per keypoint (COLMAP warns about, and mishandles, duplicates).
//!
//! Descriptors are compared as unit vectors: `‖a − b‖² = 2 − 2 a·b`, so all distances of a
//! pair come from one matrix product (blocked, so memory stays bounded for large images).

use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::colmap::database::Descriptors;

/// Descriptors of one image as unit-length float rows (n x dim).
#[derive(Debug, Clone)]
pub struct DescriptorMatrix {
    rows: DMatrix<f32>,
}

impl DescriptorMatrix {
    pub fn from_descriptors(d: &Descriptors) -> Self {
        let n = d.len();
        let dim = d.dim.max(1);
        // Row by row into a contiguous buffer, then one transpose into nalgebra's columns.
        let mut data = Vec::with_capacity(n * dim);
        for i in 0..n {
            let r = d.row(i);
            let norm = r
                .iter()
                .map(|&v| f32::from(v) * f32::from(v))
                .sum::<f32>()
                .sqrt()
                .max(1e-6);
            data.extend(r.iter().map(|&v| f32::from(v) / norm));
        }
        DescriptorMatrix {
            rows: DMatrix::<f32>::from_row_slice(n, dim, &data),
        }
    }

    /// From float rows (normalised here).
    pub fn from_rows(n: usize, dim: usize, data: &[f32]) -> Self {
        let mut rows = DMatrix::<f32>::from_row_slice(n, dim, data);
        for mut r in rows.row_iter_mut() {
            let norm = r.norm().max(1e-12);
            r /= norm;
        }
        DescriptorMatrix { rows }
    }

    pub fn len(&self) -> usize {
        self.rows.nrows()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.nrows() == 0
    }

    pub fn dim(&self) -> usize {
        self.rows.ncols()
    }

    pub fn row(&self, i: usize) -> Vec<f32> {
        self.rows.row(i).iter().copied().collect()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MatchOptions {
    /// Best distance must be below `max_ratio` times the second best.
    pub max_ratio: f32,
    /// Keep a match only if each keypoint is the other's nearest neighbour.
    pub mutual: bool,
    /// Largest descriptor distance accepted (unit vectors: 0..2). COLMAP's default is 0.7.
    pub max_distance: f32,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions {
            max_ratio: 0.8,
            mutual: true,
            max_distance: 0.7,
        }
    }
}

/// Rows of `a` compared against `b` at a time.
const BLOCK: usize = 1024;

#[derive(Clone, Copy)]
struct Best {
    index: u32,
    sim: f32,
    second_sim: f32,
}

const NONE: Best = Best {
    index: u32::MAX,
    sim: f32::NEG_INFINITY,
    second_sim: f32::NEG_INFINITY,
};

/// Match `a` to `b`; returns `(index in a, index in b)`, one-to-one, sorted by index in a.
pub fn match_descriptors(
    a: &DescriptorMatrix,
    b: &DescriptorMatrix,
    opts: &MatchOptions,
) -> Vec<(u32, u32)> {
    if a.is_empty() || b.is_empty() || a.dim() != b.dim() {
        return Vec::new();
    }
    let bt = b.rows.transpose();
    let mut row_best = vec![NONE; a.len()];
    let mut col_best = vec![NONE; b.len()];
    let mut start = 0;
    while start < a.len() {
        let n = BLOCK.min(a.len() - start);
        let block = a.rows.rows(start, n) * &bt;
        // Column by column: the product is column-major, so this reads it in memory order.
        // Each row still sees its columns in increasing order and each column its rows, so
        // ties resolve exactly as a row-by-row scan would.
        for (j, column) in block.column_iter().enumerate() {
            let cb = &mut col_best[j];
            for (i, &s) in column.iter().enumerate() {
                let best = &mut row_best[start + i];
                if s > best.sim {
                    best.second_sim = best.sim;
                    best.sim = s;
                    best.index = j as u32;
                } else if s > best.second_sim {
                    best.second_sim = s;
                }
                if s > cb.sim {
                    cb.second_sim = cb.sim;
                    cb.sim = s;
                    cb.index = (start + i) as u32;
                } else if s > cb.second_sim {
                    cb.second_sim = s;
                }
            }
        }
        start += n;
    }

    let dist = |sim: f32| (2.0 - 2.0 * sim).max(0.0).sqrt();
    let passes = |b: &Best| {
        if b.index == u32::MAX {
            return false;
        }
        let d1 = dist(b.sim);
        let d2 = if b.second_sim.is_finite() {
            dist(b.second_sim)
        } else {
            f32::INFINITY
        };
        d1 <= opts.max_distance && d1 < opts.max_ratio * d2
    };

    let mut out: Vec<(u32, u32, f32)> = Vec::new();
    for (i, rb) in row_best.iter().enumerate() {
        if !passes(rb) {
            continue;
        }
        let j = rb.index as usize;
        if opts.mutual && col_best[j].index as usize != i {
            continue;
        }
        out.push((i as u32, rb.index, rb.sim));
    }
    if !opts.mutual {
        // One-to-one: of several rows claiming one column, keep the most similar.
        out.sort_by(|x, y| x.1.cmp(&y.1).then(y.2.total_cmp(&x.2)));
        out.dedup_by_key(|m| m.1);
        out.sort_by_key(|m| m.0);
    }
    out.into_iter().map(|(i, j, _)| (i, j)).collect()
}

/// Match many pairs in parallel. `pairs` index into `images`; results keep the pair order.
pub fn match_pairs(
    images: &[DescriptorMatrix],
    pairs: &[(usize, usize)],
    opts: &MatchOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<Vec<(u32, u32)>> {
    let done = std::sync::atomic::AtomicU64::new(0);
    pairs
        .par_iter()
        .map(|&(i, j)| {
            let m = match_descriptors(&images[i], &images[j], opts);
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            m
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_unit(rng: &mut impl Rng, dim: usize) -> Vec<f32> {
        let v: Vec<f32> = (0..dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    /// `b` holds noisy copies of the first `shared` rows of `a` (shuffled) plus distractors.
    fn scene(
        seed: u64,
        n: usize,
        shared: usize,
        noise: f32,
    ) -> (DescriptorMatrix, DescriptorMatrix, Vec<(u32, u32)>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dim = 32;
        let a: Vec<Vec<f32>> = (0..n).map(|_| random_unit(&mut rng, dim)).collect();
        let mut b: Vec<(Vec<f32>, Option<u32>)> = (0..shared)
            .map(|i| {
                let v: Vec<f32> = a[i]
                    .iter()
                    .map(|x| x + rng.gen_range(-noise..noise))
                    .collect();
                (v, Some(i as u32))
            })
            .collect();
        b.extend((0..n - shared).map(|_| (random_unit(&mut rng, dim), None)));
        use rand::seq::SliceRandom;
        b.shuffle(&mut rng);
        let truth: Vec<(u32, u32)> = b
            .iter()
            .enumerate()
            .filter_map(|(j, (_, t))| t.map(|i| (i, j as u32)))
            .collect();
        let flat_a: Vec<f32> = a.concat();
        let flat_b: Vec<f32> = b.iter().flat_map(|(v, _)| v.clone()).collect();
        (
            DescriptorMatrix::from_rows(n, dim, &flat_a),
            DescriptorMatrix::from_rows(n, dim, &flat_b),
            truth,
        )
    }

    fn precision_recall(found: &[(u32, u32)], truth: &[(u32, u32)]) -> (f64, f64) {
        let correct = found.iter().filter(|m| truth.contains(m)).count() as f64;
        (
            correct / found.len().max(1) as f64,
            correct / truth.len().max(1) as f64,
        )
    }

    #[test]
    fn finds_true_correspondences_with_high_precision_and_recall() {
        let (a, b, truth) = scene(1, 600, 300, 0.05);
        let opts = MatchOptions {
            max_distance: 2.0,
            ..MatchOptions::default()
        };
        let m = match_descriptors(&a, &b, &opts);
        let (p, r) = precision_recall(&m, &truth);
        println!(
            "matching: {} found, precision {p:.3}, recall {r:.3}",
            m.len()
        );
        assert!(p > 0.99 && r > 0.95, "precision {p}, recall {r}");
    }

    #[test]
    fn ratio_test_rejects_ambiguous_matches() {
        // Row 0 of `a` is almost equally close to two rows of `b`: no match for it.
        let a = DescriptorMatrix::from_rows(2, 3, &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let b =
            DescriptorMatrix::from_rows(3, 3, &[1.0, 0.1, 0.0, 1.0, -0.12, 0.0, 0.0, 0.05, 1.0]);
        let opts = MatchOptions {
            max_distance: 2.0,
            ..MatchOptions::default()
        };
        let m = match_descriptors(&a, &b, &opts);
        assert_eq!(m, vec![(1, 2)]);
        // Without the ratio test, row 0 matches too.
        let loose = MatchOptions {
            max_ratio: 1.0,
            ..opts
        };
        assert_eq!(match_descriptors(&a, &b, &loose).len(), 2);
    }

    #[test]
    fn one_to_one_without_mutual_check() {
        // Both rows of `a` are nearest to row 0 of `b`; only the closer keeps it.
        let a = DescriptorMatrix::from_rows(2, 2, &[1.0, 0.0, 1.0, 0.3]);
        let b = DescriptorMatrix::from_rows(2, 2, &[1.0, 0.05, -1.0, 1.0]);
        let opts = MatchOptions {
            max_ratio: 1.0,
            mutual: false,
            max_distance: 2.0,
        };
        let m = match_descriptors(&a, &b, &opts);
        assert_eq!(m, vec![(0, 0)]);
        let mut cols: Vec<u32> = m.iter().map(|x| x.1).collect();
        cols.dedup();
        assert_eq!(cols.len(), m.len());
    }

    #[test]
    fn blocked_product_equals_small_case() {
        // More rows than one block: the column bests must be global.
        let (a, b, truth) = scene(2, BLOCK + 300, 500, 0.02);
        let m = match_descriptors(
            &a,
            &b,
            &MatchOptions {
                max_distance: 2.0,
                ..Default::default()
            },
        );
        let (p, r) = precision_recall(&m, &truth);
        assert!(p > 0.99 && r > 0.95, "precision {p}, recall {r}");
    }

    /// Against a plain reference: the whole similarity matrix, first argmax per row and column
    /// (ties included: descriptors of a few small integers make many), the best of the rest as
    /// the second, then the ratio, distance and mutual tests.
    #[test]
    fn equals_a_plain_all_pairs_reference() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut desc = |n: usize| {
            let data: Vec<u8> = (0..n * 8).map(|_| rng.gen_range(0..3u8)).collect();
            DescriptorMatrix::from_descriptors(&Descriptors { dim: 8, data })
        };
        let a = desc(BLOCK + 40);
        let b = desc(300);
        // A ratio above 1 lets rows whose best is tied through, so row tie-breaking counts too.
        for (mutual, max_ratio) in [(true, 0.95), (false, 0.95), (true, 1.5), (false, 1.5)] {
            let opts = MatchOptions {
                max_ratio,
                mutual,
                max_distance: 2.0,
            };
            // The same product the matcher takes (bit for bit: one k-chunk per entry), so the
            // test is of the scan, not of summation order.
            let full = &a.rows * b.rows.transpose();
            let s: Vec<Vec<f32>> = (0..a.len())
                .map(|i| (0..b.len()).map(|j| full[(i, j)]).collect())
                .collect();
            let best_of = |vals: &mut dyn Iterator<Item = f32>| -> (usize, f32, f32) {
                let v: Vec<f32> = vals.collect();
                let mut k = 0;
                for (x, &y) in v.iter().enumerate() {
                    if y > v[k] {
                        k = x;
                    }
                }
                let second = v
                    .iter()
                    .enumerate()
                    .filter(|&(x, _)| x != k)
                    .map(|(_, &y)| y)
                    .fold(f32::NEG_INFINITY, f32::max);
                (k, v[k], second)
            };
            let dist = |x: f32| (2.0 - 2.0 * x).max(0.0).sqrt();
            let cols: Vec<usize> = (0..b.len())
                .map(|j| best_of(&mut (0..a.len()).map(|i| s[i][j])).0)
                .collect();
            let mut want: Vec<(u32, u32, f32)> = Vec::new();
            for (i, row) in s.iter().enumerate() {
                let (j, s1, s2) = best_of(&mut row.iter().copied());
                if !(dist(s1) <= opts.max_distance && dist(s1) < opts.max_ratio * dist(s2)) {
                    continue;
                }
                if mutual && cols[j] != i {
                    continue;
                }
                want.push((i as u32, j as u32, s1));
            }
            if !mutual {
                want.sort_by(|x, y| x.1.cmp(&y.1).then(y.2.total_cmp(&x.2)));
                want.dedup_by_key(|m| m.1);
                want.sort_by_key(|m| m.0);
            }
            let want: Vec<(u32, u32)> = want.into_iter().map(|(i, j, _)| (i, j)).collect();
            assert!(
                want.len() > 20,
                "too few matches to compare: {}",
                want.len()
            );
            assert_eq!(
                match_descriptors(&a, &b, &opts),
                want,
                "mutual = {mutual}, max_ratio = {max_ratio}"
            );
        }
    }
}
