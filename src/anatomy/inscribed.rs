//! Inscribed-sphere paths between the wavefront's ends (VMTK's `vmtkcenterlines` idea, on a
//! voxel grid): the wavefront skeleton finds the tree's ends; the branches are then the paths
//! from the origin to each end that stay as far from the wall as they can.
//!
//! Why: in a wide chamber (the renal pelvis) the wavefront's rings slide along one wall before
//! they split, so the wavefront tree reaches a far infundibulum by a detour along the wall and
//! overshoots the end dome of each infundibulum before its calyces split off (+8…+12% length on
//! the synthetic kidney). A path that minimises ∫ ds / R(s)^p, R the distance to the wall, runs
//! through the middle of the chamber, and paths to different ends share their way until they
//! have to part, as a centerline tree should.
//!
//! 1. Voxels of pitch h over the mesh's box; a voxel whose centre is within h·√3/2 of a
//!    triangle (or of a fan closing an open boundary loop) is wall; the rest splits into
//!    outside (6-connected to the box's corner) and the lumen.
//! 2. R of each lumen voxel: the exact distance of its centre to the mesh (BVH).
//! 3. Dijkstra from the lumen voxel nearest the origin, 26 neighbours, edge cost
//!    ‖Δ‖ · ½(R_a^−p + R_b^−p).
//! 4. Ends: an open end stays where the wavefront put it (its boundary's centroid); a closed
//!    end climbs R from its twig's tip, among the voxels whose nearest wall is the twig's, to
//!    the first maximum — the centre of the largest sphere inscribed in a cup (about a
//!    quarter of its radius from the cup's centre towards the neck, where the papilla leaves
//!    the most room), one radius from the cap of a tube.
//! 5. Each end's path is its predecessor chain, costliest first; a path joins the tree where
//!    it enters a sphere inscribed at a node of the tree (VMTK's criterion for where two
//!    centerlines part), so paths that run in the same lumen are counted once.
//! 6. The staircase of voxel steps is smoothed (Laplacian, ends and branch points fixed), so
//!    the length is the curve's, not the staircase's.
//!
//! Measured on the synthetic kidneys (marching cubes 0.4 mm; `anatomy::centerline` tests):
//! the ends lie 0.8–1.1 mm from the cup centres, and the total length is 7–11% below the
//! generator's skeleton, which runs up the ureter to the pelvis centre and back down into the
//! lower infundibula (the wavefront: −3…+3% on the demo/bench kidney, +6…+9.5% on the tiny
//! one). About 6 s for the full-size kidney in a release build (the wavefront alone: 1 s).

use std::collections::BinaryHeap;

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use super::dijkstra::Queued;
use crate::geometry::mesh::{closest_point_on_triangle, MeshSurface};

/// The cost exponent: an edge costs length / R^p. VMTK uses p = 1 on the Voronoi diagram,
/// which already lies on the medial surface; on a full grid a path with p = 1 still cuts the
/// corners of a wide chamber, p = 2 keeps it near the chamber's middle.
pub const COST_POWER: f64 = 2.0;

/// Laplacian smoothing passes over the voxel paths (λ = ½): removes the voxel staircase
/// (scale ≈ 2 voxels), far below a lumen's radius.
const SMOOTHING_PASSES: usize = 12;

/// Above this many voxels the pitch is widened.
const MAX_VOXELS: usize = 24_000_000;

/// Where a branch ends.
#[derive(Debug, Clone, PartialEq)]
pub struct EndSpec {
    /// An open end: the end itself; a closed end: the tip of its twig (the wall point
    /// farthest from the origin over the surface).
    pub point: Point3<f64>,
    /// A closed end: the mesh vertices of its twig (the wall beyond where it branches off);
    /// the end is the centre of the largest sphere inscribed there. Empty: an open end.
    pub twig: Vec<u32>,
}

/// A node of the inscribed-path tree.
#[derive(Debug, Clone, PartialEq)]
pub struct PathNode {
    pub pos: Point3<f64>,
    /// Distance to the wall (radius of the inscribed sphere), mm.
    pub radius: f64,
    pub parent: Option<usize>,
    /// Length along the tree from the origin (mm).
    pub arc_mm: f64,
}

