//! Descriptor matching: nearest neighbour on SIFT descriptors with Lowe's ratio test, a mutual
//! check, and one match per keypoint (COLMAP warns about, and mishandles, duplicates).
//!
//! Descriptors are compared as unit vectors: `‖a − b‖² = 2 − 2 a·b`. The dot products are
//! taken on the integer descriptors (SIFT's bytes; float rows are quantised) and are exact, so
//! the matches do not depend on the CPU or on how the sum is split: AVX2 where the CPU has it
//! (16 products per instruction), plain code elsewhere, the same numbers. Each similarity is
//! then `dot / (‖a‖ ‖b‖)` in `f32`. Rows of `a` go a block at a time, so memory stays bounded.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::colmap::database::Descriptors;

/// Descriptors of one image: integer rows (row-major, each padded with zeros to a multiple of
/// [`LANES`]) and their Euclidean norms.
#[derive(Debug, Clone)]
pub struct DescriptorMatrix {
    n: usize,
    dim: usize,
    /// Row stride of `values`: `dim` rounded up to a multiple of [`LANES`].
    stride: usize,
    values: Vec<i16>,
    norms: Vec<f32>,
    inv_norms: Vec<f32>,
}

/// Integers of one AVX2 multiply-add.
const LANES: usize = 16;

/// Float rows are quantised to this many steps per unit: a unit row's integer dot products
/// stay within `QUANT²` (Cauchy–Schwarz) whatever the dimension, far inside `i32` and exact in
/// `f32` (below 2²⁴).
const QUANT: f32 = 2047.0;

impl DescriptorMatrix {
    fn from_int_rows(n: usize, dim: usize, rows: impl Iterator<Item = i16>) -> Self {
        let stride = dim.div_ceil(LANES).max(1) * LANES;
        let mut values = vec![0i16; n * stride];
        let mut it = rows;
        for i in 0..n {
            for v in &mut values[i * stride..i * stride + dim] {
                *v = it.next().unwrap_or(0);
            }
        }
        let norms: Vec<f32> = (0..n)
            .map(|i| {
                values[i * stride..i * stride + dim]
                    .iter()
                    .map(|&v| f32::from(v) * f32::from(v))
                    .sum::<f32>()
                    .sqrt()
                    .max(1e-6)
            })
            .collect();
        let inv_norms = norms.iter().map(|&x| 1.0 / x).collect();
        DescriptorMatrix {
            n,
            dim,
            stride,
            values,
            norms,
            inv_norms,
        }
    }

    pub fn from_descriptors(d: &Descriptors) -> Self {
        let dim = d.dim.max(1);
        DescriptorMatrix::from_int_rows(d.len(), dim, d.data.iter().map(|&v| i16::from(v)))
    }

    /// Descriptors as the database holds them for `extractor`: SIFT's unsigned bytes, or
    /// XFeat's signed ones ([`super::extract`]).
    pub fn from_stored(d: &Descriptors, extractor: crate::config::Extractor) -> Self {
        match extractor {
            crate::config::Extractor::Sift => DescriptorMatrix::from_descriptors(d),
            crate::config::Extractor::Xfeat => DescriptorMatrix::from_int_rows(
                d.len(),
                d.dim.max(1),
                d.data.iter().map(|&v| i16::from(v as i8)),
            ),
        }
    }

