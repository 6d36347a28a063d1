//! The study's figures (plotters), each written as PNG and SVG: box plots with every query as a
//! point per group and the U test's stars (the paper's Figs. 5–6), and per query the trajectory
//! over the CT mesh's silhouette in two projections, coloured by time, gaps visible (Fig. 4).
//!
//! Text in the PNGs is drawn with DejaVu Sans embedded in the binary (crate `dejavu`, through
//! plotters' `ab_glyph` backend): no system font is needed. The SVGs name `sans-serif` and
//! leave the font to the viewer.

use std::path::Path;
use std::sync::Once;

use nalgebra::Point3;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{group_label, Comparison, StudyMetric, StudyQuery, COMPARED};
use crate::error::{io_err, Error, Result};
use crate::geometry::mesh::TriMesh;
use crate::stats::{quantile_sorted, stars};
use crate::trajectory::Trajectory;

const FONT: &str = "sans-serif";

fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Both fonts are valid TTFs shipped by the crate; a failure would only lose text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

/// Draw light text labels `(x, y, text)` (top-left corners, pixels) onto an RGB buffer.
pub fn draw_labels(
    rgb: &mut [u8],
    (w, h): (u32, u32),
    labels: &[(i32, i32, String)],
    size_px: f64,
) -> Result<()> {
    register_fonts();
    let err = |e: String| Error::Internal(format!("labels: {e}"));
    let root = BitMapBackend::with_buffer(rgb, (w, h)).into_drawing_area();
    let style = TextStyle::from((FONT, size_px).into_font()).color(&RGBColor(230, 230, 230));
    for (x, y, text) in labels {
        root.draw_text(text, &style, (*x, *y))
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// Something drawn the same way on any plotters backend.
trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static;
}

/// Write `dir/stem.png` and `dir/stem.svg`.
fn write_figure(dir: &Path, stem: &str, fig: &impl Figure) -> Result<()> {
    register_fonts();
    let (w, h) = fig.size();
    let err = |what: &str, e: String| Error::write(dir.join(format!("{stem}.{what}")))(e);
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        fig.draw(&root).map_err(|e| err("png", e))?;
        root.present().map_err(|e| err("png", e.to_string()))?;
    }
    let img =
        image::RgbImage::from_raw(w, h, rgb).ok_or_else(|| err("png", "buffer size".into()))?;
    let png = dir.join(format!("{stem}.png"));
    img.save_with_format(&png, image::ImageFormat::Png)
        .map_err(Error::write(&png))?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
        fig.draw(&root).map_err(|e| err("svg", e))?;
        root.present().map_err(|e| err("svg", e.to_string()))?;
    }
    let path = dir.join(format!("{stem}.svg"));
    std::fs::write(&path, svg).map_err(io_err(&path))
}

fn group_color(group: &str) -> RGBColor {
    match group {
        "expert" => RGBColor(31, 119, 180),
        "high_pgy" => RGBColor(44, 160, 44),
        "low_pgy" => RGBColor(214, 39, 40),
        _ => RGBColor(127, 127, 127),
    }
}

fn font(size: u32) -> TextStyle<'static> {
    (FONT, size).into_font().color(&BLACK)
}

// ---------------------------------------------------------------------------------------------
// Box plots

/// One group's box.
#[derive(Debug, Clone)]
pub struct BoxGroup {
    pub group: String,
    pub values: Vec<f64>,
}

/// What one box plot shows.
#[derive(Debug, Clone)]
pub struct BoxPlotData {
    pub metric: StudyMetric,
    pub groups: Vec<BoxGroup>,
    /// p of the U test between the compared groups, if there is one.
    pub p_value: Option<f64>,
}

impl BoxPlotData {
    pub fn new(queries: &[StudyQuery], comparisons: &[Comparison], metric: StudyMetric) -> Self {
        let groups = super::groups_of(queries)
            .into_iter()
            .map(|g| BoxGroup {
                values: super::group_values(queries, &g, metric).0,
                group: g,
            })
            .collect();
        let p_value = comparisons
            .iter()
            .find(|c| c.metric == metric.key())
            .and_then(|c| c.test.as_ref())
            .map(|t| t.p_value);
        BoxPlotData {
            metric,
            groups,
            p_value,
        }
    }
}

/// Box from Q1 to Q3, median, whiskers to the most extreme values within 1.5 IQR.
struct BoxStats {
    q1: f64,
    median: f64,
    q3: f64,
    lo: f64,
    hi: f64,
}

