//! CT labelmaps and 3D Slicer segmentations: NRRD (`.nrrd`, `.seg.nrrd`, `.nhdr` with its
//! data file) and NIfTI-1 (`.nii`, `.nii.gz`, through the `nifti` crate), read into one voxel
//! grid of integer labels with its voxel-to-patient geometry (spacing, direction, origin).
//!
//! Geometry: `ijk_to_mm` maps a voxel index (i fastest in `values`) to the voxel centre in mm,
//! always returned in RAS (3D Slicer's frame) whatever the file's own frame: NRRD's `space`
//! (LPS, RAS or any of the other six `left/right-anterior/posterior-superior/inferior`
//! combinations; a file without `space` is taken as LPS, as ITK and Slicer do), NIfTI's sform
//! (if its code is set) else qform else the bare voxel sizes — all in RAS by NIfTI's definition.
//! Segments: Slicer's `Segment<N>_Name / _LabelValue / _Layer` header fields; a 4-D `.seg.nrrd`
//! (one labelmap layer per segment layer, the list axis first) keeps every layer.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point3, Vector3};

use crate::config::AnatomicalFrame;
use crate::error::{Error, Result};

/// A named segment of a Slicer segmentation (`.seg.nrrd`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Segment {
    pub name: String,
    /// Its value in its layer.
    pub label: i64,
    /// Its layer (0 for a 3-D file).
    pub layer: usize,
}

/// A labelmap: `layers` grids of `size` voxels (i fastest), voxel centres at
/// `direction * (i, j, k) + origin` (mm, RAS).
#[derive(Debug, Clone)]
pub struct Labelmap {
    pub path: PathBuf,
    /// `NRRD` or `NIfTI-1`.
    pub format: &'static str,
    /// The file's own anatomical frame (RAUL's geometry is RAS either way).
    pub file_frame: String,
    pub size: [usize; 3],
    /// Columns: the mm step (RAS) along i, j and k.
    pub direction: Matrix3<f64>,
    /// The centre of voxel (0, 0, 0), mm (RAS).
    pub origin: Vector3<f64>,
    /// One grid per layer (`size` product values each).
    pub layers: Vec<Vec<i32>>,
    pub segments: Vec<Segment>,
}

