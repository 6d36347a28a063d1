//! Micro-benchmarks of RAUL's hot paths on seeded synthetic inputs (`scripts/bench --micro`,
//! i.e. `cargo bench --bench hot_paths`): descriptor matching of one image pair, visual-word
//! assignment and retrieval over a reference, and the epipolar LO-RANSAC of one pair. Sizes
//! are those of a bench query frame: ~330 keypoints (queries, `first_octave = 0`) against
//! ~1000 (the reference, `first_octave = -1`), 128-dimensional SIFT, 381 reference frames.
//! A change to a hot path is measured here before it lands: criterion prints the change
//! against the previous run of the same benchmark.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use raul::colmap::database::Descriptors;
use raul::features::matching::{match_descriptors, DescriptorMatrix, MatchOptions};
use raul::features::retrieval::{Index, Vocabulary, VocabularyOptions};
use raul::geometry::epipolar::{estimate_fundamental, RansacOptions};

/// SIFT-like descriptors: `n` rows of 128 bytes, the first `shared` of `b` noisy copies of
/// rows of `a` (so the matcher has true matches to find), the rest independent.
fn descriptor_pair(seed: u64, na: usize, nb: usize, shared: usize) -> (Descriptors, Descriptors) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dim = 128;
    let row = |rng: &mut ChaCha8Rng| -> Vec<u8> {
        (0..dim)
            .map(|_| (rng.gen::<f32>().powi(3) * 160.0) as u8)
            .collect()
    };
    let a: Vec<Vec<u8>> = (0..na).map(|_| row(&mut rng)).collect();
    let mut b: Vec<Vec<u8>> = a
        .iter()
        .take(shared.min(nb))
        .map(|r| {
            r.iter()
                .map(|&v| (v as i32 + rng.gen_range(-6..=6)).clamp(0, 255) as u8)
                .collect()
        })
        .collect();
    while b.len() < nb {
        b.push(row(&mut rng));
    }
    let flat = |v: Vec<Vec<u8>>| Descriptors {
        dim,
        data: v.concat(),
    };
    (flat(a), flat(b))
}

fn bench_matching(c: &mut Criterion) {
    let mut g = c.benchmark_group("match_descriptors");
    for &(na, nb) in &[(330, 330), (330, 1000), (1000, 1000)] {
        let (a, b) = descriptor_pair(1, na, nb, na.min(nb) / 3);
        let (a, b) = (
            DescriptorMatrix::from_descriptors(&a),
            DescriptorMatrix::from_descriptors(&b),
        );
        let opts = MatchOptions::default();
        g.bench_with_input(
            BenchmarkId::from_parameter(format!("{na}x{nb}")),
            &(a, b),
            |bench, (a, b)| bench.iter(|| match_descriptors(black_box(a), black_box(b), &opts)),
        );
    }
    g.finish();
}

fn bench_retrieval(c: &mut Criterion) {
    let images: Vec<DescriptorMatrix> = (0..381)
        .map(|i| DescriptorMatrix::from_descriptors(&descriptor_pair(100 + i, 300, 1, 0).0))
        .collect();
    let vocabulary = Vocabulary::train(
        &images,
        &VocabularyOptions {
            num_words: 1024,
            max_training: 20_000,
            iterations: 4,
            seed: 1,
        },
    )
    .expect("vocabulary");
    let words: Vec<Vec<u32>> = images.iter().map(|d| vocabulary.words(d)).collect();
    let index = Index::build(vocabulary.num_words(), &words);
    let query = &images[7];
    c.bench_function("vocabulary_words_330", |b| {
        b.iter(|| vocabulary.words(black_box(query)))
    });
    c.bench_function("index_top_10_of_381", |b| {
        b.iter(|| index.top_k(black_box(&words[7]), 10, |_| false))
    });
}

/// Correspondences of two calibrated views of random points, `outliers` of them replaced.
fn two_views(seed: u64, n: usize, outliers: f64) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = Rotation3::from_euler_angles(0.05, -0.1, 0.08);
    let t = Vector3::new(0.3, 0.05, -0.1);
    let (mut x1, mut x2) = (Vec::with_capacity(n), Vec::with_capacity(n));
    while x1.len() < n {
        let p = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(3.0..6.0),
        );
        let q = r * p + t;
        if q.z <= 0.1 {
            continue;
        }
        let noise = |rng: &mut ChaCha8Rng| rng.gen_range(-0.5..0.5) / 300.0;
        x1.push([p.x / p.z + noise(&mut rng), p.y / p.z + noise(&mut rng)]);
        if rng.gen::<f64>() < outliers {
            x2.push([rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5)]);
        } else {
            x2.push([q.x / q.z + noise(&mut rng), q.y / q.z + noise(&mut rng)]);
        }
    }
    (x1, x2)
}

fn bench_ransac(c: &mut Criterion) {
    let mut g = c.benchmark_group("estimate_fundamental");
    for &(n, out) in &[(100, 0.3), (300, 0.5)] {
        let (x1, x2) = two_views(3, n, out);
        let opts = RansacOptions::default();
        g.bench_with_input(
            BenchmarkId::from_parameter(format!("{n}_{:.0}pct_outliers", out * 100.0)),
            &(x1, x2),
            |b, (x1, x2)| b.iter(|| estimate_fundamental(black_box(x1), black_box(x2), &opts, 7)),
        );
    }
    g.finish();
}

criterion_group!(benches, bench_matching, bench_retrieval, bench_ransac);
criterion_main!(benches);