fn box_stats(values: &[f64]) -> Option<BoxStats> {
    if values.is_empty() {
        return None;
    }
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    let (q1, median, q3) = (
        quantile_sorted(&s, 0.25),
        quantile_sorted(&s, 0.5),
        quantile_sorted(&s, 0.75),
    );
    let iqr = q3 - q1;
    let lo = s
        .iter()
        .copied()
        .find(|v| *v >= q1 - 1.5 * iqr)
        .unwrap_or(q1);
    let hi = s
        .iter()
        .rev()
        .copied()
        .find(|v| *v <= q3 + 1.5 * iqr)
        .unwrap_or(q3);
    Some(BoxStats {
        q1,
        median,
        q3,
        lo,
        hi,
    })
}

/// Deterministic horizontal jitter in [−0.15, 0.15] for the i-th point.
fn jitter(i: usize) -> f64 {
    // The golden ratio spreads consecutive points evenly; the first point sits on the centre.
    let golden = 0.618_033_988_749_895;
    ((i as f64 * golden + 0.5).fract() - 0.5) * 0.3
}

impl Figure for BoxPlotData {
    fn size(&self) -> (u32, u32) {
        (560, 480)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
        root.fill(&WHITE).map_err(e)?;
        let all: Vec<f64> = self.groups.iter().flat_map(|g| g.values.clone()).collect();
        let (mut lo, mut hi) = all
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(*v), b.max(*v))
            });
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        if hi - lo < 1e-9 * hi.abs().max(1.0) {
            let d = 0.1 * hi.abs().max(1.0);
            (lo, hi) = (lo - d, hi + d);
        }
        let span = hi - lo;
        let (y0, y1) = (lo - 0.08 * span, hi + 0.25 * span);
        let k = self.groups.len().max(1);
        let labels: Vec<String> = self
            .groups
            .iter()
            .map(|g| format!("{} (n = {})", group_label(&g.group), g.values.len()))
            .collect();
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{} — {}", self.metric.description(), self.metric.label()),
                font(20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.5..(k as f64 - 0.5), y0..y1)
            .map_err(e)?;
        let fmt_x = |x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
                labels[i as usize].clone()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(k.max(2))
            .x_label_formatter(&fmt_x)
            .y_desc(self.metric.label())
            .light_line_style(RGBColor(245, 245, 245))
            .label_style(font(14))
            .axis_desc_style(font(15))
            .draw()
            .map_err(e)?;
        for (i, g) in self.groups.iter().enumerate() {
            let x = i as f64;
            let color = group_color(&g.group);
            if let Some(b) = box_stats(&g.values) {
                let w = 0.3;
                chart
                    .draw_series([
                        Rectangle::new([(x - w, b.q1), (x + w, b.q3)], color.mix(0.18).filled()),
                        Rectangle::new([(x - w, b.q1), (x + w, b.q3)], color.stroke_width(2)),
                    ])
                    .map_err(e)?;
                chart
                    .draw_series([
                        PathElement::new(
                            vec![(x - w, b.median), (x + w, b.median)],
                            color.stroke_width(3),
                        ),
                        PathElement::new(vec![(x, b.q3), (x, b.hi)], color.stroke_width(2)),
                        PathElement::new(vec![(x, b.q1), (x, b.lo)], color.stroke_width(2)),
                        PathElement::new(
                            vec![(x - w / 2.0, b.hi), (x + w / 2.0, b.hi)],
                            color.stroke_width(2),
                        ),
                        PathElement::new(
                            vec![(x - w / 2.0, b.lo), (x + w / 2.0, b.lo)],
                            color.stroke_width(2),
                        ),
                    ])
                    .map_err(e)?;
            } else {
                chart
                    .draw_series([Text::new(
                        "no values",
                        (x, (y0 + y1) / 2.0),
                        font(14).pos(Pos::new(HPos::Center, VPos::Center)),
                    )])
                    .map_err(e)?;
            }
            chart
                .draw_series(
                    g.values.iter().enumerate().map(|(j, v)| {
                        Circle::new((x + jitter(j), *v), 5, color.mix(0.85).filled())
                    }),
                )
                .map_err(e)?;
            chart
                .draw_series(
                    g.values
                        .iter()
                        .enumerate()
                        .map(|(j, v)| Circle::new((x + jitter(j), *v), 5, BLACK.stroke_width(1))),
                )
                .map_err(e)?;
        }
        // Stars between the two compared groups.
        let pos = |g: &str| self.groups.iter().position(|b| b.group == g);
        if let (Some(p), Some(a), Some(b)) = (self.p_value, pos(COMPARED.0), pos(COMPARED.1)) {
            let (a, b) = (a.min(b) as f64, a.max(b) as f64);
            let y = hi + 0.08 * span;
            let tick = 0.03 * span;
            chart
                .draw_series([PathElement::new(
                    vec![(a, y - tick), (a, y), (b, y), (b, y - tick)],
                    BLACK.stroke_width(2),
                )])
                .map_err(e)?;
            chart
                .draw_series([Text::new(
                    format!("{}  (p = {})", stars(p), format_p(p)),
                    ((a + b) / 2.0, y + 0.02 * span),
                    font(16).pos(Pos::new(HPos::Center, VPos::Bottom)),
                )])
                .map_err(e)?;
        }
        Ok(())
    }
}

