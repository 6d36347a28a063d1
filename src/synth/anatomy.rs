//! The phantom's collecting system as an implicit surface: a smooth union of tapered capsules
//! (ureter, infundibula, calyx necks), an ellipsoid (renal pelvis) and spheres (calyx cups, each
//! hollowed by a papilla), all in millimetres in the CT frame. Negative inside the lumen.
//!
//! Its skeleton is the ground-truth centerline tree. For rendering, the SDF is sampled once on a
//! grid ([`SdfGrid`]) with node gradients, so a sphere-tracing step is a trilinear lookup.

use nalgebra::{Rotation3, Unit, Vector3};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

type V3 = Vector3<f64>;

/// Size ranges of the anatomy, drawn from the seed.
#[derive(Debug, Clone)]
pub struct AnatomyParams {
    pub ureter_length_mm: (f64, f64),
    pub ureter_radius_mm: (f64, f64),
    /// Half the pelvis' long axis.
    pub pelvis_semi_axis_mm: (f64, f64),
    pub infundibula: (usize, usize),
    pub infundibulum_length_mm: (f64, f64),
    pub infundibulum_radius_mm: (f64, f64),
    pub calyces: (usize, usize),
    pub neck_length_mm: (f64, f64),
    pub neck_radius_mm: (f64, f64),
    pub cup_radius_mm: (f64, f64),
    /// Smooth-union blend radius.
    pub blend_mm: f64,
}

impl AnatomyParams {
    /// Plausible adult sizes (DESIGN §8, issue 3).
    pub fn full() -> Self {
        AnatomyParams {
            ureter_length_mm: (18.0, 28.0),
            ureter_radius_mm: (1.6, 2.4),
            pelvis_semi_axis_mm: (8.0, 11.0),
            infundibula: (2, 3),
            infundibulum_length_mm: (9.0, 18.0),
            infundibulum_radius_mm: (2.2, 3.6),
            calyces: (7, 10),
            neck_length_mm: (2.5, 4.5),
            neck_radius_mm: (1.5, 2.1),
            cup_radius_mm: (2.6, 3.6),
            blend_mm: 1.5,
        }
    }

    /// The smallest plausible kidney: keeps the `tiny` reference short.
    pub fn small() -> Self {
        AnatomyParams {
            ureter_length_mm: (6.0, 7.0),
            ureter_radius_mm: (1.8, 2.2),
            pelvis_semi_axis_mm: (7.5, 8.0),
            infundibula: (2, 2),
            infundibulum_length_mm: (5.0, 6.0),
            infundibulum_radius_mm: (2.4, 2.8),
            calyces: (6, 6),
            neck_length_mm: (2.6, 3.4),
            neck_radius_mm: (1.6, 1.9),
            cup_radius_mm: (2.6, 3.0),
            blend_mm: 1.5,
        }
    }
}

/// A capsule whose radius goes linearly from `ra` at `a` to `rb` at `b`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaperedCapsule {
    pub a: V3,
    pub b: V3,
    pub ra: f64,
    pub rb: f64,
}

