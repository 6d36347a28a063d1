//! Triangle meshes in millimetres, the one mesh type of RAUL (the CT surface of a phantom, the
//! synthetic phantom's, a labelmap's): reading STL, PLY (through [`super::ply`]) and OBJ,
//! writing binary STL and PLY, and a bounding-volume hierarchy for closest-point queries.
//!
//! STL is read and written here by hand. `stl_io` (0.11) was measured against it on bench
//! seed 1 phantom 1's surface (135 280 triangles): 27.9 ms against 38.2 ms to read (0.73×, best of
//! 7, release build, welding included), but it tells ASCII from binary by a leading `"solid "`
//! and valid UTF-8 on the first line, so it refuses an ASCII file that starts with `solid` and a
//! line break or with blanks, and a binary file whose header starts `solid …` and a line break
//! (all three found in exports; tested below). Here the file size decides first (84 + 50 n
//! bytes is binary), then `solid`. OBJ goes through `tobj`.
//! The BVH is hand-written: `parry3d-f64` (current versions) is built on `glam`, not on the
//! `nalgebra` the rest of RAUL uses, and a closest-point query is all that is needed.
//!
//! Every reader welds vertices with identical coordinates (STL stores each triangle's corners
//! separately, and the centerline needs the connectivity) and drops triangles that became
//! degenerate (a repeated corner).

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Point3, Vector3};

use crate::error::{io_err, Error, Result};

/// A mesh that cannot be used, and why (wrapped into [`Error::Input`] by the readers).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct InvalidMesh(pub String);

