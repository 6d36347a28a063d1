//! The CT surface: the zero level set of the anatomy's SDF, extracted by marching tetrahedra
//! (the marching-cubes variant that splits every cube into six tetrahedra along its main
//! diagonal). Unlike the 256-case cube table it has no ambiguous cases, so the mesh is a closed
//! 2-manifold: every edge is shared by exactly two triangles. Written as binary STL and PLY (mm).

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use nalgebra::Vector3;

use super::anatomy::Anatomy;
use crate::atomic::write_atomic;
use crate::error::Result;

type V3 = Vector3<f64>;

#[derive(Debug, Clone, Default)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// The six tetrahedra of a cube (corner bit 0 = +x, 1 = +y, 2 = +z), all sharing the diagonal
/// 0-7. The same split in every cube makes neighbouring faces agree.
const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

impl Mesh {
    /// Extract the surface of `anatomy` on a grid of spacing `h` mm.
    pub fn from_anatomy(anatomy: &Anatomy, h: f64) -> Mesh {
        use rayon::prelude::*;
        let (lo, hi) = anatomy.bounds(2.0 * h + 1.0);
        let n = [
            ((hi.x - lo.x) / h).ceil() as usize + 1,
            ((hi.y - lo.y) / h).ceil() as usize + 1,
            ((hi.z - lo.z) / h).ceil() as usize + 1,
        ];
        let plane = n[0] * n[1];
        let mut vals = vec![0f64; plane * n[2]];
        vals.par_chunks_mut(plane)
            .enumerate()
            .for_each(|(z, slab)| {
                for y in 0..n[1] {
                    for x in 0..n[0] {
                        let p = lo + V3::new(x as f64, y as f64, z as f64) * h;
                        let mut v = anatomy.sdf(&p);
                        // A node exactly on the surface would give coincident vertices.
                        if v.abs() < 1e-9 {
                            v = 1e-9;
                        }
                        slab[y * n[0] + x] = v;
                    }
                }
            });
        let index = |x: usize, y: usize, z: usize| (z * n[1] + y) * n[0] + x;
        let pos = |i: usize| {
            let x = i % n[0];
            let y = (i / n[0]) % n[1];
            let z = i / plane;
            lo + V3::new(x as f64, y as f64, z as f64) * h
        };
        let mut mesh = Mesh::default();
        let mut edge_vertex: HashMap<(usize, usize), u32> = HashMap::new();
        let mut vertex_on = |a: usize, b: usize, mesh: &mut Mesh| -> u32 {
            let key = (a.min(b), a.max(b));
            *edge_vertex.entry(key).or_insert_with(|| {
                let (va, vb) = (vals[a], vals[b]);
                let t = va / (va - vb);
                let p = pos(a) + (pos(b) - pos(a)) * t;
                mesh.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
                (mesh.vertices.len() - 1) as u32
            })
        };
        for z in 0..n[2] - 1 {
            for y in 0..n[1] - 1 {
                for x in 0..n[0] - 1 {
                    let corners: [usize; 8] = std::array::from_fn(|c| {
                        index(x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1))
                    });
                    let inside = corners.iter().filter(|&&c| vals[c] < 0.0).count();
                    if inside == 0 || inside == 8 {
                        continue;
                    }
                    for tet in TETS {
                        let t: [usize; 4] = tet.map(|c| corners[c]);
                        let (ins, outs): (Vec<usize>, Vec<usize>) =
                            t.iter().partition(|&&c| vals[c] < 0.0);
                        let tris: Vec<[u32; 3]> = match ins.len() {
                            1 | 3 => {
                                let (lone, others) = if ins.len() == 1 {
                                    (ins[0], outs.clone())
                                } else {
                                    (outs[0], ins.clone())
                                };
                                vec![[
                                    vertex_on(lone, others[0], &mut mesh),
                                    vertex_on(lone, others[1], &mut mesh),
                                    vertex_on(lone, others[2], &mut mesh),
                                ]]
                            }
                            2 => {
                                let a = vertex_on(ins[0], outs[0], &mut mesh);
                                let b = vertex_on(ins[0], outs[1], &mut mesh);
                                let c = vertex_on(ins[1], outs[1], &mut mesh);
                                let d = vertex_on(ins[1], outs[0], &mut mesh);
                                vec![[a, b, c], [a, c, d]]
                            }
                            _ => Vec::new(),
                        };
                        if tris.is_empty() {
                            continue;
                        }
                        // Orient outward: from the lumen (negative) towards positive SDF.
                        let centroid =
                            |s: &[usize]| s.iter().map(|&c| pos(c)).sum::<V3>() / s.len() as f64;
                        let outward = centroid(&outs) - centroid(&ins);
                        for mut tri in tris {
                            let [p0, p1, p2] =
                                tri.map(|v| V3::from(mesh.vertices[v as usize].map(f64::from)));
                            if (p1 - p0).cross(&(p2 - p0)).dot(&outward) < 0.0 {
                                tri.swap(1, 2);
                            }
                            mesh.triangles.push(tri);
                        }
                    }
                }
            }
        }
        mesh
    }

    fn normal(&self, t: &[u32; 3]) -> [f32; 3] {
        let [a, b, c] = t.map(|v| V3::from(self.vertices[v as usize].map(f64::from)));
        let n = (b - a).cross(&(c - a));
        let l = n.norm();
        if l > 0.0 {
            let n = n / l;
            [n.x as f32, n.y as f32, n.z as f32]
        } else {
            [0.0; 3]
        }
    }

    pub fn stl_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(84 + 50 * self.triangles.len());
        let mut header = [b' '; 80];
        let text = b"RAUL synthetic phantom CT surface, mm";
        header[..text.len()].copy_from_slice(text);
        out.extend_from_slice(&header);
        out.extend_from_slice(&(self.triangles.len() as u32).to_le_bytes());
        for t in &self.triangles {
            for v in self.normal(t) {
                out.extend_from_slice(&v.to_le_bytes());
            }
            for &i in t {
                for v in self.vertices[i as usize] {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            out.extend_from_slice(&0u16.to_le_bytes());
        }
        out
    }

    pub fn ply_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let _ = write!(
            out,
            "ply\nformat binary_little_endian 1.0\ncomment RAUL synthetic phantom CT surface, mm\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             element face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.vertices.len(),
            self.triangles.len()
        );
        for v in &self.vertices {
            for c in v {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        for t in &self.triangles {
            out.push(3);
            for &i in t {
                out.extend_from_slice(&(i as i32).to_le_bytes());
            }
        }
        out
    }

    pub fn write_stl(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.stl_bytes())
    }

    pub fn write_ply(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.ply_bytes())
    }
}
