//! Time synchronisation of a video trajectory with an EM track.
//!
//! The clocks are related by `EM time = video time + offset`; the offset comes from the config
//! (`query[i].em_time_offset_s`). It can also be estimated without any spatial alignment:
//! speed is invariant to the rigid motion between the CT and the tracker frame, so the offset
//! is the shift that maximises the Pearson correlation of the two speed profiles. Both
//! profiles are computed the same way (displacement over the same window, on a uniform grid),
//! so they smooth the motion alike.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// How the speed profiles are computed and the offset searched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyncOptions {
    /// Grid step of the video's speed profile (s).
    pub video_step_s: f64,
    /// Grid step of the EM speed profile (s), which is interpolated at shifted video times.
    pub em_step_s: f64,
    /// Speed = displacement over this window / window (s).
    pub window_s: f64,
    /// No speed across a gap between samples longer than this (s).
    pub max_gap_s: f64,
    /// Coarse search step (s), refined afterwards.
    pub search_step_s: f64,
}

impl Default for SyncOptions {
    fn default() -> Self {
        SyncOptions {
            video_step_s: 0.05,
            em_step_s: 0.01,
            window_s: 0.3,
            max_gap_s: 0.5,
            search_step_s: 0.02,
        }
    }
}

/// The offset that best aligns the speed profiles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OffsetEstimate {
    /// EM time = video time + this (s).
    pub offset_s: f64,
    /// Pearson correlation of the speed profiles at that offset.
    pub correlation: f64,
    /// Video grid points that took part.
    pub samples: usize,
    /// The searched interval of offsets (s).
    pub searched_s: [f64; 2],
}

/// Speed (units/s) on a uniform grid `t0 + k·step`; `None` where it is not defined (near the
/// ends or a gap).
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedProfile {
    pub t0: f64,
    pub step: f64,
    pub speed: Vec<Option<f64>>,
}

impl SpeedProfile {
    /// Linear interpolation between defined grid values.
    pub fn at(&self, t: f64) -> Option<f64> {
        let x = (t - self.t0) / self.step;
        if x.is_nan() || x < 0.0 {
            return None;
        }
        let k = x.floor() as usize;
        let f = x - k as f64;
        let a = (*self.speed.get(k)?)?;
        if f < 1e-12 {
            return Some(a);
        }
        let b = (*self.speed.get(k + 1)?)?;
        Some(a + (b - a) * f)
    }

    fn defined(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.speed
            .iter()
            .enumerate()
            .filter_map(|(k, v)| v.map(|v| (self.t0 + k as f64 * self.step, v)))
    }
}

/// Positions at strictly increasing times, interpolated linearly; not across gaps.
struct Path<'a> {
    t: &'a [f64],
    p: &'a [Vector3<f64>],
    /// `bad_before[i]`: intervals among the first `i` that are longer than the max gap.
    bad_before: Vec<usize>,
}

impl<'a> Path<'a> {
    fn new(t: &'a [f64], p: &'a [Vector3<f64>], max_gap_s: f64) -> Self {
        let mut bad_before = vec![0; t.len().max(1)];
        for i in 1..t.len() {
            bad_before[i] = bad_before[i - 1] + usize::from(t[i] - t[i - 1] > max_gap_s);
        }
        Path { t, p, bad_before }
    }

    /// Index of the interval `[t_i, t_{i+1}]` containing `x`.
    fn interval(&self, x: f64) -> Option<usize> {
        let n = self.t.len();
        if n < 2 || x < self.t[0] || x > self.t[n - 1] {
            return None;
        }
        Some(
            self.t
                .partition_point(|&ti| ti <= x)
                .saturating_sub(1)
                .min(n - 2),
        )
    }

    fn at(&self, x: f64, i: usize) -> Vector3<f64> {
        let (t0, t1) = (self.t[i], self.t[i + 1]);
        let f = (x - t0) / (t1 - t0);
        self.p[i] + (self.p[i + 1] - self.p[i]) * f
    }

