//! A surface mesh from a labelmap (the CT segmentation's collecting system): the structure's
//! voxels as an indicator, lightly blurred (Gaussian, σ = 0.6 voxel) so that vertices fall
//! between voxel centres instead of on a staircase — but never across one: a voxel of the
//! structure stays inside and any other outside, so one-voxel-thin parts survive —, its 0.5
//! level set by marching tetrahedra
//! (each cube split into six tetrahedra along its main diagonal: no ambiguous cases, a closed
//! 2-manifold), then Taubin smoothing (λ/μ, which does not shrink like plain Laplacian
//! smoothing) and a final offset along the vertex normals that gives the mesh back the
//! voxels' volume — "converted to a smoothed surface mesh", as the paper does in Slicer.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};

use crate::geometry::labelmap::Labelmap;
use crate::geometry::mesh::TriMesh;

/// How a labelmap becomes a surface.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceOptions {
    /// Taubin smoothing iterations (each a shrinking and an inflating step); 0: none.
    pub smoothing_iterations: usize,
    /// Gaussian blur of the indicator before the level set, in voxels (0: none).
    pub blur_voxels: f64,
}

impl Default for SurfaceOptions {
    fn default() -> Self {
        SurfaceOptions {
            smoothing_iterations: 15,
            blur_voxels: 0.6,
        }
    }
}

/// What the surface is and how it was made.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SurfaceReport {
    pub voxels: usize,
    /// The structure's volume by its voxel count, mm³.
    pub voxel_volume_mm3: f64,
    /// The mesh's enclosed volume, mm³ (equal to the voxels' after the volume correction).
    pub mesh_volume_mm3: f64,
    /// The volume correction: how far the vertices were moved along their normals, mm.
    pub volume_offset_mm: f64,
    pub vertices: usize,
    pub triangles: usize,
    /// Edges not shared by exactly two triangles (0: a closed surface).
    pub open_edges: usize,
}

/// The surface of the voxels of `map`'s `layer` equal to `value`, in mm (RAS, or LPS when
/// `lps`). `None` when no voxel has the value.
pub fn labelmap_surface(
    map: &Labelmap,
    layer: usize,
    value: i32,
    lps: bool,
    options: &SurfaceOptions,
) -> Option<(TriMesh, SurfaceReport)> {
    let [nx, ny, nz] = map.size;
    let data = &map.layers[layer];
    let at = |i: usize, j: usize, k: usize| data[(k * ny + j) * nx + i] == value;
    // The structure's bounding box, padded so that the blurred indicator reaches 0 inside the
    // sub-grid (voxels outside the file are outside the structure).
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    let mut voxels = 0;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                if at(i, j, k) {
                    voxels += 1;
                    for (a, v) in [i, j, k].into_iter().enumerate() {
                        lo[a] = lo[a].min(v);
                        hi[a] = hi[a].max(v);
                    }
                }
            }
        }
    }
    if voxels == 0 {
        return None;
    }
    let radius = (3.0 * options.blur_voxels).ceil() as i64;
    let pad = radius + 2;
    let start: [i64; 3] = std::array::from_fn(|a| lo[a] as i64 - pad);
    let dims: [usize; 3] = std::array::from_fn(|a| (hi[a] - lo[a]) + 1 + 2 * pad as usize);
    let index = |x: usize, y: usize, z: usize| (z * dims[1] + y) * dims[0] + x;
    let mut field = vec![0f32; dims[0] * dims[1] * dims[2]];
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let (i, j, k) = (
                    x as i64 + start[0],
                    y as i64 + start[1],
                    z as i64 + start[2],
                );
                if i >= 0
                    && j >= 0
                    && k >= 0
                    && (i as usize) < nx
                    && (j as usize) < ny
                    && (k as usize) < nz
                    && at(i as usize, j as usize, k as usize)
                {
                    field[index(x, y, z)] = 1.0;
                }
            }
        }
    }
    if options.blur_voxels > 0.0 {
        let inside: Vec<bool> = field.iter().map(|&v| v > 0.5).collect();
        blur(&mut field, dims, options.blur_voxels, radius as usize);
        // The blur only moves the surface between voxel centres: every voxel of the structure
        // stays inside and every other outside, so a structure one voxel thin (a narrow
        // infundibulum) keeps its voxels and its connections.
        for (v, &inside) in field.iter_mut().zip(&inside) {
            *v = if inside { v.max(0.75) } else { v.min(0.25) };
        }
    }
    // Negative inside, as the mesher expects.
    for v in field.iter_mut() {
        *v = 0.5 - *v;
        if *v == 0.0 {
            *v = 1e-6;
        }
    }
    let to_mm = |x: f64, y: f64, z: f64| {
        let p = map.voxel_mm(
            x + start[0] as f64,
            y + start[1] as f64,
            z + start[2] as f64,
            crate::config::AnatomicalFrame::Ras,
        );
        if lps {
            Point3::new(-p.x, -p.y, p.z)
        } else {
            p
        }
    };
    let (vertices, triangles) = marching_tetrahedra(dims, &field, to_mm, |p| p);
    let mut vertices = vertices;
    let voxel_volume = voxels as f64 * map.voxel_volume_mm3();
    taubin_smooth(&mut vertices, &triangles, options.smoothing_iterations);
    let mut offset = 0.0;
    // At most half the smallest voxel edge in all: a correction that large means the surface
    // is not the voxels' (parts thinner than the blur), and inflating it would not help.
    let max_offset = 0.5
        * [0, 1, 2]
            .map(|a| map.direction.column(a).norm())
            .into_iter()
            .fold(f64::INFINITY, f64::min);
    for _ in 0..3 {
        let v = enclosed_volume(&vertices, &triangles);
        let (normals, area) = vertex_normals(&vertices, &triangles);
        if area <= 0.0 {
            break;
        }
        let d = ((voxel_volume - v) / area).clamp(-max_offset - offset, max_offset - offset);
        offset += d;
        for (p, n) in vertices.iter_mut().zip(&normals) {
            *p += n * d;
        }
    }
    let mesh = TriMesh::new(vertices, triangles).ok()?;
    let open_edges = mesh.edges().iter().filter(|(_, n)| *n != 2).count();
    let report = SurfaceReport {
        voxels,
        voxel_volume_mm3: voxel_volume,
        mesh_volume_mm3: enclosed_volume(mesh.vertices(), mesh.triangles()),
        volume_offset_mm: offset,
        vertices: mesh.vertices().len(),
        triangles: mesh.triangles().len(),
        open_edges,
    };
    Some((mesh, report))
}

