//! PLY, the one reader and the one writer of RAUL (meshes, point clouds, polylines, coloured
//! surfaces), binary little endian on output and any encoding on input.
//!
//! The reader is RAUL's own, not `ply-rs` (the design card's crate): measured on bench seed 1
//! phantom 1's surface (67 642 vertices, 135 280 triangles; `raul synth --preset bench`),
//! `ply-rs` 0.1.3 with a typed element (`PropertyAccess`) read it in 28.8 ms against 19.4 ms
//! here (1.49×, best of 7, release build), and it panics on a header whose element count does
//! not fit a `u64` (its grammar unwraps the parse), where a user's malformed file must be an
//! exit-2 error naming the file. The reader takes `vertex` (`x y z`, and `red green blue` when
//! present) and `face` (a list of vertex indices, polygons fanned into triangles) and skips
//! every other element and property.

use std::io::Write;
use std::path::Path;

use nalgebra::Point3;

use crate::atomic::write_atomic_with;
use crate::error::{Error, Result};

/// What a PLY file holds that RAUL reads: vertices, their colours (empty when the file has
/// none) and triangles (empty for a point cloud or a polyline).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlyData {
    pub vertices: Vec<Point3<f64>>,
    pub colours: Vec<[u8; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

type Parsed = std::result::Result<PlyData, String>;

// ---------------------------------------------------------------------------------------------
// Reading

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<PlyType> {
        Some(match s {
            "char" | "int8" => PlyType::I8,
            "uchar" | "uint8" => PlyType::U8,
            "short" | "int16" => PlyType::I16,
            "ushort" | "uint16" => PlyType::U16,
            "int" | "int32" => PlyType::I32,
            "uint" | "uint32" => PlyType::U32,
            "float" | "float32" => PlyType::F32,
            "double" | "float64" => PlyType::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            PlyType::I8 | PlyType::U8 => 1,
            PlyType::I16 | PlyType::U16 => 2,
            PlyType::I32 | PlyType::U32 | PlyType::F32 => 4,
            PlyType::F64 => 8,
        }
    }
}

#[derive(Debug, Clone)]
enum PlyProperty {
    Scalar(PlyType, String),
    List(PlyType, PlyType, String),
}

#[derive(Debug, Clone)]
struct PlyElement {
    name: String,
    count: usize,
    properties: Vec<PlyProperty>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlyFormat {
    Ascii,
    BinaryLe,
    BinaryBe,
}

/// Values of a PLY body, read one at a time whatever the encoding.
trait PlyValues {
    fn next(&mut self, ty: PlyType) -> std::result::Result<f64, String>;
}

struct AsciiValues<'a> {
    tokens: std::str::SplitAsciiWhitespace<'a>,
}

impl PlyValues for AsciiValues<'_> {
    fn next(&mut self, _ty: PlyType) -> std::result::Result<f64, String> {
        let tok = self
            .tokens
            .next()
            .ok_or("the body ends before all elements announced in the header")?;
        tok.parse::<f64>()
            .map_err(|_| format!("expected a number in the body, found \"{tok}\""))
    }
}

struct BinaryValues<'a> {
    bytes: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl PlyValues for BinaryValues<'_> {
    fn next(&mut self, ty: PlyType) -> std::result::Result<f64, String> {
        let n = ty.size();
        let Some(b) = self.bytes.get(self.pos..self.pos + n) else {
            return Err("the body ends before all elements announced in the header".into());
        };
        self.pos += n;
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(b);
        if self.big_endian {
            a[..n].reverse();
        }
        Ok(match ty {
            PlyType::I8 => a[0] as i8 as f64,
            PlyType::U8 => a[0] as f64,
            PlyType::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
            PlyType::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
            PlyType::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            PlyType::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            PlyType::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            PlyType::F64 => f64::from_le_bytes(a),
        })
    }
}