    /// From float rows (normalised, then quantised to [`QUANT`] steps per unit).
    pub fn from_rows(n: usize, dim: usize, data: &[f32]) -> Self {
        let mut q = Vec::with_capacity(n * dim);
        for r in data.chunks(dim.max(1)).take(n) {
            let norm = r.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            q.extend(r.iter().map(|&x| (x / norm * QUANT).round() as i16));
        }
        DescriptorMatrix::from_int_rows(n, dim, q.into_iter())
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    #[inline]
    fn ints(&self, i: usize) -> &[i16] {
        &self.values[i * self.stride..(i + 1) * self.stride]
    }

    /// Row `i` as a unit float vector.
    pub fn row(&self, i: usize) -> Vec<f32> {
        let norm = self.norms[i];
        self.ints(i)[..self.dim]
            .iter()
            .map(|&v| f32::from(v) / norm)
            .collect()
    }

    /// The cosine similarity of row `i` of `self` and row `j` of `other`, as the matcher
    /// computes it.
    pub fn similarity(&self, i: usize, other: &DescriptorMatrix, j: usize) -> f32 {
        to_similarity(
            dot_plain(self.ints(i), other.ints(j)),
            self.inv_norms[i],
            other.inv_norms[j],
        )
    }
}

fn to_similarity(dot: i32, inv_a: f32, inv_b: f32) -> f32 {
    dot as f32 * inv_a * inv_b
}

fn dot_plain(a: &[i16], b: &[i16]) -> i32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| i32::from(x) * i32::from(y))
        .sum()
}

