//! Wavefront skeletonization of the collecting-system mesh (paper §Economy of Motion, after
//! Skeletor's `by_wavefront`; facts in `reference/metrics.md` §2), into a centerline tree with
//! node radii, its total length and its end points (calyx tips).
//!
//! 1. Geodesic distance over the mesh graph (Dijkstra, edge lengths in mm) from the origin: the
//!    ureter end — an open boundary loop (all its vertices are sources) or one vertex.
//! 2. Level sets at `step_mm, 2·step_mm, …`, computed exactly on the mesh: each edge crossing a
//!    level gives a point (linear interpolation), the two crossing points of a triangle a
//!    segment, and the segments joined through shared edges form rings. Unlike binning vertices
//!    into bands, this works the same on a fine marching-cubes mesh and on a coarse mesh whose
//!    edges are longer than the step.
//! 3. One node per ring: its length-weighted centroid, radius = mean distance of the ring to it.
//! 4. Parent of a ring: the ring one level down reached by following the shortest-path tree
//!    down from the ring, so the nodes form a tree rooted at the origin (loops in the anatomy
//!    are cut where the wavefronts meet).
//! 5. Ends: an open end ends at its boundary's centroid. A closed end (a calyx cup, a capped
//!    tube) ends, like VMTK's centerlines, at the centre of the largest sphere inscribed in its
//!    end: along the twig the ring centres' distance to the wall (a closest-point query) grows
//!    or stays, then falls on the end cap; the end is where it falls below 95% of its maximum —
//!    one radius before the cap of a tube, the middle of a cup wider than its neck. (Not the
//!    geodesically farthest vertex: a cup hollowed by a papilla folds back towards its neck, so
//!    that vertex lies near the neck.) A twig whose ring centres never get a quarter as far
//!    from the wall as the node it branches from (a bump, a dimple, the cut locus where
//!    wavefronts meet on the wall), or that stays inside that node's inscribed sphere (a split
//!    of the wavefront on an end cap), is not a lumen and goes.
//!
//!    Twigs that are not a lumen go first, round by round, and only then are ends placed, so
//!    an end's twig reaches the branch it really hangs from.
//! 6. Optionally (`paths = "inscribed"`, [`super::inscribed`]) the branches are redrawn from
//!    the origin to each end through the middle of the lumen, VMTK-like.
//!
//! The total length is the sum of node-to-parent distances (Skeletor's convention).

use std::collections::{BinaryHeap, HashMap};
use std::path::Path;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::dijkstra::Queued;
use super::inscribed::{inscribed_paths, EndSpec};
use crate::atomic::write_json_atomic;
use crate::error::{Error, Result};
use crate::geometry::mesh::{MeshSurface, TriMesh};
use crate::geometry::ply;

/// Options of the skeletonization (config `[centerline]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CenterlineOptions {
    /// Geodesic distance between consecutive rings (mm); none: twice the median edge length.
    pub step_mm: Option<f64>,
    /// End closed ends at the inscribed sphere's centre (true) or at the wall (false).
    pub trim_closed_ends: bool,
    /// Twigs shorter than this many lumen radii (at the node they branch from) are spurs and
    /// are removed; 0 keeps every twig.
    pub min_branch_radii: f64,
    /// The branches: `wavefront` — the ring centroids themselves (the paper's Skeletor
    /// convention); `inscribed` — from the origin to the centre of the largest sphere
    /// inscribed in each end the wavefront found, along the path that keeps farthest from
    /// the wall (VMTK's convention: through the middle of a wide chamber).
    pub paths: CenterlinePaths,
}

/// How the branches between the origin and the ends are drawn (config `centerline.paths`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CenterlinePaths {
    Inscribed,
    Wavefront,
}

impl Default for CenterlineOptions {
    fn default() -> Self {
        CenterlineOptions {
            step_mm: None,
            trim_closed_ends: true,
            min_branch_radii: 0.0,
            paths: CenterlinePaths::Wavefront,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CenterlineError {
    #[error("the centerline origin must be three finite numbers (mm)")]
    NonFiniteOrigin,
    #[error("centerline step_mm must be a number > 0, found {0}")]
    InvalidStep(f64),
}

/// Where the wavefront started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OriginKind {
    /// The largest open boundary loop of the mesh (a ureter cut open).
    OpenBoundary,
    /// The vertex with the lowest z (a closed mesh; the ureter points down).
    LowestVertex,
    /// The vertex nearest to a given point.
    GivenVertex,
    /// The boundary loop containing the vertex nearest to a given point.
    GivenBoundary,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CenterlineOrigin {
    pub kind: OriginKind,
    /// The point the wavefront starts from (a vertex, or the loop's centroid).
    pub position_mm: [f64; 3],
    /// Mesh vertices the wavefront starts from.
    pub source_vertices: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CenterlineNode {
    pub position_mm: [f64; 3],
    /// Mean distance of the node's ring to its centre (0 at a closed end's tip).
    pub radius_mm: f64,
    /// Index of the parent node; `None` for the root (the origin end).
    pub parent: Option<usize>,
    /// Distance from the origin (mm): over the surface to the node's ring (wavefront nodes),
    /// along the centerline (inscribed paths).
    pub geodesic_mm: f64,
}

/// The centerline tree (`anatomy/centerline.json`). Nodes are listed parents first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Centerline {
    pub units: String,
    pub origin: CenterlineOrigin,
    pub step_mm: f64,
    pub nodes: Vec<CenterlineNode>,
    /// Σ ‖node − parent‖ (mm).
    pub total_length_mm: f64,
    /// How the branches were drawn (`inscribed` or `wavefront`).
    #[serde(default = "wavefront_paths")]
    pub paths: CenterlinePaths,
    /// The total length of the wavefront tree itself (equal to `total_length_mm` when
    /// `paths = "wavefront"`).
    #[serde(default)]
    pub wavefront_length_mm: f64,
    /// The voxel pitch of the inscribed paths (mm), if they were drawn.
    #[serde(default)]
    pub voxel_mm: Option<f64>,
    /// Node indices of the branch ends other than the root (calyx tips).
    pub end_points: Vec<usize>,
    pub num_mesh_vertices: usize,
    /// Vertices the wavefront never reached (other connected components of the mesh).
    pub unreached_vertices: usize,
    pub convention: String,
    pub warnings: Vec<String>,
}

fn wavefront_paths() -> CenterlinePaths {
    CenterlinePaths::Wavefront
}

impl Centerline {
    /// `(child, parent)` node pairs.
    pub fn edges(&self) -> Vec<[u32; 2]> {
        self.nodes
            .iter()
            .enumerate()
            .filter_map(|(i, n)| n.parent.map(|p| [i as u32, p as u32]))
            .collect()
    }

    pub fn write_json(&self, path: &Path) -> Result<()> {
        write_json_atomic(path, self)
    }

    /// The tree as a PLY polyline (vertices + edges).
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let pts: Vec<Point3<f64>> = self
            .nodes
            .iter()
            .map(|n| Point3::from(n.position_mm))
            .collect();
        ply::write_polyline(path, &pts, &self.edges())
    }
}

/// Read a mesh file and extract its centerline; errors are [`Error::Input`] naming the file.
pub fn centerline_from_file(
    mesh_path: &Path,
    origin: Option<Point3<f64>>,
    options: &CenterlineOptions,
) -> Result<Centerline> {
    let mesh = TriMesh::read(mesh_path)?;
    extract_centerline(&mesh, origin, options)
        .map_err(|e| Error::input(mesh_path, format!("centerline: {e}")))
}

struct UnionFind(Vec<u32>);

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind((0..n as u32).collect())
    }
    fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let p = self.0[x as usize];
            self.0[x as usize] = self.0[p as usize];
            x = p;
        }
        x
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.0[ra.max(rb) as usize] = ra.min(rb);
        }
    }
}

struct Loop {
    vertices: Vec<u32>,
    perimeter: f64,
    centroid: Point3<f64>,
    radius: f64,
}