impl Labelmap {
    /// Read `.nrrd` / `.seg.nrrd` / `.nhdr` or `.nii` / `.nii.gz` by the file name. Every
    /// problem is an [`Error::Input`] naming the file and what was expected.
    pub fn read(path: &Path) -> Result<Labelmap> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        let m = if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
            read_nrrd(path)
        } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
            read_nifti(path)
        } else {
            Err(
                "unknown labelmap format: expected a .nrrd, .seg.nrrd, .nhdr, .nii or .nii.gz file"
                    .to_string(),
            )
        }
        .map_err(|m| Error::input(path, m))?;
        m.check().map_err(|e| Error::input(path, e))?;
        Ok(m)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let n: usize = self.size.iter().product();
        if n == 0 {
            return Err(format!("empty labelmap (size {:?})", self.size));
        }
        if self.layers.iter().any(|l| l.len() != n) {
            return Err("the voxel data does not match the sizes in the header".into());
        }
        if self.origin.iter().any(|v| !v.is_finite()) {
            return Err(format!(
                "the origin is not finite ({:?})",
                self.origin.as_slice()
            ));
        }
        let det = self.direction.determinant();
        if !det.is_finite() || det.abs() < 1e-12 {
            return Err(format!(
                "the voxel geometry is degenerate (direction matrix {:?})",
                self.direction.as_slice()
            ));
        }
        Ok(())
    }

    /// Voxel centre of index (i, j, k), mm, in `frame`.
    pub fn voxel_mm(&self, i: f64, j: f64, k: f64, frame: AnatomicalFrame) -> Point3<f64> {
        let p = self.direction * Vector3::new(i, j, k) + self.origin;
        match frame {
            AnatomicalFrame::Ras => Point3::from(p),
            AnatomicalFrame::Lps => Point3::new(-p.x, -p.y, p.z),
        }
    }

    /// The voxel volume, mm³.
    pub fn voxel_volume_mm3(&self) -> f64 {
        self.direction.determinant().abs()
    }

    /// The distinct non-zero values of each layer, with their voxel counts.
    pub fn label_counts(&self) -> Vec<BTreeMap<i32, usize>> {
        self.layers
            .iter()
            .map(|l| {
                let mut c = BTreeMap::new();
                for &v in l.iter().filter(|&&v| v != 0) {
                    *c.entry(v).or_insert(0) += 1;
                }
                c
            })
            .collect()
    }

    /// The (layer, value) of the structure to mesh: a segment by `name`, a `label` value, or —
    /// when neither is given — the only segment or the only non-zero value. An error lists
    /// what the file holds.
    pub fn select(
        &self,
        label: Option<i64>,
        segment: Option<&str>,
    ) -> std::result::Result<(usize, i32), String> {
        let counts = self.label_counts();
        let held = || {
            let segs: Vec<String> = self
                .segments
                .iter()
                .map(|s| format!("\"{}\" (label {}, layer {})", s.name, s.label, s.layer))
                .collect();
            let values: Vec<String> = counts
                .iter()
                .enumerate()
                .map(|(l, c)| {
                    let v: Vec<String> =
                        c.iter().map(|(v, n)| format!("{v} ({n} voxels)")).collect();
                    if counts.len() > 1 {
                        format!("layer {l}: {}", v.join(", "))
                    } else {
                        v.join(", ")
                    }
                })
                .collect();
            if segs.is_empty() {
                format!("the labelmap holds the values {}", values.join("; "))
            } else {
                format!(
                    "the segmentation holds the segments {} (values {})",
                    segs.join(", "),
                    values.join("; ")
                )
            }
        };
        let present = |layer: usize, v: i64| -> std::result::Result<(usize, i32), String> {
            let v32 = i32::try_from(v).map_err(|_| format!("label {v} is out of range"))?;
            match counts.get(layer).and_then(|c| c.get(&v32)) {
                Some(_) => Ok((layer, v32)),
                None => Err(format!("no voxel has the value {v} ({})", held())),
            }
        };
        match (label, segment) {
            (Some(_), Some(_)) => Err("give ct.label or ct.segment, not both".into()),
            (None, Some(name)) => {
                let s = self
                    .segments
                    .iter()
                    .find(|s| s.name == name)
                    .or_else(|| {
                        self.segments
                            .iter()
                            .find(|s| s.name.eq_ignore_ascii_case(name))
                    })
                    .ok_or_else(|| format!("no segment named \"{name}\": {}", held()))?;
                present(s.layer, s.label)
            }
            (Some(v), None) => {
                let layers: Vec<usize> = (0..counts.len())
                    .filter(|&l| i32::try_from(v).is_ok_and(|v| counts[l].contains_key(&v)))
                    .collect();
                match layers.as_slice() {
                    [l] => present(*l, v),
                    [] => Err(format!("no voxel has the value {v} ({})", held())),
                    _ => Err(format!(
                        "the value {v} is in several layers; name the segment with ct.segment ({})",
                        held()
                    )),
                }
            }
            (None, None) => {
                if self.segments.len() == 1 {
                    let s = &self.segments[0];
                    return present(s.layer, s.label);
                }
                let all: Vec<(usize, i32)> = counts
                    .iter()
                    .enumerate()
                    .flat_map(|(l, c)| c.keys().map(move |&v| (l, v)))
                    .collect();
                match all.as_slice() {
                    [one] if self.segments.len() <= 1 => Ok(*one),
                    [] => Err("the labelmap is empty (every voxel is 0)".into()),
                    _ => Err(format!(
                        "which structure is the collecting system? Set ct.segment = \"name\" or ct.label = value: {}",
                        held()
                    )),
                }
            }
        }
    }

    /// A mask of `layer`'s voxels equal to `value`.
    pub fn mask(&self, layer: usize, value: i32) -> Vec<bool> {
        self.layers[layer].iter().map(|&v| v == value).collect()
    }
}

// ---------------------------------------------------------------------------------------------
// NRRD

/// The largest voxel data RAUL reads (4 GiB: a 512 × 512 × 2048 CT of 32-bit labels).
const MAX_BYTES: usize = 1 << 32;