/// Dot products of rows `rows` of `a` with every row of `b`, into `out` (row-major,
/// `rows.len() × b.len()`).
fn dots(a: &DescriptorMatrix, rows: std::ops::Range<usize>, b: &DescriptorMatrix, out: &mut [i32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { avx2::dots(a, rows, b, out) };
            return;
        }
    }
    let m = b.len();
    for (r, i) in rows.enumerate() {
        for j in 0..m {
            out[r * m + j] = dot_plain(a.ints(i), b.ints(j));
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{dot_plain, DescriptorMatrix, LANES};
    use std::arch::x86_64::*;

    /// [`super::scan_rows`] compiled for AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn scan(
        a: &DescriptorMatrix,
        start: usize,
        b: &DescriptorMatrix,
        block: &[i32],
        bests: &mut super::Bests,
    ) {
        super::scan_rows(a, start, b, block, bests, |s, i, b, c, x| {
            // SAFETY: inside an AVX2 function.
            unsafe { update_columns(s, i, b, c, x) }
        })
    }

    /// [`super::update_columns`] eight columns at a time: the same comparisons as selects
    /// (`min`/`max` of x86 return the second operand on ties, as the plain code keeps its
    /// value) and plain stores.
    #[target_feature(enable = "avx2")]
    unsafe fn update_columns(
        sims: &[f32],
        i: u32,
        sim: &mut [f32],
        second: &mut [f32],
        index: &mut [u32],
    ) {
        let m = sims.len();
        assert!(sim.len() >= m && second.len() >= m && index.len() >= m);
        let row = _mm256_set1_epi32(i as i32);
        let mut j = 0;
        while j + 8 <= m {
            let s = _mm256_loadu_ps(sims.as_ptr().add(j));
            let b = _mm256_loadu_ps(sim.as_ptr().add(j));
            let c = _mm256_loadu_ps(second.as_ptr().add(j));
            let x = _mm256_loadu_si256(index.as_ptr().add(j) as *const __m256i);
            let better = _mm256_cmp_ps::<_CMP_GT_OQ>(s, b);
            // second' = max(second, min(s, best)); best' = max(s, best).
            let lower = _mm256_min_ps(s, b);
            _mm256_storeu_ps(second.as_mut_ptr().add(j), _mm256_max_ps(lower, c));
            _mm256_storeu_ps(sim.as_mut_ptr().add(j), _mm256_max_ps(s, b));
            let x = _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(x),
                _mm256_castsi256_ps(row),
                better,
            ));
            _mm256_storeu_si256(index.as_mut_ptr().add(j) as *mut __m256i, x);
            j += 8;
        }
        super::update_columns(
            &sims[j..],
            i,
            &mut sim[j..m],
            &mut second[j..m],
            &mut index[j..m],
        );
    }

    /// Tiles of 2 rows of `a` by 4 rows of `b`: eight 8-lane accumulators of `madd` (pairs of
    /// i16 products summed into i32), reduced to the tile's eight dots at the end. Rows and
    /// columns left over go through [`dot_plain`]; integer sums are exact, so both agree.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn dots(
        a: &DescriptorMatrix,
        rows: std::ops::Range<usize>,
        b: &DescriptorMatrix,
        out: &mut [i32],
    ) {
        let (m, stride) = (b.len(), a.stride);
        debug_assert_eq!(a.stride, b.stride);
        let n = rows.len();
        let row0 = rows.start;
        let load = |p: *const i16| _mm256_loadu_si256(p as *const __m256i);
        let mut r = 0;
        while r + 2 <= n {
            let (a0, a1) = (a.ints(row0 + r).as_ptr(), a.ints(row0 + r + 1).as_ptr());
            let mut j = 0;
            while j + 4 <= m {
                let bp = [
                    b.ints(j).as_ptr(),
                    b.ints(j + 1).as_ptr(),
                    b.ints(j + 2).as_ptr(),
                    b.ints(j + 3).as_ptr(),
                ];
                let mut acc = [_mm256_setzero_si256(); 8];
                let mut k = 0;
                while k < stride {
                    let va0 = load(a0.add(k));
                    let va1 = load(a1.add(k));
                    for (c, p) in bp.iter().enumerate() {
                        let vb = load(p.add(k));
                        acc[c] = _mm256_add_epi32(acc[c], _mm256_madd_epi16(va0, vb));
                        acc[4 + c] = _mm256_add_epi32(acc[4 + c], _mm256_madd_epi16(va1, vb));
                    }
                    k += LANES;
                }
                // [a0·b0..a0·b3 | a1·b0..a1·b3]: horizontal adds within each 128-bit half,
                // then the halves added.
                let s0 = _mm256_hadd_epi32(
                    _mm256_hadd_epi32(acc[0], acc[1]),
                    _mm256_hadd_epi32(acc[2], acc[3]),
                );
                let s1 = _mm256_hadd_epi32(
                    _mm256_hadd_epi32(acc[4], acc[5]),
                    _mm256_hadd_epi32(acc[6], acc[7]),
                );
                let sum = _mm256_add_epi32(
                    _mm256_permute2x128_si256(s0, s1, 0x20),
                    _mm256_permute2x128_si256(s0, s1, 0x31),
                );
                // Each half straight into its row (a copy through a stack array became a
                // call to memcpy where the build does not inline across codegen units).
                let (lower, upper) = (
                    _mm256_castsi256_si128(sum),
                    _mm256_extracti128_si256::<1>(sum),
                );
                let row = &mut out[r * m + j..r * m + j + 4];
                _mm_storeu_si128(row.as_mut_ptr() as *mut __m128i, lower);
                let row = &mut out[(r + 1) * m + j..(r + 1) * m + j + 4];
                _mm_storeu_si128(row.as_mut_ptr() as *mut __m128i, upper);
                j += 4;
            }
            for j in j..m {
                out[r * m + j] = dot_plain(a.ints(row0 + r), b.ints(j));
                out[(r + 1) * m + j] = dot_plain(a.ints(row0 + r + 1), b.ints(j));
            }
            r += 2;
        }
        if r < n {
            for j in 0..m {
                out[r * m + j] = dot_plain(a.ints(row0 + r), b.ints(j));
            }
        }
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
const BLOCK: usize = 64;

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

/// Per column of the similarity matrix: the best and second-best similarity and the best's
/// row, as arrays so that folding in a row of similarities vectorizes.
struct Columns {
    sim: Vec<f32>,
    second: Vec<f32>,
    index: Vec<u32>,
}

/// What the scan of `a` against `b` keeps: per row its best, per column its bests, and one row
/// of similarities as scratch.
struct Bests {
    rows: Vec<Best>,
    columns: Columns,
    sims: Vec<f32>,
}

impl Bests {
    fn new(n: usize, m: usize) -> Self {
        Bests {
            rows: vec![NONE; n],
            columns: Columns {
                sim: vec![f32::NEG_INFINITY; m],
                second: vec![f32::NEG_INFINITY; m],
                index: vec![u32::MAX; m],
            },
            sims: vec![0.0; m],
        }
    }
}

/// The rows of one block of dots (`block`, rows from `start` of `a`) folded into the row and
/// column bests. Rows in increasing order, and within a row the columns: ties resolve to the
/// first row or column, as a plain scan of the whole matrix would. Plain comparisons only
/// (no NaN can arise), so the AVX2 build and the plain one give the same bests.
fn scan(
    a: &DescriptorMatrix,
    start: usize,
    b: &DescriptorMatrix,
    block: &[i32],
    bests: &mut Bests,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { avx2::scan(a, start, b, block, bests) };
            return;
        }
    }
    scan_rows(a, start, b, block, bests, update_columns)
}

