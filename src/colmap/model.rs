//! COLMAP sparse models (`cameras`, `images`, `points3D`) in `.bin` and `.txt`, as COLMAP 3.8
//! reads and writes them (`src/base/reconstruction.cc`). Values are kept exactly as stored
//! (raw `qvec`/`tvec`), so a model survives a round trip through COLMAP bit for bit.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::Path;

use nalgebra::Point3;

use crate::atomic::write_atomic_with;
use crate::colmap::camera::{Camera, CameraModel};
use crate::error::{io_err, Error, Result};
use crate::geometry::pose::WorldToCamera;

/// A 2-D observation in a registered image; `point3d_id` is `None` if it has no 3-D point.
#[derive(Debug, Clone, PartialEq)]
pub struct Point2D {
    pub xy: [f64; 2],
    pub point3d_id: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub image_id: u32,
    /// World-to-camera rotation (w, x, y, z), as stored.
    pub qvec: [f64; 4],
    /// World-to-camera translation, as stored.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    pub points2d: Vec<Point2D>,
}

impl Image {
    pub fn world_to_camera(&self) -> WorldToCamera {
        WorldToCamera::from_colmap(self.qvec, self.tvec)
    }

    pub fn set_world_to_camera(&mut self, pose: &WorldToCamera) {
        (self.qvec, self.tvec) = pose.to_colmap();
    }