/// An indexed triangle mesh, coordinates in millimetres. Invariants (checked by
/// [`TriMesh::new`]): at least one triangle, every coordinate finite, every index in range, no
/// triangle with a repeated corner.
#[derive(Debug, Clone, PartialEq)]
pub struct TriMesh {
    vertices: Vec<Point3<f64>>,
    triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Validate and weld: identical vertices are merged, degenerate triangles dropped.
    pub fn new(
        vertices: Vec<Point3<f64>>,
        triangles: Vec<[u32; 3]>,
    ) -> std::result::Result<TriMesh, InvalidMesh> {
        if let Some(i) = vertices
            .iter()
            .position(|v| !(v.x.is_finite() && v.y.is_finite() && v.z.is_finite()))
        {
            return Err(InvalidMesh(format!(
                "vertex {i} has a non-finite coordinate ({}, {}, {})",
                vertices[i].x, vertices[i].y, vertices[i].z
            )));
        }
        let n = vertices.len();
        if let Some((t, tri)) = triangles
            .iter()
            .enumerate()
            .find(|(_, tri)| tri.iter().any(|&i| i as usize >= n))
        {
            return Err(InvalidMesh(format!(
                "triangle {t} refers to vertex {} but the mesh has {n} vertices",
                tri.iter().max().copied().unwrap_or(0)
            )));
        }
        if triangles.is_empty() {
            return Err(InvalidMesh(if n == 0 {
                "the mesh is empty (no vertices, no triangles)".into()
            } else {
                format!("the mesh has {n} vertices but no triangles (a point cloud?)")
            }));
        }
        // Weld exactly coinciding vertices (+0.0 and -0.0 are the same point).
        let key = |p: &Point3<f64>| [p.x + 0.0, p.y + 0.0, p.z + 0.0].map(f64::to_bits);
        let mut index: HashMap<[u64; 3], u32> = HashMap::with_capacity(n);
        let mut remap = Vec::with_capacity(n);
        let mut welded = Vec::with_capacity(n);
        for v in &vertices {
            let id = *index.entry(key(v)).or_insert_with(|| {
                welded.push(*v);
                (welded.len() - 1) as u32
            });
            remap.push(id);
        }
        let mut used = vec![false; welded.len()];
        let mut tris = Vec::with_capacity(triangles.len());
        for t in &triangles {
            let t = t.map(|i| remap[i as usize]);
            if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                t.iter().for_each(|&i| used[i as usize] = true);
                tris.push(t);
            }
        }
        if tris.is_empty() {
            return Err(InvalidMesh(format!(
                "all {} triangles are degenerate (repeated corners)",
                triangles.len()
            )));
        }
        // Drop vertices no triangle uses, so every vertex is on the surface.
        let mut new_id = vec![u32::MAX; welded.len()];
        let mut kept = Vec::with_capacity(welded.len());
        for (i, v) in welded.iter().enumerate() {
            if used[i] {
                new_id[i] = kept.len() as u32;
                kept.push(*v);
            }
        }
        for t in &mut tris {
            *t = t.map(|i| new_id[i as usize]);
        }
        Ok(TriMesh {
            vertices: kept,
            triangles: tris,
        })
    }

    /// Read a mesh by its extension: `.stl` (binary or ASCII), `.ply` (ASCII or binary), `.obj`.
    /// Any problem is an [`Error::Input`] naming the file.
    pub fn read(path: &Path) -> Result<TriMesh> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        let bad = |m: String| Error::input(path, m);
        let parsed = match ext.as_str() {
            "stl" => {
                let bytes = read_bytes(path)?;
                parse_stl(&bytes)
            }
            "ply" => {
                let bytes = read_bytes(path)?;
                super::ply::parse(&bytes).map(|d| (d.vertices, d.triangles))
            }
            "obj" => {
                let bytes = read_bytes(path)?;
                parse_obj(&bytes)
            }
            _ => {
                return Err(bad(format!(
                    "unknown mesh format \"{ext}\": expected a .stl, .ply or .obj file"
                )))
            }
        };
        let (vertices, triangles) = parsed.map_err(|m| bad(format!("not a valid mesh: {m}")))?;
        TriMesh::new(vertices, triangles).map_err(|e| bad(format!("unusable mesh: {e}")))
    }

    pub fn vertices(&self) -> &[Point3<f64>] {
        &self.vertices
    }

    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// (Written out, not `array::map`: ray casting calls it per triangle tested, and the map
    /// stays a call where the release build does not inline across codegen units.)
    #[inline]
    pub fn triangle(&self, t: usize) -> [Point3<f64>; 3] {
        let [a, b, c] = self.triangles[t];
        let v = &self.vertices;
        [v[a as usize], v[b as usize], v[c as usize]]
    }

    /// Unit normal of triangle `t` (right-hand rule over its corners); zero for a sliver.
    pub fn triangle_normal(&self, t: usize) -> Vector3<f64> {
        let [a, b, c] = self.triangle(t);
        let n = (b - a).cross(&(c - a));
        let len = n.norm();
        if len > 0.0 {
            n / len
        } else {
            Vector3::zeros()
        }
    }

    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle(t);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let mut lo = self.vertices[0];
        let mut hi = self.vertices[0];
        for v in &self.vertices {
            lo = lo.inf(v);
            hi = hi.sup(v);
        }
        (lo, hi)
    }

    /// Every edge once, as `[smaller index, larger index]`, with the number of triangles that
    /// use it (1 on an open boundary, 2 on a closed manifold surface).
    pub fn edges(&self) -> Vec<([u32; 2], u32)> {
        let mut map: HashMap<[u32; 2], u32> = HashMap::with_capacity(self.triangles.len() * 2);
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *map.entry([a.min(b), a.max(b)]).or_insert(0) += 1;
            }
        }
        let mut edges: Vec<_> = map.into_iter().collect();
        edges.sort_unstable();
        edges
    }

    /// The same mesh with every vertex mapped by `f` (e.g. an offset or a similarity).
    pub fn map_vertices(&self, f: impl Fn(&Point3<f64>) -> Point3<f64>) -> TriMesh {
        TriMesh {
            vertices: self.vertices.iter().map(f).collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// Binary little-endian PLY (float32 coordinates) for viewing.
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        self.write_ply_with(path, &["RAUL mesh (mm)"])
    }

    /// [`TriMesh::write_ply`] with the anatomical coordinate system (`RAS` or `LPS`) in a
    /// `SPACE=` comment, which 3D Slicer reads when it loads the model.
    pub fn write_ply_in(&self, path: &Path, space: &str) -> Result<()> {
        self.write_ply_with(path, &["RAUL mesh (mm)", &format!("SPACE={space}")])
    }

    /// The mesh as PLY with these `comment` lines.
    pub fn write_ply_with(&self, path: &Path, comments: &[&str]) -> Result<()> {
        super::ply::write(path, &self.ply(comments))
    }

    /// The mesh for [`super::ply`]'s writer.
    pub fn ply<'a>(&'a self, comments: &'a [&'a str]) -> super::ply::PlyOut<'a> {
        super::ply::PlyOut {
            comments,
            vertices: &self.vertices,
            faces: &self.triangles,
            ..Default::default()
        }
    }

    /// Binary STL (float32 corners, a unit normal per triangle), `header` (at most 80 bytes)
    /// padded with spaces.
    pub fn stl_bytes(&self, header: &str) -> Vec<u8> {
        let mut out = Vec::with_capacity(84 + 50 * self.triangles.len());
        let mut head = [b' '; 80];
        let text = &header.as_bytes()[..header.len().min(80)];
        head[..text.len()].copy_from_slice(text);
        out.extend_from_slice(&head);
        out.extend_from_slice(&(self.triangles.len() as u32).to_le_bytes());
        for t in 0..self.triangles.len() {
            let n = self.triangle_normal(t);
            for p in std::iter::once(Point3::from(n)).chain(self.triangle(t)) {
                for c in [p.x, p.y, p.z] {
                    out.extend_from_slice(&(c as f32).to_le_bytes());
                }
            }
            out.extend_from_slice(&0u16.to_le_bytes());
        }
        out
    }

    /// [`TriMesh::stl_bytes`] written atomically.
    pub fn write_stl(&self, path: &Path, header: &str) -> Result<()> {
        crate::atomic::write_atomic(path, &self.stl_bytes(header))
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::input(path, "mesh file does not exist"),
        _ => io_err(path)(e),
    })
}

type Parsed = std::result::Result<(Vec<Point3<f64>>, Vec<[u32; 3]>), String>;

// ---------------------------------------------------------------------------------------------
// STL

fn parse_stl(bytes: &[u8]) -> Parsed {
    // A binary STL's 80-byte header may itself start with "solid", so the size decides first.
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if n.checked_mul(50).and_then(|b| b.checked_add(84)) == Some(bytes.len()) {
            return parse_stl_binary(bytes, n);
        }
    }
    let head = String::from_utf8_lossy(&bytes[..bytes.len().min(512)]);
    if head.trim_start().starts_with("solid") {
        return parse_stl_ascii(bytes);
    }
    if bytes.len() < 84 {
        return Err(format!(
            "{} bytes is too short for a binary STL (84-byte header) and it is not ASCII STL",
            bytes.len()
        ));
    }
    let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
    Err(format!(
        "binary STL header announces {n} triangles ({} bytes) but the file has {} bytes",
        84 + 50 * n,
        bytes.len()
    ))
}

