//! The trajectory of one video: per frame its timestamp, whether it was localized, by which
//! stage, with how many inliers, its pose in the frame of the model that localized it (COLMAP's
//! world-to-camera) and, once the reference is registered to the CT (`raul register`), its
//! camera-to-CT pose in mm. Written as `trajectory.csv` (every frame) and TUM
//! (`timestamp tx ty tz qx qy qz qw`, localized frames only, camera-to-world, as `evo_ape`
//! reads it). Also the resampling helpers the metrics use.
//!
//! The model-frame pose is the source of truth; the CT columns are derived from it with
//! `registration/model_to_ct.json` ([`Trajectory::with_model_to_ct`]), and `raul register`
//! rewrites them in every trajectory of the reference's frame it finds.

use std::cmp::Ordering;
use std::io::Write;
use std::path::Path;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic_with;
use crate::error::{io_err, Error, Result};
use crate::geometry::pose::{CameraToWorld, WorldToCamera};
use crate::geometry::sim3::Sim3;

/// Which stage gave a frame its pose (DESIGN.md §1; the paper's Table I ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LocalizationStage {
    /// A query frame registered in the first round from its own matches to reference frames.
    Initial,
    /// A query frame registered with keypoints of a 180°-rotated copy among its inliers. The
    /// copy is also a second feature detection (SIFT is not exactly rotation-invariant), so a
    /// frame can take this route without any roll of the scope: it means "the rotated copy
    /// contributed", not "the scope was upside down".
    RotationRefined,
    /// A query frame registered in a later round, through points triangulated from other
    /// query frames.
    Indirect,
    /// A query frame the mapper placed when it continued from the registered frames (the
    /// `extend` strategy): through the query's own links, triangulating as it goes.
    Mapped,
    /// A frame of the reference reconstruction itself.
    Reference,
    /// Plain SfM on the query video alone (the paper's baseline), in that model's own frame.
    Baseline,
}

impl LocalizationStage {
    pub const ALL: [LocalizationStage; 6] = [
        LocalizationStage::Initial,
        LocalizationStage::RotationRefined,
        LocalizationStage::Indirect,
        LocalizationStage::Mapped,
        LocalizationStage::Reference,
        LocalizationStage::Baseline,
    ];

    /// The name used in `trajectory.csv`.
    pub fn as_str(self) -> &'static str {
        match self {
            LocalizationStage::Initial => "initial",
            LocalizationStage::RotationRefined => "rotation_refined",
            LocalizationStage::Indirect => "indirect",
            LocalizationStage::Mapped => "mapped",
            LocalizationStage::Reference => "reference",
            LocalizationStage::Baseline => "baseline",
        }
    }

    pub fn parse(s: &str) -> Option<LocalizationStage> {
        Self::ALL.into_iter().find(|st| st.as_str() == s)
    }

    /// Placed from its own matches to reference frames (directly or through a rotated copy),
    /// as opposed to through other query frames.
    pub fn is_reference_anchored(self) -> bool {
        matches!(
            self,
            LocalizationStage::Initial | LocalizationStage::RotationRefined
        )
    }
}

/// How sure a localized frame's pose is, beyond its inlier count.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Quality {
    /// Mean reprojection error of the frame's inliers in the final model (pixels).
    pub reprojection_error_px: Option<f64>,
    /// Time to the nearest frame of the same video placed directly against the reference
    /// (0 for such a frame): how far the query's own links had to carry the pose.
    pub anchor_gap_s: Option<f64>,
}

/// A localized frame's pose and where it came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Localized {
    pub stage: LocalizationStage,
    /// 2-D points of the frame with a 3-D point in the final model.
    pub inliers: usize,
    #[serde(default)]
    pub quality: Quality,
    /// Pose in the frame of the model that localized the frame, as COLMAP has it.
    pub world_to_camera: WorldToCamera,
    /// Camera-to-CT pose (translation = camera centre in mm), once the model is registered.
    pub camera_to_ct: Option<CameraToWorld>,
}

impl Localized {
    /// Camera-to-model pose (translation = camera centre in model units).
    pub fn camera_to_model(&self) -> CameraToWorld {
        self.world_to_camera.inverse()
    }
}

/// One frame of a video.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryFrame {
    /// Frame file name, e.g. `000042.png`.
    pub frame: String,
    /// Presentation time in seconds from the start of the video.
    pub t_s: f64,
    /// `None`: not localized (a gap in the trajectory).
    pub localization: Option<Localized>,
}

impl TrajectoryFrame {
    pub fn localized(&self) -> bool {
        self.localization.is_some()
    }
}

