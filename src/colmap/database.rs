//! COLMAP's SQLite database (schema of 3.8, created by `colmap database_creator`): cameras,
//! images by name, keypoints, descriptors, raw matches and verified two-view geometries.
//!
//! Conventions (`shared/reference/colmap-3.8.md` §1): blobs little-endian and row-major;
//! `pair_id = 2147483647 * min(id1, id2) + max(id1, id2)` and column 0 of a match blob
//! belongs to the smaller image id; keypoints are float32 with 2, 4 or 6 columns.

use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OptionalExtension};

use crate::colmap::camera::{Camera, CameraModel};
use crate::error::{Error, Result};

/// COLMAP's `kMaxNumImages`.
pub const MAX_NUM_IMAGES: i64 = 2_147_483_647;

pub type ImageId = u32;
pub type CameraId = u32;

/// `pair_id` of two images, in either order.
pub fn pair_id(id1: ImageId, id2: ImageId) -> i64 {
    let (a, b) = if id1 <= id2 { (id1, id2) } else { (id2, id1) };
    MAX_NUM_IMAGES * i64::from(a) + i64::from(b)
}

/// The two image ids of a `pair_id`, smaller first.
pub fn image_ids_from_pair_id(pair_id: i64) -> (ImageId, ImageId) {
    (
        (pair_id / MAX_NUM_IMAGES) as ImageId,
        (pair_id % MAX_NUM_IMAGES) as ImageId,
    )
}

/// Keypoints as COLMAP stores them: `cols` ∈ {2, 4, 6} float32 per keypoint, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints {
    cols: usize,
    data: Vec<f32>,
}

impl Keypoints {
    pub fn new(cols: usize, data: Vec<f32>) -> Option<Self> {
        (matches!(cols, 2 | 4 | 6) && data.len().is_multiple_of(cols))
            .then_some(Keypoints { cols, data })
    }

    /// Positions only (2 columns), in COLMAP pixel coordinates (pixel centres at +0.5).
    pub fn from_xy(xy: impl IntoIterator<Item = (f32, f32)>) -> Self {
        let data = xy.into_iter().flat_map(|(x, y)| [x, y]).collect();
        Keypoints { cols: 2, data }
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.cols
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    pub fn xy(&self, i: usize) -> (f32, f32) {
        (self.data[i * self.cols], self.data[i * self.cols + 1])
    }

    /// The scale of keypoint `i` in pixels (COLMAP's 4-column `scale`, or the square root of
    /// the 6-column affine shape's determinant); `None` for positions-only keypoints.
    pub fn scale(&self, i: usize) -> Option<f32> {
        let r = self.row(i);
        match self.cols {
            4 => Some(r[2]),
            6 => Some((r[2] * r[5] - r[3] * r[4]).abs().sqrt()),
            _ => None,
        }
    }

    /// The full row of keypoint `i` (2, 4 or 6 values).
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    pub fn to_blob(&self) -> Vec<u8> {
        self.data.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    pub fn from_blob(rows: usize, cols: usize, blob: &[u8]) -> Option<Self> {
        if !matches!(cols, 2 | 4 | 6) || blob.len() != rows * cols * 4 {
            return None;
        }
        let data = blob
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Some(Keypoints { cols, data })
    }

    /// Append the rows of `other` (same column count) and return the index of its first row.
    pub fn append(&mut self, other: &Keypoints) -> Option<usize> {
        if other.cols != self.cols {
            return None;
        }
        let first = self.len();
        self.data.extend_from_slice(&other.data);
        Some(first)
    }
}

/// uint8 descriptors, `dim` columns (128 for SIFT).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Descriptors {
    pub dim: usize,
    pub data: Vec<u8>,
}

impl Descriptors {
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn row(&self, i: usize) -> &[u8] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// Matches as `(point2D_idx in image 1, point2D_idx in image 2)`.
pub type Matches = Vec<(u32, u32)>;

pub fn matches_to_blob(m: &[(u32, u32)]) -> Vec<u8> {
    m.iter()
        .flat_map(|(a, b)| a.to_le_bytes().into_iter().chain(b.to_le_bytes()))
        .collect()
}

pub fn matches_from_blob(rows: usize, cols: usize, blob: &[u8]) -> Option<Matches> {
    if cols != 2 || blob.len() != rows * 8 {
        return None;
    }
    Some(
        blob.chunks_exact(8)
            .map(|c| {
                (
                    u32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                    u32::from_le_bytes([c[4], c[5], c[6], c[7]]),
                )
            })
            .collect(),
    )
}

/// COLMAP's `TwoViewGeometry::ConfigurationType`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TwoViewConfig {
    Undefined,
    Degenerate,
    Calibrated,
    Uncalibrated,
    Planar,
    Panoramic,
    PlanarOrPanoramic,
    Watermark,
    Multiple,
    Other(i64),
}

impl TwoViewConfig {
    pub fn to_i64(self) -> i64 {
        use TwoViewConfig::*;
        match self {
            Undefined => 0,
            Degenerate => 1,
            Calibrated => 2,
            Uncalibrated => 3,
            Planar => 4,
            Panoramic => 5,
            PlanarOrPanoramic => 6,
            Watermark => 7,
            Multiple => 8,
            Other(o) => o,
        }
    }