fn parse_stl_binary(bytes: &[u8], n: usize) -> Parsed {
    let mut vertices = Vec::with_capacity(3 * n);
    let mut triangles = Vec::with_capacity(n);
    for t in 0..n {
        let rec = &bytes[84 + 50 * t..84 + 50 * (t + 1)];
        // 12 bytes of normal, then three corners of 3 × f32.
        for k in 0..3 {
            let off = 12 + 12 * k;
            let f = |j: usize| {
                let b = &rec[off + 4 * j..off + 4 * j + 4];
                f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64
            };
            vertices.push(Point3::new(f(0), f(1), f(2)));
        }
        let base = (3 * t) as u32;
        triangles.push([base, base + 1, base + 2]);
    }
    Ok((vertices, triangles))
}

fn parse_stl_ascii(bytes: &[u8]) -> Parsed {
    let text = std::str::from_utf8(bytes).map_err(|_| "ASCII STL that is not valid text")?;
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    let mut corners = 0usize;
    for (lineno, line) in text.lines().enumerate() {
        let mut tok = line.split_ascii_whitespace();
        match tok.next() {
            Some("vertex") => {
                let mut c = [0.0; 3];
                for v in &mut c {
                    *v = tok
                        .next()
                        .and_then(|s| s.parse::<f64>().ok())
                        .ok_or_else(|| format!("line {}: expected `vertex x y z`", lineno + 1))?;
                }
                vertices.push(Point3::new(c[0], c[1], c[2]));
                corners += 1;
            }
            Some("endloop") => {
                if corners != 3 {
                    return Err(format!(
                        "line {}: a facet has {corners} vertices, expected 3",
                        lineno + 1
                    ));
                }
                let base = (vertices.len() - 3) as u32;
                triangles.push([base, base + 1, base + 2]);
                corners = 0;
            }
            _ => {}
        }
    }
    Ok((vertices, triangles))
}

// ---------------------------------------------------------------------------------------------
// OBJ

fn parse_obj(bytes: &[u8]) -> Parsed {
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    let mut reader = std::io::BufReader::new(bytes);
    // Materials are irrelevant for a CT surface: never open .mtl files.
    let (models, _materials) = tobj::load_obj_buf(&mut reader, &options, |_| {
        Ok((Vec::new(), Default::default()))
    })
    .map_err(|e| format!("OBJ: {e}"))?;
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for m in models {
        let base = vertices.len() as u32;
        vertices.extend(
            m.mesh
                .positions
                .chunks_exact(3)
                .map(|c| Point3::new(c[0], c[1], c[2])),
        );
        triangles.extend(
            m.mesh
                .indices
                .chunks_exact(3)
                .map(|c| [base + c[0], base + c[1], base + c[2]]),
        );
    }
    Ok((vertices, triangles))
}

// ---------------------------------------------------------------------------------------------
// Bounding-volume hierarchy

#[derive(Debug, Clone, Copy)]
struct Aabb {
    min: Point3<f64>,
    max: Point3<f64>,
}

impl Aabb {
    fn empty() -> Self {
        Aabb {
            min: Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY),
            max: Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY),
        }
    }

    fn grow(&mut self, other: &Aabb) {
        self.min = self.min.inf(&other.min);
        self.max = self.max.sup(&other.max);
    }

    fn distance_squared(&self, p: &Point3<f64>) -> f64 {
        let mut d = 0.0;
        for k in 0..3 {
            let v = if p[k] < self.min[k] {
                self.min[k] - p[k]
            } else if p[k] > self.max[k] {
                p[k] - self.max[k]
            } else {
                0.0
            };
            d += v * v;
        }
        d
    }
}

#[derive(Debug, Clone)]
struct BvhNode {
    bounds: Aabb,
    /// Leaf: first primitive in `order`; inner: index of the left child (right = left + 1).
    first: u32,
    /// Leaf: number of primitives; inner: 0.
    count: u32,
}

impl Aabb {
    /// Entry distance of the ray `o + t·d` (`inv` = 1/d per axis) into the box, if it enters
    /// before `t_max`.
    fn ray_entry(&self, o: &Point3<f64>, inv: &Vector3<f64>, t_max: f64) -> Option<f64> {
        let (mut t0, mut t1) = (0.0f64, t_max);
        for k in 0..3 {
            if !inv[k].is_finite() {
                // Parallel to the slab: inside it or never.
                if o[k] < self.min[k] || o[k] > self.max[k] {
                    return None;
                }
                continue;
            }
            let (a, b) = ((self.min[k] - o[k]) * inv[k], (self.max[k] - o[k]) * inv[k]);
            let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
            if lo > t0 {
                t0 = lo;
            }
            if hi < t1 {
                t1 = hi;
            }
            if t0 > t1 {
                return None;
            }
        }
        Some(t0)
    }
}