impl TaperedCapsule {
    #[inline]
    fn sdf(&self, p: &V3) -> f64 {
        let pa = p - self.a;
        let ba = self.b - self.a;
        let h = (pa.dot(&ba) / ba.norm_squared().max(1e-12)).clamp(0.0, 1.0);
        (pa - ba * h).norm() - (self.ra + (self.rb - self.ra) * h)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Part {
    /// A polyline tube: hard union of its pieces (they are nearly collinear, so no crease).
    Tube { pieces: Vec<TaperedCapsule> },
    /// `rotation` maps ellipsoid axes to CT.
    Ellipsoid {
        center: V3,
        rotation: Rotation3<f64>,
        radii: V3,
    },
    /// A minor calyx: neck tube and cup sphere, smoothly hollowed by the papilla.
    Calyx {
        neck: Vec<TaperedCapsule>,
        cup_center: V3,
        cup_radius: f64,
        papilla_center: V3,
        papilla_radius: f64,
    },
}

#[inline]
fn smin(a: f64, b: f64, k: f64) -> f64 {
    let h = (k - (a - b).abs()).max(0.0) / k;
    a.min(b) - h * h * k * 0.25
}

#[inline]
fn smax(a: f64, b: f64, k: f64) -> f64 {
    -smin(-a, -b, k)
}

impl Part {
    fn sdf(&self, p: &V3, k: f64) -> f64 {
        match self {
            Part::Tube { pieces } => pieces.iter().map(|c| c.sdf(p)).fold(f64::MAX, f64::min),
            Part::Ellipsoid {
                center,
                rotation,
                radii,
            } => {
                let q = rotation.inverse_transform_vector(&(p - center));
                let k0 = q.component_div(radii).norm();
                let k1 = q.component_div(&radii.component_mul(radii)).norm();
                if k1 < 1e-12 {
                    -radii.min()
                } else {
                    k0 * (k0 - 1.0) / k1
                }
            }
            Part::Calyx {
                neck,
                cup_center,
                cup_radius,
                papilla_center,
                papilla_radius,
            } => {
                let n = neck.iter().map(|c| c.sdf(p)).fold(f64::MAX, f64::min);
                let cup = (p - cup_center).norm() - cup_radius;
                let pap = (p - papilla_center).norm() - papilla_radius;
                smax(smin(n, cup, k), -pap, 0.8)
            }
        }
    }

    /// A point-free lower bound helper: the bounding box of the part.
    fn bounds(&self) -> (V3, V3) {
        let mut lo = V3::repeat(f64::MAX);
        let mut hi = V3::repeat(f64::MIN);
        let mut add = |c: &V3, r: f64| {
            lo = lo.inf(&(c - V3::repeat(r)));
            hi = hi.sup(&(c + V3::repeat(r)));
        };
        match self {
            Part::Tube { pieces } | Part::Calyx { neck: pieces, .. } => {
                for c in pieces {
                    add(&c.a, c.ra);
                    add(&c.b, c.rb);
                }
            }
            Part::Ellipsoid { center, radii, .. } => add(center, radii.max()),
        }
        if let Part::Calyx {
            cup_center,
            cup_radius,
            ..
        } = self
        {
            add(cup_center, *cup_radius);
        }
        (lo, hi)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeKind {
    UreterEntrance,
    Pelvis,
    Branch,
    CalyxTip,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentKind {
    Ureter,
    Infundibulum,
    Calyx,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CenterlineNode {
    pub id: usize,
    pub kind: NodeKind,
    pub position_mm: [f64; 3],
    pub radius_mm: f64,
}

/// A polyline from node `from` (closer to the ureter entrance) to node `to`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CenterlineSegment {
    pub id: usize,
    pub kind: SegmentKind,
    pub from: usize,
    pub to: usize,
    pub points_mm: Vec<[f64; 3]>,
    pub radii_mm: Vec<f64>,
    pub length_mm: f64,
}

/// The ground-truth centerline tree, rooted at the ureter entrance (node 0).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Centerline {
    pub units: String,
    pub frame: String,
    pub nodes: Vec<CenterlineNode>,
    pub segments: Vec<CenterlineSegment>,
    /// Node ids of the calyx tips (cup centres).
    pub calyx_tips: Vec<usize>,
    /// Sum of the segments' polyline lengths.
    pub total_length_mm: f64,
}

impl Centerline {
    /// The segment ending at `node` (none for the root).
    pub fn parent_segment(&self, node: usize) -> Option<&CenterlineSegment> {
        self.segments.iter().find(|s| s.to == node)
    }

    pub fn child_segments(&self, node: usize) -> impl Iterator<Item = &CenterlineSegment> {
        self.segments.iter().filter(move |s| s.from == node)
    }

    pub fn node_position(&self, node: usize) -> V3 {
        V3::from(self.nodes[node].position_mm)
    }
}

pub fn polyline_length(points: &[[f64; 3]]) -> f64 {
    points
        .windows(2)
        .map(|w| (V3::from(w[1]) - V3::from(w[0])).norm())
        .sum()
}

/// The phantom's anatomy: implicit surface parts and centerline.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Anatomy {
    pub parts: Vec<Part>,
    pub blend_mm: f64,
    pub centerline: Centerline,
}

fn rand_in(rng: &mut ChaCha8Rng, r: (f64, f64)) -> f64 {
    if r.1 > r.0 {
        rng.gen_range(r.0..=r.1)
    } else {
        r.0
    }
}

fn rand_count(rng: &mut ChaCha8Rng, r: (usize, usize)) -> usize {
    if r.1 > r.0 {
        rng.gen_range(r.0..=r.1)
    } else {
        r.0
    }
}

/// Any unit vector perpendicular to `d`.
fn perpendicular(d: &V3) -> V3 {
    let a = if d.x.abs() < 0.8 { V3::x() } else { V3::y() };
    d.cross(&a).normalize()
}

/// A gently curved polyline from `a` to `b` (quadratic Bézier, `n` points).
fn curved(a: &V3, b: &V3, bend: &V3, n: usize) -> Vec<V3> {
    let c = (a + b) * 0.5 + bend;
    (0..n)
        .map(|i| {
            let t = i as f64 / (n - 1) as f64;
            a * (1.0 - t) * (1.0 - t) + c * 2.0 * t * (1.0 - t) + b * t * t
        })
        .collect()
}

fn tube(points: &[V3], radii: &[f64]) -> Vec<TaperedCapsule> {
    points
        .windows(2)
        .zip(radii.windows(2))
        .map(|(p, r)| TaperedCapsule {
            a: p[0],
            b: p[1],
            ra: r[0],
            rb: r[1],
        })
        .collect()
}

/// The pelvis an anatomy is drawn around.
struct Pelvis {
    center: V3,
    radii: V3,
    rotation: Rotation3<f64>,
    node: usize,
}

/// An infundibulum's end, where its minor calyces fan out: the branch node, its point,
/// the end direction, the radius, a direction across it and the fan's first angle.
struct Fan {
    node: usize,
    end: V3,
    end_dir: V3,
    radius: f64,
    across: V3,
    phi0: f64,
}

/// An anatomy while it is drawn: its centerline, its parts, and what a new calyx must keep
/// clear of.
struct Draft {
    b: Builder,
    parts: Vec<Part>,
    /// Cup centres and radii placed so far.
    cups: Vec<(V3, f64)>,
    /// The calyx tip nodes.
    tips: Vec<usize>,
    /// Each infundibulum's tube.
    inf_tubes: Vec<Vec<TaperedCapsule>>,
    blend_mm: f64,
}

impl Draft {
    /// The ureter, from the entrance (origin) up and lateral (+x) to the pelvis centre, and
    /// the pelvis: an ellipsoid whose long axis is tilted in the frontal (x-z) plane.
    fn ureter_and_pelvis(&mut self, params: &AnatomyParams, rng: &mut ChaCha8Rng) -> Pelvis {
        let lu = rand_in(rng, params.ureter_length_mm);
        let ru = rand_in(rng, params.ureter_radius_mm);
        let a = params.pelvis_semi_axis_mm;
        let semi = rand_in(rng, a);
        let radii = V3::new(
            semi * rng.gen_range(0.6..0.72),
            semi * rng.gen_range(0.5..0.6),
            semi,
        );
        let tilt = rng.gen_range(-0.25..0.25);
        let rotation = Rotation3::from_axis_angle(&V3::y_axis(), tilt);
        let ureter_dir = V3::new(0.35, rng.gen_range(-0.1..0.1), 1.0).normalize();
        let entrance = V3::zeros();
        let pelvis_center = entrance + ureter_dir * (lu + radii.z * 0.8);
        let bend = perpendicular(&ureter_dir) * rng.gen_range(-2.5..2.5);
        let upts = curved(&entrance, &pelvis_center, &bend, 8);
        let uradii: Vec<f64> = (0..upts.len())
            .map(|i| ru * (1.0 + 0.5 * (i as f64 / (upts.len() - 1) as f64).powi(3)))
            .collect();
        let n0 = self.b.node(NodeKind::UreterEntrance, &entrance, ru);
        let np = self.b.node(NodeKind::Pelvis, &pelvis_center, radii.x);
        self.b.segment(SegmentKind::Ureter, n0, np, &upts, &uradii);
        self.parts.push(Part::Tube {
            pieces: tube(&upts, &uradii),
        });
        self.parts.push(Part::Ellipsoid {
            center: pelvis_center,
            rotation,
            radii,
        });
        Pelvis {
            center: pelvis_center,
            radii,
            rotation,
            node: np,
        }
    }

    /// An infundibulum leaving the pelvis near `base` degrees of elevation, and the fan of
    /// its calyces.
    fn infundibulum(
        &mut self,
        params: &AnatomyParams,
        rng: &mut ChaCha8Rng,
        pelvis: &Pelvis,
        base: f64,
    ) -> Fan {
        let ang = (base + rng.gen_range(-10.0..10.0f64)).to_radians();
        let out = rng.gen_range(-0.3..0.3);
        let dir = pelvis.rotation * V3::new(ang.cos(), out, ang.sin()).normalize();
        // Distance from the pelvis centre to its wall along `dir`.
        let q = pelvis.rotation.inverse_transform_vector(&dir);
        let wall = 1.0 / q.component_div(&pelvis.radii).norm();
        let len = wall * 0.6 + rand_in(rng, params.infundibulum_length_mm);
        let ri = rand_in(rng, params.infundibulum_radius_mm);
        let end = pelvis.center + dir * len;
        let bend = perpendicular(&dir) * rng.gen_range(-1.5..1.5);
        let pts = curved(&pelvis.center, &end, &bend, 7);
        let rr: Vec<f64> = (0..pts.len())
            .map(|j| {
                let t = j as f64 / (pts.len() - 1) as f64;
                ri * (1.0 + 0.6 * (1.0 - t).powi(2))
            })
            .collect();
        let nb = self.b.node(NodeKind::Branch, &end, ri);
        self.b
            .segment(SegmentKind::Infundibulum, pelvis.node, nb, &pts, &rr);
        let pieces = tube(&pts, &rr);
        self.inf_tubes.push(pieces.clone());
        self.parts.push(Part::Tube { pieces });
        let end_dir = (pts[pts.len() - 1] - pts[pts.len() - 2]).normalize();
        Fan {
            node: nb,
            end,
            end_dir,
            radius: ri,
            across: perpendicular(&end_dir),
            phi0: rng.gen_range(0.0..std::f64::consts::TAU),
        }
    }

    /// Minor calyx `j` of `n` of infundibulum `i`, around the fan's end direction: up to 40
    /// tries until its cup is clear of the other cups, the pelvis and the earlier
    /// infundibula, so no two parts merge into an unplanned cavity (`None`: never).
    fn place_calyx(
        &mut self,
        params: &AnatomyParams,
        rng: &mut ChaCha8Rng,
        fan: &Fan,
        i: usize,
        (j, n): (usize, usize),
    ) -> Option<()> {
        let (end, end_dir) = (fan.end, fan.end_dir);
        for _try in 0..40 {
            let phi =
                fan.phi0 + std::f64::consts::TAU * j as f64 / n as f64 + rng.gen_range(-0.35..0.35);
            let theta = rng.gen_range(38.0..70.0f64).to_radians();
            let axis = Unit::new_normalize(
                Rotation3::from_axis_angle(&Unit::new_normalize(end_dir), phi) * fan.across,
            );
            let cdir = Rotation3::from_axis_angle(&axis, theta) * end_dir;
            let ln = rand_in(rng, params.neck_length_mm);
            let rn = rand_in(rng, params.neck_radius_mm).min(fan.radius * 0.95);
            let rc = rand_in(rng, params.cup_radius_mm);
            let cup_c = end + cdir * (ln + rc * 0.8);
            let clear = self
                .cups
                .iter()
                .all(|(c, r)| (c - cup_c).norm() > r + rc + 1.2)
                && self.parts[1].sdf(&cup_c, self.blend_mm) > rc + 1.5
                && self.inf_tubes[..i]
                    .iter()
                    .all(|t| t.iter().map(|c| c.sdf(&cup_c)).fold(f64::MAX, f64::min) > rc + 1.5);
            if !clear {
                continue;
            }
            let neck_end = end + cdir * ln;
            let pts = [end, neck_end, cup_c];
            let npts: Vec<V3> = (0..6)
                .map(|s| end + (cup_c - end) * (s as f64 / 5.0))
                .collect();
            let nrad: Vec<f64> = (0..6)
                .map(|s| {
                    let t = s as f64 / 5.0;
                    rn + (rc - rn) * t * t
                })
                .collect();
            let nt = self.b.node(NodeKind::CalyxTip, &cup_c, rc);
            self.b
                .segment(SegmentKind::Calyx, fan.node, nt, &npts, &nrad);
            self.tips.push(nt);
            self.cups.push((cup_c, rc));
            self.parts.push(Part::Calyx {
                neck: tube(&pts[..2], &[rn, rn]),
                cup_center: cup_c,
                cup_radius: rc,
                papilla_center: cup_c + cdir * (rc * 1.05),
                papilla_radius: rc * 0.55,
            });
            return Some(());
        }
        None
    }

    /// Calyces of different infundibula must not touch the other infundibula either
    /// (`None`: one does).
    fn calyces_clear_of_other_infundibula(&self) -> Option<()> {
        for seg in &self.b.segments {
            if seg.kind != SegmentKind::Calyx {
                continue;
            }
            let cup = V3::from(*seg.points_mm.last()?);
            let own_inf = self.b.segments.iter().position(|s| s.to == seg.from)?;
            let mut inf_i = 0;
            for (si, s) in self.b.segments.iter().enumerate() {
                if s.kind == SegmentKind::Infundibulum {
                    if si != own_inf {
                        let d = self.inf_tubes[inf_i]
                            .iter()
                            .map(|c| c.sdf(&cup))
                            .fold(f64::MAX, f64::min);
                        if d < 2.0 + seg.radii_mm.last()? {
                            return None;
                        }
                    }
                    inf_i += 1;
                }
            }
        }
        Some(())
    }
}

struct Builder {
    nodes: Vec<CenterlineNode>,
    segments: Vec<CenterlineSegment>,
}

impl Builder {
    fn node(&mut self, kind: NodeKind, p: &V3, r: f64) -> usize {
        let id = self.nodes.len();
        self.nodes.push(CenterlineNode {
            id,
            kind,
            position_mm: [p.x, p.y, p.z],
            radius_mm: r,
        });
        id
    }

    fn segment(&mut self, kind: SegmentKind, from: usize, to: usize, pts: &[V3], radii: &[f64]) {
        let points_mm: Vec<[f64; 3]> = pts.iter().map(|p| [p.x, p.y, p.z]).collect();
        let length_mm = polyline_length(&points_mm);
        self.segments.push(CenterlineSegment {
            id: self.segments.len(),
            kind,
            from,
            to,
            points_mm,
            radii_mm: radii.to_vec(),
            length_mm,
        });
    }
}

impl Anatomy {
    /// Draw an anatomy from `seed`. Deterministic; retries internally until calyces do not
    /// collide.
    pub fn generate(params: &AnatomyParams, seed: u64) -> Result<Anatomy> {
        for attempt in 0..64u64 {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x5851_F42D).wrapping_add(attempt));
            if let Some(a) = Self::try_generate(params, &mut rng) {
                return Ok(a);
            }
        }
        Err(Error::Internal(format!(
            "could not draw a collision-free kidney anatomy for seed {seed}"
        )))
    }

    fn try_generate(params: &AnatomyParams, rng: &mut ChaCha8Rng) -> Option<Anatomy> {
        let mut d = Draft {
            b: Builder {
                nodes: Vec::new(),
                segments: Vec::new(),
            },
            parts: Vec::new(),
            cups: Vec::new(),
            tips: Vec::new(),
            inf_tubes: Vec::new(),
            blend_mm: params.blend_mm,
        };
        let pelvis = d.ureter_and_pelvis(params, rng);

        // Infundibula fan out laterally: upper, (middle), lower pole.
        let n_inf = rand_count(rng, params.infundibula);
        let base_angles: Vec<f64> = if n_inf == 2 {
            vec![60.0, -40.0]
        } else {
            vec![70.0, 10.0, -50.0]
        };
        let n_cal = rand_count(rng, params.calyces).max(2 * n_inf);
        let mut per_inf = vec![n_cal / n_inf; n_inf];
        for c in per_inf.iter_mut().take(n_cal % n_inf) {
            *c += 1;
        }
        for (i, base) in base_angles.iter().enumerate() {
            let fan = d.infundibulum(params, rng, &pelvis, *base);
            for j in 0..per_inf[i] {
                d.place_calyx(params, rng, &fan, i, (j, per_inf[i]))?;
            }
        }
        d.calyces_clear_of_other_infundibula()?;
        let total_length_mm = d.b.segments.iter().map(|s| s.length_mm).sum();
        Some(Anatomy {
            parts: d.parts,
            blend_mm: d.blend_mm,
            centerline: Centerline {
                units: "mm".into(),
                frame: "ct".into(),
                nodes: d.b.nodes,
                segments: d.b.segments,
                calyx_tips: d.tips,
                total_length_mm,
            },
        })
    }

    /// Signed distance (mm, approximately Euclidean): negative inside the lumen.
    pub fn sdf(&self, p: &V3) -> f64 {
        let mut d = f64::MAX;
        for part in &self.parts {
            let di = part.sdf(p, self.blend_mm);
            d = if d == f64::MAX {
                di
            } else {
                smin(d, di, self.blend_mm)
            };
        }
        d
    }

    /// Bounding box of the lumen, grown by `margin` mm.
    pub fn bounds(&self, margin: f64) -> (V3, V3) {
        let mut lo = V3::repeat(f64::MAX);
        let mut hi = V3::repeat(f64::MIN);
        for p in &self.parts {
            let (a, b) = p.bounds();
            lo = lo.inf(&a);
            hi = hi.sup(&b);
        }
        (lo - V3::repeat(margin), hi + V3::repeat(margin))
    }

    pub fn calyx_count(&self) -> usize {
        self.centerline.calyx_tips.len()
    }
}

/// The SDF sampled on a regular grid. Trilinear lookups give a continuous distance; central
/// differences of it (one grid step apart) give a continuous shading normal. A coarse copy
/// (every other node, 1/8 of the memory, so it stays in cache) serves the long steps of sphere
/// tracing far from the wall.
pub struct SdfGrid {
    pub origin: [f32; 3],
    pub h: f32,
    inv_h: f32,
    pub n: [usize; 3],
    d: Vec<f32>,
    coarse: Option<Box<SdfGrid>>,
}

/// `len` zeros in memory the kernel is asked to back with 2 MiB pages (Linux; elsewhere plain
/// zeros). Sphere tracing reads the grids all over (a z-slice of the fine grid is ~0.2 MB), so
/// with 4 KiB pages most reads also miss the TLB; the values are the same either way.
fn huge_pages_zeroed(len: usize) -> Vec<f32> {
    let v = vec![0f32; len];
    #[cfg(target_os = "linux")]
    {
        const PAGE: usize = 4096;
        let start = v.as_ptr() as usize;
        let end = start + len * std::mem::size_of::<f32>();
        let (a, b) = (start.div_ceil(PAGE) * PAGE, end / PAGE * PAGE);
        if b > a {
            // SAFETY: advice only, on whole pages inside the vector's own allocation (not yet
            // touched: calloc'd pages of a large allocation are mapped on first write).
            unsafe { libc::madvise(a as *mut libc::c_void, b - a, libc::MADV_HUGEPAGE) };
        }
    }
    v
}

impl SdfGrid {
    pub fn build(anatomy: &Anatomy, h: f64) -> SdfGrid {
        let (lo, hi) = anatomy.bounds(2.0 + 2.0 * h);
        let n = [
            ((hi.x - lo.x) / h).ceil() as usize + 1,
            ((hi.y - lo.y) / h).ceil() as usize + 1,
            ((hi.z - lo.z) / h).ceil() as usize + 1,
        ];
        let plane = n[0] * n[1];
        let mut d = huge_pages_zeroed(plane * n[2]);
        d.par_chunks_mut(plane).enumerate().for_each(|(z, slab)| {
            for y in 0..n[1] {
                for x in 0..n[0] {
                    let p = lo + V3::new(x as f64, y as f64, z as f64) * h;
                    slab[y * n[0] + x] = anatomy.sdf(&p) as f32;
                }
            }
        });
        let mut grid = SdfGrid {
            origin: [lo.x as f32, lo.y as f32, lo.z as f32],
            h: h as f32,
            inv_h: (1.0 / h) as f32,
            n,
            d,
            coarse: None,
        };
        let cn = n.map(|k| k.div_ceil(2));
        let mut cd = huge_pages_zeroed(cn[0] * cn[1] * cn[2]);
        let mut i = 0;
        for z in 0..cn[2] {
            for y in 0..cn[1] {
                for x in 0..cn[0] {
                    let (fx, fy, fz) = (
                        (2 * x).min(n[0] - 1),
                        (2 * y).min(n[1] - 1),
                        (2 * z).min(n[2] - 1),
                    );
                    cd[i] = grid.d[(fz * n[1] + fy) * n[0] + fx];
                    i += 1;
                }
            }
        }
        grid.coarse = Some(Box::new(SdfGrid {
            origin: grid.origin,
            h: grid.h * 2.0,
            inv_h: grid.inv_h * 0.5,
            n: cn,
            d: cd,
            coarse: None,
        }));
        grid
    }

