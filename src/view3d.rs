//! The interactive 3-D view of `report.html`: the CT surface (decimated by vertex clustering to
//! a size a browser draws smoothly), each query's localized trajectory coloured by time, the
//! unlocalized stretches as dashed grey lines, and the calyces reached, missed or unknown when
//! the anatomy metrics exist. Self-contained and offline: the data is JSON inside the page and
//! the viewer is RAUL's own small script (`view3d.js`, no library) drawing on a 2-D canvas —
//! no WebGL, so it works in any browser and in headless Chromium without a GPU.
//!
//! Drag to turn, wheel to zoom, double-click to reset; a menu picks the query. Once drawn, the
//! view's element carries `data-drawn` (what it drew), or `data-error` if it failed.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Point3, Vector3};
use serde::Serialize;

use crate::geometry::mesh::TriMesh;

/// The viewer script, included once per page.
const SCRIPT: &str = include_str!("view3d.js");

/// The CSS of the viewer, included once per page.
pub const STYLE: &str =
    ".view3d{border:1px solid #ccc;border-radius:4px;padding:6px;margin:8px 0;max-width:820px}\
.view3d canvas{width:100%;height:auto;background:#fbfbfb;cursor:grab;touch-action:none}\
.view3d .bar{font-size:13px;margin-bottom:4px}.view3d .bar select{margin-left:4px}";

/// The most triangles the view draws.
pub const MAX_TRIANGLES: usize = 6000;

/// A calyx as the view shows it for one query.
#[derive(Debug, Clone, Serialize)]
pub struct ViewCalyx {
    pub name: String,
    pub tip_mm: [f64; 3],
    /// `visited`, `missed` or `unknown`.
    pub status: String,
}

/// One query's trajectory: every frame's time, and its camera centre (CT mm) when localized.
#[derive(Debug, Clone, Serialize)]
pub struct ViewQuery {
    pub id: String,
    pub group: String,
    pub t_s: Vec<f64>,
    pub position_mm: Vec<Option<[f64; 3]>>,
    pub calyces: Vec<ViewCalyx>,
}

#[derive(Serialize)]
struct ViewData<'a> {
    /// Flat vertex coordinates (mm, 0.1 mm precision) and triangle indices.
    v: Vec<f64>,
    f: Vec<u32>,
    frame: &'a str,
    queries: Vec<CompactQuery<'a>>,
}

#[derive(Serialize)]
struct CompactQuery<'a> {
    id: &'a str,
    group: &'a str,
    t: Vec<f64>,
    /// Per frame `[x, y, z]` or `null`.
    p: Vec<Option<[f64; 3]>>,
    calyces: &'a [ViewCalyx],
}

fn round(v: f64, scale: f64) -> f64 {
    (v * scale).round() / scale
}

/// `mesh` with at most `max_triangles` triangles, by vertex clustering on a uniform grid: the
/// vertices of a cell merge at their mean, triangles that collapse are dropped.
pub fn decimate(mesh: &TriMesh, max_triangles: usize) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
    let verts = mesh.vertices();
    let tris = mesh.triangles();
    if tris.len() <= max_triangles {
        return (verts.to_vec(), tris.to_vec());
    }
    let (lo, _) = mesh.bounds();
    // About two triangles per cell of the surface.
    let (lo2, hi2) = mesh.bounds();
    let mut cell = (2.0 * mesh.area() / max_triangles as f64)
        .sqrt()
        .max(1e-6 * (hi2 - lo2).norm())
        .max(1e-9);
    loop {
        let mut id_of: HashMap<[i64; 3], u32> = HashMap::new();
        let mut sum: Vec<(Vector3<f64>, usize)> = Vec::new();
        let map: Vec<u32> = verts
            .iter()
            .map(|p| {
                let k = [0, 1, 2].map(|a| ((p[a] - lo[a]) / cell).floor() as i64);
                let id = *id_of.entry(k).or_insert_with(|| {
                    sum.push((Vector3::zeros(), 0));
                    (sum.len() - 1) as u32
                });
                sum[id as usize].0 += p.coords;
                sum[id as usize].1 += 1;
                id
            })
            .collect();
        let mut seen = std::collections::HashSet::new();
        let out: Vec<[u32; 3]> = tris
            .iter()
            .map(|t| t.map(|i| map[i as usize]))
            .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
            .filter(|t| {
                let mut k = *t;
                k.sort_unstable();
                seen.insert(k)
            })
            .collect();
        if out.len() <= max_triangles {
            let v = sum
                .iter()
                .map(|(s, n)| Point3::from(s / *n as f64))
                .collect();
            return (v, out);
        }
        cell *= 1.15;
    }
}