/// p with 3 significant digits, in scientific notation below 0.001.
pub fn format_p(p: f64) -> String {
    if p < 0.001 {
        format!("{p:.2e}")
    } else {
        format!("{p:.3}")
    }
}

/// `dir/stem.png` and `.svg` of one box plot.
pub fn write_box_plot(dir: &Path, stem: &str, data: &BoxPlotData) -> Result<()> {
    write_figure(dir, stem, data)
}

// ---------------------------------------------------------------------------------------------
// Trajectory over the CT silhouette

/// The mesh projected onto one plane, rasterized: occupied cells of a regular grid.
#[derive(Debug, Clone)]
pub struct Silhouette {
    /// Which CT axes are the plot's horizontal and vertical axes (0 = x, 1 = y, 2 = z).
    pub axes: (usize, usize),
    origin: (f64, f64),
    cell_mm: f64,
    nu: usize,
    nv: usize,
    occupied: Vec<bool>,
}

/// The two projections of a CT mesh: x–z (coronal for RAS/LPS) and y–z (sagittal).
#[derive(Debug, Clone)]
pub struct Silhouettes {
    pub views: [Silhouette; 2],
}

/// Grid cells along the longer side of a silhouette.
const SILHOUETTE_CELLS: f64 = 240.0;

impl Silhouettes {
    pub fn of_mesh(path: &Path) -> Result<Silhouettes> {
        let mesh = TriMesh::read(path)?;
        Ok(Silhouettes {
            views: [Silhouette::of(&mesh, (0, 2)), Silhouette::of(&mesh, (1, 2))],
        })
    }
}

impl Silhouette {
    fn of(mesh: &TriMesh, axes: (usize, usize)) -> Silhouette {
        let (lo, hi) = mesh.bounds();
        let (u0, u1, v0, v1) = (lo[axes.0], hi[axes.0], lo[axes.1], hi[axes.1]);
        let cell = ((u1 - u0).max(v1 - v0) / SILHOUETTE_CELLS).max(1e-6);
        let nu = ((u1 - u0) / cell).ceil() as usize + 1;
        let nv = ((v1 - v0) / cell).ceil() as usize + 1;
        let mut occupied = vec![false; nu * nv];
        let proj = |p: &Point3<f64>| ((p[axes.0] - u0) / cell, (p[axes.1] - v0) / cell);
        for t in 0..mesh.triangles().len() {
            let [a, b, c] = mesh.triangle(t).map(|p| proj(&p));
            let area = (b.0 - a.0) * (c.1 - a.1) - (c.0 - a.0) * (b.1 - a.1);
            let (iu0, iu1) = (
                a.0.min(b.0).min(c.0).floor().max(0.0) as usize,
                (a.0.max(b.0).max(c.0).ceil() as usize).min(nu - 1),
            );
            let (iv0, iv1) = (
                a.1.min(b.1).min(c.1).floor().max(0.0) as usize,
                (a.1.max(b.1).max(c.1).ceil() as usize).min(nv - 1),
            );
            for iv in iv0..=iv1 {
                for iu in iu0..=iu1 {
                    // Cell centre inside the projected triangle (either winding); triangles seen
                    // edge-on mark the cells their vertices fall in.
                    let p = (iu as f64 + 0.5, iv as f64 + 0.5);
                    let inside = if area.abs() < 1e-12 {
                        [a, b, c]
                            .iter()
                            .any(|q| q.0.floor() as usize == iu && q.1.floor() as usize == iv)
                    } else {
                        let edge = |s: (f64, f64), e: (f64, f64)| {
                            ((e.0 - s.0) * (p.1 - s.1) - (p.0 - s.0) * (e.1 - s.1)) * area.signum()
                        };
                        edge(a, b) >= 0.0 && edge(b, c) >= 0.0 && edge(c, a) >= 0.0
                    };
                    if inside {
                        occupied[iv * nu + iu] = true;
                    }
                }
            }
        }
        Silhouette {
            axes,
            origin: (u0, v0),
            cell_mm: cell,
            nu,
            nv,
            occupied,
        }
    }