    /// The coarse grid (twice the spacing); the grid itself if it has none.
    pub fn coarse(&self) -> &SdfGrid {
        self.coarse.as_deref().unwrap_or(self)
    }

    /// Cell index and fractions of `p`; `None` outside the grid.
    #[inline]
    fn cell(&self, p: [f32; 3]) -> Option<(usize, [f32; 3])> {
        let mut idx = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let u = (p[a] - self.origin[a]) * self.inv_h;
            if !(u >= 0.0 && u < (self.n[a] - 1) as f32) {
                return None;
            }
            let i = u as usize;
            idx[a] = i;
            f[a] = u - i as f32;
        }
        Some(((idx[2] * self.n[1] + idx[1]) * self.n[0] + idx[0], f))
    }

    /// Trilinear SDF; outside the grid a positive distance (everything there is solid).
    #[inline(always)]
    pub fn sample(&self, p: [f32; 3]) -> f32 {
        let Some((i, f)) = self.cell(p) else {
            return self.h * 4.0;
        };
        let (nx, nxy) = (self.n[0], self.n[0] * self.n[1]);
        let d = &self.d[i..];
        if d.len() <= nxy + nx + 1 {
            return self.h * 4.0;
        }
        let c00 = d[0] + (d[1] - d[0]) * f[0];
        let c10 = d[nx] + (d[nx + 1] - d[nx]) * f[0];
        let c01 = d[nxy] + (d[nxy + 1] - d[nxy]) * f[0];
        let c11 = d[nxy + nx] + (d[nxy + nx + 1] - d[nxy + nx]) * f[0];
        let c0 = c00 + (c10 - c00) * f[1];
        let c1 = c01 + (c11 - c01) * f[1];
        c0 + (c1 - c0) * f[2]
    }