    pub fn center(&self) -> Point3<f64> {
        self.world_to_camera().center()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    /// `(image_id, point2D_idx)` of every observation.
    pub track: Vec<(u32, u32)>,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reconstruction {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, Image>,
    pub points3d: BTreeMap<u64, Point3D>,
}

const NO_POINT: u64 = u64::MAX;

impl Reconstruction {
    /// Read a model folder: binary if all three `.bin` files exist (as COLMAP prefers), else text.
    pub fn read(dir: &Path) -> Result<Reconstruction> {
        let has = |ext: &str| {
            ["cameras", "images", "points3D"]
                .iter()
                .all(|n| dir.join(format!("{n}.{ext}")).is_file())
        };
        if has("bin") {
            Self::read_bin(dir)
        } else if has("txt") {
            Self::read_txt(dir)
        } else {
            Err(Error::input(
                dir,
                "not a COLMAP model (expected cameras, images and points3D as .bin or .txt)",
            ))
        }
    }

    pub fn image_by_name(&self, name: &str) -> Option<&Image> {
        self.images.values().find(|i| i.name == name)
    }

    // ---- binary ----

    pub fn read_bin(dir: &Path) -> Result<Reconstruction> {
        let mut rec = Reconstruction::default();

        let p = dir.join("cameras.bin");
        let mut r = Reader::open(&p)?;
        for _ in 0..r.u64()? {
            let id = r.u32()?;
            let model_id = r.i32()?;
            let model = CameraModel::from_id(model_id)
                .ok_or_else(|| r.bad(&format!("unknown camera model id {model_id}")))?;
            let (w, h) = (r.u64()? as u32, r.u64()? as u32);
            let params = (0..model.num_params())
                .map(|_| r.f64())
                .collect::<Result<Vec<_>>>()?;
            rec.cameras.insert(id, Camera::new(model, w, h, params));
        }
        r.finish()?;

        let p = dir.join("images.bin");
        let mut r = Reader::open(&p)?;
        for _ in 0..r.u64()? {
            let image_id = r.u32()?;
            let qvec = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
            let tvec = [r.f64()?, r.f64()?, r.f64()?];
            let camera_id = r.u32()?;
            let name = r.cstring()?;
            let n = r.u64()?;
            let mut points2d = Vec::with_capacity(n.min(1 << 20) as usize);
            for _ in 0..n {
                let xy = [r.f64()?, r.f64()?];
                let id = r.u64()?;
                points2d.push(Point2D {
                    xy,
                    point3d_id: (id != NO_POINT).then_some(id),
                });
            }
            rec.images.insert(
                image_id,
                Image {
                    image_id,
                    qvec,
                    tvec,
                    camera_id,
                    name,
                    points2d,
                },
            );
        }
        r.finish()?;

        let p = dir.join("points3D.bin");
        let mut r = Reader::open(&p)?;
        for _ in 0..r.u64()? {
            let id = r.u64()?;
            let xyz = [r.f64()?, r.f64()?, r.f64()?];
            let rgb = [r.u8()?, r.u8()?, r.u8()?];
            let error = r.f64()?;
            let n = r.u64()?;
            let mut track = Vec::with_capacity(n.min(1 << 20) as usize);
            for _ in 0..n {
                track.push((r.u32()?, r.u32()?));
            }
            rec.points3d.insert(
                id,
                Point3D {
                    xyz,
                    rgb,
                    error,
                    track,
                },
            );
        }
        r.finish()?;
        Ok(rec)
    }

    /// Write `cameras.bin`, `images.bin`, `points3D.bin` into `dir` (each atomically).
    pub fn write_bin(&self, dir: &Path) -> Result<()> {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        write_atomic_with(&dir.join("cameras.bin"), |w| {
            w.write_all(&(self.cameras.len() as u64).to_le_bytes())?;
            for (id, c) in &self.cameras {
                w.write_all(&id.to_le_bytes())?;
                w.write_all(&c.model.id().to_le_bytes())?;
                w.write_all(&u64::from(c.width).to_le_bytes())?;
                w.write_all(&u64::from(c.height).to_le_bytes())?;
                for p in &c.params {
                    w.write_all(&p.to_le_bytes())?;
                }
            }
            Ok(())
        })?;
        write_atomic_with(&dir.join("images.bin"), |w| {
            w.write_all(&(self.images.len() as u64).to_le_bytes())?;
            for (id, im) in &self.images {
                w.write_all(&id.to_le_bytes())?;
                for v in im.qvec.iter().chain(&im.tvec) {
                    w.write_all(&v.to_le_bytes())?;
                }
                w.write_all(&im.camera_id.to_le_bytes())?;
                w.write_all(im.name.as_bytes())?;
                w.write_all(&[0])?;
                w.write_all(&(im.points2d.len() as u64).to_le_bytes())?;
                for p in &im.points2d {
                    w.write_all(&p.xy[0].to_le_bytes())?;
                    w.write_all(&p.xy[1].to_le_bytes())?;
                    w.write_all(&p.point3d_id.unwrap_or(NO_POINT).to_le_bytes())?;
                }
            }
            Ok(())
        })?;
        write_atomic_with(&dir.join("points3D.bin"), |w| {
            w.write_all(&(self.points3d.len() as u64).to_le_bytes())?;
            for (id, p) in &self.points3d {
                w.write_all(&id.to_le_bytes())?;
                for v in &p.xyz {
                    w.write_all(&v.to_le_bytes())?;
                }
                w.write_all(&p.rgb)?;
                w.write_all(&p.error.to_le_bytes())?;
                w.write_all(&(p.track.len() as u64).to_le_bytes())?;
                for (i, j) in &p.track {
                    w.write_all(&i.to_le_bytes())?;
                    w.write_all(&j.to_le_bytes())?;
                }
            }
            Ok(())
        })
    }

    // ---- text ----

    pub fn read_txt(dir: &Path) -> Result<Reconstruction> {
        let mut rec = Reconstruction::default();

        let p = dir.join("cameras.txt");
        let text = fs::read_to_string(&p).map_err(io_err(&p))?;
        for (n, line) in data_lines(&text) {
            let bad = |what: &str| Error::input(&p, format!("line {n}: {what}"));
            let f: Vec<&str> = line.split(' ').filter(|s| !s.is_empty()).collect();
            if f.len() < 4 {
                return Err(bad("expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..."));
            }
            let model = CameraModel::from_name(f[1])
                .ok_or_else(|| bad(&format!("unknown camera model {}", f[1])))?;
            let params: Vec<f64> = f[4..]
                .iter()
                .map(|s| s.parse())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| bad("bad parameter"))?;
            if params.len() != model.num_params() {
                return Err(bad("wrong number of parameters for the model"));
            }
            rec.cameras.insert(
                f[0].parse().map_err(|_| bad("bad camera id"))?,
                Camera::new(
                    model,
                    f[2].parse().map_err(|_| bad("bad width"))?,
                    f[3].parse().map_err(|_| bad("bad height"))?,
                    params,
                ),
            );
        }

        let p = dir.join("images.txt");
        let text = fs::read_to_string(&p).map_err(io_err(&p))?;
        let mut lines = text.lines().enumerate();
        while let Some((n, line)) = lines.next() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |what: &str| Error::input(&p, format!("line {}: {what}", n + 1));
            let f: Vec<&str> = line.split(' ').collect();
            if f.len() != 10 {
                return Err(bad("expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"));
            }
            let num = |i: usize| f[i].parse::<f64>().map_err(|_| bad("bad number"));
            let image_id: u32 = f[0].parse().map_err(|_| bad("bad image id"))?;
            // The POINTS2D line follows directly and may be empty.
            let points_line = lines.next().map(|(_, l)| l.trim()).unwrap_or("");
            let vals: Vec<&str> = points_line.split(' ').filter(|s| !s.is_empty()).collect();
            if !vals.len().is_multiple_of(3) {
                return Err(bad("POINTS2D line must hold X Y POINT3D_ID triples"));
            }
            let mut points2d = Vec::with_capacity(vals.len() / 3);
            for c in vals.chunks_exact(3) {
                let x = c[0].parse().map_err(|_| bad("bad point x"))?;
                let y = c[1].parse().map_err(|_| bad("bad point y"))?;
                let id: i64 = c[2].parse().map_err(|_| bad("bad POINT3D_ID"))?;
                points2d.push(Point2D {
                    xy: [x, y],
                    point3d_id: (id >= 0).then_some(id as u64),
                });
            }
            rec.images.insert(
                image_id,
                Image {
                    image_id,
                    qvec: [num(1)?, num(2)?, num(3)?, num(4)?],
                    tvec: [num(5)?, num(6)?, num(7)?],
                    camera_id: f[8].parse().map_err(|_| bad("bad camera id"))?,
                    name: f[9].to_string(),
                    points2d,
                },
            );
        }

        let p = dir.join("points3D.txt");
        let text = fs::read_to_string(&p).map_err(io_err(&p))?;
        for (n, line) in data_lines(&text) {
            let bad = |what: &str| Error::input(&p, format!("line {n}: {what}"));
            let f: Vec<&str> = line.split(' ').filter(|s| !s.is_empty()).collect();
            if f.len() < 8 || !(f.len() - 8).is_multiple_of(2) {
                return Err(bad(
                    "expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...",
                ));
            }
            let num = |i: usize| f[i].parse::<f64>().map_err(|_| bad("bad number"));
            let byte = |i: usize| f[i].parse::<u8>().map_err(|_| bad("bad colour"));
            let track = f[8..]
                .chunks_exact(2)
                .map(|c| {
                    Ok((
                        c[0].parse().map_err(|_| bad("bad IMAGE_ID"))?,
                        c[1].parse().map_err(|_| bad("bad POINT2D_IDX"))?,
                    ))
                })
                .collect::<Result<Vec<(u32, u32)>>>()?;
            rec.points3d.insert(
                f[0].parse().map_err(|_| bad("bad point id"))?,
                Point3D {
                    xyz: [num(1)?, num(2)?, num(3)?],
                    rgb: [byte(4)?, byte(5)?, byte(6)?],
                    error: num(7)?,
                    track,
                },
            );
        }
        Ok(rec)
    }