/// A localized pose at a time (what the metrics consume).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    pub t_s: f64,
    pub position: Point3<f64>,
    pub rotation: UnitQuaternion<f64>,
}

/// Localized frames without a CT pose: the model is not registered to the CT (yet).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{count} localized frame(s) have no CT pose (the first: {first_frame}); the reference is \
     not registered to the CT: run `raul register CONFIG` (it fills the CT columns of existing \
     trajectories)"
)]
pub struct MissingCtPose {
    pub count: usize,
    pub first_frame: String,
}

/// Every frame of a video in time order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub frames: Vec<TrajectoryFrame>,
}

/// The columns of `trajectory.csv`, in order: `qw..tz` COLMAP's world-to-camera pose in the
/// model frame, `cx..cz` the camera centre and `rqw..rqz` the camera-to-world rotation in the
/// model frame (both derived from it, for people and plots), `ct_*` the camera-to-CT pose
/// (centre in mm and rotation), empty until the model is registered.
pub const CSV_COLUMNS: [&str; 28] = [
    "frame",
    "t_s",
    "localized",
    "stage",
    "inliers",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx",
    "ty",
    "tz",
    "cx",
    "cy",
    "cz",
    "rqw",
    "rqx",
    "rqy",
    "rqz",
    "ct_x_mm",
    "ct_y_mm",
    "ct_z_mm",
    "ct_qw",
    "ct_qx",
    "ct_qy",
    "ct_qz",
    "reprojection_error_px",
    "anchor_gap_s",
];

/// The columns before the quality columns: `trajectory.csv` as written before them, still read.
const LEGACY_COLUMNS: usize = 26;

/// Index of the first pose column in [`CSV_COLUMNS`].
const POSE_COLUMN: usize = 5;

/// One row of `trajectory.csv` as read: the pose columns `qw..ct_qz` in column order.
struct CsvRow {
    frame: String,
    t_s: f64,
    localized: bool,
    stage: Option<String>,
    inliers: Option<u64>,
    pose: [Option<f64>; 21],
    quality: Quality,
}

/// The pose columns of a localized frame, in [`CSV_COLUMNS`] order.
fn pose_columns(l: &Localized) -> [Option<f64>; 21] {
    let q = l.world_to_camera.0.rotation.into_inner();
    let t = l.world_to_camera.0.translation.vector;
    let c2w = l.camera_to_model();
    let (c, r) = (c2w.center(), c2w.rotation().into_inner());
    let mut v = [None; 21];
    let model = [
        q.w, q.i, q.j, q.k, t.x, t.y, t.z, c.x, c.y, c.z, r.w, r.i, r.j, r.k,
    ];
    for (slot, x) in v.iter_mut().zip(model) {
        *slot = Some(x);
    }
    if let Some(p) = l.camera_to_ct {
        let (c, q) = (p.center(), p.rotation().into_inner());
        for (slot, x) in v[14..].iter_mut().zip([c.x, c.y, c.z, q.w, q.i, q.j, q.k]) {
            *slot = Some(x);
        }
    }
    v
}

/// A cell: empty is `None`.
fn cell<T: std::str::FromStr>(
    record: &csv::StringRecord,
    k: usize,
) -> std::result::Result<Option<T>, String>
where
    T::Err: std::fmt::Display,
{
    match record.get(k).map(str::trim) {
        None | Some("") => Ok(None),
        Some(s) => s
            .parse()
            .map(Some)
            .map_err(|e| format!("column {}: \"{s}\": {e}", CSV_COLUMNS[k])),
    }
}

fn parse_row(record: &csv::StringRecord, columns: usize) -> std::result::Result<CsvRow, String> {
    if record.len() != columns {
        return Err(format!("{} columns, expected {columns}", record.len()));
    }
    let frame = record[0].to_string();
    if frame.is_empty() {
        return Err("column frame: empty".into());
    }
    let t_s = cell::<f64>(record, 1)?.ok_or("column t_s: empty")?;
    let localized = match &record[2] {
        "true" => true,
        "false" => false,
        other => {
            return Err(format!(
                "column localized: \"{other}\", expected true or false"
            ))
        }
    };
    let mut pose = [None; 21];
    for (k, slot) in pose.iter_mut().enumerate() {
        *slot = cell::<f64>(record, POSE_COLUMN + k)?;
    }
    Ok(CsvRow {
        frame,
        t_s,
        localized,
        stage: cell::<String>(record, 3)?,
        inliers: cell::<u64>(record, 4)?,
        pose,
        quality: Quality {
            reprojection_error_px: cell::<f64>(record, LEGACY_COLUMNS)?,
            anchor_gap_s: cell::<f64>(record, LEGACY_COLUMNS + 1)?,
        },
    })
}