/// The sign of each RAS axis in a NRRD `space` (e.g. LPS: x and y flipped).
fn nrrd_space(space: &str) -> std::result::Result<([f64; 3], String), String> {
    let s = space.trim().to_ascii_lowercase();
    let short = match s.as_str() {
        "ras" | "lps" | "las" | "rps" | "rai" | "lpi" | "lai" | "rpi" => s.clone(),
        _ => {
            let parts: Vec<&str> = s.split('-').collect();
            if parts.len() != 3 {
                return Err(format!(
                    "space \"{space}\": expected an anatomical space such as \
                     left-posterior-superior (LPS) or right-anterior-superior (RAS)"
                ));
            }
            parts
                .iter()
                .map(|p| p.chars().next().unwrap_or('?'))
                .collect()
        }
    };
    let c: Vec<char> = short.chars().collect();
    let sign = |ch: char, plus: char, minus: char| match ch {
        x if x == plus => Ok(1.0),
        x if x == minus => Ok(-1.0),
        _ => Err(format!(
            "space \"{space}\": expected an anatomical space such as left-posterior-superior"
        )),
    };
    Ok((
        [
            sign(c[0], 'r', 'l')?,
            sign(c[1], 'a', 'p')?,
            sign(c[2], 's', 'i')?,
        ],
        short.to_ascii_uppercase(),
    ))
}

fn parse_vector(text: &str) -> std::result::Result<Option<Vector3<f64>>, String> {
    let t = text.trim();
    if t == "none" {
        return Ok(None);
    }
    let inner = t
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(|| format!("expected a vector (x,y,z), found \"{t}\""))?;
    let v: Vec<f64> = inner
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| format!("expected a vector of numbers (x,y,z), found \"{t}\""))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok(Some(Vector3::new(*x, *y, *z))),
        _ => Err(format!("expected a 3-D vector (x,y,z), found \"{t}\"")),
    }
}

/// `space directions: (..) (..) (..)` or `none (..) (..) (..)`.
fn parse_vectors(text: &str) -> std::result::Result<Vec<Option<Vector3<f64>>>, String> {
    let mut out = Vec::new();
    let mut rest = text.trim();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
        } else {
            let end = rest.find(')').ok_or_else(|| {
                format!("space directions: expected (x,y,z) vectors, found \"{text}\"")
            })?;
            out.push(parse_vector(&rest[..=end])?);
            rest = rest[end + 1..].trim_start();
        }
    }
    Ok(out)
}

#[derive(Clone, Copy)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    fn nrrd(t: &str) -> Option<Scalar> {
        Some(match t.trim() {
            "signed char" | "int8" | "int8_t" => Scalar::I8,
            "uchar" | "unsigned char" | "uint8" | "uint8_t" => Scalar::U8,
            "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
                Scalar::I16
            }
            "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
                Scalar::U16
            }
            "int" | "signed int" | "int32" | "int32_t" => Scalar::I32,
            "uint" | "unsigned int" | "uint32" | "uint32_t" => Scalar::U32,
            "longlong"
            | "long long"
            | "long long int"
            | "signed long long"
            | "signed long long int"
            | "int64"
            | "int64_t" => Scalar::I64,
            "ulonglong"
            | "unsigned long long"
            | "unsigned long long int"
            | "uint64"
            | "uint64_t" => Scalar::U64,
            "float" => Scalar::F32,
            "double" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    /// Decode `n` values (rounded to the nearest integer label).
    fn decode(self, bytes: &[u8], big: bool) -> Vec<i32> {
        let s = self.size();
        bytes
            .chunks_exact(s)
            .map(|c| {
                let mut b = [0u8; 8];
                b[..s].copy_from_slice(c);
                if big {
                    b[..s].reverse();
                }
                let v: f64 = match self {
                    Scalar::I8 => b[0] as i8 as f64,
                    Scalar::U8 => b[0] as f64,
                    Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::I64 => i64::from_le_bytes(b) as f64,
                    Scalar::U64 => u64::from_le_bytes(b) as f64,
                    Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F64 => f64::from_le_bytes(b),
                };
                v.round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
            })
            .collect()
    }
}

/// A NRRD header: its fields (`field: value`, names lower-case), its key/value pairs
/// (`key:=value`, where Slicer keeps the segments) and where the attached data starts.
struct NrrdHeader {
    fields: BTreeMap<String, String>,
    keys: BTreeMap<String, String>,
    body_start: usize,
}

impl NrrdHeader {
    fn field(&self, k: &str) -> std::result::Result<&String, String> {
        self.fields
            .get(k)
            .ok_or_else(|| format!("the header has no \"{k}\" field"))
    }
}