    /// Gradient from four samples at the corners of a tetrahedron one grid step across
    /// (not normalised).
    #[inline]
    pub fn gradient(&self, p: [f32; 3]) -> [f32; 3] {
        let e = self.h * 0.577;
        let at =
            |dx: f32, dy: f32, dz: f32| self.sample([p[0] + dx * e, p[1] + dy * e, p[2] + dz * e]);
        let a = at(1.0, -1.0, -1.0);
        let b = at(-1.0, -1.0, 1.0);
        let c = at(-1.0, 1.0, -1.0);
        let d = at(1.0, 1.0, 1.0);
        [a - b - c + d, -a - b + c + d, -a + b - c + d]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anatomy_is_seeded_and_plausible() {
        for seed in 0..6 {
            let a = Anatomy::generate(&AnatomyParams::full(), seed).unwrap();
            let b = Anatomy::generate(&AnatomyParams::full(), seed).unwrap();
            assert_eq!(
                serde_json::to_string(&a.centerline).unwrap(),
                serde_json::to_string(&b.centerline).unwrap()
            );
            let n = a.calyx_count();
            assert!((6..=10).contains(&n), "{n} calyces");
            for &t in &a.centerline.calyx_tips {
                assert!(a.sdf(&a.centerline.node_position(t)) < -1.0);
            }
            // Every centerline point is inside the lumen.
            for s in &a.centerline.segments {
                for p in &s.points_mm {
                    assert!(a.sdf(&V3::from(*p)) < -0.5, "seed {seed} segment {}", s.id);
                }
            }
        }
    }

    #[test]
    fn grid_matches_the_analytic_sdf() {
        let a = Anatomy::generate(&AnatomyParams::small(), 3).unwrap();
        let g = SdfGrid::build(&a, 0.5);
        let c = a.centerline.node_position(1);
        for i in 0..50 {
            let p = c + V3::new(
                (i as f64 * 0.37).sin(),
                (i as f64 * 0.91).cos(),
                0.1 * i as f64 - 2.5,
            ) * 3.0;
            let e = g.sample([p.x as f32, p.y as f32, p.z as f32]) as f64 - a.sdf(&p);
            assert!(e.abs() < 0.15, "{e}");
        }
    }
}
