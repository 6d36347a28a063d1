//! Accuracy against EM tracking (DESIGN.md §6; paper §Reconstruction Quality Verification).
//!
//! [`em`] reads the tracker's export, [`sync`] relates its clock to the video's. Here: every
//! localized frame is paired with the EM sample at its EM time (`t_video + offset`, linear
//! interpolation between the two neighbouring samples), the camera centres (CT, mm) are
//! aligned to the EM positions (tracker, mm) by Umeyama — rigid (SE3, the headline numbers)
//! and with scale (Sim3, reported too) — and the errors are measured:
//!
//! - translation: `‖T·c_i − e_i‖` per frame (evo's APE `trans_part`), RMSE and max;
//! - rotation: the angle between the sensor axis the camera predicts, `R_T R_i a`, and the
//!   measured sensor axis `u_i`. `a`, the sensor axis in camera coordinates, is one constant
//!   (the sensor-to-camera rotation, estimated: `a = normalize(Σ (R_T R_i)ᵀ u_i)`, the least
//!   squares direction). A 5-DOF sensor has no roll, so roll is excluded by construction;
//!   with the sensor along the optical axis this is the angle between the optical axes.
//!   A constant tilt between sensor and optical axis is absorbed by `a`; what remains is the
//!   frame-to-frame error.
//! - coverage: localized frames / all frames of the clip.

pub mod em;
pub mod sync;

use std::path::Path;

use nalgebra::{Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{io_err, Error, Result};
use crate::geometry::sim3::{umeyama, Sim3};
use crate::trajectory::{MissingCtPose, Trajectory};
use em::EmTrack;

/// The EM sample at a frame's EM time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmMatch {
    pub em_time_s: f64,
    pub position_mm: Vector3<f64>,
    /// Unit sensor axis in tracker coordinates.
    pub axis: Vector3<f64>,
}

/// The EM position and axis at EM time `t`: linear interpolation between the usable samples
/// just before and just after it, each at most `max_time_diff_s` away (an exact hit needs
/// no second sample). `None` otherwise (a gap in the EM track, or outside it).
pub fn em_at(track: &EmTrack, t: f64, max_time_diff_s: f64) -> Option<EmMatch> {
    let ts = &track.times_s;
    let i = ts.partition_point(|&x| x <= t);
    if i > 0 && (t - ts[i - 1]).abs() < 1e-9 {
        let p = &track.poses[i - 1];
        return Some(EmMatch {
            em_time_s: t,
            position_mm: p.position_mm,
            axis: p.axis(),
        });
    }
    if i == 0 || i >= ts.len() {
        return None;
    }
    let (t0, t1) = (ts[i - 1], ts[i]);
    if t - t0 > max_time_diff_s || t1 - t > max_time_diff_s {
        return None;
    }
    let f = (t - t0) / (t1 - t0);
    let (a, b) = (&track.poses[i - 1], &track.poses[i]);
    let axis = (a.axis() * (1.0 - f) + b.axis() * f).try_normalize(1e-12)?;
    Some(EmMatch {
        em_time_s: t,
        position_mm: a.position_mm * (1.0 - f) + b.position_mm * f,
        axis,
    })
}

/// The angle between two directions in degrees, accurate near 0 (atan2, not acos).
pub fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}

/// Summary statistics of per-frame errors (evo's APE statistics).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub n: usize,
}

impl ErrorStats {
    pub fn of(values: &[f64]) -> ErrorStats {
        let n = values.len();
        if n == 0 {
            return ErrorStats {
                rmse: 0.0,
                mean: 0.0,
                median: 0.0,
                std: 0.0,
                min: 0.0,
                max: 0.0,
                n,
            };
        }
        let nf = n as f64;
        let mean = values.iter().sum::<f64>() / nf;
        let rmse = (values.iter().map(|v| v * v).sum::<f64>() / nf).sqrt();
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / nf).sqrt();
        let mut s = values.to_vec();
        s.sort_by(f64::total_cmp);
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            (s[n / 2 - 1] + s[n / 2]) / 2.0
        };
        ErrorStats {
            rmse,
            mean,
            median,
            std,
            min: s[0],
            max: s[n - 1],
            n,
        }
    }
}