impl Bvh {
    /// The primitive with the smallest hit distance `hit(prim)` (None: missed) below `t_max`.
    fn first_hit(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
        mut hit: impl FnMut(u32) -> Option<f64>,
    ) -> Option<(u32, f64)> {
        let inv = Vector3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        let mut best: Option<(u32, f64)> = None;
        let t_root = self.nodes[0].bounds.ray_entry(o, &inv, t_max)?;
        let mut stack: Vec<(u32, f64)> = vec![(0, t_root)];
        while let Some((n, t_box)) = stack.pop() {
            let limit = best.map_or(t_max, |b| b.1);
            if t_box > limit {
                continue;
            }
            let node = &self.nodes[n as usize];
            if node.count > 0 {
                let s = node.first as usize;
                for &prim in &self.order[s..s + node.count as usize] {
                    if let Some(t) = hit(prim) {
                        if t < best.map_or(t_max, |b| b.1) {
                            best = Some((prim, t));
                        }
                    }
                }
            } else {
                let limit = best.map_or(t_max, |b| b.1);
                let (l, r) = (node.first, node.first + 1);
                let tl = self.nodes[l as usize].bounds.ray_entry(o, &inv, limit);
                let tr = self.nodes[r as usize].bounds.ray_entry(o, &inv, limit);
                // Push the farther first so the nearer child is searched first.
                match (tl, tr) {
                    (Some(a), Some(b)) if a <= b => {
                        stack.push((r, b));
                        stack.push((l, a));
                    }
                    (Some(a), Some(b)) => {
                        stack.push((l, a));
                        stack.push((r, b));
                    }
                    (Some(a), None) => stack.push((l, a)),
                    (None, Some(b)) => stack.push((r, b)),
                    (None, None) => {}
                }
            }
        }
        best
    }
}

/// Möller–Trumbore: the distance along `d` (unit or not) at which the ray from `o` meets the
/// triangle, if it does (both sides).
pub fn ray_triangle(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> Option<f64> {
    let (e1, e2) = (b - a, c - a);
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-14 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    // A little slack: a ray through an edge or a vertex meets both triangles, not neither.
    const EPS: f64 = 1e-9;
    let u = s.dot(&p) * inv;
    if !(-EPS..=1.0 + EPS).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = d.dot(&q) * inv;
    if v < -EPS || u + v > 1.0 + EPS {
        return None;
    }
    let t = e2.dot(&q) * inv;
    (t > 1e-9).then_some(t)
}

/// A BVH over primitives given by their bounds: median splits along the longest axis of the
/// centroids, up to 4 primitives per leaf.
#[derive(Debug, Clone)]
struct Bvh {
    nodes: Vec<BvhNode>,
    order: Vec<u32>,
}

const LEAF_SIZE: usize = 4;

impl Bvh {
    fn build(boxes: &[Aabb]) -> Bvh {
        let centroids: Vec<Point3<f64>> = boxes
            .iter()
            .map(|b| Point3::from((b.min.coords + b.max.coords) * 0.5))
            .collect();
        let mut order: Vec<u32> = (0..boxes.len() as u32).collect();
        let mut nodes = vec![BvhNode {
            bounds: Aabb::empty(),
            first: 0,
            count: 0,
        }];
        // (node index, range start, range end, level) still to split.
        let mut todo = vec![(0usize, 0usize, boxes.len(), 0usize)];
        let mut depth = 0;
        while let Some((node, start, end, level)) = todo.pop() {
            depth = depth.max(level);
            let mut bounds = Aabb::empty();
            let mut cbounds = Aabb::empty();
            for &i in &order[start..end] {
                bounds.grow(&boxes[i as usize]);
                let c = centroids[i as usize];
                cbounds.grow(&Aabb { min: c, max: c });
            }
            nodes[node].bounds = bounds;
            if end - start <= LEAF_SIZE {
                nodes[node].first = start as u32;
                nodes[node].count = (end - start) as u32;
                continue;
            }
            let ext = cbounds.max - cbounds.min;
            let axis = if ext.x >= ext.y && ext.x >= ext.z {
                0
            } else if ext.y >= ext.z {
                1
            } else {
                2
            };
            let mid = (start + end) / 2;
            order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
                centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
            });
            let left = nodes.len();
            for _ in 0..2 {
                nodes.push(BvhNode {
                    bounds: Aabb::empty(),
                    first: 0,
                    count: 0,
                });
            }
            nodes[node].first = left as u32;
            nodes[node].count = 0;
            todo.push((left, start, mid, level + 1));
            todo.push((left + 1, mid, end, level + 1));
        }
        assert!(
            depth + 1 < MAX_STACK,
            "BVH of {} primitives is {depth} deep",
            boxes.len()
        );
        Bvh { nodes, order }
    }

    /// The primitive minimising `dist2(prim)` (squared distance, exact for the primitive) among
    /// those whose box could beat the best so far.
    fn nearest(&self, p: &Point3<f64>, dist2: impl FnMut(u32) -> f64) -> Option<(u32, f64)> {
        self.nearest_from(p, None, dist2)
    }

    /// [`Bvh::nearest`] starting from a known candidate `(prim, dist2(prim))`: only boxes
    /// nearer than it are searched, and another primitive replaces it only when strictly
    /// nearer, so the distance found is the same as without it; the primitive too, unless
    /// another is exactly as near (both end at the vertex nearest to `p`, or two walls are
    /// exactly as far), when the candidate is kept.
    fn nearest_from(
        &self,
        p: &Point3<f64>,
        start: Option<(u32, f64)>,
        mut dist2: impl FnMut(u32) -> f64,
    ) -> Option<(u32, f64)> {
        let mut best = start;
        // Depth-first, nearer child first; a node is pushed only if its box could beat the
        // best so far, and checked again when popped (the best may have improved meanwhile).
        // At most one pending sibling per level plus the node itself: `depth + 1` entries.
        let mut stack = [(0u32, 0f64); MAX_STACK];
        stack[0] = (0, self.nodes[0].bounds.distance_squared(p));
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (n, box_d2) = stack[top];
            if best.is_some_and(|(_, b)| box_d2 >= b) {
                continue;
            }
            let node = &self.nodes[n as usize];
            if node.count > 0 {
                let s = node.first as usize;
                for &prim in &self.order[s..s + node.count as usize] {
                    let d2 = dist2(prim);
                    if best.is_none_or(|(_, b)| d2 < b) {
                        best = Some((prim, d2));
                    }
                }
            } else {
                let (l, r) = (node.first, node.first + 1);
                let dl = self.nodes[l as usize].bounds.distance_squared(p);
                let dr = self.nodes[r as usize].bounds.distance_squared(p);
                // Push the farther first so the nearer child is searched first.
                let (near, far) = if dl <= dr {
                    ((l, dl), (r, dr))
                } else {
                    ((r, dr), (l, dl))
                };
                for c in [far, near] {
                    if best.is_none_or(|(_, b)| c.1 < b) {
                        stack[top] = c;
                        top += 1;
                    }
                }
            }
        }
        best
    }
}

