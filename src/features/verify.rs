//! Geometric verification in Rust: the raw matches of each pair are sorted into inliers and
//! outliers by a robust epipolar geometry (`geometry::epipolar`) on undistorted, normalised
//! keypoints, and written to `two_view_geometries` as COLMAP's verification would.
//!
//! COLMAP's `matches_importer` estimates an essential matrix, a fundamental matrix and a
//! homography per pair, each with up to `max_num_trials` RANSAC trials, and keeps one inlier
//! set. The mapper and `image_registrator` read only that inlier set (`reference/colmap-3.8.md` §2), so RAUL
//! estimates one model, in parallel over pairs, with a sample seeded by the pair id: the same
//! database gives the same inliers whatever the number of threads.

use std::collections::HashMap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::colmap::camera::Camera;
use crate::colmap::database::{pair_id, CameraId, Database, ImageId, TwoViewConfig};
use crate::error::{Error, Result};
use crate::geometry::epipolar::{estimate_fundamental, nearest_essential, RansacOptions};

/// Verification settings (the config's `[matching]`).
#[derive(Debug, Clone)]
pub struct VerifyOptions {
    /// Sampson distance threshold in pixels (COLMAP `SiftMatching.max_error`).
    pub max_error_px: f64,
    /// Inliers a pair needs; fewer = rejected.
    pub min_num_inliers: usize,
    pub max_num_trials: usize,
    pub min_inlier_ratio: f64,
    pub confidence: f64,
}

/// What a verification did.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct VerifySummary {
    /// Pairs given.
    pub pairs: usize,
    /// Already verified before (left as they were).
    pub skipped: usize,
    /// Pairs with at least `min_num_inliers` inliers.
    pub verified: usize,
    pub inliers: usize,
    /// RANSAC trials over all pairs.
    pub trials: usize,
}

/// One pair's outcome: inliers (empty = rejected), F in pixels and E, both row-major, and
/// the RANSAC trials run.
type Verified = (Vec<(u32, u32)>, [f64; 9], [f64; 9], usize);

/// Normalised (undistorted, intrinsics removed) coordinates of every keypoint of an image.
fn normalised_keypoints(
    db: &Database,
    image_id: ImageId,
    camera: &Camera,
) -> Result<Vec<[f64; 2]>> {
    let Some(k) = db.read_keypoints(image_id)? else {
        return Ok(Vec::new());
    };
    let (fx, fy, cx, cy) = camera.pinhole();
    let mut out = Vec::with_capacity(k.len());
    for i in 0..k.len() {
        let (x, y) = k.xy(i);
        let (u, v) = camera
            .undistort((x as f64 - cx) / fx, (y as f64 - cy) / fy)
            .ok_or_else(|| {
                Error::input(
                    db.path(),
                    format!(
                        "camera model {} is not supported by RAUL's verification; \
                         set matching.verifier = \"colmap\"",
                        camera.model.name()
                    ),
                )
            })?;
        out.push([u, v]);
    }
    Ok(out)
}