/// A quaternion from `(w, x, y, z)` columns, refused unless its norm is about 1.
fn quaternion_columns(v: &[f64], names: &str) -> std::result::Result<UnitQuaternion<f64>, String> {
    let q = Quaternion::new(v[0], v[1], v[2], v[3]);
    let n = q.norm();
    if !(0.5..=2.0).contains(&n) {
        return Err(format!("quaternion ({names}) has norm {n}, expected 1"));
    }
    Ok(unit_quaternion(q))
}

impl Trajectory {
    pub fn new(frames: Vec<TrajectoryFrame>) -> Trajectory {
        Trajectory { frames }
    }

    pub fn num_localized(&self) -> usize {
        self.frames.iter().filter(|f| f.localized()).count()
    }

    /// Localized frames / all frames (0 for an empty trajectory).
    pub fn coverage(&self) -> f64 {
        if self.frames.is_empty() {
            0.0
        } else {
            self.num_localized() as f64 / self.frames.len() as f64
        }
    }

    /// Whether every localized frame has a CT pose (true for a trajectory with none).
    pub fn has_ct_poses(&self) -> bool {
        self.frames
            .iter()
            .filter_map(|f| f.localization.as_ref())
            .all(|l| l.camera_to_ct.is_some())
    }

    /// The localized frames as time-stamped poses in the CT frame (mm), in frame order: what
    /// the metrics consume. An error if a localized frame has no CT pose.
    pub fn localized_samples(&self) -> std::result::Result<Vec<PoseSample>, MissingCtPose> {
        let missing: Vec<&TrajectoryFrame> = self
            .frames
            .iter()
            .filter(|f| f.localization.is_some_and(|l| l.camera_to_ct.is_none()))
            .collect();
        if let Some(first) = missing.first() {
            return Err(MissingCtPose {
                count: missing.len(),
                first_frame: first.frame.clone(),
            });
        }
        Ok(self
            .frames
            .iter()
            .filter_map(|f| {
                let p = f.localization?.camera_to_ct?;
                Some(PoseSample {
                    t_s: f.t_s,
                    position: p.center(),
                    rotation: p.rotation(),
                })
            })
            .collect())
    }

    /// The localized frames as time-stamped camera-to-model poses (model units).
    pub fn model_samples(&self) -> Vec<PoseSample> {
        self.frames
            .iter()
            .filter_map(|f| {
                let p = f.localization?.camera_to_model();
                Some(PoseSample {
                    t_s: f.t_s,
                    position: p.center(),
                    rotation: p.rotation(),
                })
            })
            .collect()
    }

    /// The median spacing of consecutive frames (localized or not): the video's frame interval.
    pub fn frame_interval_s(&self) -> Option<f64> {
        let mut d: Vec<f64> = self
            .frames
            .windows(2)
            .map(|w| w[1].t_s - w[0].t_s)
            .filter(|d| *d > 0.0)
            .collect();
        if d.is_empty() {
            return None;
        }
        d.sort_by(f64::total_cmp);
        Some(d[d.len() / 2])
    }

    /// The same trajectory with the CT poses recomputed from the model-frame poses by
    /// `model_to_ct` (the registration of the model the poses are in), or cleared with `None`.
    pub fn with_model_to_ct(&self, model_to_ct: Option<&Sim3>) -> Trajectory {
        Trajectory {
            frames: self
                .frames
                .iter()
                .map(|f| TrajectoryFrame {
                    localization: f.localization.map(|l| Localized {
                        camera_to_ct: model_to_ct.map(|s| s.apply_pose(&l.camera_to_model())),
                        ..l
                    }),
                    ..f.clone()
                })
                .collect(),
        }
    }

    /// `trajectory.csv`: one row per frame; stage, inliers and pose columns empty when not
    /// localized, CT columns empty without a CT pose. Numbers are written in the shortest form
    /// that reads back to the same `f64`.
    pub fn write_csv(&self, path: &Path) -> Result<()> {
        let mut buf = Vec::new();
        {
            let mut w = csv::Writer::from_writer(&mut buf);
            let csv_err = |e: csv::Error| Error::write(path)(e);
            w.write_record(CSV_COLUMNS).map_err(csv_err)?;
            let num = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
            for f in &self.frames {
                let mut record = vec![
                    f.frame.clone(),
                    f.t_s.to_string(),
                    f.localized().to_string(),
                ];
                match &f.localization {
                    Some(l) => {
                        record.push(l.stage.as_str().to_string());
                        record.push(l.inliers.to_string());
                        record.extend(pose_columns(l).into_iter().map(num));
                        record.push(num(l.quality.reprojection_error_px));
                        record.push(num(l.quality.anchor_gap_s));
                    }
                    None => record.extend(std::iter::repeat_n(String::new(), 25)),
                }
                w.write_record(&record).map_err(csv_err)?;
            }
            w.flush().map_err(io_err(path))?;
        }
        crate::atomic::write_atomic(path, &buf)
    }