/// The inscribed-path tree from `root` to every point of `ends`; nodes listed parents first,
/// node 0 the root, and `ends[i]` is node `end_nodes[i]`.
#[derive(Debug, Clone)]
pub struct PathTree {
    pub nodes: Vec<PathNode>,
    pub end_nodes: Vec<usize>,
    pub pitch_mm: f64,
    /// Largest distance from a given end point (or the root) to the voxel its path starts at.
    pub max_snap_mm: f64,
}

struct Grid {
    origin: Point3<f64>,
    h: f64,
    n: [usize; 3],
}

impl Grid {
    fn len(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }
    fn index(&self, i: [usize; 3]) -> usize {
        i[0] + self.n[0] * (i[1] + self.n[1] * i[2])
    }
    fn coords(&self, k: usize) -> [usize; 3] {
        let x = k % self.n[0];
        let y = (k / self.n[0]) % self.n[1];
        [x, y, k / (self.n[0] * self.n[1])]
    }
    fn centre(&self, k: usize) -> Point3<f64> {
        let c = self.coords(k);
        self.origin + Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64) * self.h
    }
    /// The voxel at offset `d` from voxel `k`, if inside the grid.
    fn offset(&self, k: usize, d: &[i64; 3]) -> Option<usize> {
        let c = self.coords(k);
        let mut cc = [0usize; 3];
        for a in 0..3 {
            let v = c[a] as i64 + d[a];
            if v < 0 || v >= self.n[a] as i64 {
                return None;
            }
            cc[a] = v as usize;
        }
        Some(self.index(cc))
    }
    /// Voxel index range covering `[lo, hi]` (clamped to the grid).
    fn range(&self, lo: f64, hi: f64, axis: usize) -> std::ops::RangeInclusive<usize> {
        let o = self.origin[axis];
        let a = ((lo - o) / self.h).ceil().max(0.0) as usize;
        let b = (((hi - o) / self.h).floor().max(0.0) as usize).min(self.n[axis] - 1);
        a..=b
    }
}

const WALL: u8 = 1;
const OUTSIDE: u8 = 2;
const LUMEN: u8 = 0;

/// The inscribed-path tree of the lumen bounded by `surface` (closed, or open along the
/// boundary edges `open_edges`, which are closed by fans to their loop's centroid `caps`),
/// from `root` to each of `ends`, on voxels of pitch `pitch` (widened if the grid would be
/// too large). `None` if the lumen has no voxel at that pitch or an end is not connected to
/// the root through the lumen. The steps of the file's header, one function each.
pub fn inscribed_paths(
    surface: &MeshSurface,
    caps: &[(Point3<f64>, Vec<[u32; 2]>)],
    root: Point3<f64>,
    ends: &[EndSpec],
    pitch: f64,
) -> Option<PathTree> {
    let grid = Grid::covering(surface, pitch);
    let state = voxel_states(&grid, surface, caps);
    let lumen = Lumen::measure(&grid, state, surface, ends)?;
    let (start, root_snap) = lumen.nearest(&grid, &root);
    let steps = neighbour_steps(grid.h);
    let (dist, pred) = lumen.cheapest_paths(&grid, start, &steps);
    let mut max_snap = root_snap;
    let mut targets = Vec::with_capacity(ends.len());
    let mut end_points = Vec::with_capacity(ends.len());
    for (i, e) in ends.iter().enumerate() {
        let (k, snap) = lumen.nearest(&grid, &e.point);
        max_snap = max_snap.max(snap);
        if !dist[k].is_finite() {
            return None;
        }
        let target = if e.twig.is_empty() {
            k
        } else {
            lumen.climb(&grid, &dist, &steps, k, i)
        };
        targets.push(target);
        end_points.push(if e.twig.is_empty() {
            e.point
        } else {
            grid.centre(target)
        });
    }
    let root_node = PathNode {
        pos: root,
        radius: lumen.radius[start] as f64,
        parent: None,
        arc_mm: 0.0,
    };
    let (mut nodes, end_nodes) = join_paths(
        &grid,
        &lumen,
        surface,
        root_node,
        (&dist, &pred, start),
        &targets,
        &end_points,
    );
    smooth(&mut nodes, &end_nodes);
    for i in 1..nodes.len() {
        let p = nodes[i].parent.unwrap_or(0);
        nodes[i].arc_mm = nodes[p].arc_mm + (nodes[i].pos - nodes[p].pos).norm();
    }
    Some(PathTree {
        nodes,
        end_nodes,
        pitch_mm: grid.h,
        max_snap_mm: max_snap,
    })
}