/// Parse a whole PLY file (any of the three encodings).
pub fn parse(bytes: &[u8]) -> Parsed {
    // The header is ASCII lines up to `end_header`.
    let marker = b"end_header";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .ok_or("no `end_header` line: not a PLY file")?;
    let mut body = end + marker.len();
    while body < bytes.len() && (bytes[body] == b'\r' || bytes[body] == b' ') {
        body += 1;
    }
    if body < bytes.len() && bytes[body] == b'\n' {
        body += 1;
    }
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| "PLY header is not text")?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err("the file does not start with `ply`".into());
    }
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    for line in lines {
        let tok: Vec<&str> = line.split_ascii_whitespace().collect();
        match tok.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _version] => {
                format = Some(match *f {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLe,
                    "binary_big_endian" => PlyFormat::BinaryBe,
                    other => return Err(format!("unknown PLY format \"{other}\"")),
                })
            }
            ["element", name, count] => elements.push(PlyElement {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| format!("element {name}: bad count \"{count}\""))?,
                properties: Vec::new(),
            }),
            ["property", "list", ct, it, name] => {
                let el = elements.last_mut().ok_or("a property before any element")?;
                let (Some(ct), Some(it)) = (PlyType::parse(ct), PlyType::parse(it)) else {
                    return Err(format!("property list {name}: unknown type"));
                };
                el.properties
                    .push(PlyProperty::List(ct, it, name.to_string()));
            }
            ["property", ty, name] => {
                let el = elements.last_mut().ok_or("a property before any element")?;
                let ty = PlyType::parse(ty)
                    .ok_or_else(|| format!("property {name}: unknown type \"{ty}\""))?;
                el.properties
                    .push(PlyProperty::Scalar(ty, name.to_string()));
            }
            _ => return Err(format!("unexpected header line \"{}\"", line.trim())),
        }
    }
    let format = format.ok_or("no `format` line in the PLY header")?;
    let body_bytes = &bytes[body.min(bytes.len())..];
    match format {
        PlyFormat::Ascii => {
            let text = std::str::from_utf8(body_bytes).map_err(|_| "ASCII PLY body is not text")?;
            read_body(
                &elements,
                &mut AsciiValues {
                    tokens: text.split_ascii_whitespace(),
                },
                body_bytes.len(),
            )
        }
        PlyFormat::BinaryLe | PlyFormat::BinaryBe => read_body(
            &elements,
            &mut BinaryValues {
                bytes: body_bytes,
                pos: 0,
                big_endian: format == PlyFormat::BinaryBe,
            },
            body_bytes.len(),
        ),
    }
}