    /// Read `trajectory.csv`; any malformed row is an [`Error::Input`] with its line number
    /// and column.
    pub fn read_csv(path: &Path) -> Result<Trajectory> {
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        let bad = |line: u64, m: String| Error::input(path, format!("line {line}: {m}"));
        let mut r = csv::ReaderBuilder::new()
            .flexible(true)
            .from_reader(bytes.as_slice());
        let headers = r
            .headers()
            .map_err(|e| Error::input(path, format!("not a trajectory CSV: {e}")))?
            .clone();
        let columns = headers.len();
        if headers.iter().ne(CSV_COLUMNS)
            && headers
                .iter()
                .ne(CSV_COLUMNS[..LEGACY_COLUMNS].iter().copied())
        {
            return Err(Error::input(
                path,
                format!(
                    "expected the columns {}, found {}",
                    CSV_COLUMNS.join(","),
                    headers.iter().collect::<Vec<_>>().join(",")
                ),
            ));
        }
        let mut frames = Vec::new();
        for (i, record) in r.records().enumerate() {
            let line = i as u64 + 2;
            let record = record.map_err(|e| {
                let line = e.position().map_or(line, |p| p.line());
                bad(line, e.to_string())
            })?;
            let line = record.position().map_or(line, |p| p.line());
            let row = parse_row(&record, columns).map_err(|m| bad(line, m))?;
            if !row.t_s.is_finite() {
                return Err(bad(line, format!("t_s must be finite, found {}", row.t_s)));
            }
            if let Some(prev) = frames.last().map(|f: &TrajectoryFrame| f.t_s) {
                if row.t_s < prev {
                    return Err(bad(
                        line,
                        format!("t_s {} goes back in time (previous {prev})", row.t_s),
                    ));
                }
            }
            let localization = if row.localized {
                Some(parse_localized(&row).map_err(|m| bad(line, m))?)
            } else {
                if row.stage.is_some()
                    || row.inliers.is_some()
                    || row.pose.iter().any(Option::is_some)
                    || row.quality != Quality::default()
                {
                    return Err(bad(
                        line,
                        "a frame that is not localized must have empty stage, inliers and pose \
                         columns"
                            .into(),
                    ));
                }
                None
            };
            frames.push(TrajectoryFrame {
                frame: row.frame,
                t_s: row.t_s,
                localization,
            });
        }
        Ok(Trajectory { frames })
    }

    /// TUM trajectory of the localized frames: `timestamp tx ty tz qx qy qz qw`,
    /// camera-to-world, space-separated, no trailing space (evo's reader is strict about both).
    /// In the CT frame (mm) when every localized frame has a CT pose, else in the model frame.
    pub fn write_tum(&self, path: &Path) -> Result<()> {
        let samples = self
            .localized_samples()
            .unwrap_or_else(|_| self.model_samples());
        write_atomic_with(path, |w| {
            for s in samples {
                let q = s.rotation.into_inner();
                writeln!(
                    w,
                    "{} {} {} {} {} {} {} {}",
                    s.t_s, s.position.x, s.position.y, s.position.z, q.i, q.j, q.k, q.w
                )?;
            }
            Ok(())
        })
    }
}