fn boundary_loops(mesh: &TriMesh, edges: &[([u32; 2], u32)]) -> Vec<Loop> {
    let v = mesh.vertices();
    let mut uf = UnionFind::new(v.len());
    let boundary: Vec<[u32; 2]> = edges
        .iter()
        .filter(|(_, n)| *n == 1)
        .map(|(e, _)| *e)
        .collect();
    for e in &boundary {
        uf.union(e[0], e[1]);
    }
    let mut by_root: HashMap<u32, (Vec<u32>, f64, Vector3<f64>)> = HashMap::new();
    for e in &boundary {
        let r = uf.find(e[0]);
        let entry = by_root
            .entry(r)
            .or_insert_with(|| (Vec::new(), 0.0, Vector3::zeros()));
        let (a, b) = (v[e[0] as usize], v[e[1] as usize]);
        let len = (b - a).norm();
        entry.1 += len;
        entry.2 += (a.coords + b.coords) * 0.5 * len;
        entry.0.extend([e[0], e[1]]);
    }
    let mut loops: Vec<Loop> = by_root
        .into_values()
        .map(|(mut verts, perimeter, weighted)| {
            verts.sort_unstable();
            verts.dedup();
            let centroid = if perimeter > 0.0 {
                Point3::from(weighted / perimeter)
            } else {
                v[verts[0] as usize]
            };
            let radius = verts
                .iter()
                .map(|&i| (v[i as usize] - centroid).norm())
                .sum::<f64>()
                / verts.len() as f64;
            Loop {
                vertices: verts,
                perimeter,
                centroid,
                radius,
            }
        })
        .collect();
    loops.sort_by(|a, b| {
        b.perimeter
            .total_cmp(&a.perimeter)
            .then(a.vertices.cmp(&b.vertices))
    });
    loops
}

/// Where a chain of nodes (ordered from an end with tip `tip` inwards) leaves the end cap:
/// the number of nodes on the cap and the new end point and radius; `None` if every node is
/// on the cap.
fn trim_chain(
    chain: &[(Point3<f64>, f64)],
    tip: &Point3<f64>,
) -> Option<(usize, Point3<f64>, f64)> {
    let f = |(p, r): &(Point3<f64>, f64)| (p - tip).norm() - r;
    // Scan from the inner end outwards: the cap starts at the first node inside it (tiny
    // rings right at the tip may come out either way, so the tip side cannot decide).
    let k = match chain.iter().rposition(|n| f(n) < 0.0) {
        None => 0,
        Some(i) if i + 1 == chain.len() => return None,
        Some(i) => i + 1,
    };
    let (pk, rk) = chain[k];
    if k == 0 {
        let d = (pk - tip).norm();
        let point = if d > 0.0 {
            tip + (pk - tip) * (rk / d)
        } else {
            pk
        };
        return Some((0, point, rk));
    }
    let (pi, ri) = chain[k - 1];
    let (fk, fi) = (f(&chain[k]), f(&chain[k - 1]));
    let s = if fk - fi > 0.0 { fk / (fk - fi) } else { 0.0 };
    Some((k, pk + (pi - pk) * s, rk + (ri - rk) * s))
}

/// A twig whose ring centres all stay closer to the wall than this fraction of the wall
/// distance at the node it branches from never leaves the wall: it is not a lumen.
const BUMP_DEPTH: f64 = 0.25;

/// A closed end ends where the inscribed sphere stops growing: at the ring nearest the tip
/// whose centre is still `1 - END_DEPTH_TOLERANCE` of the deepest ring's wall distance deep.
const END_DEPTH_TOLERANCE: f64 = 0.05;