/// Separable Gaussian blur of a grid (i fastest), σ in voxels, kernel `radius` voxels.
fn blur(field: &mut [f32], dims: [usize; 3], sigma: f64, radius: usize) {
    let w: Vec<f32> = {
        let raw: Vec<f64> = (0..=2 * radius)
            .map(|t| {
                let d = t as f64 - radius as f64;
                (-0.5 * d * d / (sigma * sigma)).exp()
            })
            .collect();
        let s: f64 = raw.iter().sum();
        raw.iter().map(|v| (v / s) as f32).collect()
    };
    let stride = [1, dims[0], dims[0] * dims[1]];
    let mut tmp = vec![0f32; field.len()];
    for axis in 0..3 {
        let n = dims[axis];
        for (idx, out) in tmp.iter_mut().enumerate() {
            let c = (idx / stride[axis]) % n;
            let mut acc = 0f32;
            for (t, wt) in w.iter().enumerate() {
                let p = c as i64 + t as i64 - radius as i64;
                if p >= 0 && (p as usize) < n {
                    acc += wt * field[idx - c * stride[axis] + p as usize * stride[axis]];
                }
            }
            *out = acc;
        }
        field.copy_from_slice(&tmp);
    }
}

/// The six tetrahedra of a cube (corner bit 0 = +x, 1 = +y, 2 = +z), all sharing the diagonal
/// 0-7, so that neighbouring cubes' faces agree.
const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