impl Grid {
    /// Voxels of `pitch` (widened by 1.25 until at most `MAX_VOXELS`) over the mesh's box
    /// with a margin of two voxels.
    fn covering(surface: &MeshSurface, pitch: f64) -> Grid {
        let (lo, hi) = surface.mesh().bounds();
        let mut h = pitch;
        let ext = hi - lo;
        let count = |h: f64| {
            (0..3)
                .map(|a| (ext[a] / h).ceil() as usize + 5)
                .product::<usize>()
        };
        while count(h) > MAX_VOXELS {
            h *= 1.25;
        }
        let n = [0, 1, 2].map(|a| (ext[a] / h).ceil() as usize + 5);
        Grid {
            origin: lo - Vector3::repeat(2.0 * h),
            h,
            n,
        }
    }
}

/// Step 1: each voxel's state: `WALL` within half a voxel diagonal of a triangle or a cap,
/// `OUTSIDE` 6-connected to the corner voxel, else `LUMEN`.
fn voxel_states(
    grid: &Grid,
    surface: &MeshSurface,
    caps: &[(Point3<f64>, Vec<[u32; 2]>)],
) -> Vec<u8> {
    let mesh = surface.mesh();
    let verts = mesh.vertices();
    let reach = grid.h * 3f64.sqrt() / 2.0;
    let mut tris: Vec<[Point3<f64>; 3]> = (0..mesh.triangles().len())
        .map(|t| mesh.triangle(t))
        .collect();
    for (c, edges) in caps {
        for e in edges {
            tris.push([verts[e[0] as usize], verts[e[1] as usize], *c]);
        }
    }
    let walls: Vec<usize> = tris
        .par_iter()
        .flat_map_iter(|[a, b, c]| {
            let mn = a.inf(b).inf(c);
            let mx = a.sup(b).sup(c);
            let (rx, ry, rz) = (
                grid.range(mn.x - reach, mx.x + reach, 0),
                grid.range(mn.y - reach, mx.y + reach, 1),
                grid.range(mn.z - reach, mx.z + reach, 2),
            );
            let mut out = Vec::new();
            for z in rz {
                for y in ry.clone() {
                    for x in rx.clone() {
                        let k = grid.index([x, y, z]);
                        let p = grid.centre(k);
                        if (closest_point_on_triangle(&p, a, b, c) - p).norm_squared()
                            <= reach * reach
                        {
                            out.push(k);
                        }
                    }
                }
            }
            out.into_iter()
        })
        .collect();
    let mut state = vec![LUMEN; grid.len()];
    for k in walls {
        state[k] = WALL;
    }
    // Outside: 6-connected to the corner voxel (the box has a margin of two voxels).
    let mut stack = vec![0usize];
    state[0] = OUTSIDE;
    let faces = [
        [-1, 0, 0],
        [1, 0, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, 0, -1],
        [0, 0, 1],
    ];
    while let Some(k) = stack.pop() {
        for d in &faces {
            let Some(j) = grid.offset(k, d) else {
                continue;
            };
            if state[j] == LUMEN {
                state[j] = OUTSIDE;
                stack.push(j);
            }
        }
    }
    state
}

/// The lumen's voxels with their wall distance and, where the nearest wall is an end's twig,
/// that end.
struct Lumen {
    state: Vec<u8>,
    voxels: Vec<usize>,
    /// Distance of each voxel's centre to the wall (0 off the lumen).
    radius: Vec<f32>,
    /// The end whose twig holds the nearest wall triangle (`u32::MAX`: none).
    owner_of: Vec<u32>,
}