    pub fn from_i64(v: i64) -> Self {
        use TwoViewConfig::*;
        match v {
            0 => Undefined,
            1 => Degenerate,
            2 => Calibrated,
            3 => Uncalibrated,
            4 => Planar,
            5 => Panoramic,
            6 => PlanarOrPanoramic,
            7 => Watermark,
            8 => Multiple,
            o => Other(o),
        }
    }
}

/// A verified pair: inlier matches oriented to `(image_id1, image_id2)` as asked.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoViewGeometry {
    pub image_id1: ImageId,
    pub image_id2: ImageId,
    pub inliers: Matches,
    pub config: TwoViewConfig,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DbImage {
    pub image_id: ImageId,
    pub name: String,
    pub camera_id: CameraId,
}

/// An open COLMAP database.
pub struct Database {
    conn: Connection,
    path: PathBuf,
}

impl Database {
    /// Open a database that `colmap database_creator` (or COLMAP itself) made.
    pub fn open(path: &Path) -> Result<Database> {
        if !path.is_file() {
            return Err(Error::input(path, "COLMAP database does not exist"));
        }
        let conn = Connection::open(path).map_err(Error::db(path))?;
        let db = Database {
            conn,
            path: path.to_path_buf(),
        };
        let tables: i64 = db
            .conn
            .query_row(
                "SELECT count(*) FROM sqlite_master WHERE type='table' AND name IN \
                 ('cameras','images','keypoints','descriptors','matches','two_view_geometries')",
                [],
                |r| r.get(0),
            )
            .map_err(|e| Error::input(path, format!("not a COLMAP database: {e}")))?;
        if tables != 6 {
            return Err(Error::input(
                path,
                "not a COLMAP database (its tables are missing)",
            ));
        }
        // As COLMAP opens it; foreign keys make image deletes cascade to keypoints.
        db.conn
            .execute_batch("PRAGMA foreign_keys=ON; PRAGMA synchronous=NORMAL;")
            .map_err(Error::db(path))?;
        Ok(db)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn err(&self) -> impl FnOnce(rusqlite::Error) -> Error + 'static {
        Error::db(self.path.clone())
    }

    /// Run `f` inside one transaction (bulk writes are much faster that way).
    pub fn transaction<T>(&mut self, f: impl FnOnce(&Database) -> Result<T>) -> Result<T> {
        self.conn
            .execute_batch("BEGIN")
            .map_err(Error::db(&self.path))?;
        match f(self) {
            Ok(v) => {
                self.conn
                    .execute_batch("COMMIT")
                    .map_err(Error::db(&self.path))?;
                Ok(v)
            }
            Err(e) => {
                let _ = self.conn.execute_batch("ROLLBACK");
                Err(e)
            }
        }
    }