/// The zero level set of `values` (a `dims` grid, x fastest; negative inside), RAUL's one
/// mesher (the labelmap surface here, the synthetic phantom's CT surface in `synth::mesh`, the
/// test meshes): grid node `(x, y, z)` lies at `to_mm(x, y, z)`, a vertex where the values
/// change sign along an edge of a tetrahedron, linearly between the edge's nodes in mm. Each
/// vertex is stored as `store` returns it (the synthetic phantom rounds to `f32`, the precision
/// it writes, so that the orientation test sees the written corners). Triangles face outward
/// (towards positive values) whatever the handedness of `to_mm`. A node exactly at 0 must be
/// nudged by the caller (it would give coincident vertices).
pub fn marching_tetrahedra<T: Copy + Into<f64>>(
    dims: [usize; 3],
    values: &[T],
    to_mm: impl Fn(f64, f64, f64) -> Point3<f64>,
    store: impl Fn(Point3<f64>) -> Point3<f64>,
) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
    let index = |x: usize, y: usize, z: usize| (z * dims[1] + y) * dims[0] + x;
    let pos = |i: usize| {
        to_mm(
            (i % dims[0]) as f64,
            ((i / dims[0]) % dims[1]) as f64,
            (i / (dims[0] * dims[1])) as f64,
        )
    };
    let value = |i: usize| -> f64 { values[i].into() };
    let mut vertices: Vec<Point3<f64>> = Vec::new();
    let mut on_edge: HashMap<(usize, usize), u32> = HashMap::new();
    let mut triangles = Vec::new();
    for z in 0..dims[2].saturating_sub(1) {
        for y in 0..dims[1].saturating_sub(1) {
            for x in 0..dims[0].saturating_sub(1) {
                let corners: [usize; 8] = std::array::from_fn(|c| {
                    index(x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1))
                });
                let inside = corners.iter().filter(|&&c| value(c) < 0.0).count();
                if inside == 0 || inside == 8 {
                    continue;
                }
                for tet in TETS {
                    let t = tet.map(|c| corners[c]);
                    let (ins, outs): (Vec<usize>, Vec<usize>) =
                        t.iter().partition(|&&c| value(c) < 0.0);
                    if ins.is_empty() || outs.is_empty() {
                        continue;
                    }
                    let mut vert = |a: usize, b: usize| -> u32 {
                        *on_edge.entry((a.min(b), a.max(b))).or_insert_with(|| {
                            let (va, vb) = (value(a), value(b));
                            let s = va / (va - vb);
                            let (pa, pb) = (pos(a), pos(b));
                            vertices.push(store(pa + (pb - pa) * s));
                            (vertices.len() - 1) as u32
                        })
                    };
                    let tris: Vec<[u32; 3]> = match ins.len() {
                        1 | 3 => {
                            let (lone, others) = if ins.len() == 1 {
                                (ins[0], &outs)
                            } else {
                                (outs[0], &ins)
                            };
                            vec![[
                                vert(lone, others[0]),
                                vert(lone, others[1]),
                                vert(lone, others[2]),
                            ]]
                        }
                        _ => {
                            let a = vert(ins[0], outs[0]);
                            let b = vert(ins[0], outs[1]);
                            let c = vert(ins[1], outs[1]);
                            let d = vert(ins[1], outs[0]);
                            vec![[a, b, c], [a, c, d]]
                        }
                    };
                    let centroid = |s: &[usize]| {
                        s.iter().map(|&c| pos(c).coords).sum::<Vector3<f64>>() / s.len() as f64
                    };
                    let outward = centroid(&outs) - centroid(&ins);
                    for mut tri in tris {
                        let [p0, p1, p2] = tri.map(|v| vertices[v as usize]);
                        if (p1 - p0).cross(&(p2 - p0)).dot(&outward) < 0.0 {
                            tri.swap(1, 2);
                        }
                        triangles.push(tri);
                    }
                }
            }
        }
    }
    (vertices, triangles)
}

/// Taubin λ|μ smoothing with uniform weights (λ = 0.5, μ = −0.53).
pub fn taubin_smooth(vertices: &mut [Point3<f64>], triangles: &[[u32; 3]], iterations: usize) {
    if iterations == 0 {
        return;
    }
    let mut neighbours: Vec<Vec<u32>> = vec![Vec::new(); vertices.len()];
    for t in triangles {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            neighbours[a as usize].push(b);
            neighbours[b as usize].push(a);
        }
    }
    for n in neighbours.iter_mut() {
        n.sort_unstable();
        n.dedup();
    }
    let mut next = vertices.to_vec();
    for _ in 0..iterations {
        for factor in [0.5, -0.53] {
            for (i, n) in neighbours.iter().enumerate() {
                if n.is_empty() {
                    continue;
                }
                let mean = n
                    .iter()
                    .map(|&j| vertices[j as usize].coords)
                    .sum::<Vector3<f64>>()
                    / n.len() as f64;
                next[i] = vertices[i] + (mean - vertices[i].coords) * factor;
            }
            vertices.copy_from_slice(&next);
        }
    }
}

/// The volume enclosed by a closed, outward-facing mesh (divergence theorem), mm³.
pub fn enclosed_volume(vertices: &[Point3<f64>], triangles: &[[u32; 3]]) -> f64 {
    triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| vertices[i as usize].coords);
            a.dot(&b.cross(&c))
        })
        .sum::<f64>()
        / 6.0
}