/// The files a labelmap is read from: itself, and for a `.nhdr` its detached data file (so
/// that a changed data file makes the surface stale).
pub fn input_files(path: &Path) -> Vec<PathBuf> {
    let mut files = vec![path.to_path_buf()];
    if path.extension().is_some_and(|e| e == "nhdr") {
        if let Ok(bytes) = std::fs::read(path) {
            if let Ok(h) = nrrd_header(&bytes, true) {
                if let Some(f) = h
                    .fields
                    .get("data file")
                    .or_else(|| h.fields.get("datafile"))
                {
                    let p = path.parent().unwrap_or(Path::new(".")).join(f);
                    if p.is_file() {
                        files.push(p);
                    }
                }
            }
        }
    }
    files
}

/// The voxel grid a NRRD header describes, in RAS.
struct NrrdGrid {
    size: [usize; 3],
    direction: Matrix3<f64>,
    origin: Vector3<f64>,
    /// Labelmap layers (the size of a leading list axis, else 1).
    layers: usize,
    file_frame: String,
}

/// Read a NRRD labelmap: the header, the grid it describes, the voxel values, the segments.
fn read_nrrd(path: &Path) -> std::result::Result<Labelmap, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read: {e}"))?;
    if !bytes.starts_with(b"NRRD000") {
        return Err("not a NRRD file (it does not start with NRRD000x)".into());
    }
    let nhdr = path.extension().is_some_and(|e| e == "nhdr");
    let header = nrrd_header(&bytes, nhdr)?;
    let ty = header.field("type")?;
    let scalar = Scalar::nrrd(ty)
        .ok_or_else(|| format!("type \"{ty}\": expected an integer or float type"))?;
    let dimension: usize = header
        .field("dimension")?
        .parse()
        .map_err(|_| "dimension: expected a number".to_string())?;
    let sizes: Vec<usize> = header
        .field("sizes")?
        .split_whitespace()
        .map(|s| s.parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| "sizes: expected whole numbers".to_string())?;
    if sizes.len() != dimension {
        return Err(format!(
            "sizes: {} numbers for dimension {dimension}",
            sizes.len()
        ));
    }
    if sizes.contains(&0) {
        return Err(format!("sizes {sizes:?}: an axis without voxels"));
    }
    let n: usize = sizes
        .iter()
        .try_fold(1usize, |a, &b| a.checked_mul(b))
        .filter(|&n| n.checked_mul(scalar.size()).is_some_and(|b| b <= MAX_BYTES))
        .ok_or_else(|| format!("sizes {sizes:?}: more than {MAX_BYTES} bytes of voxels"))?;
    let grid = nrrd_grid(&header, &sizes)?;
    let values = nrrd_values(path, &bytes, &header, scalar, n)?;
    let layers = grid.layers;
    let grids: Vec<Vec<i32>> = if layers == 1 {
        vec![values]
    } else {
        // The list axis is the fastest: voxel v of layer l is values[v * layers + l].
        (0..layers)
            .map(|l| (0..n / layers).map(|v| values[v * layers + l]).collect())
            .collect()
    };
    Ok(Labelmap {
        path: path.to_path_buf(),
        format: "NRRD",
        segments: nrrd_segments(&header.keys, layers)?,
        file_frame: grid.file_frame,
        size: grid.size,
        direction: grid.direction,
        origin: grid.origin,
        layers: grids,
    })
}

/// The header's lines up to the first empty one (attached data follows it; a `.nhdr` may end
/// without one).
fn nrrd_header(bytes: &[u8], nhdr: bool) -> std::result::Result<NrrdHeader, String> {
    let mut fields: BTreeMap<String, String> = BTreeMap::new();
    let mut keys: BTreeMap<String, String> = BTreeMap::new();
    let mut pos = 0;
    let mut first = true;
    let body_start = loop {
        let end = match bytes[pos..].iter().position(|&b| b == b'\n') {
            Some(e) => pos + e,
            None if nhdr => bytes.len(),
            None => return Err("the header does not end (no empty line before the data)".into()),
        };
        let line = String::from_utf8_lossy(&bytes[pos..end]);
        let line = line.trim_end_matches('\r');
        let next = (end + 1).min(bytes.len());
        if first {
            first = false;
        } else if line.is_empty() {
            break next;
        } else if !line.starts_with('#') {
            if let Some((k, v)) = line.split_once(":=") {
                keys.insert(k.trim().to_string(), v.trim().to_string());
            } else if let Some((k, v)) = line.split_once(": ") {
                fields.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
            } else {
                return Err(format!("header line \"{line}\": expected \"field: value\""));
            }
        }
        if next >= bytes.len() {
            break bytes.len();
        }
        pos = next;
    };
    Ok(NrrdHeader {
        fields,
        keys,
        body_start,
    })
}