    fn at(&self, iu: isize, iv: isize) -> bool {
        iu >= 0
            && iv >= 0
            && (iu as usize) < self.nu
            && (iv as usize) < self.nv
            && self.occupied[iv as usize * self.nu + iu as usize]
    }

    /// Horizontal runs of occupied cells as rectangles (mm).
    fn runs(&self) -> Vec<[(f64, f64); 2]> {
        self.runs_where(&self.occupied)
    }

    /// Which occupied cells most of the seen points project into (`points`: position, seen).
    fn seen_cells(&self, points: &[(Point3<f64>, bool)]) -> Vec<bool> {
        let mut counts = vec![(0u32, 0u32); self.nu * self.nv];
        for (p, seen) in points {
            let iu = ((p[self.axes.0] - self.origin.0) / self.cell_mm).floor();
            let iv = ((p[self.axes.1] - self.origin.1) / self.cell_mm).floor();
            if iu < 0.0 || iv < 0.0 || iu as usize >= self.nu || iv as usize >= self.nv {
                continue;
            }
            let c = &mut counts[iv as usize * self.nu + iu as usize];
            c.1 += 1;
            if *seen {
                c.0 += 1;
            }
        }
        counts
            .iter()
            .zip(&self.occupied)
            .map(|(c, o)| *o && c.1 > 0 && 2 * c.0 >= c.1)
            .collect()
    }

    /// Horizontal runs of the cells `mask` marks, as rectangles (mm).
    fn runs_where(&self, mask: &[bool]) -> Vec<[(f64, f64); 2]> {
        let mut out = Vec::new();
        let (u0, v0, h) = (self.origin.0, self.origin.1, self.cell_mm);
        for iv in 0..self.nv {
            let mut iu = 0;
            while iu < self.nu {
                if !mask[iv * self.nu + iu] {
                    iu += 1;
                    continue;
                }
                let start = iu;
                while iu < self.nu && mask[iv * self.nu + iu] {
                    iu += 1;
                }
                out.push([
                    (u0 + start as f64 * h, v0 + iv as f64 * h),
                    (u0 + iu as f64 * h, v0 + (iv + 1) as f64 * h),
                ]);
            }
        }
        out
    }

    /// Cell edges between occupied and empty cells (the outline), merged along rows/columns.
    fn outline(&self) -> Vec<[(f64, f64); 2]> {
        let (u0, v0, h) = (self.origin.0, self.origin.1, self.cell_mm);
        let mut out = Vec::new();
        // Horizontal edges: below row iv (between iv − 1 and iv).
        for iv in 0..=self.nv as isize {
            let mut run: Option<isize> = None;
            for iu in 0..=self.nu as isize {
                let edge = iu < self.nu as isize && self.at(iu, iv) != self.at(iu, iv - 1);
                match (edge, run) {
                    (true, None) => run = Some(iu),
                    (false, Some(s)) => {
                        let y = v0 + iv as f64 * h;
                        out.push([(u0 + s as f64 * h, y), (u0 + iu as f64 * h, y)]);
                        run = None;
                    }
                    _ => {}
                }
            }
        }
        for iu in 0..=self.nu as isize {
            let mut run: Option<isize> = None;
            for iv in 0..=self.nv as isize {
                let edge = iv < self.nv as isize && self.at(iu, iv) != self.at(iu - 1, iv);
                match (edge, run) {
                    (true, None) => run = Some(iv),
                    (false, Some(s)) => {
                        let x = u0 + iu as f64 * h;
                        out.push([(x, v0 + s as f64 * h), (x, v0 + iv as f64 * h)]);
                        run = None;
                    }
                    _ => {}
                }
            }
        }
        out
    }

    fn bounds(&self) -> (f64, f64, f64, f64) {
        (
            self.origin.0,
            self.origin.0 + self.nu as f64 * self.cell_mm,
            self.origin.1,
            self.origin.1 + self.nv as f64 * self.cell_mm,
        )
    }
}