    /// Write the text model (single spaces, no spaces in names: COLMAP's parser needs both).
    pub fn write_txt(&self, dir: &Path) -> Result<()> {
        if let Some(im) = self
            .images
            .values()
            .find(|i| i.name.contains(char::is_whitespace))
        {
            return Err(Error::Internal(format!(
                "image name {:?} has whitespace; COLMAP text models cannot hold it",
                im.name
            )));
        }
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        write_atomic_with(&dir.join("cameras.txt"), |w| {
            writeln!(w, "# Camera list with one line of data per camera:")?;
            writeln!(w, "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]")?;
            writeln!(w, "# Number of cameras: {}", self.cameras.len())?;
            for (id, c) in &self.cameras {
                write!(w, "{id} {} {} {}", c.model.name(), c.width, c.height)?;
                for p in &c.params {
                    write!(w, " {p}")?;
                }
                writeln!(w)?;
            }
            Ok(())
        })?;
        write_atomic_with(&dir.join("images.txt"), |w| {
            writeln!(w, "# Image list with two lines of data per image:")?;
            writeln!(
                w,
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"
            )?;
            writeln!(w, "#   POINTS2D[] as (X, Y, POINT3D_ID)")?;
            writeln!(w, "# Number of images: {}", self.images.len())?;
            for (id, im) in &self.images {
                let [qw, qx, qy, qz] = im.qvec;
                let [tx, ty, tz] = im.tvec;
                writeln!(
                    w,
                    "{id} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}",
                    im.camera_id, im.name
                )?;
                let mut first = true;
                for p in &im.points2d {
                    if !first {
                        write!(w, " ")?;
                    }
                    first = false;
                    match p.point3d_id {
                        Some(pid) => write!(w, "{} {} {pid}", p.xy[0], p.xy[1])?,
                        None => write!(w, "{} {} -1", p.xy[0], p.xy[1])?,
                    }
                }
                writeln!(w)?;
            }
            Ok(())
        })?;
        write_atomic_with(&dir.join("points3D.txt"), |w| {
            writeln!(w, "# 3D point list with one line of data per point:")?;
            writeln!(
                w,
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"
            )?;
            writeln!(w, "# Number of points: {}", self.points3d.len())?;
            for (id, p) in &self.points3d {
                let [x, y, z] = p.xyz;
                let [r, g, b] = p.rgb;
                write!(w, "{id} {x} {y} {z} {r} {g} {b} {}", p.error)?;
                for (i, j) in &p.track {
                    write!(w, " {i} {j}")?;
                }
                writeln!(w)?;
            }
            Ok(())
        })
    }
}