/// The end of a closed twig (`chain[0]` the leaf, the last the ring after the branch), with
/// `depth` the wall distance of each ring centre: the centre of the largest sphere inscribed
/// in the twig's end — as VMTK's centerlines end, at one lumen radius from the cap of a tube,
/// and at the centre of a cup wider than its neck (whose far wall, hollowed by a papilla,
/// folds back towards the neck, so neither the geodesically farthest point nor a ring's
/// distance to it says where the cup is). Returns the first ring kept (rings before it lie
/// beyond the end), the end point and its inscribed radius.
fn inscribed_end(chain: &[usize], depth: &[f64], nodes: &[Node]) -> (usize, Point3<f64>, f64) {
    let deepest = depth.iter().copied().fold(0.0, f64::max);
    let level = (1.0 - END_DEPTH_TOLERANCE) * deepest;
    let k = depth.iter().position(|&d| d >= level).unwrap_or(0);
    let (pk, dk) = (nodes[chain[k]].pos, depth[k]);
    if k == 0 {
        return (0, pk, dk);
    }
    let (pi, di) = (nodes[chain[k - 1]].pos, depth[k - 1]);
    let s = if dk - di > 0.0 {
        ((dk - level) / (dk - di)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (k, pk + (pi - pk) * s, level)
}

/// The twig of a leaf: the chain of nodes from the leaf up to (not including) the next branch
/// node or the root, each ring centre's distance to the wall (the radius of the sphere
/// inscribed there), and — if the twig is not a lumen — the node it hangs from. A twig is not
/// a lumen when its ring centres never get [`BUMP_DEPTH`] as far from the wall as that node,
/// or all stay inside that node's inscribed sphere (unless it is the only twig there is).
fn twig(
    leaf: usize,
    kids: &[Vec<usize>],
    nodes: &[Node],
    surface: &MeshSurface,
) -> (Vec<usize>, Vec<f64>, Option<usize>) {
    let mut chain = vec![leaf];
    let mut cur = leaf;
    while let Some(p) = nodes[cur].parent {
        if p == 0 || kids[p].len() != 1 {
            break;
        }
        chain.push(p);
        cur = p;
    }
    let stop = nodes[cur].parent.unwrap_or(0);
    let depth: Vec<f64> = chain
        .iter()
        .map(|&i| surface.distance(&nodes[i].pos))
        .collect();
    let deepest = depth.iter().copied().fold(0.0, f64::max);
    let lone_twig = stop == 0 && kids[0].len() <= 1;
    let stop_depth = surface.distance(&nodes[stop].pos);
    let inside_stop = chain
        .iter()
        .all(|&i| (nodes[i].pos - nodes[stop].pos).norm() < stop_depth);
    let bump = !lone_twig && (deepest < BUMP_DEPTH * stop_depth || inside_stop);
    (chain, depth, bump.then_some(stop))
}

struct Node {
    pos: Point3<f64>,
    radius: f64,
    parent: Option<usize>,
    geodesic: f64,
    alive: bool,
    /// A closed end: the tip of its twig and the twig's mesh vertices.
    twig: Option<(Point3<f64>, Vec<u32>)>,
}

/// The live children of every node.
fn children(nodes: &[Node]) -> Vec<Vec<usize>> {
    let mut c = vec![Vec::new(); nodes.len()];
    for (i, n) in nodes.iter().enumerate() {
        if let (true, Some(p)) = (n.alive, n.parent) {
            c[p].push(i);
        }
    }
    c
}

/// The edges around every vertex (CSR): vertex `v`'s (neighbour, edge index) pairs are
/// `adj[offsets[v]..offsets[v + 1]]`.
fn csr_adjacency(nv: usize, edges: &[([u32; 2], u32)]) -> (Vec<usize>, Vec<(u32, u32)>) {
    let mut degree = vec![0usize; nv + 1];
    for (e, _) in edges {
        degree[e[0] as usize + 1] += 1;
        degree[e[1] as usize + 1] += 1;
    }
    for i in 0..nv {
        degree[i + 1] += degree[i];
    }
    let mut fill = degree.clone();
    let mut adj = vec![(0u32, 0u32); degree[nv]];
    for (k, (e, _)) in edges.iter().enumerate() {
        for (a, b) in [(e[0], e[1]), (e[1], e[0])] {
            adj[fill[a as usize]] = (b, k as u32);
            fill[a as usize] += 1;
        }
    }
    (degree, adj)
}

/// Dijkstra over the mesh edges from `sources`: every vertex's distance and predecessor
/// (`u32::MAX` for a source or an unreached vertex), and the vertices in the order they were
/// settled.
fn geodesic_distance(
    nv: usize,
    sources: &[u32],
    degree: &[usize],
    adj: &[(u32, u32)],
    lengths: &[f64],
) -> (Vec<f64>, Vec<u32>, Vec<u32>) {
    let mut dist = vec![f64::INFINITY; nv];
    let mut pred = vec![u32::MAX; nv];
    let mut order = Vec::with_capacity(nv);
    let mut heap = BinaryHeap::new();
    for &s in sources {
        dist[s as usize] = 0.0;
        heap.push(Queued(0.0, s));
    }
    let mut done = vec![false; nv];
    while let Some(Queued(d, v)) = heap.pop() {
        if done[v as usize] {
            continue;
        }
        done[v as usize] = true;
        order.push(v);
        for &(w, e) in &adj[degree[v as usize]..degree[v as usize + 1]] {
            let nd = d + lengths[e as usize];
            if nd < dist[w as usize] {
                dist[w as usize] = nd;
                pred[w as usize] = v;
                heap.push(Queued(nd, w));
            }
        }
    }
    (dist, pred, order)
}

/// A closed origin (no open boundary there): the tree starts at the centre of the sphere
/// inscribed where the first chain of rings leaves the origin's cap.
fn start_at_inscribed_centre(nodes: &mut [Node], root_pos: &Point3<f64>) {
    let kids = children(nodes);
    let mut chain = Vec::new();
    let mut cur = 0;
    while kids[cur].len() == 1 {
        cur = kids[cur][0];
        chain.push(cur);
    }
    let pts: Vec<(Point3<f64>, f64)> = chain
        .iter()
        .map(|&i| (nodes[i].pos, nodes[i].radius))
        .collect();
    if let Some((k, point, radius)) = trim_chain(&pts, root_pos) {
        for &i in &chain[..k] {
            nodes[i].alive = false;
        }
        nodes[chain[k]].parent = Some(0);
        nodes[0].pos = point;
        nodes[0].radius = radius;
        nodes[0].geodesic = if k > 0 {
            nodes[chain[k - 1]].geodesic
        } else {
            0.0
        };
    }
}

/// Remove, until none is left, every twig shorter than `min_branch_radii` times the lumen
/// radius where it branches off.
fn remove_spurs(nodes: &mut [Node], min_branch_radii: f64) {
    loop {
        let kids = children(nodes);
        let mut removed = false;
        for leaf in 1..nodes.len() {
            if !nodes[leaf].alive || !kids[leaf].is_empty() {
                continue;
            }
            let mut chain = vec![leaf];
            let mut len = 0.0;
            let mut cur = leaf;
            let mut branch = None;
            while let Some(p) = nodes[cur].parent {
                len += (nodes[cur].pos - nodes[p].pos).norm();
                let live = kids[p].iter().filter(|&&c| nodes[c].alive).count();
                if live > 1 {
                    branch = Some(p);
                    break;
                }
                if p == 0 {
                    break;
                }
                chain.push(p);
                cur = p;
            }
            if let Some(b) = branch {
                if len < min_branch_radii * nodes[b].radius {
                    chain.iter().for_each(|&i| nodes[i].alive = false);
                    removed = true;
                }
            }
        }
        if !removed {
            break;
        }
    }
}

/// The live nodes in breadth-first order (parents first), with their twigs.
#[allow(clippy::type_complexity)]
fn reindex(nodes: &mut [Node]) -> (Vec<CenterlineNode>, Vec<Option<(Point3<f64>, Vec<u32>)>>) {
    let kids = children(nodes);
    let mut new_index = vec![usize::MAX; nodes.len()];
    let mut out: Vec<CenterlineNode> = Vec::new();
    let mut out_twig: Vec<Option<(Point3<f64>, Vec<u32>)>> = Vec::new();
    let mut queue = std::collections::VecDeque::from([0usize]);
    while let Some(i) = queue.pop_front() {
        new_index[i] = out.len();
        out_twig.push(nodes[i].twig.take());
        let n = &nodes[i];
        out.push(CenterlineNode {
            position_mm: [n.pos.x, n.pos.y, n.pos.z],
            radius_mm: n.radius,
            parent: n.parent.map(|p| new_index[p]),
            geodesic_mm: n.geodesic,
        });
        queue.extend(kids[i].iter().copied().filter(|&c| nodes[c].alive));
    }
    (out, out_twig)
}

/// Sum of node-to-parent distances.
fn tree_length(out: &[CenterlineNode]) -> f64 {
    out.iter()
        .filter_map(|n| {
            n.parent
                .map(|p| (Point3::from(n.position_mm) - Point3::from(out[p].position_mm)).norm())
        })
        .sum()
}

/// The nodes without children (not the root).
fn ends_of(out: &[CenterlineNode]) -> Vec<usize> {
    let mut has_child = vec![false; out.len()];
    for n in out {
        if let Some(p) = n.parent {
            has_child[p] = true;
        }
    }
    (1..out.len()).filter(|&i| !has_child[i]).collect()
}

/// The ends, leaf by leaf: a twig that is not a lumen (a bump, a sliver) is removed and hands
/// its vertices to the node it hung from, which is handled as a leaf in the next round if it
/// has become one; then every leaf gets its end node (an open end at its boundary's centroid,
/// a closed end at the centre of the sphere inscribed in its cup, or at its farthest vertex
/// without `trim_closed_ends`).
#[allow(clippy::too_many_arguments)]
fn place_ends(
    nodes: &mut Vec<Node>,
    owned: &mut Vec<Vec<u32>>,
    is_boundary: &[bool],
    source_set: &std::collections::HashSet<u32>,
    surface: &MeshSurface,
    verts: &[Point3<f64>],
    dist: &[f64],
    options: &CenterlineOptions,
) {
    let mut done = vec![false; nodes.len()];
    loop {
        let kids = children(nodes);
        let leaves: Vec<usize> = (1..nodes.len())
            .filter(|&i| nodes[i].alive && !done[i] && kids[i].is_empty())
            .collect();
        if leaves.is_empty() {
            break;
        }
        // First what is not a lumen goes; an end is placed only once no twig is left to
        // remove, so that its chain reaches the branch it really hangs from (a spur removed
        // later would have cut the chain short, and with it the end's search for the
        // deepest ring).
        let mut removed = false;
        for &leaf in &leaves {
            let open = owned[leaf]
                .iter()
                .any(|&v| is_boundary[v as usize] && !source_set.contains(&v));
            if open {
                continue;
            }
            if owned[leaf].is_empty() {
                // A ring with no vertex beyond it: a sliver of the wavefront inside a few
                // triangles, not an end.
                nodes[leaf].alive = false;
                removed = true;
                continue;
            }
            let (chain, _, Some(stop)) = twig(leaf, &kids, nodes, surface) else {
                continue;
            };
            // Rings that never leave the wall (a bump or a dimple of the wall, the cut locus
            // where wavefronts meet on it), or that stay inside the sphere inscribed where
            // they branch off (a split of the wavefront on an end cap): not a lumen.
            for &i in &chain {
                nodes[i].alive = false;
                let moved = std::mem::take(&mut owned[i]);
                owned[stop].extend(moved);
            }
            removed = true;
        }
        if removed {
            continue;
        }
        let push_end =
            |nodes: &mut Vec<Node>, done: &mut Vec<bool>, owned: &mut Vec<Vec<u32>>, n: Node| {
                nodes.push(n);
                done.push(true);
                owned.push(Vec::new());
            };
        for leaf in leaves {
            done[leaf] = true;
            let open: Vec<u32> = owned[leaf]
                .iter()
                .copied()
                .filter(|v| is_boundary[*v as usize] && !source_set.contains(v))
                .collect();
            if !open.is_empty() {
                let c = open
                    .iter()
                    .fold(Vector3::zeros(), |a, &v| a + verts[v as usize].coords)
                    / open.len() as f64;
                let c = Point3::from(c);
                let radius = open
                    .iter()
                    .map(|&v| (verts[v as usize] - c).norm())
                    .sum::<f64>()
                    / open.len() as f64;
                let geodesic = open.iter().map(|&v| dist[v as usize]).fold(0.0, f64::max);
                if (c - nodes[leaf].pos).norm() > 1e-9 {
                    let n = Node {
                        pos: c,
                        radius,
                        parent: Some(leaf),
                        geodesic,
                        alive: true,
                        twig: None,
                    };
                    push_end(nodes, &mut done, owned, n);
                }
                continue;
            }
            let Some(&tip) = owned[leaf]
                .iter()
                .max_by(|&&a, &&b| dist[a as usize].total_cmp(&dist[b as usize]))
            else {
                // A ring with no vertex beyond it: a sliver of the wavefront inside a few
                // triangles, not an end.
                nodes[leaf].alive = false;
                continue;
            };
            let tip_pos = verts[tip as usize];
            let (chain, depth, _) = twig(leaf, &kids, nodes, surface);
            if !options.trim_closed_ends {
                let n = Node {
                    pos: tip_pos,
                    radius: 0.0,
                    parent: Some(leaf),
                    geodesic: dist[tip as usize],
                    alive: true,
                    twig: None,
                };
                push_end(nodes, &mut done, owned, n);
                continue;
            }
            let (k, point, radius) = inscribed_end(&chain, &depth, nodes);
            for &i in &chain[..k] {
                nodes[i].alive = false;
            }
            let keep = chain[k];
            // The twig's wall, for the inscribed paths' end search.
            let wall: Vec<u32> = if options.paths == CenterlinePaths::Inscribed {
                chain
                    .iter()
                    .flat_map(|&i| owned[i].iter().copied())
                    .collect()
            } else {
                Vec::new()
            };
            let n = Node {
                pos: point,
                radius,
                parent: Some(keep),
                geodesic: nodes[keep].geodesic,
                alive: true,
                twig: Some((tip_pos, wall)),
            };
            push_end(nodes, &mut done, owned, n);
        }
    }
}

/// One node per ring at its length-weighted centroid, radius the mean ring-to-centroid
/// distance, after the root (node 0).
fn ring_nodes(
    element_pos: &[Point3<f64>],
    element_level: &[i64],
    ring_of_element: &[usize],
    n_rings: usize,
    segments: &[(u32, Point3<f64>, f64)],
    (root_pos, root_radius): (Point3<f64>, f64),
    step: f64,
) -> Vec<Node> {
    let mut w_sum = vec![0.0; n_rings];
    let mut w_pos = vec![Vector3::zeros(); n_rings];
    let mut p_sum = vec![Vector3::zeros(); n_rings];
    let mut p_cnt = vec![0usize; n_rings];
    let mut ring_level = vec![0i64; n_rings];
    for (x, p) in element_pos.iter().enumerate() {
        let r = ring_of_element[x];
        p_sum[r] += p.coords;
        p_cnt[r] += 1;
        ring_level[r] = element_level[x];
    }
    for (x, mid, len) in segments {
        let r = ring_of_element[*x as usize];
        w_sum[r] += len;
        w_pos[r] += mid.coords * *len;
    }
    let centre: Vec<Point3<f64>> = (0..n_rings)
        .map(|r| {
            if w_sum[r] > 0.0 {
                Point3::from(w_pos[r] / w_sum[r])
            } else {
                Point3::from(p_sum[r] / p_cnt[r] as f64)
            }
        })
        .collect();
    let mut r_sum = vec![0.0; n_rings];
    for (x, mid, len) in segments {
        let r = ring_of_element[*x as usize];
        r_sum[r] += (mid - centre[r]).norm() * len;
    }
    let mut p_rad = vec![0.0; n_rings];
    for (x, p) in element_pos.iter().enumerate() {
        let r = ring_of_element[x];
        p_rad[r] += (p - centre[r]).norm();
    }

    // Nodes: 0 = root, 1 + r = ring r.
    let mut nodes: Vec<Node> = Vec::with_capacity(n_rings + 1);
    nodes.push(Node {
        pos: root_pos,
        radius: root_radius,
        parent: None,
        geodesic: 0.0,
        alive: true,
        twig: None,
    });
    for r in 0..n_rings {
        nodes.push(Node {
            pos: centre[r],
            radius: if w_sum[r] > 0.0 {
                r_sum[r] / w_sum[r]
            } else {
                p_rad[r] / p_cnt[r] as f64
            },
            parent: None,
            geodesic: ring_level[r] as f64 * step,
            alive: true,
            twig: None,
        });
    }
    nodes
}

/// Where the tree starts: the open boundary nearest `origin` (or the nearest vertex when it
/// is on no boundary); without one, the largest open boundary, else the lowest vertex. Returns
/// the kind, the source vertices, the root's position and radius.
fn find_origin(
    verts: &[Point3<f64>],
    loops: &[Loop],
    origin: Option<Point3<f64>>,
) -> std::result::Result<(OriginKind, Vec<u32>, Point3<f64>, f64), CenterlineError> {
    let nv = verts.len();
    let on_loop = |v: u32| {
        loops
            .iter()
            .position(|l| l.vertices.binary_search(&v).is_ok())
    };
    let found = match origin {
        Some(p) => {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(CenterlineError::NonFiniteOrigin);
            }
            let nearest = (0..nv as u32)
                .min_by(|&a, &b| {
                    (verts[a as usize] - p)
                        .norm_squared()
                        .total_cmp(&(verts[b as usize] - p).norm_squared())
                })
                .unwrap_or(0);
            match on_loop(nearest) {
                Some(l) => (
                    OriginKind::GivenBoundary,
                    loops[l].vertices.clone(),
                    loops[l].centroid,
                    loops[l].radius,
                ),
                None => (
                    OriginKind::GivenVertex,
                    vec![nearest],
                    verts[nearest as usize],
                    0.0,
                ),
            }
        }
        None => match loops.first() {
            Some(l) => (
                OriginKind::OpenBoundary,
                l.vertices.clone(),
                l.centroid,
                l.radius,
            ),
            None => {
                let low = (0..nv as u32)
                    .min_by(|&a, &b| verts[a as usize].z.total_cmp(&verts[b as usize].z))
                    .unwrap_or(0);
                (
                    OriginKind::LowestVertex,
                    vec![low],
                    verts[low as usize],
                    0.0,
                )
            }
        },
    };
    Ok(found)
}

/// How the tree was made, in words (written into `centerline.json`).
fn convention(paths: CenterlinePaths) -> &'static str {
    match paths {
        CenterlinePaths::Wavefront => {
            "wavefront skeletonization: exact geodesic level sets (Dijkstra over mesh \
             edges) every step_mm, one node per ring at its length-weighted centroid, \
             radius = mean ring-to-centroid distance; closed ends end at the inscribed \
             sphere centre (trim_closed_ends), open ends at their boundary centroid; \
             total length = sum of node-to-parent distances"
        }
        CenterlinePaths::Inscribed => {
            "ends from wavefront skeletonization (exact geodesic level sets every step_mm; \
             closed ends at the inscribed sphere centre, open ends at their boundary \
             centroid); branches = minimal paths from the origin to each end through the \
             lumen voxels, cost length / R^2 (R = distance to the wall), merged into a \
             tree and smoothed; radius = R; total length = sum of node-to-parent distances"
        }
    }
}