/// The spatial axes (the ones with a space direction or, without space directions, a finite
/// spacing; they must come last, after at most one list axis of layers), their directions and
/// the origin, converted to RAS from the header's `space`.
fn nrrd_grid(h: &NrrdHeader, sizes: &[usize]) -> std::result::Result<NrrdGrid, String> {
    let dimension = sizes.len();
    let (signs, file_frame) = match h.fields.get("space") {
        Some(s) => nrrd_space(s)?,
        None => (
            [-1.0, -1.0, 1.0],
            "LPS (no space field; taken as LPS)".to_string(),
        ),
    };
    let (axes, dirs): (Vec<usize>, Vec<Vector3<f64>>) = match h.fields.get("space directions") {
        Some(t) => {
            let v = parse_vectors(t)?;
            if v.len() != dimension {
                return Err(format!(
                    "space directions: {} entries for dimension {dimension}",
                    v.len()
                ));
            }
            v.iter()
                .enumerate()
                .filter_map(|(i, d)| d.map(|d| (i, d)))
                .unzip()
        }
        None => axes_from_spacings(h, dimension)?,
    };
    if axes.len() != 3 {
        return Err(format!(
            "expected three spatial axes, found {} (a 2-D image or a time series is not a labelmap)",
            axes.len()
        ));
    }
    let list_axes: Vec<usize> = (0..dimension).filter(|i| !axes.contains(i)).collect();
    let layers = match list_axes.as_slice() {
        [] => 1,
        [0] => sizes[0],
        _ => {
            return Err(
                "expected the non-spatial (layer) axis first, as in a Slicer .seg.nrrd".into(),
            )
        }
    };
    if axes != [dimension - 3, dimension - 2, dimension - 1] {
        return Err("expected the spatial axes last".into());
    }
    let to_ras = Matrix3::from_diagonal(&Vector3::from(signs));
    let origin = match h.fields.get("space origin") {
        Some(t) => parse_vector(t)?.ok_or("space origin: expected a vector")?,
        None => Vector3::zeros(),
    };
    Ok(NrrdGrid {
        size: [sizes[axes[0]], sizes[axes[1]], sizes[axes[2]]],
        direction: to_ras * Matrix3::from_columns(&dirs),
        origin: to_ras * origin,
        layers,
        file_frame,
    })
}

/// Without `space directions`: the axes with a finite `spacings` entry, along x, y and z.
fn axes_from_spacings(
    h: &NrrdHeader,
    dimension: usize,
) -> std::result::Result<(Vec<usize>, Vec<Vector3<f64>>), String> {
    let sp: Vec<f64> = match h.fields.get("spacings") {
        Some(t) => t
            .split_whitespace()
            .map(|s| if s == "nan" { Ok(f64::NAN) } else { s.parse::<f64>() })
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| "spacings: expected numbers".to_string())?,
        None => return Err("the header has neither \"space directions\" nor \"spacings\": the voxel size is unknown".into()),
    };
    let axes: Vec<usize> = (0..dimension)
        .filter(|&i| sp.get(i).is_some_and(|s| s.is_finite()))
        .collect();
    let dirs = axes
        .iter()
        .enumerate()
        .map(|(n, &i)| {
            let mut d = Vector3::zeros();
            if n < 3 {
                d[n] = sp[i];
            }
            d
        })
        .collect();
    Ok((axes, dirs))
}