/// The traversal stack's size: a median-split tree over `n` primitives is `log2(n / 4) + 1`
/// deep, so 64 levels hold any index of `u32` primitives ([`Bvh::build`] checks).
const MAX_STACK: usize = 66;

/// The point of a triangle closest to `p` (Ericson, Real-Time Collision Detection §5.1.5:
/// classify `p` against the Voronoi regions of the corners, edges and face).
pub fn closest_point_on_triangle(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> Point3<f64> {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return a + ab * v;
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return a + ac * w;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = va + vb + vc;
    if denom.is_nan() || denom.abs() <= f64::MIN_POSITIVE || !denom.is_finite() {
        // A sliver whose regions collapse: the nearest of its three edges.
        return [(a, b), (b, c), (c, a)]
            .into_iter()
            .map(|(s, e)| closest_point_on_segment(p, s, e))
            .min_by(|x, y| (x - p).norm_squared().total_cmp(&(y - p).norm_squared()))
            .unwrap_or(*a);
    }
    let v = vb / denom;
    let w = vc / denom;
    a + ab * v + ac * w
}

fn closest_point_on_segment(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> Point3<f64> {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 <= 0.0 {
        return *a;
    }
    let t = ((p - a).dot(&ab) / len2).clamp(0.0, 1.0);
    a + ab * t
}

/// The closest point of a surface to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    pub point: Point3<f64>,
    /// Index of the triangle it lies on.
    pub triangle: usize,
    pub distance_mm: f64,
    /// Unit normal of that triangle (zero for a sliver).
    pub normal: Vector3<f64>,
}

/// A mesh ready for closest-point queries (the CT surface in ICP and distance metrics).
#[derive(Debug, Clone)]
pub struct MeshSurface {
    mesh: TriMesh,
    normals: Vec<Vector3<f64>>,
    bvh: Bvh,
}

impl MeshSurface {
    pub fn new(mesh: TriMesh) -> MeshSurface {
        let boxes: Vec<Aabb> = (0..mesh.triangles.len())
            .map(|t| {
                let [a, b, c] = mesh.triangle(t);
                Aabb {
                    min: a.inf(&b).inf(&c),
                    max: a.sup(&b).sup(&c),
                }
            })
            .collect();
        let normals = (0..mesh.triangles.len())
            .map(|t| mesh.triangle_normal(t))
            .collect();
        MeshSurface {
            bvh: Bvh::build(&boxes),
            normals,
            mesh,
        }
    }

    /// Read a mesh file ([`TriMesh::read`]) and index it.
    pub fn read(path: &Path) -> Result<MeshSurface> {
        Ok(MeshSurface::new(TriMesh::read(path)?))
    }

    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// The closest point of the surface to `p` (`p` must be finite).
    pub fn closest_point(&self, p: &Point3<f64>) -> SurfacePoint {
        self.closest_point_from(p, None)
    }

    /// [`MeshSurface::closest_point`] searched from triangle `hint` (e.g. the answer for a
    /// nearby point, as in ICP's next iteration): the same distance, found sooner when the
    /// hint is near, and the same point unless the hint ties with the nearest (both end at
    /// the vertex nearest to `p`: the same point, but the triangle and its normal may be the
    /// hint's; two walls exactly as far: the hint's point).
    pub fn closest_point_from(&self, p: &Point3<f64>, hint: Option<usize>) -> SurfacePoint {
        let mesh = &self.mesh;
        let dist2 = |t: u32| {
            let [a, b, c] = mesh.triangle(t as usize);
            (closest_point_on_triangle(p, &a, &b, &c) - p).norm_squared()
        };
        let start = hint
            .filter(|&t| t < mesh.triangles.len())
            .map(|t| (t as u32, dist2(t as u32)));
        let (t, d2) = self
            .bvh
            .nearest_from(p, start, dist2)
            .unwrap_or((0, f64::INFINITY));
        let [a, b, c] = mesh.triangle(t as usize);
        SurfacePoint {
            point: closest_point_on_triangle(p, &a, &b, &c),
            triangle: t as usize,
            distance_mm: d2.sqrt(),
            normal: self.normals[t as usize],
        }
    }

    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        self.closest_point(p).distance_mm
    }

    /// The first triangle the ray from `o` along unit `d` meets within `max_mm`, and the
    /// distance to it.
    pub fn ray_hit(&self, o: &Point3<f64>, d: &Vector3<f64>, max_mm: f64) -> Option<(usize, f64)> {
        let mesh = &self.mesh;
        self.bvh
            .first_hit(o, d, max_mm, |t| {
                let [a, b, c] = mesh.triangle(t as usize);
                ray_triangle(o, d, &a, &b, &c)
            })
            .map(|(t, dist)| (t as usize, dist))
    }

    /// The unit normal of triangle `t`.
    pub fn normal(&self, t: usize) -> Vector3<f64> {
        self.normals[t]
    }
}