/// One alignment of the camera centres to the EM positions: `e ≈ s R c + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// 1 for SE3.
    pub scale: f64,
    /// CT → tracker rotation (w, x, y, z).
    pub rotation_wxyz: [f64; 4],
    pub translation_mm: [f64; 3],
    /// Per-frame `‖s R c_i + t − e_i‖` (mm).
    pub translation_error_mm: ErrorStats,
}

impl Alignment {
    fn new(t: &Sim3, errors: &[f64]) -> Alignment {
        let q = t.rotation.quaternion();
        Alignment {
            scale: t.scale,
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation_mm: t.translation.into(),
            translation_error_mm: ErrorStats::of(errors),
        }
    }
}

/// The constant rotation between the EM sensor and the camera (5-DOF: its axis only).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorToCamera {
    /// Estimated sensor axis in camera coordinates (x right, y down, z forward).
    pub sensor_axis_in_camera: [f64; 3],
    /// Its angle to the optical axis (degrees).
    pub angle_to_optical_axis_deg: f64,
    /// Sensor-to-camera rotation (w, x, y, z): the shortest arc from the camera's z axis to
    /// the sensor axis (its roll is unobservable).
    pub camera_from_sensor_wxyz: [f64; 4],
}

/// Errors of one frame of the clip.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameError {
    pub frame: String,
    pub t_s: f64,
    pub localized: bool,
    /// The EM time the frame was paired at, if an EM sample was there.
    pub em_time_s: Option<f64>,
    /// Camera centre (CT, mm), if localized.
    pub camera_ct_mm: Option<Vector3<f64>>,
    /// The EM position mapped into CT by the inverse SE3 alignment (mm), if matched.
    pub em_ct_mm: Option<Vector3<f64>>,
    pub translation_error_mm: Option<f64>,
    pub translation_error_sim3_mm: Option<f64>,
    pub viewing_direction_error_deg: Option<f64>,
}

/// Frame counts of a clip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameCounts {
    pub total: usize,
    pub localized: usize,
    /// Localized frames with an EM sample at their EM time: the frames the errors are over.
    pub matched_to_em: usize,
    /// Localized frames in an EM gap or outside the EM recording.
    pub localized_without_em: usize,
}

/// The accuracy of one trajectory against one EM track at one time offset.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryErrors {
    pub frames: FrameCounts,
    /// Localized / all frames.
    pub coverage: f64,
    pub se3: Alignment,
    pub sim3: Alignment,
    pub viewing_direction_error_deg: ErrorStats,
    pub sensor_to_camera: SensorToCamera,
    pub per_frame: Vec<FrameError>,
}

/// Why a trajectory cannot be evaluated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvaluationError {
    #[error(transparent)]
    MissingCtPose(#[from] MissingCtPose),
    #[error(
        "{matched} localized frame(s) have an EM sample at their EM time (video time + \
         {offset_s} s), at least 3 are needed; check query.em_time_offset_s and \
         evaluation.em_tool (EM times {em_first_s:.3}..{em_last_s:.3} s, video \
         {video_first_s:.3}..{video_last_s:.3} s)"
    )]
    TooFewMatches {
        matched: usize,
        offset_s: f64,
        em_first_s: f64,
        em_last_s: f64,
        video_first_s: f64,
        video_last_s: f64,
    },
    #[error("the localized camera centres are degenerate (all in one place): no alignment")]
    Degenerate,
}