impl Lumen {
    /// Step 2: wall distance of the lumen voxels (`None`: no lumen voxel).
    fn measure(
        grid: &Grid,
        state: Vec<u8>,
        surface: &MeshSurface,
        ends: &[EndSpec],
    ) -> Option<Lumen> {
        let mesh = surface.mesh();
        let voxels: Vec<usize> = (0..grid.len()).filter(|&k| state[k] == LUMEN).collect();
        if voxels.is_empty() {
            return None;
        }
        let mut vertex_end = vec![u32::MAX; mesh.vertices().len()];
        for (i, e) in ends.iter().enumerate() {
            for &v in &e.twig {
                vertex_end[v as usize] = i as u32;
            }
        }
        let closest: Vec<(f32, u32)> = voxels
            .par_iter()
            .map(|&k| {
                let c = surface.closest_point(&grid.centre(k));
                let tri = mesh.triangles()[c.triangle];
                let e = vertex_end[tri[0] as usize];
                let end = if tri.iter().all(|&v| vertex_end[v as usize] == e) {
                    e
                } else {
                    u32::MAX
                };
                (c.distance_mm as f32, end)
            })
            .collect();
        let mut radius = vec![0f32; grid.len()];
        let mut owner_of = vec![u32::MAX; grid.len()];
        for (&k, &(r, e)) in voxels.iter().zip(&closest) {
            radius[k] = r.max(1e-3);
            owner_of[k] = e;
        }
        Some(Lumen {
            state,
            voxels,
            radius,
            owner_of,
        })
    }

    /// The lumen voxel nearest to `p`, and its distance.
    fn nearest(&self, grid: &Grid, p: &Point3<f64>) -> (usize, f64) {
        self.voxels
            .iter()
            .map(|&k| (k, (grid.centre(k) - p).norm_squared()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(k, d)| (k, d.sqrt()))
            .unwrap_or((0, f64::INFINITY))
    }

    /// Step 3: Dijkstra from `start` over the lumen, 26 neighbours, edge cost
    /// ‖Δ‖ · ½(R_a^−p + R_b^−p): each voxel's cost from the start and predecessor.
    fn cheapest_paths(
        &self,
        grid: &Grid,
        start: usize,
        steps: &[([i64; 3], f64)],
    ) -> (Vec<f64>, Vec<u32>) {
        let cost_of = |k: usize| (self.radius[k] as f64).powf(-COST_POWER);
        let mut dist = vec![f64::INFINITY; grid.len()];
        let mut pred = vec![u32::MAX; grid.len()];
        let mut heap = BinaryHeap::new();
        dist[start] = 0.0;
        heap.push(Queued(0.0, start as u32));
        while let Some(Queued(d, k)) = heap.pop() {
            let k = k as usize;
            if d > dist[k] {
                continue;
            }
            let ck = cost_of(k);
            for (s, len) in steps {
                let Some(j) = grid.offset(k, s) else {
                    continue;
                };
                if self.state[j] != LUMEN {
                    continue;
                }
                let nd = d + len * 0.5 * (ck + cost_of(j));
                if nd < dist[j] {
                    dist[j] = nd;
                    pred[j] = k as u32;
                    heap.push(Queued(nd, j as u32));
                }
            }
        }
        (dist, pred)
    }

    /// Step 4: a closed end (number `end`, its tip at voxel `k`): the centre of the sphere
    /// inscribed in the twig's lumen (the voxels whose nearest wall is the twig's) that the
    /// tip leads up to — climbing the wall distance from the tip to its first maximum: the
    /// middle of a cup, one radius from the cap of a tube.
    fn climb(
        &self,
        grid: &Grid,
        dist: &[f64],
        steps: &[([i64; 3], f64)],
        k: usize,
        end: usize,
    ) -> usize {
        let mine = |v: usize| self.owner_of[v] == end as u32;
        let within = mine(k);
        let mut best = k;
        loop {
            let mut next = best;
            for (st, _) in steps {
                let Some(j) = grid.offset(best, st) else {
                    continue;
                };
                if self.state[j] == LUMEN
                    && dist[j].is_finite()
                    && (!within || mine(j))
                    && self.radius[j] > self.radius[next]
                {
                    next = j;
                }
            }
            if next == best {
                return best;
            }
            best = next;
        }
    }
}

/// The 26 neighbour offsets of a voxel and their lengths.
fn neighbour_steps(h: f64) -> Vec<([i64; 3], f64)> {
    let mut steps = Vec::new();
    for dz in -1i64..=1 {
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                if (dx, dy, dz) != (0, 0, 0) {
                    steps.push((
                        [dx, dy, dz],
                        h * ((dx * dx + dy * dy + dz * dz) as f64).sqrt(),
                    ));
                }
            }
        }
    }
    steps
}