    /// Displacement over `[a, b]` / (b − a), if no gap lies in between.
    fn speed(&self, a: f64, b: f64) -> Option<f64> {
        let (ia, ib) = (self.interval(a)?, self.interval(b)?);
        // Intervals ia..=ib all short: bad_before counts intervals ending at index ≤ i.
        if self.bad_before[ib + 1] - self.bad_before[ia] > 0 {
            return None;
        }
        Some((self.at(b, ib) - self.at(a, ia)).norm() / (b - a))
    }
}

/// The speed profile of time-stamped positions (times strictly increasing).
pub fn speed_profile(
    times_s: &[f64],
    positions: &[Vector3<f64>],
    step_s: f64,
    window_s: f64,
    max_gap_s: f64,
) -> SpeedProfile {
    let path = Path::new(times_s, positions, max_gap_s);
    let (Some(&first), Some(&last)) = (times_s.first(), times_s.last()) else {
        return SpeedProfile {
            t0: 0.0,
            step: step_s,
            speed: Vec::new(),
        };
    };
    let n = ((last - first) / step_s).floor() as usize + 1;
    let h = window_s / 2.0;
    let speed = (0..n)
        .map(|k| {
            let t = first + k as f64 * step_s;
            path.speed(t - h, t + h)
        })
        .collect();
    SpeedProfile {
        t0: first,
        step: step_s,
        speed,
    }
}

/// Pearson correlation of the video profile with the EM profile shifted by `offset_s`, and
/// the number of pairs; `None` with fewer than `min_pairs` pairs or no variance.
fn correlation_at(
    video: &[(f64, f64)],
    em: &SpeedProfile,
    offset_s: f64,
    min_pairs: usize,
) -> Option<(f64, usize)> {
    let (mut n, mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0usize, 0.0, 0.0, 0.0, 0.0, 0.0);
    for &(t, x) in video {
        if let Some(y) = em.at(t + offset_s) {
            n += 1;
            sx += x;
            sy += y;
            sxx += x * x;
            syy += y * y;
            sxy += x * y;
        }
    }
    if n < min_pairs.max(3) {
        return None;
    }
    let nf = n as f64;
    let cov = sxy - sx * sy / nf;
    let vx = sxx - sx * sx / nf;
    let vy = syy - sy * sy / nf;
    if vx <= 1e-12 || vy <= 1e-12 {
        return None;
    }
    Some((cov / (vx * vy).sqrt(), n))
}