/// The stage, inliers and poses of a localized row.
fn parse_localized(row: &CsvRow) -> std::result::Result<Localized, String> {
    let pose = &row.pose;
    let stage_name = row.stage.as_deref().unwrap_or("");
    let stage = LocalizationStage::parse(stage_name).ok_or_else(|| {
        format!(
            "stage \"{stage_name}\" is not one of {}",
            LocalizationStage::ALL.map(|s| s.as_str()).join(", ")
        )
    })?;
    let inliers = row
        .inliers
        .ok_or("a localized frame needs its inliers count")? as usize;
    let mut v = [0.0; 14];
    for (k, p) in pose[..14].iter().enumerate() {
        v[k] = p.filter(|x| x.is_finite()).ok_or_else(|| {
            format!(
                "a localized frame needs a finite {}",
                CSV_COLUMNS[POSE_COLUMN + k]
            )
        })?;
    }
    let q = quaternion_columns(&v[0..4], "qw, qx, qy, qz")?;
    let world_to_camera = WorldToCamera(Isometry3::from_parts(
        Translation3::new(v[4], v[5], v[6]),
        q,
    ));
    // The derived model-frame columns must agree with the pose (a hand-edited file).
    let c2w = world_to_camera.inverse();
    let scale = 1.0 + c2w.center().coords.norm();
    if (c2w.center() - Point3::new(v[7], v[8], v[9])).norm() > 1e-6 * scale {
        return Err("cx, cy, cz is not the camera centre of the pose qw..tz".into());
    }
    let r = quaternion_columns(&v[10..14], "rqw, rqx, rqy, rqz")?;
    if r.angle_to(&c2w.rotation()) > 1e-6 {
        return Err("rqw..rqz is not the camera-to-world rotation of the pose qw..tz".into());
    }
    let ct = &pose[14..];
    let camera_to_ct = if ct.iter().all(Option::is_none) {
        None
    } else {
        let mut c = [0.0; 7];
        for (k, p) in ct.iter().enumerate() {
            c[k] = p.filter(|x| x.is_finite()).ok_or_else(|| {
                format!(
                    "the CT pose needs all of ct_x_mm..ct_qz, finite; {} is not",
                    CSV_COLUMNS[POSE_COLUMN + 14 + k]
                )
            })?;
        }
        let q = quaternion_columns(&c[3..7], "ct_qw, ct_qx, ct_qy, ct_qz")?;
        Some(CameraToWorld::from_center_rotation(
            Point3::new(c[0], c[1], c[2]),
            q,
        ))
    };
    Ok(Localized {
        stage,
        inliers,
        quality: row.quality,
        world_to_camera,
        camera_to_ct,
    })
}

/// Read a TUM trajectory (`#` comments and blank lines skipped).
pub fn read_tum(path: &Path) -> Result<Vec<PoseSample>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = line
            .split_ascii_whitespace()
            .map(str::parse::<f64>)
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| Error::input(path, format!("line {}: {e}", i + 1)))?;
        if v.len() != 8 || v.iter().any(|x| !x.is_finite()) {
            return Err(Error::input(
                path,
                format!(
                    "line {}: expected 8 finite numbers (timestamp tx ty tz qx qy qz qw)",
                    i + 1
                ),
            ));
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if q.norm() < 0.5 {
            return Err(Error::input(
                path,
                format!("line {}: zero quaternion", i + 1),
            ));
        }
        out.push(PoseSample {
            t_s: v[0],
            position: Point3::new(v[1], v[2], v[3]),
            rotation: unit_quaternion(q),
        });
    }
    Ok(out)
}

/// A quaternion read from a file: kept bit for bit when it is already unit (so files round
/// trip exactly), normalised otherwise.
fn unit_quaternion(q: Quaternion<f64>) -> UnitQuaternion<f64> {
    if (q.norm() - 1.0).abs() < 1e-12 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    }
}

// ---------------------------------------------------------------------------------------------
// Resampling

/// A natural cubic spline through `(t_i, y_i)` (vector-valued), C² everywhere; its third
/// derivative is piecewise constant, so jerk from it is finite and does not grow with the
/// resampling rate (linear interpolation would put a spike of jerk at every sample).
#[derive(Debug, Clone)]
pub struct CubicSpline {
    t: Vec<f64>,
    y: Vec<Vector3<f64>>,
    /// Second derivatives at the knots.
    m: Vec<Vector3<f64>>,
}

impl CubicSpline {
    /// `None` unless there are ≥ 2 knots with strictly increasing times.
    pub fn new(t: &[f64], y: &[Vector3<f64>]) -> Option<CubicSpline> {
        let n = t.len();
        if n < 2
            || y.len() != n
            || t.windows(2)
                .any(|w| w[1].partial_cmp(&w[0]) != Some(Ordering::Greater))
        {
            return None;
        }
        let mut m = vec![Vector3::zeros(); n];
        if n > 2 {
            // Tridiagonal system for the interior second derivatives (Thomas algorithm).
            let h: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
            let k = n - 2;
            let mut diag = vec![0.0; k];
            let mut upper = vec![0.0; k];
            let mut rhs = vec![Vector3::zeros(); k];
            for i in 0..k {
                diag[i] = 2.0 * (h[i] + h[i + 1]);
                upper[i] = h[i + 1];
                rhs[i] = 6.0 * ((y[i + 2] - y[i + 1]) / h[i + 1] - (y[i + 1] - y[i]) / h[i]);
            }
            for i in 1..k {
                let w = h[i] / diag[i - 1];
                diag[i] -= w * upper[i - 1];
                let prev = rhs[i - 1];
                rhs[i] -= prev * w;
            }
            m[k] = rhs[k - 1] / diag[k - 1];
            for i in (0..k - 1).rev() {
                m[i + 1] = (rhs[i] - m[i + 2] * upper[i]) / diag[i];
            }
        }
        Some(CubicSpline {
            t: t.to_vec(),
            y: y.to_vec(),
            m,
        })
    }