/// The level (ring index) of vertex `v`: its geodesic distance in steps; -1 if unreached.
/// The spacing of the level rings: `step_mm`, else twice the median edge length; widened to
/// at most 20000 rings over `max_dist` (with a warning).
fn ring_step(
    step_mm: Option<f64>,
    lengths: &[f64],
    max_dist: f64,
    warnings: &mut Vec<String>,
) -> std::result::Result<f64, CenterlineError> {
    let step = match step_mm {
        Some(s) if s.is_finite() && s > 0.0 => s,
        Some(s) => return Err(CenterlineError::InvalidStep(s)),
        None => {
            let mut l = lengths.to_vec();
            l.sort_by(f64::total_cmp);
            2.0 * l[l.len() / 2]
        }
    };
    Ok(if max_dist / step > 20_000.0 {
        warnings.push(format!(
            "step {step} mm would give more than 20000 rings; widened"
        ));
        max_dist / 20_000.0
    } else {
        step
    })
}

/// Owner of every vertex: the ring just below it (node index; 0 the root, `usize::MAX`
/// unreached), found down the shortest-path tree in the order Dijkstra settled the vertices.
fn vertex_owners(
    edges: &[([u32; 2], u32)],
    (dist, pred, order): (&[f64], &[u32], &[u32]),
    step: f64,
    element_of: &std::collections::HashMap<(u32, i64), u32>,
    ring_of_element: &[usize],
) -> Vec<usize> {
    let level = |v: u32| level_of(dist, step, v);
    let mut owner = vec![usize::MAX; dist.len()];
    for &v in order {
        let p = pred[v as usize];
        owner[v as usize] = if p == u32::MAX {
            0
        } else if level(p) < level(v) {
            element_of
                .get(&(edge_index(edges, p, v), level(v)))
                .map_or(0, |&x| 1 + ring_of_element[x as usize])
        } else {
            owner[p as usize]
        };
    }
    owner
}