/// The HTML of one view (`dom_id` unique in the page), without the script ([`script`]).
pub fn fragment(dom_id: &str, mesh: &TriMesh, frame: &str, queries: &[ViewQuery]) -> String {
    let (v, f) = decimate(mesh, MAX_TRIANGLES);
    let data = ViewData {
        v: v.iter()
            .flat_map(|p| [p.x, p.y, p.z])
            .map(|c| round(c, 10.0))
            .collect(),
        f: f.iter().flatten().copied().collect(),
        frame,
        queries: queries
            .iter()
            .map(|q| CompactQuery {
                id: &q.id,
                group: &q.group,
                t: q.t_s.iter().map(|t| round(*t, 1000.0)).collect(),
                p: q.position_mm
                    .iter()
                    .map(|p| p.map(|p| p.map(|c| round(c, 100.0))))
                    .collect(),
                calyces: &q.calyces,
            })
            .collect(),
    };
    // JSON inside <script>: no "<" at all, so nothing in it can end or open an element.
    let json = serde_json::to_string(&data)
        .unwrap_or_else(|_| "{}".into())
        .replace('<', "\\u003c");
    let mut s = String::new();
    let _ = write!(
        s,
        "<div class=\"view3d\" id=\"{dom_id}\">\
         <div class=\"bar\">3-D view ({frame} mm): drag to turn, wheel to zoom, double-click to reset.\
         <label> Query <select></select></label> <span class=\"summary\"></span></div>\
         <canvas width=\"800\" height=\"560\"></canvas>\
         <script type=\"application/json\">{json}</script></div>"
    );
    s
}

/// The viewer's `<script>` (once per page, after the views).
pub fn script() -> String {
    format!("<script>\n{SCRIPT}\n</script>")
}

/// A view of the CT mesh at `mesh_path` (`None` when it does not read).
pub fn fragment_for_mesh(
    dom_id: &str,
    mesh_path: &Path,
    frame: &str,
    queries: &[ViewQuery],
) -> Option<String> {
    let mesh = TriMesh::read(mesh_path).ok()?;
    Some(fragment(dom_id, &mesh, frame, queries))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::{capsule, marching_tetrahedra};

    #[test]
    fn decimation_keeps_the_shape_within_a_cell_and_the_triangle_budget() {
        let (a, b) = (Point3::new(0.0, 0.0, 0.0), Point3::new(0.0, 0.0, 30.0));
        let mesh = marching_tetrahedra(
            |p| capsule(p, &a, &b, 5.0),
            Point3::new(-6.0, -6.0, -6.0),
            Point3::new(6.0, 6.0, 36.0),
            0.3,
        );
        assert!(mesh.triangles().len() > 4 * 2000);
        let (v, f) = decimate(&mesh, 2000);
        assert!(f.len() <= 2000 && f.len() > 500, "{}", f.len());
        let cell = (2.0 * mesh.area() / 2000.0).sqrt() * 1.15f64.powi(5);
        for p in &v {
            let d = (Point3::new(0.0, 0.0, p.z.clamp(0.0, 30.0)) - p).norm();
            assert!((d - 5.0).abs() < cell, "{d} vs cell {cell}");
        }
        // Small meshes are kept as they are.
        let (v2, f2) = decimate(&mesh, usize::MAX);
        assert_eq!(
            (v2.len(), f2.len()),
            (mesh.vertices().len(), mesh.triangles().len())
        );
    }

    #[test]
    fn the_fragment_embeds_its_data_safely() {
        let mesh = TriMesh::new(
            vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
            ],
            vec![[0, 1, 2]],
        )
        .unwrap();
        let q = ViewQuery {
            id: "p01</script>".into(),
            group: "expert".into(),
            t_s: vec![0.0, 0.1],
            position_mm: vec![Some([0.123456, 0.0, 0.0]), None],
            calyces: Vec::new(),
        };
        let html = fragment("v1", &mesh, "RAS", &[q]);
        assert!(
            !html.contains("p01</script>") && html.contains("p01\\u003c/script>"),
            "{html}"
        );
        assert!(html.contains("[0.12,0.0,0.0],null"), "{html}");
    }
}