    /// The value at `x` (clamped to the knot range).
    pub fn eval(&self, x: f64) -> Vector3<f64> {
        let n = self.t.len();
        let x = x.clamp(self.t[0], self.t[n - 1]);
        let i = match self.t.partition_point(|&ti| ti <= x) {
            0 => 0,
            p => (p - 1).min(n - 2),
        };
        let h = self.t[i + 1] - self.t[i];
        let a = (self.t[i + 1] - x) / h;
        let b = (x - self.t[i]) / h;
        self.y[i] * a
            + self.y[i + 1] * b
            + (self.m[i] * (a * a * a - a) + self.m[i + 1] * (b * b * b - b)) * (h * h / 6.0)
    }
}

/// A uniform grid from `t0` to `t1` inclusive with `ceil((t1 − t0)·rate)` equal steps: the
/// step is at most `1/rate` and the grid spans the interval exactly (so a resampled segment
/// keeps its duration). One point if `t1 == t0`.
pub fn uniform_times(t0: f64, t1: f64, rate_hz: f64) -> Vec<f64> {
    if !(t1 >= t0 && rate_hz > 0.0 && (t1 - t0).is_finite()) {
        return Vec::new();
    }
    let steps = ((t1 - t0) * rate_hz - 1e-9).ceil().max(0.0) as usize;
    if steps == 0 {
        return vec![t0];
    }
    let dt = (t1 - t0) / steps as f64;
    (0..=steps)
        .map(|k| if k == steps { t1 } else { t0 + k as f64 * dt })
        .collect()
}

/// Resample `(t_i, y_i)` at `rate_hz` with a natural cubic spline (linear for 2 samples).
/// Returns the uniform times and values; empty if fewer than 2 samples.
pub fn resample_uniform(
    t: &[f64],
    y: &[Vector3<f64>],
    rate_hz: f64,
) -> (Vec<f64>, Vec<Vector3<f64>>) {
    let Some(spline) = CubicSpline::new(t, y) else {
        return (Vec::new(), Vec::new());
    };
    let times = uniform_times(t[0], t[t.len() - 1], rate_hz);
    let values = times.iter().map(|&x| spline.eval(x)).collect();
    (times, values)
}

