//! Reading the ground truth a synthetic phantom wrote (`truth/`): the pose of every frame as a
//! trajectory the metrics can consume, and the truth pose at any video time.

use std::path::Path;

use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};

use crate::error::{io_err, Error, Result};
use crate::geometry::pose::CameraToWorld;
use crate::trajectory::{LocalizationStage, Localized, Trajectory, TrajectoryFrame};

/// The header of `truth/<video>_poses.csv`.
pub const POSES_HEADER: &str = "frame,t_s,tx,ty,tz,qw,qx,qy,qz";

/// One row of `truth/<video>_poses.csv`: camera-to-CT pose at video time `t_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthPose {
    pub frame: usize,
    pub t_s: f64,
    pub position: Point3<f64>,
    pub rotation: UnitQuaternion<f64>,
}

/// Read `truth/<video>_poses.csv`. A malformed file is an input error naming the file, the
/// line and the field.
pub fn read_poses(path: &Path) -> Result<Vec<TruthPose>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut lines = text.lines();
    match lines.next() {
        Some(h) if h.trim() == POSES_HEADER => {}
        other => {
            return Err(Error::input(
                path,
                format!(
                    "line 1: expected the header \"{POSES_HEADER}\", found \"{}\"",
                    other.unwrap_or("")
                ),
            ))
        }
    }
    let names: Vec<&str> = POSES_HEADER.split(',').collect();
    let mut out: Vec<TruthPose> = Vec::new();
    for (i, line) in lines.enumerate() {
        let line_no = i + 2;
        if line.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != names.len() {
            return Err(Error::input(
                path,
                format!(
                    "line {line_no}: expected {} fields, found {}",
                    names.len(),
                    cells.len()
                ),
            ));
        }
        let mut v = [0.0f64; 9];
        for (k, c) in cells.iter().enumerate() {
            v[k] = c
                .trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    Error::input(
                        path,
                        format!(
                            "line {line_no}: field {}: expected a finite number, found \"{c}\"",
                            names[k]
                        ),
                    )
                })?;
        }
        let q = Quaternion::new(v[5], v[6], v[7], v[8]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(Error::input(
                path,
                format!(
                    "line {line_no}: fields qw,qx,qy,qz: not a unit quaternion (norm {})",
                    q.norm()
                ),
            ));
        }
        if let Some(last) = out.last() {
            if v[1] <= last.t_s {
                return Err(Error::input(
                    path,
                    format!("line {line_no}: field t_s: {} does not increase", v[1]),
                ));
            }
        }
        out.push(TruthPose {
            frame: v[0] as usize,
            t_s: v[1],
            position: Point3::new(v[2], v[3], v[4]),
            rotation: UnitQuaternion::from_quaternion(q),
        });
    }
    if out.len() < 2 {
        return Err(Error::input(path, "fewer than two poses"));
    }
    Ok(out)
}

fn localized(position: Point3<f64>, rotation: UnitQuaternion<f64>) -> Localized {
    let camera_to_ct = CameraToWorld::from_center_rotation(position, rotation);
    Localized {
        stage: LocalizationStage::Initial,
        inliers: 0,
        quality: Default::default(),
        world_to_camera: camera_to_ct.inverse(),
        camera_to_ct: Some(camera_to_ct),
    }
}

/// The truth poses as a trajectory with every frame localized in the CT frame (the model
/// frame is the CT frame).
pub fn trajectory(poses: &[TruthPose]) -> Trajectory {
    Trajectory::new(
        poses
            .iter()
            .map(|p| TrajectoryFrame {
                frame: format!("{:06}.png", p.frame),
                t_s: p.t_s,
                localization: Some(localized(p.position, p.rotation)),
            })
            .collect(),
    )
}

/// The truth pose at video time `t_s`, interpolated between the two nearest rows (linear in
/// position, slerp in rotation); `None` outside the truth's time span (more than 1 µs).
pub fn pose_at(poses: &[TruthPose], t_s: f64) -> Option<(Point3<f64>, UnitQuaternion<f64>)> {
    let (first, last) = (poses.first()?, poses.last()?);
    if t_s < first.t_s - 1e-6 || t_s > last.t_s + 1e-6 {
        return None;
    }
    let i = poses
        .partition_point(|p| p.t_s <= t_s)
        .clamp(1, poses.len() - 1);
    let (a, b) = (&poses[i - 1], &poses[i]);
    let f = ((t_s - a.t_s) / (b.t_s - a.t_s)).clamp(0.0, 1.0);
    let p: Vector3<f64> = a.position.coords + (b.position.coords - a.position.coords) * f;
    let q = a
        .rotation
        .try_slerp(&b.rotation, f, 1e-12)
        .unwrap_or(a.rotation);
    Some((Point3::from(p), q))
}

/// The truth of the frames of `frames` (their times; every frame, localized or not), as a
/// fully localized trajectory with the same frame names. `None` if a frame lies outside the
/// truth's time span.
pub fn trajectory_at_frames(poses: &[TruthPose], frames: &Trajectory) -> Option<Trajectory> {
    let out: Option<Vec<TrajectoryFrame>> = frames
        .frames
        .iter()
        .map(|f| {
            let (p, q) = pose_at(poses, f.t_s)?;
            Some(TrajectoryFrame {
                frame: f.frame.clone(),
                t_s: f.t_s,
                localization: Some(localized(p, q)),
            })
        })
        .collect();
    out.map(Trajectory::new)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> std::path::PathBuf {
        let p = dir.join("p01_poses.csv");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn poses_are_read_and_interpolated() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "frame,t_s,tx,ty,tz,qw,qx,qy,qz\n0,0.0,0,0,0,1,0,0,0\n1,0.1,1,2,3,1,0,0,0\n",
        );
        let poses = read_poses(&p).unwrap();
        assert_eq!(poses.len(), 2);
        let (x, _) = pose_at(&poses, 0.05).unwrap();
        assert!((x - Point3::new(0.5, 1.0, 1.5)).norm() < 1e-12);
        assert!(pose_at(&poses, 0.2).is_none());
        let t = trajectory(&poses);
        assert_eq!(t.frames[1].frame, "000001.png");
        let s = t.localized_samples().unwrap();
        assert!((s[1].position - Point3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn a_bad_field_is_named() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "frame,t_s,tx,ty,tz,qw,qx,qy,qz\n0,0.0,0,0,0,1,0,0,0\n1,0.1,x,2,3,1,0,0,0\n",
        );
        let e = read_poses(&p).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        let m = e.to_string();
        assert!(
            m.contains("p01_poses.csv") && m.contains("line 3") && m.contains("tx"),
            "{m}"
        );
        let p = write(d.path(), "frame,t\n");
        assert!(read_poses(&p).unwrap_err().to_string().contains("header"));
    }
}