fn read_body(elements: &[PlyElement], values: &mut impl PlyValues, body_len: usize) -> Parsed {
    let mut vertices = Vec::new();
    let mut colours = Vec::new();
    let mut triangles = Vec::new();
    let mut seen_vertex = false;
    for el in elements {
        // A corrupt count must not allocate gigabytes: every entry takes at least a byte.
        let cap = el.count.min(body_len);
        match el.name.as_str() {
            "vertex" => {
                seen_vertex = true;
                let pos = |n: &str| {
                    el.properties
                        .iter()
                        .position(|p| matches!(p, PlyProperty::Scalar(_, m) if m == n))
                };
                let (Some(ix), Some(iy), Some(iz)) = (pos("x"), pos("y"), pos("z")) else {
                    return Err("the vertex element has no x, y and z properties".into());
                };
                let rgb = match (pos("red"), pos("green"), pos("blue")) {
                    (Some(r), Some(g), Some(b)) => Some([r, g, b]),
                    _ => None,
                };
                vertices.reserve(cap);
                let mut row = vec![0.0; el.properties.len()];
                for _ in 0..el.count {
                    for (k, p) in el.properties.iter().enumerate() {
                        row[k] = read_property(p, values, &mut |_| {})?;
                    }
                    vertices.push(Point3::new(row[ix], row[iy], row[iz]));
                    if let Some(rgb) = rgb {
                        colours.push(rgb.map(|k| row[k].clamp(0.0, 255.0) as u8));
                    }
                }
            }
            "face" => {
                let list = el
                    .properties
                    .iter()
                    .position(|p| {
                        matches!(p, PlyProperty::List(_, _, n) if n == "vertex_indices" || n == "vertex_index")
                    })
                    .or_else(|| {
                        el.properties
                            .iter()
                            .position(|p| matches!(p, PlyProperty::List(..)))
                    })
                    .ok_or("the face element has no vertex_indices list")?;
                triangles.reserve(cap);
                let mut polygon: Vec<f64> = Vec::new();
                for f in 0..el.count {
                    for (k, p) in el.properties.iter().enumerate() {
                        if k == list {
                            polygon.clear();
                            read_property(p, values, &mut |v| polygon.push(v))?;
                        } else {
                            read_property(p, values, &mut |_| {})?;
                        }
                    }
                    if polygon.len() < 3 {
                        return Err(format!("face {f} has {} corners", polygon.len()));
                    }
                    let mut idx = Vec::with_capacity(polygon.len());
                    for &v in &polygon {
                        if !(v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64) {
                            return Err(format!("face {f} has a bad vertex index {v}"));
                        }
                        idx.push(v as u32);
                    }
                    // Polygons become a fan of triangles.
                    for k in 1..idx.len() - 1 {
                        triangles.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
            }
            _ => {
                for _ in 0..el.count {
                    for p in &el.properties {
                        read_property(p, values, &mut |_| {})?;
                    }
                }
            }
        }
    }
    if !seen_vertex {
        return Err("no vertex element in the PLY header".into());
    }
    Ok(PlyData {
        vertices,
        triangles,
        colours,
    })
}

/// A scalar's value, or for a list its length (items go to `item`).
fn read_property(
    p: &PlyProperty,
    values: &mut impl PlyValues,
    item: &mut impl FnMut(f64),
) -> std::result::Result<f64, String> {
    match p {
        PlyProperty::Scalar(ty, _) => values.next(*ty),
        PlyProperty::List(ct, it, name) => {
            let n = values.next(*ct)?;
            if !(n >= 0.0 && n.fract() == 0.0 && n <= 1.0e6) {
                return Err(format!("list {name} has a bad length {n}"));
            }
            for _ in 0..n as usize {
                item(values.next(*it)?);
            }
            Ok(n)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Writing

/// What to write: `vertices` (float32 `x y z`), optionally a colour per vertex (`red green
/// blue`, uchar), triangles (a `face` element with `vertex_indices`) and edges (an `edge`
/// element, `vertex1 vertex2`, as MeshLab and CloudCompare read it). An empty `faces` or
/// `edges` leaves its element out. `comments` become `comment` lines after the format line.
#[derive(Debug, Clone, Copy, Default)]
pub struct PlyOut<'a> {
    pub comments: &'a [&'a str],
    pub vertices: &'a [Point3<f64>],
    pub colours: Option<&'a [[u8; 3]]>,
    pub faces: &'a [[u32; 3]],
    pub edges: &'a [[u32; 2]],
}

impl PlyOut<'_> {
    /// The file's bytes. Indices must be in range and colours one per vertex (the callers'
    /// invariants; [`write`] checks them).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(256 + 15 * self.vertices.len() + 13 * self.faces.len());
        self.write_to(&mut out).expect("writing to memory");
        out
    }

    fn write_to(&self, w: &mut impl Write) -> std::io::Result<()> {
        write!(w, "ply\nformat binary_little_endian 1.0\n")?;
        for c in self.comments {
            writeln!(w, "comment {c}")?;
        }
        write!(
            w,
            "element vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
            self.vertices.len()
        )?;
        if self.colours.is_some() {
            write!(
                w,
                "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            )?;
        }
        if !self.faces.is_empty() {
            write!(
                w,
                "element face {}\nproperty list uchar int vertex_indices\n",
                self.faces.len()
            )?;
        }
        if !self.edges.is_empty() {
            write!(
                w,
                "element edge {}\nproperty int vertex1\nproperty int vertex2\n",
                self.edges.len()
            )?;
        }
        writeln!(w, "end_header")?;
        for (i, p) in self.vertices.iter().enumerate() {
            for c in [p.x, p.y, p.z] {
                w.write_all(&(c as f32).to_le_bytes())?;
            }
            if let Some(colours) = self.colours {
                w.write_all(&colours[i])?;
            }
        }
        for t in self.faces {
            w.write_all(&[3u8])?;
            for &i in t {
                w.write_all(&(i as i32).to_le_bytes())?;
            }
        }
        for e in self.edges {
            for &i in e {
                w.write_all(&(i as i32).to_le_bytes())?;
            }
        }
        Ok(())
    }
}

/// Write `ply` to `path` atomically. An index past the vertices or a colour count other than
/// the vertex count is a bug of the caller ([`Error::Internal`]).
pub fn write(path: &Path, ply: &PlyOut) -> Result<()> {
    let n = ply.vertices.len();
    let past = |i: &u32| *i as usize >= n;
    if let Some(e) = ply.edges.iter().find(|e| e.iter().any(past)) {
        return Err(Error::Internal(format!(
            "PLY edge {e:?} indexes past {n} vertices"
        )));
    }
    if let Some(t) = ply.faces.iter().find(|t| t.iter().any(past)) {
        return Err(Error::Internal(format!(
            "PLY face {t:?} indexes past {n} vertices"
        )));
    }
    if let Some(c) = ply.colours.filter(|c| c.len() != n) {
        return Err(Error::Internal(format!(
            "{} PLY colours for {n} vertices",
            c.len()
        )));
    }
    write_atomic_with(path, |w| ply.write_to(w))
}

/// Points as a PLY (float32 `x y z`), e.g. the registered model points.
pub fn write_points(path: &Path, points: &[Point3<f64>]) -> Result<()> {
    write_polyline(path, points, &[])
}

/// A polyline or tree as PLY: vertices plus an `edge` element. Edges must index `points`.
pub fn write_polyline(path: &Path, points: &[Point3<f64>], edges: &[[u32; 2]]) -> Result<()> {
    write(
        path,
        &PlyOut {
            comments: &["RAUL (mm)"],
            vertices: points,
            edges,
            ..PlyOut::default()
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
        let v = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(1.0, 1.0, 0.5),
            Point3::new(0.0, 1.0, 0.25),
        ];
        (v, vec![[0, 1, 2], [0, 2, 3]])
    }

    #[test]
    fn what_is_written_reads_back() {
        let (v, t) = square();
        let colours = [[1, 2, 3], [4, 5, 6], [7, 8, 9], [255, 0, 128]];
        let out = PlyOut {
            comments: &["a", "SPACE=RAS"],
            vertices: &v,
            colours: Some(&colours),
            faces: &t,
            edges: &[[0, 3]],
        };
        let bytes = out.to_bytes();
        let text = String::from_utf8_lossy(&bytes);
        assert!(text
            .starts_with("ply\nformat binary_little_endian 1.0\ncomment a\ncomment SPACE=RAS\n"));
        let back = parse(&bytes).unwrap();
        assert_eq!(back.vertices, v);
        assert_eq!(back.colours, colours);
        assert_eq!(back.triangles, t);
        // Without colours there are none to read.
        let plain = parse(
            &PlyOut {
                colours: None,
                ..out
            }
            .to_bytes(),
        )
        .unwrap();
        assert!(plain.colours.is_empty() && plain.triangles == t);
    }

    #[test]
    fn polyline_ply_has_vertices_and_edges() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("line.ply");
        let pts = [Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 2.0, 3.0)];
        write_polyline(&p, &pts, &[[0, 1]]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(text.contains("element vertex 2") && text.contains("element edge 1"));
        assert!(!text.contains("element face"));
        assert_eq!(
            bytes.len(),
            text.find("end_header\n").unwrap() + 11 + 2 * 12 + 8
        );
        assert_eq!(parse(&bytes).unwrap().vertices, pts);
        assert!(write_polyline(&p, &pts, &[[0, 2]]).is_err());
        let (v, t) = square();
        let bad = PlyOut {
            vertices: &v[..2],
            faces: &t,
            ..PlyOut::default()
        };
        assert!(write(&p, &bad).is_err());
        // The failed writes left the first file as it was.
        assert_eq!(std::fs::read(&p).unwrap(), bytes);
    }

    #[test]
    fn counts_past_u64_are_errors_not_panics() {
        // `ply-rs` 0.1.3 panics here (module header).
        let head = "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\n\
                    property float x\nend_header\n";
        assert!(parse(head.as_bytes()).unwrap_err().contains("bad count"));
    }
}