    pub fn add_camera(&self, camera: &Camera, prior_focal_length: bool) -> Result<CameraId> {
        let params: Vec<u8> = camera.params.iter().flat_map(|p| p.to_le_bytes()).collect();
        self.conn
            .execute(
                "INSERT INTO cameras (model, width, height, params, prior_focal_length) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![camera.model.id(), camera.width, camera.height, params, prior_focal_length as i64],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid() as CameraId)
    }

    pub fn camera(&self, camera_id: CameraId) -> Result<Option<(Camera, bool)>> {
        self.conn
            .query_row(
                "SELECT model, width, height, params, prior_focal_length FROM cameras WHERE camera_id = ?1",
                [camera_id],
                |r| {
                    Ok((
                        r.get::<_, i32>(0)?,
                        r.get::<_, u32>(1)?,
                        r.get::<_, u32>(2)?,
                        r.get::<_, Vec<u8>>(3)?,
                        r.get::<_, i64>(4)?,
                    ))
                },
            )
            .optional()
            .map_err(self.err())?
            .map(|(model, w, h, blob, prior)| {
                let model = CameraModel::from_id(model)
                    .ok_or_else(|| Error::input(&self.path, format!("camera {camera_id}: unknown model id {model}")))?;
                let params: Vec<f64> = blob
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect();
                if params.len() != model.num_params() {
                    return Err(Error::input(&self.path, format!("camera {camera_id}: wrong parameter count")));
                }
                Ok((Camera::new(model, w, h, params), prior != 0))
            })
            .transpose()
    }

    /// Whether COLMAP may trust the cameras' focal lengths (1 after `camera_params` were given).
    pub fn set_prior_focal_length(&self, trusted: bool) -> Result<()> {
        self.conn
            .execute(
                "UPDATE cameras SET prior_focal_length = ?1",
                [trusted as i64],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn add_image(&self, name: &str, camera_id: CameraId) -> Result<ImageId> {
        self.conn
            .execute(
                "INSERT INTO images (name, camera_id) VALUES (?1, ?2)",
                params![name, camera_id],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid() as ImageId)
    }

    /// Image ids are assigned out of name order by COLMAP: always look them up by name.
    pub fn image_id(&self, name: &str) -> Result<Option<ImageId>> {
        self.conn
            .query_row("SELECT image_id FROM images WHERE name = ?1", [name], |r| {
                r.get(0)
            })
            .optional()
            .map_err(self.err())
    }

    pub fn images(&self) -> Result<Vec<DbImage>> {
        let mut st = self
            .conn
            .prepare("SELECT image_id, name, camera_id FROM images ORDER BY image_id")
            .map_err(self.err())?;
        let rows = st
            .query_map([], |r| {
                Ok(DbImage {
                    image_id: r.get(0)?,
                    name: r.get(1)?,
                    camera_id: r.get(2)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<rusqlite::Result<Vec<_>>>()
            .map_err(self.err())
    }

    /// Mean keypoints per image with a scale of at least `min_scale` px, over the images
    /// with keypoints; `None` without images or when the keypoints have no scale.
    pub fn mean_keypoints_at_scale(&self, min_scale: f32) -> Result<Option<f64>> {
        let mut counts = Vec::new();
        for image in self.images()? {
            let Some(k) = self.read_keypoints(image.image_id)? else {
                continue;
            };
            let mut n = 0usize;
            for i in 0..k.len() {
                match k.scale(i) {
                    Some(s) if s >= min_scale => n += 1,
                    Some(_) => {}
                    None => return Ok(None),
                }
            }
            counts.push(n as f64);
        }
        Ok((!counts.is_empty()).then(|| counts.iter().sum::<f64>() / counts.len() as f64))
    }

    pub fn write_keypoints(&self, image_id: ImageId, k: &Keypoints) -> Result<()> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO keypoints (image_id, rows, cols, data) VALUES (?1, ?2, ?3, ?4)",
                params![image_id, k.len() as i64, k.cols as i64, k.to_blob()],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn read_keypoints(&self, image_id: ImageId) -> Result<Option<Keypoints>> {
        let row = self
            .conn
            .query_row(
                "SELECT rows, cols, data FROM keypoints WHERE image_id = ?1",
                [image_id],
                |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, Option<Vec<u8>>>(2)?,
                    ))
                },
            )
            .optional()
            .map_err(self.err())?;
        row.map(|(rows, cols, blob)| {
            Keypoints::from_blob(rows as usize, cols as usize, blob.as_deref().unwrap_or(&[]))
                .ok_or_else(|| {
                    Error::input(
                        &self.path,
                        format!(
                            "image {image_id}: keypoint blob does not match {rows}x{cols} float32"
                        ),
                    )
                })
        })
        .transpose()
    }

    pub fn write_descriptors(&self, image_id: ImageId, d: &Descriptors) -> Result<()> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO descriptors (image_id, rows, cols, data) VALUES (?1, ?2, ?3, ?4)",
                params![image_id, d.len() as i64, d.dim as i64, d.data],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn read_descriptors(&self, image_id: ImageId) -> Result<Option<Descriptors>> {
        let row = self
            .conn
            .query_row(
                "SELECT rows, cols, data FROM descriptors WHERE image_id = ?1",
                [image_id],
                |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, Option<Vec<u8>>>(2)?,
                    ))
                },
            )
            .optional()
            .map_err(self.err())?;
        row.map(|(rows, cols, blob)| {
            let data = blob.unwrap_or_default();
            if data.len() as i64 != rows * cols {
                return Err(Error::input(
                    &self.path,
                    format!("image {image_id}: descriptor blob does not match {rows}x{cols} uint8"),
                ));
            }
            Ok(Descriptors {
                dim: cols as usize,
                data,
            })
        })
        .transpose()
    }

    /// Write raw matches of `(image_id1, image_id2)`; columns are swapped when id1 > id2 so
    /// column 0 always belongs to the smaller id, as COLMAP expects.
    pub fn write_matches(
        &self,
        image_id1: ImageId,
        image_id2: ImageId,
        m: &[(u32, u32)],
    ) -> Result<()> {
        let oriented: Matches = if image_id1 > image_id2 {
            m.iter().map(|&(a, b)| (b, a)).collect()
        } else {
            m.to_vec()
        };
        self.conn
            .execute(
                "INSERT OR REPLACE INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
                params![
                    pair_id(image_id1, image_id2),
                    oriented.len() as i64,
                    matches_to_blob(&oriented)
                ],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// Raw matches oriented to `(image_id1, image_id2)`.
    pub fn read_matches(&self, image_id1: ImageId, image_id2: ImageId) -> Result<Option<Matches>> {
        let row = self
            .conn
            .query_row(
                "SELECT rows, cols, data FROM matches WHERE pair_id = ?1",
                [pair_id(image_id1, image_id2)],
                |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, Option<Vec<u8>>>(2)?,
                    ))
                },
            )
            .optional()
            .map_err(self.err())?;
        row.map(|(rows, cols, blob)| {
            let m = matches_from_blob(rows as usize, cols as usize, blob.as_deref().unwrap_or(&[]))
                .ok_or_else(|| {
                    Error::input(&self.path, "match blob does not match rows x 2 uint32")
                })?;
            Ok(orient(m, image_id1, image_id2))
        })
        .transpose()
    }