/// Whether each vertex lies on an edge of one triangle (an open boundary).
fn boundary_vertices(nv: usize, edges: &[([u32; 2], u32)]) -> Vec<bool> {
    let mut b = vec![false; nv];
    for (e, n) in edges {
        if *n == 1 {
            b[e[0] as usize] = true;
            b[e[1] as usize] = true;
        }
    }
    b
}

/// The vertices each node owns, in the order Dijkstra settled them.
fn owned_vertices(order: &[u32], owner: &[usize], n_nodes: usize) -> Vec<Vec<u32>> {
    let mut owned: Vec<Vec<u32>> = vec![Vec::new(); n_nodes];
    for &v in order {
        if owner[v as usize] != usize::MAX {
            owned[owner[v as usize]].push(v);
        }
    }
    owned
}

fn level_of(dist: &[f64], step: f64, v: u32) -> i64 {
    let d = dist[v as usize];
    if d.is_finite() {
        (d / step).floor() as i64
    } else {
        -1
    }
}

/// The index of edge `a`–`b` in the sorted edge list (`u32::MAX` if there is none).
fn edge_index(edges: &[([u32; 2], u32)], a: u32, b: u32) -> u32 {
    let key = [a.min(b), a.max(b)];
    edges
        .binary_search_by(|(e, _)| e.cmp(&key))
        .map_or(u32::MAX, |k| k as u32)
}

/// Where each level set (every `step` of geodesic distance) crosses each edge: the element
/// of every (edge, level), and the elements' positions and levels.
#[allow(clippy::type_complexity)]
fn level_crossings(
    verts: &[Point3<f64>],
    edges: &[([u32; 2], u32)],
    dist: &[f64],
    step: f64,
) -> (HashMap<(u32, i64), u32>, Vec<Point3<f64>>, Vec<i64>) {
    let level = |v: u32| level_of(dist, step, v);
    let mut element_of: HashMap<(u32, i64), u32> = HashMap::new();
    let mut element_pos: Vec<Point3<f64>> = Vec::new();
    let mut element_level: Vec<i64> = Vec::new();
    for (k, (e, _)) in edges.iter().enumerate() {
        let (mut a, mut b) = (e[0], e[1]);
        if !(dist[a as usize].is_finite() && dist[b as usize].is_finite()) {
            continue;
        }
        if dist[a as usize] > dist[b as usize] {
            std::mem::swap(&mut a, &mut b);
        }
        let (da, db) = (dist[a as usize], dist[b as usize]);
        for j in level(a) + 1..=level(b) {
            let t = ((j as f64 * step - da) / (db - da)).clamp(0.0, 1.0);
            let (pa, pb) = (verts[a as usize], verts[b as usize]);
            element_of.insert((k as u32, j), element_pos.len() as u32);
            element_pos.push(pa + (pb - pa) * t);
            element_level.push(j);
        }
    }
    (element_of, element_pos, element_level)
}

/// The crossing points of one level joined through the triangles into rings: every
/// element's ring, the number of rings, and the ring segments (element, midpoint, length).
#[allow(clippy::type_complexity)]
fn level_rings(
    mesh: &TriMesh,
    edges: &[([u32; 2], u32)],
    dist: &[f64],
    step: f64,
    element_of: &HashMap<(u32, i64), u32>,
    element_pos: &[Point3<f64>],
) -> (Vec<usize>, usize, Vec<(u32, Point3<f64>, f64)>) {
    let level = |v: u32| level_of(dist, step, v);
    let edge_id = |a: u32, b: u32| edge_index(edges, a, b);
    let mut uf = UnionFind::new(element_pos.len());
    let mut segments: Vec<(u32, Point3<f64>, f64)> = Vec::new();
    for tri in mesh.triangles() {
        if tri.iter().any(|&v| !dist[v as usize].is_finite()) {
            continue;
        }
        let mut s = *tri;
        s.sort_by(|&a, &b| dist[a as usize].total_cmp(&dist[b as usize]));
        let (l0, l1, l2) = (level(s[0]), level(s[1]), level(s[2]));
        let e02 = edge_id(s[0], s[2]);
        let e01 = edge_id(s[0], s[1]);
        let e12 = edge_id(s[1], s[2]);
        for j in l0 + 1..=l2 {
            let other = if j <= l1 { e01 } else { e12 };
            let (Some(&x), Some(&y)) = (element_of.get(&(e02, j)), element_of.get(&(other, j)))
            else {
                continue;
            };
            uf.union(x, y);
            let (px, py) = (element_pos[x as usize], element_pos[y as usize]);
            segments.push((
                x,
                Point3::from((px.coords + py.coords) * 0.5),
                (py - px).norm(),
            ));
        }
    }
    let mut ring_of_root: HashMap<u32, usize> = HashMap::new();
    let mut ring_of_element = vec![0usize; element_pos.len()];
    for x in 0..element_pos.len() as u32 {
        let r = uf.find(x);
        let next = ring_of_root.len();
        ring_of_element[x as usize] = *ring_of_root.entry(r).or_insert(next);
    }
    let n_rings = ring_of_root.len();
    (ring_of_element, n_rings, segments)
}

/// The branches as minimal paths through the lumen voxels from the root to each end of the
/// wavefront tree `out` (ends `end_points`, twigs `out_twig`): the tree's nodes, its ends and
/// the voxel pitch; `None` (with a warning) when no path was found.
#[allow(clippy::too_many_arguments)]
fn inscribed_branches(
    surface: &MeshSurface,
    loops: &[Loop],
    edges: &[([u32; 2], u32)],
    lengths: &[f64],
    out: &[CenterlineNode],
    out_twig: &[Option<(Point3<f64>, Vec<u32>)>],
    end_points: &[usize],
    warnings: &mut Vec<String>,
) -> Option<(Vec<CenterlineNode>, Vec<usize>, f64)> {
    // Voxels fine enough for the narrowest lumens: a quarter of the 20th-percentile ring
    // radius, at most the median edge length.
    let mut radii: Vec<f64> = out
        .iter()
        .map(|n| n.radius_mm)
        .filter(|&r| r > 0.0)
        .collect();
    radii.sort_by(f64::total_cmp);
    let mut l = lengths.to_vec();
    l.sort_by(f64::total_cmp);
    let median_edge = l[l.len() / 2];
    let pitch = radii
        .get(radii.len() / 5)
        .map_or(median_edge, |r| (r / 4.0).min(median_edge));
    let caps: Vec<(Point3<f64>, Vec<[u32; 2]>)> = loops
        .iter()
        .map(|lp| {
            let e = edges
                .iter()
                .filter(|(e, n)| {
                    *n == 1
                        && lp.vertices.binary_search(&e[0]).is_ok()
                        && lp.vertices.binary_search(&e[1]).is_ok()
                })
                .map(|(e, _)| *e)
                .collect();
            (lp.centroid, e)
        })
        .collect();
    let root = Point3::from(out[0].position_mm);
    let ends: Vec<EndSpec> = end_points
        .iter()
        .map(|&i| match &out_twig[i] {
            Some((tip, wall)) => EndSpec {
                point: *tip,
                twig: wall.clone(),
            },
            None => EndSpec {
                point: Point3::from(out[i].position_mm),
                twig: Vec::new(),
            },
        })
        .collect();
    let Some(tree) = inscribed_paths(surface, &caps, root, &ends, pitch) else {
        warnings.push(format!(
            "no inscribed path through the lumen at a voxel pitch of {pitch:.3} mm: the \
             branches are the wavefront's"
        ));
        return None;
    };
    if tree.max_snap_mm > 2.0 * tree.pitch_mm {
        warnings.push(format!(
            "an end of the centerline lies {:.2} mm from the lumen voxels (pitch {:.2} mm)",
            tree.max_snap_mm, tree.pitch_mm
        ));
    }
    let nodes = tree
        .nodes
        .iter()
        .map(|n| CenterlineNode {
            position_mm: [n.pos.x, n.pos.y, n.pos.z],
            radius_mm: n.radius,
            parent: n.parent,
            geodesic_mm: n.arc_mm,
        })
        .collect();
    Some((nodes, tree.end_nodes, tree.pitch_mm))
}

