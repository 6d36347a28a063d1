//! The CT surface: the zero level set of the anatomy's SDF, sampled on a grid and meshed by
//! RAUL's one mesher (`geometry::isosurface::marching_tetrahedra`: every cube split into six
//! tetrahedra along its main diagonal; unlike the 256-case cube table it has no ambiguous cases,
//! so the mesh is a closed 2-manifold, every edge shared by exactly two triangles). The corners
//! are kept at `f32`, the precision of the binary STL and PLY (mm) it is written as.

use nalgebra::{Point3, Vector3};

use super::anatomy::Anatomy;
use crate::error::{Error, Result};
use crate::geometry::isosurface::marching_tetrahedra;
use crate::geometry::mesh::TriMesh;

/// The header of the STL and the comment of the PLY the phantom's surface is written as.
pub const SURFACE_HEADER: &str = "RAUL synthetic phantom CT surface, mm";

/// The surface of `anatomy` on a grid of spacing `h` mm.
pub fn ct_surface(anatomy: &Anatomy, h: f64) -> Result<TriMesh> {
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
                    let p = lo + Vector3::new(x as f64, y as f64, z as f64) * h;
                    let mut v = anatomy.sdf(&p);
                    // A node exactly on the surface would give coincident vertices.
                    if v.abs() < 1e-9 {
                        v = 1e-9;
                    }
                    slab[y * n[0] + x] = v;
                }
            }
        });
    let to_mm = |x: f64, y: f64, z: f64| Point3::from(lo + Vector3::new(x, y, z) * h);
    let as_f32 = |p: Point3<f64>| p.map(|c| c as f32 as f64);
    let (vertices, triangles) = marching_tetrahedra(n, &vals, to_mm, as_f32);
    TriMesh::new(vertices, triangles)
        .map_err(|e| Error::Internal(format!("the synthetic CT surface: {e}")))
}