    /// Every verified pair with at least one inlier (COLMAP ignores `rows = 0` too), inliers
    /// oriented smaller id first.
    pub fn two_view_geometries(&self) -> Result<Vec<TwoViewGeometry>> {
        let mut st = self
            .conn
            .prepare("SELECT pair_id, rows, cols, data, config FROM two_view_geometries WHERE rows > 0 ORDER BY pair_id")
            .map_err(self.err())?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, i64>(2)?,
                    r.get::<_, Option<Vec<u8>>>(3)?,
                    r.get::<_, i64>(4)?,
                ))
            })
            .map_err(self.err())?;
        let mut out = Vec::new();
        for row in rows {
            let (pid, rows, cols, blob, config) = row.map_err(self.err())?;
            let (a, b) = image_ids_from_pair_id(pid);
            let inliers =
                matches_from_blob(rows as usize, cols as usize, blob.as_deref().unwrap_or(&[]))
                    .ok_or_else(|| {
                        Error::input(
                            &self.path,
                            format!("pair {a}-{b}: inlier blob does not match rows x 2"),
                        )
                    })?;
            out.push(TwoViewGeometry {
                image_id1: a,
                image_id2: b,
                inliers,
                config: TwoViewConfig::from_i64(config),
            });
        }
        Ok(out)
    }

    /// The verified geometry of one pair, inliers oriented to `(image_id1, image_id2)`.
    /// `Some` with no inliers means COLMAP verified the pair and rejected it.
    pub fn two_view_geometry(
        &self,
        image_id1: ImageId,
        image_id2: ImageId,
    ) -> Result<Option<TwoViewGeometry>> {
        let row = self
            .conn
            .query_row(
                "SELECT rows, cols, data, config FROM two_view_geometries WHERE pair_id = ?1",
                [pair_id(image_id1, image_id2)],
                |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, Option<Vec<u8>>>(2)?,
                        r.get::<_, i64>(3)?,
                    ))
                },
            )
            .optional()
            .map_err(self.err())?;
        row.map(|(rows, cols, blob, config)| {
            let blob = blob.unwrap_or_default();
            let inliers = if rows == 0 {
                Vec::new()
            } else {
                matches_from_blob(rows as usize, cols as usize, &blob).ok_or_else(|| {
                    Error::input(&self.path, "inlier blob does not match rows x 2 uint32")
                })?
            };
            Ok(TwoViewGeometry {
                image_id1,
                image_id2,
                inliers: orient(inliers, image_id1, image_id2),
                config: TwoViewConfig::from_i64(config),
            })
        })
        .transpose()
    }

    /// Write the verified geometry of `(image_id1, image_id2)` as COLMAP does: inliers with
    /// column 0 for the smaller id, `f` and `e` (row-major 3×3, for the pair as asked) turned
    /// to that order (transposed when the ids are swapped). H and the relative pose are not
    /// estimated (zeros, identity quaternion). No inliers = verified and rejected (rows 0,
    /// config 0), which COLMAP's matchers also treat as done.
    pub fn write_two_view_geometry(
        &self,
        image_id1: ImageId,
        image_id2: ImageId,
        inliers: &[(u32, u32)],
        config: TwoViewConfig,
        f: &[f64; 9],
        e: &[f64; 9],
    ) -> Result<()> {
        let swap = image_id1 > image_id2;
        let oriented: Matches = if swap {
            inliers.iter().map(|&(a, b)| (b, a)).collect()
        } else {
            inliers.to_vec()
        };
        let t = |m: &[f64; 9]| -> [f64; 9] {
            if swap {
                [m[0], m[3], m[6], m[1], m[4], m[7], m[2], m[5], m[8]]
            } else {
                *m
            }
        };
        let blob = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let (rows, config) = if oriented.is_empty() {
            (0i64, 0i64)
        } else {
            (oriented.len() as i64, config.to_i64())
        };
        self.conn
            .execute(
                "INSERT OR REPLACE INTO two_view_geometries \
                 (pair_id, rows, cols, data, config, F, E, H, qvec, tvec) \
                 VALUES (?1, ?2, 2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                params![
                    pair_id(image_id1, image_id2),
                    rows,
                    matches_to_blob(&oriented),
                    config,
                    blob(&t(f)),
                    blob(&t(e)),
                    blob(&[0.0; 9]),
                    blob(&[1.0, 0.0, 0.0, 0.0]),
                    blob(&[0.0; 3]),
                ],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// The pairs with at least `min_rows` raw matches, smaller id first, in pair-id order.
    pub fn pairs_with_matches(&self, min_rows: usize) -> Result<Vec<(ImageId, ImageId)>> {
        let mut st = self
            .conn
            .prepare("SELECT pair_id FROM matches WHERE rows >= ?1 AND rows > 0 ORDER BY pair_id")
            .map_err(self.err())?;
        let rows = st
            .query_map([min_rows as i64], |r| r.get::<_, i64>(0))
            .map_err(self.err())?;
        rows.map(|r| r.map(image_ids_from_pair_id))
            .collect::<rusqlite::Result<Vec<_>>>()
            .map_err(self.err())
    }

    /// Forget every verified geometry (raw matches stay), e.g. to verify them again.
    pub fn delete_all_two_view_geometries(&self) -> Result<()> {
        self.conn
            .execute("DELETE FROM two_view_geometries", [])
            .map_err(self.err())?;
        Ok(())
    }

    /// Forget the verified geometry of a pair, so COLMAP verifies it again (its raw matches
    /// stay).
    pub fn delete_two_view_geometry(&self, image_id1: ImageId, image_id2: ImageId) -> Result<()> {
        self.conn
            .execute(
                "DELETE FROM two_view_geometries WHERE pair_id = ?1",
                [pair_id(image_id1, image_id2)],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// Give the images `names` the ids they hold between them in the order of `names`.
    /// COLMAP's feature extractor writes images as its threads finish, so their ids (and with
    /// them pair order, the mapper's choices and the model) change from run to run; after
    /// this they do not. Only images without matches yet may be renumbered.
    pub fn renumber_images_in_order(&mut self, names: &[String]) -> Result<()> {
        let mut old = Vec::with_capacity(names.len());
        for n in names {
            let id = self.image_id(n)?.ok_or_else(|| {
                Error::artifact(&self.path, format!("{n} is not in the database"))
            })?;
            old.push(id);
        }
        let mut target = old.clone();
        target.sort_unstable();
        if target == old {
            return Ok(());
        }
        let matched: i64 = {
            let ids: std::collections::HashSet<ImageId> = old.iter().copied().collect();
            let mut n = 0;
            for table in ["matches", "two_view_geometries"] {
                let mut st = self
                    .conn
                    .prepare(&format!("SELECT pair_id FROM {table}"))
                    .map_err(self.err())?;
                let pids = st
                    .query_map([], |r| r.get::<_, i64>(0))
                    .map_err(self.err())?;
                for pid in pids {
                    let (a, b) = image_ids_from_pair_id(pid.map_err(self.err())?);
                    if ids.contains(&a) || ids.contains(&b) {
                        n += 1;
                    }
                }
            }
            n
        };
        if matched > 0 {
            return Err(Error::Internal(format!(
                "{}: cannot renumber images that already have {matched} matched pairs",
                self.path.display()
            )));
        }
        let offset: i64 = self
            .conn
            .query_row(
                "SELECT COALESCE(MAX(image_id), 0) + 1 FROM images",
                [],
                |r| r.get(0),
            )
            .map_err(self.err())?;
        self.conn
            .execute_batch("PRAGMA foreign_keys=OFF")
            .map_err(self.err())?;
        let result = self.transaction(|db| {
            for table in ["images", "keypoints", "descriptors"] {
                let mut st = db
                    .conn
                    .prepare(&format!(
                        "UPDATE {table} SET image_id = ?1 WHERE image_id = ?2"
                    ))
                    .map_err(db.err())?;
                for (o, t) in old.iter().zip(&target) {
                    st.execute([*t as i64 + offset, *o as i64])
                        .map_err(db.err())?;
                }
                db.conn
                    .execute(
                        &format!(
                            "UPDATE {table} SET image_id = image_id - ?1 WHERE image_id >= ?1"
                        ),
                        [offset],
                    )
                    .map_err(db.err())?;
            }
            let has_sequence: i64 = db
                .conn
                .query_row(
                    "SELECT count(*) FROM sqlite_master WHERE name = 'sqlite_sequence'",
                    [],
                    |r| r.get(0),
                )
                .map_err(db.err())?;
            if has_sequence > 0 {
                db.conn
                    .execute(
                        "UPDATE sqlite_sequence SET seq = (SELECT MAX(image_id) FROM images) \
                         WHERE name = 'images'",
                        [],
                    )
                    .map_err(db.err())?;
            }
            Ok(())
        });
        let on = self
            .conn
            .execute_batch("PRAGMA foreign_keys=ON")
            .map_err(self.err());
        result.and(on)
    }

    /// Copy the two-view geometries of `pair_ids` from another database of the same images
    /// (a verification part, see `pipeline::reference::verify`), replacing what is here.
    pub fn copy_two_view_geometries_from(&mut self, other: &Path, pair_ids: &[i64]) -> Result<()> {
        let path = self.path.clone();
        let other_s = other
            .to_str()
            .ok_or_else(|| Error::input(other, "database path is not UTF-8"))?;
        self.conn
            .execute("ATTACH DATABASE ?1 AS part", [other_s])
            .map_err(Error::db(&path))?;
        let result = self.transaction(|db| {
            let mut st = db
                .conn
                .prepare(
                    "INSERT OR REPLACE INTO two_view_geometries \
                     SELECT * FROM part.two_view_geometries WHERE pair_id = ?1",
                )
                .map_err(db.err())?;
            for id in pair_ids {
                st.execute([id]).map_err(db.err())?;
            }
            Ok(())
        });
        let detach = self
            .conn
            .execute_batch("DETACH DATABASE part")
            .map_err(Error::db(&path));
        result.and(detach)
    }

    /// RAUL's provenance of raw matches: which stage wrote how many matches for a pair.
    /// COLMAP ignores tables it does not know.
    pub fn record_provenance(
        &self,
        image_id1: ImageId,
        image_id2: ImageId,
        stage: &str,
        rotation_deg: u32,
        rows: usize,
    ) -> Result<()> {
        self.conn
            .execute_batch(
                "CREATE TABLE IF NOT EXISTS raul_matches (pair_id INTEGER NOT NULL, stage TEXT NOT NULL, \
                 rotation_deg INTEGER NOT NULL, rows INTEGER NOT NULL, PRIMARY KEY (pair_id, stage, rotation_deg))",
            )
            .map_err(self.err())?;
        self.conn
            .execute(
                "INSERT OR REPLACE INTO raul_matches (pair_id, stage, rotation_deg, rows) VALUES (?1, ?2, ?3, ?4)",
                params![pair_id(image_id1, image_id2), stage, rotation_deg, rows as i64],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// `(pair_id, stage, rotation_deg, rows)` of every provenance row.
    pub fn provenance(&self) -> Result<Vec<(i64, String, u32, usize)>> {
        let exists: i64 = self
            .conn
            .query_row(
                "SELECT count(*) FROM sqlite_master WHERE type='table' AND name='raul_matches'",
                [],
                |r| r.get(0),
            )
            .map_err(self.err())?;
        if exists == 0 {
            return Ok(Vec::new());
        }
        let mut st = self
            .conn
            .prepare("SELECT pair_id, stage, rotation_deg, rows FROM raul_matches ORDER BY pair_id, stage, rotation_deg")
            .map_err(self.err())?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get(0)?,
                    r.get(1)?,
                    r.get(2)?,
                    r.get::<_, i64>(3)? as usize,
                ))
            })
            .map_err(self.err())?;
        rows.collect::<rusqlite::Result<Vec<_>>>()
            .map_err(self.err())
    }

    pub fn count(&self, table: &str) -> Result<i64> {
        // `table` is one of ours, never user input.
        self.conn
            .query_row(&format!("SELECT count(*) FROM {table}"), [], |r| r.get(0))
            .map_err(self.err())
    }
}