/// Every ring's parent node: the ring one level down along the edge its first element lies on,
/// else the owner of that edge's lower vertex (the root at level 1).
fn link_parents(
    nodes: &mut [Node],
    edges: &[([u32; 2], u32)],
    dist: &[f64],
    step: f64,
    (element_of, element_level): (&HashMap<(u32, i64), u32>, &[i64]),
    ring_of_element: &[usize],
    owner: &[usize],
) {
    let level = |v: u32| level_of(dist, step, v);
    let n_rings = nodes.len() - 1;
    let mut ring_element = vec![u32::MAX; n_rings];
    for (x, &r) in ring_of_element.iter().enumerate() {
        if ring_element[r] == u32::MAX {
            ring_element[r] = x as u32;
        }
    }
    let element_edge: Vec<u32> = {
        let mut ee = vec![0u32; element_level.len()];
        for (&(e, _), &x) in element_of {
            ee[x as usize] = e;
        }
        ee
    };
    for r in 0..n_rings {
        let x = ring_element[r] as usize;
        let j = element_level[x];
        let e = edges[element_edge[x] as usize].0;
        let lo = if dist[e[0] as usize] <= dist[e[1] as usize] {
            e[0]
        } else {
            e[1]
        };
        let parent = if j - 1 > level(lo) {
            element_of
                .get(&(element_edge[x], j - 1))
                .map_or(0, |&y| 1 + ring_of_element[y as usize])
        } else if j - 1 == 0 {
            0
        } else {
            owner[lo as usize]
        };
        nodes[1 + r].parent = Some(if parent == usize::MAX { 0 } else { parent });
    }
}