/// Viridis, linearly interpolated between five of its colours; `s` in [0, 1].
fn viridis(s: f64) -> RGBColor {
    const C: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let s = s.clamp(0.0, 1.0) * 4.0;
    let i = (s.floor() as usize).min(3);
    let f = s - i as f64;
    let mix = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
    RGBColor(
        mix(C[i].0, C[i + 1].0),
        mix(C[i].1, C[i + 1].1),
        mix(C[i].2, C[i + 1].2),
    )
}

/// The camera centres of a trajectory, split at frames that were not localized.
struct TrajectoryPoints {
    /// Runs of consecutive localized frames: (t_s, centre).
    runs: Vec<Vec<(f64, Point3<f64>)>>,
    t0: f64,
    t1: f64,
}

impl TrajectoryPoints {
    fn of(trajectory: &Trajectory) -> TrajectoryPoints {
        let mut runs: Vec<Vec<(f64, Point3<f64>)>> = Vec::new();
        let mut open = false;
        for f in &trajectory.frames {
            match f.localization.and_then(|l| l.camera_to_ct) {
                Some(p) => {
                    if !open {
                        runs.push(Vec::new());
                        open = true;
                    }
                    if let Some(r) = runs.last_mut() {
                        r.push((f.t_s, p.center()));
                    }
                }
                None => open = false,
            }
        }
        let t0 = trajectory.frames.first().map_or(0.0, |f| f.t_s);
        let t1 = trajectory.frames.last().map_or(1.0, |f| f.t_s);
        TrajectoryPoints { runs, t0, t1 }
    }

    fn color(&self, t: f64) -> RGBColor {
        viridis((t - self.t0) / (self.t1 - self.t0).max(1e-9))
    }
}

struct TrajectoryFigure<'a> {
    title: &'a str,
    points: TrajectoryPoints,
    silhouettes: Option<&'a Silhouettes>,
    calyces: &'a [CalyxMark],
    /// Mesh vertices and whether the scope saw them (`seen.ply`), to shade the silhouette.
    seen: Option<&'a [(Point3<f64>, bool)]>,
}

const SEEN_COLOR: RGBColor = RGBColor(160, 214, 168);

/// A calyx drawn on the trajectory figure: its cup centre, id and status.
#[derive(Debug, Clone)]
pub struct CalyxMark {
    pub id: String,
    pub tip_mm: [f64; 3],
    pub status: crate::anatomy::CalyxStatus,
}

fn status_color(s: crate::anatomy::CalyxStatus) -> RGBColor {
    match s {
        crate::anatomy::CalyxStatus::Visited => RGBColor(30, 140, 60),
        crate::anatomy::CalyxStatus::Missed => RGBColor(210, 30, 30),
        crate::anatomy::CalyxStatus::Unknown => RGBColor(230, 150, 0),
    }
}

const TRAJ_W: u32 = 1280;
const TRAJ_H: u32 = 640;
const COLORBAR_W: u32 = 150;

/// A projection's chart: millimetres on both axes.
type ViewChart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A drawing error as text.
fn drawing_error<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> String {
    e.to_string()
}