/// Stored matches are (smaller id, larger id); flip them if asked the other way round.
fn orient(m: Matches, image_id1: ImageId, image_id2: ImageId) -> Matches {
    if image_id1 > image_id2 {
        m.into_iter().map(|(a, b)| (b, a)).collect()
    } else {
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_id_both_ways() {
        assert_eq!(pair_id(1, 2), 2_147_483_647 + 2);
        assert_eq!(pair_id(2, 1), pair_id(1, 2));
        assert_eq!(image_ids_from_pair_id(pair_id(7, 3)), (3, 7));
        let big = pair_id(2_000_000_000, 2_147_483_646);
        assert_eq!(image_ids_from_pair_id(big), (2_000_000_000, 2_147_483_646));
    }

    #[test]
    fn keypoint_blob_round_trip_and_bad_shapes() {
        for cols in [2usize, 4, 6] {
            let data: Vec<f32> = (0..cols * 5).map(|i| i as f32 * 0.25 + 0.5).collect();
            let k = Keypoints::new(cols, data).unwrap();
            let blob = k.to_blob();
            assert_eq!(blob.len(), 5 * cols * 4);
            assert_eq!(Keypoints::from_blob(5, cols, &blob).unwrap(), k);
        }
        assert!(Keypoints::new(3, vec![0.0; 3]).is_none());
        assert!(Keypoints::from_blob(5, 2, &[0u8; 36]).is_none());
    }

    #[test]
    fn match_blob_round_trip() {
        let m = vec![(0u32, 5u32), (7, 1), (u32::MAX, 0)];
        let b = matches_to_blob(&m);
        assert_eq!(b.len(), 24);
        assert_eq!(matches_from_blob(3, 2, &b).unwrap(), m);
        assert!(matches_from_blob(2, 2, &b).is_none());
    }

    /// A database with COLMAP's 3.8 schema, made here so the pure tests need no COLMAP.
    fn schema_db(dir: &Path) -> PathBuf {
        let p = dir.join("t.db");
        let c = Connection::open(&p).unwrap();
        c.execute_batch(
            "CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL);
             CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL, prior_qw REAL, prior_qx REAL, prior_qy REAL, prior_qz REAL, prior_tx REAL, prior_ty REAL, prior_tz REAL, CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647), FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
             CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
             CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
             CREATE TABLE matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
             CREATE TABLE two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB, qvec BLOB, tvec BLOB);",
        )
        .unwrap();
        p
    }

    #[test]
    fn images_are_renumbered_in_the_given_order_with_their_features() {
        let d = tempfile::tempdir().unwrap();
        let mut db = Database::open(&schema_db(d.path())).unwrap();
        let cam = Camera::new(CameraModel::Pinhole, 100, 100, vec![80.0, 80.0, 50.0, 50.0]);
        // Written in "thread completion" order: 002, 000, 001 (ids 2, 3, 4 after a first).
        let names: Vec<String> = ["f/000.png", "f/001.png", "f/002.png"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        db.transaction(|db| {
            let c = db.add_camera(&cam, true)?;
            db.add_image("ref/000.png", c)?;
            for (k, n) in [(2.0, "f/002.png"), (0.0, "f/000.png"), (1.0, "f/001.png")] {
                let id = db.add_image(n, c)?;
                db.write_keypoints(id, &Keypoints::from_xy([(k, k)]))?;
            }
            Ok(())
        })
        .unwrap();
        db.renumber_images_in_order(&names).unwrap();
        for (i, n) in names.iter().enumerate() {
            let id = db.image_id(n).unwrap().unwrap();
            assert_eq!(id, 2 + i as u32, "{n}");
            let k = db.read_keypoints(id).unwrap().unwrap();
            assert_eq!(k.xy(0), (i as f32, i as f32), "{n} keeps its keypoints");
        }
        assert_eq!(db.image_id("ref/000.png").unwrap(), Some(1));
        // A new image continues after the last id.
        assert_eq!(db.add_image("f/003.png", 1).unwrap(), 5);
        // Images with matches are refused.
        db.write_matches(1, 2, &[(0, 0)]).unwrap();
        assert!(db
            .renumber_images_in_order(&names[..2].iter().rev().cloned().collect::<Vec<_>>())
            .is_err());
    }

    #[test]
    fn keypoints_counted_by_scale() {
        let d = tempfile::tempdir().unwrap();
        let mut db = Database::open(&schema_db(d.path())).unwrap();
        let cam = Camera::new(CameraModel::Pinhole, 100, 100, vec![80.0, 80.0, 50.0, 50.0]);
        assert_eq!(db.mean_keypoints_at_scale(1.8).unwrap(), None, "no images");
        // Affine shapes of scale 1 and 2 (rotated by 30°: the determinant is what counts),
        // and a 4-column keypoint of scale 3.
        let (c30, s30) = (30f32.to_radians().cos(), 30f32.to_radians().sin());
        let affine = |s: f32| [1.0, 1.0, s * c30, -s * s30, s * s30, s * c30];
        db.transaction(|db| {
            let c = db.add_camera(&cam, true)?;
            let a = db.add_image("a.png", c)?;
            let rows: Vec<f32> = [affine(1.0), affine(2.0), affine(2.0)].concat();
            db.write_keypoints(a, &Keypoints::new(6, rows).unwrap())?;
            let b = db.add_image("b.png", c)?;
            db.write_keypoints(b, &Keypoints::new(4, vec![5.0, 5.0, 3.0, 0.1]).unwrap())?;
            db.add_image("no_keypoints.png", c)?;
            Ok(())
        })
        .unwrap();
        assert_eq!(db.mean_keypoints_at_scale(1.8).unwrap(), Some(1.5));
        assert_eq!(db.mean_keypoints_at_scale(0.5).unwrap(), Some(2.0));
        assert_eq!(db.mean_keypoints_at_scale(2.5).unwrap(), Some(0.5));
        db.transaction(|db| {
            let id = db.add_image("xy.png", 1)?;
            db.write_keypoints(id, &Keypoints::from_xy([(1.0, 1.0)]))
        })
        .unwrap();
        assert_eq!(db.mean_keypoints_at_scale(1.8).unwrap(), None, "no scale");
    }

    #[test]
    fn matches_are_stored_smaller_id_first() {
        let d = tempfile::tempdir().unwrap();
        let mut db = Database::open(&schema_db(d.path())).unwrap();
        let cam = Camera::new(CameraModel::Pinhole, 100, 100, vec![80.0, 80.0, 50.0, 50.0]);
        let (a, b) = db
            .transaction(|db| {
                let c = db.add_camera(&cam, true)?;
                Ok((db.add_image("x/000.png", c)?, db.add_image("x/001.png", c)?))
            })
            .unwrap();
        assert_eq!(db.camera(1).unwrap().unwrap(), (cam, true));
        assert_eq!(db.image_id("x/001.png").unwrap(), Some(b));
        // Written as (b, a): stored swapped, read back either way round.
        db.write_matches(b, a, &[(10, 1), (11, 2)]).unwrap();
        assert_eq!(
            db.read_matches(a, b).unwrap().unwrap(),
            vec![(1, 10), (2, 11)]
        );
        assert_eq!(
            db.read_matches(b, a).unwrap().unwrap(),
            vec![(10, 1), (11, 2)]
        );
        let k = Keypoints::from_xy([(0.5, 0.5), (99.5, 10.25)]);
        db.write_keypoints(a, &k).unwrap();
        assert_eq!(db.read_keypoints(a).unwrap().unwrap(), k);
        let desc = Descriptors {
            dim: 128,
            data: (0..256).map(|i| i as u8).collect(),
        };
        db.write_descriptors(a, &desc).unwrap();
        assert_eq!(db.read_descriptors(a).unwrap().unwrap(), desc);
        assert!(db.read_keypoints(b).unwrap().is_none());
    }

    #[test]
    fn non_colmap_file_is_an_input_error() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.db");
        Connection::open(&p)
            .unwrap()
            .execute_batch("CREATE TABLE t(a);")
            .unwrap();
        let e = Database::open(&p).err().unwrap();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("not a COLMAP database"), "{e}");
    }
}