/// The `n` voxel values: attached after the header or in the `data file` next to a `.nhdr`;
/// raw, gzip or ascii; either byte order.
fn nrrd_values(
    path: &Path,
    bytes: &[u8],
    h: &NrrdHeader,
    scalar: Scalar,
    n: usize,
) -> std::result::Result<Vec<i32>, String> {
    let raw: Vec<u8> = match h
        .fields
        .get("data file")
        .or_else(|| h.fields.get("datafile"))
    {
        Some(f) if f != "LIST" && !f.contains('%') => {
            let p = path.parent().unwrap_or(Path::new(".")).join(f);
            std::fs::read(&p).map_err(|e| format!("data file {}: {e}", p.display()))?
        }
        Some(_) => return Err("data file: lists of data files are not supported".into()),
        None => bytes[h.body_start..].to_vec(),
    };
    let skip: usize = match h.fields.get("byte skip") {
        None => 0,
        Some(t) => match t.trim().parse::<i64>() {
            Ok(v) if v >= -1 => v.max(0) as usize,
            _ => return Err(format!("byte skip \"{t}\": expected a whole number ≥ -1")),
        },
    };
    if let Some(t) = h.fields.get("line skip") {
        if t.trim() != "0" {
            return Err(format!("line skip \"{t}\": only 0 is supported"));
        }
    }
    let encoding = h
        .fields
        .get("encoding")
        .map(|s| s.to_ascii_lowercase())
        .unwrap_or_default();
    let need = n * scalar.size();
    let data: Vec<u8> = match encoding.as_str() {
        "raw" => raw.get(skip..).unwrap_or_default().to_vec(),
        "gzip" | "gz" => {
            let mut out = Vec::new();
            // No more than the voxels need (a corrupt stream cannot fill the memory).
            flate2::read::MultiGzDecoder::new(&raw[..])
                .take((skip + need) as u64)
                .read_to_end(&mut out)
                .map_err(|e| format!("gzip data: {e}"))?;
            out.get(skip..).unwrap_or_default().to_vec()
        }
        "ascii" | "text" | "txt" => {
            let v: Vec<i32> = String::from_utf8_lossy(&raw)
                .split_whitespace()
                .map(|s| s.parse::<f64>().map(|v| v.round() as i32))
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| "ascii data: expected numbers".to_string())?;
            if v.len() != n {
                return Err(format!("{} values for {n} voxels", v.len()));
            }
            return Ok(v);
        }
        other => {
            return Err(format!(
                "encoding \"{other}\": expected raw, gzip or ascii (bzip2 is not supported)"
            ))
        }
    };
    // Raw data at the end of the file (NRRD's byte skip -1).
    let data = if data.len() > need
        && encoding == "raw"
        && h.fields.get("byte skip").is_some_and(|s| s == "-1")
    {
        data[data.len() - need..].to_vec()
    } else {
        data
    };
    if data.len() < need {
        return Err(format!(
            "the data holds {} bytes, the header's sizes and type need {need}",
            data.len()
        ));
    }
    let big = h.fields.get("endian").is_some_and(|e| e == "big") && scalar.size() > 1;
    Ok(scalar.decode(&data[..need], big))
}

/// Slicer's `Segment<N>_Name / _LabelValue / _Layer` entries, in order.
fn nrrd_segments(
    keys: &BTreeMap<String, String>,
    layers: usize,
) -> std::result::Result<Vec<Segment>, String> {
    let mut segments = Vec::new();
    let count = (0..)
        .take_while(|i| keys.contains_key(&format!("Segment{i}_Name")))
        .count();
    // Slicer 4.10 and earlier wrote one binary layer per segment without _Layer/_LabelValue.
    let one_layer_each = layers > 1
        && layers == count
        && (0..count).all(|i| !keys.contains_key(&format!("Segment{i}_Layer")));
    for i in 0..count {
        let name = &keys[&format!("Segment{i}_Name")];
        let label = keys
            .get(&format!("Segment{i}_LabelValue"))
            .and_then(|v| v.trim().parse::<i64>().ok())
            .unwrap_or(if one_layer_each { 1 } else { i as i64 + 1 });
        let layer = keys
            .get(&format!("Segment{i}_Layer"))
            .and_then(|v| v.trim().parse::<usize>().ok())
            .unwrap_or(if one_layer_each { i } else { 0 });
        if layer >= layers {
            return Err(format!(
                "Segment{i}_Layer: {layer}, but the file has {layers} layer(s)"
            ));
        }
        segments.push(Segment {
            name: name.clone(),
            label,
            layer,
        });
    }
    Ok(segments)
}