/// Step 5: the tree: node 0 the root, then each end's predecessor chain, costliest first; a path
/// joins the tree where it enters a sphere inscribed at a node of the tree. Returns the
/// nodes and the node of each end.
fn join_paths(
    grid: &Grid,
    lumen: &Lumen,
    surface: &MeshSurface,
    root: PathNode,
    (dist, pred, start): (&[f64], &[u32], usize),
    targets: &[usize],
    end_points: &[Point3<f64>],
) -> (Vec<PathNode>, Vec<usize>) {
    let mut nodes = vec![root];
    let mut order: Vec<usize> = (0..targets.len()).collect();
    order.sort_by(|&a, &b| {
        dist[targets[b]]
            .total_cmp(&dist[targets[a]])
            .then(a.cmp(&b))
    });
    let mut end_nodes = vec![0; targets.len()];
    for i in order {
        // Walk from the end towards the root until the path enters the tree's spheres.
        let mut chain = Vec::new();
        let mut cur = targets[i];
        let join = loop {
            let p = grid.centre(cur);
            let inside = nodes
                .iter()
                .enumerate()
                .map(|(t, n)| (t, n.radius - (n.pos - p).norm()))
                .filter(|&(_, depth)| depth > 0.0)
                .max_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((t, _)) = inside {
                break t;
            }
            chain.push(cur);
            if cur == start || pred[cur] == u32::MAX {
                break 0;
            }
            cur = pred[cur] as usize;
        };
        let mut parent = join;
        for &v in chain.iter().rev() {
            nodes.push(PathNode {
                pos: grid.centre(v),
                radius: lumen.radius[v] as f64,
                parent: Some(parent),
                arc_mm: 0.0,
            });
            parent = nodes.len() - 1;
        }
        nodes.push(PathNode {
            pos: end_points[i],
            radius: surface.distance(&end_points[i]),
            parent: Some(parent),
            arc_mm: 0.0,
        });
        end_nodes[i] = nodes.len() - 1;
    }
    (nodes, end_nodes)
}

/// Step 6: Laplacian smoothing (λ = ½) of the free nodes (one parent, one child; not an end).
fn smooth(nodes: &mut [PathNode], end_nodes: &[usize]) {
    let mut kids = vec![Vec::new(); nodes.len()];
    for (i, nd) in nodes.iter().enumerate() {
        if let Some(p) = nd.parent {
            kids[p].push(i);
        }
    }
    let mut fixed: Vec<bool> = kids.iter().map(|k| k.len() != 1).collect();
    fixed[0] = true;
    for &e in end_nodes {
        fixed[e] = true;
    }
    for _ in 0..SMOOTHING_PASSES {
        let pos: Vec<Point3<f64>> = nodes.iter().map(|n| n.pos).collect();
        for i in 0..nodes.len() {
            if fixed[i] {
                continue;
            }
            let (Some(p), [c]) = (nodes[i].parent, kids[i].as_slice()) else {
                continue;
            };
            let mid = Point3::from((pos[p].coords + pos[*c].coords) * 0.5);
            nodes[i].pos = pos[i] + (mid - pos[i]) * 0.5;
        }
    }
}
