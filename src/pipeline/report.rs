//! The phantom's `report.html` (written by `raul metrics`, so by every `raul run`): one
//! self-contained page with the queries' metrics and the interactive 3-D view of the CT with
//! each trajectory (`view3d`). A study's `report.html` holds the same view per phantom.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::config::{AnatomicalFrame, PhantomConfig};
use crate::error::Result;
use crate::pipeline::metrics::QueryMetrics;
use crate::study::report::esc;
use crate::trajectory::Trajectory;
use crate::view3d::{ViewCalyx, ViewQuery};
use crate::workspace::Workspace;

/// `report.html` of the workspace.
pub fn report_html(ws: &Workspace) -> PathBuf {
    ws.root().join("report.html")
}

/// The 3-D view's data of one query: its trajectory's CT positions (none when the reference
/// is not registered) and its calyces from `metrics.json`.
pub fn view_query(ws: &Workspace, q: &QueryMetrics) -> Option<ViewQuery> {
    view_query_of(
        &q.query_id,
        &q.group,
        &ws.trajectory_csv(&q.query_id),
        &q.metrics,
    )
}

/// [`view_query`] from a `trajectory.csv` and the query's metrics.
pub fn view_query_of(
    id: &str,
    group: &str,
    trajectory_csv: &std::path::Path,
    metrics: &crate::metrics::Metrics,
) -> Option<ViewQuery> {
    let traj = Trajectory::read_csv(trajectory_csv).ok()?;
    let position_mm: Vec<Option<[f64; 3]>> = traj
        .frames
        .iter()
        .map(|f| {
            f.localization
                .as_ref()
                .and_then(|l| l.camera_to_ct)
                .map(|p| p.center().coords.into())
        })
        .collect();
    if position_mm.iter().all(Option::is_none) {
        return None;
    }
    let calyces = metrics
        .anatomy
        .as_ref()
        .map(|a| {
            a.calyces
                .iter()
                .map(|c| ViewCalyx {
                    name: c.name.clone(),
                    tip_mm: c.tip_mm,
                    status: c.status.as_str().to_string(),
                })
                .collect()
        })
        .unwrap_or_default();
    Some(ViewQuery {
        id: id.to_string(),
        group: group.to_string(),
        t_s: traj.frames.iter().map(|f| f.t_s).collect(),
        position_mm,
        calyces,
    })
}

pub fn frame_name(config: &PhantomConfig) -> &'static str {
    match config.ct.as_ref().map(|c| c.mesh_coordinates) {
        Some(AnatomicalFrame::Lps) => "LPS",
        _ => "RAS",
    }
}

fn num(v: Option<f64>, d: usize) -> String {
    v.filter(|v| v.is_finite())
        .map_or_else(|| "–".to_string(), |v| format!("{v:.d$}"))
}

/// Write `report.html` for the phantom's queries (atomically) and return its path.
pub fn write(config: &PhantomConfig, ws: &Workspace, queries: &[QueryMetrics]) -> Result<PathBuf> {
    let mut s = String::new();
    let name = esc(&config.phantom.name);
    let _ = write!(
        s,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>RAUL — {name}</title>\
         <style>body{{font-family:sans-serif;margin:24px;color:#222;max-width:1000px}}\
         table{{border-collapse:collapse;font-size:14px}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}\
         th{{background:#f2f2f2}}td:first-child,td:nth-child(2){{text-align:left}}{}</style></head><body>\
         <h1>RAUL — phantom {name}</h1><p>Workspace <code>{}</code>. Trajectories in the CT frame ({}, mm); \
         the metrics' conventions are in each query's <code>metrics.json</code>.</p>",
        crate::view3d::STYLE,
        esc(&ws.root().display().to_string()),
        frame_name(config),
    );
    s.push_str(
        "<h2>Queries</h2><table><tr><th>query</th><th>group</th><th>duration s</th><th>localized</th>\
         <th>path mm</th><th>L<sub>norm</sub></th><th>T<sub>adj</sub> s/mm</th><th>LDLJ<sub>t</sub></th>\
         <th>LDLJ<sub>a</sub></th><th>calyces reached / missed / unknown</th></tr>",
    );
    for q in queries {
        let m = &q.metrics;
        let localized = if m.frames.total > 0 {
            format!(
                "{:.1}%",
                100.0 * m.frames.localized as f64 / m.frames.total as f64
            )
        } else {
            "–".into()
        };
        let calyces = m.anatomy.as_ref().map_or_else(
            || "–".to_string(),
            |a| {
                format!(
                    "{} / {} / {} of {}",
                    a.calyces_visited, a.calyces_missed, a.calyces_unknown, a.calyces_total
                )
            },
        );
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{:.1}</td><td>{localized}</td><td>{:.1}</td><td>{}</td><td>{}</td>\
             <td>{}</td><td>{}</td><td>{calyces}</td></tr>",
            esc(&q.query_id),
            esc(&q.group),
            m.duration_s,
            m.path_length_mm,
            num(m.path_length_norm, 2),
            num(m.duration_adj_s_per_mm, 3),
            num(m.ldlj_t, 2),
            num(m.ldlj_a, 2),
        );
    }
    s.push_str("</table>");
    let views: Vec<ViewQuery> = queries.iter().filter_map(|q| view_query(ws, q)).collect();
    let mesh = config.ct.as_ref().map(|c| c.mesh.clone());
    match mesh.and_then(|m| {
        crate::view3d::fragment_for_mesh("view-phantom", &m, frame_name(config), &views)
    }) {
        Some(view) => {
            s.push_str("<h2>3-D view</h2>");
            s.push_str(&view);
            s.push_str(&crate::view3d::script());
        }
        None => s.push_str(
            "<h2>3-D view</h2><p>No CT surface (no [ct] section, or its mesh does not read): nothing to show in 3-D.</p>",
        ),
    }
    s.push_str("</body></html>\n");
    let path = report_html(ws);
    crate::atomic::write_atomic(&path, s.as_bytes())?;
    Ok(path)
}