/// Orientations as a continuous rotation-vector curve: `θ_0 = 0`,
/// `θ_{k+1} = θ_k + Log(R_k⁻¹ R_{k+1})` (body-frame increments). Its time derivative is the
/// body angular velocity ω, so the angular metrics differentiate it like a position.
pub fn cumulative_rotation_vectors(rotations: &[UnitQuaternion<f64>]) -> Vec<Vector3<f64>> {
    let mut out = Vec::with_capacity(rotations.len());
    let mut acc = Vector3::zeros();
    for (k, r) in rotations.iter().enumerate() {
        if k > 0 {
            acc += (rotations[k - 1].inverse() * r).scaled_axis();
        }
        out.push(acc);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_trajectory() -> Trajectory {
        let to_ct = Sim3 {
            scale: 7.5,
            rotation: UnitQuaternion::from_euler_angles(0.2, -0.4, 1.0),
            translation: Vector3::new(10.0, -20.0, 3.0),
        };
        let mut frames = Vec::new();
        for i in 0..12 {
            let t = i as f64 / 10.0 + 0.0123456789;
            let localization = (i % 4 != 2).then(|| {
                let c2m = CameraToWorld::from_center_rotation(
                    Point3::new(1.0 / 3.0 + i as f64, -2.5e-7 * i as f64, 123.456789012345),
                    UnitQuaternion::from_euler_angles(0.1 * i as f64, -0.7, 2.9),
                );
                Localized {
                    stage: LocalizationStage::ALL[i % LocalizationStage::ALL.len()],
                    inliers: 100 + i,
                    quality: Quality {
                        reprojection_error_px: (i % 3 != 0).then_some(0.1 + i as f64 / 7.0),
                        anchor_gap_s: (i % 2 == 0).then_some(i as f64 / 10.0),
                    },
                    world_to_camera: c2m.inverse(),
                    camera_to_ct: (i < 9).then(|| to_ct.apply_pose(&c2m)),
                }
            });
            frames.push(TrajectoryFrame {
                frame: format!("{i:06}.png"),
                t_s: t,
                localization,
            });
        }
        Trajectory::new(frames)
    }

    #[test]
    fn csv_round_trip_is_exact() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("trajectory.csv");
        let traj = sample_trajectory();
        traj.write_csv(&p).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.starts_with(&format!("{}\n", CSV_COLUMNS.join(","))));
        assert!(
            text.contains(&format!(
                "000002.png,0.2123456789,false{}\n",
                ",".repeat(25)
            )),
            "{text}"
        );
        let back = Trajectory::read_csv(&p).unwrap();
        assert_eq!(back, traj);
        assert_eq!(back.num_localized(), 9);
        // Every route round-trips, the query-only ones included.
        for st in [LocalizationStage::Indirect, LocalizationStage::Mapped] {
            assert!(back
                .frames
                .iter()
                .any(|f| f.localization.is_some_and(|l| l.stage == st)));
        }
        // An empty trajectory still has the header.
        Trajectory::default().write_csv(&p).unwrap();
        assert_eq!(Trajectory::read_csv(&p).unwrap().frames.len(), 0);
    }

    #[test]
    fn csv_without_quality_columns_still_reads() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("trajectory.csv");
        let traj = sample_trajectory();
        traj.write_csv(&p).unwrap();
        // The file as written before the quality columns existed: the last two cut off.
        let old: String = std::fs::read_to_string(&p)
            .unwrap()
            .lines()
            .map(|l| {
                let cells: Vec<&str> = l.split(',').collect();
                cells[..LEGACY_COLUMNS].join(",") + "\n"
            })
            .collect();
        std::fs::write(&p, old).unwrap();
        let back = Trajectory::read_csv(&p).unwrap();
        assert_eq!(back.frames.len(), traj.frames.len());
        for (a, b) in back.frames.iter().zip(&traj.frames) {
            match (a.localization, b.localization) {
                (Some(a), Some(b)) => {
                    assert_eq!((a.stage, a.inliers), (b.stage, b.inliers));
                    assert_eq!(a.quality, Quality::default());
                }
                (None, None) => {}
                _ => panic!("frame {}: localized differs", a.frame),
            }
        }
    }

    #[test]
    fn metrics_samples_need_ct_poses() {
        let traj = sample_trajectory();
        assert!(!traj.has_ct_poses());
        let e = traj.localized_samples().unwrap_err();
        assert_eq!(e.count, 2);
        assert_eq!(e.first_frame, "000009.png");
        assert!(e.to_string().contains("raul register"), "{e}");
        // Registering fills every CT pose from the model-frame pose.
        let sim = Sim3 {
            scale: 2.0,
            rotation: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5),
            translation: Vector3::new(1.0, 2.0, 3.0),
        };
        let reg = traj.with_model_to_ct(Some(&sim));
        let samples = reg.localized_samples().unwrap();
        assert_eq!(samples.len(), 9);
        let model = reg.model_samples();
        for (s, m) in samples.iter().zip(&model) {
            assert!((s.position - sim.apply(&m.position)).norm() < 1e-9);
            assert!(s.rotation.angle_to(&(sim.rotation * m.rotation)) < 1e-9);
        }
        assert!(!reg.with_model_to_ct(None).has_ct_poses());
    }

    #[test]
    fn csv_errors_name_the_line() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.csv");
        // The columns before the quality ones (still read); the full header is below.
        let head = format!("{}\n", CSV_COLUMNS[..LEGACY_COLUMNS].join(","));
        let full = format!("{}\n", CSV_COLUMNS.join(","));
        // A valid localized row: identity pose at the origin, no CT pose.
        let ok = "true,initial,40,1,0,0,0,0,0,0,0,0,0,1,0,0,0,,,,,,,";
        let empty = ",".repeat(23);
        let cases = [
            (
                format!(
                    "{head}a,0,{ok}\nb,0.1,true,initial,40,1,0,0,0,0,0,,0,0,0,1,0,0,0,,,,,,,\n"
                ),
                "line 3",
                "tz",
            ),
            (
                format!("{head}a,0,{}\n", ok.replace("initial", "flying")),
                "line 2",
                "stage",
            ),
            (
                format!("{head}a,0,{}\n", ok.replace("initial,40", "initial,")),
                "line 2",
                "inliers",
            ),
            (
                format!("{head}a,0,false,,,1{}\n", ",".repeat(20)),
                "line 2",
                "empty",
            ),
            (
                format!("{head}a,1,false{empty}\nb,0.5,false{empty}\n"),
                "line 3",
                "back in time",
            ),
            (
                format!("{head}a,0,true,initial,40,0,0,0,0,0,0,0,0,0,0,1,0,0,0,,,,,,,\n"),
                "line 2",
                "norm",
            ),
            (
                format!("{head}a,0,true,initial,40,1,0,0,0,0,0,0,5,0,0,1,0,0,0,,,,,,,\n"),
                "line 2",
                "camera centre",
            ),
            (
                format!("{head}a,0,true,initial,40,1,0,0,0,0,0,0,0,0,0,1,0,0,0,1,2,,1,0,0,0\n"),
                "line 2",
                "ct_z_mm",
            ),
            (format!("{head}a,zero,false{empty}\n"), "line 2", "t_s"),
            (format!("{head}a,0,false,,\n"), "line 2", "columns"),
            (format!("{full}a,0,{ok},0.5\n"), "line 2", "columns"),
            (
                format!("{full}a,0,{ok},half,0.1\n"),
                "line 2",
                "reprojection_error_px",
            ),
            (format!("{full}a,0,false{empty},,1.0\n"), "line 2", "empty"),
            ("frame,time\n".to_string(), "columns", "frame,t_s"),
        ];
        for (text, line, needle) in cases {
            std::fs::write(&p, &text).unwrap();
            let e = Trajectory::read_csv(&p).unwrap_err();
            let m = e.to_string();
            assert_eq!(e.exit_code(), 2, "{m}");
            assert!(
                m.contains(line) && m.contains(needle),
                "{needle}: {m}\n{text}"
            );
        }
        // The valid row itself reads, with and without the quality columns.
        std::fs::write(&p, format!("{head}a,0,{ok}\n")).unwrap();
        assert_eq!(Trajectory::read_csv(&p).unwrap().num_localized(), 1);
        std::fs::write(&p, format!("{full}a,0,{ok},0.5,\n")).unwrap();
        let t = Trajectory::read_csv(&p).unwrap();
        let q = t.frames[0].localization.unwrap().quality;
        assert_eq!((q.reprojection_error_px, q.anchor_gap_s), (Some(0.5), None));
    }

    #[test]
    fn tum_round_trip_has_localized_frames_only() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("trajectory.tum");
        let sim = Sim3 {
            scale: 3.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::new(0.0, 0.0, 50.0),
        };
        let traj = sample_trajectory().with_model_to_ct(Some(&sim));
        traj.write_tum(&p).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text.lines().count(), 9);
        assert!(text
            .lines()
            .all(|l| l.split(' ').count() == 8 && !l.ends_with(' ')));
        let back = read_tum(&p).unwrap();
        let orig = traj.localized_samples().unwrap();
        assert_eq!(back.len(), orig.len());
        for (a, b) in back.iter().zip(&orig) {
            assert_eq!(a.t_s, b.t_s);
            assert_eq!(a.position, b.position);
            assert!(a.rotation.angle_to(&b.rotation) < 1e-12);
        }
        // The quaternion is written x y z w.
        let first = text.lines().next().unwrap();
        let qw: f64 = first.split(' ').nth(7).unwrap().parse().unwrap();
        assert!((qw - orig[0].rotation.w).abs() < 1e-15);
        // Without CT poses: the model frame.
        let unregistered = traj.with_model_to_ct(None);
        unregistered.write_tum(&p).unwrap();
        let back = read_tum(&p).unwrap();
        assert_eq!(back[0].position, unregistered.model_samples()[0].position);
    }

    #[test]
    fn spline_reproduces_cubics_and_resamples_uniformly() {
        // A natural spline is exact for a straight line and interpolates its knots.
        let t = [0.0, 0.3, 0.5, 1.1, 2.0];
        let y: Vec<Vector3<f64>> = t.iter().map(|&x| Vector3::new(2.0 * x, -x, 1.0)).collect();
        let s = CubicSpline::new(&t, &y).unwrap();
        for x in [0.0, 0.1, 0.77, 1.9, 2.0] {
            assert!((s.eval(x) - Vector3::new(2.0 * x, -x, 1.0)).norm() < 1e-12);
        }
        let y2: Vec<Vector3<f64>> = t.iter().map(|&x| Vector3::new(x.sin(), 0.0, 0.0)).collect();
        let s2 = CubicSpline::new(&t, &y2).unwrap();
        for (ti, yi) in t.iter().zip(&y2) {
            assert!((s2.eval(*ti) - yi).norm() < 1e-12);
        }
        let (times, vals) = resample_uniform(&t, &y, 10.0);
        assert_eq!(times.len(), 21);
        assert!((times[20] - 2.0).abs() < 1e-12 && vals.len() == 21);
        assert!(CubicSpline::new(&[0.0, 0.0], &y[..2]).is_none());
    }

    #[test]
    fn cumulative_rotation_is_the_angle_about_a_fixed_axis() {
        let rots: Vec<_> = (0..50)
            .map(|k| UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.1 * k as f64))
            .collect();
        let th = cumulative_rotation_vectors(&rots);
        // Unwrapped beyond π.
        assert!((th[49] - Vector3::new(0.0, 4.9, 0.0)).norm() < 1e-9);
    }
}