/// Row `i`'s similarities folded into the column bests: a better row takes the best (the old
/// best becomes the second), else the row may take the second; ties keep the earlier row.
fn update_columns(sims: &[f32], i: u32, sim: &mut [f32], second: &mut [f32], index: &mut [u32]) {
    for j in 0..sims.len() {
        let s = sims[j];
        if s > sim[j] {
            second[j] = sim[j];
            sim[j] = s;
            index[j] = i;
        } else if s > second[j] {
            second[j] = s;
        }
    }
}

/// [`scan`] with the column update given (plain, or AVX2 from [`avx2::scan`]).
#[inline(always)]
fn scan_rows(
    a: &DescriptorMatrix,
    start: usize,
    b: &DescriptorMatrix,
    block: &[i32],
    bests: &mut Bests,
    update: impl Fn(&[f32], u32, &mut [f32], &mut [f32], &mut [u32]),
) {
    let m = b.len();
    let inv_b = &b.inv_norms[..m];
    let Bests {
        rows,
        columns,
        sims,
    } = bests;
    let (col_sim, col_second, col_index) = (
        &mut columns.sim[..m],
        &mut columns.second[..m],
        &mut columns.index[..m],
    );
    let sims = &mut sims[..m];
    for (r, line) in block.chunks_exact(m).enumerate() {
        let i = start + r;
        let inv_a = a.inv_norms[i];
        for j in 0..m {
            sims[j] = to_similarity(line[j], inv_a, inv_b[j]);
        }
        update(sims, i as u32, col_sim, col_second, col_index);
        rows[i] = best_of_row(sims);
    }
}

/// A row's largest similarity, the first column that has it, and the largest of the others
/// (a tie for the best is its own second). Eight lanes each keep their own best, first index
/// and second (lane `k` sees columns `k, k + 8, …` in order), then the lanes are combined.
#[inline(always)]
fn best_of_row(sims: &[f32]) -> Best {
    let mut best = [f32::NEG_INFINITY; 8];
    let mut second = [f32::NEG_INFINITY; 8];
    let mut index = [u32::MAX; 8];
    let mut chunks = sims.chunks_exact(8);
    let mut base = 0u32;
    for c in &mut chunks {
        for k in 0..8 {
            let s = c[k];
            let lower = if s < best[k] { s } else { best[k] };
            second[k] = if lower > second[k] { lower } else { second[k] };
            let keep = u32::from(s > best[k]).wrapping_sub(1);
            index[k] = (index[k] & keep) | ((base + k as u32) & !keep);
            best[k] = if s > best[k] { s } else { best[k] };
        }
        base += 8;
    }
    let mut out = NONE;
    for k in 0..8 {
        if best[k] > out.sim || (best[k] == out.sim && index[k] < out.index) {
            out = Best {
                index: index[k],
                sim: best[k],
                second_sim: out.sim.max(second[k]),
            };
        } else {
            out.second_sim = out.second_sim.max(best[k]);
        }
    }
    for (r, &s) in chunks.remainder().iter().enumerate() {
        if s > out.sim {
            out = Best {
                index: base + r as u32,
                sim: s,
                second_sim: out.sim,
            };
        } else if s > out.second_sim {
            out.second_sim = s;
        }
    }
    out
}