/// Evaluate `traj` (CT poses) against `track` with `EM time = video time + offset_s`.
pub fn evaluate_trajectory(
    traj: &Trajectory,
    track: &EmTrack,
    offset_s: f64,
    max_time_diff_s: f64,
) -> std::result::Result<TrajectoryErrors, EvaluationError> {
    traj.localized_samples()?;
    // Pair every localized frame with the EM track.
    let mut pairs: Vec<(usize, Point3<f64>, UnitQuaternion<f64>, EmMatch)> = Vec::new();
    for (i, f) in traj.frames.iter().enumerate() {
        let Some(pose) = f.localization.and_then(|l| l.camera_to_ct) else {
            continue;
        };
        if let Some(m) = em_at(track, f.t_s + offset_s, max_time_diff_s) {
            pairs.push((i, pose.center(), pose.rotation(), m));
        }
    }
    let localized = traj.num_localized();
    if pairs.len() < 3 {
        let times = |v: &[f64]| {
            (
                v.first().copied().unwrap_or(0.0),
                v.last().copied().unwrap_or(0.0),
            )
        };
        let (em_first_s, em_last_s) = times(&track.times_s);
        let vt: Vec<f64> = traj.frames.iter().map(|f| f.t_s).collect();
        let (video_first_s, video_last_s) = times(&vt);
        return Err(EvaluationError::TooFewMatches {
            matched: pairs.len(),
            offset_s,
            em_first_s,
            em_last_s,
            video_first_s,
            video_last_s,
        });
    }
    let src: Vec<Point3<f64>> = pairs.iter().map(|p| p.1).collect();
    let dst: Vec<Point3<f64>> = pairs
        .iter()
        .map(|p| Point3::from(p.3.position_mm))
        .collect();
    let se3 = umeyama(&src, &dst, false).ok_or(EvaluationError::Degenerate)?;
    let sim3 = umeyama(&src, &dst, true).ok_or(EvaluationError::Degenerate)?;
    let err = |t: &Sim3| -> Vec<f64> {
        src.iter()
            .zip(&dst)
            .map(|(s, d)| (t.apply(s) - d).norm())
            .collect()
    };
    let (err_se3, err_sim3) = (err(&se3), err(&sim3));

    // Camera-to-tracker rotations, and the sensor axis in camera coordinates.
    let r_tracker: Vec<UnitQuaternion<f64>> = pairs.iter().map(|p| se3.rotation * p.2).collect();
    let sum = r_tracker
        .iter()
        .zip(&pairs)
        .fold(Vector3::zeros(), |acc, (r, p)| acc + r.inverse() * p.3.axis);
    let axis = sum.try_normalize(1e-12).unwrap_or_else(Vector3::z);
    let angles: Vec<f64> = r_tracker
        .iter()
        .zip(&pairs)
        .map(|(r, p)| angle_deg(&(r * axis), &p.3.axis))
        .collect();
    let camera_from_sensor = crate::geometry::pose::rotation_from_axis(&axis);
    let cs = camera_from_sensor.quaternion();

    let to_ct = se3.inverse();
    let mut per_frame: Vec<FrameError> = traj
        .frames
        .iter()
        .map(|f| FrameError {
            frame: f.frame.clone(),
            t_s: f.t_s,
            localized: f.localized(),
            em_time_s: None,
            camera_ct_mm: f
                .localization
                .and_then(|l| l.camera_to_ct)
                .map(|p| p.center().coords),
            em_ct_mm: None,
            translation_error_mm: None,
            translation_error_sim3_mm: None,
            viewing_direction_error_deg: None,
        })
        .collect();
    for (k, (i, _, _, m)) in pairs.iter().enumerate() {
        let row = &mut per_frame[*i];
        row.em_time_s = Some(m.em_time_s);
        row.em_ct_mm = Some(to_ct.apply(&Point3::from(m.position_mm)).coords);
        row.translation_error_mm = Some(err_se3[k]);
        row.translation_error_sim3_mm = Some(err_sim3[k]);
        row.viewing_direction_error_deg = Some(angles[k]);
    }
    Ok(TrajectoryErrors {
        frames: FrameCounts {
            total: traj.frames.len(),
            localized,
            matched_to_em: pairs.len(),
            localized_without_em: localized - pairs.len(),
        },
        coverage: traj.coverage(),
        se3: Alignment::new(&se3, &err_se3),
        sim3: Alignment::new(&sim3, &err_sim3),
        viewing_direction_error_deg: ErrorStats::of(&angles),
        sensor_to_camera: SensorToCamera {
            sensor_axis_in_camera: axis.into(),
            angle_to_optical_axis_deg: angle_deg(&axis, &Vector3::z()),
            camera_from_sensor_wxyz: [cs.w, cs.i, cs.j, cs.k],
        },
        per_frame,
    })
}