/// Extract the centerline tree of `mesh` from `origin` (a point on the wall at the ureter end,
/// or on its open rim); without one, the largest open boundary, else the lowest vertex.
pub fn extract_centerline(
    mesh: &TriMesh,
    origin: Option<Point3<f64>>,
    options: &CenterlineOptions,
) -> std::result::Result<Centerline, CenterlineError> {
    let verts = mesh.vertices();
    let nv = verts.len();
    let edges = mesh.edges();
    let mut warnings = Vec::new();
    let lengths: Vec<f64> = edges
        .iter()
        .map(|(e, _)| (verts[e[1] as usize] - verts[e[0] as usize]).norm())
        .collect();

    // Adjacency (CSR).
    let (degree, adj) = csr_adjacency(nv, &edges);

    // Origin.
    let loops = boundary_loops(mesh, &edges);
    let (kind, sources, root_pos, root_radius) = find_origin(verts, &loops, origin)?;
    let on_loop = |v: u32| loops.iter().any(|l| l.vertices.binary_search(&v).is_ok());
    let source_loop = sources.len() > 1 || on_loop(sources[0]);

    // Geodesic distance (Dijkstra over the edges).
    let (dist, pred, order) = geodesic_distance(nv, &sources, &degree, &adj, &lengths);
    let unreached = nv - order.len();
    if unreached > 0 {
        warnings.push(format!(
            "{unreached} of {nv} vertices are not connected to the origin and were ignored"
        ));
    }
    let max_dist = order.last().map_or(0.0, |&v| dist[v as usize]);

    let step = ring_step(options.step_mm, &lengths, max_dist, &mut warnings)?;

    // Crossing points of the level sets with the edges, (edge, level) → element, joined
    // through the triangles into rings.
    let (element_of, element_pos, element_level) = level_crossings(verts, &edges, &dist, step);
    let (ring_of_element, n_rings, segments) =
        level_rings(mesh, &edges, &dist, step, &element_of, &element_pos);
    // Ring centroids and radii (length-weighted over the ring's segments); node 0 = the root,
    // node 1 + r = ring r.
    let mut nodes = ring_nodes(
        &element_pos,
        &element_level,
        &ring_of_element,
        n_rings,
        &segments,
        (root_pos, root_radius),
        step,
    );
    let owner = vertex_owners(
        &edges,
        (&dist, &pred, &order),
        step,
        &element_of,
        &ring_of_element,
    );
    // Parents: the ring one level down along the edge a ring's first element lies on, else
    // the owner of that edge's lower vertex.
    link_parents(
        &mut nodes,
        &edges,
        &dist,
        step,
        (&element_of, &element_level),
        &ring_of_element,
        &owner,
    );

    // Ends.
    let is_boundary = boundary_vertices(nv, &edges);
    let source_set: std::collections::HashSet<u32> = sources.iter().copied().collect();
    let mut owned = owned_vertices(&order, &owner, nodes.len());
    let surface = MeshSurface::new(mesh.clone());
    place_ends(
        &mut nodes,
        &mut owned,
        &is_boundary,
        &source_set,
        &surface,
        verts,
        &dist,
        options,
    );

    // A closed origin: start at the inscribed-sphere centre too.
    if options.trim_closed_ends && !source_loop {
        start_at_inscribed_centre(&mut nodes, &root_pos);
    }

    // Spurs: a twig shorter than the lumen radius where it branches off stays inside that
    // lumen (cut loci where wavefronts meet behind an opening, wall bumps), not a branch.
    if options.min_branch_radii > 0.0 {
        remove_spurs(&mut nodes, options.min_branch_radii);
    }

    // Re-index the live nodes, parents first.
    let (mut out, out_twig) = reindex(&mut nodes);
    let wavefront_length_mm = tree_length(&out);
    let mut end_points = ends_of(&out);
    let mut paths = CenterlinePaths::Wavefront;
    let mut voxel_mm = None;
    if options.paths == CenterlinePaths::Inscribed && !end_points.is_empty() {
        if let Some((nodes, ends, pitch)) = inscribed_branches(
            &surface,
            &loops,
            &edges,
            &lengths,
            &out,
            &out_twig,
            &end_points,
            &mut warnings,
        ) {
            out = nodes;
            end_points = ends;
            paths = CenterlinePaths::Inscribed;
            voxel_mm = Some(pitch);
        }
    }
    let total_length_mm = tree_length(&out);
    if out.len() < 2 {
        warnings
            .push("the centerline has a single node: the mesh is too small for the step".into());
    }

    Ok(Centerline {
        units: "mm".into(),
        origin: CenterlineOrigin {
            kind,
            position_mm: [root_pos.x, root_pos.y, root_pos.z],
            source_vertices: sources.len(),
        },
        step_mm: step,
        nodes: out,
        total_length_mm,
        paths,
        wavefront_length_mm,
        voxel_mm,
        end_points,
        num_mesh_vertices: nv,
        unreached_vertices: unreached,
        convention: convention(paths).into(),
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::{capsule, marching_tetrahedra};

    /// A parametric tube along z from 0 to `len`, radius `r`, `rings` × `seg` vertices, open
    /// at both ends.
    fn open_tube(len: f64, r: f64, rings: usize, seg: usize) -> TriMesh {
        let mut v = Vec::new();
        for i in 0..rings {
            let z = len * i as f64 / (rings - 1) as f64;
            for j in 0..seg {
                let a = 2.0 * std::f64::consts::PI * (j as f64 + 0.5 * (i % 2) as f64) / seg as f64;
                v.push(Point3::new(r * a.cos(), r * a.sin(), z));
            }
        }
        let mut t = Vec::new();
        for i in 0..rings - 1 {
            for j in 0..seg {
                let a = (i * seg + j) as u32;
                let b = (i * seg + (j + 1) % seg) as u32;
                let c = a + seg as u32;
                let d = b + seg as u32;
                t.push([a, b, d]);
                t.push([a, d, c]);
            }
        }
        TriMesh::new(v, t).unwrap()
    }

    /// A closed marching-cubes capsule along z, axis 0–20 mm, radius 1.5.
    fn capsule_mesh() -> TriMesh {
        let (a, b) = (Point3::new(0.0, 0.0, 0.0), Point3::new(0.0, 0.0, 20.0));
        marching_tetrahedra(
            |p| capsule(p, &a, &b, 1.5),
            Point3::new(-2.5, -2.5, -2.5),
            Point3::new(2.5, 2.5, 22.5),
            0.25,
        )
    }

    fn err_pct(got: f64, want: f64) -> f64 {
        100.0 * (got - want).abs() / want
    }

    #[test]
    fn straight_tube_within_2_percent() {
        for (rings, seg, name) in [(81, 32, "fine"), (5, 12, "coarse")] {
            let mesh = open_tube(20.0, 1.5, rings, seg);
            let c = extract_centerline(&mesh, None, &CenterlineOptions::default()).unwrap();
            let e = err_pct(c.total_length_mm, 20.0);
            println!(
                "{name} open tube: length {:.4} ({e:.2}%), {} nodes, step {:.3}",
                c.total_length_mm,
                c.nodes.len(),
                c.step_mm
            );
            assert!(e < 2.0, "{name}: {}", c.total_length_mm);
            assert_eq!(c.origin.kind, OriginKind::OpenBoundary);
            assert_eq!(c.end_points.len(), 1);
            // Radii are the tube's.
            let mid = &c.nodes[c.nodes.len() / 2];
            assert!((mid.radius_mm - 1.5).abs() < 0.1, "{}", mid.radius_mm);
            // Nodes are on the axis.
            for n in &c.nodes {
                assert!(n.position_mm[0].hypot(n.position_mm[1]) < 0.05);
            }
        }
        // A closed marching-cubes capsule from its lowest vertex: ends at the cap centres.
        let mesh = capsule_mesh();
        let c = extract_centerline(&mesh, None, &CenterlineOptions::default()).unwrap();
        let e = err_pct(c.total_length_mm, 20.0);
        println!(
            "marching-cubes capsule: length {:.4} ({e:.2}%), {} nodes, {} vertices",
            c.total_length_mm,
            c.nodes.len(),
            c.num_mesh_vertices
        );
        assert_eq!(c.origin.kind, OriginKind::LowestVertex);
        assert!(e < 2.0, "{}", c.total_length_mm);
        assert_eq!(c.end_points.len(), 1);
        // Without trimming it reaches the tips: one radius longer at each end.
        let untrimmed = extract_centerline(
            &mesh,
            None,
            &CenterlineOptions {
                trim_closed_ends: false,
                ..Default::default()
            },
        )
        .unwrap();
        assert!(
            (untrimmed.total_length_mm - 23.0).abs() < 0.6,
            "{}",
            untrimmed.total_length_mm
        );
    }

    /// A T: a trunk from z = −h (open, leaving the grid) up to a closed cap, and a closed side
    /// branch from the trunk's middle.
    fn inscribed() -> CenterlineOptions {
        CenterlineOptions {
            paths: CenterlinePaths::Inscribed,
            ..Default::default()
        }
    }

    /// Inscribed paths keep to a tube's axis, end one radius inside a closed cap, and branch
    /// where a T-junction's axes meet.
    #[test]
    fn inscribed_paths_follow_the_axes() {
        let mesh = open_tube(20.0, 1.5, 81, 32);
        let c = extract_centerline(&mesh, None, &inscribed()).unwrap();
        let h = c.voxel_mm.unwrap();
        let off = c
            .nodes
            .iter()
            .map(|n| n.position_mm[0].hypot(n.position_mm[1]))
            .fold(0.0, f64::max);
        println!(
            "inscribed open tube: length {:.4}, {} nodes, voxel {h:.3}, max off-axis {off:.3}",
            c.total_length_mm,
            c.nodes.len()
        );
        assert_eq!(c.paths, CenterlinePaths::Inscribed);
        assert!(
            err_pct(c.total_length_mm, 20.0) < 2.0,
            "{}",
            c.total_length_mm
        );
        assert!(off < h, "{off} mm off the axis, voxel {h}");
        assert_eq!(c.end_points.len(), 1);
        let mid = &c.nodes[c.nodes.len() / 2];
        assert!((mid.radius_mm - 1.5).abs() < h, "{}", mid.radius_mm);

        let mesh = capsule_mesh();
        let c = extract_centerline(&mesh, None, &inscribed()).unwrap();
        println!("inscribed capsule: length {:.4}", c.total_length_mm);
        assert!(
            err_pct(c.total_length_mm, 20.0) < 2.0,
            "{}",
            c.total_length_mm
        );

        for h in [0.25, 0.5] {
            let (mesh, expected) = t_junction(h);
            let c = extract_centerline(&mesh, None, &inscribed()).unwrap();
            let e = err_pct(c.total_length_mm, expected);
            println!(
                "inscribed T-junction pitch {h}: length {:.3} vs {expected} ({e:.2}%), wavefront \
                 {:.3}, {} nodes",
                c.total_length_mm,
                c.wavefront_length_mm,
                c.nodes.len()
            );
            assert!(e < 5.0, "pitch {h}: {}", c.total_length_mm);
            assert_eq!(c.end_points.len(), 2);
            for cap in [Point3::new(0.0, 0.0, 30.0), Point3::new(22.0, 0.0, 5.0)] {
                let d = c
                    .end_points
                    .iter()
                    .map(|&i| (Point3::from(c.nodes[i].position_mm) - cap).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(d < 1.0, "cap {cap:?}: nearest end {d} mm away");
            }
            for (i, n) in c.nodes.iter().enumerate() {
                assert!(n.parent.map_or(i == 0, |p| p < i));
            }
        }
    }

    fn t_junction(h: f64) -> (TriMesh, f64) {
        let r = 1.5;
        let bottom = Point3::new(0.0, 0.0, -40.0);
        let top = Point3::new(0.0, 0.0, 30.0);
        let joint = Point3::new(0.0, 0.0, 5.0);
        let side = Point3::new(22.0, 0.0, 5.0);
        let lo = Point3::new(-3.0, -3.0, -20.0);
        let hi = Point3::new(25.0, 3.0, 33.0);
        let mesh = marching_tetrahedra(
            |p| capsule(p, &bottom, &top, r).min(capsule(p, &joint, &side, r)),
            lo,
            hi,
            h,
        );
        // Axis inside the grid: trunk from the grid's bottom face to the top cap centre, plus
        // the branch from the trunk axis to its cap centre.
        let expected = (top.z - lo.z) + (side.x - joint.x);
        (mesh, expected)
    }

    #[test]
    fn marching_cubes_t_junction_within_5_percent() {
        for h in [0.25, 0.5] {
            let (mesh, expected) = t_junction(h);
            let c = extract_centerline(&mesh, None, &CenterlineOptions::default()).unwrap();
            let e = err_pct(c.total_length_mm, expected);
            println!(
                "T-junction pitch {h}: {} vertices, length {:.3} vs {expected} ({e:.2}%), {} nodes, \
                 {} ends, step {:.3}",
                c.num_mesh_vertices,
                c.total_length_mm,
                c.nodes.len(),
                c.end_points.len(),
                c.step_mm
            );
            assert_eq!(c.origin.kind, OriginKind::OpenBoundary);
            assert!(e < 5.0, "pitch {h}: {} vs {expected}", c.total_length_mm);
            assert_eq!(c.end_points.len(), 2, "pitch {h}");
            // The ends are near the cap centres.
            let ends: Vec<Point3<f64>> = c
                .end_points
                .iter()
                .map(|&i| Point3::from(c.nodes[i].position_mm))
                .collect();
            for cap in [Point3::new(0.0, 0.0, 30.0), Point3::new(22.0, 0.0, 5.0)] {
                let d = ends
                    .iter()
                    .map(|p| (p - cap).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(d < 1.0, "cap {cap:?}: nearest end {d} mm away");
            }
            // A tree, parents first.
            for (i, n) in c.nodes.iter().enumerate() {
                assert!(n.parent.map_or(i == 0, |p| p < i));
            }
        }
        // A given origin on the open rim selects that boundary.
        let (mesh, expected) = t_junction(0.5);
        let c = extract_centerline(
            &mesh,
            Some(Point3::new(1.5, 0.0, -20.0)),
            &CenterlineOptions::default(),
        )
        .unwrap();
        assert_eq!(c.origin.kind, OriginKind::GivenBoundary);
        assert!(err_pct(c.total_length_mm, expected) < 5.0);
    }

    #[test]
    fn outputs_are_written_and_bad_origins_refused() {
        let d = tempfile::tempdir().unwrap();
        let mesh = open_tube(10.0, 1.0, 21, 16);
        let c = extract_centerline(&mesh, None, &CenterlineOptions::default()).unwrap();
        let json = d.path().join("anatomy/centerline.json");
        c.write_json(&json).unwrap();
        let back: Centerline = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        assert_eq!(back.nodes.len(), c.nodes.len());
        let ply = d.path().join("anatomy/centerline.ply");
        c.write_ply(&ply).unwrap();
        let text = String::from_utf8_lossy(&std::fs::read(&ply).unwrap()).into_owned();
        assert!(text.contains(&format!("element edge {}", c.nodes.len() - 1)));
        assert_eq!(
            extract_centerline(
                &mesh,
                Some(Point3::new(f64::NAN, 0.0, 0.0)),
                &CenterlineOptions::default()
            ),
            Err(CenterlineError::NonFiniteOrigin)
        );
        let bad = CenterlineOptions {
            step_mm: Some(-1.0),
            ..Default::default()
        };
        assert_eq!(
            extract_centerline(&mesh, None, &bad),
            Err(CenterlineError::InvalidStep(-1.0))
        );
        let e = centerline_from_file(
            &d.path().join("none.stl"),
            None,
            &CenterlineOptions::default(),
        )
        .unwrap_err();
        assert_eq!(e.exit_code(), 2);
    }
}

#[cfg(test)]
mod synthetic_phantom {
    use super::*;
    use crate::synth::anatomy::{Anatomy, AnatomyParams};
    use crate::synth::mesh::ct_surface;

    /// The synthetic kidney (`full`: the demo and bench presets' anatomy; else the tiny
    /// preset's) and its centerline, from its marching-cubes surface as `raul synth` writes it.
    fn phantom_centerline(
        seed: u64,
        full: bool,
        options: &CenterlineOptions,
    ) -> (Anatomy, Centerline) {
        let params = if full {
            AnatomyParams::full()
        } else {
            AnatomyParams::small()
        };
        let anatomy = Anatomy::generate(&params, seed).unwrap();
        let mesh = ct_surface(&anatomy, 0.4).unwrap();
        let c = extract_centerline(&mesh, None, options).unwrap();
        (anatomy, c)
    }

    /// Each end of `c` lies in its own calyx, at most `within` × the cup radius from the cup's
    /// centre; one end per calyx.
    fn one_end_per_cup(anatomy: &Anatomy, c: &Centerline, within: f64, what: &str) {
        let truth = &anatomy.centerline;
        let tips = &truth.calyx_tips;
        assert_eq!(c.end_points.len(), tips.len(), "{what}");
        let mut claimed = vec![false; tips.len()];
        for &e in &c.end_points {
            let p = Point3::from(c.nodes[e].position_mm);
            let (k, d) = tips
                .iter()
                .map(|&t| (Point3::from(truth.nodes[t].position_mm) - p).norm())
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            let cup = truth.nodes[tips[k]].radius_mm;
            println!(
                "{what}: end {e} is {d:.2} mm from calyx {k}'s centre (cup {cup:.2}), inscribed \
                 radius {:.2}",
                c.nodes[e].radius_mm
            );
            assert!(
                d < within * cup,
                "{what}: end {e} {d:.2} mm off, cup radius {cup:.2}"
            );
            assert!(!claimed[k], "{what}: two ends in calyx {k}");
            claimed[k] = true;
        }
    }

    fn err_pct(c: &Centerline, anatomy: &Anatomy) -> f64 {
        let truth = anatomy.centerline.total_length_mm;
        100.0 * (c.total_length_mm - truth) / truth
    }

    /// Every calyx of the synthetic kidney gets exactly one end, inside its cup: no spur from
    /// the wide pelvis, no calyx lost to its papilla-hollowed cup.
    #[test]
    fn synthetic_phantom_centerline_has_one_end_per_calyx_in_its_cup() {
        for seed in [1, 2] {
            let (anatomy, c) = phantom_centerline(seed, false, &CenterlineOptions::default());
            one_end_per_cup(&anatomy, &c, 1.0, &format!("wavefront, seed {seed}"));
            println!(
                "seed {seed}: length {:.2} vs true {:.2} ({:+.1}%)",
                c.total_length_mm,
                anatomy.centerline.total_length_mm,
                err_pct(&c, &anatomy)
            );
        }
    }

    /// Inscribed paths end at the centre of each cup's largest inscribed sphere: deep in the
    /// cup, not at its entrance (about a quarter of the cup's radius from its centre towards
    /// the neck, where the papilla leaves the most room).
    #[test]
    fn synthetic_phantom_inscribed_ends_are_deep_in_the_cups() {
        let options = CenterlineOptions {
            paths: CenterlinePaths::Inscribed,
            ..Default::default()
        };
        for seed in [1, 2] {
            let (anatomy, c) = phantom_centerline(seed, false, &options);
            assert_eq!(c.paths, CenterlinePaths::Inscribed);
            one_end_per_cup(&anatomy, &c, 0.6, &format!("inscribed, seed {seed}"));
            for &e in &c.end_points {
                assert!(c.nodes[e].radius_mm > 1.5, "{}", c.nodes[e].radius_mm);
            }
            println!(
                "seed {seed}: inscribed length {:.2}, wavefront {:.2}, true {:.2} ({:+.1}%)",
                c.total_length_mm,
                c.wavefront_length_mm,
                anatomy.centerline.total_length_mm,
                err_pct(&c, &anatomy)
            );
            for (i, n) in c.nodes.iter().enumerate() {
                assert!(n.parent.map_or(i == 0, |p| p < i));
            }
        }
    }

    /// The demo and bench kidneys' centerline (the wavefront's, the default) is within 5% of
    /// the generator's skeleton. The tiny preset's kidney, whose pelvis is large for its
    /// short infundibula, comes out +6…+9.5% (inscribed paths −6…−10%): its skeleton runs up
    /// the ureter to the pelvis centre and back down into each lower infundibulum, a detour
    /// inside the pelvis that no centerline of the lumen retraces, while the wavefront also
    /// overshoots into the end domes.
    #[test]
    fn synthetic_phantom_centerline_within_5_percent() {
        for seed in [1, 2, 3, 4] {
            let (anatomy, c) = phantom_centerline(seed, true, &CenterlineOptions::default());
            let e = err_pct(&c, &anatomy);
            println!(
                "full kidney seed {seed}: {} vertices, length {:.2} vs true {:.2} ({e:+.2}%), {} \
                 ends vs {} calyces",
                c.num_mesh_vertices,
                c.total_length_mm,
                anatomy.centerline.total_length_mm,
                c.end_points.len(),
                anatomy.centerline.calyx_tips.len()
            );
            assert!(e.abs() < 5.0, "seed {seed}: {e:+.2}%");
            one_end_per_cup(&anatomy, &c, 1.0, &format!("full kidney, seed {seed}"));
        }
    }
}
