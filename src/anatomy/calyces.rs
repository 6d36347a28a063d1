//! The calyces as named regions of the centerline tree (issue #20), and where on the tree a
//! point of the trajectory is.
//!
//! - A **calyx** is an end branch of the tree: from a tree end (the cup's centre) back to the
//!   nearest node where the tree forks (its *branch node*), `length_mm` long along the tree.
//!   The scope is *inside* the calyx while the nearest point of the tree to the camera lies on
//!   that branch at least `entry · length_mm` from the fork (`[anatomy] calyx_entry`, default
//!   0.55): the synthetic truth's own rule (0.45 of its skeleton's calyx segment), on the tree
//!   drawn to each cup's largest inscribed sphere (`anatomy/calyx_tree.json`), whose ends lie
//!   about 1 mm short of the cup's centre, so the same place is a larger fraction of RAUL's
//!   shorter branch. Measured on the synthetic truth (README, "Calyces reached and missed").
//!   Depth is the fraction of the branch from the fork (1 at the tree's end, and beyond it).
//! - Two ends at the same place (two wall twigs of one cup that climbed to the same inscribed
//!   sphere) are one calyx.
//! - **Ids** `C1, C2, …` run from the most superior tip down (ties: anterior first), so they
//!   are the same for the same centerline. **Names** come from the tip's direction seen from
//!   the pelvis: elevation above +20° (towards superior) is the upper pole, below −20° the lower
//!   pole, else the middle; where the direction leaves the coronal plane by more than 20° the
//!   name says anterior or posterior (else neither is decidable). Superior is +z and anterior
//!   +y (RAS) or −y (LPS), from `ct.mesh_coordinates`.
//! - The **pelvis** is the node where the paths to all calyces last meet (their common
//!   ancestor); the scope is in the pelvis while the nearest centerline point is within that
//!   node's radius of it along the tree.
//!
//! Distances along the tree are arc lengths of the polyline (node to parent).

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::centerline::Centerline;
use crate::config::AnatomicalFrame;

/// Tree ends closer than this (mm) are one end.
const SAME_END_MM: f64 = 1e-6;

/// One calyx: an end branch of the centerline tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calyx {
    /// `C1`, `C2`, … (most superior first).
    pub id: String,
    /// E.g. "upper pole, anterior", numbered when two share a name ("lower pole 2").
    pub name: String,
    /// The tree end (the cup's centre) and the fork the branch hangs from.
    pub end_node: usize,
    pub branch_node: usize,
    pub tip_mm: [f64; 3],
    /// Arc length from the branch node to the end (mm).
    pub length_mm: f64,
    /// The calyx begins this far along the branch from the branch node (`entry · length_mm`).
    pub entry_mm: f64,
}

/// Where a point is on the tree: on the edge from `parent(node)` to `node`, `offset_mm` from
/// the parent; `distance_mm` from the point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TreeLocation {
    pub node: usize,
    pub offset_mm: f64,
    pub distance_mm: f64,
}

/// The calyces of a centerline and the tree they hang on.
#[derive(Debug, Clone)]
pub struct CalyxMap {
    pub calyces: Vec<Calyx>,
    pub pelvis_node: usize,
    pub pelvis_radius_mm: f64,
    positions: Vec<Point3<f64>>,
    parent: Vec<Option<usize>>,
    depth: Vec<usize>,
    /// Arc length from the root to each node.
    arc: Vec<f64>,
    /// The calyx whose branch the edge into each node belongs to (from below its branch node
    /// to its end).
    branch_of: Vec<Option<usize>>,
    /// Ends dropped as duplicates of another (their edge is not part of the tree).
    dropped: Vec<bool>,
}