/// Non-empty, non-comment lines with 1-based line numbers.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// A little-endian cursor over a whole file, with errors that name it.
struct Reader<'p> {
    path: &'p Path,
    data: Vec<u8>,
    pos: usize,
}

impl<'p> Reader<'p> {
    fn open(path: &'p Path) -> Result<Self> {
        Ok(Reader {
            path,
            data: fs::read(path).map_err(io_err(path))?,
            pos: 0,
        })
    }

    fn bad(&self, what: &str) -> Error {
        Error::input(
            self.path,
            format!("corrupt COLMAP model file at byte {}: {what}", self.pos),
        )
    }

    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        let end = self.pos + N;
        if end > self.data.len() {
            return Err(self.bad("unexpected end of file"));
        }
        let mut b = [0u8; N];
        b.copy_from_slice(&self.data[self.pos..end]);
        self.pos = end;
        Ok(b)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        self.take().map(u32::from_le_bytes)
    }
    fn i32(&mut self) -> Result<i32> {
        self.take().map(i32::from_le_bytes)
    }
    fn u64(&mut self) -> Result<u64> {
        self.take().map(u64::from_le_bytes)
    }
    fn f64(&mut self) -> Result<f64> {
        self.take().map(f64::from_le_bytes)
    }

    fn cstring(&mut self) -> Result<String> {
        let rest = &self.data[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| self.bad("unterminated image name"))?;
        let s = String::from_utf8_lossy(&rest[..end]).into_owned();
        self.pos += end + 1;
        Ok(s)
    }

    fn finish(&self) -> Result<()> {
        if self.pos != self.data.len() {
            return Err(self.bad("trailing bytes"));
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small model with every kind of value (no point, several cameras, empty images).
    pub fn sample() -> Reconstruction {
        let mut r = Reconstruction::default();
        r.cameras.insert(
            1,
            Camera::new(
                CameraModel::Opencv,
                320,
                240,
                vec![200.5, 201.25, 160.0, 120.0, -0.1, 0.01, 1e-4, -2e-4],
            ),
        );
        r.cameras.insert(
            3,
            Camera::new(
                CameraModel::SimpleRadial,
                100,
                100,
                vec![90.0, 50.0, 50.0, 0.001],
            ),
        );
        r.images.insert(
            2,
            Image {
                image_id: 2,
                qvec: [0.9, 0.1, -0.2, 0.3],
                tvec: [1.0 / 3.0, -2.5, 1e-17],
                camera_id: 1,
                name: "reference/000001.png".into(),
                points2d: vec![
                    Point2D {
                        xy: [10.5, 20.25],
                        point3d_id: Some(7),
                    },
                    Point2D {
                        xy: [0.1, 0.2],
                        point3d_id: None,
                    },
                ],
            },
        );
        r.images.insert(
            5,
            Image {
                image_id: 5,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.0, 0.0, 0.0],
                camera_id: 3,
                name: "q/000000.png".into(),
                points2d: vec![],
            },
        );
        r.points3d.insert(
            7,
            Point3D {
                xyz: [1.0, 2.0, std::f64::consts::PI],
                rgb: [255, 0, 12],
                error: 0.5,
                track: vec![(2, 0)],
            },
        );
        r
    }

    #[test]
    fn bin_and_txt_round_trip() {
        let d = tempfile::tempdir().unwrap();
        let r = sample();
        r.write_bin(&d.path().join("b")).unwrap();
        assert_eq!(Reconstruction::read(&d.path().join("b")).unwrap(), r);
        r.write_txt(&d.path().join("t")).unwrap();
        assert_eq!(Reconstruction::read(&d.path().join("t")).unwrap(), r);
    }

    #[test]
    fn truncated_bin_is_an_input_error() {
        let d = tempfile::tempdir().unwrap();
        sample().write_bin(d.path()).unwrap();
        let p = d.path().join("images.bin");
        let bytes = fs::read(&p).unwrap();
        fs::write(&p, &bytes[..bytes.len() - 3]).unwrap();
        let e = Reconstruction::read(d.path()).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("images.bin"), "{e}");
    }
}