/// The columns of the per-frame error CSV.
pub const ERRORS_CSV_COLUMNS: [&str; 14] = [
    "frame",
    "t_s",
    "localized",
    "em_t_s",
    "camera_x_mm",
    "camera_y_mm",
    "camera_z_mm",
    "em_x_mm",
    "em_y_mm",
    "em_z_mm",
    "translation_error_mm",
    "translation_error_sim3_mm",
    "viewing_direction_error_deg",
    "matched",
];

/// Per-frame errors as CSV: every frame of the clip; positions in CT (mm), the EM position
/// mapped into CT by the inverse SE3 alignment; empty cells where there is no value.
pub fn write_errors_csv(path: &Path, rows: &[FrameError]) -> Result<()> {
    let mut buf = Vec::new();
    {
        let mut w = csv::Writer::from_writer(&mut buf);
        let csv_err = |e: csv::Error| Error::write(path)(e);
        w.write_record(ERRORS_CSV_COLUMNS).map_err(csv_err)?;
        let num = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
        for r in rows {
            let c = |v: Option<Vector3<f64>>, k: usize| num(v.map(|v| v[k]));
            w.write_record([
                r.frame.clone(),
                r.t_s.to_string(),
                r.localized.to_string(),
                num(r.em_time_s),
                c(r.camera_ct_mm, 0),
                c(r.camera_ct_mm, 1),
                c(r.camera_ct_mm, 2),
                c(r.em_ct_mm, 0),
                c(r.em_ct_mm, 1),
                c(r.em_ct_mm, 2),
                num(r.translation_error_mm),
                num(r.translation_error_sim3_mm),
                num(r.viewing_direction_error_deg),
                r.translation_error_mm.is_some().to_string(),
            ])
            .map_err(csv_err)?;
        }
        w.flush().map_err(io_err(path))?;
    }
    crate::atomic::write_atomic(path, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::CameraToWorld;
    use crate::trajectory::{LocalizationStage, Localized, TrajectoryFrame};
    use em::EmPose;
    use nalgebra::{Isometry3, Translation3, Unit};
    use rand::{Rng, SeedableRng};
    use std::collections::BTreeMap;

    const EM_HZ: f64 = 40.0;
    const OFFSET_S: f64 = 1.25;

    /// A camera path in CT (mm) with a varying orientation.
    fn truth(t: f64) -> (Point3<f64>, UnitQuaternion<f64>) {
        let p = Point3::new(
            10.0 * (0.5 * t).sin(),
            6.0 * (0.3 * t).cos(),
            2.0 * t + (1.3 * t).sin(),
        );
        let q = UnitQuaternion::from_euler_angles(
            0.4 * (0.7 * t).sin(),
            0.3 * t,
            0.2 + 0.5 * (0.2 * t).cos(),
        );
        (p, q)
    }

    fn tracker_from_ct() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(40.0, -25.0, -180.0),
            UnitQuaternion::from_euler_angles(0.2, 1.1, -0.6),
        )
    }

    /// The EM track of the truth path: 40 Hz in EM time, sensor along `sensor_axis_cam`,
    /// position noise of `sigma_mm` per axis.
    fn em_track(sensor_axis_cam: Vector3<f64>, sigma_mm: f64, seed: u64) -> EmTrack {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut gauss = move || {
            let u1: f64 = rng.gen_range(1e-12..1.0);
            let u2: f64 = rng.gen();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        };
        let iso = tracker_from_ct();
        let (mut times_s, mut poses) = (Vec::new(), Vec::new());
        for k in 0..(25.0 * EM_HZ) as usize {
            let s = k as f64 / EM_HZ;
            let (p, q) = truth(s - OFFSET_S);
            let axis = iso.rotation * (q * sensor_axis_cam);
            let noise = Vector3::new(gauss(), gauss(), gauss()) * sigma_mm;
            times_s.push(s);
            poses.push(EmPose {
                rotation: crate::geometry::pose::rotation_from_axis(&axis),
                position_mm: (iso * p).coords + noise,
                error: None,
            });
        }
        EmTrack {
            rows: times_s.len(),
            times_s,
            poses,
            missing_by_state: BTreeMap::new(),
            duplicate_frames: 0,
            time_source: "frame_rate".into(),
        }
    }

    /// 10 fps over 20 s; every 10th frame not localized; `rot` perturbs each frame's
    /// camera-to-CT rotation (applied in camera coordinates).
    fn trajectory(rot: impl Fn(usize) -> UnitQuaternion<f64>) -> Trajectory {
        Trajectory::new(
            (0..200)
                .map(|k| {
                    let t = k as f64 / 10.0;
                    let (p, q) = truth(t);
                    let pose = CameraToWorld::from_center_rotation(p, q * rot(k));
                    TrajectoryFrame {
                        frame: format!("{k:06}.png"),
                        t_s: t,
                        localization: (k % 10 != 9).then_some(Localized {
                            stage: LocalizationStage::Initial,
                            inliers: 100,
                            quality: Default::default(),
                            world_to_camera: pose.inverse(),
                            camera_to_ct: Some(pose),
                        }),
                    }
                })
                .collect(),
        )
    }

    #[test]
    fn a_known_rigid_offset_and_noise_give_the_noise_level() {
        let sigma = 0.3;
        let track = em_track(Vector3::z(), sigma, 11);
        let traj = trajectory(|_| UnitQuaternion::identity());
        let e = evaluate_trajectory(&traj, &track, OFFSET_S, 0.05).unwrap();
        // Per-frame error = ‖3-D Gaussian noise‖: RMSE = √3 σ.
        let expected = 3f64.sqrt() * sigma;
        let rmse = e.se3.translation_error_mm.rmse;
        println!(
            "RMSE {rmse:.4} mm, expected {expected:.4} mm; sim3 scale {}",
            e.sim3.scale
        );
        assert!(
            (rmse - expected).abs() < 0.05 * expected,
            "{rmse} vs {expected}"
        );
        assert!(e.sim3.translation_error_mm.rmse <= rmse + 1e-12);
        assert!((e.sim3.scale - 1.0).abs() < 0.01);
        // The alignment found the tracker frame.
        let q = e.se3.rotation_wxyz;
        let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        assert!(r.angle_to(&tracker_from_ct().rotation) < 0.01);
        assert_eq!(e.frames.total, 200);
        assert_eq!(e.frames.localized, 180);
        assert_eq!(e.frames.matched_to_em, 180);
        assert!((e.coverage - 0.9).abs() < 1e-12);
        // Without noise: exact.
        let e0 =
            evaluate_trajectory(&traj, &em_track(Vector3::z(), 0.0, 1), OFFSET_S, 0.05).unwrap();
        assert!(e0.se3.translation_error_mm.max < 1e-9);
        assert!(e0.viewing_direction_error_deg.max < 1e-6);
        // A wrong offset is worse than the right one.
        let wrong = evaluate_trajectory(&traj, &track, OFFSET_S + 0.5, 0.05).unwrap();
        assert!(wrong.se3.translation_error_mm.rmse > 2.0 * rmse);
        // Far off: no EM sample at any frame's EM time.
        let m = evaluate_trajectory(&traj, &track, 100.0, 0.05)
            .unwrap_err()
            .to_string();
        assert!(m.contains("em_time_offset_s"), "{m}");
    }

    #[test]
    fn pure_roll_error_gives_zero_degrees() {
        let track = em_track(Vector3::z(), 0.0, 1);
        // Each frame rolled about its optical axis by a different angle, up to ±170°.
        let traj = trajectory(|k| {
            UnitQuaternion::from_axis_angle(
                &Vector3::z_axis(),
                ((k * 37) % 341) as f64 / 341.0 * 6.0 - 3.0,
            )
        });
        let e = evaluate_trajectory(&traj, &track, OFFSET_S, 0.05).unwrap();
        let v = e.viewing_direction_error_deg;
        println!("roll only: {v:?}");
        assert!(v.rmse < 1e-6 && v.max < 1e-6, "{v:?}");
        assert!(e.sensor_to_camera.angle_to_optical_axis_deg < 1e-6);
    }

    #[test]
    fn pure_tilt_of_five_degrees_gives_five_degrees() {
        let track = em_track(Vector3::z(), 0.0, 1);
        // Each frame tilted by 5° about an axis perpendicular to the optical axis, the axis
        // turning from frame to frame (a constant tilt would be the sensor-to-camera rotation).
        let traj = trajectory(|k| {
            let phi = k as f64 * 0.7;
            let axis = Unit::new_normalize(Vector3::new(phi.cos(), phi.sin(), 0.0));
            UnitQuaternion::from_axis_angle(&axis, 5f64.to_radians())
        });
        let e = evaluate_trajectory(&traj, &track, OFFSET_S, 0.05).unwrap();
        let v = e.viewing_direction_error_deg;
        println!("tilt 5 deg: {v:?}, sensor axis {:?}", e.sensor_to_camera);
        assert!((v.rmse - 5.0).abs() < 0.05, "{v:?}");
        assert!(
            (v.min - 5.0).abs() < 0.1 && (v.max - 5.0).abs() < 0.1,
            "{v:?}"
        );
        // Translation is untouched by orientation errors.
        assert!(e.se3.translation_error_mm.max < 1e-9);
    }

    #[test]
    fn a_tilted_sensor_is_estimated_as_the_sensor_to_camera_rotation() {
        let axis_cam = (UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 4f64.to_radians())
            * Vector3::z())
        .normalize();
        let track = em_track(axis_cam, 0.0, 1);
        let traj = trajectory(|_| UnitQuaternion::identity());
        let e = evaluate_trajectory(&traj, &track, OFFSET_S, 0.05).unwrap();
        let s = e.sensor_to_camera;
        assert!((s.angle_to_optical_axis_deg - 4.0).abs() < 1e-6, "{s:?}");
        assert!(Vector3::from(s.sensor_axis_in_camera).angle(&axis_cam) < 1e-9);
        assert!(e.viewing_direction_error_deg.max < 1e-6);
    }

    #[test]
    fn em_gaps_leave_frames_unmatched_and_interpolation_is_linear() {
        let mut track = em_track(Vector3::z(), 0.0, 1);
        // Drop EM samples between 5 and 6 s of EM time.
        let keep: Vec<bool> = track
            .times_s
            .iter()
            .map(|&t| !(5.0..6.0).contains(&t))
            .collect();
        let mut k = keep.iter();
        track.poses.retain(|_| *k.next().unwrap());
        track.times_s.retain(|t| !(5.0..6.0).contains(t));
        let m = em_at(&track, 2.0125, 0.05).unwrap();
        let (a, b) = (track.poses[80].position_mm, track.poses[81].position_mm);
        assert!((m.position_mm - (a + b) / 2.0).norm() < 1e-9);
        assert!(em_at(&track, 5.5, 0.05).is_none());
        assert!(em_at(&track, -1.0, 0.05).is_none());
        let traj = trajectory(|_| UnitQuaternion::identity());
        let e = evaluate_trajectory(&traj, &track, OFFSET_S, 0.05).unwrap();
        assert!(e.frames.localized_without_em >= 9, "{:?}", e.frames);
        assert_eq!(e.frames.matched_to_em + e.frames.localized_without_em, 180);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("errors.csv");
        write_errors_csv(&p, &e.per_frame).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text.lines().count(), 201);
        assert!(text.starts_with(&ERRORS_CSV_COLUMNS.join(",")));
        assert!(text
            .lines()
            .nth(10)
            .unwrap()
            .starts_with("000009.png,0.9,false,"));
    }

    #[test]
    fn error_stats_match_numpy() {
        let s = ErrorStats::of(&[1.0, 2.0, 3.0, 4.0]);
        assert!((s.rmse - 7.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(
            (s.mean, s.median, s.min, s.max, s.n),
            (2.5, 2.5, 1.0, 4.0, 4)
        );
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-12);
    }
}