/// Write a one-layer `u8` labelmap as a gzip-compressed 3D Slicer segmentation (`.seg.nrrd`)
/// in LPS, with one `Segment<N>_*` entry per `(name, value)` of `segments`. `direction`'s
/// columns and `origin` are in RAS mm (as [`Labelmap`] holds them); `values` i fastest.
pub fn write_seg_nrrd(
    path: &Path,
    size: [usize; 3],
    direction: &Matrix3<f64>,
    origin: &Vector3<f64>,
    values: &[u8],
    segments: &[(&str, u8)],
) -> Result<()> {
    use std::fmt::Write as _;
    use std::io::Write as _;
    let lps = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
    let (d, o) = (lps * direction, lps * origin);
    let v = |c: Vector3<f64>| format!("({:?},{:?},{:?})", c.x, c.y, c.z);
    let mut h = String::from("NRRD0004\n# written by RAUL\ntype: unsigned char\ndimension: 3\n");
    let _ = writeln!(h, "space: left-posterior-superior");
    let _ = writeln!(h, "sizes: {} {} {}", size[0], size[1], size[2]);
    let _ = writeln!(
        h,
        "space directions: {} {} {}",
        v(d.column(0).into()),
        v(d.column(1).into()),
        v(d.column(2).into())
    );
    let _ = writeln!(
        h,
        "kinds: domain domain domain\nencoding: gzip\nspace origin: {}",
        v(o)
    );
    for (i, (name, value)) in segments.iter().enumerate() {
        let _ = writeln!(
            h,
            "Segment{i}_ID:=Segment_{value}\nSegment{i}_Name:={name}\nSegment{i}_LabelValue:={value}\nSegment{i}_Layer:=0"
        );
    }
    h.push('\n');
    crate::atomic::write_atomic_with(path, |w| {
        w.write_all(h.as_bytes())?;
        let mut gz = flate2::write::GzEncoder::new(w, flate2::Compression::new(6));
        gz.write_all(values)?;
        gz.finish()?;
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// NIfTI

/// The voxel-to-RAS affine of a NIfTI-1 header: sform when its code is set, else qform, else
/// the voxel sizes alone (NIfTI's "method 1").
fn nifti_affine(h: &nifti::NiftiHeader) -> (Matrix3<f64>, Vector3<f64>, &'static str) {
    if h.sform_code > 0 {
        let r = |row: [f32; 4]| row.map(f64::from);
        let (x, y, z) = (r(h.srow_x), r(h.srow_y), r(h.srow_z));
        let m = Matrix3::new(x[0], x[1], x[2], y[0], y[1], y[2], z[0], z[1], z[2]);
        return (m, Vector3::new(x[3], y[3], z[3]), "sform");
    }
    let pix = h.pixdim.map(f64::from);
    if h.qform_code > 0 {
        let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let r = Matrix3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        );
        let qfac = if pix[0] < 0.0 { -1.0 } else { 1.0 };
        let s = Matrix3::from_diagonal(&Vector3::new(pix[1], pix[2], qfac * pix[3]));
        let o = Vector3::new(h.quatern_x as f64, h.quatern_y as f64, h.quatern_z as f64);
        return (r * s, o, "qform");
    }
    (
        Matrix3::from_diagonal(&Vector3::new(pix[1], pix[2], pix[3])),
        Vector3::zeros(),
        "voxel sizes (no sform or qform)",
    )
}

/// The header's length unit in mm (xyzt_units; unknown is taken as mm).
fn nifti_unit_mm(h: &nifti::NiftiHeader) -> std::result::Result<f64, String> {
    match h.xyzt_units & 0x07 {
        0 | 2 => Ok(1.0),
        1 => Ok(1000.0),
        3 => Ok(0.001),
        u => Err(format!("xyzt_units: unknown length unit {u}")),
    }
}

fn read_nifti(path: &Path) -> std::result::Result<Labelmap, String> {
    use nifti::NiftiObject as _;
    // The header first: a corrupt size must not make the reader allocate without bound.
    let h0 = nifti::NiftiHeader::from_file(path)
        .map_err(|e| format!("not a readable NIfTI-1 header: {e}"))?;
    let voxels = h0.dim[1..=(h0.dim[0] as usize).clamp(1, 7)]
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d as usize));
    let bytes = voxels.and_then(|v| v.checked_mul((h0.bitpix as usize).div_ceil(8).max(1)));
    // The values are widened to f64 on the way (8 bytes a voxel): 2^29 voxels at most.
    if bytes.is_none_or(|b| b > MAX_BYTES) || voxels.is_none_or(|v| v > 1 << 29) {
        return Err(format!(
            "dim {:?}: more than {MAX_BYTES} bytes of voxels",
            &h0.dim[..]
        ));
    }
    let obj = nifti::ReaderOptions::new()
        .read_file(path)
        .map_err(|e| format!("not a readable NIfTI-1 file: {e}"))?;
    let h = obj.header().clone();
    let dim = h.dim;
    let nd = dim[0] as usize;
    if !(3..=7).contains(&nd) || dim[4..=nd].iter().any(|&d| d > 1) {
        return Err(format!(
            "expected a 3-D labelmap, found {nd} dimensions {:?}",
            &dim[1..=nd.min(7)]
        ));
    }
    let size = [dim[1] as usize, dim[2] as usize, dim[3] as usize];
    let (m, o, _source) = nifti_affine(&h);
    let unit = nifti_unit_mm(&h)?;
    let volume = obj.into_volume();
    let bad = |e: nifti::NiftiError| format!("voxel data: {e}");
    use nifti::{NiftiType as T, NiftiVolume as _};
    let mut values: Vec<f64> = match volume.data_type() {
        T::Uint8 => volume
            .into_nifti_typed_data::<u8>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Int8 => volume
            .into_nifti_typed_data::<i8>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Uint16 => volume
            .into_nifti_typed_data::<u16>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Int16 => volume
            .into_nifti_typed_data::<i16>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Uint32 => volume
            .into_nifti_typed_data::<u32>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Int32 => volume
            .into_nifti_typed_data::<i32>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Uint64 => volume
            .into_nifti_typed_data::<u64>()
            .map_err(bad)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        T::Int64 => volume
            .into_nifti_typed_data::<i64>()
            .map_err(bad)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        T::Float32 => volume
            .into_nifti_typed_data::<f32>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        T::Float64 => volume.into_nifti_typed_data::<f64>().map_err(bad)?,
        other => {
            return Err(format!(
                "voxel type {other:?}: expected integer or float labels"
            ))
        }
    };
    // NIfTI's value scaling (a slope of 0 means none).
    let (slope, inter) = (h.scl_slope as f64, h.scl_inter as f64);
    if slope != 0.0 && (slope != 1.0 || inter != 0.0) {
        values.iter_mut().for_each(|v| *v = *v * slope + inter);
    }
    Ok(Labelmap {
        path: path.to_path_buf(),
        format: "NIfTI-1",
        file_frame: "RAS".into(),
        size,
        direction: m * unit,
        origin: o * unit,
        layers: vec![values.iter().map(|v| v.round() as i32).collect()],
        segments: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nrrd_spaces_give_the_signs_to_ras() {
        assert_eq!(
            nrrd_space("left-posterior-superior").unwrap().0,
            [-1.0, -1.0, 1.0]
        );
        assert_eq!(nrrd_space("RAS").unwrap().0, [1.0, 1.0, 1.0]);
        assert_eq!(
            nrrd_space("right-posterior-inferior").unwrap().0,
            [1.0, -1.0, -1.0]
        );
        assert!(nrrd_space("scanner-xyz").is_err());
    }

    #[test]
    fn a_layered_segmentation_keeps_each_layer_and_its_segments() {
        // Two layers (the list axis first, fastest), 2 x 1 x 1 voxels; "a" and "b" overlap
        // in voxel 0, so Slicer put them in different layers, both with value 1.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("two.seg.nrrd");
        let mut bytes = b"NRRD0004\ntype: uint8\ndimension: 4\nspace: RAS\nsizes: 2 2 1 1\n\
space directions: none (1,0,0) (0,1,0) (0,0,1)\nkinds: list domain domain domain\nencoding: raw\n\
Segment0_Name:=a\nSegment0_LabelValue:=1\nSegment0_Layer:=0\n\
Segment1_Name:=b\nSegment1_LabelValue:=1\nSegment1_Layer:=1\n\n"
            .to_vec();
        bytes.extend([1u8, 1, 1, 0]);
        std::fs::write(&p, &bytes).unwrap();
        let m = Labelmap::read(&p).unwrap();
        assert_eq!(m.size, [2, 1, 1]);
        assert_eq!(m.layers, vec![vec![1, 1], vec![1, 0]]);
        assert_eq!(m.select(None, Some("b")).unwrap(), (1, 1));
        assert!(m
            .select(Some(1), None)
            .unwrap_err()
            .contains("several layers"));
        assert_eq!(
            m.voxel_mm(1.0, 0.0, 0.0, AnatomicalFrame::Lps),
            Point3::new(-1.0, 0.0, 0.0)
        );
    }

    #[test]
    fn space_directions_parse_with_a_list_axis() {
        let v = parse_vectors("none (0.5,0,0) (0,0.6,0) (0,0,0.7)").unwrap();
        assert_eq!(v.len(), 4);
        assert!(v[0].is_none());
        assert_eq!(v[3], Some(Vector3::new(0.0, 0.0, 0.7)));
        assert!(parse_vectors("(1,2)").is_err());
    }
}