/// Nearest-neighbour queries over a point set (surface → points distances).
#[derive(Debug, Clone)]
pub struct PointIndex {
    points: Vec<Point3<f64>>,
    bvh: Option<Bvh>,
}

impl PointIndex {
    pub fn new(points: Vec<Point3<f64>>) -> PointIndex {
        let boxes: Vec<Aabb> = points.iter().map(|p| Aabb { min: *p, max: *p }).collect();
        let bvh = (!points.is_empty()).then(|| Bvh::build(&boxes));
        PointIndex { points, bvh }
    }

    /// Index and distance of the nearest point; `None` for an empty set.
    pub fn nearest(&self, p: &Point3<f64>) -> Option<(usize, f64)> {
        let pts = &self.points;
        self.bvh
            .as_ref()?
            .nearest(p, |i| (pts[i as usize] - p).norm_squared())
            .map(|(i, d2)| (i as usize, d2.sqrt()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A closed unit-ish octahedron.
    fn octahedron() -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
        let v = vec![
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(-1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
            Point3::new(0.0, -1.0, 0.0),
            Point3::new(0.0, 0.0, 1.0),
            Point3::new(0.0, 0.0, -1.0),
        ];
        let t = vec![
            [0, 2, 4],
            [2, 1, 4],
            [1, 3, 4],
            [3, 0, 4],
            [2, 0, 5],
            [1, 2, 5],
            [3, 1, 5],
            [0, 3, 5],
        ];
        (v, t)
    }

    fn stl_binary(v: &[Point3<f64>], t: &[[u32; 3]], header: &[u8]) -> Vec<u8> {
        let mut b = vec![0u8; 80];
        b[..header.len()].copy_from_slice(header);
        b.extend((t.len() as u32).to_le_bytes());
        for tri in t {
            b.extend([0u8; 12]);
            for &i in tri {
                let p = v[i as usize];
                for c in [p.x, p.y, p.z] {
                    b.extend((c as f32).to_le_bytes());
                }
            }
            b.extend([0u8; 2]);
        }
        b
    }

    /// ASCII STL whose first line is `solid` (`solid` or `solid NAME`).
    fn stl_ascii(v: &[Point3<f64>], t: &[[u32; 3]], solid: &str) -> String {
        let mut s = format!("{solid}\n");
        for tri in t {
            s.push_str(" facet normal 0 0 0\n  outer loop\n");
            for &i in tri {
                let p = v[i as usize];
                s.push_str(&format!("   vertex {} {} {}\n", p.x, p.y, p.z));
            }
            s.push_str("  endloop\n endfacet\n");
        }
        s.push_str(&format!("end{solid}\n"));
        s
    }

    fn ply_binary(v: &[Point3<f64>], t: &[[u32; 3]], big: bool) -> Vec<u8> {
        let fmt = if big {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let mut b = format!(
            "ply\nformat {fmt} 1.0\ncomment test\nelement vertex {}\nproperty double x\n\
             property double y\nproperty double z\nproperty uchar red\nelement face {}\n\
             property list uchar uint vertex_indices\nproperty float quality\nend_header\n",
            v.len(),
            t.len()
        )
        .into_bytes();
        let f64b = |x: f64| {
            if big {
                x.to_be_bytes()
            } else {
                x.to_le_bytes()
            }
        };
        for p in v {
            for c in [p.x, p.y, p.z] {
                b.extend(f64b(c));
            }
            b.push(200);
        }
        for tri in t {
            b.push(3);
            for &i in tri {
                b.extend(if big {
                    i.to_be_bytes()
                } else {
                    i.to_le_bytes()
                });
            }
            b.extend(if big {
                1.5f32.to_be_bytes()
            } else {
                1.5f32.to_le_bytes()
            });
        }
        b
    }

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn all_formats_read_the_same_mesh() {
        let d = tempfile::tempdir().unwrap();
        let (v, t) = octahedron();
        let reference = TriMesh::new(v.clone(), t.clone()).unwrap();
        let ascii_stl = stl_ascii(&v, &t, "solid oct");
        let mut ascii_ply = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\n\
             property float z\nelement face {}\nproperty list uchar int vertex_index\nend_header\n",
            v.len(),
            t.len()
        );
        for p in &v {
            ascii_ply.push_str(&format!("{} {} {}\n", p.x, p.y, p.z));
        }
        for tri in &t {
            ascii_ply.push_str(&format!("3 {} {} {}\n", tri[0], tri[1], tri[2]));
        }
        let mut obj = String::from("# octahedron\nmtllib missing.mtl\n");
        for p in &v {
            obj.push_str(&format!("v {} {} {}\n", p.x, p.y, p.z));
        }
        for tri in &t {
            obj.push_str(&format!("f {} {} {}\n", tri[0] + 1, tri[1] + 1, tri[2] + 1));
        }
        let files = [
            write(d.path(), "a.stl", &stl_binary(&v, &t, b"solid but binary")),
            write(d.path(), "b.stl", ascii_stl.as_bytes()),
            write(d.path(), "c.ply", ascii_ply.as_bytes()),
            write(d.path(), "d.ply", &ply_binary(&v, &t, false)),
            write(d.path(), "e.PLY", &ply_binary(&v, &t, true)),
            write(d.path(), "f.obj", obj.as_bytes()),
        ];
        for f in &files {
            let m = TriMesh::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            // STL corners are welded back to 6 shared vertices.
            assert_eq!(m.vertices().len(), 6, "{}", f.display());
            assert_eq!(m.triangles().len(), 8, "{}", f.display());
            assert!(
                (m.area() - reference.area()).abs() < 1e-6,
                "{}",
                f.display()
            );
            assert!(m.edges().iter().all(|(_, n)| *n == 2), "{}", f.display());
        }
        // Our own PLY writer reads back.
        let out = d.path().join("out.ply");
        reference.write_ply(&out).unwrap();
        let back = TriMesh::read(&out).unwrap();
        assert_eq!(back.triangles().len(), 8);
    }

    #[test]
    fn stl_that_probing_by_solid_gets_wrong_reads() {
        // The three files `stl_io` 0.11 refuses (module header): ASCII opening with `solid` and
        // a line break, ASCII after blanks, binary whose header is `solid …` and a line break.
        let d = tempfile::tempdir().unwrap();
        let (v, t) = octahedron();
        let ascii = stl_ascii(&v, &t, "solid");
        let mesh = TriMesh::new(v.clone(), t.clone()).unwrap();
        let files = [
            write(d.path(), "a.stl", ascii.as_bytes()),
            write(d.path(), "b.stl", format!("  \t{ascii}").as_bytes()),
            write(d.path(), "c.stl", &mesh.stl_bytes("solid exported\nby CAD")),
        ];
        for f in &files {
            let m = TriMesh::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            assert_eq!(m.triangles().len(), 8, "{}", f.display());
        }
        // The writer's own file reads back to the same triangles (corners are exact in f32).
        let back = TriMesh::read(&files[2]).unwrap();
        assert!((0..8).all(|t| back.triangle(t) == mesh.triangle(t)));
    }

    #[test]
    fn bad_meshes_are_input_errors_naming_the_file() {
        let d = tempfile::tempdir().unwrap();
        let (mut v, t) = octahedron();
        let cases: Vec<(std::path::PathBuf, &str)> = vec![
            (write(d.path(), "empty.stl", b""), "too short"),
            (write(d.path(), "trunc.stl", &stl_binary(&v, &t, b"x")[..200]), "announces"),
            (
                write(
                    d.path(),
                    "cloud.ply",
                    b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n",
                ),
                "no triangles",
            ),
            (
                write(d.path(), "short.ply", &ply_binary(&v, &t, false)[..300]),
                "body ends",
            ),
            (write(d.path(), "noise.ply", b"hello"), "end_header"),
            (write(d.path(), "mesh.xyz", b"1 2 3"), "unknown mesh format"),
            (write(d.path(), "bad.obj", b"v 1 2 3\nf 1 2 9\n"), "OBJ"),
        ];
        for (path, needle) in cases {
            let e = TriMesh::read(&path).unwrap_err();
            let m = e.to_string();
            assert_eq!(e.exit_code(), 2, "{m}");
            assert!(m.contains(&*path.to_string_lossy()), "{m}");
            assert!(m.contains(needle), "expected \"{needle}\" in: {m}");
        }
        v[2].y = f64::NAN;
        let nan = write(d.path(), "nan.stl", &stl_binary(&v, &t, b""));
        assert!(TriMesh::read(&nan)
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        let missing = d.path().join("missing.stl");
        let e = TriMesh::read(&missing).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("does not exist"));
    }

    #[test]
    fn closest_point_matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // A bumpy sphere of many triangles.
        let (nu, nv) = (24, 16);
        let mut v = Vec::new();
        for i in 0..=nv {
            for j in 0..nu {
                let th = std::f64::consts::PI * i as f64 / nv as f64;
                let ph = 2.0 * std::f64::consts::PI * j as f64 / nu as f64;
                let r = 5.0 + rng.gen_range(-0.5..0.5);
                v.push(Point3::new(
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ));
            }
        }
        let mut t = Vec::new();
        for i in 0..nv {
            for j in 0..nu {
                let a = (i * nu + j) as u32;
                let b = (i * nu + (j + 1) % nu) as u32;
                let c = a + nu as u32;
                let d = b + nu as u32;
                t.push([a, b, d]);
                t.push([a, d, c]);
            }
        }
        let mesh = TriMesh::new(v, t).unwrap();
        let surface = MeshSurface::new(mesh.clone());
        for _ in 0..300 {
            let p = Point3::new(
                rng.gen_range(-9.0..9.0),
                rng.gen_range(-9.0..9.0),
                rng.gen_range(-9.0..9.0),
            );
            let brute = (0..mesh.triangles().len())
                .map(|k| {
                    let [a, b, c] = mesh.triangle(k);
                    (closest_point_on_triangle(&p, &a, &b, &c) - p).norm()
                })
                .fold(f64::INFINITY, f64::min);
            let q = surface.closest_point(&p);
            assert!(
                (q.distance_mm - brute).abs() < 1e-12,
                "{} vs {brute}",
                q.distance_mm
            );
            assert!(((q.point - p).norm() - q.distance_mm).abs() < 1e-12);
            // From any triangle, near or far (or none, or out of range): the same answer.
            let n = mesh.triangles().len();
            for hint in [
                Some(q.triangle),
                Some(rng.gen_range(0..n)),
                Some(n + 7),
                None,
            ] {
                let h = surface.closest_point_from(&p, hint);
                assert_eq!(h.distance_mm, q.distance_mm, "hint {hint:?}");
                assert_eq!(h.point, q.point, "hint {hint:?}");
            }
        }
        let pts: Vec<Point3<f64>> = mesh.vertices().to_vec();
        let index = PointIndex::new(pts.clone());
        for _ in 0..100 {
            let p = Point3::new(rng.gen_range(-6.0..6.0), 0.3, rng.gen_range(-6.0..6.0));
            let brute = pts
                .iter()
                .map(|q| (q - p).norm())
                .fold(f64::INFINITY, f64::min);
            assert!((index.nearest(&p).unwrap().1 - brute).abs() < 1e-12);
        }
        assert!(PointIndex::new(Vec::new())
            .nearest(&Point3::origin())
            .is_none());
    }

    #[test]
    fn closest_point_on_triangle_regions() {
        let a = Point3::new(0.0, 0.0, 0.0);
        let b = Point3::new(2.0, 0.0, 0.0);
        let c = Point3::new(0.0, 2.0, 0.0);
        let cp = |p: Point3<f64>| closest_point_on_triangle(&p, &a, &b, &c);
        assert_eq!(cp(Point3::new(0.5, 0.5, 3.0)), Point3::new(0.5, 0.5, 0.0));
        assert_eq!(cp(Point3::new(-1.0, -1.0, 0.0)), a);
        assert_eq!(cp(Point3::new(3.0, -1.0, 1.0)), b);
        assert_eq!(cp(Point3::new(1.0, -1.0, 0.0)), Point3::new(1.0, 0.0, 0.0));
        assert_eq!(cp(Point3::new(2.0, 2.0, 0.0)), Point3::new(1.0, 1.0, 0.0));
        // A sliver (colinear corners) still gives a point on it.
        let s = closest_point_on_triangle(
            &Point3::new(1.0, 1.0, 0.0),
            &a,
            &b,
            &Point3::new(1.0, 0.0, 0.0),
        );
        assert!((s - Point3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    }
}

/// Meshes for tests: marching tetrahedra of a signed distance function (negative inside).
#[cfg(test)]
pub(crate) mod test_meshes {
    use super::*;

    /// Distance from `p` to the segment `a`–`b`, minus `r` (a capsule).
    pub fn capsule(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> f64 {
        (closest_point_on_segment(p, a, b) - p).norm() - r
    }

    /// The zero level set of `sdf` sampled on a grid of spacing `h` over `[lo, hi]`, by the
    /// production mesher (`geometry::isosurface::marching_tetrahedra`). Where the inside
    /// reaches the box, the surface stays open there.
    pub fn marching_tetrahedra(
        sdf: impl Fn(&Point3<f64>) -> f64,
        lo: Point3<f64>,
        hi: Point3<f64>,
        h: f64,
    ) -> TriMesh {
        let n = [0, 1, 2].map(|k| ((hi[k] - lo[k]) / h).ceil() as usize + 1);
        let pos = |x: f64, y: f64, z: f64| lo + Vector3::new(x, y, z) * h;
        let mut values = Vec::with_capacity(n[0] * n[1] * n[2]);
        for z in 0..n[2] {
            for y in 0..n[1] {
                for x in 0..n[0] {
                    let v = sdf(&pos(x as f64, y as f64, z as f64)) as f32;
                    values.push(if v == 0.0 { 1e-12 } else { v });
                }
            }
        }
        let (vertices, triangles) =
            crate::geometry::isosurface::marching_tetrahedra(n, &values, pos, |p| p);
        TriMesh::new(vertices, triangles).expect("a surface crosses the grid")
    }

    #[test]
    fn marching_tetrahedra_makes_a_closed_sphere() {
        let m = marching_tetrahedra(
            |p| p.coords.norm() - 3.0,
            Point3::new(-4.0, -4.0, -4.0),
            Point3::new(4.0, 4.0, 4.0),
            0.25,
        );
        assert!(m.edges().iter().all(|(_, n)| *n == 2));
        let area = m.area();
        let ideal = 4.0 * std::f64::consts::PI * 9.0;
        assert!((area - ideal).abs() / ideal < 0.03, "{area} vs {ideal}");
        // Outward normals: the signed volume is positive.
        let vol: f64 = (0..m.triangles().len())
            .map(|t| {
                let [a, b, c] = m.triangle(t);
                a.coords.dot(&b.coords.cross(&c.coords)) / 6.0
            })
            .sum();
        assert!(vol > 0.0);
    }
}
