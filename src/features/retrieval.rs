//! Classical image retrieval (no learned weights can be downloaded): a two-level vocabulary
//! tree trained by k-means on the reference descriptors, TF-IDF bag of words, an inverted
//! index, top-k by cosine score.

use std::io::Write;
use std::path::Path;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;

use crate::atomic::write_atomic_with;
use crate::error::{io_err, Error, Result};
use crate::features::matching::DescriptorMatrix;

const MAGIC: &[u8; 8] = b"RAULVOC1";

/// A two-level vocabulary tree: `branching` top centroids, each with up to `branching` leaves.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    dim: usize,
    top: Vec<Vec<f32>>,
    /// Leaves of each top centroid.
    leaves: Vec<Vec<Vec<f32>>>,
    /// Word id of the first leaf under each top centroid.
    offsets: Vec<u32>,
    num_words: u32,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct VocabularyOptions {
    pub num_words: u32,
    /// Descriptors sampled for training at most.
    pub max_training: usize,
    pub iterations: usize,
    pub seed: u64,
}

impl Default for VocabularyOptions {
    fn default() -> Self {
        VocabularyOptions {
            num_words: 1024,
            max_training: 60_000,
            iterations: 8,
            seed: 1,
        }
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn nearest(centroids: &[Vec<f32>], v: &[f32]) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, c) in centroids.iter().enumerate() {
        // Centroids are unit vectors: the largest dot product is the nearest.
        let s = dot(c, v);
        if s > best.1 {
            best = (i, s);
        }
    }
    best.0
}

/// Spherical k-means (unit centroids) with a seeded random start.
fn kmeans(points: &[&[f32]], k: usize, iterations: usize, rng: &mut impl Rng) -> Vec<Vec<f32>> {
    if points.is_empty() {
        return Vec::new();
    }
    let k = k.min(points.len()).max(1);
    let dim = points[0].len();
    let mut idx: Vec<usize> = (0..points.len()).collect();
    idx.shuffle(rng);
    let mut centroids: Vec<Vec<f32>> = idx[..k].iter().map(|&i| points[i].to_vec()).collect();
    for _ in 0..iterations {
        let assign: Vec<usize> = points.par_iter().map(|p| nearest(&centroids, p)).collect();
        let mut sums = vec![vec![0f32; dim]; k];
        let mut counts = vec![0usize; k];
        for (p, &c) in points.iter().zip(&assign) {
            counts[c] += 1;
            for (s, v) in sums[c].iter_mut().zip(p.iter()) {
                *s += v;
            }
        }
        for c in 0..k {
            if counts[c] == 0 {
                // An empty cluster restarts at a random point.
                centroids[c] = points[rng.gen_range(0..points.len())].to_vec();
                continue;
            }
            let n = sums[c].iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            centroids[c] = sums[c].iter().map(|x| x / n).collect();
        }
    }
    centroids
}

impl Vocabulary {
    /// Train on the descriptors of many images.
    pub fn train(images: &[DescriptorMatrix], opts: &VocabularyOptions) -> Result<Vocabulary> {
        let all: Vec<Vec<f32>> = images
            .iter()
            .flat_map(|m| (0..m.len()).map(move |i| m.row(i)))
            .collect();
        if all.is_empty() {
            return Err(Error::Internal(
                "no descriptors to train a vocabulary on".into(),
            ));
        }
        let dim = all[0].len();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
        let mut sample: Vec<&[f32]> = all.iter().map(|v| v.as_slice()).collect();
        if sample.len() > opts.max_training {
            sample.shuffle(&mut rng);
            sample.truncate(opts.max_training);
        }
        let branching = (f64::from(opts.num_words.max(4))).sqrt().ceil() as usize;
        let top = kmeans(&sample, branching, opts.iterations, &mut rng);
        let assign: Vec<usize> = sample.par_iter().map(|p| nearest(&top, p)).collect();
        let mut leaves = Vec::with_capacity(top.len());
        let mut offsets = Vec::with_capacity(top.len());
        let mut num_words = 0u32;
        for (c, centroid) in top.iter().enumerate() {
            let members: Vec<&[f32]> = sample
                .iter()
                .zip(&assign)
                .filter(|(_, &a)| a == c)
                .map(|(p, _)| *p)
                .collect();
            let l = if members.is_empty() {
                vec![centroid.clone()]
            } else {
                kmeans(&members, branching, opts.iterations, &mut rng)
            };
            offsets.push(num_words);
            num_words += l.len() as u32;
            leaves.push(l);
        }
        Ok(Vocabulary {
            dim,
            top,
            leaves,
            offsets,
            num_words,
        })
    }