impl TrajectoryFigure<'_> {
    /// One projection (`axes`: the CT axes drawn as u and v): the silhouette, the gaps, the
    /// runs coloured by time, the calyces, start and end.
    fn draw_view<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        axes: (usize, usize),
        silhouette: Option<&Silhouette>,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        let names = ["x", "y", "z"];
        let (label_u, label_v, margin) = (45u32, 60u32, 15u32);
        let ((cu, cv), (hu, hv)) = self.view_window(
            area.dim_in_pixel(),
            axes,
            silhouette,
            (label_u, label_v, margin),
        );
        let title = format!(
            "{}–{} projection{}",
            names[axes.0],
            names[axes.1],
            match axes {
                (0, 2) => " (coronal for RAS/LPS)",
                (1, 2) => " (sagittal for RAS/LPS)",
                _ => "",
            }
        );
        let mut chart = ChartBuilder::on(area)
            .caption(title, font(16))
            .margin(margin)
            .x_label_area_size(label_u)
            .y_label_area_size(label_v)
            .build_cartesian_2d((cu - hu)..(cu + hu), (cv - hv)..(cv + hv))
            .map_err(drawing_error)?;
        chart
            .configure_mesh()
            .x_desc(format!("{} (mm, CT)", names[axes.0]))
            .y_desc(format!("{} (mm, CT)", names[axes.1]))
            .label_style(font(13))
            .axis_desc_style(font(14))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()
            .map_err(drawing_error)?;
        if let Some(sil) = silhouette {
            self.draw_silhouette(&mut chart, sil)?;
        }
        let uv = |p: &Point3<f64>| (p[axes.0], p[axes.1]);
        self.draw_gaps(&mut chart, &uv, 0.012 * (2.0 * hu).max(2.0 * hv))?;
        self.draw_runs(&mut chart, &uv)?;
        self.draw_marks(&mut chart, &uv, (hu, hv))
    }

    /// The centre and half sizes (mm) of the window: silhouette and trajectory with a 4%
    /// margin, the narrower range widened to the plot area's aspect (equal scale on both axes).
    fn view_window(
        &self,
        (w, h): (u32, u32),
        axes: (usize, usize),
        silhouette: Option<&Silhouette>,
        (label_u, label_v, margin): (u32, u32, u32),
    ) -> ((f64, f64), (f64, f64)) {
        let (mut u0, mut u1, mut v0, mut v1) = silhouette.map_or(
            (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ),
            |s| s.bounds(),
        );
        for (_, p) in self.points.runs.iter().flatten() {
            (u0, u1) = (u0.min(p[axes.0]), u1.max(p[axes.0]));
            (v0, v1) = (v0.min(p[axes.1]), v1.max(p[axes.1]));
        }
        if !u0.is_finite() {
            (u0, u1, v0, v1) = (0.0, 1.0, 0.0, 1.0);
        }
        let pw = (w.saturating_sub(label_v + 2 * margin)).max(10) as f64;
        let ph = (h.saturating_sub(label_u + 2 * margin + 30)).max(10) as f64;
        let pad = 0.04 * (u1 - u0).max(v1 - v0).max(1e-6);
        let (du, dv) = (u1 - u0 + 2.0 * pad, v1 - v0 + 2.0 * pad);
        let s = (du / pw).max(dv / ph);
        (
            ((u0 + u1) / 2.0, (v0 + v1) / 2.0),
            (s * pw / 2.0, s * ph / 2.0),
        )
    }

    /// The CT silhouette, shaded where the scope saw the wall, and its outline.
    fn draw_silhouette<DB: DrawingBackend>(
        &self,
        chart: &mut ViewChart<'_, DB>,
        sil: &Silhouette,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        chart
            .draw_series(
                sil.runs()
                    .into_iter()
                    .map(|r| Rectangle::new(r, RGBColor(214, 218, 226).filled())),
            )
            .map_err(drawing_error)?;
        if let Some(points) = self.seen {
            let mask = sil.seen_cells(points);
            chart
                .draw_series(
                    sil.runs_where(&mask)
                        .into_iter()
                        .map(|r| Rectangle::new(r, SEEN_COLOR.filled())),
                )
                .map_err(drawing_error)?;
        }
        chart
            .draw_series(
                sil.outline().into_iter().map(|seg| {
                    PathElement::new(seg.to_vec(), RGBColor(140, 146, 160).stroke_width(1))
                }),
            )
            .map_err(drawing_error)?;
        Ok(())
    }

    /// Gaps: dashed grey chords (dashes `dash` mm long) from the end of one run to the start
    /// of the next.
    fn draw_gaps<DB: DrawingBackend>(
        &self,
        chart: &mut ViewChart<'_, DB>,
        uv: &dyn Fn(&Point3<f64>) -> (f64, f64),
        dash: f64,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        for w in self.points.runs.windows(2) {
            let (Some(a), Some(b)) = (w[0].last(), w[1].first()) else {
                continue;
            };
            let (pa, pb) = (uv(&a.1), uv(&b.1));
            let len = ((pb.0 - pa.0).powi(2) + (pb.1 - pa.1).powi(2)).sqrt();
            let n = ((len / dash).ceil() as usize).max(1);
            let at = |k: usize| {
                let f = (k as f64 / n as f64).min(1.0);
                (pa.0 + (pb.0 - pa.0) * f, pa.1 + (pb.1 - pa.1) * f)
            };
            chart
                .draw_series((0..n).step_by(2).map(|k| {
                    PathElement::new(vec![at(k), at(k + 1)], RGBColor(90, 90, 90).stroke_width(2))
                }))
                .map_err(drawing_error)?;
            chart
                .draw_series(
                    [pa, pb].map(|p| Circle::new(p, 3, RGBColor(90, 90, 90).stroke_width(1))),
                )
                .map_err(drawing_error)?;
        }
        Ok(())
    }

    /// The localized runs, coloured by time (a run of one frame as a dot).
    fn draw_runs<DB: DrawingBackend>(
        &self,
        chart: &mut ViewChart<'_, DB>,
        uv: &dyn Fn(&Point3<f64>) -> (f64, f64),
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        for run in &self.points.runs {
            chart
                .draw_series(run.windows(2).map(|w| {
                    let c = self.points.color((w[0].0 + w[1].0) / 2.0);
                    PathElement::new(vec![uv(&w[0].1), uv(&w[1].1)], c.stroke_width(3))
                }))
                .map_err(drawing_error)?;
            if run.len() == 1 {
                chart
                    .draw_series([Circle::new(
                        uv(&run[0].1),
                        3,
                        self.points.color(run[0].0).filled(),
                    )])
                    .map_err(drawing_error)?;
            }
        }
        Ok(())
    }

    /// The calyces (ring and id in their status's colour), the start (white disc) and the
    /// end (black square); `(hu, hv)` the window's half sizes.
    fn draw_marks<DB: DrawingBackend>(
        &self,
        chart: &mut ViewChart<'_, DB>,
        uv: &dyn Fn(&Point3<f64>) -> (f64, f64),
        (hu, hv): (f64, f64),
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        for c in self.calyces {
            let p = uv(&Point3::from(c.tip_mm));
            let col = status_color(c.status);
            chart
                .draw_series([Circle::new(p, 6, col.stroke_width(2))])
                .map_err(drawing_error)?;
            chart
                .draw_series([Text::new(
                    c.id.clone(),
                    (p.0 + 0.02 * hu, p.1 + 0.02 * hv),
                    font(13).color(&col),
                )])
                .map_err(drawing_error)?;
        }
        if let Some(first) = self.points.runs.first().and_then(|r| r.first()) {
            chart
                .draw_series([
                    Circle::new(uv(&first.1), 7, WHITE.filled()),
                    Circle::new(uv(&first.1), 7, BLACK.stroke_width(2)),
                ])
                .map_err(drawing_error)?;
        }
        if let Some(last) = self.points.runs.last().and_then(|r| r.last()) {
            let (x, y) = uv(&last.1);
            let d = 0.012 * (2.0 * hu);
            chart
                .draw_series([Rectangle::new(
                    [(x - d, y - d), (x + d, y + d)],
                    BLACK.filled(),
                )])
                .map_err(drawing_error)?;
        }
        Ok(())
    }

    fn draw_colorbar<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
        let (_, h) = area.dim_in_pixel();
        let (top, bottom) = (60i32, h as i32 - 250);
        let steps = 64;
        let x0 = 20i32;
        for k in 0..steps {
            let f0 = k as f64 / steps as f64;
            let y_hi = bottom - ((bottom - top) as f64 * f0) as i32;
            let y_lo = bottom - ((bottom - top) as f64 * (f0 + 1.0 / steps as f64)) as i32;
            area.draw(&Rectangle::new(
                [(x0, y_lo), (x0 + 24, y_hi + 1)],
                viridis(f0 + 0.5 / steps as f64).filled(),
            ))
            .map_err(e)?;
        }
        area.draw(&Rectangle::new(
            [(x0, top), (x0 + 24, bottom)],
            BLACK.stroke_width(1),
        ))
        .map_err(e)?;
        let label = |t: f64, y: i32| {
            Text::new(
                format!("{t:.1} s"),
                (x0 + 30, y),
                font(13).pos(Pos::new(HPos::Left, VPos::Center)),
            )
        };
        area.draw(&label(self.points.t1, top)).map_err(e)?;
        area.draw(&label(
            (self.points.t0 + self.points.t1) / 2.0,
            (top + bottom) / 2,
        ))
        .map_err(e)?;
        area.draw(&label(self.points.t0, bottom)).map_err(e)?;
        area.draw(&Text::new("time", (x0, top - 22), font(14)))
            .map_err(e)?;
        // Legend.
        let y = bottom + 30;
        area.draw(&Circle::new((x0 + 6, y), 6, BLACK.stroke_width(2)))
            .map_err(e)?;
        area.draw(&Text::new("start", (x0 + 20, y - 7), font(13)))
            .map_err(e)?;
        area.draw(&Rectangle::new(
            [(x0, y + 20), (x0 + 12, y + 32)],
            BLACK.filled(),
        ))
        .map_err(e)?;
        area.draw(&Text::new("end", (x0 + 20, y + 19), font(13)))
            .map_err(e)?;
        for k in 0..3 {
            let xs = x0 + k * 8;
            area.draw(&PathElement::new(
                vec![(xs, y + 52), (xs + 4, y + 52)],
                RGBColor(90, 90, 90).stroke_width(2),
            ))
            .map_err(e)?;
        }
        area.draw(&Text::new("not", (x0 + 28, y + 44), font(13)))
            .map_err(e)?;
        area.draw(&Text::new("localized", (x0 + 28, y + 60), font(13)))
            .map_err(e)?;
        area.draw(&Rectangle::new(
            [(x0, y + 84), (x0 + 16, y + 96)],
            RGBColor(214, 218, 226).filled(),
        ))
        .map_err(e)?;
        area.draw(&Text::new("CT mesh", (x0 + 22, y + 83), font(13)))
            .map_err(e)?;
        let mut y = y;
        if self.seen.is_some() {
            area.draw(&Rectangle::new(
                [(x0, y + 106), (x0 + 16, y + 118)],
                SEEN_COLOR.filled(),
            ))
            .map_err(e)?;
            area.draw(&Text::new("wall seen", (x0 + 22, y + 105), font(13)))
                .map_err(e)?;
            y += 22;
        }
        if !self.calyces.is_empty() {
            for (k, (name, st)) in [
                ("calyx visited", crate::anatomy::CalyxStatus::Visited),
                ("calyx missed", crate::anatomy::CalyxStatus::Missed),
                ("calyx unknown", crate::anatomy::CalyxStatus::Unknown),
            ]
            .into_iter()
            .enumerate()
            {
                let yy = y + 114 + 20 * k as i32;
                area.draw(&Circle::new(
                    (x0 + 8, yy - 4),
                    7,
                    status_color(st).stroke_width(3),
                ))
                .map_err(e)?;
                area.draw(&Text::new(name, (x0 + 22, yy - 10), font(13)))
                    .map_err(e)?;
            }
        }
        Ok(())
    }
}