impl CalyxMap {
    /// The calyces of `centerline`: every tree end but the root; `entry` in [0, 1).
    pub fn new(centerline: &Centerline, entry: f64, frame: AnatomicalFrame) -> CalyxMap {
        let n = centerline.nodes.len();
        let positions: Vec<Point3<f64>> = centerline
            .nodes
            .iter()
            .map(|c| Point3::from(c.position_mm))
            .collect();
        let parent: Vec<Option<usize>> = centerline.nodes.iter().map(|c| c.parent).collect();
        // Nodes are listed parents first.
        let mut arc = vec![0.0; n];
        let mut depth = vec![0usize; n];
        for i in 0..n {
            if let Some(p) = parent[i] {
                arc[i] = arc[p] + (positions[i] - positions[p]).norm();
                depth[i] = depth[p] + 1;
            }
        }
        let mut ends: Vec<usize> = centerline
            .end_points
            .iter()
            .copied()
            .filter(|&e| e < n && parent[e].is_some())
            .collect();
        ends.sort_unstable();
        ends.dedup();
        let mut dropped = vec![false; n];
        let mut kept: Vec<usize> = Vec::with_capacity(ends.len());
        for &e in &ends {
            if kept
                .iter()
                .any(|&k| (positions[k] - positions[e]).norm() < SAME_END_MM)
            {
                dropped[e] = true;
            } else {
                kept.push(e);
            }
        }
        let ends = kept;
        let mut children = vec![0usize; n];
        for (i, p) in parent.iter().enumerate() {
            if let (Some(p), false) = (p, dropped[i]) {
                children[*p] += 1;
            }
        }
        let mut raw = Vec::new();
        for &end in &ends {
            let mut branch = end;
            while let Some(p) = parent[branch] {
                branch = p;
                if children[p] >= 2 || parent[p].is_none() {
                    break;
                }
            }
            let length = arc[end] - arc[branch];
            raw.push((end, branch, length));
        }
        let up = Vector3::z();
        let anterior = match frame {
            AnatomicalFrame::Ras => Vector3::y(),
            AnatomicalFrame::Lps => -Vector3::y(),
        };
        // The pelvis: the common ancestor of every calyx end.
        let pelvis_node = ends
            .iter()
            .copied()
            .reduce(|a, b| common_ancestor(&parent, &depth, a, b))
            .unwrap_or(0);
        let pelvis = positions
            .get(pelvis_node)
            .copied()
            .unwrap_or(Point3::origin());
        let mut order: Vec<usize> = (0..raw.len()).collect();
        let key = |i: usize| {
            let t = positions[raw[i].0];
            (t.coords.dot(&up), t.coords.dot(&anterior))
        };
        order.sort_by(|&a, &b| {
            let (ka, kb) = (key(a), key(b));
            kb.0.total_cmp(&ka.0).then(kb.1.total_cmp(&ka.1))
        });
        let mut calyces = Vec::new();
        for (k, &i) in order.iter().enumerate() {
            let (end, branch, length) = raw[i];
            let dir = (positions[end] - pelvis).try_normalize(1e-9).unwrap_or(up);
            let elevation = dir.dot(&up).clamp(-1.0, 1.0).asin().to_degrees();
            let pole = if elevation > 20.0 {
                "upper pole"
            } else if elevation < -20.0 {
                "lower pole"
            } else {
                "middle"
            };
            let front = dir.dot(&anterior).clamp(-1.0, 1.0).asin().to_degrees();
            let side = if front > 20.0 {
                ", anterior"
            } else if front < -20.0 {
                ", posterior"
            } else {
                ""
            };
            calyces.push(Calyx {
                id: format!("C{}", k + 1),
                name: format!("{pole}{side}"),
                end_node: end,
                branch_node: branch,
                tip_mm: positions[end].into(),
                length_mm: length,
                entry_mm: entry * length,
            });
        }
        // Number the names two calyces share.
        let names: Vec<String> = calyces.iter().map(|c| c.name.clone()).collect();
        for (i, c) in calyces.iter_mut().enumerate() {
            let same: Vec<usize> = (0..names.len()).filter(|&j| names[j] == names[i]).collect();
            if same.len() > 1 {
                let k = same.iter().position(|&j| j == i).unwrap_or(0) + 1;
                c.name = match c.name.split_once(',') {
                    Some((pole, side)) => format!("{pole} {k},{side}"),
                    None => format!("{} {k}", c.name),
                };
            }
        }
        let pelvis_radius_mm = centerline
            .nodes
            .get(pelvis_node)
            .map_or(0.0, |c| c.radius_mm);
        let mut branch_of = vec![None; n];
        for (k, c) in calyces.iter().enumerate() {
            let mut node = c.end_node;
            while node != c.branch_node {
                branch_of[node] = Some(k);
                match parent[node] {
                    Some(p) => node = p,
                    None => break,
                }
            }
        }
        CalyxMap {
            calyces,
            pelvis_node,
            pelvis_radius_mm,
            positions,
            parent,
            depth,
            arc,
            branch_of,
            dropped,
        }
    }