    pub fn num_words(&self) -> u32 {
        self.num_words
    }

    pub fn word(&self, v: &[f32]) -> u32 {
        let t = nearest(&self.top, v);
        self.offsets[t] + nearest(&self.leaves[t], v) as u32
    }

    /// The visual words of every descriptor of an image, sorted.
    pub fn words(&self, d: &DescriptorMatrix) -> Vec<u32> {
        let mut w: Vec<u32> = (0..d.len()).map(|i| self.word(&d.row(i))).collect();
        w.sort_unstable();
        w
    }

    /// The visual words of many images (in parallel; the same words on any thread count).
    pub fn words_of_all(&self, images: &[DescriptorMatrix]) -> Vec<Vec<u32>> {
        images.par_iter().map(|d| self.words(d)).collect()
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic_with(path, |w| {
            w.write_all(MAGIC)?;
            w.write_all(&(self.dim as u32).to_le_bytes())?;
            w.write_all(&(self.top.len() as u32).to_le_bytes())?;
            for (c, l) in self.top.iter().zip(&self.leaves) {
                w.write_all(&(l.len() as u32).to_le_bytes())?;
                for v in std::iter::once(c).chain(l.iter()) {
                    for x in v {
                        w.write_all(&x.to_le_bytes())?;
                    }
                }
            }
            Ok(())
        })
    }

    pub fn load(path: &Path) -> Result<Vocabulary> {
        let data = std::fs::read(path).map_err(io_err(path))?;
        let bad = || Error::input(path, "not a RAUL vocabulary file (or truncated)");
        if data.len() < 16 || &data[..8] != MAGIC {
            return Err(bad());
        }
        let mut pos = 8;
        let u32_at = |pos: &mut usize| -> Result<u32> {
            let b = data.get(*pos..*pos + 4).ok_or_else(bad)?;
            *pos += 4;
            Ok(u32::from_le_bytes(b.try_into().unwrap()))
        };
        let dim = u32_at(&mut pos)? as usize;
        let ntop = u32_at(&mut pos)? as usize;
        let read_vec = |pos: &mut usize| -> Result<Vec<f32>> {
            let b = data.get(*pos..*pos + 4 * dim).ok_or_else(bad)?;
            *pos += 4 * dim;
            Ok(b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect())
        };
        let (mut top, mut leaves, mut offsets, mut num_words) =
            (Vec::new(), Vec::new(), Vec::new(), 0u32);
        for _ in 0..ntop {
            let nl = {
                let b = data.get(pos..pos + 4).ok_or_else(bad)?;
                pos += 4;
                u32::from_le_bytes(b.try_into().unwrap()) as usize
            };
            top.push(read_vec(&mut pos)?);
            let l = (0..nl)
                .map(|_| read_vec(&mut pos))
                .collect::<Result<Vec<_>>>()?;
            offsets.push(num_words);
            num_words += l.len() as u32;
            leaves.push(l);
        }
        if pos != data.len() || top.is_empty() {
            return Err(bad());
        }
        Ok(Vocabulary {
            dim,
            top,
            leaves,
            offsets,
            num_words,
        })
    }
}

/// TF-IDF bags of words of a set of database images, with an inverted index.
#[derive(Debug, Clone)]
pub struct Index {
    idf: Vec<f32>,
    /// word -> (image, weight)
    postings: Vec<Vec<(u32, f32)>>,
    num_images: usize,
}

/// Sparse L2-normalised TF-IDF vector from sorted words.
fn tfidf(words: &[u32], idf: &[f32]) -> Vec<(u32, f32)> {
    let mut v: Vec<(u32, f32)> = Vec::new();
    for &w in words {
        match v.last_mut() {
            Some((lw, c)) if *lw == w => *c += 1.0,
            _ => v.push((w, 1.0)),
        }
    }
    for (w, c) in v.iter_mut() {
        *c *= idf.get(*w as usize).copied().unwrap_or(0.0);
    }
    let n = v.iter().map(|(_, c)| c * c).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|(_, c)| *c /= n);
    }
    v
}