/// Match `a` to `b`; returns `(index in a, index in b)`, one-to-one, sorted by index in a.
pub fn match_descriptors(
    a: &DescriptorMatrix,
    b: &DescriptorMatrix,
    opts: &MatchOptions,
) -> Vec<(u32, u32)> {
    if a.is_empty() || b.is_empty() || a.dim() != b.dim() {
        return Vec::new();
    }
    let m = b.len();
    let mut bests = Bests::new(a.len(), m);
    let mut block = vec![0i32; BLOCK.min(a.len()) * m];
    let mut start = 0;
    while start < a.len() {
        let n = BLOCK.min(a.len() - start);
        let block = &mut block[..n * m];
        dots(a, start..start + n, b, block);
        scan(a, start, b, block, &mut bests);
        start += n;
    }
    let col_best_row = &bests.columns.index;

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
    for (i, rb) in bests.rows.iter().enumerate() {
        if !passes(rb) {
            continue;
        }
        let j = rb.index as usize;
        if opts.mutual && col_best_row[j] as usize != i {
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
pub fn match_pairs<D: std::borrow::Borrow<DescriptorMatrix> + Sync>(
    images: &[D],
    pairs: &[(usize, usize)],
    opts: &MatchOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<Vec<(u32, u32)>> {
    let done = std::sync::atomic::AtomicU64::new(0);
    pairs
        .par_iter()
        .map(|&(i, j)| {
            let m = match_descriptors(images[i].borrow(), images[j].borrow(), opts);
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
        // Several blocks of rows and a part one: the column bests must be global.
        let (a, b, truth) = scene(2, 4 * BLOCK + 300, 500, 0.02);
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

    /// The dot kernel (AVX2 where the CPU has it) against plain sums, on sizes that leave rows
    /// and columns over from its 2×4 tiles, a dimension that needs padding, the largest
    /// SIFT bytes and signed quantised floats.
    #[test]
    fn dot_kernel_equals_plain_sums() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for (na, nb, dim) in [
            (7, 13, 128),
            (2, 4, 128),
            (5, 9, 130),
            (1, 1, 3),
            (33, 6, 64),
        ] {
            let bytes = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| Descriptors {
                dim,
                data: (0..n * dim)
                    .map(|k| if k % 17 == 0 { 255 } else { rng.gen() })
                    .collect(),
            };
            let floats = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| -> Vec<f32> {
                (0..n * dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
            };
            let pairs = [
                (
                    DescriptorMatrix::from_descriptors(&bytes(&mut rng, na)),
                    DescriptorMatrix::from_descriptors(&bytes(&mut rng, nb)),
                ),
                (
                    DescriptorMatrix::from_rows(na, dim, &floats(&mut rng, na)),
                    DescriptorMatrix::from_rows(nb, dim, &floats(&mut rng, nb)),
                ),
            ];
            for (a, b) in &pairs {
                let mut out = vec![0i32; na * nb];
                dots(a, 0..na, b, &mut out);
                for i in 0..na {
                    for j in 0..nb {
                        assert_eq!(out[i * nb + j], dot_plain(a.ints(i), b.ints(j)));
                    }
                }
                // A block that starts inside `a`.
                let mut part = vec![0i32; (na - na / 2) * nb];
                dots(a, na / 2..na, b, &mut part);
                assert_eq!(part, out[(na / 2) * nb..]);
            }
        }
    }

    #[test]
    fn similarity_is_the_cosine_of_the_descriptors() {
        let d = Descriptors {
            dim: 4,
            data: vec![3, 4, 0, 0, 0, 4, 3, 0],
        };
        let m = DescriptorMatrix::from_descriptors(&d);
        assert!((m.similarity(0, &m, 1) - 16.0 / 25.0).abs() < 1e-6);
        assert!((m.similarity(0, &m, 0) - 1.0).abs() < 1e-6);
        assert_eq!(m.row(0), vec![0.6, 0.8, 0.0, 0.0]);
        let f = DescriptorMatrix::from_rows(1, 2, &[-3.0, 4.0]);
        assert!((f.row(0)[0] + 0.6).abs() < 1e-3 && (f.row(0)[1] - 0.8).abs() < 1e-3);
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
            // The similarities the matcher computes (its integer dots are exact, so the
            // test is of the scan, not of summation order).
            let s: Vec<Vec<f32>> = (0..a.len())
                .map(|i| (0..b.len()).map(|j| a.similarity(i, &b, j)).collect())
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