    /// The nearest point of the tree to `p` (`None` for a tree without edges).
    pub fn locate(&self, p: &Point3<f64>) -> Option<TreeLocation> {
        let mut best: Option<TreeLocation> = None;
        for (i, par) in self.parent.iter().enumerate() {
            let Some(par) = *par else { continue };
            if self.dropped[i] {
                continue;
            }
            let (a, b) = (self.positions[par], self.positions[i]);
            let ab = b - a;
            let len2 = ab.norm_squared();
            let t = if len2 > 0.0 {
                ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d = (a + ab * t - p).norm();
            if best.is_none_or(|b| d < b.distance_mm) {
                best = Some(TreeLocation {
                    node: i,
                    offset_mm: t * len2.sqrt(),
                    distance_mm: d,
                });
            }
        }
        best
    }

    /// Arc length of a location from the root.
    pub fn arc_mm(&self, l: &TreeLocation) -> f64 {
        match self.parent[l.node] {
            Some(p) => self.arc[p] + l.offset_mm,
            None => 0.0,
        }
    }

    /// The calyx a camera at tree location `l` is inside, and how deep (the fraction of its
    /// branch from the fork: at least `entry`, 1 at the tree's end).
    pub fn calyx_at(&self, l: &TreeLocation) -> Option<(usize, f64)> {
        let k = (*self.branch_of.get(l.node)?)?;
        let c = &self.calyces[k];
        let s = self.arc_mm(l) - self.arc[c.branch_node];
        (c.length_mm > 0.0 && s >= c.entry_mm).then(|| (k, (s / c.length_mm).min(1.0)))
    }

    /// Whether the location is in the pelvis (within its node's radius along the tree).
    pub fn in_pelvis(&self, l: &TreeLocation) -> bool {
        self.tree_distance(l, &self.node_location(self.pelvis_node)) <= self.pelvis_radius_mm
    }

    /// The location of a node itself.
    pub fn node_location(&self, node: usize) -> TreeLocation {
        match self.parent[node] {
            Some(p) => TreeLocation {
                node,
                offset_mm: self.arc[node] - self.arc[p],
                distance_mm: 0.0,
            },
            None => TreeLocation {
                node,
                offset_mm: 0.0,
                distance_mm: 0.0,
            },
        }
    }

    /// Where calyx `k` begins along the tree (its branch node), as a location.
    pub fn entrance_location(&self, k: usize) -> TreeLocation {
        self.node_location(self.calyces[k].branch_node)
    }

    /// Where calyx `k`'s inside begins: on its branch, `entry_mm` from the fork (the fork
    /// itself for a branch without length).
    pub fn entry_location(&self, k: usize) -> TreeLocation {
        let c = &self.calyces[k];
        let at = self.arc[c.branch_node] + c.entry_mm;
        // Up from the end to the edge that holds `at`.
        let mut node = c.end_node;
        while node != c.branch_node {
            let Some(p) = self.parent[node] else { break };
            if self.arc[p] <= at {
                return TreeLocation {
                    node,
                    offset_mm: (at - self.arc[p]).clamp(0.0, self.arc[node] - self.arc[p]),
                    distance_mm: 0.0,
                };
            }
            node = p;
        }
        self.node_location(node)
    }

    /// Distance along the tree between two locations.
    pub fn tree_distance(&self, a: &TreeLocation, b: &TreeLocation) -> f64 {
        let (ta, tb) = (self.arc_mm(a), self.arc_mm(b));
        if a.node == b.node {
            return (ta - tb).abs();
        }
        let l = common_ancestor(&self.parent, &self.depth, a.node, b.node);
        if l == a.node {
            (tb - ta).abs()
        } else if l == b.node {
            (ta - tb).abs()
        } else {
            ta + tb - 2.0 * self.arc[l]
        }
    }

    /// Common ancestor of two nodes.
    pub fn common_ancestor(&self, a: usize, b: usize) -> usize {
        common_ancestor(&self.parent, &self.depth, a, b)
    }
}

fn common_ancestor(parent: &[Option<usize>], depth: &[usize], mut a: usize, mut b: usize) -> usize {
    while depth[a] > depth[b] {
        a = parent[a].unwrap_or(a);
    }
    while depth[b] > depth[a] {
        b = parent[b].unwrap_or(b);
    }
    while a != b {
        match (parent[a], parent[b]) {
            (Some(pa), Some(pb)) => {
                a = pa;
                b = pb;
            }
            _ => break,
        }
    }
    a
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::anatomy::centerline::{CenterlineNode, CenterlineOrigin, OriginKind};

    /// A Y: a trunk up z from the origin to a fork at (0, 0, 10), two 8 mm arms, one up and
    /// out (elevation 53°), one out level; every node 1 mm apart, radius 2 mm.
    pub fn y_tree() -> Centerline {
        let mut nodes = vec![];
        let mut add = |p: [f64; 3], parent: Option<usize>| {
            nodes.push(CenterlineNode {
                position_mm: p,
                radius_mm: 2.0,
                parent,
                geodesic_mm: 0.0,
            });
            nodes.len() - 1
        };
        let mut last = add([0.0, 0.0, 0.0], None);
        for k in 1..=10 {
            last = add([0.0, 0.0, k as f64], Some(last));
        }
        let fork = last;
        let mut ends = vec![];
        for dir in [[0.6, 0.0, 0.8], [1.0, 0.0, 0.0]] {
            let mut prev = fork;
            for k in 1..=8 {
                let k = k as f64;
                prev = add([dir[0] * k, dir[1] * k, 10.0 + dir[2] * k], Some(prev));
            }
            ends.push(prev);
        }
        Centerline {
            units: "mm".into(),
            origin: CenterlineOrigin {
                kind: OriginKind::LowestVertex,
                position_mm: [0.0; 3],
                source_vertices: 1,
            },
            step_mm: 1.0,
            nodes,
            total_length_mm: 26.0,
            paths: crate::anatomy::CenterlinePaths::Wavefront,
            wavefront_length_mm: 26.0,
            voxel_mm: None,
            end_points: ends,
            num_mesh_vertices: 0,
            unreached_vertices: 0,
            convention: String::new(),
            warnings: vec![],
        }
    }

    #[test]
    fn calyces_are_the_end_branches_named_by_direction() {
        let map = CalyxMap::new(&y_tree(), 0.0, AnatomicalFrame::Ras);
        assert_eq!(map.calyces.len(), 2);
        assert_eq!(map.pelvis_node, 10);
        let c1 = &map.calyces[0];
        assert_eq!(c1.id, "C1");
        assert_eq!(c1.name, "upper pole");
        assert_eq!(c1.branch_node, 10);
        assert!((c1.length_mm - 8.0).abs() < 1e-9);
        assert!(c1.entry_mm.abs() < 1e-9);
        assert_eq!(map.calyces[1].name, "middle");
        // LPS: anterior is -y; a tip off the coronal plane is named by it.
        let mut t = y_tree();
        let e = t.end_points[0];
        t.nodes[e].position_mm[1] = -6.0;
        let lps = CalyxMap::new(&t, 0.0, AnatomicalFrame::Lps);
        assert_eq!(lps.calyces[0].name, "upper pole, anterior");
        let ras = CalyxMap::new(&t, 0.0, AnatomicalFrame::Ras);
        assert_eq!(ras.calyces[0].name, "upper pole, posterior");
    }

    #[test]
    fn two_ends_at_one_place_are_one_calyx() {
        // The upper arm's end forks into two ends where it is (two twigs of one cup that
        // climbed to the same sphere): one calyx, 8 mm long from the trunk's fork.
        let mut t = y_tree();
        let e = t.end_points[0];
        let mut twin = t.nodes[e].clone();
        twin.parent = Some(e);
        t.nodes.push(twin.clone());
        t.nodes.push(twin);
        let n = t.nodes.len();
        t.end_points = vec![n - 2, n - 1, t.end_points[1]];
        let map = CalyxMap::new(&t, 0.5, AnatomicalFrame::Ras);
        assert_eq!(map.calyces.len(), 2);
        assert!(
            map.calyces.iter().all(|c| (c.length_mm - 8.0).abs() < 1e-9),
            "{:?}",
            map.calyces
        );
        let p = Point3::new(0.6 * 7.0, 0.0, 10.0 + 0.8 * 7.0);
        let (k, depth) = map.calyx_at(&map.locate(&p).unwrap()).unwrap();
        assert_eq!(map.calyces[k].name, "upper pole");
        assert!((depth - 7.0 / 8.0).abs() < 1e-9);
    }

    #[test]
    fn inside_past_the_entry_of_the_branch_and_tree_distances() {
        let map = CalyxMap::new(&y_tree(), 0.5, AnatomicalFrame::Ras);
        assert!((map.calyces[0].entry_mm - 4.0).abs() < 1e-9);
        // 6 mm along the upper arm (of 8), 0.5 mm off it: past the entry at 4 mm, inside, at
        // depth 0.75.
        let p = Point3::new(0.6 * 6.0 + 0.4, 0.0, 10.0 + 0.8 * 6.0 - 0.3);
        let l = map.locate(&p).unwrap();
        assert!((l.distance_mm - 0.5).abs() < 1e-9);
        let (k, depth) = map.calyx_at(&l).unwrap();
        assert_eq!(k, 0);
        assert!((depth - 0.75).abs() < 1e-9, "{depth}");
        // Beyond the tree's end: depth 1.
        let beyond = Point3::new(0.6 * 9.0, 0.0, 10.0 + 0.8 * 9.0);
        let (k, depth) = map.calyx_at(&map.locate(&beyond).unwrap()).unwrap();
        assert_eq!((k, depth), (0, 1.0));
        // 2 mm along it: short of the entry, not inside; 2 mm from the pelvis, inside it.
        let p2 = Point3::new(1.2, 0.0, 11.6);
        assert!(map.calyx_at(&map.locate(&p2).unwrap()).is_none());
        assert!(map.in_pelvis(&map.locate(&p2).unwrap()));
        // Near C2's cup (7.6 mm from its tip) but on the trunk: not inside.
        let p3 = Point3::new(4.0, 0.0, 3.6);
        assert!(map.calyx_at(&map.locate(&p3).unwrap()).is_none());
        // Tip of C1 to tip of C2: 16 mm along the tree; trunk point at z = 4 to C1's tip: 14.
        let t1 = map.node_location(map.calyces[0].end_node);
        let t2 = map.node_location(map.calyces[1].end_node);
        assert!((map.tree_distance(&t1, &t2) - 16.0).abs() < 1e-9);
        let z4 = map.locate(&Point3::new(0.0, 0.0, 4.0)).unwrap();
        assert!((map.tree_distance(&z4, &t1) - 14.0).abs() < 1e-9);
        assert!((map.tree_distance(&t1, &z4) - 14.0).abs() < 1e-9);
        assert!((map.tree_distance(&map.entrance_location(0), &z4) - 6.0).abs() < 1e-9);
    }

    #[test]
    fn the_entry_lies_on_the_branch_entry_mm_from_the_fork() {
        for entry in [0.0, 0.3, 0.5, 0.55, 0.99] {
            let map = CalyxMap::new(&y_tree(), entry, AnatomicalFrame::Ras);
            for k in 0..2 {
                let e = map.entry_location(k);
                let fork = map.entrance_location(k);
                let tip = map.node_location(map.calyces[k].end_node);
                // 8 mm arms: entry · 8 from the fork, the rest to the tip.
                assert!((map.tree_distance(&fork, &e) - 8.0 * entry).abs() < 1e-9);
                assert!((map.tree_distance(&e, &tip) - 8.0 * (1.0 - entry)).abs() < 1e-9);
                // Just past it the scope is inside.
                let past = TreeLocation {
                    offset_mm: e.offset_mm + 1e-6,
                    ..e
                };
                let inside = map.calyx_at(&past).map(|(c, _)| c);
                assert_eq!(inside, Some(k), "entry {entry}, calyx {k}");
            }
        }
    }
}