/// Verify the raw matches of `pairs` (image ids) and write their two-view geometries.
/// Pairs that already have a geometry are left alone (as COLMAP's matchers do), pairs
/// without raw matches are an error. `progress(done, total)` is called as pairs finish.
pub fn verify_pairs(
    db: &mut Database,
    pairs: &[(ImageId, ImageId)],
    opts: &VerifyOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<VerifySummary> {
    let images = db.images()?;
    let camera_of: HashMap<ImageId, CameraId> =
        images.iter().map(|i| (i.image_id, i.camera_id)).collect();
    let mut cameras: HashMap<CameraId, Camera> = HashMap::new();
    let mut points: HashMap<ImageId, Vec<[f64; 2]>> = HashMap::new();
    let mut jobs = Vec::with_capacity(pairs.len());
    let mut summary = VerifySummary {
        pairs: pairs.len(),
        ..Default::default()
    };
    for &(a, b) in pairs {
        if db.two_view_geometry(a, b)?.is_some() {
            summary.skipped += 1;
            continue;
        }
        let m = db.read_matches(a, b)?.ok_or_else(|| {
            Error::artifact(
                db.path(),
                format!("pair {a}-{b} has no raw matches to verify"),
            )
        })?;
        for id in [a, b] {
            if points.contains_key(&id) {
                continue;
            }
            let cam_id = *camera_of.get(&id).ok_or_else(|| {
                Error::artifact(db.path(), format!("image {id} is not in the database"))
            })?;
            if let std::collections::hash_map::Entry::Vacant(e) = cameras.entry(cam_id) {
                let (c, _) = db.camera(cam_id)?.ok_or_else(|| {
                    Error::artifact(db.path(), format!("camera {cam_id} is not in the database"))
                })?;
                e.insert(c);
            }
            let p = normalised_keypoints(db, id, &cameras[&cam_id])?;
            points.insert(id, p);
        }
        jobs.push((a, b, m));
    }
    let focal = |id: ImageId| {
        let (fx, fy, _, _) = cameras[&camera_of[&id]].pinhole();
        (fx + fy) / 2.0
    };
    let db_path = db.path().to_path_buf();
    let total = jobs.len() as u64;
    let done = std::sync::atomic::AtomicU64::new(0);
    progress(0, total);
    let results: Vec<Result<Verified>> = jobs
        .par_iter()
        .map(|(a, b, m)| {
            let (pa, pb) = (&points[a], &points[b]);
            let mut x1 = Vec::with_capacity(m.len());
            let mut x2 = Vec::with_capacity(m.len());
            for &(i, j) in m {
                let (i, j) = (i as usize, j as usize);
                if i >= pa.len() || j >= pb.len() {
                    return Err(Error::artifact(
                        &db_path,
                        format!("a match of pair {a}-{b} indexes a keypoint that does not exist"),
                    ));
                }
                x1.push(pa[i]);
                x2.push(pb[j]);
            }
            let ransac = RansacOptions {
                // COLMAP's threshold in normalised units: pixels over the mean focal length.
                max_error: opts.max_error_px * 2.0 / (focal(*a) + focal(*b)),
                confidence: opts.confidence,
                max_num_trials: opts.max_num_trials,
                min_inlier_ratio: opts.min_inlier_ratio,
                ..RansacOptions::default()
            };
            let est = estimate_fundamental(&x1, &x2, &ransac, pair_id(*a, *b) as u64);
            let out = match est {
                Some(e) if e.num_inliers >= opts.min_num_inliers => {
                    let inl: Vec<(u32, u32)> = m
                        .iter()
                        .zip(&e.inliers)
                        .filter(|(_, &keep)| keep)
                        .map(|(&p, _)| p)
                        .collect();
                    // F in pixels from the normalised model (pinhole part of the cameras).
                    let ka = cameras[&camera_of[a]].pinhole();
                    let kb = cameras[&camera_of[b]].pinhole();
                    let kinv = |(fx, fy, cx, cy): (f64, f64, f64, f64)| {
                        nalgebra::Matrix3::new(
                            1.0 / fx,
                            0.0,
                            -cx / fx,
                            0.0,
                            1.0 / fy,
                            -cy / fy,
                            0.0,
                            0.0,
                            1.0,
                        )
                    };
                    let f_px = kinv(kb).transpose() * e.f * kinv(ka);
                    let ess = nearest_essential(&e.f);
                    (inl, row_major(&f_px), row_major(&ess), e.trials)
                }
                Some(e) => (Vec::new(), [0.0; 9], [0.0; 9], e.trials),
                None => (Vec::new(), [0.0; 9], [0.0; 9], 0),
            };
            progress(
                done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1,
                total,
            );
            Ok(out)
        })
        .collect();
    let mut written = Vec::with_capacity(results.len());
    for r in results {
        written.push(r?);
    }
    db.transaction(|db| {
        for ((a, b, _), (inl, f, e, trials)) in jobs.iter().zip(&written) {
            summary.trials += trials;
            if !inl.is_empty() {
                summary.verified += 1;
                summary.inliers += inl.len();
            }
            db.write_two_view_geometry(*a, *b, inl, TwoViewConfig::Calibrated, f, e)?;
        }
        Ok(())
    })?;
    Ok(summary)
}

fn row_major(m: &nalgebra::Matrix3<f64>) -> [f64; 9] {
    // nalgebra stores columns; the transpose's storage is the row-major order.
    let mut out = [0.0; 9];
    out.copy_from_slice(m.transpose().as_slice());
    out
}

/// How two verifications of the same raw matches agree (e.g. RAUL's and COLMAP's).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Agreement {
    /// Pairs with inliers in `a`, in `b`, in both.
    pub verified_a: usize,
    pub verified_b: usize,
    pub verified_both: usize,
    pub inliers_a: usize,
    pub inliers_b: usize,
    /// |a ∩ b| / |a ∪ b| of the inlier matches, over the pairs both verified.
    pub inlier_jaccard: f64,
}

/// Compare the verified pairs of two databases of the same images and raw matches.
pub fn agreement(a: &Database, b: &Database) -> Result<Agreement> {
    let load = |db: &Database| -> Result<HashMap<i64, Vec<(u32, u32)>>> {
        Ok(db
            .two_view_geometries()?
            .into_iter()
            .map(|g| (pair_id(g.image_id1, g.image_id2), g.inliers))
            .collect())
    };
    let (ga, gb) = (load(a)?, load(b)?);
    let (mut inter, mut union, mut both) = (0usize, 0usize, 0usize);
    for (k, va) in &ga {
        if let Some(vb) = gb.get(k) {
            both += 1;
            let sa: std::collections::HashSet<_> = va.iter().collect();
            let sb: std::collections::HashSet<_> = vb.iter().collect();
            inter += sa.intersection(&sb).count();
            union += sa.union(&sb).count();
        }
    }
    Ok(Agreement {
        verified_a: ga.len(),
        verified_b: gb.len(),
        verified_both: both,
        inliers_a: ga.values().map(Vec::len).sum(),
        inliers_b: gb.values().map(Vec::len).sum(),
        inlier_jaccard: if union == 0 {
            1.0
        } else {
            inter as f64 / union as f64
        },
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn row_major_reads_rows() {
        let m = nalgebra::Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0);
        assert_eq!(
            super::row_major(&m),
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
        );
    }
}