/// Area-weighted unit vertex normals and the total area.
fn vertex_normals(vertices: &[Point3<f64>], triangles: &[[u32; 3]]) -> (Vec<Vector3<f64>>, f64) {
    let mut n = vec![Vector3::zeros(); vertices.len()];
    let mut area = 0.0;
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        let w = (b - a).cross(&(c - a));
        area += 0.5 * w.norm();
        for &i in t {
            n[i as usize] += w;
        }
    }
    for v in n.iter_mut() {
        let l = v.norm();
        if l > 0.0 {
            *v /= l;
        }
    }
    (n, area)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn ball_map(r: f64, spacing: [f64; 3]) -> Labelmap {
        let size = spacing.map(|s| (2.0 * (r + 3.0) / s).ceil() as usize);
        let c: [f64; 3] = std::array::from_fn(|a| (size[a] - 1) as f64 * spacing[a] / 2.0);
        let mut v = vec![0i32; size.iter().product()];
        for k in 0..size[2] {
            for j in 0..size[1] {
                for i in 0..size[0] {
                    let p = [i, j, k];
                    let d2: f64 = (0..3)
                        .map(|a| (p[a] as f64 * spacing[a] - c[a]).powi(2))
                        .sum();
                    if d2 <= r * r {
                        v[(k * size[1] + j) * size[0] + i] = 1;
                    }
                }
            }
        }
        Labelmap {
            path: "ball".into(),
            format: "test",
            file_frame: "RAS".into(),
            size,
            direction: Matrix3::from_diagonal(&Vector3::from(spacing)),
            origin: Vector3::zeros(),
            layers: vec![v],
            segments: Vec::new(),
        }
    }

    #[test]
    fn a_voxel_ball_becomes_a_closed_smooth_sphere_of_its_volume() {
        let r = 5.0;
        let map = ball_map(r, [0.5, 0.6, 0.7]);
        let (mesh, rep) = labelmap_surface(&map, 0, 1, false, &SurfaceOptions::default()).unwrap();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
        println!("{rep:?} exact {exact:.1}");
        assert_eq!(rep.open_edges, 0);
        assert!((rep.mesh_volume_mm3 - rep.voxel_volume_mm3).abs() / rep.voxel_volume_mm3 < 1e-3);
        assert!((rep.mesh_volume_mm3 - exact).abs() / exact < 0.02);
        // Every vertex near the sphere (smooth: no staircase left).
        let c = Point3::from(map.direction * Vector3::from(map.size.map(|n| (n - 1) as f64 / 2.0)));
        let off: Vec<f64> = mesh
            .vertices()
            .iter()
            .map(|p| ((p - c).norm() - r).abs())
            .collect();
        let worst = off.iter().cloned().fold(0.0, f64::max);
        let mean = off.iter().sum::<f64>() / off.len() as f64;
        println!("off the sphere: mean {mean:.3} mm, worst {worst:.3} mm");
        // Within half the largest voxel everywhere, a small fraction of it on average.
        assert!(worst < 0.35 && mean < 0.1, "mean {mean}, worst {worst} mm");
    }

    #[test]
    fn a_line_one_voxel_thin_stays_one_closed_piece() {
        // A 1-voxel-thick line of 20 voxels (a narrow infundibulum on a coarse CT): the blur
        // alone would lose it (a line's blurred peak is 0.44 < 0.5).
        let size = [24, 5, 5];
        let mut v = vec![0i32; 24 * 25];
        for i in 2..22 {
            v[(2 * 5 + 2) * 24 + i] = 1;
        }
        let map = Labelmap {
            path: "line".into(),
            format: "test",
            file_frame: "RAS".into(),
            size,
            direction: Matrix3::identity(),
            origin: Vector3::zeros(),
            layers: vec![v],
            segments: Vec::new(),
        };
        let (mesh, rep) = labelmap_surface(&map, 0, 1, false, &SurfaceOptions::default()).unwrap();
        assert_eq!(rep.open_edges, 0);
        println!("{rep:?}");
        assert!((rep.mesh_volume_mm3 - 20.0).abs() < 2.0, "{rep:?}");
        // One piece: every vertex reachable from the first through edges.
        let mut seen = vec![false; mesh.vertices().len()];
        let mut stack = vec![0u32];
        let edges = mesh.edges();
        let mut adj = vec![Vec::new(); seen.len()];
        for ([a, b], _) in &edges {
            adj[*a as usize].push(*b);
            adj[*b as usize].push(*a);
        }
        while let Some(i) = stack.pop() {
            if !std::mem::replace(&mut seen[i as usize], true) {
                stack.extend(&adj[i as usize]);
            }
        }
        assert!(seen.iter().all(|&s| s), "the line came apart");
    }

    #[test]
    fn an_empty_label_gives_no_surface() {
        let map = ball_map(2.0, [1.0, 1.0, 1.0]);
        assert!(labelmap_surface(&map, 0, 5, false, &SurfaceOptions::default()).is_none());
    }
}