impl Figure for TrajectoryFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (TRAJ_W, TRAJ_H)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String>
    where
        DB::ErrorType: 'static,
    {
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
        root.fill(&WHITE).map_err(e)?;
        let body = root.titled(self.title, font(20)).map_err(e)?;
        let (views, bar) = body.split_horizontally(TRAJ_W - COLORBAR_W);
        let panels = views.split_evenly((1, 2));
        for (k, axes) in [(0usize, 2usize), (1, 2)].into_iter().enumerate() {
            let sil = self.silhouettes.map(|s| &s.views[k]);
            self.draw_view(&panels[k], axes, sil)?;
        }
        self.draw_colorbar(&bar)
    }
}

/// `dir/stem.png` and `.svg`: the trajectory over the CT silhouettes (if the mesh could be
/// read).
pub fn write_trajectory_plot(
    dir: &Path,
    stem: &str,
    title: &str,
    trajectory: &Trajectory,
    silhouettes: Option<&Silhouettes>,
    calyces: &[CalyxMark],
    seen: Option<&[(Point3<f64>, bool)]>,
) -> Result<()> {
    let fig = TrajectoryFigure {
        title,
        points: TrajectoryPoints::of(trajectory),
        silhouettes,
        calyces,
        seen,
    };
    write_figure(dir, stem, &fig)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_statistics_and_whiskers() {
        let b = box_stats(&[1.0, 2.0, 3.0, 4.0, 100.0]).unwrap();
        assert_eq!((b.q1, b.median, b.q3), (2.0, 3.0, 4.0));
        // 100 is beyond Q3 + 1.5 IQR = 7: the whisker stops at 4.
        assert_eq!((b.lo, b.hi), (1.0, 4.0));
        assert!(box_stats(&[]).is_none());
        assert!((0..100).all(|i| jitter(i).abs() <= 0.15));
    }

    #[test]
    fn viridis_ends() {
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(253, 231, 37));
        assert_eq!(viridis(2.0), RGBColor(253, 231, 37));
    }

    #[test]
    fn text_renders_without_system_fonts() {
        // The embedded font draws glyphs into a bitmap (dark pixels appear).
        register_fonts();
        let (w, h) = (200u32, 60u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            root.draw(&Text::new("LDLJ_t 0.05", (5, 10), font(24)))
                .unwrap();
            root.present().unwrap();
        }
        let dark = buf.chunks(3).filter(|p| p[0] < 128).count();
        assert!(dark > 100, "{dark} dark pixels");
    }
}