/// Estimate `offset` (EM time = video time + offset) within `initial_s ± search_s` from the
/// speed profiles of the video positions and the EM positions (any frames: speed does not
/// depend on them). `None` if the profiles do not overlap enough anywhere in the interval
/// (at least half of the video profile must overlap) or have no variance.
pub fn estimate_offset(
    video_times_s: &[f64],
    video_positions: &[Vector3<f64>],
    em_times_s: &[f64],
    em_positions: &[Vector3<f64>],
    initial_s: f64,
    search_s: f64,
    opts: &SyncOptions,
) -> Option<OffsetEstimate> {
    let video = speed_profile(
        video_times_s,
        video_positions,
        opts.video_step_s,
        opts.window_s,
        opts.max_gap_s,
    );
    let em = speed_profile(
        em_times_s,
        em_positions,
        opts.em_step_s,
        opts.window_s,
        opts.max_gap_s,
    );
    let video: Vec<(f64, f64)> = video.defined().collect();
    let min_pairs = (video.len() / 2).max(10);
    let corr = |o: f64| correlation_at(&video, &em, o, min_pairs);
    let (lo, hi) = (initial_s - search_s, initial_s + search_s);
    let steps = ((hi - lo) / opts.search_step_s).ceil() as usize;
    let mut best: Option<(f64, f64)> = None;
    for k in 0..=steps {
        let o = (lo + k as f64 * opts.search_step_s).min(hi);
        if let Some((r, _)) = corr(o) {
            if best.is_none_or(|(_, rb)| r > rb) {
                best = Some((o, r));
            }
        }
    }
    let (coarse, _) = best?;
    // Golden-section refinement within one coarse step either side.
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let score = |o: f64| corr(o).map_or(f64::NEG_INFINITY, |(r, _)| r);
    let (mut a, mut b) = (
        (coarse - opts.search_step_s).max(lo),
        (coarse + opts.search_step_s).min(hi),
    );
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (score(c), score(d));
    for _ in 0..40 {
        if fc > fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = score(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = score(d);
        }
    }
    let mut offset = (a + b) / 2.0;
    let mut found = corr(offset);
    if let Some((r, _)) = found {
        if r < score(coarse) {
            offset = coarse;
            found = corr(coarse);
        }
    }
    let (correlation, samples) = found?;
    Some(OffsetEstimate {
        offset_s: offset,
        correlation,
        samples,
        searched_s: [lo, hi],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};

    /// A wandering path with a speed that varies over time.
    fn path(t: f64) -> Vector3<f64> {
        Vector3::new(
            8.0 * (0.7 * t).sin() + 2.0 * (2.3 * t).sin(),
            5.0 * (1.1 * t).cos() + 1.5 * (3.1 * t + 0.4).sin(),
            0.8 * t + 2.0 * (0.5 * t).sin(),
        )
    }

    #[test]
    fn speed_of_a_straight_line_and_none_across_gaps() {
        let t: Vec<f64> = (0..50)
            .map(|k| k as f64 * 0.1)
            .chain([10.0, 10.1])
            .collect();
        let p: Vec<Vector3<f64>> = t
            .iter()
            .map(|&t| Vector3::new(3.0 * t, 4.0 * t, 0.0))
            .collect();
        let s = speed_profile(&t, &p, 0.05, 0.3, 0.5);
        assert!((s.at(2.0).unwrap() - 5.0).abs() < 1e-9);
        assert!((s.at(2.025).unwrap() - 5.0).abs() < 1e-9);
        assert!(
            s.at(0.1).is_none(),
            "window reaches before the first sample"
        );
        assert!(s.at(7.0).is_none(), "inside the gap");
        assert!(s.at(4.85).is_none(), "window reaches into the gap");
    }

    #[test]
    fn recovers_a_known_offset_from_speed_profiles() {
        let offset = 2.345;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // Video: 10 fps over 20 s, some frames not localized (gaps of up to 0.3 s).
        let (mut vt, mut vp) = (Vec::new(), Vec::new());
        for k in 0..200 {
            let t = k as f64 / 10.0;
            if (k / 7) % 5 == 3 && k % 7 < 3 {
                continue;
            }
            vt.push(t);
            vp.push(path(t));
        }
        // EM: 40 Hz in its own clock and frame, 0.2 mm noise, missing bursts.
        let to_tracker = UnitQuaternion::from_euler_angles(0.3, -1.0, 2.0);
        let shift = Vector3::new(-40.0, 30.0, -200.0);
        let (mut et, mut ep) = (Vec::new(), Vec::new());
        for k in 0..(26 * 40) {
            let s = k as f64 / 40.0;
            if k % 97 < 4 {
                continue;
            }
            let noise = Vector3::new(
                rng.gen_range(-0.2..0.2),
                rng.gen_range(-0.2..0.2),
                rng.gen_range(-0.2..0.2),
            );
            et.push(s);
            ep.push(to_tracker * path(s - offset) + shift + noise);
        }
        let est = estimate_offset(&vt, &vp, &et, &ep, 0.0, 5.0, &SyncOptions::default()).unwrap();
        println!("{est:?}");
        assert!((est.offset_s - offset).abs() < 0.01, "{est:?}");
        assert!(est.correlation > 0.95, "{est:?}");
        assert_eq!(est.searched_s, [-5.0, 5.0]);
        // Searched around a wrong configured value that still brackets the truth.
        let est = estimate_offset(&vt, &vp, &et, &ep, 1.0, 2.0, &SyncOptions::default()).unwrap();
        assert!((est.offset_s - offset).abs() < 0.01, "{est:?}");
        // A constant speed has nothing to correlate.
        let line: Vec<Vector3<f64>> = vt.iter().map(|&t| Vector3::new(t, 0.0, 0.0)).collect();
        let eline: Vec<Vector3<f64>> = et
            .iter()
            .map(|&t| Rotation3::identity() * Vector3::new(t, 0.0, 0.0))
            .collect();
        assert!(
            estimate_offset(&vt, &line, &et, &eline, 0.0, 5.0, &SyncOptions::default()).is_none()
        );
    }
}