impl Index {
    /// Index images given by their (sorted) words.
    pub fn build(num_words: u32, images: &[Vec<u32>]) -> Index {
        let mut df = vec![0u32; num_words as usize];
        for words in images {
            let mut last = u32::MAX;
            for &w in words {
                if w != last {
                    df[w as usize] += 1;
                    last = w;
                }
            }
        }
        let n = images.len().max(1) as f32;
        let idf: Vec<f32> = df
            .iter()
            .map(|&d| if d == 0 { 0.0 } else { (n / d as f32).ln() })
            .collect();
        let mut postings = vec![Vec::new(); num_words as usize];
        for (i, words) in images.iter().enumerate() {
            for (w, x) in tfidf(words, &idf) {
                postings[w as usize].push((i as u32, x));
            }
        }
        Index {
            idf,
            postings,
            num_images: images.len(),
        }
    }

    /// Cosine scores of a query (sorted words) against every indexed image.
    pub fn scores(&self, words: &[u32]) -> Vec<f32> {
        let mut s = vec![0f32; self.num_images];
        for (w, x) in tfidf(words, &self.idf) {
            for &(i, y) in &self.postings[w as usize] {
                s[i as usize] += x * y;
            }
        }
        s
    }

    /// The `k` best images (index, score), best first, skipping those `exclude` rejects.
    pub fn top_k(
        &self,
        words: &[u32],
        k: usize,
        exclude: impl Fn(usize) -> bool,
    ) -> Vec<(usize, f32)> {
        let mut s: Vec<(usize, f32)> = self
            .scores(words)
            .into_iter()
            .enumerate()
            .filter(|(i, sc)| *sc > 0.0 && !exclude(*i))
            .collect();
        s.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        s.truncate(k);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Images are noisy views of "places"; images of one place share descriptors.
    fn images(seed: u64) -> (Vec<DescriptorMatrix>, Vec<usize>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dim = 16;
        let places: Vec<Vec<Vec<f32>>> = (0..6)
            .map(|_| {
                (0..80)
                    .map(|_| (0..dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect())
                    .collect()
            })
            .collect();
        let mut out = Vec::new();
        let mut labels = Vec::new();
        for (p, descs) in places.iter().enumerate() {
            for _ in 0..4 {
                let mut rows: Vec<f32> = Vec::new();
                for d in descs {
                    if rng.gen_bool(0.7) {
                        rows.extend(d.iter().map(|x| x + rng.gen_range(-0.05f32..0.05)));
                    }
                }
                out.push(DescriptorMatrix::from_rows(rows.len() / dim, dim, &rows));
                labels.push(p);
            }
        }
        (out, labels)
    }

    #[test]
    fn retrieves_images_of_the_same_place() {
        let (imgs, labels) = images(4);
        let voc = Vocabulary::train(
            &imgs,
            &VocabularyOptions {
                num_words: 256,
                ..Default::default()
            },
        )
        .unwrap();
        let words: Vec<Vec<u32>> = imgs.iter().map(|d| voc.words(d)).collect();
        let index = Index::build(voc.num_words(), &words);
        let mut hits = 0;
        for (i, w) in words.iter().enumerate() {
            let top = index.top_k(w, 3, |j| j == i);
            hits += top.iter().filter(|(j, _)| labels[*j] == labels[i]).count();
        }
        let share = hits as f64 / (3 * words.len()) as f64;
        println!("retrieval: {share:.3} of top-3 from the same place");
        assert!(share > 0.9, "{share}");
    }

    #[test]
    fn vocabulary_save_load_round_trip() {
        let (imgs, _) = images(5);
        let voc = Vocabulary::train(
            &imgs,
            &VocabularyOptions {
                num_words: 64,
                ..Default::default()
            },
        )
        .unwrap();
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("v.bin");
        voc.save(&p).unwrap();
        assert_eq!(Vocabulary::load(&p).unwrap(), voc);
        std::fs::write(&p, b"RAULVOC1garbage").unwrap();
        assert_eq!(Vocabulary::load(&p).unwrap_err().exit_code(), 2);
    }
}
